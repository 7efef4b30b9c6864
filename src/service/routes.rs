//! The endpoints of SPEC section 7. Each handler carries its OpenAPI description
//! (`#[utoipa::path]`); the router is built from the same annotations (utoipa-axum), so the
//! served document cannot list a route the server lacks or miss one it has.

use axum::body::Body;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::openapi::header::HeaderBuilder;
use utoipa::openapi::request_body::{RequestBody, RequestBodyBuilder};
use utoipa::openapi::response::{Response as DocResponse, ResponseBuilder};
use utoipa::openapi::schema::{
    AdditionalProperties, KnownFormat, Object, ObjectBuilder, Schema, SchemaFormat, Type,
};
use utoipa::openapi::{Content, ContentBuilder, OpenApi, Ref, RefOr, Required};
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use std::time::Duration;

use sha2::{Digest, Sha256};

use super::jobs::{JobView, Status, StoredSpec, TestHook};
use super::pool::{store_error, DeviceView, NodeView, Reservation};
use super::problem::{ApiError, Problem, PROBLEM_JSON};
use super::upload::{self, Sink, SlowBody, Upload};
use super::AppState;
use crate::io::{InputFormat, OutputFormat};
use crate::options::{BakeOptions, BakeParams, DeviceChoice};
use crate::store::{Blobs, Cancelled, Created, JobRow, NewJob, StoreError};

/// The query parameters of a submission that are not bake options.
#[allow(dead_code)]
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct SubmissionParams {
    /// The result's format (default `glb`), kept with the job: the result route answers in
    /// it, with its media type.
    output: Option<String>,
    /// The model's format. Needed for an `application/octet-stream` or multipart body whose
    /// first bytes do not show it (OBJ and XYZ text are recognised by their first line);
    /// when given, it overrides the `Content-Type`.
    format: Option<String>,
}

const OUTPUT_PARAM: &str = "output";
const HOOK_PARAM: &str = "test-hook";
/// The header that makes `POST /v1/jobs` idempotent (SPEC section 10).
pub const IDEMPOTENCY_KEY: &str = "idempotency-key";

/// The names `output` takes.
pub fn output_names() -> Vec<&'static str> {
    OutputFormat::ALL.iter().map(|f| f.name()).collect()
}

fn string_enum(names: Vec<&'static str>) -> Object {
    ObjectBuilder::new()
        .schema_type(Type::String)
        .enum_values(Some(names))
        .build()
}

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

/// The stores in `/readyz`.
#[derive(Debug, Serialize, ToSchema)]
pub struct StoreView {
    /// The job store (`sqlite://...` or `postgres://...`, without a password).
    pub queue: String,
    /// The blob store (a folder or `s3://bucket/prefix`).
    pub blobs: String,
    /// Why the job store did not answer, when it did not.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub queue_error: Option<String>,
    /// Why the blob store did not answer, when it did not.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blobs_error: Option<String>,
}

/// `/readyz`'s answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct Ready {
    /// Whether this node accepts jobs, both stores answer and a worker of the fleet is up.
    pub ready: bool,
    /// This node's id.
    pub node: String,
    /// The fleet's devices, with their live workers.
    pub devices: Vec<DeviceView>,
    /// The live nodes (this one first) and their devices.
    pub nodes: Vec<NodeView>,
    /// The job store's queue (every node sees the same).
    pub queue: QueueView,
    pub store: StoreView,
}

/// What a submission asks for, from its headers and query alone. The bake options are read
/// by axum's `Query` into [`BakeParams`], the struct the CLI's flags are; a name that is
/// neither one of them nor the service's own is refused, as the CLI refuses an unknown flag.
struct Submission {
    upload: Upload,
    output_format: OutputFormat,
    options: BakeOptions,
    hook: TestHook,
    /// The bake options as sent, sorted by name: what the job's row keeps.
    option_pairs: Vec<(String, String)>,
}

fn parse_submission(
    state: &AppState,
    headers: &HeaderMap,
    uri: &Uri,
) -> Result<Submission, ApiError> {
    let bad_query = |e: QueryRejection| ApiError::BadOption(e.body_text());
    let Query(pairs) = Query::<Vec<(String, String)>>::try_from_uri(uri).map_err(bad_query)?;
    let mut output_format = OutputFormat::Glb;
    let mut input_format = None;
    let mut hook = TestHook::None;
    let mut option_pairs = Vec::new();
    let known = BakeParams::names();
    for (k, v) in &pairs {
        match k.as_str() {
            OUTPUT_PARAM => {
                output_format = OutputFormat::from_name(v).ok_or_else(|| {
                    ApiError::BadOption(format!(
                        "output: {v:?} is not one of {}",
                        output_names().join(", ")
                    ))
                })?
            }
            upload::FORMAT_PARAM => {
                input_format = Some(upload::format_from_name(v).ok_or_else(|| {
                    ApiError::BadOption(format!(
                        "format: {v:?} is not one of {}",
                        upload::format_names().join(", ")
                    ))
                })?)
            }
            // Without `test_hooks` the name is unknown like any other.
            HOOK_PARAM if state.test_hooks => {
                hook = TestHook::from_name(v)
                    .ok_or_else(|| ApiError::BadOption(format!("test-hook: {v:?}")))?
            }
            name if known.contains(&name.replace('_', "-")) => {
                option_pairs.push((k.clone(), v.clone()))
            }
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
    let upload = upload::upload_kind(headers, input_format)?;
    option_pairs.sort();
    Ok(Submission {
        upload,
        output_format,
        options,
        hook,
        option_pairs,
    })
}

/// A submission whose model is in the blob store, ready to queue.
struct Received {
    job: NewJob,
    choice: DeviceChoice,
    hook: TestHook,
    reservation: Reservation,
}

/// A job from a submission: checked, its body streamed into the blob store under a byte
/// reservation.
///
/// A refusal found before the body is read still reads (and discards) the body first: a
/// client still sending when the server answers and closes gets a broken pipe instead of the
/// answer. Only a declared oversize body is refused unread.
async fn new_job(
    state: &AppState,
    headers: &HeaderMap,
    uri: &Uri,
    body: Body,
) -> Result<Received, ApiError> {
    let declared = upload::declared_length(headers);
    if declared.is_some_and(|n| n > state.max_body as u64) {
        return Err(upload::too_large(state.max_body));
    }
    // Nothing is reserved up front (the queue's capacity and the workers are still checked):
    // the body's bytes are charged as they arrive.
    let admitted = match parse_submission(state, headers, uri)
        .and_then(|sub| Ok((sub, idempotency_key(headers)?)))
    {
        Ok((sub, key)) => state
            .pool
            .reserve(0, sub.options.device)
            .await
            .map(|r| (sub, key, r)),
        Err(e) => Err(e),
    };
    let (sub, idempotency_key, mut reservation) = match admitted {
        Ok(a) => a,
        Err(e) => {
            SlowBody::new(body, state).drain(state.max_body).await;
            return Err(e);
        }
    };
    let id = Uuid::new_v4();
    let input_key = Blobs::input_key(id);
    let writer = match state.pool.store().blobs.writer(&input_key).await {
        Ok(w) => w,
        Err(e) => {
            SlowBody::new(body, state).drain(state.max_body).await;
            return Err(store_error(e));
        }
    };
    let mut sink = Sink::new(writer);
    let received = upload::receive(
        body,
        state,
        sub.upload,
        state.max_body,
        &mut reservation,
        &mut sink,
    )
    .await;
    let input_format = match received {
        Ok(f) => f,
        Err(e) => {
            sink.abort().await;
            return Err(e);
        }
    };
    let input_len = sink.len();
    let digest = sink.finish().await?;
    let spec = StoredSpec {
        input: input_format.name().to_string(),
        output: sub.output_format.name().to_string(),
        options: sub.option_pairs,
        hook: sub.hook.name().map(String::from),
    }
    .to_json();
    let request_hash = request_hash(&digest, &spec);
    Ok(Received {
        job: NewJob {
            id,
            spec,
            device: sub.options.device.name(),
            input_key,
            input_len,
            request_hash,
            idempotency_key,
        },
        choice: sub.options.device,
        hook: sub.hook,
        reservation,
    })
}

/// The `Idempotency-Key` header: printable ASCII, at most 255 bytes.
fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = headers.get(IDEMPOTENCY_KEY) else {
        return Ok(None);
    };
    match v.to_str() {
        Ok(k) if !k.is_empty() && k.len() <= 255 => Ok(Some(k.to_string())),
        _ => Err(ApiError::BadRequest(
            "Idempotency-Key must be 1 to 255 printable ASCII characters".into(),
        )),
    }
}

/// The hash that says two requests are the same: the model's bytes and what is done to them.
fn request_hash(input_sha256: &[u8; 32], spec: &str) -> String {
    let mut h = Sha256::new();
    h.update(input_sha256);
    h.update(spec.as_bytes());
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Queues a received job, or answers it from an earlier job with the same request (a
/// finished result is reused; the same Idempotency-Key and request give the same job).
/// The job's id, and whether it is a new queued job.
async fn enqueue(state: &AppState, received: Received) -> Result<(Uuid, bool), ApiError> {
    let Received {
        job,
        choice,
        hook,
        reservation,
    } = received;
    let store = state.pool.store();
    if state.reuse_results && hook == TestHook::None && job.idempotency_key.is_none() {
        if let Some(id) = reuse(state, &job).await? {
            return Ok((id, false));
        }
    }
    match state.pool.submit(&job, choice, reservation).await {
        Ok(Created::New(id)) => Ok((id, true)),
        Ok(Created::Existing(id)) => {
            let _ = store.blobs.delete(&job.input_key).await;
            Ok((id, false))
        }
        Ok(Created::KeyReused(id)) => {
            let _ = store.blobs.delete(&job.input_key).await;
            Err(ApiError::IdempotencyKeyReused(format!(
                "this Idempotency-Key was used for job {id}, with another body or other options"
            )))
        }
        Err(e) => {
            let _ = store.blobs.delete(&job.input_key).await;
            Err(e)
        }
    }
}

/// A new job answered by an earlier job's result: the same input bytes and options give the
/// same bytes out (the bake is deterministic on one build), so the result is copied and the
/// report says `reused_from`.
async fn reuse(state: &AppState, job: &NewJob) -> Result<Option<Uuid>, ApiError> {
    let store = state.pool.store();
    let Some(earlier) = store
        .reusable(&job.request_hash)
        .await
        .map_err(store_error)?
    else {
        return Ok(None);
    };
    let (Some(from), Some(report)) = (&earlier.result_key, &earlier.report) else {
        return Ok(None);
    };
    let key = Blobs::result_key(job.id, 0);
    if store.blobs.copy(from, &key).await.is_err() {
        // Expired meanwhile: bake it again.
        return Ok(None);
    }
    let mut report: serde_json::Value =
        serde_json::from_str(report).unwrap_or(serde_json::Value::Null);
    if let Some(obj) = report.as_object_mut() {
        obj.insert("reused_from".into(), earlier.id.to_string().into());
    }
    let created = store
        .create_finished(job, &key, earlier.result_len, &report.to_string())
        .await;
    let _ = store.blobs.delete(&job.input_key).await;
    if let Err(e) = created {
        let _ = store.blobs.delete(&key).await;
        return Err(store_error(e));
    }
    state.metrics.reused();
    Ok(Some(job.id))
}

fn parse_id(id: &str) -> Result<Uuid, ApiError> {
    Uuid::parse_str(id).map_err(|_| ApiError::JobNotFound(id.to_string()))
}

async fn find(state: &AppState, id: &str) -> Result<JobRow, ApiError> {
    let uuid = parse_id(id)?;
    state
        .pool
        .store()
        .get(uuid)
        .await
        .map_err(store_error)?
        .ok_or_else(|| ApiError::JobNotFound(id.to_string()))
}

/// A succeeded job's result, streamed from the blob store; the state of one that has none.
async fn result_of(
    state: &AppState,
    row: &JobRow,
    headers: &HeaderMap,
) -> Result<Response, ApiError> {
    let (Status::Succeeded, Some(key)) = (row.status, &row.result_key) else {
        return Err(ApiError::NotDone(row.status.as_str()));
    };
    let spec = StoredSpec::resolve(&row.spec)?;
    let (len, chunks) = state
        .pool
        .store()
        .blobs
        .stream(key)
        .await
        .map_err(|e| match e {
            StoreError::Blob(object_store::Error::NotFound { .. }) => {
                ApiError::JobNotFound(format!("{} (its result expired)", row.id))
            }
            other => store_error(other),
        })?;
    Ok((
        [
            (
                header::CONTENT_TYPE,
                asset_type(headers, spec.output_format).to_string(),
            ),
            (header::CONTENT_LENGTH, len.to_string()),
        ],
        Body::from_stream(chunks),
    )
        .into_response())
}

/// The media type an asset is sent with: its format's, unless the request's `Accept` names
/// `application/octet-stream` and no range covering the format's type (a client may ask for
/// bytes whatever the format).
fn asset_type(headers: &HeaderMap, format: OutputFormat) -> &'static str {
    let own = format.media_type();
    let Some(accept) = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()) else {
        return own;
    };
    let top = own.split('/').next().unwrap_or("");
    let ranges: Vec<&str> = accept
        .split(',')
        .map(|r| r.split(';').next().unwrap_or("").trim())
        .collect();
    let covers = |r: &&str| {
        r.eq_ignore_ascii_case(own)
            || *r == "*/*"
            || r.strip_suffix("/*")
                .is_some_and(|t| t.eq_ignore_ascii_case(top))
    };
    let bytes = |r: &&str| r.eq_ignore_ascii_case(upload::OCTET_STREAM);
    if !ranges.iter().any(covers) && ranges.iter().any(bytes) {
        upload::OCTET_STREAM
    } else {
        own
    }
}

/// Submit a bake job.
#[utoipa::path(
    post,
    path = "/v1/jobs",
    tag = "jobs",
    params(BakeParams, SubmissionParams),
    // The body (the model) is described by `complete_document`, from the media types read.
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
    let received = new_job(&state, &headers, &uri, body).await?;
    let (id, new) = enqueue(&state, received).await?;
    // A new job was queued when it was accepted (a worker may hold it already); a job named
    // by its Idempotency-Key (or reused) is where it is now.
    let status = match new {
        true => Status::Queued,
        false => state
            .pool
            .store()
            .get(id)
            .await
            .map_err(store_error)?
            .map_or(Status::Queued, |row| row.status),
    };
    let location = HeaderValue::from_str(&format!("/v1/jobs/{id}"))
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    let mut resp = (StatusCode::ACCEPTED, Json(JobCreated { id, status })).into_response();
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
    Ok(Json(JobView::of(&find(&state, &id).await?)))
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
    let row = find(&state, &id).await?;
    if row.status.is_finished() {
        state
            .pool
            .store()
            .delete(row.id)
            .await
            .map_err(store_error)?;
        return Ok(StatusCode::NO_CONTENT.into_response());
    }
    let code = match state.pool.cancel(row.id).await? {
        Cancelled::Requested => StatusCode::ACCEPTED,
        _ => StatusCode::OK,
    };
    let row = find(&state, &id).await?;
    Ok((code, Json(JobView::of(&row))).into_response())
}

/// A succeeded job's baked asset.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/result",
    tag = "jobs",
    params(("id" = String, Path, description = "The job id (UUID)")),
    responses(
        // Its media types: `complete_document`, from the output formats.
        (status = 200, description = "The baked asset, with the media type of the job's `output` format (`application/octet-stream` when the request's `Accept` names that and not the format's type)"),
        (status = 401, description = "Missing or unknown bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job (or its result expired)", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Not done: queued, running, failed or cancelled", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn get_result(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let row = find(&state, &id).await?;
    result_of(&state, &row, &headers).await
}

/// Cancels the job of a synchronous bake whose client went away (the handler future is
/// dropped): nobody would fetch its result.
struct CancelOnDrop {
    state: AppState,
    job: Option<Uuid>,
}

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        if let Some(id) = self.job.take() {
            let pool = self.state.pool.clone();
            tokio::spawn(async move {
                if let Err(e) = pool.cancel(id).await {
                    tracing::warn!(job = %id, error = %e, "cannot cancel an abandoned synchronous job");
                }
            });
        }
    }
}

/// Waits until job `id` ends: woken when a worker of this node finishes it or (PostgreSQL)
/// a NOTIFY says another node's did, and looking at the store five times a second meanwhile. `None` when
/// this node stops accepting while the job still waits in the queue.
async fn wait_finished(state: &AppState, id: Uuid) -> Result<Option<JobRow>, ApiError> {
    let mut finished = state.pool.finished();
    loop {
        if let Some(row) = state.pool.store().get(id).await.map_err(store_error)? {
            if row.status.is_finished() {
                return Ok(Some(row));
            }
            if row.status == Status::Queued && !state.pool.accepting() {
                return Ok(None);
            }
        } else {
            return Err(ApiError::JobNotFound(id.to_string()));
        }
        let deadline = tokio::time::Instant::now() + Duration::from_millis(200);
        loop {
            match tokio::time::timeout_at(deadline, finished.recv()).await {
                Ok(Ok(done)) if done != id => continue,
                _ => break,
            }
        }
    }
}

/// Bake synchronously: the same queue (and 429) as `/v1/jobs`, the asset as the response.
#[utoipa::path(
    post,
    path = "/v1/bake",
    tag = "jobs",
    params(BakeParams, SubmissionParams),
    // The body (the model) is described by `complete_document`, from the media types read.
    responses(
        // Its media types: `complete_document`, from the output formats.
        (status = 200, description = "The baked asset, with the media type of the job's `output` format (`application/octet-stream` when the request's `Accept` names that and not the format's type)"),
        (status = 400, description = "Bad option", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown bearer token", body = Problem, content_type = "application/problem+json"),
        (status = 408, description = "The body came too slowly", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body or point count over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Unknown format", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "The model cannot be read or is invalid", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds"))),
        (status = 409, description = "The job was cancelled (`DELETE /v1/jobs/{id}`) before it finished", body = Problem, content_type = "application/problem+json"),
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
    let received = new_job(&state, &headers, &uri, body).await?;
    let keyed = received.job.idempotency_key.is_some();
    let (id, new) = enqueue(&state, received).await?;
    // Only a job this request made, and that no retry can name, is cancelled when its client
    // goes away.
    let guard = CancelOnDrop {
        state: state.clone(),
        job: (new && !keyed).then_some(id),
    };
    let row = wait_finished(&state, id).await;
    let row = match row {
        Ok(Some(row)) => row,
        // Shutting down before a worker took it: the guard cancels it.
        Ok(None) => return Err(ApiError::ShuttingDown),
        Err(e) => return Err(e),
    };
    let mut guard = guard;
    guard.job = None;
    let recorded = || {
        row.error
            .as_deref()
            .and_then(|e| serde_json::from_str::<Problem>(e).ok())
            .map(ApiError::Recorded)
    };
    match row.status {
        Status::Succeeded => result_of(&state, &row, &headers).await,
        // Cancelled by the service (its problem is recorded), or by a client's DELETE.
        Status::Cancelled => Err(recorded().unwrap_or(ApiError::Cancelled(id.to_string()))),
        _ => Err(recorded().unwrap_or_else(|| ApiError::Internal("the job failed".into()))),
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
    let store = state.pool.store();
    let database = store.ping().await.err().map(|e| e.to_string());
    let blobs = store.blobs.ping().await.err().map(|e| e.to_string());
    let depth = store.depth().await.unwrap_or_default();
    let devices = state.pool.devices();
    let ready = state.pool.accepting()
        && database.is_none()
        && blobs.is_none()
        && devices.iter().any(|d| d.workers > 0);
    let body = Ready {
        ready,
        node: state.pool.node().to_string(),
        devices,
        nodes: state.pool.nodes(),
        queue: QueueView {
            queued: depth.queued as usize,
            running: depth.running as usize,
            capacity: state.pool.capacity(),
        },
        store: StoreView {
            queue: store.describe.clone(),
            blobs: store.blobs.describe.clone(),
            queue_error: database,
            blobs_error: blobs,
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
    // The store's gauges as of this scrape, not of the last upkeep.
    if let Ok(depth) = state.pool.store().depth().await {
        state.metrics.set_queue_depth(depth.queued as usize);
        state.metrics.set_running(depth.running as usize);
    }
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

/// A binary string: what generators turn into a file (`File` in openapi-python-client).
fn binary() -> Object {
    ObjectBuilder::new()
        .schema_type(Type::String)
        .format(Some(SchemaFormat::KnownFormat(KnownFormat::Binary)))
        .build()
}

/// A model of this format in a body: a binary string, but glTF JSON a JSON object (a `+json`
/// type is JSON to generators: openapi-python-client sends it with `json=`).
fn model_content(format: InputFormat) -> Content {
    let schema = match format {
        // Free-form: openapi-typescript types a bare object `Record<string, never>`.
        InputFormat::Gltf => ObjectBuilder::new()
            .schema_type(Type::Object)
            .additional_properties(Some(AdditionalProperties::FreeForm(true)))
            .description(Some(
                "A glTF JSON document, its buffers as data URIs (the service fetches nothing)",
            ))
            .build(),
        _ => binary(),
    };
    ContentBuilder::new().schema(Some(schema)).build()
}

/// The model body of the submission routes: each model media type, and
/// `application/octet-stream` and `multipart/form-data` (one `file` part) for clients that
/// send files only so; every one a binary string.
fn model_body() -> RequestBody {
    let raw = || ContentBuilder::new().schema(Some(binary())).build();
    let mut body = RequestBodyBuilder::new()
        .description(Some(
            "The model. Its format: the `format` query parameter when given, else the \
             `Content-Type` when that is a model type, else (`application/octet-stream`, or the \
             multipart part's own type or file name) recognised from its first bytes.",
        ))
        .required(Some(Required::True));
    for (media, format) in upload::MODEL_TYPES {
        body = body.content(media, model_content(format));
    }
    let multipart = ObjectBuilder::new()
        .property(upload::FILE_PART, binary())
        .required(upload::FILE_PART)
        .build();
    body.content(upload::OCTET_STREAM, raw())
        .content(
            upload::MULTIPART,
            ContentBuilder::new().schema(Some(multipart)).build(),
        )
        .build()
}

/// An asset response: `application/octet-stream` first (generators read the first type they
/// know: that one as bytes, while a `+json` type would be parsed as JSON), then the output
/// formats' media types; each a binary string.
fn describe_assets(ok: &mut DocResponse) {
    let binary = || RefOr::T(ContentBuilder::new().schema(Some(binary())).build());
    ok.content.clear();
    ok.content
        .insert(upload::OCTET_STREAM.to_string(), binary());
    for name in output_names() {
        if let Some(format) = OutputFormat::from_name(name) {
            ok.content
                .entry(format.media_type().to_string())
                .or_insert_with(binary);
        }
    }
}

/// Completes the document with what the annotations cannot take from the code's own
/// tables: the model bodies of the submission routes ([`model_body`]), the assets' media types
/// of the result routes, and on every operation the 405 its path answers for a method it
/// lacks ([`method_not_allowed`]). Generated clients need each: openapi-python-client
/// generates no function for a body without a schema, nor a `File` for one without
/// `format: binary`.
pub fn complete_document(api: &mut OpenApi) {
    for path in ["/v1/jobs", "/v1/bake"] {
        if let Some(op) = api.paths.paths.get_mut(path).and_then(|p| p.post.as_mut()) {
            op.request_body = Some(RefOr::T(model_body()));
        }
    }
    // The choices of `output` and `format`, from the formats the code knows.
    for item in api.paths.paths.values_mut() {
        let params = item
            .post
            .iter_mut()
            .flat_map(|op| op.parameters.iter_mut().flatten());
        for param in params {
            if let RefOr::T(param) = param {
                let names = match param.name.as_str() {
                    OUTPUT_PARAM => output_names(),
                    upload::FORMAT_PARAM => upload::format_names(),
                    _ => continue,
                };
                param.schema = Some(RefOr::T(Schema::Object(string_enum(names))));
            }
        }
    }
    for (path, item) in api.paths.paths.iter_mut() {
        let op = match path.as_str() {
            "/v1/bake" => item.post.as_mut(),
            "/v1/jobs/{id}/result" => item.get.as_mut(),
            _ => None,
        };
        if let Some(RefOr::T(ok)) = op.and_then(|op| op.responses.responses.get_mut("200")) {
            describe_assets(ok);
        }
    }
    let not_allowed = ResponseBuilder::new()
        .description("The path has no such method")
        .header(
            "Allow",
            HeaderBuilder::new()
                .schema(Some(ObjectBuilder::new().schema_type(Type::String).build()))
                .description(Some("The methods the path has"))
                .build(),
        )
        .content(
            PROBLEM_JSON,
            ContentBuilder::new()
                .schema(Some(Ref::from_schema_name("Problem")))
                .build(),
        )
        .build();
    for item in api.paths.paths.values_mut() {
        let ops = [
            &mut item.get,
            &mut item.put,
            &mut item.post,
            &mut item.delete,
            &mut item.patch,
        ];
        for op in ops.into_iter().flatten() {
            op.responses
                .responses
                .entry("405".to_string())
                .or_insert_with(|| RefOr::T(not_allowed.clone()));
        }
    }
}
