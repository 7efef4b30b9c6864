//! The viewer page at `/viewer` (SPEC section 7's API, seen in a browser): the HTML and the
//! three.js bundle built from `viewer/` are embedded in the binary, so the page works offline
//! and needs no CDN. It reaches the service only through the public API, with the bearer
//! token the user types, so the page itself is open like `/openapi.json`.

use std::io::Write;
use std::sync::OnceLock;

use axum::http::{header, HeaderMap, HeaderName, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use flate2::write::GzEncoder;
use flate2::Compression;
use sha2::{Digest, Sha256};

const INDEX_HTML: &str = include_str!("../../viewer/index.html");
/// `viewer/dist/viewer.js`, built by `node viewer/build.mjs` (tests/viewer.rs checks that the
/// committed bundle is what the sources build).
const BUNDLE_JS: &[u8] = include_bytes!("../../viewer/dist/viewer.js");

/// Scripts only from this origin; WebGL needs no more. Inline styles are the page's own.
const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; script-src 'self'; \
     style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; connect-src 'self'; \
     object-src 'none'; frame-ancestors 'none'; base-uri 'none'";

/// One embedded file: its bytes, gzip of them, and a strong ETag, computed once.
struct Asset {
    content_type: &'static str,
    plain: &'static [u8],
    gzip: Vec<u8>,
    etag: HeaderValue,
}

impl Asset {
    fn new(content_type: &'static str, plain: &'static [u8]) -> Asset {
        let mut encoder = GzEncoder::new(Vec::new(), Compression::best());
        // Writing to a Vec cannot fail; an empty gzip would only cost the plain fallback.
        let gzip = encoder
            .write_all(plain)
            .and_then(|()| encoder.finish())
            .unwrap_or_default();
        let digest = Sha256::digest(plain);
        let hex: String = digest[..12].iter().map(|b| format!("{b:02x}")).collect();
        let etag = HeaderValue::from_str(&format!("\"{hex}\""))
            .unwrap_or_else(|_| HeaderValue::from_static("\"0\""));
        Asset {
            content_type,
            plain,
            gzip,
            etag,
        }
    }

    fn respond(&self, request: &HeaderMap) -> Response {
        let mut headers = HeaderMap::new();
        headers.insert(header::ETAG, self.etag.clone());
        // Revalidate every time: a new binary serves a new bundle at the same URL.
        headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
        headers.insert(header::VARY, HeaderValue::from_static("accept-encoding"));
        if request.get(header::IF_NONE_MATCH) == Some(&self.etag) {
            return (StatusCode::NOT_MODIFIED, headers).into_response();
        }
        headers.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static(self.content_type),
        );
        headers.insert(
            HeaderName::from_static("content-security-policy"),
            HeaderValue::from_static(CONTENT_SECURITY_POLICY),
        );
        headers.insert(
            HeaderName::from_static("x-content-type-options"),
            HeaderValue::from_static("nosniff"),
        );
        if accepts_gzip(request) && !self.gzip.is_empty() {
            headers.insert(header::CONTENT_ENCODING, HeaderValue::from_static("gzip"));
            return (headers, self.gzip.clone()).into_response();
        }
        (headers, self.plain).into_response()
    }
}

fn accepts_gzip(request: &HeaderMap) -> bool {
    request
        .get_all(header::ACCEPT_ENCODING)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|coding| {
            let mut parts = coding.split(';');
            let name = parts.next().unwrap_or("").trim();
            let refused = parts.any(|p| matches!(p.trim(), "q=0" | "q=0.0" | "q=0.00" | "q=0.000"));
            name.eq_ignore_ascii_case("gzip") && !refused
        })
}

fn index() -> &'static Asset {
    static ASSET: OnceLock<Asset> = OnceLock::new();
    ASSET.get_or_init(|| Asset::new("text/html; charset=utf-8", INDEX_HTML.as_bytes()))
}

fn bundle() -> &'static Asset {
    static ASSET: OnceLock<Asset> = OnceLock::new();
    ASSET.get_or_init(|| Asset::new("text/javascript; charset=utf-8", BUNDLE_JS))
}

/// `/viewer` (the page) and `/viewer/viewer.js` (its bundle), for any router state.
pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route(
            "/viewer",
            get(|h: HeaderMap| async move { index().respond(&h) }),
        )
        .route(
            "/viewer/",
            get(|h: HeaderMap| async move { index().respond(&h) }),
        )
        .route(
            "/viewer/viewer.js",
            get(|h: HeaderMap| async move { bundle().respond(&h) }),
        )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_encoding(value: &'static str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::ACCEPT_ENCODING, HeaderValue::from_static(value));
        h
    }

    #[test]
    fn gzip_is_sent_only_where_accepted() {
        assert!(accepts_gzip(&with_encoding("gzip, deflate, br")));
        assert!(accepts_gzip(&with_encoding("br;q=1.0, GZIP;q=0.5")));
        assert!(!accepts_gzip(&with_encoding("gzip;q=0, br")));
        assert!(!accepts_gzip(&with_encoding("identity")));
        assert!(!accepts_gzip(&HeaderMap::new()));
    }

    #[test]
    fn the_gzip_of_the_bundle_inflates_to_the_bundle() {
        use std::io::Read;
        let asset = bundle();
        assert!(
            asset.gzip.len() < asset.plain.len() / 2,
            "{} bytes",
            asset.gzip.len()
        );
        let mut inflated = Vec::new();
        flate2::read::GzDecoder::new(asset.gzip.as_slice())
            .read_to_end(&mut inflated)
            .expect("the gzip inflates");
        assert_eq!(inflated, asset.plain);
    }
}
