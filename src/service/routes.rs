//! The endpoints of SPEC section 7. Each handler carries its OpenAPI description
//! (`#[utoipa::path]`); the router is built from the same annotations (utoipa-axum), so the
//! served document cannot list a route the server lacks or miss one it has.

use std::sync::Arc;

use axum::body::{Body, Bytes};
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

use super::jobs::{Job, JobSpec, JobView, Status, TestHook};
use super::pool::{DeviceView, Reservation};
use super::problem::{ApiError, Problem, PROBLEM_JSON};
use super::upload::{self, SlowBody, Upload};
use super::AppState;
use crate::io::{InputFormat, OutputFormat};
use crate::options::{BakeOptions, BakeParams};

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

/// `/readyz`'s answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct Ready {
    /// Whether a worker is up and the service accepts jobs.
    pub ready: bool,
    pub devices: Vec<DeviceView>,
    pub queue: QueueView,
}

/// What a submission asks for, from its headers and query alone. The bake options are read
/// by axum's `Query` into [`BakeParams`], the struct the CLI's flags are; a name that is
/// neither one of them nor the service's own is refused, as the CLI refuses an unknown flag.
fn parse_submission(
    state: &AppState,
    headers: &HeaderMap,
    uri: &Uri,
) -> Result<(Upload, OutputFormat, BakeOptions, TestHook), ApiError> {
    let bad_query = |e: QueryRejection| ApiError::BadOption(e.body_text());
    let Query(pairs) = Query::<Vec<(String, String)>>::try_from_uri(uri).map_err(bad_query)?;
    let mut output_format = OutputFormat::Glb;
    let mut input_format = None;
    let mut hook = TestHook::None;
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
    let upload = upload::upload_kind(headers, input_format)?;
    Ok((upload, output_format, options, hook))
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
    let declared = upload::declared_length(headers);
    if declared.is_some_and(|n| n > state.max_body as u64) {
        return Err(upload::too_large(state.max_body));
    }
    // Nothing is reserved up front (the queue's capacity and the workers are still checked):
    // the body's bytes are charged as they arrive.
    let admitted = parse_submission(state, headers, uri).and_then(|parsed| {
        let reservation = state.pool.reserve(0, parsed.2.device)?;
        Ok((parsed, reservation))
    });
    let ((upload, output_format, options, hook), mut reservation) = match admitted {
        Ok(a) => a,
        Err(e) => {
            SlowBody::new(body, state).drain(state.max_body).await;
            return Err(e);
        }
    };
    let (input_format, input) = upload::receive(
        body,
        state,
        declared,
        upload,
        state.max_body,
        &mut reservation,
    )
    .await?;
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

fn asset_response(headers: &HeaderMap, bytes: Bytes, format: OutputFormat) -> Response {
    ([(header::CONTENT_TYPE, asset_type(headers, format))], bytes).into_response()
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
    let (bytes, format) = find(&state, &id)?.result()?;
    Ok(asset_response(&headers, bytes, format))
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
            Ok(asset_response(&headers, bytes, format))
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
