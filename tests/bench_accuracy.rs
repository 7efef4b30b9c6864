//! `aobake bench accuracy` end to end on small cases: it writes the table, the plot and an
//! error map per case, and its numbers say what they should (the reference setting is the most
//! accurate, the paper's normalised values only rank points); an error map shows each
//! setting's error where it is.

mod common;

use aobake::bench::accuracy::{self, Case, Setting};
use aobake::bench::error_map::{self, Panel};
use aobake::geometry::closed_form;
use aobake::render::raster::{to_srgb8, Image, BACKGROUND};
use common::scenes;

/// The drawn pixels (not the background) of one panel of an error map.
fn drawn(image: &Image, [x, y, w, h]: [u32; 4]) -> Vec<[u8; 3]> {
    (y..y + h)
        .flat_map(|py| (x..x + w).map(move |px| (px, py)))
        .map(|(px, py)| image.pixel(px, py))
        .filter(|p| *p != BACKGROUND)
        .collect()
}

#[test]
fn writes_a_table_and_a_plot_with_every_setting() {
    let dir = tempfile::tempdir().unwrap();
    let bunny = aobake::io::read_path(&scenes::bunny()).unwrap();
    let md = accuracy::bench(dir.path(), &[("bunny".into(), bunny)], 600, 1, "test").unwrap();
    for s in Setting::table() {
        assert!(md.contains(&format!("| {} |", s.label())), "{}", s.label());
    }
    let png = std::fs::read(dir.path().join("accuracy.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert!(png.len() > 10_000);
    let written = std::fs::read_to_string(dir.path().join("accuracy.md")).unwrap();
    assert_eq!(written, md);
    // One error map per case, written and linked from the Markdown.
    for case in [
        "floor-and-wall",
        "inside-a-sphere",
        "outside-a-sphere",
        "plane",
        "bunny",
    ] {
        let name = format!("errors-{case}.png");
        let png = std::fs::read(dir.path().join(&name)).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}");
        assert!(md.contains(&format!("]({name})")), "{name} is not linked");
    }
    // Raycast against the mesh with 1024 rays is the most accurate setting in the summary.
    let summary_line = |label: &str| -> f64 {
        let line = md
            .lines()
            .find(|l| l.starts_with(&format!("| {label} |")))
            .unwrap();
        line.split('|').nth(2).unwrap().trim().parse().unwrap()
    };
    let best = summary_line("raycast mesh K=1024");
    for s in Setting::table() {
        assert!(summary_line(&s.label()) >= best, "{}", s.label());
    }
}

#[test]
fn an_error_map_is_white_where_a_setting_is_right_and_coloured_where_it_is_wrong() {
    let case = Case::from_closed_form(closed_form::plane(1.0, 3000, 1).unwrap());
    let n = case.evaluated.len();
    let (exact, dark, bright) = (vec![0.0; n], vec![-0.05; n], vec![0.3; n]);
    let panels = [
        Panel {
            label: "exact",
            errors: &exact,
        },
        Panel {
            label: "too dark",
            errors: &dark,
        },
        Panel {
            label: "too bright",
            errors: &bright,
        },
    ];
    let map = error_map::draw(&case, &panels).unwrap();
    assert_eq!(map.panels.len(), 3);
    let zero = to_srgb8(error_map::colour(0.0));
    let expected = [
        zero,
        to_srgb8(error_map::colour(-0.05)),
        to_srgb8(error_map::colour(1.0)),
    ];
    for (i, (rect, want)) in map.panels.iter().zip(expected).enumerate() {
        let px = drawn(&map.image, *rect);
        // The plane covers a good part of its panel, every drawn pixel in the error's colour.
        assert!(
            px.len() > (rect[2] * rect[3] / 10) as usize,
            "panel {i}: {} pixels",
            px.len()
        );
        assert!(px.iter().all(|p| *p == want), "panel {i}: not all {want:?}");
    }
    assert_ne!(expected[1], zero);
    let [r, _, b] = expected[1];
    assert!(b > r, "too dark is blue: {:?}", expected[1]);
    let [r, _, b] = expected[2];
    assert!(
        r > b,
        "too bright is red (clamped at the bar's end): {:?}",
        expected[2]
    );
}

#[test]
fn an_error_map_greys_the_points_without_a_reference_and_measures_a_real_estimate() {
    // Floor and wall: points near the finite borders have no closed form.
    let case = Case::from_closed_form(closed_form::floor_and_wall(1.0, 4000, 1).unwrap());
    assert!(case.evaluated.len() < case.points.len());
    let rows = accuracy::measure(
        std::slice::from_ref(&case),
        &[Setting::Horizon { sectors: 8 }],
        1,
    )
    .unwrap();
    let errors = &rows[0].signed_errors;
    assert_eq!(errors.len(), case.evaluated.len());
    let exact = vec![0.0; case.evaluated.len()];
    let panels = [
        Panel {
            label: "exact",
            errors: &exact,
        },
        Panel {
            label: "horizon",
            errors,
        },
    ];
    let map = error_map::draw(&case, &panels).unwrap();
    let zero = to_srgb8(error_map::colour(0.0));
    let grey = to_srgb8(error_map::NO_REFERENCE);
    let exact_px = drawn(&map.image, map.panels[0]);
    assert!(exact_px.iter().all(|p| *p == zero || *p == grey));
    assert!(exact_px.contains(&grey) && exact_px.contains(&zero));
    // Horizon's own errors: the map shows them, so its panel differs from the exact one, and
    // a point it gets wrong by more than the bar's half range is far from white.
    let horizon_px = drawn(&map.image, map.panels[1]);
    assert_ne!(horizon_px, exact_px);
    assert!(errors.iter().any(|e| e.abs() > error_map::RANGE / 2.0));
    let from_white = |p: [u8; 3]| p.iter().map(|&c| (c as i32 - 247).abs()).sum::<i32>();
    let half = from_white(to_srgb8(error_map::colour(error_map::RANGE / 2.0))).min(from_white(
        to_srgb8(error_map::colour(-error_map::RANGE / 2.0)),
    ));
    assert!(horizon_px
        .iter()
        .any(|p| *p != grey && from_white(*p) >= half));
    // A panel's errors must match the evaluated points.
    let short = [Panel {
        label: "short",
        errors: &exact[1..],
    }];
    assert!(matches!(
        error_map::draw(&case, &short),
        Err(error_map::ErrorMapError::Length { .. })
    ));
}
