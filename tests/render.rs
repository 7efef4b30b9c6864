//! `aobake render` (src/render): pixels of scenes whose AO is known in shape: the floor in front
//! of a wall darkens toward the crease, an open plane renders flat; and the CLI's contract
//! (a PNG of the stated size, bad flags as one line and no file).

mod common;

use aobake::options::BakeParams;
use aobake::render::raster::{View, BACKGROUND};
use aobake::render::{render_settings, Channel, RenderOptions, Setting};
use common::cli::aobake;
use common::scenes;

fn setting(pairs: &[(&str, &str)]) -> Setting {
    Setting {
        label: "test".into(),
        options: BakeParams::from_pairs(pairs.iter().copied()).unwrap(),
    }
}

fn opts(view: &str, channel: Channel) -> RenderOptions {
    RenderOptions {
        views: vec![View::from_name(view).unwrap()],
        width: 200,
        height: 200,
        channel,
        splat_scale: 1.5,
    }
}

/// Grey level of the pixels drawn in row `y`, left to right (background skipped).
fn drawn_row(img: &aobake::render::raster::Image, y: u32) -> Vec<u8> {
    (0..img.width)
        .map(|x| img.pixel(x, y))
        .filter(|p| *p != BACKGROUND)
        .map(|p| p[0])
        .collect()
}

#[test]
fn the_floor_in_front_of_a_wall_darkens_toward_the_crease() {
    let (pts, normals, _) = scenes::floor_and_wall(0.02, 1.0, 1.0, 0.5);
    let scene = scenes::cloud(pts, Some(normals));
    let s = setting(&[("method", "horizon"), ("radius", "0.5")]);
    // From above: the wall is the left edge, the floor runs from it to the right.
    let img = render_settings(&scene, &[s], &opts("top", Channel::Ao)).unwrap();
    let row = drawn_row(&img, 22 + 100);
    assert!(
        row.len() > 60,
        "the floor is not drawn: {} pixels",
        row.len()
    );
    let n = row.len();
    let mean =
        |a: usize, b: usize| row[a..b].iter().map(|&v| v as f64).sum::<f64>() / (b - a) as f64;
    let near = mean(n / 10, n / 4);
    let far = mean(3 * n / 4, n - n / 20);
    assert!(
        near + 20.0 < far,
        "near the wall {near:.1}, far from it {far:.1}"
    );
    // Monotone on the whole: each fifth no darker than the one before (a little noise allowed).
    let fifths: Vec<f64> = (1..5).map(|k| mean(k * n / 5, (k + 1) * n / 5)).collect();
    for w in fifths.windows(2) {
        assert!(w[1] + 2.0 >= w[0], "{fifths:?}");
    }
}

#[test]
fn an_open_plane_renders_flat_and_white() {
    let scene = scenes::cloud(scenes::plane(60, 0.02), None);
    let s = setting(&[("method", "horizon")]);
    let img = render_settings(&scene, &[s], &opts("top", Channel::Ao)).unwrap();
    // The inner half of the square: every pixel drawn, all unoccluded white.
    for y in (22 + 60)..(22 + 140) {
        for x in 60..140 {
            assert_eq!(img.pixel(x, y), [255, 255, 255], "at {x},{y}");
        }
    }
}

#[test]
fn compare_lays_out_one_labelled_row_per_method() {
    let scene = scenes::cloud(scenes::plane(30, 0.02), None);
    let settings: Vec<Setting> = ["paper", "horizon"]
        .iter()
        .map(|m| Setting {
            label: m.to_string(),
            options: BakeParams::from_pairs([("method", *m)]).unwrap(),
        })
        .collect();
    let mut o = opts("iso", Channel::Color);
    o.views.push(View::from_name("front").unwrap());
    let img = render_settings(&scene, &settings, &o).unwrap();
    assert_eq!((img.width, img.height), (400, 2 * (200 + 22)));
    // Each label band has text (bright pixels) at its left.
    for band in [0u32, 222] {
        let lit = (band..band + 22)
            .flat_map(|y| (0..120).map(move |x| (x, y)))
            .filter(|&(x, y)| img.pixel(x, y)[0] > 150)
            .count();
        assert!(lit > 20, "no label in the band at {band}");
    }
}

#[test]
fn the_cli_writes_a_png_of_the_grid_and_refuses_bad_flags_without_a_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bunny.png");
    let bunny = scenes::bunny();
    let o = aobake(&[
        "render",
        bunny.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--views",
        "front,iso",
        "--size",
        "96x64",
        "--points",
        "5000",
        "--compare",
        "paper,horizon",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let png = std::fs::read(&out).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
    // IHDR: width and height, big-endian, at bytes 16..24.
    let w = u32::from_be_bytes(png[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(png[20..24].try_into().unwrap());
    assert_eq!((w, h), (2 * 96, 2 * (64 + 22)));
    for (flag, value) in [
        ("--views", "sideways"),
        ("--size", "big"),
        ("--channel", "depth"),
    ] {
        let bad = dir.path().join("bad.png");
        let o = aobake(&[
            "render",
            bunny.to_str().unwrap(),
            "-o",
            bad.to_str().unwrap(),
            flag,
            value,
        ]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}");
        let err = String::from_utf8_lossy(&o.stderr);
        let first = err.lines().next().unwrap_or("");
        assert!(
            first.starts_with("aobake: ") && first.contains(flag),
            "{err}"
        );
        assert!(!bad.exists(), "{flag} {value} left a file");
    }
}

#[test]
fn a_hostile_model_is_one_line_and_no_picture() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("huge.ply");
    // A header declaring a billion vertices, and no data.
    std::fs::write(
        &model,
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
    )
    .unwrap();
    let out = dir.path().join("huge.png");
    let o = aobake(&[
        "render",
        model.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(!out.exists());
}
