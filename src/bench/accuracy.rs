//! What accuracy costs in time: every estimator setting against a reference, on the
//! closed-form scenes of SPEC section 2 and on real models (`aobake bench accuracy`).
//!
//! Each setting runs on points with known normals (the mesh's), so the table measures the
//! estimators and not the normal estimation. The reference is the closed form where there is
//! one, else raycast against the mesh with [`REFERENCE_RAYS`] rays.

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::Vec3;

use crate::ao::raycast::RayJob;
use crate::ao::{self, horizon, raycast::RayScene};
use crate::index::spacing;
use crate::index::{Grid, Pyramid};
use crate::plan::BakeError;
use crate::progress::Silent;

use super::{error_map, labels, machine, read_mesh, BenchError, Writers};

/// Rays of the reference where no closed form exists.
pub const REFERENCE_RAYS: usize = 4096;

/// One estimator setting of the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    /// The paper's method at its default radius (3 spacings): it cannot take the scene's r.
    Paper,
    Horizon {
        sectors: usize,
    },
    /// Raycast against splats over the points (what a point cloud allows).
    RaycastSplats {
        rays: usize,
    },
    /// Raycast against the mesh (what a mesh input gets).
    RaycastMesh {
        rays: usize,
    },
}

impl Setting {
    pub fn label(&self) -> String {
        match self {
            Setting::Paper => "paper".into(),
            Setting::Horizon { sectors } => format!("horizon S={sectors}"),
            Setting::RaycastSplats { rays } => format!("raycast splats K={rays}"),
            Setting::RaycastMesh { rays } => format!("raycast mesh K={rays}"),
        }
    }

    /// The settings of the bench (issue 3): paper; horizon S = 4, 8, 16; raycast K = 16 to 1024.
    pub fn table() -> Vec<Setting> {
        let mut v = vec![Setting::Paper];
        v.extend([4, 8, 16].map(|sectors| Setting::Horizon { sectors }));
        v.extend([16, 64, 256, 1024].map(|rays| Setting::RaycastSplats { rays }));
        v.extend([16, 64, 256, 1024].map(|rays| Setting::RaycastMesh { rays }));
        v
    }
}

/// Runs a setting on `points` with unit `normals`; the mesh is needed for `RaycastMesh`.
/// Returns the AO per point and the seconds of index plus estimator.
pub fn run_setting(
    setting: Setting,
    points: &[Vec3],
    normals: &[Vec3],
    mesh: Option<(&[Vec3], &[[u32; 3]])>,
    radius: f32,
    seed: u64,
) -> Result<(Vec<f32>, f64), BakeError> {
    let start = Instant::now();
    let ao = match setting {
        Setting::Paper => {
            let knn = spacing::knn_grid(points, 8)?;
            let s = spacing::median_spacing(points, &knn).unwrap_or(radius * 1e-3);
            let r = crate::options::DEFAULT_PAPER_RADIUS_SCALE * s;
            let grid = Grid::build(points, r)?;
            ao::paper::paper_ao(&grid, normals, r, &Default::default(), &Silent)?.t
        }
        Setting::Horizon { sectors } => {
            let knn = spacing::knn_grid(points, 8)?;
            let s = spacing::median_spacing(points, &knn).unwrap_or(radius * 1e-3);
            let pyramid = Pyramid::build(points, s, radius)?;
            horizon::horizon_ao(&pyramid, normals, radius, sectors, false, &Silent)?.ao
        }
        Setting::RaycastSplats { rays } | Setting::RaycastMesh { rays } => {
            let scene = match (setting, mesh) {
                (Setting::RaycastMesh { .. }, Some((v, t))) => RayScene::triangles(v, t)?,
                (Setting::RaycastMesh { .. }, None) => {
                    let e = "raycast against the mesh needs a mesh";
                    return Err(BakeError::Internal(e.into()));
                }
                _ => RayScene::own_splats(points, normals)?,
            };
            let job = RayJob {
                points,
                normals,
                radius,
                rays,
                seed,
            };
            ao::raycast::raycast_ao(&scene, &job, false, &Silent)?.ao
        }
    };
    Ok((ao, start.elapsed().as_secs_f64()))
}

/// Errors of an estimate against a reference, over the same points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Errors {
    pub mae: f64,
    pub rmse: f64,
    pub max: f64,
    pub spearman: f64,
}

impl Errors {
    pub fn of(estimate: &[f32], reference: &[f32]) -> Errors {
        let n = estimate.len().max(1) as f64;
        let mut abs_sum = 0.0;
        let mut sq_sum = 0.0;
        let mut max: f64 = 0.0;
        for (a, b) in estimate.iter().zip(reference) {
            let e = (*a as f64 - *b as f64).abs();
            abs_sum += e;
            sq_sum += e * e;
            max = max.max(e);
        }
        Errors {
            mae: abs_sum / n,
            rmse: (sq_sum / n).sqrt(),
            max,
            spearman: spearman(estimate, reference),
        }
    }

    /// Errors after the least-squares affine map of `estimate` onto `reference` (for the
    /// paper's min-max normalised values, which only rank points).
    pub fn after_affine_fit(estimate: &[f32], reference: &[f32]) -> Errors {
        Errors::of(&affine_fit(estimate, reference), reference)
    }
}

/// `estimate` under the least-squares affine map onto `reference`.
pub fn affine_fit(estimate: &[f32], reference: &[f32]) -> Vec<f32> {
    let n = estimate.len().max(1) as f64;
    let mx = estimate.iter().map(|&x| x as f64).sum::<f64>() / n;
    let my = reference.iter().map(|&y| y as f64).sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (x, y) in estimate.iter().zip(reference) {
        sxy += (*x as f64 - mx) * (*y as f64 - my);
        sxx += (*x as f64 - mx).powi(2);
    }
    let a = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    estimate
        .iter()
        .map(|&x| (my + a * (x as f64 - mx)) as f32)
        .collect()
}

fn ranks(v: &[f32]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0;
        for &k in &idx[i..=j] {
            r[k] = mean;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rank correlation (ties get their mean rank); 1 when both are constant and
/// equal in rank, 0 when only one is constant.
pub fn spearman(a: &[f32], b: &[f32]) -> f64 {
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len().max(1) as f64;
    let ma = ra.iter().sum::<f64>() / n;
    let mb = rb.iter().sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    if saa == 0.0 && sbb == 0.0 {
        1.0
    } else if saa == 0.0 || sbb == 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}

/// One case of the bench: points with normals, the mesh they lie on, the radius, the truth.
pub struct Case {
    pub name: String,
    pub points: Vec<Vec3>,
    pub normals: Vec<Vec3>,
    pub vertices: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
    pub radius: f32,
    /// The up axis, for the pictures' views.
    pub up: Vec3,
    /// Indices evaluated, and their reference AO.
    pub evaluated: Vec<usize>,
    pub reference: Vec<f32>,
    /// "closed form" or "raycast mesh K=4096".
    pub reference_name: String,
}

impl Case {
    pub fn from_closed_form(s: crate::geometry::closed_form::ClosedFormScene) -> Case {
        let evaluated = s.evaluated();
        let reference = evaluated.iter().filter_map(|&i| s.truth[i]).collect();
        Case {
            name: s.name,
            points: s.points,
            normals: s.normals,
            vertices: s.vertices,
            triangles: s.triangles,
            radius: s.radius,
            up: Vec3::Y,
            evaluated,
            reference,
            reference_name: "closed form".into(),
        }
    }

    /// A real mesh sampled to `points` points (normals from the mesh), at the scene-scale
    /// default radius, against raycast on the mesh with [`REFERENCE_RAYS`] rays.
    pub fn from_mesh(
        name: &str,
        scene: &crate::scene::Scene,
        points: usize,
        seed: u64,
    ) -> Result<Case, BakeError> {
        let s = crate::geometry::sampling::sample_mesh(scene, points, seed)?;
        let radius = crate::options::DEFAULT_SCENE_RADIUS * crate::geometry::diagonal(&s.positions);
        let normals: Vec<Vec3> = s.normals.iter().map(|n| n.normalize_or(Vec3::Z)).collect();
        let (reference, _) = run_setting(
            Setting::RaycastMesh {
                rays: REFERENCE_RAYS,
            },
            &s.positions,
            &normals,
            Some((&scene.positions, &scene.triangles)),
            radius,
            seed ^ 0xabcd,
        )?;
        Ok(Case {
            name: format!(
                "{name}, r = {} diagonal",
                crate::options::DEFAULT_SCENE_RADIUS
            ),
            evaluated: (0..s.positions.len()).collect(),
            points: s.positions,
            normals,
            vertices: scene.positions.clone(),
            triangles: scene.triangles.clone(),
            radius,
            up: match scene.up {
                Some(crate::scene::UpAxis::Z) => Vec3::Z,
                _ => Vec3::Y,
            },
            reference,
            reference_name: format!("raycast mesh K={REFERENCE_RAYS}"),
        })
    }
}

/// One row of the table.
#[derive(Debug, Clone)]
pub struct Row {
    pub case: String,
    pub setting: Setting,
    pub errors: Errors,
    /// For `paper`: errors after the best affine fit.
    pub affine: Option<Errors>,
    pub seconds_per_million: f64,
    /// Whether the reference varies, so that a rank correlation means something.
    pub ranked: bool,
    /// Estimate minus reference at each evaluated point (`paper`: after its affine fit), for
    /// the error maps.
    pub signed_errors: Vec<f32>,
}

/// Runs every setting on every case.
pub fn measure(cases: &[Case], settings: &[Setting], seed: u64) -> Result<Vec<Row>, BakeError> {
    let mut rows = Vec::new();
    for case in cases {
        for &setting in settings {
            let (ao, seconds) = run_setting(
                setting,
                &case.points,
                &case.normals,
                Some((&case.vertices, &case.triangles)),
                case.radius,
                seed,
            )?;
            let est: Vec<f32> = case.evaluated.iter().map(|&i| ao[i]).collect();
            let shown = if setting == Setting::Paper {
                affine_fit(&est, &case.reference)
            } else {
                est.clone()
            };
            let signed_errors = shown
                .iter()
                .zip(&case.reference)
                .map(|(e, r)| e - r)
                .collect();
            rows.push(Row {
                case: case.name.clone(),
                setting,
                errors: Errors::of(&est, &case.reference),
                affine: (setting == Setting::Paper)
                    .then(|| Errors::after_affine_fit(&est, &case.reference)),
                seconds_per_million: seconds / case.points.len().max(1) as f64 * 1e6,
                ranked: case
                    .reference
                    .iter()
                    .any(|r| (r - case.reference[0]).abs() > 1e-6),
                signed_errors,
            });
            tracing::info!(case = %case.name, setting = %setting.label(), "measured");
        }
    }
    Ok(rows)
}

/// Per setting: mean MAE over the cases (after the affine fit for `paper`), mean Spearman,
/// mean seconds per million points, and whether it is on the Pareto front (no other setting
/// is both faster and more accurate).
pub fn summary(rows: &[Row], settings: &[Setting]) -> Vec<(Setting, f64, f64, f64, bool)> {
    let mut s: Vec<(Setting, f64, f64, f64, bool)> = settings
        .iter()
        .map(|&setting| {
            let mine: Vec<&Row> = rows.iter().filter(|r| r.setting == setting).collect();
            let n = mine.len().max(1) as f64;
            let mae = mine
                .iter()
                .map(|r| r.affine.unwrap_or(r.errors).mae)
                .sum::<f64>()
                / n;
            // Rank correlation means nothing against a constant truth (the sphere, the plane).
            let ranked: Vec<f64> = mine
                .iter()
                .filter(|r| r.ranked)
                .map(|r| r.errors.spearman)
                .collect();
            let rho = ranked.iter().sum::<f64>() / ranked.len().max(1) as f64;
            let t = mine.iter().map(|r| r.seconds_per_million).sum::<f64>() / n;
            (setting, mae, rho, t, false)
        })
        .collect();
    let copy = s.clone();
    for row in &mut s {
        row.4 = !copy
            .iter()
            .any(|o| o.3 <= row.3 && o.1 <= row.1 && (o.3 < row.3 || o.1 < row.1));
    }
    s
}

/// The Markdown report.
pub fn markdown(rows: &[Row], settings: &[Setting], cases: &[Case], machine: &str) -> String {
    use std::fmt::Write as _;
    let mut md = String::new();
    let _ = writeln!(md, "# aobake bench accuracy\n");
    let _ = writeln!(
        md,
        "Machine: {machine}. Time is index + estimator per million points (normals given).\n"
    );
    let _ = writeln!(
        md,
        "## Summary (mean over the cases; `paper` after the best affine fit; Spearman over the cases whose truth varies)\n"
    );
    let _ = writeln!(
        md,
        "| setting | mean MAE | mean Spearman | s per M points | Pareto |"
    );
    let _ = writeln!(md, "|---|---:|---:|---:|:---:|");
    for (setting, mae, rho, t, pareto) in summary(rows, settings) {
        let _ = writeln!(
            md,
            "| {} | {mae:.4} | {rho:.3} | {t:.2} | {} |",
            setting.label(),
            if pareto { "yes" } else { "" }
        );
    }
    let _ = writeln!(md, "\n## Every case\n");
    let _ = writeln!(
        md,
        "Under each table, its error map: the case's points coloured by each setting's \
         estimate minus the reference (white: right; blue: darker, red: brighter, the ends at \
         {range:.2} or more; grey: no reference), drawn as `aobake render` draws points.\n",
        range = error_map::RANGE
    );
    for (case, picture) in cases.iter().zip(error_map::file_names(cases)) {
        let _ = writeln!(
            md,
            "### {} ({} points, {} evaluated, reference: {})\n",
            case.name,
            case.points.len(),
            case.evaluated.len(),
            case.reference_name
        );
        let _ = writeln!(
            md,
            "| setting | MAE | RMSE | max | Spearman | MAE after affine fit | s per M points |"
        );
        let _ = writeln!(md, "|---|---:|---:|---:|---:|---:|---:|");
        for r in rows.iter().filter(|r| r.case == case.name) {
            let e = r.errors;
            let _ = writeln!(
                md,
                "| {} | {:.4} | {:.4} | {:.3} | {:.3} | {} | {:.2} |",
                r.setting.label(),
                e.mae,
                e.rmse,
                e.max,
                e.spearman,
                r.affine.map_or("".into(), |a| format!("{:.4}", a.mae)),
                r.seconds_per_million
            );
        }
        let _ = writeln!(
            md,
            "\n![AO error of every setting on {}: estimate minus reference]({picture})\n",
            case.name
        );
    }
    md
}

/// A point of the plot: seconds per million points, mean MAE, the label, on the front.
type PlotPoint = (f64, f64, String, bool);

/// The plot's pixel backend and its root area.
type Root<'a> =
    plotters::drawing::DrawingArea<plotters::backend::BitMapBackend<'a>, plotters::coord::Shift>;

/// Radius of a point's marker in pixels.
const MARKER: i32 = 5;

fn plot_err(e: &dyn std::fmt::Display) -> BenchError {
    BenchError::Plot(e.to_string())
}

/// The style of the labels and the legend.
fn label_style() -> plotters::style::TextStyle<'static> {
    use plotters::style::IntoFont;
    ("sans-serif", 14).into_font().into()
}

/// The plot: mean MAE against time per million points, log axes, the Pareto front joined,
/// each point labelled where [`labels::place`] finds room (no label over another, a marker
/// or the legend, none outside the plot area).
pub fn plot(rows: &[Row], settings: &[Setting], path: &Path) -> Result<(), BenchError> {
    use plotters::prelude::*;
    static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSansMono.ttf");
    // Registering twice (a second bench in one process) is harmless.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    let floor = 1e-4;
    let pts: Vec<PlotPoint> = summary(rows, settings)
        .iter()
        .map(|(st, mae, _, t, p)| (t.max(1e-3), mae.max(floor), st.label(), *p))
        .collect();
    let (tmin, tmax) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (emin, emax) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let root = BitMapBackend::new(path, (1000, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption("aobake: AO error against time", ("sans-serif", 26))
        .margin(20)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(
            (tmin / 2.0..tmax * 2.0).log_scale(),
            (emin / 2.0..emax * 2.0).log_scale(),
        )
        .map_err(|e| plot_err(&e))?;
    chart
        .configure_mesh()
        .x_desc("seconds per million points (2-core CPU)")
        .y_desc("mean absolute error")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| plot_err(&e))?;
    let mut front: Vec<(f64, f64)> = pts.iter().filter(|p| p.3).map(|p| (p.0, p.1)).collect();
    front.sort_by(|a, b| a.0.total_cmp(&b.0));
    chart
        .draw_series(LineSeries::new(front, RED.stroke_width(2)))
        .map_err(|e| plot_err(&e))?;
    for (t, e, _, pareto) in &pts {
        let colour = if *pareto { RED } else { BLUE };
        let marker = Circle::new((*t, *e), MARKER, colour.filled());
        chart
            .draw_series(std::iter::once(marker))
            .map_err(|e| plot_err(&e))?;
    }
    let anchors: Vec<(i32, i32)> = pts
        .iter()
        .map(|p| chart.backend_coord(&(p.0, p.1)))
        .collect();
    let (xs, ys) = chart.plotting_area().get_pixel_range();
    let area = labels::Rect {
        x0: xs.start,
        y0: ys.start,
        x1: xs.end,
        y1: ys.end,
    };
    let legend = draw_legend(&root, area)?;
    let names: Vec<&str> = pts.iter().map(|p| p.2.as_str()).collect();
    draw_point_labels(&root, area, legend, &anchors, &names)?;
    root.present().map_err(|e| plot_err(&e))?;
    Ok(())
}

/// The legend, in the plot area's lower left corner (where no setting can be: fast and
/// accurate at once); returns its box, which the labels keep clear of.
fn draw_legend(root: &Root<'_>, area: labels::Rect) -> Result<labels::Rect, BenchError> {
    use plotters::prelude::*;
    let style = label_style();
    let entries = [
        ("on the Pareto front", RED),
        ("another setting is faster and more accurate", BLUE),
    ];
    let (pad, row, key) = (8, 20, 28);
    let mut text_w = 0;
    for (text, _) in &entries {
        let (w, _) = root
            .estimate_text_size(text, &style)
            .map_err(|e| plot_err(&e))?;
        text_w = text_w.max(w as i32);
    }
    let size = (3 * pad + key + text_w, 2 * pad + row * entries.len() as i32);
    let rect = labels::Rect::at(area.x0 + 12, area.y1 - 12 - size.1, size);
    let corners = [(rect.x0, rect.y0), (rect.x1 - 1, rect.y1 - 1)];
    let draw = |e: Result<(), _>| e.map_err(|e| plot_err(&e));
    draw(root.draw(&Rectangle::new(corners, WHITE.filled())))?;
    draw(root.draw(&Rectangle::new(corners, BLACK)))?;
    for (i, (text, colour)) in entries.iter().enumerate() {
        let y = rect.y0 + pad + i as i32 * row + row / 2;
        let x = rect.x0 + pad;
        if *colour == RED {
            let line = PathElement::new(vec![(x, y), (x + key, y)], RED.stroke_width(2));
            draw(root.draw(&line))?;
        }
        draw(root.draw(&Circle::new((x + key / 2, y), MARKER, colour.filled())))?;
        let at = (x + key + pad, y - 8);
        draw(root.draw(&Text::new(*text, at, style.clone())))?;
    }
    Ok(rect)
}

/// Places and draws the label of every point: leader lines first, then each label on a
/// white box that keeps it readable over the grid and the front's line.
fn draw_point_labels(
    root: &Root<'_>,
    area: labels::Rect,
    legend: labels::Rect,
    anchors: &[(i32, i32)],
    names: &[&str],
) -> Result<(), BenchError> {
    use plotters::prelude::*;
    let style = label_style();
    let pad = 3;
    let mut boxes = Vec::with_capacity(names.len());
    for (name, &anchor) in names.iter().zip(anchors) {
        let (w, h) = root
            .estimate_text_size(name, &style)
            .map_err(|e| plot_err(&e))?;
        let size = (w + 2 * pad as u32, h + 2 * pad as u32);
        boxes.push(labels::Label { anchor, size });
    }
    let mut obstacles: Vec<labels::Rect> = anchors
        .iter()
        .map(|&a| labels::Rect::around(a, MARKER + 1))
        .collect();
    obstacles.push(legend);
    let layout = labels::Layout {
        area,
        obstacles,
        marker: MARKER + 1,
        gap: 3,
    };
    let placed = labels::place(&boxes, &layout)?;
    let draw = |e: Result<(), _>| e.map_err(|e| plot_err(&e));
    for (p, &a) in placed.iter().zip(anchors).filter(|(p, _)| p.leader) {
        let line = PathElement::new(vec![a, p.rect.nearest(a)], BLACK.mix(0.6));
        draw(root.draw(&line))?;
    }
    for (p, name) in placed.iter().zip(names) {
        let r = p.rect;
        let corners = [(r.x0, r.y0), (r.x1 - 1, r.y1 - 1)];
        draw(root.draw(&Rectangle::new(corners, WHITE.mix(0.85).filled())))?;
        draw(root.draw(&Text::new(*name, (r.x0 + pad, r.y0 + pad), style.clone())))?;
    }
    Ok(())
}

/// The whole bench: closed-form scenes and the given meshes, every setting; writes
/// `out/accuracy.md`, `out/accuracy.png` and an error map per case (`out/errors-<case>.png`,
/// [`error_map`]) and returns the Markdown.
pub fn bench(
    out: &std::path::Path,
    meshes: &[(String, crate::scene::Scene)],
    points: usize,
    seed: u64,
    machine: &str,
) -> Result<String, BenchError> {
    use crate::geometry::closed_form as cf;
    let mut cases = vec![
        Case::from_closed_form(cf::floor_and_wall(1.0, points, seed)?),
        Case::from_closed_form(cf::sphere_inside(1.0, points, seed)?),
        Case::from_closed_form(cf::sphere_outside(1.0, points / 2, seed)?),
        Case::from_closed_form(cf::plane(1.0, points / 2, seed)?),
    ];
    for (name, scene) in meshes {
        cases.push(Case::from_mesh(name, scene, points, seed)?);
    }
    let settings = Setting::table();
    let rows = measure(&cases, &settings, seed)?;
    let md = markdown(&rows, &settings, &cases, machine);
    std::fs::create_dir_all(out).map_err(|source| crate::io::IoError::Write {
        path: out.display().to_string(),
        source,
    })?;
    crate::io::write_atomic(&out.join("accuracy.md"), md.as_bytes())?;
    plot(&rows, &settings, &out.join("accuracy.png"))?;
    error_map::write_all(&cases, &rows, out)?;
    Ok(md)
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct AccuracyParams {
    /// Folder for `accuracy.md`, `accuracy.png` and the error maps.
    pub out: PathBuf,
    /// Meshes to sample; a missing file is skipped with a note.
    pub models: Vec<PathBuf>,
    /// Points per case.
    pub points: usize,
    pub seed: u64,
}

/// Reads the models and runs [`bench()`]; writes its Markdown to `out.table`, and a note for each
/// model skipped to `out.notes`.
pub fn run(params: &AccuracyParams, out: Writers<'_>) -> Result<(), BenchError> {
    let mut meshes = Vec::new();
    for path in &params.models {
        if !path.exists() {
            writeln!(out.notes, "aobake: skipping {} (not found)", path.display())?;
            continue;
        }
        let scene = read_mesh(path, "the accuracy bench needs a mesh")?;
        let name = path
            .file_stem()
            .map_or("model".into(), |s| s.to_string_lossy().into_owned());
        meshes.push((name, scene));
    }
    let md = bench(&params.out, &meshes, params.points, params.seed, &machine())?;
    write!(out.table, "{md}")?;
    Ok(())
}
