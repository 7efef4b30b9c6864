//! The `aobake` command line. Errors become one line on stderr and a non-zero exit; this is
//! the only place that uses `anyhow`.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use aobake::io::DecodeLimits;
use aobake::options::{BakeOptions, BakeParams, DeviceChoice};
use aobake::plan::{self, Decoding, StageName};
use aobake::progress::{Observer, Silent};
use aobake::sandbox::{Decoder, Isolation};

#[derive(Parser)]
#[command(
    name = "aobake",
    version,
    about = "Bake ambient occlusion into point clouds (glTF POINTS)"
)]
struct Cli {
    /// More log output on stderr (-v: stage timings, -vv: debug).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Bake AO into a point cloud or mesh and write a glTF of POINTS.
    Bake(Box<BakeArgs>),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Serve the HTTP API (jobs, health, metrics, OpenAPI at /openapi.json).
    Serve(ServeArgs),
    /// Internal: decodes one model under limits for an isolated decoder (src/sandbox).
    #[command(name = aobake::sandbox::child::COMMAND, hide = true)]
    DecodeChild(aobake::sandbox::child::ChildArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum GpuWorkersArg {
    Hardware,
    All,
    None,
}

#[derive(Clone, Copy, ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Args)]
struct ServeArgs {
    /// Address to listen on. Without --auth-tokens keep it on loopback.
    #[arg(long, default_value = "127.0.0.1:8080")]
    listen: std::net::SocketAddr,
    /// CPU workers [default: 1]; each GPU adapter gets its own worker beside them.
    #[arg(long)]
    workers: Option<usize>,
    /// Which GPU adapters get a worker: `hardware` (real GPUs), `all` (software adapters such
    /// as lavapipe too, which are slower than the CPU path) or `none`.
    #[arg(long, value_enum, default_value = "hardware")]
    gpu_workers: GpuWorkersArg,
    /// Jobs that may wait for a worker; more get 429.
    #[arg(long, default_value_t = 64)]
    queue_capacity: usize,
    /// Largest model (request body) in bytes; larger gets 413.
    #[arg(long, default_value_t = 64 << 20)]
    max_body: usize,
    /// Most points of one job (input points, or samples of a mesh); more gets 413.
    #[arg(long, default_value_t = 5_000_000)]
    max_points: usize,
    /// Most bytes of inputs of queued and running jobs together; more gets 429.
    #[arg(long, default_value_t = 512 << 20)]
    max_queued_bytes: usize,
    /// Most bytes of results kept; past it the oldest finished jobs go before their TTL.
    #[arg(long, default_value_t = 1 << 30)]
    max_result_bytes: usize,
    /// Seconds a finished job and its result are kept.
    #[arg(long, default_value_t = 600)]
    result_ttl: u64,
    /// Seconds running jobs may take to finish after SIGTERM before they are cancelled (and
    /// requests in progress before their connections are dropped).
    #[arg(long, default_value_t = 30)]
    shutdown_grace: u64,
    /// Seconds a connection has to send a whole request head (on a kept-alive connection,
    /// from the head's first byte); then it is closed.
    #[arg(long, default_value_t = 10)]
    header_timeout: u64,
    /// Seconds a kept-alive connection may wait without a new request before it is closed.
    #[arg(long, default_value_t = 60)]
    idle_timeout: u64,
    /// Seconds a request body may pause, and has before --min-body-rate applies; slower
    /// gets 408.
    #[arg(long, default_value_t = 30)]
    body_timeout: u64,
    /// Bytes a second a request body must average after --body-timeout (0: no minimum);
    /// slower gets 408.
    #[arg(long, default_value_t = 16 << 10)]
    min_body_rate: u64,
    /// Connections open at once (lowered to fit the open-file limit); at the cap, the one that
    /// has waited longest for a request head is closed to make room.
    #[arg(long, default_value_t = 512)]
    max_connections: usize,
    /// Bearer tokens, one per line (re-read on SIGHUP); required on every /v1 route.
    #[arg(long)]
    auth_tokens: Option<PathBuf>,
    #[command(flatten)]
    decode: DecodeArgs,
    #[arg(long, value_enum, default_value = "text")]
    log_format: LogFormat,
    /// Tests only: lets requests name the `test-hook` parameter (a worker panic, a held job).
    #[arg(long, hide = true)]
    test_hooks: bool,
}

/// Where each model is decoded (docs/service-limits.md).
#[derive(Args)]
struct DecodeArgs {
    /// Memory (bytes) a model's decoder may use, its input included; more fails the job
    /// with 422 [serve: 1 GiB; bake: three quarters of the machine's memory].
    #[arg(long)]
    decode_memory: Option<u64>,
    /// Seconds of wall-clock and of CPU time a decoder may take [serve: 60; bake: no limit].
    #[arg(long)]
    decode_timeout: Option<u64>,
    /// Decode in this process instead of an isolated child: a hostile model can then abort
    /// the whole process. For debugging, or where no child process can be started.
    #[arg(long)]
    decode_in_process: bool,
}

impl DecodeArgs {
    /// The decoder these flags ask for, with `memory` and `timeout` as defaults.
    fn decoder(
        &self,
        memory: u64,
        timeout: Option<u64>,
        keep_spare: bool,
    ) -> anyhow::Result<Decoder> {
        if self.decode_in_process {
            return Ok(Decoder::InProcess);
        }
        let program = std::env::current_exe().context("cannot find aobake's own binary")?;
        let time = self
            .decode_timeout
            .or(timeout)
            .map(std::time::Duration::from_secs);
        Ok(Decoder::Isolated(Isolation {
            memory_bytes: self.decode_memory.unwrap_or(memory),
            cpu_time: time,
            wall_time: time,
            keep_spare,
            ..Isolation::new(program)
        }))
    }
}

/// Three quarters of the machine's memory: the CLI's decode budget, so that a model that
/// cannot fit fails with a message instead of pushing the machine into swap or the OOM killer.
fn cli_decode_memory() -> u64 {
    // SAFETY: sysconf only reads system configuration values.
    let (pages, size) = unsafe {
        (
            libc::sysconf(libc::_SC_PHYS_PAGES),
            libc::sysconf(libc::_SC_PAGESIZE),
        )
    };
    if pages > 0 && size > 0 {
        (pages as u64).saturating_mul(size as u64) / 4 * 3
    } else {
        8 << 30
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum DeviceArg {
    Auto,
    Cpu,
    Gpu,
}

#[derive(Args)]
struct BakeArgs {
    /// Input model: .glb .gltf .ply .obj .xyz .txt .usd .usda .usdc .usdz .las .laz .e57
    input: PathBuf,
    /// Output asset: .glb, .gltf (+ .bin), .ply, .usda or .usdz
    #[arg(short, long)]
    output: PathBuf,
    #[command(flatten)]
    params: BakeParams,
    /// Write the stage report (JSON) here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[command(flatten)]
    decode: DecodeArgs,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The GPU grid build and PCA normals (shaders/grid.wgsl, shaders/normals.wgsl) against
    /// the CPU's: a mesh sampled to several sizes, median time of each, the GPU's including
    /// upload and readback. The CPU columns run without a GPU.
    Normals {
        #[arg(long, default_value = "assets/bunny.ply")]
        model: PathBuf,
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "10000,50000,100000,300000"
        )]
        sizes: Vec<usize>,
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Neighbours per point (`--normals-k`).
        #[arg(long, default_value_t = aobake::normals::DEFAULT_PCA_K)]
        k: usize,
    },
    /// Raycast throughput: occlusion rays per second against a mesh (BVH built before the
    /// clock starts), the figure compared with Embree by scripts/bench_embree.py.
    Rays {
        #[arg(long, default_value = "assets/bunny.ply")]
        model: PathBuf,
        #[arg(long, default_value_t = 100_000)]
        points: usize,
        #[arg(long, default_value_t = 64)]
        rays: usize,
        /// Ray length as a fraction of the bounding-box diagonal (`inf` for unbounded).
        #[arg(long, default_value = "0.25")]
        radius: String,
        /// Runs (the best is reported).
        #[arg(long, default_value_t = 3)]
        runs: usize,
    },
    /// What accuracy costs in time: every estimator setting against closed forms and against
    /// raycast on the mesh; writes DIR/accuracy.md and DIR/accuracy.png.
    Accuracy {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Meshes to sample, comma separated (missing files are skipped with a warning).
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "assets/bunny.ply,assets/airplane.ply"
        )]
        models: Vec<PathBuf>,
        /// Points per case.
        #[arg(long, default_value_t = 20_000)]
        points: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// The paper's timing table: a mesh sampled to several sizes, baked as point clouds
    /// without normals; median time of the normals and ao stages and of the whole bake.
    PaperTable {
        /// Mesh to sample.
        #[arg(long, default_value = "assets/bunny.ply")]
        model: PathBuf,
        /// Point counts, comma separated.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "10000,50000,100000,300000"
        )]
        sizes: Vec<usize>,
        /// Runs per size (the median is reported).
        #[arg(long, default_value_t = 7)]
        runs: usize,
        /// Where the estimator runs (gpu: the kernel, its upload and readback in `ao`).
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
    },
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind;
            if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) {
                print!("{e}");
                return ExitCode::SUCCESS;
            }
            // One line: clap's message without its usage block.
            let text = e.to_string();
            let first = text.lines().next().unwrap_or("invalid arguments");
            eprintln!("aobake: {}", first.trim_start_matches("error: "));
            return ExitCode::from(2);
        }
    };
    let log_format = match &cli.command {
        Command::Serve(args) => Some(args.log_format),
        _ => None,
    };
    init_logging(cli.verbose, log_format);
    let result = match cli.command {
        Command::Serve(args) => run_serve(args),
        Command::Bake(args) => run_bake(*args),
        Command::DecodeChild(args) => return aobake::sandbox::child::run(args),
        Command::Bench(BenchCommand::PaperTable {
            model,
            sizes,
            runs,
            device,
        }) => bench_paper_table(&model, &sizes, runs, device),
        Command::Bench(BenchCommand::Rays {
            model,
            points,
            rays,
            radius,
            runs,
        }) => bench_rays(&model, points, rays, &radius, runs),
        Command::Bench(BenchCommand::Normals {
            model,
            sizes,
            runs,
            k,
        }) => bench_normals(&model, &sizes, runs, k),
        Command::Bench(BenchCommand::Accuracy {
            out,
            models,
            points,
            seed,
        }) => bench_accuracy(&out, &models, points, seed),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("aobake: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}

/// Logs on stderr. The service (`log_format` set) logs requests and jobs at info by default,
/// as text or as JSON lines for a log collector.
fn init_logging(verbose: u8, log_format: Option<LogFormat>) {
    let default = match (verbose, log_format) {
        (0, None) => "warn",
        (0 | 1, _) => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match log_format {
        Some(LogFormat::Json) => builder.json().init(),
        _ => builder.with_ansi(std::io::stderr().is_terminal()).init(),
    }
}

fn run_serve(args: ServeArgs) -> anyhow::Result<()> {
    use std::time::Duration;
    let config = aobake::service::ServiceConfig {
        listen: args.listen,
        workers: args.workers,
        gpu_workers: match args.gpu_workers {
            GpuWorkersArg::Hardware => aobake::service::pool::GpuWorkers::Hardware,
            GpuWorkersArg::All => aobake::service::pool::GpuWorkers::All,
            GpuWorkersArg::None => aobake::service::pool::GpuWorkers::None,
        },
        queue_capacity: args.queue_capacity,
        max_body: args.max_body,
        max_points: args.max_points,
        max_queued_bytes: args.max_queued_bytes,
        max_result_bytes: args.max_result_bytes,
        result_ttl: Duration::from_secs(args.result_ttl),
        shutdown_grace: Duration::from_secs(args.shutdown_grace),
        header_timeout: Duration::from_secs(args.header_timeout),
        idle_timeout: Duration::from_secs(args.idle_timeout),
        body_timeout: Duration::from_secs(args.body_timeout),
        min_body_rate: args.min_body_rate,
        max_connections: args.max_connections,
        auth_tokens: args.auth_tokens,
        test_hooks: args.test_hooks,
        decoder: args.decode.decoder(1 << 30, Some(60), true)?,
    };
    aobake::service::run(config)?;
    Ok(())
}

/// A progress bar on stderr, shown only when stderr is a terminal.
struct Bar(ProgressBar);

impl Observer for Bar {
    fn stage(&self, name: StageName) {
        self.0.set_position(0);
        self.0.set_message(name.as_str());
    }
    fn progress(&self, fraction: f32) {
        self.0
            .set_position((fraction.clamp(0.0, 1.0) * 1000.0) as u64);
    }
}

/// The error and its causes on one line, each cause once: most of our errors already print
/// their source in their own message, and `{:#}` would repeat it.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !line.contains(&text) {
            if !line.is_empty() {
                line.push_str(": ");
            }
            line.push_str(&text);
        }
    }
    line.replace('\n', " ")
}

fn run_bake(args: BakeArgs) -> anyhow::Result<()> {
    let opts = args.params.resolve()?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()
        .context("cannot start worker threads")?;
    let bar = std::io::stderr().is_terminal().then(|| {
        let pb = ProgressBar::new(1000);
        pb.set_style(
            ProgressStyle::with_template("{msg:>8} [{bar:40}] {percent:>3}%")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        Bar(pb)
    });
    let observer: &dyn Observer = match &bar {
        Some(b) => b,
        None => &Silent,
    };
    let memory = args.decode.decode_memory.unwrap_or_else(cli_decode_memory);
    let decoding = Decoding {
        decoder: args.decode.decoder(memory, None, false)?,
        limits: DecodeLimits {
            max_points: usize::MAX,
            max_bytes: usize::try_from(memory).unwrap_or(usize::MAX),
            ..DecodeLimits::UNLIMITED
        },
    };
    let report =
        pool.install(|| plan::bake_file(&args.input, &args.output, &opts, &decoding, observer));
    if let Some(b) = &bar {
        b.0.finish_and_clear();
    }
    let report = report?;
    if let Some(path) = &args.report {
        let json = serde_json::to_vec_pretty(&report)?;
        aobake::io::write_atomic(path, &json)?;
    }
    Ok(())
}

fn bench_paper_table(
    model: &Path,
    sizes: &[usize],
    runs: usize,
    device: DeviceArg,
) -> anyhow::Result<()> {
    use aobake::geometry::sampling::sample_mesh;
    let scene = aobake::io::read_path(model)?;
    if !scene.is_mesh() {
        bail!(
            "{}: the paper table samples a mesh; this model has no triangles",
            model.display()
        );
    }
    let dir = std::env::temp_dir().join(format!("aobake-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let threads = rayon::current_num_threads();
    println!("aobake bench paper-table: {} sampled, point clouds without normals, {threads} threads, median of {runs} runs", model.display());
    println!();
    println!("| points | device | normals (ms) | ao (ms) | whole bake (ms) | decode (ms) | index (ms) | encode (ms) |");
    println!("|---:|---|---:|---:|---:|---:|---:|---:|");
    for &n in sizes {
        let samples = sample_mesh(&scene, n, 1)?;
        let input = dir.join(format!("points-{n}.ply"));
        let output = dir.join(format!("points-{n}.glb"));
        std::fs::write(
            &input,
            aobake::io::ply_out::write_points(scene.origin, &samples.positions, None),
        )?;
        let mut opts = BakeOptions {
            method: aobake::ao::Method::Paper,
            ..Default::default()
        };
        opts.device = match device {
            DeviceArg::Auto => DeviceChoice::Auto,
            DeviceArg::Cpu => DeviceChoice::Cpu,
            DeviceArg::Gpu => DeviceChoice::Gpu,
        };
        let mut rows: Vec<[f64; 6]> = Vec::new();
        let mut used = String::new();
        for _ in 0..runs.max(1) {
            let start = Instant::now();
            let report = plan::bake_file(&input, &output, &opts, &Decoding::in_process(), &Silent)?;
            let whole = start.elapsed().as_secs_f64();
            used = report.device.clone();
            let s = |name| report.seconds(name).unwrap_or(0.0);
            rows.push([
                s(StageName::Normals),
                s(StageName::Ao),
                whole,
                s(StageName::Decode),
                s(StageName::Index),
                s(StageName::Encode),
            ]);
        }
        let median = |c: usize| {
            let mut v: Vec<f64> = rows.iter().map(|r| r[c]).collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2] * 1e3
        };
        println!(
            "| {n} | {used} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            median(0),
            median(1),
            median(2),
            median(3),
            median(4),
            median(5)
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn bench_normals(model: &Path, sizes: &[usize], runs: usize, k: usize) -> anyhow::Result<()> {
    use aobake::geometry::{sampling::sample_mesh, spacing};
    let scene = aobake::io::read_path(model)?;
    if !scene.is_mesh() {
        bail!("{}: the normals bench samples a mesh", model.display());
    }
    if !(3..=64).contains(&k) {
        bail!("k must be in 3..=64, got {k}");
    }
    let ctx = match aobake::gpu::GpuContext::shared() {
        Ok(ctx) => Some(ctx),
        Err(e) => {
            eprintln!("aobake: {e}: GPU columns left empty");
            None
        }
    };
    let device = ctx.as_ref().map_or("none".to_string(), |c| c.describe());
    println!(
        "aobake bench normals: {} sampled, k = {k}, {} threads, median of {runs} runs; GPU: {device}",
        model.display(),
        rayon::current_num_threads()
    );
    println!();
    println!(
        "| points | grid cpu (ms) | grid gpu (ms) | pca normals cpu (ms) | pca normals gpu (ms) | orientation cpu (ms) |"
    );
    println!("|---:|---:|---:|---:|---:|---:|");
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).map_or(f64::NAN, |s| s * 1e3)
    };
    for &n in sizes {
        let points = sample_mesh(&scene, n, 1)?.positions;
        let cell = spacing::knn_cell_guess(&points).unwrap_or(1.0);
        let (mut grid_cpu, mut grid_gpu, mut pca_cpu, mut pca_gpu, mut orient_cpu) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..runs.max(1) {
            let t = Instant::now();
            let grid = aobake::index::Grid::build(&points, cell)?;
            grid_cpu.push(t.elapsed().as_secs_f64());
            drop(grid);
            let t = Instant::now();
            let grid = spacing::knn_grid(&points, k)?;
            let mut pca = aobake::normals::pca::pca_normals(&grid, k);
            pca_cpu.push(t.elapsed().as_secs_f64());
            // The orientation (a serial minimum spanning tree) after the CPU's PCA, as a bake
            // runs it after either device's.
            let t = Instant::now();
            aobake::normals::orient::orient_normals(
                grid.sorted_positions(),
                &mut pca.normals,
                &pca.neighbours,
                pca.k,
                None,
            );
            orient_cpu.push(t.elapsed().as_secs_f64());
            drop(pca);
            if let Some(ctx) = &ctx {
                let t = Instant::now();
                let (_, stats) = aobake::gpu::grid::build_and_wait(ctx, &points, cell)?;
                grid_gpu.push(t.elapsed().as_secs_f64());
                tracing::debug!(?stats, "GPU grid build");
                let t = Instant::now();
                aobake::gpu::normals::pca_normals(ctx, &points, k, &Silent)?;
                pca_gpu.push(t.elapsed().as_secs_f64());
            }
        }
        println!(
            "| {n} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            median(grid_cpu),
            median(grid_gpu),
            median(pca_cpu),
            median(pca_gpu),
            median(orient_cpu)
        );
    }
    Ok(())
}

fn bench_accuracy(out: &Path, models: &[PathBuf], points: usize, seed: u64) -> anyhow::Result<()> {
    let mut meshes = Vec::new();
    for path in models {
        if !path.exists() {
            eprintln!("aobake: skipping {} (not found)", path.display());
            continue;
        }
        let scene = aobake::io::read_path(path)?;
        if !scene.is_mesh() {
            bail!("{}: the accuracy bench needs a mesh", path.display());
        }
        let name = path
            .file_stem()
            .map_or("model".into(), |s| s.to_string_lossy().into_owned());
        meshes.push((name, scene));
    }
    let md = aobake::accuracy::bench(out, &meshes, points, seed, &machine())?;
    print!("{md}");
    Ok(())
}

/// The CPU model and thread count, for benchmark reports.
fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    format!(
        "{cpu}, {} threads, no GPU used",
        rayon::current_num_threads()
    )
}

fn bench_rays(
    model: &Path,
    points: usize,
    rays: usize,
    radius: &str,
    runs: usize,
) -> anyhow::Result<()> {
    use aobake::ao::raycast::{raycast_ao, RayJob, RayScene};
    let scene = aobake::io::read_path(model)?;
    if !scene.is_mesh() {
        bail!("{}: the ray bench needs a mesh", model.display());
    }
    let samples = aobake::geometry::sampling::sample_mesh(&scene, points, 1)?;
    let diag = aobake::geometry::diagonal(&scene.positions);
    let r = if radius == "inf" {
        f32::INFINITY
    } else {
        radius
            .parse::<f32>()
            .with_context(|| format!("--radius: {radius:?} is not a number"))?
            * diag
    };
    let build = Instant::now();
    let rs = RayScene::triangles(&scene.positions, &scene.triangles)?;
    let build_s = build.elapsed().as_secs_f64();
    let mut best = f64::INFINITY;
    let mut mean_ao = 0.0;
    for _ in 0..runs.max(1) {
        let start = Instant::now();
        let out = raycast_ao(
            &rs,
            &RayJob {
                points: &samples.positions,
                normals: &samples.normals,
                radius: r,
                rays,
                seed: 1,
            },
            false,
            &Silent,
        )?;
        best = best.min(start.elapsed().as_secs_f64());
        mean_ao = out.ao.iter().map(|a| *a as f64).sum::<f64>() / out.ao.len() as f64;
    }
    let total = (points * rays) as f64;
    println!(
        "{}",
        serde_json::json!({
            "model": model.display().to_string(),
            "triangles": scene.triangles.len(),
            "points": points,
            "rays_per_point": rays,
            "radius": if r.is_finite() { serde_json::json!(r) } else { serde_json::json!("inf") },
            "bvh_build_seconds": build_s,
            "seconds": best,
            "rays_per_second": total / best,
            "mean_ao": mean_ao,
            "threads": rayon::current_num_threads(),
        })
    );
    Ok(())
}
