//! Error maps of the accuracy bench: a case's points coloured by each setting's signed AO
//! error against the case's reference (estimate minus reference; `paper` after its best
//! affine fit, as the table's MAE), one panel per setting, with a colour bar. The points are
//! drawn by the splat rasterizer of `aobake render` ([`crate::render::raster`]) with disks
//! sized from the median spacing as `aobake render` sizes them ([`SPLAT_SCALE`] spacings).
//! [`write_all`] writes one `errors-<case>.png` per case beside accuracy.png.

use std::path::Path;

use glam::Vec3;

use crate::render::raster::{self, Image, Splats, View};
use crate::render::{self, Caption, RenderError, LABEL_BAND};

use super::accuracy::{Case, Row};

/// The colour bar spans `-RANGE..=RANGE`; larger errors take its end colours. Fixed, so that
/// every map reads on the same scale.
pub const RANGE: f32 = 0.1;

/// Points with no reference (near the borders of a finite closed-form scene), linear grey.
pub const NO_REFERENCE: Vec3 = Vec3::splat(0.3);

/// Disk radius in median spacings. The bench's points are sampled at random, so a disk of
/// radius k spacings leaves about 2^-k^2 of the surface uncovered (ln 2 / pi points per squared
/// median spacing): a fifth at render's default 1.5, which speckles a map with background;
/// 1 % here.
pub const SPLAT_SCALE: f32 = 2.5;

/// Panels per row of the picture (the bench's 12 settings: paper and horizon, raycast on
/// splats, raycast on the mesh, one family a row).
pub const COLUMNS: u32 = 4;
/// The side of a panel in pixels: 4 x 256 keeps the bunny's map, the busiest, under 300 kB.
pub const PANEL: u32 = 256;

/// The title band's height (two lines) and the colour bar band's height.
const TITLE_BAND: u32 = 46;
const BAR_BAND: u32 = 56;

/// ColorBrewer's diverging RdBu in 7 classes, sRGB, from negative (blue: darker than the
/// reference) through white (no error) to positive (red: brighter than the reference).
const RDBU: [[u8; 3]; 7] = [
    [33, 102, 172],
    [103, 169, 207],
    [209, 229, 240],
    [247, 247, 247],
    [253, 219, 199],
    [239, 138, 98],
    [178, 24, 43],
];

#[derive(Debug, thiserror::Error)]
pub enum ErrorMapError {
    /// A panel's errors do not match the case's evaluated points one to one.
    #[error("error map of {case}: {label} has {got} errors for {want} evaluated points")]
    Length {
        case: String,
        label: String,
        got: usize,
        want: usize,
    },
    #[error(transparent)]
    Render(#[from] RenderError),
}

/// One panel: its label and the signed error at each of the case's evaluated points.
#[derive(Debug, Clone, Copy)]
pub struct Panel<'a> {
    pub label: &'a str,
    pub errors: &'a [f32],
}

/// A drawn map, and where each panel's points are drawn in it (x, y, width, height).
#[derive(Debug, Clone)]
pub struct ErrorMap {
    pub image: Image,
    pub panels: Vec<[u32; 4]>,
}

/// The colour of a signed error, linear RGB (the rasterizer's input): RdBu interpolated in
/// sRGB and clamped at `±RANGE`; a NaN error shows as [`NO_REFERENCE`].
pub fn colour(error: f32) -> Vec3 {
    if error.is_nan() {
        return NO_REFERENCE;
    }
    let t = ((error / RANGE).clamp(-1.0, 1.0) + 1.0) * 0.5 * (RDBU.len() - 1) as f32;
    let i = (t.floor() as usize).min(RDBU.len() - 2);
    let srgb = |c: [u8; 3]| Vec3::new(c[0] as f32, c[1] as f32, c[2] as f32) / 255.0;
    let s = srgb(RDBU[i]).lerp(srgb(RDBU[i + 1]), t - i as f32);
    Vec3::new(to_linear(s.x), to_linear(s.y), to_linear(s.z))
}

/// sRGB in [0, 1] to linear (the inverse of [`raster::to_srgb8`]'s encoding).
fn to_linear(s: f32) -> f32 {
    if s <= 0.040_45 {
        s / 12.92
    } else {
        ((s + 0.055) / 1.055).powf(2.4)
    }
}

/// One file name per case, `errors-<slug>.png`, the slug from the case's name before its
/// first comma ("floor and wall, r = 1" gives `errors-floor-and-wall.png`); a repeated slug
/// gets a number.
pub fn file_names(cases: &[Case]) -> Vec<String> {
    let mut names: Vec<String> = Vec::with_capacity(cases.len());
    for case in cases {
        let stem = case.name.split(',').next().unwrap_or("");
        let slug: String = stem
            .trim()
            .to_lowercase()
            .split(|c: char| !c.is_ascii_alphanumeric())
            .filter(|w| !w.is_empty())
            .collect::<Vec<_>>()
            .join("-");
        let slug = if slug.is_empty() { "case".into() } else { slug };
        let mut name = format!("errors-{slug}.png");
        let mut k = 2;
        while names.contains(&name) {
            name = format!("errors-{slug}-{k}.png");
            k += 1;
        }
        names.push(name);
    }
    names
}

/// Draws and writes the map of every case into `dir`, under [`file_names`].
pub fn write_all(cases: &[Case], rows: &[Row], dir: &Path) -> Result<(), ErrorMapError> {
    for (case, name) in cases.iter().zip(file_names(cases)) {
        let labels: Vec<(String, &Row)> = rows
            .iter()
            .filter(|r| r.case == case.name)
            .map(|r| (panel_label(r), r))
            .collect();
        let panels: Vec<Panel<'_>> = labels
            .iter()
            .map(|(label, r)| Panel {
                label,
                errors: &r.signed_errors,
            })
            .collect();
        let map = draw(case, &panels)?;
        render::write_png(&map.image, &dir.join(name))?;
    }
    Ok(())
}

/// "horizon S=8  MAE 0.0129"; `paper` says that its errors are after the affine fit.
fn panel_label(r: &Row) -> String {
    let fit = if r.affine.is_some() { " (fit)" } else { "" };
    let mae = r.affine.unwrap_or(r.errors).mae;
    format!("{}{fit}  MAE {mae:.4}", r.setting.label())
}

/// Draws the map of `case`: a title band, one labelled panel per entry of `panels` in rows of
/// [`COLUMNS`], and the colour bar.
pub fn draw(case: &Case, panels: &[Panel<'_>]) -> Result<ErrorMap, ErrorMapError> {
    for p in panels {
        if p.errors.len() != case.evaluated.len() {
            return Err(ErrorMapError::Length {
                case: case.name.clone(),
                label: p.label.to_string(),
                got: p.errors.len(),
                want: case.evaluated.len(),
            });
        }
    }
    let n = panels.len().max(1) as u32;
    let (cols, rows) = (n.min(COLUMNS), n.div_ceil(COLUMNS));
    let bar_y = TITLE_BAND + rows * (LABEL_BAND + PANEL);
    let mut image = Image::filled(cols * PANEL, bar_y + BAR_BAND, raster::BACKGROUND);
    let view = best_view(&case.normals, case.up);
    let radius = render::point_spacing(&case.points) * SPLAT_SCALE;
    let mut captions = title(case);
    let mut rects = Vec::with_capacity(panels.len());
    for (i, p) in panels.iter().enumerate() {
        let (col, row) = (i as u32 % COLUMNS, i as u32 / COLUMNS);
        let (x, y) = (col * PANEL, TITLE_BAND + row * (LABEL_BAND + PANEL));
        let colours = point_colours(case, p.errors);
        let splats = Splats {
            positions: &case.points,
            normals: &case.normals,
            colors: &colours,
            radius,
        };
        let tile = raster::render(&splats, view, case.up, PANEL, PANEL);
        image.blit(&tile, x, y + LABEL_BAND);
        rects.push([x, y + LABEL_BAND, PANEL, PANEL]);
        captions.push(caption(p.label, x as i32 + 6, y as i32 + 5, 12));
    }
    captions.extend(colour_bar(&mut image, bar_y));
    render::draw_captions(&mut image, &captions)?;
    Ok(ErrorMap {
        image,
        panels: rects,
    })
}

fn caption(text: &str, x: i32, y: i32, size: u32) -> Caption {
    Caption {
        text: text.to_string(),
        x,
        y,
        size,
    }
}

/// The title band's two lines: what is shown, and how to read the colours.
fn title(case: &Case) -> Vec<Caption> {
    let what = format!(
        "AO error, {}: estimate - reference ({})",
        case.name, case.reference_name
    );
    let how = "blue: darker than the reference, red: brighter, grey: no reference; paper after its best affine fit";
    vec![caption(&what, 6, 5, 16), caption(how, 6, 26, 12)]
}

/// The colour of each point: its error's, or [`NO_REFERENCE`] where the case has none.
fn point_colours(case: &Case, errors: &[f32]) -> Vec<Vec3> {
    let mut colours = vec![NO_REFERENCE; case.points.len()];
    for (&i, &e) in case.evaluated.iter().zip(errors) {
        colours[i] = colour(e);
    }
    colours
}

/// Draws the bar, `-RANGE` to `RANGE`, centred in the band at `y`, with tick marks; returns
/// the tick labels to write under it.
fn colour_bar(image: &mut Image, y: u32) -> Vec<Caption> {
    let width = (image.width * 2 / 3).min(600);
    let x0 = (image.width - width) / 2;
    let (bar_y, bar_h) = (y + 8, 16);
    for k in 0..width {
        let e = (k as f32 + 0.5) / width as f32 * 2.0 * RANGE - RANGE;
        image.fill_rect(x0 + k, bar_y, 1, bar_h, raster::to_srgb8(colour(e)));
    }
    let ticks = [
        (-1.0, format!("<= -{RANGE:.2}")),
        (-0.5, format!("-{:.2}", RANGE / 2.0)),
        (0.0, "0".to_string()),
        (0.5, format!("+{:.2}", RANGE / 2.0)),
        (1.0, format!(">= +{RANGE:.2}")),
    ];
    let white = [255, 255, 255];
    let mut captions = Vec::new();
    for (f, text) in ticks {
        let tx = x0 + ((f + 1.0) * 0.5 * (width - 1) as f32) as u32;
        image.fill_rect(tx, bar_y + bar_h, 1, 5, white);
        // The embedded font is monospaced: 0.6 of its size per character.
        let half = (text.len() as f32 * 13.0 * 0.6 / 2.0) as i32;
        captions.push(caption(
            &text,
            tx as i32 - half,
            (bar_y + bar_h + 7) as i32,
            13,
        ));
    }
    captions
}

/// The view from which the most normals face the camera (ties: the first tried). The
/// rasterizer draws disks from both sides, so this only picks the side a surface faces.
fn best_view(normals: &[Vec3], up: Vec3) -> View {
    let iso = View::ALL[4];
    let mirrored = View {
        name: "iso-left",
        azimuth: -iso.azimuth,
        ..iso
    };
    let tried = [iso, mirrored, View::ALL[3], View::ALL[0], View::ALL[1]];
    let facing = |v: &View| {
        let (_, _, towards) = raster::camera(*v, up);
        normals.iter().filter(|n| n.dot(towards) > 0.25).count()
    };
    let mut best = (tried[0], facing(&tried[0]));
    for v in &tried[1..] {
        let f = facing(v);
        if f > best.1 {
            best = (*v, f);
        }
    }
    best.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_error_is_white_and_the_ends_are_blue_and_red() {
        assert_eq!(raster::to_srgb8(colour(0.0)), RDBU[3]);
        assert_eq!(raster::to_srgb8(colour(-RANGE)), RDBU[0]);
        assert_eq!(raster::to_srgb8(colour(RANGE)), RDBU[6]);
        // Clamped beyond the bar's ends.
        assert_eq!(colour(-1.0), colour(-RANGE));
        assert_eq!(colour(f32::INFINITY), colour(RANGE));
        assert_eq!(colour(f32::NAN), NO_REFERENCE);
        // Darker than the reference is blue, brighter is red, and the colour moves away from
        // white as the error grows.
        let (dark, bright) = (colour(-0.03), colour(0.03));
        assert!(dark.z > dark.x && bright.x > bright.z);
        let white = colour(0.0);
        assert!(
            (colour(-0.06) - white).length() > (dark - white).length(),
            "a larger error is farther from white"
        );
    }

    #[test]
    fn file_names_are_slugs_of_the_case_names_and_unique() {
        let case = |name: &str| Case {
            name: name.into(),
            points: vec![],
            normals: vec![],
            vertices: vec![],
            triangles: vec![],
            radius: 1.0,
            up: Vec3::Y,
            evaluated: vec![],
            reference: vec![],
            reference_name: String::new(),
        };
        let cases = [
            case("floor and wall, r = 1"),
            case("inside a sphere, r/2R = 0.5"),
            case("bunny, r = 0.25 diagonal"),
            case("bunny, r = 0.5 diagonal"),
            case("?!"),
        ];
        assert_eq!(
            file_names(&cases),
            [
                "errors-floor-and-wall.png",
                "errors-inside-a-sphere.png",
                "errors-bunny.png",
                "errors-bunny-2.png",
                "errors-case.png"
            ]
        );
    }
}
