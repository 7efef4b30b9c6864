//! The `aobake` command line. Errors become one line on stderr and a non-zero exit; this is
//! the only place that uses `anyhow`.

use std::io::IsTerminal;
use std::os::unix::fs::DirBuilderExt;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand, ValueEnum};

use aobake::io::DecodeLimits;
use aobake::options::{BakeParams, DeviceChoice};
use aobake::plan::{Decoding, MemoryBudget};
use aobake::sandbox::{Decoder, Isolation};
use aobake::service::Role;

mod cli;
use cli::bake::{BakeJob, Target};
use cli::UsageError;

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
    /// Pictures of a bake: INPUT baked (with each --compare setting) and drawn as oriented
    /// disks from fixed views into a PNG grid, labelled with the setting and its time.
    Render(Box<RenderArgs>),
    /// A worker node: claims jobs from the job store (--queue, --store) and bakes them;
    /// serves only /livez, /readyz and /metrics.
    Worker(ServeArgs),
    /// Internal: decodes one model under limits for an isolated decoder (src/sandbox).
    #[command(name = aobake::sandbox::child::COMMAND, hide = true)]
    DecodeChild(aobake::sandbox::child::ChildArgs),
    #[command(name = aobake::service::big::COMMAND, hide = true)]
    TilesChild(aobake::service::big::ChildArgs),
    /// Internal: prints whether the preferred GPU adapter is hardware (src/gpu/probe.rs).
    #[command(name = aobake::gpu::probe::COMMAND, hide = true)]
    GpuProbe,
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
    /// Address to listen on (serve: the API; worker: /readyz and /metrics) [default: serve
    /// 127.0.0.1:8080, worker 127.0.0.1:9090]. Without --auth-tokens keep it on loopback.
    #[arg(long)]
    listen: Option<std::net::SocketAddr>,
    #[command(flatten)]
    store: StoreArgs,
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
    /// Memory (bytes, or with a K/M/G/T suffix) one bake may use: a binary PLY of points, an
    /// XYZ list, a LAS/LAZ or an E57 file whose bake in memory would need more is baked out of core
    /// within it (docs/out-of-core.md) [default: --decode-memory, 1 GiB]
    #[arg(long, value_parser = parse_bytes)]
    memory_budget: Option<u64>,
    /// Folder for big jobs' work files (their input, tiles and result) [default: the system's
    /// temporary folder]
    #[arg(long)]
    work_dir: Option<PathBuf>,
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

#[derive(Args)]
#[command(allow_negative_numbers = true)]
struct RenderArgs {
    /// A model in any input format (a baked output is baked again).
    input: PathBuf,
    /// The picture, .png.
    #[arg(short, long)]
    output: PathBuf,
    /// Views, one column each: front, side, back, top, iso.
    #[arg(long, value_delimiter = ',', default_value = "iso")]
    views: Vec<String>,
    /// Pixels of each view, WIDTHxHEIGHT.
    #[arg(long, default_value = "512x512")]
    size: String,
    /// What the points show.
    #[arg(long, value_enum, default_value = "color")]
    channel: aobake::render::Channel,
    /// Methods to bake side by side, one row each (e.g. paper,horizon,raycast); the other
    /// options are shared.
    #[arg(long, value_delimiter = ',')]
    compare: Vec<aobake::ao::Method>,
    /// Disk radius as a multiple of the median point spacing (at 1.0 the gaps between
    /// randomly sampled points show through).
    #[arg(long, default_value_t = aobake::render::DEFAULT_SPLAT_SCALE)]
    splat_scale: f32,
    #[command(flatten)]
    params: BakeParams,
    #[command(flatten)]
    decode: DecodeArgs,
}

/// Where jobs are kept (docs/service.md, "Durable jobs").
#[derive(Args)]
struct StoreArgs {
    /// Folder of the embedded job store: the SQLite database and, without --store, the
    /// blobs. A restart with the same folder loses no job.
    #[arg(long, default_value = "aobake-data")]
    data_dir: PathBuf,
    /// The job store of a fleet, `postgres://user:password@host/db`, shared by every API and
    /// worker node [default: sqlite in --data-dir].
    #[arg(long)]
    queue: Option<String>,
    /// Where inputs and results go: a folder (shared by the fleet's nodes) or
    /// `s3://bucket/prefix` (endpoint and credentials from AWS_* variables) [default:
    /// --data-dir/blobs].
    #[arg(long)]
    store: Option<String>,
    /// Claims of one job before it fails: a job whose worker dies every time is failed, not
    /// retried for ever.
    #[arg(long, default_value_t = 3)]
    max_attempts: u32,
    /// Seconds a worker holds a job without a heartbeat; then the job runs again elsewhere.
    #[arg(long, default_value_t = 10)]
    lease: u64,
    /// This node's name in /readyz and the nodes table [default: host name, role and a
    /// random suffix].
    #[arg(long)]
    node_id: Option<String>,
    /// Answer a submission whose model bytes and options equal a finished job's with a copy
    /// of that job's result (its report says `reused_from`) instead of baking again.
    #[arg(long)]
    reuse_results: bool,
}

impl StoreArgs {
    fn config(&self) -> aobake::store::StoreConfig {
        let embedded = aobake::store::StoreConfig::data_dir(&self.data_dir);
        aobake::store::StoreConfig {
            queue: self.queue.clone().unwrap_or(embedded.queue),
            blobs: self.store.clone().unwrap_or(embedded.blobs),
            max_attempts: self.max_attempts,
            lease: std::time::Duration::from_secs(self.lease.max(1)),
        }
    }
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

/// A byte count: digits with an optional binary suffix (K, M, G, T; `8G` is 8 GiB).
fn parse_bytes(text: &str) -> Result<u64, String> {
    let t = text.trim();
    let (digits, shift) = match t.char_indices().last() {
        Some((i, c)) if c.is_ascii_alphabetic() => {
            let shift = match c.to_ascii_uppercase() {
                'K' => 10,
                'M' => 20,
                'G' => 30,
                'T' => 40,
                _ => return Err(format!("{text:?}: the suffix must be K, M, G or T")),
            };
            (&t[..i], shift)
        }
        _ => (t, 0),
    };
    let n: u64 = digits
        .trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a byte count (e.g. 8G or 500000000)"))?;
    n.checked_mul(1u64 << shift)
        .ok_or_else(|| format!("{text:?} is too large"))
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

#[derive(Args)]
#[command(allow_negative_numbers = true)]
struct BakeArgs {
    /// Input models, folders of models or glob patterns: .glb .gltf .ply .obj .xyz .txt .usd
    /// .usda .usdc .usdz .las .laz .e57
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Memory the bake may use (bytes, or with a K, M, G or T suffix: 8G). A binary PLY of
    /// points, an XYZ list, a LAS/LAZ or an E57 file whose bake in memory would need more is baked out
    /// of core, in tiles, through work files beside the output (docs/out-of-core.md) [default: three
    /// quarters of the machine's memory]
    #[arg(long, value_parser = parse_bytes)]
    memory_budget: Option<u64>,
    /// Folder for an out-of-core bake's work files [default: the output's folder]
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Output asset of one input: .glb, .gltf (+ .bin), .ply, .usda, .usdz, .las or .laz
    #[arg(
        short,
        long,
        required_unless_present = "out_dir",
        conflicts_with = "out_dir"
    )]
    output: Option<PathBuf>,
    /// Folder for the outputs of many inputs (a folder input's subfolders are kept).
    #[arg(long)]
    out_dir: Option<PathBuf>,
    /// Output format with --out-dir: glb, gltf, ply, usda, usdz, las or laz [default: glb].
    #[arg(long, requires = "out_dir")]
    format: Option<String>,
    /// Models baked at once with --out-dir; each bake uses every core.
    #[arg(long, default_value_t = 1, requires = "out_dir")]
    jobs: usize,
    /// One JSON line per model on stdout: input, output, status, points, seconds, error.
    #[arg(long)]
    json: bool,
    /// Leave an output that is newer than its input as it is.
    #[arg(long)]
    skip_existing: bool,
    /// No progress bar and no summary line.
    #[arg(short, long)]
    quiet: bool,
    #[command(flatten)]
    params: BakeParams,
    /// Write the stage report (JSON) here (one input).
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
    /// What the durable job store costs: per job (every store call of a job's life, without
    /// the bake) and claims per second with concurrent claimers (docs/benchmarks.md).
    Store {
        /// `sqlite://FILE?mode=rwc` or `postgres://...`.
        #[arg(long)]
        queue: String,
        /// Blob folder or `s3://bucket/prefix`.
        #[arg(long)]
        blobs: String,
        #[arg(long, default_value_t = 1000)]
        jobs: usize,
        #[arg(long, default_value_t = 32)]
        claimers: usize,
        /// Bytes of each input and result blob.
        #[arg(long, default_value_t = 250_000)]
        blob_bytes: usize,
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
        device: DeviceChoice,
    },
}

fn main() -> ExitCode {
    quiet_mesa();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind;
            if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) {
                print!("{e}");
                return ExitCode::SUCCESS;
            }
            // Clap's whole message (what is missing, the possible values, a similar name),
            // under our name.
            let text = e.to_string();
            eprint!("aobake: {}", text.trim_start_matches("error: "));
            return ExitCode::from(2);
        }
    };
    let log_format = match &cli.command {
        Command::Serve(args) | Command::Worker(args) => Some(args.log_format),
        _ => None,
    };
    init_logging(cli.verbose, log_format);
    // The commands that bake on the process's preferred adapter ask a child of this binary
    // whether it is hardware before `--device auto` loads its driver (src/gpu/probe.rs).
    if matches!(
        cli.command,
        Command::Bake(_) | Command::Render(_) | Command::Bench(_)
    ) {
        if let Ok(program) = std::env::current_exe() {
            aobake::gpu::probe::set_program(program);
        }
    }
    let result = match cli.command {
        Command::Serve(args) => run_serve(args, Role::Api).map(|()| ExitCode::SUCCESS),
        Command::Worker(args) => run_serve(args, Role::Worker).map(|()| ExitCode::SUCCESS),
        Command::Render(args) => run_render(*args).map(|()| ExitCode::SUCCESS),
        Command::Bake(args) => run_bake(*args),
        Command::DecodeChild(args) => return aobake::sandbox::child::run(args),
        Command::TilesChild(args) => return aobake::service::big::child_main(args),
        Command::GpuProbe => {
            println!("{}", aobake::gpu::probe::answer().word());
            return ExitCode::SUCCESS;
        }
        Command::Bench(command) => run_bench(command).map(|()| ExitCode::SUCCESS),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("aobake: {}", one_line(&e));
            if e.is::<UsageError>() {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// Mesa's Vulkan drivers print "XDG_RUNTIME_DIR is invalid or not set" whenever wgpu lists
/// the adapters without that variable (containers, CI, cron jobs); aobake never opens a
/// window, so a private empty folder satisfies the check and keeps stderr to our own lines.
/// Set before any thread starts, as the environment must be.
fn quiet_mesa() {
    let valid = std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| Path::new(&d).is_dir());
    if valid {
        return;
    }
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    let dir = std::env::temp_dir().join(format!("aobake-runtime-{uid}"));
    let made = std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(&dir);
    if made.is_ok() {
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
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

fn run_serve(args: ServeArgs, role: Role) -> anyhow::Result<()> {
    use std::time::Duration;
    let default_listen = match role {
        Role::Api => ([127, 0, 0, 1], 8080),
        Role::Worker => ([127, 0, 0, 1], 9090),
    };
    if args.store.queue.is_none() && role == Role::Worker {
        return Err(UsageError(
            "aobake worker needs --queue: postgres://... for a fleet, or the sqlite://FILE \
             of an `aobake serve --data-dir` on this host"
                .into(),
        )
        .into());
    }
    let config = aobake::service::ServiceConfig {
        listen: args
            .listen
            .unwrap_or_else(|| std::net::SocketAddr::from(default_listen)),
        store: Some(args.store.config()),
        role,
        node_id: args.store.node_id.clone(),
        reuse_results: args.store.reuse_results,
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
        memory_budget: args.memory_budget,
        work_dir: args.work_dir,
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

/// `aobake render`: the settings from the flags, the scene read, the picture written.
fn run_render(args: RenderArgs) -> anyhow::Result<()> {
    use aobake::render::{raster::View, RenderOptions, Setting};
    if !args
        .output
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"))
    {
        return Err(UsageError(format!("{}: the picture is a .png", args.output.display())).into());
    }
    let views = args
        .views
        .iter()
        .map(|v| {
            View::from_name(v).ok_or_else(|| {
                UsageError(format!(
                    "--views {v}: not one of front, side, back, top, iso"
                ))
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let (width, height) = args
        .size
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
        .ok_or_else(|| UsageError(format!("--size {}: WIDTHxHEIGHT", args.size)))?;
    let methods = if args.compare.is_empty() {
        vec![args.params.method]
    } else {
        args.compare.clone()
    };
    let settings = methods
        .into_iter()
        .map(|method| {
            let params = BakeParams {
                method,
                ..args.params.clone()
            };
            Ok(Setting {
                label: method.name().to_string(),
                options: params.resolve()?,
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    // Decoded as `aobake bake` decodes: in a child with limits, so a hostile file is a
    // one-line error.
    let decoder = args.decode.decoder(cli_decode_memory(), None, false)?;
    let job = aobake::sandbox::DecodeJob {
        input: aobake::sandbox::Input::File(&args.input),
        format: aobake::io::InputFormat::from_path(&args.input)?,
        base_dir: args.input.parent(),
        limits: DecodeLimits::default(),
    };
    let scene = decoder.decode(&job, &aobake::progress::Silent)?;
    let opts = RenderOptions {
        views,
        width,
        height,
        channel: args.channel,
        splat_scale: args.splat_scale,
    };
    let image = aobake::render::render_settings(&scene, &settings, &opts)?;
    aobake::render::write_png(&image, &args.output)?;
    eprintln!(
        "aobake: {}: {}x{} ({} settings x {} views)",
        args.output.display(),
        image.width,
        image.height,
        settings.len(),
        opts.views.len()
    );
    Ok(())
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

/// `aobake bake`: the options resolved, the target chosen, the decoder set up; the run is
/// `cli::bake`'s.
fn run_bake(args: BakeArgs) -> anyhow::Result<ExitCode> {
    let options = args.params.resolve()?;
    // One pool for the process: a batch's models run on their own threads and share it.
    rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build_global()
        .context("cannot start worker threads")?;
    let target = match (args.output, args.out_dir) {
        (Some(file), _) => Target::File(file),
        (None, Some(dir)) => {
            let extension = args
                .format
                .unwrap_or_else(|| "glb".into())
                .to_ascii_lowercase();
            if aobake::io::OutputFormat::from_name(&extension).is_none() {
                let known: Vec<&str> = aobake::io::OutputFormat::ALL
                    .iter()
                    .map(|f| f.name())
                    .collect();
                let known = known.join(", ");
                return Err(UsageError(format!("--format {extension}: not one of {known}")).into());
            }
            Target::Folder { dir, extension }
        }
        (None, None) => return Err(UsageError("give -o FILE or --out-dir DIR".into()).into()),
    };
    // Each model's decoder may use its share of three quarters of the machine's memory.
    let jobs = args.jobs.max(1);
    let memory = args
        .decode
        .decode_memory
        .unwrap_or_else(|| cli_decode_memory() / jobs as u64);
    let decoding = Decoding {
        decoder: args.decode.decoder(memory, None, jobs > 1)?,
        limits: DecodeLimits {
            max_points: usize::MAX,
            max_bytes: usize::try_from(memory).unwrap_or(usize::MAX),
            ..DecodeLimits::UNLIMITED
        },
    };
    let budget = MemoryBudget {
        bytes: args.memory_budget.unwrap_or_else(cli_decode_memory),
        work_dir: args.work_dir,
        max_points: None,
    };
    cli::bake::run(BakeJob {
        budget,
        inputs: args.inputs,
        target,
        options,
        decoding,
        report: args.report,
        jobs,
        json: args.json,
        skip_existing: args.skip_existing,
        quiet: args.quiet,
    })
}

/// Builds the bench's params from its arguments and runs it from the library, the table on
/// stdout and notes on stderr.
fn run_bench(command: BenchCommand) -> anyhow::Result<()> {
    use aobake::bench;
    let (mut stdout, mut stderr) = (std::io::stdout().lock(), std::io::stderr());
    let out = bench::Writers {
        table: &mut stdout,
        notes: &mut stderr,
    };
    match command {
        BenchCommand::Store {
            queue,
            blobs,
            jobs,
            claimers,
            blob_bytes,
        } => {
            let params = bench::store::StoreParams {
                queue,
                blobs,
                jobs,
                claimers,
                blob_bytes,
            };
            bench::store::run(&params, out)?;
        }
        BenchCommand::PaperTable {
            model,
            sizes,
            runs,
            device,
        } => {
            let params = bench::paper_table::PaperTableParams {
                model,
                sizes,
                runs,
                device,
            };
            bench::paper_table::run(&params, out)?;
        }
        BenchCommand::Rays {
            model,
            points,
            rays,
            radius,
            runs,
        } => {
            let radius = if radius == "inf" {
                f32::INFINITY
            } else {
                radius
                    .parse::<f32>()
                    .with_context(|| format!("--radius: {radius:?} is not a number"))?
            };
            let params = bench::rays::RaysParams {
                model,
                points,
                rays,
                radius,
                runs,
            };
            bench::rays::run(&params, out)?;
        }
        BenchCommand::Normals {
            model,
            sizes,
            runs,
            k,
        } => {
            let params = bench::normals::NormalsParams {
                model,
                sizes,
                runs,
                k,
            };
            bench::normals::run(&params, out)?;
        }
        BenchCommand::Accuracy {
            out: dir,
            models,
            points,
            seed,
        } => {
            let params = bench::accuracy::AccuracyParams {
                out: dir,
                models,
                points,
                seed,
            };
            bench::accuracy::run(&params, out)?;
        }
    }
    Ok(())
}
