//! `aobake render`: pictures of a bake. The input is baked with the given options (or with
//! each of several settings, `--compare`), and each result is drawn by [`raster`] from one or
//! several fixed views into a grid, one row per setting with its label and time, written as
//! PNG.

pub mod raster;

use std::path::Path;

use glam::Vec3;
use image::ImageEncoder;

use self::raster::{Image, Splats, View};
use crate::options::BakeOptions;
use crate::plan::{self, BakeError, Baked, Stage};
use crate::progress::Silent;
use crate::scene::{Scene, UpAxis};

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(transparent)]
    Bake(#[from] BakeError),
    #[error("{0}")]
    BadParam(String),
    #[error("cannot write {path}: {why}")]
    Write { path: String, why: String },
}

/// What each point shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Channel {
    /// The baked colour (the input colour times the shade), as an asset shows it.
    #[default]
    Color,
    /// The raw AO in grey (white: unoccluded).
    Ao,
    /// The normals as colours (x, y, z to red, green, blue).
    Normals,
    /// The bent normals as colours (needs `--effects bent_normals`).
    BentNormals,
}

/// One row of the picture: a label and the bake options it shows.
#[derive(Debug, Clone)]
pub struct Setting {
    pub label: String,
    pub options: BakeOptions,
}

/// How to draw.
#[derive(Debug, Clone)]
pub struct RenderOptions {
    pub views: Vec<View>,
    /// Pixels of each view.
    pub width: u32,
    pub height: u32,
    pub channel: Channel,
    /// Disk radius as a multiple of the median point spacing.
    pub splat_scale: f32,
}

/// Height of the label band above each row.
pub const LABEL_BAND: u32 = 22;

/// Disk radius as a multiple of the median point spacing, unless asked otherwise: at 1.0 the
/// gaps between randomly sampled points show through.
pub const DEFAULT_SPLAT_SCALE: f32 = 1.5;

/// Bakes `scene` with each setting and lays the pictures out: one row per setting, one column
/// per view, a label band above each row ("label - seconds").
pub fn render_settings(
    scene: &Scene,
    settings: &[Setting],
    opts: &RenderOptions,
) -> Result<Image, RenderError> {
    if settings.is_empty() || opts.views.is_empty() {
        return Err(RenderError::BadParam("nothing to render".into()));
    }
    if opts.width == 0 || opts.height == 0 || opts.width > 8192 || opts.height > 8192 {
        return Err(RenderError::BadParam(format!(
            "--size {}x{}: each side must be 1 to 8192 pixels",
            opts.width, opts.height
        )));
    }
    let cols = opts.views.len() as u32;
    let rows = settings.len() as u32;
    let mut canvas = Image::filled(
        opts.width * cols,
        (opts.height + LABEL_BAND) * rows,
        raster::BACKGROUND,
    );
    let mut labels = Vec::new();
    for (row, setting) in settings.iter().enumerate() {
        let up = match setting.options.up.or(scene.up) {
            Some(UpAxis::Z) => Vec3::Z,
            _ => Vec3::Y,
        };
        let baked = plan::bake(scene.clone(), &setting.options, &Silent)?;
        let seconds: f64 = baked.report.stages.iter().map(|s| s.seconds).sum();
        let colors = channel_colors(&baked, opts.channel)?;
        let splats = Splats {
            positions: &baked.positions,
            normals: &baked.normals,
            colors: &colors,
            radius: spacing(&baked) * opts.splat_scale,
        };
        let y = row as u32 * (opts.height + LABEL_BAND);
        for (col, view) in opts.views.iter().enumerate() {
            let tile = raster::render(&splats, *view, up, opts.width, opts.height);
            canvas.blit(&tile, col as u32 * opts.width, y + LABEL_BAND);
        }
        labels.push((format!("{}  {:.2} s", setting.label, seconds), y));
    }
    draw_labels(&mut canvas, &labels)?;
    Ok(canvas)
}

/// The colour of every point for `channel`, linear RGB.
fn channel_colors(baked: &Baked, channel: Channel) -> Result<Vec<Vec3>, RenderError> {
    let as_colour = |n: &Vec3| *n * 0.5 + Vec3::splat(0.5);
    Ok(match channel {
        Channel::Color => baked.colors.iter().map(|c| c.truncate()).collect(),
        // Raw AO is a fraction of light: shown as linear grey, as the shade is.
        Channel::Ao => baked.ao.iter().map(|a| Vec3::splat(*a)).collect(),
        Channel::Normals => baked.normals.iter().map(as_colour).collect(),
        Channel::BentNormals => baked
            .bent_normals
            .as_ref()
            .ok_or_else(|| {
                RenderError::BadParam("--channel bent-normals needs --effects bent_normals".into())
            })?
            .iter()
            .map(as_colour)
            .collect(),
    })
}

/// The median spacing the index stage measured, else one estimated from the bounding box.
fn spacing(baked: &Baked) -> f32 {
    let measured = baked.report.stages.iter().find_map(|s| match &s.stage {
        Stage::Index(i) => i.spacing,
        _ => None,
    });
    measured
        .filter(|s| *s > 0.0)
        .unwrap_or_else(|| box_spacing(&baked.positions))
}

/// The median nearest-neighbour spacing of `positions`, as the index stage measures it (for
/// pictures of points that were not baked here), else one estimated from the bounding box.
pub fn point_spacing(positions: &[Vec3]) -> f32 {
    let measured = crate::index::spacing::knn_grid(positions, 8)
        .ok()
        .and_then(|grid| crate::index::spacing::median_spacing(positions, &grid));
    measured
        .filter(|s| *s > 0.0)
        .unwrap_or_else(|| box_spacing(positions))
}

/// A spacing from the bounding box: its diagonal over the square root of the point count.
fn box_spacing(positions: &[Vec3]) -> f32 {
    let (lo, hi) = positions.iter().fold(
        (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN)),
        |(lo, hi), p| (lo.min(*p), hi.max(*p)),
    );
    let diag = (hi - lo).length();
    (diag / (positions.len().max(1) as f32).sqrt()).max(f32::MIN_POSITIVE)
}

/// Writes the labels into their bands with the embedded font.
fn draw_labels(canvas: &mut Image, labels: &[(String, u32)]) -> Result<(), RenderError> {
    let captions: Vec<Caption> = labels
        .iter()
        .map(|(text, y)| Caption {
            text: text.clone(),
            x: 6,
            y: *y as i32 + 4,
            size: 15,
        })
        .collect();
    draw_captions(canvas, &captions)
}

/// A line of white text whose top-left corner is at (`x`, `y`), `size` pixels high.
#[derive(Debug, Clone)]
pub struct Caption {
    pub text: String,
    pub x: i32,
    pub y: i32,
    pub size: u32,
}

/// Writes `captions` into `canvas` with the embedded font (white: the pictures' background is
/// [`raster::BACKGROUND`]).
pub fn draw_captions(canvas: &mut Image, captions: &[Caption]) -> Result<(), RenderError> {
    use plotters::prelude::*;
    static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSansMono.ttf");
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    let failed = |e: &dyn std::fmt::Display| RenderError::BadParam(format!("label: {e}"));
    let (w, h) = (canvas.width, canvas.height);
    let root = BitMapBackend::with_buffer(&mut canvas.rgb, (w, h)).into_drawing_area();
    for c in captions {
        let style = ("sans-serif", c.size).into_font().color(&WHITE);
        root.draw(&Text::new(c.text.as_str(), (c.x, c.y), style))
            .map_err(|e| failed(&e))?;
    }
    root.present().map_err(|e| failed(&e))?;
    Ok(())
}

/// Writes `image` as PNG to `path` (atomically: a failed write leaves no partial file).
pub fn write_png(image: &Image, path: &Path) -> Result<(), RenderError> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let failed = |why: String| RenderError::Write {
        path: path.display().to_string(),
        why,
    };
    let mut png = Vec::new();
    // The best zlib level: pictures are committed to the docs, and the accuracy bench's error
    // maps came out 19 % to 79 % smaller than at the encoder's default (fast) level.
    PngEncoder::new_with_quality(&mut png, CompressionType::Best, FilterType::Adaptive)
        .write_image(
            &image.rgb,
            image.width,
            image.height,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| failed(e.to_string()))?;
    crate::io::write_atomic(path, &png).map_err(|e| failed(e.to_string()))
}
