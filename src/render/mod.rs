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
const LABEL_BAND: u32 = 22;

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
    measured.filter(|s| *s > 0.0).unwrap_or_else(|| {
        let (lo, hi) = baked.positions.iter().fold(
            (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN)),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        );
        let diag = (hi - lo).length();
        (diag / (baked.positions.len().max(1) as f32).sqrt()).max(f32::MIN_POSITIVE)
    })
}

/// Writes the labels into their bands with the embedded font.
fn draw_labels(canvas: &mut Image, labels: &[(String, u32)]) -> Result<(), RenderError> {
    use plotters::prelude::*;
    static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSansMono.ttf");
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    let (w, h) = (canvas.width, canvas.height);
    let root = BitMapBackend::with_buffer(&mut canvas.rgb, (w, h)).into_drawing_area();
    let style = ("sans-serif", 15).into_font().color(&WHITE);
    for (text, y) in labels {
        root.draw(&Text::new(text.as_str(), (6, *y as i32 + 4), style.clone()))
            .map_err(|e| RenderError::BadParam(format!("label: {e}")))?;
    }
    root.present()
        .map_err(|e| RenderError::BadParam(format!("label: {e}")))?;
    Ok(())
}

/// Writes `image` as PNG to `path` (atomically: a failed write leaves no partial file).
pub fn write_png(image: &Image, path: &Path) -> Result<(), RenderError> {
    let failed = |why: String| RenderError::Write {
        path: path.display().to_string(),
        why,
    };
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(
            &image.rgb,
            image.width,
            image.height,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| failed(e.to_string()))?;
    crate::io::write_atomic(path, &png).map_err(|e| failed(e.to_string()))
}
