//! The endpoints of SPEC section 7. Each handler carries its OpenAPI description
//! (`#[utoipa::path]`); the router is built from the same annotations (utoipa-axum), so the
//! served document cannot list a route the server lacks or miss one it has.

use std::future::poll_fn;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use axum::body::{Body, Bytes, HttpBody};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use super::jobs::{Job, JobSpec, JobView, Status, TestHook};
use super::metrics::ConnOutcome;
use super::pool::{DeviceView, Reservation};
use super::problem::{ApiError, Problem};
use super::AppState;
use crate::io::{InputFormat, OutputFormat};
use crate::options::{BakeOptions, BakeParams};

pub const GLB: &str = "model/gltf-binary";
pub const GLTF: &str = "model/gltf+json";
pub const USDA: &str = "model/vnd.usda";
pub const USDC: &str = "model/vnd.usdc";
pub const USDZ: &str = "model/vnd.usdz+zip";
pub const LAS: &str = "application/vnd.las";
pub const LAZ: &str = "application/vnd.laszip";
pub const E57: &str = "application/e57";
/// Every input media type, for error messages.
const INPUT_TYPES: &str = "model/gltf-binary, model/gltf+json, application/x-ply, model/obj, \
     text/plain, model/vnd.usda, model/vnd.usdc, model/vnd.usdz+zip, model/vnd.usd, \
     application/vnd.las, application/vnd.laszip or application/e57";

/// The query parameters of a submission that are not bake options.
#[allow(dead_code)]
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct OutputParams {
    /// The result's format: `glb` (default, `model/gltf-binary`), `gltf` (`model/gltf+json`,
    /// buffer embedded), `ply` (`application/x-ply`), `usda` (`model/vnd.usda`) or `usdz`
    /// (`model/vnd.usdz+zip`). Kept with the job: the result route answers in it.
    output: Option<String>,
}

const OUTPUT_PARAM: &str = "output";
const HOOK_PARAM: &str = "test-hook";

/// `POST /v1/jobs`'s answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobCreated {
    #[schema(value_type = String, format = "uuid")]
    pub id: Uuid,
    pub status: Status,
}

/// `/livez`'s answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct Alive {
    /// Always `ok`.
    pub status: String,
}

/// The queue in `/readyz`.
#[derive(Debug, Serialize, ToSchema)]
pub struct QueueView {
    pub queued: usize,
    pub running: usize,
    pub capacity: usize,
}

/// `/readyz`'s answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct Ready {
    /// Whether a worker is up and the service accepts jobs.
    pub ready: bool,
    pub devices: Vec<DeviceView>,
    pub queue: QueueView,
}

/// The input format named by a request's `Content-Type` (parameters such as `charset` ignored).
fn input_format(headers: &HeaderMap) -> Result<InputFormat, ApiError> {
    let raw = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .ok_or_else(|| {
            ApiError::UnsupportedFormat(format!(
                "no Content-Type: name the model's format ({INPUT_TYPES})"
            ))
        })?;
    let media = raw
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    match media.as_str() {
        GLB => Ok(InputFormat::Glb),
        GLTF => Ok(InputFormat::Gltf),
        "application/x-ply" | "application/ply" => Ok(InputFormat::Ply),
        "model/obj" => Ok(InputFormat::Obj),
        "text/plain" => Ok(InputFormat::Xyz),
        USDA => Ok(InputFormat::Usda),
        USDC => Ok(InputFormat::Usdc),
        USDZ => Ok(InputFormat::Usdz),
        "model/vnd.usd" => Ok(InputFormat::Usd),
        LAS | LAZ => Ok(InputFormat::Las),
        E57 | "application/vnd.e57" => Ok(InputFormat::E57),
        _ => Err(ApiError::UnsupportedFormat(format!(
            "unsupported Content-Type {media:?} (expected {INPUT_TYPES})"
        ))),
    }
}

fn declared_length(headers: &HeaderMap) -> Option<u64> {
    headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
}

fn too_large(max: usize) -> ApiError {
    ApiError::TooLarge(format!("the model exceeds the limit of {max} bytes"))
}

/// How slowly a request body may come (SPEC section 10: body timeouts).
#[derive(Debug, Clone, Copy)]
pub struct BodyLimits {
    /// The longest pause between two frames, and the time a body has before `min_rate`
    /// applies.
    pub timeout: Duration,
    /// Bytes a second a body must average once `timeout` has passed; 0: none.
    pub min_rate: u64,
}

/// A request body read frame by frame under [`BodyLimits`]: a frame must come within
/// `timeout` of the previous one, and by `timeout + n / min_rate` after the start at least
/// `n` bytes must have come. The pause bound alone (what a per-frame timeout such as
/// tower-http's `TimeoutBody` gives) lets a client trickle a byte just inside it forever; the
/// rate bound ends that, and `timeout` keeps slow starts and small bodies from being cut.
struct SlowBody<'a> {
    body: Body,
    limits: BodyLimits,
    state: &'a AppState,
    start: tokio::time::Instant,
    last: tokio::time::Instant,
    received: u64,
}

impl<'a> SlowBody<'a> {
    fn new(body: Body, state: &'a AppState) -> SlowBody<'a> {
        let now = tokio::time::Instant::now();
        SlowBody {
            body,
            limits: state.body,
            state,
            start: now,
            last: now,
            received: 0,
        }
    }

    /// When the wait for the next frame ends.
    fn deadline(&self) -> tokio::time::Instant {
        let pause = self.last + self.limits.timeout;
        if self.limits.min_rate == 0 {
            return pause;
        }
        let earned = Duration::from_secs_f64(self.received as f64 / self.limits.min_rate as f64);
        pause.min(self.start + self.limits.timeout + earned)
    }

    /// The next data chunk; `None` at the end of the body.
    async fn next(&mut self) -> Result<Option<Bytes>, ApiError> {
        loop {
            let deadline = self.deadline();
            let frame = tokio::time::timeout_at(
                deadline,
                poll_fn(|cx| Pin::new(&mut self.body).poll_frame(cx)),
            )
            .await
            .map_err(|_| self.timed_out())?;
            let Some(frame) = frame else {
                return Ok(None);
            };
            let frame =
                frame.map_err(|e| ApiError::BadRequest(format!("cannot read the body: {e}")))?;
            self.last = tokio::time::Instant::now();
            if let Ok(data) = frame.into_data() {
                self.received += data.len() as u64;
                return Ok(Some(data));
            }
        }
    }

    fn timed_out(&self) -> ApiError {
        self.state.metrics.connection(ConnOutcome::BodyTimeout, 1);
        let secs = self.start.elapsed().as_secs_f64();
        ApiError::RequestTimeout(format!(
            "the request body came too slowly: {} bytes in {secs:.1} s (the limits: a pause of at \
             most {} s, and from then on at least {} bytes/s on average)",
            self.received,
            self.limits.timeout.as_secs_f64(),
            self.limits.min_rate
        ))
    }

    /// Reads and discards the rest of the body (at most `max` bytes, and no slower than the
    /// limits allow), so that a client still sending gets the answer rather than a broken
    /// pipe when the server closes.
    async fn drain(mut self, max: usize) {
        while let Ok(Some(_)) = self.next().await {
            if self.received > max as u64 {
                return;
            }
        }
    }
}

/// Reads the body up to `max` bytes, counting its bytes against the byte budget as they
/// arrive (never as declared: a client that declares 64 MiB and sends a byte a second holds
/// no budget it has not sent); past `max` is a 413, past the budget a 429, too slow a 408.
async fn read_body(
    body: Body,
    state: &AppState,
    declared: Option<u64>,
    max: usize,
    reservation: &mut Reservation,
) -> Result<Bytes, ApiError> {
    // The declared length is only a hint for the first allocation, bounded so that a
    // declared length alone does not take memory either.
    const FIRST_ALLOCATION: usize = 1 << 20;
    let mut body = SlowBody::new(body, state);
    let hint = declared.map_or(0, |n| usize::try_from(n).unwrap_or(usize::MAX));
    let mut buf = Vec::with_capacity(hint.min(max).min(FIRST_ALLOCATION));
    while let Some(data) = body.next().await? {
        if buf.len() + data.len() > max {
            body.drain(max).await;
            return Err(too_large(max));
        }
        if let Err(e) = reservation.grow(data.len()) {
            body.drain(max).await;
            return Err(e);
        }
        buf.extend_from_slice(&data);
    }
    Ok(Bytes::from(buf))
}

/// What a submission asks for, from its headers and query alone. The bake options are read
/// by axum's `Query` into [`BakeParams`], the struct the CLI's flags are; a name that is
/// neither one of them nor the service's own is refused, as the CLI refuses an unknown flag.
fn parse_submission(
    state: &AppState,
    headers: &HeaderMap,
    uri: &Uri,
) -> Result<(InputFormat, OutputFormat, BakeOptions, TestHook), ApiError> {
    let bad_query = |e: QueryRejection| ApiError::BadOption(e.body_text());
    let Query(pairs) = Query::<Vec<(String, String)>>::try_from_uri(uri).map_err(bad_query)?;
    let input_format = input_format(headers)?;
    let mut output_format = OutputFormat::Glb;
    let mut hook = TestHook::None;
    let known = BakeParams::names();
    for (k, v) in &pairs {
        match k.as_str() {
            OUTPUT_PARAM => {
                output_format = OutputFormat::from_name(v).ok_or_else(|| {
                    ApiError::BadOption(format!(
                        "output: {v:?} is not glb, gltf, ply, usda or usdz"
                    ))
                })?
            }
            // Without `test_hooks` the name is unknown like any other.
            HOOK_PARAM if state.test_hooks => {
                hook = match v.as_str() {
                    "panic" => TestHook::Panic,
                    "hold" => TestHook::Hold,
                    "pause" => TestHook::Pause,
                    "lose-gpu" => TestHook::LoseGpu,
                    _ => return Err(ApiError::BadOption(format!("test-hook: {v:?}"))),
                }
            }
            name if known.contains(&name.replace('_', "-")) => {}
            name => {
                return Err(ApiError::BadOption(format!(
                    "unknown option {name:?} (known: {})",
                    known.join(", ")
                )))
            }
        }
    }
    let Query(params) = Query::<BakeParams>::try_from_uri(uri).map_err(bad_query)?;
    let options = params
        .resolve()
        .map_err(|e| ApiError::BadOption(e.to_string()))?;
    if let Some(n) = options.points.filter(|&n| n > state.max_points) {
        return Err(ApiError::TooLarge(format!(
            "points={n} exceeds the limit of {} points",
            state.max_points
        )));
    }
    Ok((input_format, output_format, options, hook))
}

/// A job from a submission, checked and received under a byte reservation, ready to queue.
///
/// A refusal found before the body is read still reads (and discards) the body first: a
/// client still sending when the server answers and closes gets a broken pipe instead of the
/// answer. Only a declared oversize body is refused unread.
async fn new_job(
    state: &AppState,
    headers: &HeaderMap,
    uri: &Uri,
    body: Body,
) -> Result<(Arc<Job>, Reservation), ApiError> {
    let declared = declared_length(headers);
    if declared.is_some_and(|n| n > state.max_body as u64) {
        return Err(too_large(state.max_body));
    }
    // Nothing is reserved up front (the queue's capacity and the workers are still checked):
    // the body's bytes are charged as they arrive.
    let admitted = parse_submission(state, headers, uri).and_then(|parsed| {
        let reservation = state.pool.reserve(0, parsed.2.device)?;
        Ok((parsed, reservation))
    });
    let ((input_format, output_format, options, hook), mut reservation) = match admitted {
        Ok(a) => a,
        Err(e) => {
            SlowBody::new(body, state).drain(state.max_body).await;
            return Err(e);
        }
    };
    let input = read_body(body, state, declared, state.max_body, &mut reservation).await?;
    let job = Job::new(
        JobSpec {
            input_format,
            output_format,
            options,
            hook,
        },
        input,
    );
    Ok((job, reservation))
}

fn parse_id(id: &str) -> Result<Uuid, ApiError> {
    Uuid::parse_str(id).map_err(|_| ApiError::JobNotFound(id.to_string()))
}

fn find(state: &AppState, id: &str) -> Result<Arc<Job>, ApiError> {
    let uuid = parse_id(id)?;
    state
        .jobs
        .get(&uuid)
        .ok_or_else(|| ApiError::JobNotFound(id.to_string()))
}

fn asset_response(bytes: Bytes, format: OutputFormat) -> Response {
    ([(header::CONTENT_TYPE, format.media_type())], bytes).into_response()
}

/// Submit a bake job.
#[utoipa::path(
    post,
    path = "/v1/jobs",
    tag = "jobs",
    params(BakeParams, OutputParams),
    request_body(
        description = "The model; `Content-Type` names its format.",
        content(
            ("model/gltf-binary"), ("model/gltf+json"), ("application/x-ply"), ("model/obj"),
            ("text/plain"), ("model/vnd.usda"), ("model/vnd.usdc"), ("model/vnd.usdz+zip"),
            ("model/vnd.usd"), ("application/vnd.las"), ("application/vnd.laszip"),
            ("application/e57")
        )
    ),
    responses(
        (status = 202, description = "Queued; `Location` is the job's URL.", body = JobCreated,
            headers(("Location" = String, description = "/v1/jobs/{id}"))),
        (status = 400, description = "Bad option", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 408, description = "The body came too slowly", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body or point count over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Unknown format", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds"))),
        (status = 503, description = "No worker, or shutting down", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn create_job(
    State(state): State<AppState>,
    uri: Uri,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    let (job, reservation) = new_job(&state, &headers, &uri, body).await?;
    let id = job.id;
    state.jobs.insert(job.clone());
    if let Err(e) = state.pool.submit(job, reservation) {
        state.jobs.remove(&id);
        return Err(e);
    }
    let location = HeaderValue::from_str(&format!("/v1/jobs/{id}"))
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    let mut resp = (
        StatusCode::ACCEPTED,
        Json(JobCreated {
            id,
            status: Status::Queued,
        }),
    )
        .into_response();
    resp.headers_mut().insert(header::LOCATION, location);
    Ok(resp)
}

/// A job's status and progress.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "The job id (UUID)")),
    responses(
        (status = 200, description = "The job", body = JobView),
        (status = 401, description = "Missing or unknown bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job (or its result expired)", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn get_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(find(&state, &id)?.view()))
}

/// Cancel a job (queued or running), or delete a finished one and its result.
#[utoipa::path(
    delete,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "The job id (UUID)")),
    responses(
        (status = 200, description = "Was queued: now cancelled", body = JobView),
        (status = 202, description = "Running: cancel requested, it ends `cancelled` at the bake's next check", body = JobView),
        (status = 204, description = "Was finished: the job and its result are deleted"),
        (status = 401, description = "Missing or unknown bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn delete_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let job = find(&state, &id)?;
    match job.status() {
        Status::Queued | Status::Running => {
            state.pool.cancel(&job);
            let view = job.view();
            let code = if view.status == Status::Running {
                StatusCode::ACCEPTED
            } else {
                StatusCode::OK
            };
            Ok((code, Json(view)).into_response())
        }
        _ => {
            state.jobs.remove(&job.id);
            Ok(StatusCode::NO_CONTENT.into_response())
        }
    }
}

/// A succeeded job's baked asset.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/result",
    tag = "jobs",
    params(("id" = String, Path, description = "The job id (UUID)")),
    responses(
        (status = 200, description = "The baked asset", content(("model/gltf-binary"), ("model/gltf+json"), ("application/x-ply"), ("model/vnd.usda"), ("model/vnd.usdz+zip"))),
        (status = 401, description = "Missing or unknown bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job (or its result expired)", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Not done: queued, running, failed or cancelled", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn get_result(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let (bytes, format) = find(&state, &id)?.result()?;
    Ok(asset_response(bytes, format))
}

/// Cancels the job of a synchronous bake whose client went away (the handler future is
/// dropped): nobody would fetch its result.
struct CancelOnDrop {
    state: AppState,
    job: Option<Arc<Job>>,
}

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        if let Some(job) = self.job.take() {
            if !job.status().is_finished() {
                self.state.pool.cancel(&job);
            }
        }
    }
}

/// Bake synchronously: the same queue (and 429) as `/v1/jobs`, the asset as the response.
#[utoipa::path(
    post,
    path = "/v1/bake",
    tag = "jobs",
    params(BakeParams, OutputParams),
    request_body(
        description = "The model; `Content-Type` names its format.",
        content(
            ("model/gltf-binary"), ("model/gltf+json"), ("application/x-ply"), ("model/obj"),
            ("text/plain"), ("model/vnd.usda"), ("model/vnd.usdc"), ("model/vnd.usdz+zip"),
            ("model/vnd.usd"), ("application/vnd.las"), ("application/vnd.laszip"),
            ("application/e57")
        )
    ),
    responses(
        (status = 200, description = "The baked asset", content(("model/gltf-binary"), ("model/gltf+json"), ("application/x-ply"), ("model/vnd.usda"), ("model/vnd.usdz+zip"))),
        (status = 400, description = "Bad option", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 408, description = "The body came too slowly", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body or point count over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Unknown format", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "The model cannot be read or is invalid", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds"))),
        (status = 500, description = "The worker failed", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "No worker, or shutting down", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn bake_sync(
    State(state): State<AppState>,
    uri: Uri,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    let (job, reservation) = new_job(&state, &headers, &uri, body).await?;
    let mut status = job.subscribe();
    state.pool.submit(job.clone(), reservation)?;
    let guard = CancelOnDrop {
        state: state.clone(),
        job: Some(job.clone()),
    };
    // The sender lives in the job, which this handler holds: the wait ends with the job.
    let _ = status.wait_for(|s| s.is_finished()).await;
    drop(guard);
    match job.status() {
        Status::Succeeded => {
            let (bytes, format) = job.result()?;
            Ok(asset_response(bytes, format))
        }
        Status::Cancelled => Err(job.error().unwrap_or(ApiError::ShuttingDown)),
        _ => Err(job
            .error()
            .unwrap_or_else(|| ApiError::Internal("the job failed".into()))),
    }
}

/// Alive (the process answers).
#[utoipa::path(get, path = "/livez", tag = "ops",
    responses((status = 200, description = "Alive", body = Alive)))]
pub async fn livez() -> Json<Alive> {
    Json(Alive {
        status: "ok".into(),
    })
}

/// The same as `/livez`.
#[utoipa::path(get, path = "/healthz", tag = "ops",
    responses((status = 200, description = "Alive", body = Alive)))]
pub async fn healthz() -> Json<Alive> {
    livez().await
}

/// Ready: a worker is up and jobs are accepted. Lists the devices and their workers.
#[utoipa::path(get, path = "/readyz", tag = "ops",
    responses(
        (status = 200, description = "Ready", body = Ready),
        (status = 503, description = "No worker is up, or shutting down", body = Ready),
    ))]
pub async fn readyz(State(state): State<AppState>) -> Response {
    let devices = state.pool.devices();
    let (queued, running) = state.pool.depth();
    let ready = state.pool.accepting() && devices.iter().any(|d| d.workers > 0);
    let body = Ready {
        ready,
        devices,
        queue: QueueView {
            queued,
            running,
            capacity: state.pool.capacity(),
        },
    };
    let code = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (code, Json(body)).into_response()
}

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", tag = "ops",
    responses((status = 200, description = "Prometheus text", body = String,
        content_type = "text/plain; version=0.0.4")))]
pub async fn metrics(State(state): State<AppState>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        state.metrics.render(),
    )
        .into_response()
}

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "ops",
    responses((status = 200, description = "The OpenAPI 3.1 document", body = Object)))]
pub async fn openapi_json(State(state): State<AppState>) -> Response {
    (
        [(header::CONTENT_TYPE, "application/json")],
        state.openapi_json.as_str().to_owned(),
    )
        .into_response()
}

/// Any path no route matches.
pub async fn no_route(uri: axum::http::Uri) -> ApiError {
    ApiError::NoRoute(uri.path().to_string())
}

pub async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}
