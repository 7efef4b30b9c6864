//! How a model arrives (SPEC section 7): its format, named by the `Content-Type`, by the
//! `format` query parameter or recognised from its first bytes; and its bytes, a raw body or
//! the one part of a `multipart/form-data` body, read under the body limits (size, pause and
//! rate) as they arrive.
//!
//! Generated API clients are why octet-stream and multipart exist: openapi-python-client, for
//! one, sends a file only as `application/octet-stream` or as a multipart part, whatever media
//! types the document lists.

use std::future::poll_fn;
use std::pin::Pin;
use std::time::Duration;

use axum::body::{Body, Bytes, HttpBody};
use axum::http::{header, HeaderMap};

use sha2::{Digest, Sha256};

use super::metrics::ConnOutcome;
use super::pool::{store_error, Reservation};
use super::problem::ApiError;
use super::AppState;
use crate::io::InputFormat;
use crate::store::BlobWriter;

pub const OCTET_STREAM: &str = "application/octet-stream";
pub const MULTIPART: &str = "multipart/form-data";
/// The query parameter naming the input's format.
pub const FORMAT_PARAM: &str = "format";
/// The name the OpenAPI document gives the multipart body's file part (any name is read).
pub const FILE_PART: &str = "file";

/// The media types that name a model's format, as the OpenAPI document lists them.
pub const MODEL_TYPES: [(&str, InputFormat); 12] = [
    ("model/gltf-binary", InputFormat::Glb),
    ("model/gltf+json", InputFormat::Gltf),
    ("application/x-ply", InputFormat::Ply),
    ("model/obj", InputFormat::Obj),
    ("text/plain", InputFormat::Xyz),
    ("model/vnd.usda", InputFormat::Usda),
    ("model/vnd.usdc", InputFormat::Usdc),
    ("model/vnd.usdz+zip", InputFormat::Usdz),
    // Text or binary, told apart by the reader.
    ("model/vnd.usd", InputFormat::Usd),
    ("application/vnd.las", InputFormat::Las),
    // The LAS reader reads LAZ too (it tells them apart by the header).
    ("application/vnd.laszip", InputFormat::Las),
    ("application/e57", InputFormat::E57),
];

/// Other names in use for the same formats: read, not listed.
const ALIAS_TYPES: [(&str, InputFormat); 2] = [
    ("application/ply", InputFormat::Ply),
    ("application/vnd.e57", InputFormat::E57),
];

/// The media type of a model format, of the ones above (parameters such as `charset`
/// ignored, case-insensitive).
fn model_type(media: &str) -> Option<InputFormat> {
    let media = media.split(';').next().unwrap_or("").trim();
    MODEL_TYPES
        .iter()
        .chain(ALIAS_TYPES.iter())
        .find(|(name, _)| name.eq_ignore_ascii_case(media))
        .map(|&(_, f)| f)
}

/// Every media type a submission may have, for messages.
fn accepted_types() -> String {
    let mut names: Vec<&str> = MODEL_TYPES.iter().map(|(n, _)| *n).collect();
    names.extend([OCTET_STREAM, MULTIPART]);
    names.join(", ")
}

/// The names `format` takes: the input formats' names, and `laz` (read by the LAS reader).
pub fn format_names() -> Vec<&'static str> {
    InputFormat::names()
}

/// The format a `format` value names (case-insensitive).
pub fn format_from_name(name: &str) -> Option<InputFormat> {
    let name = name.to_ascii_lowercase();
    InputFormat::from_name(&name).or((name == "laz").then_some(InputFormat::Las))
}

/// How a submission's body is to be read, and how its format is known.
#[derive(Debug, Clone, PartialEq)]
pub enum Upload {
    /// The body is the model; `None`: its format is recognised from its first bytes.
    Raw(Option<InputFormat>),
    /// A `multipart/form-data` body with this boundary, whose one part is the model; `format`
    /// from the query when given, else from the part's own `Content-Type`, its file name's
    /// extension or its first bytes.
    Multipart {
        boundary: String,
        format: Option<InputFormat>,
    },
}

/// How the body is to be read, from the `Content-Type` and the `format` query parameter.
/// `format`, when given, names the format whatever the `Content-Type` says (a client that
/// can only send one media type still says what it sends); without it, a model type names
/// the format, and `application/octet-stream` and multipart bodies are recognised.
pub fn upload_kind(headers: &HeaderMap, format: Option<InputFormat>) -> Result<Upload, ApiError> {
    let Some(raw) = headers.get(header::CONTENT_TYPE) else {
        // A body that says nothing of itself is taken only with a `format`.
        return format.map(|f| Upload::Raw(Some(f))).ok_or_else(|| {
            ApiError::UnsupportedFormat(format!(
                "no Content-Type: name the model's format ({}), or send \
                 application/octet-stream with the `format` query parameter",
                accepted_types()
            ))
        });
    };
    let raw = raw
        .to_str()
        .map_err(|_| ApiError::UnsupportedFormat("the Content-Type is not plain text".into()))?;
    let media = raw.split(';').next().unwrap_or("").trim();
    if media.eq_ignore_ascii_case(MULTIPART) {
        let boundary = multer::parse_boundary(raw).map_err(|e| {
            ApiError::BadRequest(format!("multipart/form-data without a boundary: {e}"))
        })?;
        return Ok(Upload::Multipart { boundary, format });
    }
    if format.is_some() {
        return Ok(Upload::Raw(format));
    }
    if media.eq_ignore_ascii_case(OCTET_STREAM) {
        return Ok(Upload::Raw(None));
    }
    model_type(media)
        .map(|f| Upload::Raw(Some(f)))
        .ok_or_else(|| {
            ApiError::UnsupportedFormat(format!(
                "unsupported Content-Type {:?} (expected {})",
                media.to_ascii_lowercase(),
                accepted_types()
            ))
        })
}

/// The format a model's first bytes show: the magic of the binary formats and of USD text,
/// `{` for glTF JSON, and for text point lists and OBJ their first statement; `None` when
/// the bytes are none of these for sure.
pub fn sniff(bytes: &[u8]) -> Option<InputFormat> {
    const MAGIC: [(&[u8], InputFormat); 6] = [
        (b"glTF", InputFormat::Glb),
        (b"PXR-USDC", InputFormat::Usdc),
        // USDZ is the only zip package the API reads.
        (b"PK\x03\x04", InputFormat::Usdz),
        // LAS, and LAZ (the same header; the reader tells them apart).
        (b"LASF", InputFormat::Las),
        (b"ASTM-E57", InputFormat::E57),
        (b"#usda", InputFormat::Usda),
    ];
    if let Some(&(_, f)) = MAGIC.iter().find(|(m, _)| bytes.starts_with(m)) {
        return Some(f);
    }
    if bytes.starts_with(b"ply") && matches!(bytes.get(3), Some(b'\n' | b'\r')) {
        return Some(InputFormat::Ply);
    }
    let text = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    if text.trim_ascii_start().starts_with(b"{") {
        return Some(InputFormat::Gltf);
    }
    text_kind(text)
}

/// OBJ or an XYZ point list, by the first line that is not blank or a comment: OBJ's
/// statements start with a keyword, an XYZ row is 3 or 6 numbers.
fn text_kind(text: &[u8]) -> Option<InputFormat> {
    const OBJ_KEYWORDS: [&[u8]; 12] = [
        b"v", b"vt", b"vn", b"vp", b"f", b"l", b"p", b"o", b"g", b"s", b"mtllib", b"usemtl",
    ];
    // A first statement further in than this is not looked for.
    const HEAD: usize = 64 << 10;
    let head = &text[..text.len().min(HEAD)];
    let line = head
        .split(|&b| b == b'\n')
        .map(<[u8]>::trim_ascii)
        .find(|l| !l.is_empty() && !l.starts_with(b"#") && !l.starts_with(b"//"))?;
    let first = line.split(|b| b.is_ascii_whitespace()).next()?;
    if OBJ_KEYWORDS.contains(&first) {
        return Some(InputFormat::Obj);
    }
    let row = match line.iter().position(|&b| b == b'#') {
        Some(hash) => &line[..hash],
        None => line,
    };
    let values: Vec<&[u8]> = row
        .split(|&b| b == b',' || b.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
        .collect();
    let numbers = values.iter().all(|t| {
        std::str::from_utf8(t)
            .ok()
            .and_then(|t| t.parse::<f64>().ok())
            .is_some()
    });
    (numbers && matches!(values.len(), 3 | 6)).then_some(InputFormat::Xyz)
}

/// The 415 for bytes that show no format.
fn unrecognised() -> ApiError {
    ApiError::UnsupportedFormat(format!(
        "the model's format is not recognised from its first bytes: name it with the `format` \
         query parameter ({}) or send it with its own Content-Type",
        format_names().join(", ")
    ))
}

pub fn declared_length(headers: &HeaderMap) -> Option<u64> {
    headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
}

pub fn too_large(max: usize) -> ApiError {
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
pub struct SlowBody<'a> {
    body: Body,
    limits: BodyLimits,
    state: &'a AppState,
    start: tokio::time::Instant,
    last: tokio::time::Instant,
    received: u64,
}

impl<'a> SlowBody<'a> {
    pub fn new(body: Body, state: &'a AppState) -> SlowBody<'a> {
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
    pub async fn drain(mut self, max: usize) {
        while let Ok(Some(_)) = self.next().await {
            if self.received > max as u64 {
                return;
            }
        }
    }
}

/// Where a model's bytes go as they arrive: the blob store (in parts), a SHA-256 of them
/// (the request hash), and the first bytes, kept to recognise the format.
pub struct Sink {
    writer: BlobWriter,
    hasher: Sha256,
    head: Vec<u8>,
    len: u64,
}

/// How many first bytes [`sniff`] is given.
const HEAD: usize = 64 << 10;

impl Sink {
    pub fn new(writer: BlobWriter) -> Sink {
        Sink {
            writer,
            hasher: Sha256::new(),
            head: Vec::new(),
            len: 0,
        }
    }

    async fn write(&mut self, data: &[u8]) -> Result<(), ApiError> {
        self.hasher.update(data);
        let room = HEAD.saturating_sub(self.head.len());
        self.head.extend_from_slice(&data[..room.min(data.len())]);
        self.len += data.len() as u64;
        self.writer.write(data).await.map_err(store_error)
    }

    pub(crate) fn len(&self) -> u64 {
        self.len
    }

    /// Completes the upload; the SHA-256 of the bytes.
    pub async fn finish(self) -> Result<[u8; 32], ApiError> {
        self.writer.finish().await.map_err(store_error)?;
        Ok(self.hasher.finalize().into())
    }

    /// Gives the upload up: nothing stays in the store.
    pub async fn abort(self) {
        self.writer.abort().await;
    }
}

/// Reads the model of a submission into `sink`: the whole body, or the one part of a
/// multipart body; then its format, from `upload` or recognised from the first bytes. Never
/// takes more than `max` bytes of the body (past it is a 413), and counts the model's bytes
/// against the byte budget as they arrive (past it a 429); too slow a body is a 408.
pub async fn receive(
    body: Body,
    state: &AppState,
    upload: Upload,
    max: usize,
    reservation: &mut Reservation,
    sink: &mut Sink,
) -> Result<InputFormat, ApiError> {
    let known = match upload {
        Upload::Raw(format) => {
            read_body(body, state, max, reservation, sink).await?;
            format
        }
        Upload::Multipart { boundary, format } => {
            let part = read_part(body, state, boundary, max, reservation, sink).await?;
            format.or(part)
        }
    };
    known.or_else(|| sniff(&sink.head)).ok_or_else(unrecognised)
}

/// Reads the body into `sink` up to `max` bytes, counting its bytes against the byte budget
/// as they arrive (never as declared: a client that declares 64 MiB and sends a byte a second
/// holds no budget it has not sent); past `max` is a 413, past the budget a 429, too slow a
/// 408.
async fn read_body(
    body: Body,
    state: &AppState,
    max: usize,
    reservation: &mut Reservation,
    sink: &mut Sink,
) -> Result<(), ApiError> {
    let mut body = SlowBody::new(body, state);
    while let Some(data) = body.next().await? {
        if sink.len() + data.len() as u64 > max as u64 {
            body.drain(max).await;
            return Err(too_large(max));
        }
        if let Err(e) = reservation.grow(data.len()) {
            body.drain(max).await;
            return Err(e);
        }
        sink.write(&data).await?;
    }
    Ok(())
}

/// Reads a multipart body whose one part is the model, streaming it through `multer` under
/// the same limits as a raw body: at most `max` bytes of body in all (boundaries and part
/// headers included), the part's bytes charged to the budget as they come, the same pause
/// and rate bounds.
async fn read_part(
    body: Body,
    state: &AppState,
    boundary: String,
    max: usize,
    reservation: &mut Reservation,
    sink: &mut Sink,
) -> Result<Option<InputFormat>, ApiError> {
    // The body is shared with the parser's stream, so that it can be drained after the
    // parser stops (on an error the client may still be sending).
    let body = tokio::sync::Mutex::new(SlowBody::new(body, state));
    let chunks = futures_util::stream::unfold(&body, move |body| async move {
        let mut guard = body.lock().await;
        let next = match guard.next().await {
            Ok(Some(_)) if guard.received > max as u64 => Err(too_large(max)),
            other => other,
        };
        drop(guard);
        match next {
            Ok(Some(data)) => Some((Ok(data), body)),
            Ok(None) => None,
            Err(e) => Some((Err(e), body)),
        }
    });
    let mut multipart = multer::Multipart::new(chunks, boundary);
    let result = parts(&mut multipart, max, reservation, sink).await;
    drop(multipart);
    if result.is_err() {
        body.into_inner().drain(max).await;
    }
    result
}

/// The one part's bytes into `sink`; what the part says of its format: its `Content-Type`
/// when that is a model type, else its file name's extension.
async fn parts(
    multipart: &mut multer::Multipart<'_>,
    max: usize,
    reservation: &mut Reservation,
    sink: &mut Sink,
) -> Result<Option<InputFormat>, ApiError> {
    let mut model: Option<Option<InputFormat>> = None;
    while let Some(mut field) = multipart.next_field().await.map_err(multipart_error)? {
        if model.is_some() {
            return Err(ApiError::BadRequest(format!(
                "the multipart body has more than one part: send the model as its one part \
                 (`{FILE_PART}`) and the options as query parameters"
            )));
        }
        let format = field
            .content_type()
            .and_then(|m| model_type(m.essence_str()))
            .or_else(|| {
                field
                    .file_name()
                    .and_then(|n| InputFormat::from_path(std::path::Path::new(n)).ok())
            });
        while let Some(data) = field.chunk().await.map_err(multipart_error)? {
            if sink.len() + data.len() as u64 > max as u64 {
                return Err(too_large(max));
            }
            reservation.grow(data.len())?;
            sink.write(&data).await?;
        }
        model = Some(format);
    }
    model.ok_or_else(|| {
        ApiError::BadRequest(format!(
            "the multipart body has no part: send the model as its part `{FILE_PART}`"
        ))
    })
}

/// A parser error as the API's: the body's own errors (too large, too slow) come back as
/// they were raised, the rest is a malformed body.
fn multipart_error(e: multer::Error) -> ApiError {
    match e {
        multer::Error::StreamReadFailed(inner) => match inner.downcast::<ApiError>() {
            Ok(api) => *api,
            Err(other) => ApiError::BadRequest(format!("cannot read the body: {other}")),
        },
        other => ApiError::BadRequest(format!("the multipart body cannot be read: {other}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_bytes_name_the_format_only_when_unambiguous() {
        let cases: [(&[u8], Option<InputFormat>); 16] = [
            (b"glTF\x02\0\0\0", Some(InputFormat::Glb)),
            (
                b"ply\nformat binary_little_endian 1.0\n",
                Some(InputFormat::Ply),
            ),
            (b"ply\r\nformat ascii 1.0\r\n", Some(InputFormat::Ply)),
            (b"PXR-USDC\0\0", Some(InputFormat::Usdc)),
            (b"PK\x03\x04\x14\0", Some(InputFormat::Usdz)),
            (b"LASF\0\0", Some(InputFormat::Las)),
            (b"ASTM-E57\0", Some(InputFormat::E57)),
            (b"#usda 1.0\n", Some(InputFormat::Usda)),
            (b"\xEF\xBB\xBF  {\"asset\": {}}", Some(InputFormat::Gltf)),
            (b"# a mesh\nmtllib m.mtl\nv 0 0 0\n", Some(InputFormat::Obj)),
            (b"\n\nv 0 0 0\nf 1 2 3\n", Some(InputFormat::Obj)),
            (b"// CloudCompare\n0 0 0\n1 0 0\n", Some(InputFormat::Xyz)),
            (b"0.5,1e-3,2 # a point\n", Some(InputFormat::Xyz)),
            (b"0 0 0 0 0 1\n", Some(InputFormat::Xyz)),
            // Four numbers, a word, an image: no guess.
            (b"1 2 3 4\n", None),
            (b"\x89PNG\r\n\x1a\n", None),
        ];
        for (bytes, want) in cases {
            assert_eq!(sniff(bytes), want, "{:?}", String::from_utf8_lossy(bytes));
        }
        assert_eq!(sniff(b"hello world\n"), None);
        assert_eq!(sniff(b"plywood"), None);
    }

    #[test]
    fn format_names_are_the_input_formats_and_laz() {
        for name in format_names() {
            assert!(format_from_name(name).is_some(), "{name}");
        }
        assert_eq!(format_from_name("LAZ"), Some(InputFormat::Las));
        assert_eq!(format_from_name("Ply"), Some(InputFormat::Ply));
        assert_eq!(format_from_name("png"), None);
    }

    #[test]
    fn the_content_type_and_format_decide_how_a_body_is_read() {
        let headers = |ct: Option<&str>| {
            let mut h = HeaderMap::new();
            if let Some(ct) = ct {
                h.insert(header::CONTENT_TYPE, ct.parse().unwrap());
            }
            h
        };
        let kind = |ct, f| upload_kind(&headers(ct), f);
        let ply = Some(InputFormat::Ply);
        assert_eq!(kind(Some("application/x-ply"), None), Ok(Upload::Raw(ply)));
        assert_eq!(
            kind(Some("Application/PLY; q=1"), None),
            Ok(Upload::Raw(ply))
        );
        assert_eq!(kind(Some(OCTET_STREAM), None), Ok(Upload::Raw(None)));
        assert_eq!(kind(Some(OCTET_STREAM), ply), Ok(Upload::Raw(ply)));
        // `format` wins over a model type, and makes a missing Content-Type acceptable.
        assert_eq!(kind(Some("text/plain"), ply), Ok(Upload::Raw(ply)));
        assert_eq!(kind(None, ply), Ok(Upload::Raw(ply)));
        assert_eq!(
            kind(Some("multipart/form-data; boundary=xyz"), ply),
            Ok(Upload::Multipart {
                boundary: "xyz".into(),
                format: ply
            })
        );
        for bad in [None, Some("image/png")] {
            let e = kind(bad, None).unwrap_err();
            assert_eq!(e.status().as_u16(), 415, "{bad:?}");
            assert!(e.to_string().contains(OCTET_STREAM), "{e}");
        }
        assert_eq!(
            kind(Some("multipart/form-data"), None)
                .unwrap_err()
                .status()
                .as_u16(),
            400
        );
    }
}
