//! The HTTP service (`aobake serve`, SPEC section 7): bake jobs over HTTP, queued to a pool of
//! workers bound to devices, with health, metrics and the OpenAPI document.
//!
//! - [`routes`]: the endpoints and their OpenAPI description,
//! - [`upload`]: how a model arrives: its format, its body (raw or multipart) and the body's
//!   limits,
//! - [`jobs`]: what a job bakes, how the API shows it, a running attempt's live state,
//! - [`pool`]: this node's workers (claims, heartbeats, fenced commits) and its view of the
//!   fleet's queue; the queue itself is the job store's ([`crate::store`]),
//! - [`problem`]: every error as `application/problem+json`,
//! - [`metrics`]: the Prometheus metrics,
//! - [`auth`]: bearer tokens,
//! - [`conn`]: the accept loop, with the connections' timeouts, cap and bounded shutdown.

pub mod auth;
pub mod big;
pub mod conn;
pub mod jobs;
pub mod metrics;
pub mod pool;
pub mod problem;
pub mod routes;
pub mod upload;
pub mod viewer;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::Request;
use axum::http::{HeaderName, HeaderValue};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::Router;
use tokio::net::TcpListener;
use tracing::Instrument;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use self::auth::{Auth, AuthError};
use self::metrics::{Metrics, MetricsError};
use self::pool::{Pool, PoolConfig};
use crate::io::DecodeLimits;
use crate::plan::Decoding;
use crate::sandbox::Decoder;
use crate::store::{JobStore, StoreConfig, StoreError};

/// Everything `aobake serve` can be told.
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    pub listen: SocketAddr,
    /// CPU workers; `None`: one.
    pub workers: Option<usize>,
    /// Which GPU adapters get a worker (one each), beside the CPU workers.
    pub gpu_workers: pool::GpuWorkers,
    /// Jobs that may wait for a worker; one more is a 429.
    pub queue_capacity: usize,
    /// Largest request body (model) in bytes; larger is a 413.
    pub max_body: usize,
    /// Most points of one job (input points, or samples of a mesh); more is a 413.
    pub max_points: usize,
    /// How models are decoded: `aobake serve` isolates each in a child process with limits
    /// ([`Decoder::Isolated`]); the default, for embedding, decodes in this process.
    pub decoder: Decoder,
    /// Memory one bake may use: a streamed input (binary PLY, XYZ, LAS, LAZ, E57) whose in-memory
    /// bake would need more is baked out of core within it. `None`: the decoder's memory
    /// (1 GiB under `aobake serve`).
    pub memory_budget: Option<u64>,
    /// Where big jobs' work folders go (their input, work files and result); `None`: the
    /// system's temporary folder.
    pub work_dir: Option<PathBuf>,
    /// Most bytes of inputs of queued and running jobs together; more is a 429.
    pub max_queued_bytes: usize,
    /// Most bytes of finished jobs' results kept; past it the oldest go before their TTL.
    pub max_result_bytes: usize,
    /// How long a finished job and its result are kept.
    pub result_ttl: Duration,
    /// On SIGTERM, how long running jobs may take to finish before they are cancelled, and
    /// requests in progress before their connections are dropped.
    pub shutdown_grace: Duration,
    /// A new connection's whole request head, or on a kept-alive one the next head from its
    /// first byte, must arrive within this; else the connection is closed.
    pub header_timeout: Duration,
    /// A kept-alive connection with no new request for this long is closed.
    pub idle_timeout: Duration,
    /// A request body may pause at most this long between bytes, and has this long before the
    /// minimum rate applies; else 408.
    pub body_timeout: Duration,
    /// After the first `body_timeout`, a body must average at least this many bytes a second
    /// (0: no minimum); else 408.
    pub min_body_rate: u64,
    /// Connections open at once; at the cap the one waiting longest for a request head is
    /// closed for the new one. Clamped under the open-file limit.
    pub max_connections: usize,
    /// Bearer tokens, one per line; `None`: no authentication.
    pub auth_tokens: Option<PathBuf>,
    /// Where jobs and blobs are kept; `None`: a fresh temporary folder, deleted at exit (for
    /// tests and embedding; `aobake serve` always names one).
    pub store: Option<StoreConfig>,
    /// An API node (the `/v1` routes and, with workers, the bakes) or a worker node (only
    /// the operations routes: `/livez`, `/readyz`, `/metrics`).
    pub role: Role,
    /// This node's id in the nodes table; `None`: the host name and a random suffix.
    pub node_id: Option<String>,
    /// Reuse a finished job's result for a submission with the same input bytes and options.
    pub reuse_results: bool,
    /// Lets requests name test hooks (`test-hook=panic|hold|pause`). Off in production: the CLI
    /// flag that sets it is hidden, and without it the parameter is an unknown option.
    pub test_hooks: bool,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            workers: None,
            gpu_workers: pool::GpuWorkers::Hardware,
            queue_capacity: 64,
            max_body: 64 << 20,
            max_points: 5_000_000,
            decoder: Decoder::InProcess,
            memory_budget: None,
            work_dir: None,
            max_queued_bytes: 512 << 20,
            max_result_bytes: 1 << 30,
            result_ttl: Duration::from_secs(600),
            shutdown_grace: Duration::from_secs(30),
            header_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            body_timeout: Duration::from_secs(30),
            min_body_rate: 16 << 10,
            max_connections: 512,
            auth_tokens: None,
            store: None,
            role: Role::Api,
            node_id: None,
            reuse_results: false,
            test_hooks: false,
        }
    }
}

/// How the workers bake jobs too big for memory: in a child like the decoder's when decoding
/// is isolated, within the memory budget (by default the decoder's own memory). A budget
/// given below what a tiled bake holds beside its tiles is a configuration error; a default
/// that small turns tiles off (each job is then the decoder's to refuse).
fn big_jobs(config: &ServiceConfig) -> Result<big::BigJobs, ServiceError> {
    let (runner, memory) = match &config.decoder {
        Decoder::Isolated(iso) => (big::Runner::Child(iso.program.clone()), iso.memory_bytes),
        Decoder::InProcess => (big::Runner::InProcess, 1 << 30),
    };
    let least = crate::plan::RESERVED_BYTES + big::LEAST_TILE_BYTES;
    let budget = match config.memory_budget {
        Some(b) if b < least => {
            return Err(ServiceError::Config(format!(
                "a memory budget of {b} bytes is below the {least} an out-of-core bake needs"
            )))
        }
        Some(b) => Some(b),
        None => (memory >= least).then_some(memory),
    };
    Ok(big::BigJobs {
        budget,
        work_dir: config.work_dir.clone(),
        runner,
    })
}

/// What a node does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Role {
    /// `aobake serve`: the API, with local workers unless `--workers 0`.
    #[default]
    Api,
    /// `aobake worker`: claims jobs; serves only the operations routes.
    Worker,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Api => "api",
            Role::Worker => "worker",
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("server: {0}")]
    Serve(std::io::Error),
    #[error("cannot start the async runtime: {0}")]
    Runtime(std::io::Error),
    #[error(transparent)]
    Auth(#[from] AuthError),
    #[error(transparent)]
    Metrics(#[from] MetricsError),
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("openapi: {0}")]
    OpenApi(String),
}

/// What every handler shares.
#[derive(Debug, Clone)]
pub struct AppState {
    pub pool: Pool,
    pub metrics: Arc<Metrics>,
    pub auth: Option<Arc<Auth>>,
    pub max_body: usize,
    pub max_points: usize,
    pub body: upload::BodyLimits,
    pub test_hooks: bool,
    /// Answer a submission whose input and options match a finished job's with that job's
    /// result (copied; the report says `reused_from`).
    pub reuse_results: bool,
    pub openapi_json: Arc<String>,
    /// The temporary data folder of a service started without a store (deleted with it).
    pub scratch: Option<Arc<tempfile::TempDir>>,
}

/// The routes with their OpenAPI description; `auth` guards the `/v1` ones.
fn api_router(auth: Option<Arc<Auth>>) -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .merge(v1_router(auth))
        .merge(ops_router())
}

fn v1_router(auth: Option<Arc<Auth>>) -> OpenApiRouter<AppState> {
    let mut v1 = OpenApiRouter::new()
        .routes(routes!(routes::create_job))
        .routes(routes!(routes::get_job, routes::delete_job))
        .routes(routes!(routes::get_result))
        .routes(routes!(routes::bake_sync));
    if let Some(auth) = auth {
        v1 = v1.route_layer(middleware::from_fn_with_state(auth, auth::require_bearer));
    }
    v1
}

fn ops_router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(routes::livez))
        .routes(routes!(routes::healthz))
        .routes(routes!(routes::readyz))
        .routes(routes!(routes::metrics))
        .routes(routes!(routes::openapi_json))
}

/// The OpenAPI 3.1 document of the service (committed as openapi/openapi.yaml; a test keeps
/// the two equal).
pub fn openapi() -> OpenApi {
    let mut api = api_router(None).into_openapi();
    api.info.title = "aobake".into();
    api.info.version = env!("CARGO_PKG_VERSION").into();
    api.info.description = Some(
        "Bake ambient occlusion into point clouds: glTF POINTS with the AO in vertex colours. \
         Errors are application/problem+json (RFC 9457)."
            .into(),
    );
    api.info.license = None;
    api.info.contact = None;
    routes::complete_document(&mut api);
    let components = api.components.get_or_insert_with(Default::default);
    // The option types the query parameters refer to: utoipa registers the schemas of bodies
    // and responses, not of parameters (the references dangled, and generators gave up).
    add_schema::<crate::ao::Method>(components);
    add_schema::<crate::normals::NormalsMode>(components);
    add_schema::<crate::options::EffectName>(components);
    add_schema::<crate::options::UpChoice>(components);
    add_schema::<crate::options::DeviceChoice>(components);
    add_schema::<crate::ao::paper::PlaneBand>(components);
    add_schema::<crate::io::ColorDepth>(components);
    components.add_security_scheme(
        "bearer",
        SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
    );
    api
}

fn add_schema<T: utoipa::ToSchema>(components: &mut utoipa::openapi::Components) {
    let mut nested = Vec::new();
    T::schemas(&mut nested);
    components.schemas.extend(nested);
    components
        .schemas
        .insert(T::name().into_owned(), T::schema());
}

static REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// Gives every request an id (the client's `X-Request-Id` when it is short and plain, else a
/// new UUID), logs the request in a span carrying it, and returns it on the response.
async fn request_id(req: Request, next: Next) -> Response {
    let id = req
        .headers()
        .get(&REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .filter(|v| {
            !v.is_empty()
                && v.len() <= 64
                && v.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b))
        })
        .map(str::to_string)
        .unwrap_or_else(|| uuid::Uuid::new_v4().to_string());
    let span =
        tracing::info_span!("request", id = %id, method = %req.method(), path = %req.uri().path());
    let start = Instant::now();
    let mut resp = next.run(req).instrument(span.clone()).await;
    let status = resp.status().as_u16();
    span.in_scope(|| tracing::info!(status, ms = start.elapsed().as_secs_f64() * 1e3, "response"));
    if let Ok(v) = HeaderValue::from_str(&id) {
        resp.headers_mut().insert(REQUEST_ID.clone(), v);
    }
    resp
}

/// A running service's parts, before it serves.
struct Built {
    app: Router,
    state: AppState,
}

/// This node's id: the host name and a random suffix, so that two nodes on one host differ.
fn node_id(config: &ServiceConfig) -> String {
    if let Some(id) = &config.node_id {
        return id.clone();
    }
    let host = std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "node".into());
    let suffix = uuid::Uuid::new_v4().simple().to_string();
    format!("{host}-{}-{}", config.role.name(), &suffix[..8])
}

async fn build(config: &ServiceConfig) -> Result<Built, ServiceError> {
    if config.queue_capacity == 0 {
        return Err(ServiceError::Config(
            "queue-capacity must be at least 1".into(),
        ));
    }
    if config.max_connections == 0 {
        return Err(ServiceError::Config(
            "max-connections must be at least 1".into(),
        ));
    }
    for (name, d) in [
        ("header-timeout", config.header_timeout),
        ("idle-timeout", config.idle_timeout),
        ("body-timeout", config.body_timeout),
    ] {
        if d.is_zero() {
            return Err(ServiceError::Config(format!("{name} must be above 0")));
        }
    }
    let metrics = Arc::new(Metrics::new()?);
    let auth = match &config.auth_tokens {
        Some(path) => Some(Arc::new(Auth::load(path)?)),
        None => None,
    };
    let (store_config, scratch) = match &config.store {
        Some(c) => (c.clone(), None),
        None => {
            let dir = tempfile::Builder::new()
                .prefix("aobake-data-")
                .tempdir()
                .map_err(|e| ServiceError::Config(format!("a temporary data folder: {e}")))?;
            (StoreConfig::data_dir(dir.path()), Some(Arc::new(dir)))
        }
    };
    let store = JobStore::open(&store_config).await?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let devices = pool::discover_devices(config.gpu_workers);
    let workers = pool::plan_workers(&devices, config.workers, cores);
    let pool = Pool::start(
        PoolConfig {
            devices,
            workers,
            queue_capacity: config.queue_capacity,
            max_queued_bytes: config.max_queued_bytes,
            node: node_id(config),
            role: config.role.name(),
            decoding: Decoding {
                decoder: config.decoder.clone(),
                limits: DecodeLimits {
                    max_points: config.max_points,
                    max_bytes: match &config.decoder {
                        Decoder::Isolated(iso) => iso.memory_bytes as usize,
                        Decoder::InProcess => DecodeLimits::default().max_bytes,
                    },
                    ..DecodeLimits::default()
                },
            },
            big: big_jobs(config)?,
        },
        metrics.clone(),
        store,
        tokio::runtime::Handle::current(),
    );
    let openapi_json = openapi()
        .to_json()
        .map_err(|e| ServiceError::OpenApi(e.to_string()))?;
    let state = AppState {
        pool,
        metrics,
        auth: auth.clone(),
        max_body: config.max_body,
        max_points: config.max_points,
        body: upload::BodyLimits {
            timeout: config.body_timeout,
            min_rate: config.min_body_rate,
        },
        test_hooks: config.test_hooks,
        reuse_results: config.reuse_results,
        openapi_json: Arc::new(openapi_json),
        scratch,
    };
    let routes = match config.role {
        Role::Api => api_router(auth),
        Role::Worker => ops_router(),
    };
    let (router, _) = routes.split_for_parts();
    let router = match config.role {
        Role::Api => router.merge(viewer::router()),
        Role::Worker => router,
    };
    let app = router
        .fallback(routes::no_route)
        .method_not_allowed_fallback(routes::method_not_allowed)
        .layer(middleware::from_fn(request_id))
        .with_state(state.clone());
    Ok(Built { app, state })
}

/// Each second: this node in the nodes table, the fleet read, expired leases re-queued
/// ([`Pool::tend`]); and finished jobs past their TTL (or the result budget) deleted with their
/// blobs, and the metrics' histograms drained.
async fn housekeeping(state: AppState, ttl: Duration, max_result_bytes: usize) {
    let tick = Duration::from_secs(1).min((ttl / 4).max(Duration::from_millis(100)));
    loop {
        if let Err(e) = state.pool.tend().await {
            tracing::error!(error = %e, "the job store did not answer the node's upkeep");
        }
        match state
            .pool
            .store()
            .expire(ttl, max_result_bytes as u64)
            .await
        {
            Ok(0) => {}
            Ok(n) => tracing::debug!(deleted = n, "expired finished jobs"),
            Err(e) => tracing::error!(error = %e, "cannot expire finished jobs"),
        }
        state.metrics.upkeep();
        tokio::time::sleep(tick).await;
    }
}

/// On PostgreSQL: wakes this node's idle workers on `NOTIFY aobake_jobs` (a job was queued
/// or re-queued anywhere), flags a running job on `NOTIFY aobake_cancel`, and wakes the
/// synchronous waiters of a job on `NOTIFY aobake_done`, instead of polling. Reconnects after a lost connection.
async fn listen(state: AppState) {
    loop {
        let mut listener = match state.pool.store().listener().await {
            Ok(Some(l)) => l,
            Ok(None) => return,
            Err(e) => {
                tracing::warn!(error = %e, "cannot LISTEN on the job store; workers poll meanwhile");
                tokio::time::sleep(Duration::from_secs(2)).await;
                continue;
            }
        };
        loop {
            match listener.recv().await {
                Ok(n) if n.channel() == "aobake_cancel" => {
                    if let Ok(id) = uuid::Uuid::parse_str(n.payload()) {
                        state.pool.cancel_local(id);
                    }
                }
                Ok(n) if n.channel() == "aobake_done" => {
                    if let Ok(id) = uuid::Uuid::parse_str(n.payload()) {
                        state.pool.announce_finished(id);
                    }
                }
                Ok(_) => state.pool.wake(),
                Err(e) => {
                    tracing::warn!(error = %e, "the LISTEN connection failed; reconnecting");
                    break;
                }
            }
        }
    }
}

/// A handle to reload the bearer tokens of a running service (SIGHUP does this for
/// `aobake serve`).
#[derive(Debug, Clone)]
pub struct Reloader(Option<Arc<Auth>>);

impl Reloader {
    pub fn reload(&self) {
        if let Some(auth) = &self.0 {
            match auth.reload() {
                Ok(n) => tracing::info!(tokens = n, "reloaded the bearer tokens"),
                Err(e) => tracing::error!(error = %e, "token reload failed; the old tokens stay"),
            }
        }
    }
}

/// Serves on `listener` until `shutdown` resolves, then shuts down gracefully: stops accepting
/// connections and jobs (queued jobs stay queued in the store), lets running jobs finish within the grace
/// period, gives those still running back to the queue, drops the connections still open after the grace
/// (see [`conn`]), and returns once the workers have stopped.
pub async fn serve(
    listener: TcpListener,
    config: ServiceConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
    on_ready: impl FnOnce(SocketAddr, Reloader),
) -> Result<(), ServiceError> {
    let Built { app, state } = build(&config).await?;
    let addr = listener.local_addr().map_err(ServiceError::Serve)?;
    if state.auth.is_none() {
        if addr.ip().is_loopback() {
            tracing::warn!(%addr, "no --auth-tokens: the API is unauthenticated (loopback only)");
        } else {
            tracing::warn!(%addr, "no --auth-tokens: the API is unauthenticated and reachable from the network");
        }
    }
    if !config.decoder.is_isolated() {
        tracing::warn!(
            "models are decoded in this process: a hostile model can take the service down"
        );
    }
    if let Err(e) = state.pool.tend().await {
        tracing::error!(error = %e, "the job store does not answer");
    }
    tracing::info!(
        %addr,
        node = state.pool.node(),
        role = config.role.name(),
        queue = %state.pool.store().describe,
        blobs = %state.pool.store().blobs.describe,
        workers = state.pool.live_workers(),
        devices = ?state.pool.devices().iter().map(|d| d.name.clone()).collect::<Vec<_>>(),
        isolated_decoding = config.decoder.is_isolated(),
        "listening"
    );
    on_ready(addr, Reloader(state.auth.clone()));
    let housekeeping = tokio::spawn(housekeeping(
        state.clone(),
        config.result_ttl,
        config.max_result_bytes,
    ));
    let listening = tokio::spawn(listen(state.clone()));

    // The shutdown sequence runs beside the connections' drain: a synchronous bake holds its
    // connection until its job ends, so the grace timer cannot wait for the connections.
    let (drain_tx, drain_rx) = tokio::sync::watch::channel(false);
    // Some(whether running jobs were cancelled) once the jobs are over.
    let (jobs_tx, jobs_rx) = tokio::sync::watch::channel(None::<bool>);
    let pool = state.pool.clone();
    let grace = config.shutdown_grace;
    let sequence = tokio::spawn(async move {
        shutdown.await;
        tracing::info!(grace_s = grace.as_secs_f64(), "shutting down: no new jobs");
        pool.stop_accepting();
        let _ = drain_tx.send(true);
        let mut cancelled = false;
        if !pool::wait_idle(&pool, grace).await {
            tracing::warn!("grace period over: the running jobs go back to the queue");
            pool.release_running();
            cancelled = true;
            // Cancelled bakes stop at their next check; their handlers then answer 503.
            pool::wait_idle(&pool, Duration::from_secs(5)).await;
        }
        let _ = jobs_tx.send(Some(cancelled));
    });
    let limits = conn::ConnLimits {
        header_timeout: config.header_timeout,
        idle_timeout: config.idle_timeout,
        max_connections: conn::clamp_to_fd_limit(config.max_connections),
        shutdown_grace: config.shutdown_grace,
    };
    conn::serve(
        listener,
        app,
        limits,
        state.metrics.clone(),
        drain_rx,
        jobs_rx,
    )
    .await;
    let _ = sequence.await;
    housekeeping.abort();
    listening.abort();
    // Cancelled bakes stop at their next check; give them a bounded moment to do so.
    if !pool::wait_stopped(&state.pool, Duration::from_secs(10)).await {
        tracing::warn!("workers still busy after shutdown; exiting anyway");
    }
    let store = state.pool.store();
    if let Err(e) = store.unregister_node(state.pool.node()).await {
        tracing::warn!(error = %e, "cannot remove this node from the nodes table");
    }
    store.close().await;
    tracing::info!("stopped");
    Ok(())
}

/// `aobake serve`: binds, serves, and shuts down gracefully on SIGTERM or Ctrl-C; SIGHUP
/// re-reads the bearer tokens.
pub fn run(config: ServiceConfig) -> Result<(), ServiceError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        // The bakes run on the workers' own threads; the runtime only moves bytes, and one
        // thread does that for hundreds of requests a second without taking a core from them.
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(ServiceError::Runtime)?;
    runtime.block_on(async move {
        let listener =
            TcpListener::bind(config.listen)
                .await
                .map_err(|source| ServiceError::Bind {
                    addr: config.listen,
                    source,
                })?;
        // The handlers are installed before the address is announced: a signal that arrives
        // once a supervisor knows the service is up must not meet the default action (exit).
        let signals = Signals::install().map_err(ServiceError::Runtime)?;
        let (reload_tx, reload_rx) = tokio::sync::oneshot::channel::<Reloader>();
        let Signals {
            termination,
            hangup,
        } = signals;
        tokio::spawn(async move {
            if let Ok(reloader) = reload_rx.await {
                hangup(reloader).await;
            }
        });
        serve(listener, config, termination, move |addr, reloader| {
            // Scripts (the benchmark) read the bound address from stdout.
            println!("aobake serve: listening on http://{addr}");
            let _ = reload_tx.send(reloader);
        })
        .await
    })
}

type BoxFuture = std::pin::Pin<Box<dyn Future<Output = ()> + Send>>;

/// The process's signal handlers: a future that resolves on SIGTERM or Ctrl-C, and a loop
/// that reloads the tokens on each SIGHUP.
struct Signals {
    termination: BoxFuture,
    hangup: Box<dyn FnOnce(Reloader) -> BoxFuture + Send>,
}

impl Signals {
    #[cfg(unix)]
    fn install() -> std::io::Result<Signals> {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate())?;
        let mut hup = signal(SignalKind::hangup())?;
        Ok(Signals {
            termination: Box::pin(async move {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = tokio::signal::ctrl_c() => {}
                }
            }),
            hangup: Box::new(move |reloader: Reloader| -> BoxFuture {
                Box::pin(async move {
                    while hup.recv().await.is_some() {
                        reloader.reload();
                    }
                })
            }),
        })
    }

    #[cfg(not(unix))]
    fn install() -> std::io::Result<Signals> {
        Ok(Signals {
            termination: Box::pin(async {
                let _ = tokio::signal::ctrl_c().await;
            }),
            hangup: Box::new(|_reloader: Reloader| -> BoxFuture { Box::pin(async {}) }),
        })
    }
}

/// A service running on its own thread and runtime: for tests and embedding.
pub struct Server {
    pub addr: SocketAddr,
    reloader: Reloader,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<(), ServiceError>>>,
}

impl Server {
    /// Starts a service on `config.listen` (port 0 picks a free one) and returns once it
    /// accepts connections.
    pub fn start(config: ServiceConfig) -> Result<Server, ServiceError> {
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("aobake-service".into())
            .spawn(move || {
                let runtime = tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(2)
                    .enable_all()
                    .build()
                    .map_err(ServiceError::Runtime)?;
                runtime.block_on(async move {
                    let listener = TcpListener::bind(config.listen).await.map_err(|source| {
                        ServiceError::Bind {
                            addr: config.listen,
                            source,
                        }
                    })?;
                    let ready = ready_tx.clone();
                    serve(
                        listener,
                        config,
                        async move {
                            let _ = stop_rx.await;
                        },
                        move |addr, reloader| {
                            let _ = ready.send(Ok((addr, reloader)));
                        },
                    )
                    .await
                    .inspect_err(|e| {
                        let _ = ready_tx.send(Err(e.to_string()));
                    })
                })
            })
            .map_err(ServiceError::Runtime)?;
        match ready_rx.recv() {
            Ok(Ok((addr, reloader))) => Ok(Server {
                addr,
                reloader,
                stop: Some(stop_tx),
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(ServiceError::Config(e)),
            Err(_) => match thread.join() {
                Ok(Err(e)) => Err(e),
                _ => Err(ServiceError::Config("the service thread ended".into())),
            },
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    /// Re-reads the bearer tokens (what SIGHUP does).
    pub fn reload_tokens(&self) {
        self.reloader.reload();
    }

    /// Graceful shutdown, as on SIGTERM; returns when the service has stopped.
    pub fn shutdown(mut self) -> Result<(), ServiceError> {
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> Result<(), ServiceError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(ServiceError::Config("the service thread panicked".into())),
            None => Ok(()),
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.stop_and_join();
    }
}
