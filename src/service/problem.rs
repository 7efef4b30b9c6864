//! Every error the HTTP API returns, as one enum that renders RFC 9457 `application/problem+json`
//! (SPEC section 7). A failed job keeps its [`ApiError`] so that its status shows the same problem
//! a synchronous bake would have answered with.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::ao::AoError;
use crate::io::IoError;
use crate::plan::{BakeError, OutOfCoreError};
use crate::sandbox::{refusal_class, DecodeError, RefusalClass};

/// The media type of every error body.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// An error of the API, with the HTTP status it maps to.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ApiError {
    /// A bake option (query parameter) with an unknown name or a bad value.
    #[error("{0}")]
    BadOption(String),
    /// A request the API cannot read (a broken body stream, a malformed id).
    #[error("{0}")]
    BadRequest(String),
    #[error("missing or unknown bearer token")]
    Unauthorized,
    #[error("no job {0}")]
    JobNotFound(String),
    /// No route matches the path: distinct from an unknown job, so clients (and the OpenAPI
    /// agreement test) can tell a wrong URL from an expired job.
    #[error("no route for {0}")]
    NoRoute(String),
    #[error("method not allowed")]
    MethodNotAllowed,
    /// The job's result is not there (yet, or at all): the job is in this state.
    #[error("job is {0}: no result")]
    NotDone(&'static str),
    #[error("{0}")]
    TooLarge(String),
    /// The request body came too slowly (a pause longer than the body timeout, or an average
    /// rate under the minimum): the connection is closed after the answer.
    #[error("{0}")]
    RequestTimeout(String),
    #[error("{0}")]
    UnsupportedFormat(String),
    /// A model that cannot be read or is invalid (NaN coordinates, out-of-range indices, ...).
    #[error("{0}")]
    Unprocessable(String),
    /// The queue (or the bytes of queued inputs) is at its limit: retry after this many seconds.
    #[error("the job queue is full")]
    QueueFull { retry_after_secs: u64 },
    /// No worker can run the job (none is up, or none is bound to the device asked for).
    #[error("{0}")]
    NoWorker(String),
    #[error("the service is shutting down")]
    ShuttingDown,
    /// A bug: a worker panicked or an invariant broke. The detail never carries user data.
    #[error("{0}")]
    Internal(String),
    /// A synchronous bake's job was cancelled by a `DELETE` before it finished.
    #[error("job {0} was cancelled before it finished")]
    Cancelled(String),
    /// The job store or the blob store does not answer.
    #[error("the job store is unavailable: {0}")]
    StoreUnavailable(String),
    /// An `Idempotency-Key` that names a job of another request.
    #[error("{0}")]
    IdempotencyKeyReused(String),
    /// A problem a job recorded (a failed job's, replayed by a synchronous bake that another
    /// node's worker ran).
    #[error("{}", .0.detail)]
    Recorded(Problem),
}

/// The RFC 9457 body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Problem {
    /// A URI naming the kind of problem (`urn:aobake:problem:...`; not meant to be fetched).
    #[serde(rename = "type")]
    pub kind: String,
    /// The kind, in words.
    pub title: String,
    /// The HTTP status.
    pub status: u16,
    /// This occurrence, in words.
    pub detail: String,
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadOption(_) | ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::JobNotFound(_) | ApiError::NoRoute(_) => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::NotDone(_) => StatusCode::CONFLICT,
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::RequestTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::UnsupportedFormat(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Unprocessable(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::QueueFull { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::NoWorker(_) | ApiError::ShuttingDown => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
            ApiError::Cancelled(_) => StatusCode::CONFLICT,
            ApiError::StoreUnavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::IdempotencyKeyReused(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Recorded(p) => {
                StatusCode::from_u16(p.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR)
            }
        }
    }

    fn slug(&self) -> &'static str {
        match self {
            ApiError::BadOption(_) => "bad-option",
            ApiError::BadRequest(_) => "bad-request",
            ApiError::Unauthorized => "unauthorized",
            ApiError::JobNotFound(_) => "job-not-found",
            ApiError::NoRoute(_) => "no-route",
            ApiError::MethodNotAllowed => "method-not-allowed",
            ApiError::NotDone(_) => "not-done",
            ApiError::TooLarge(_) => "too-large",
            ApiError::RequestTimeout(_) => "request-timeout",
            ApiError::UnsupportedFormat(_) => "unsupported-format",
            ApiError::Unprocessable(_) => "invalid-model",
            ApiError::QueueFull { .. } => "queue-full",
            ApiError::NoWorker(_) => "no-worker",
            ApiError::ShuttingDown => "shutting-down",
            ApiError::Internal(_) => "internal",
            ApiError::Cancelled(_) => "cancelled",
            ApiError::StoreUnavailable(_) => "store-unavailable",
            ApiError::IdempotencyKeyReused(_) => "idempotency-key-reused",
            ApiError::Recorded(_) => "recorded",
        }
    }

    pub fn problem(&self) -> Problem {
        if let ApiError::Recorded(p) = self {
            return p.clone();
        }
        let status = self.status();
        Problem {
            kind: format!("urn:aobake:problem:{}", self.slug()),
            title: status.canonical_reason().unwrap_or("Error").to_string(),
            status: status.as_u16(),
            detail: self.to_string(),
        }
    }
}

impl From<BakeError> for ApiError {
    fn from(e: BakeError) -> ApiError {
        let detail = e.to_string();
        match e {
            BakeError::BadOption(_) | BakeError::Ao(AoError::BadParameter(_)) => {
                ApiError::BadOption(detail)
            }
            BakeError::TooManyPoints { .. } => ApiError::TooLarge(detail),
            // A decode limit (io::DecodeLimits) refused the input before decoding it.
            BakeError::Io(IoError::TooManyPoints { .. } | IoError::OverBudget { .. }) => {
                ApiError::TooLarge(detail)
            }
            BakeError::Io(IoError::UnknownInputFormat(_)) => ApiError::UnsupportedFormat(detail),
            // Only a worker's own cancel flag makes a bake stop; the caller decides what a
            // cancelled job means, this is the fallback.
            BakeError::Ao(AoError::Cancelled) => ApiError::ShuttingDown,
            // Decoding, sampling and indexing fail only on what the model holds.
            BakeError::Io(ref io) => match refusal_class(io) {
                RefusalClass::TooLarge => ApiError::TooLarge(detail),
                RefusalClass::Invalid => ApiError::Unprocessable(detail),
            },
            BakeError::Sampling(_) | BakeError::Grid(_) => ApiError::Unprocessable(detail),
            BakeError::OutOfCore(ref o) => match o {
                // Too big for this node's memory budget with these options (or at all).
                OutOfCoreError::Unsupported(_) | OutOfCoreError::Budget { .. } => {
                    ApiError::TooLarge(detail)
                }
                OutOfCoreError::Io(io) => match refusal_class(io) {
                    RefusalClass::TooLarge => ApiError::TooLarge(detail),
                    RefusalClass::Invalid => ApiError::Unprocessable(detail),
                },
                // The work files (a full disk) or an invariant: ours.
                OutOfCoreError::Work { .. }
                | OutOfCoreError::Internal(_)
                | OutOfCoreError::Backend(_) => ApiError::Internal(detail),
                OutOfCoreError::Scene(_) | OutOfCoreError::Grid(_) | OutOfCoreError::Ao(_) => {
                    ApiError::Unprocessable(detail)
                }
            },
            // Ours, never the client's: an invariant broke, or the CPU reported a device error.
            BakeError::Internal(_) | BakeError::Device(_) => ApiError::Internal(detail),
            BakeError::Decode(ref d) => match d {
                DecodeError::Io(_)
                | DecodeError::Refused {
                    class: RefusalClass::Invalid,
                    ..
                } => ApiError::Unprocessable(detail),
                DecodeError::Refused {
                    class: RefusalClass::TooLarge,
                    ..
                } => ApiError::TooLarge(detail),
                // A model that needs more than the limits is the client's to fix (a smaller
                // model, or another service): 422 saying which limit.
                DecodeError::Limit(_) => ApiError::Unprocessable(detail),
                DecodeError::Cancelled => ApiError::ShuttingDown,
                // A reader that crashed, or a decoder that cannot start, is ours.
                DecodeError::Crashed(_) | DecodeError::Spawn { .. } => ApiError::Internal(detail),
            },
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let problem = self.problem();
        // Serialising four plain fields cannot fail; the fallback keeps this path panic-free.
        let body = serde_json::to_vec(&problem).unwrap_or_else(|_| b"{}".to_vec());
        let mut resp = (self.status(), body).into_response();
        let headers = resp.headers_mut();
        headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        match &self {
            ApiError::QueueFull { retry_after_secs } => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from(*retry_after_secs));
            }
            // The rest of the body is not read: the connection cannot carry another request.
            ApiError::RequestTimeout(_) => {
                headers.insert(header::CONNECTION, HeaderValue::from_static("close"));
            }
            ApiError::Unauthorized => {
                headers.insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"aobake\""),
                );
            }
            _ => {}
        }
        resp
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bake_errors_map_to_the_spec_statuses() {
        let cases = [
            (
                BakeError::BadOption(crate::options::OptionError::BothRadii),
                400,
            ),
            (BakeError::Internal("x".into()), 500),
            (
                BakeError::TooManyPoints {
                    points: 2,
                    limit: 1,
                },
                413,
            ),
            (BakeError::Io(IoError::UnknownInputFormat("x".into())), 415),
            (
                BakeError::Io(IoError::TooManyPoints {
                    what: "the LAZ header".into(),
                    points: 60_000_000,
                    limit: 5_000_000,
                }),
                413,
            ),
            (
                BakeError::Io(IoError::OverBudget {
                    what: "the USDZ layer".into(),
                    bytes: 3 << 30,
                    limit: 2 << 30,
                }),
                413,
            ),
            (
                BakeError::Io(IoError::Malformed {
                    format: "PLY",
                    message: "x".into(),
                }),
                422,
            ),
        ];
        for (e, status) in cases {
            assert_eq!(ApiError::from(e).status().as_u16(), status);
        }
        let p = ApiError::QueueFull {
            retry_after_secs: 3,
        }
        .problem();
        assert_eq!(
            (p.status, p.kind.as_str()),
            (429, "urn:aobake:problem:queue-full")
        );
        let slow = ApiError::RequestTimeout("slow".into());
        assert_eq!(
            (slow.problem().status, slow.problem().kind.as_str()),
            (408, "urn:aobake:problem:request-timeout")
        );
        // The rest of the body is unread: the answer closes the connection.
        assert_eq!(
            slow.into_response().headers().get(header::CONNECTION),
            Some(&HeaderValue::from_static("close"))
        );
    }
}
