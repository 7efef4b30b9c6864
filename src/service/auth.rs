//! Bearer tokens for the `/v1` routes (`--auth-tokens FILE`, SPEC section 7): one token per line
//! (blank lines and `#` comments ignored), re-read on SIGHUP, compared in constant time.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::problem::ApiError;

#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    #[error("cannot read the token file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
}

/// The accepted tokens and the file they come from.
#[derive(Debug)]
pub struct Auth {
    path: PathBuf,
    tokens: RwLock<Arc<Vec<Vec<u8>>>>,
}

fn read_tokens(path: &Path) -> Result<Vec<Vec<u8>>, AuthError> {
    let text = std::fs::read_to_string(path).map_err(|source| AuthError::Read {
        path: path.display().to_string(),
        source,
    })?;
    Ok(text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| l.as_bytes().to_vec())
        .collect())
}

/// Equality whose time depends only on the lengths, not on where the bytes differ.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    // black_box keeps the optimiser from turning the fold into an early-exit comparison.
    std::hint::black_box(diff) == 0
}

impl Auth {
    pub fn load(path: &Path) -> Result<Auth, AuthError> {
        let tokens = read_tokens(path)?;
        if tokens.is_empty() {
            tracing::warn!(file = %path.display(), "the token file holds no token: every /v1 request will get 401");
        }
        Ok(Auth {
            path: path.to_path_buf(),
            tokens: RwLock::new(Arc::new(tokens)),
        })
    }

    /// Re-reads the file; on error the old tokens stay in force. Returns the token count.
    pub fn reload(&self) -> Result<usize, AuthError> {
        let tokens = read_tokens(&self.path)?;
        let n = tokens.len();
        let mut guard = self
            .tokens
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        *guard = Arc::new(tokens);
        Ok(n)
    }

    /// Whether `token` is one of the accepted ones. Every token is compared (no early exit),
    /// so the time does not tell which one, or how much of one, matched.
    pub fn accepts(&self, token: &[u8]) -> bool {
        let tokens = self
            .tokens
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone();
        tokens
            .iter()
            .fold(false, |ok, t| constant_time_eq(t, token) | ok)
    }
}

/// Middleware on the `/v1` routes: 401 problem+json unless the request carries an accepted
/// `Authorization: Bearer TOKEN`.
pub async fn require_bearer(State(auth): State<Arc<Auth>>, req: Request, next: Next) -> Response {
    let token = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| {
            let (scheme, rest) = v.split_once(' ')?;
            scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
        });
    match token {
        Some(t) if auth.accepts(t.as_bytes()) => next.run(req).await,
        _ => ApiError::Unauthorized.into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_lines_and_reload_replaces_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokens");
        std::fs::write(&path, "# comment\n alpha \n\nbeta\n").unwrap();
        let auth = Auth::load(&path).unwrap();
        assert!(auth.accepts(b"alpha") && auth.accepts(b"beta"));
        assert!(!auth.accepts(b"alph") && !auth.accepts(b"# comment") && !auth.accepts(b""));
        std::fs::write(&path, "gamma\n").unwrap();
        assert_eq!(auth.reload().unwrap(), 1);
        assert!(auth.accepts(b"gamma") && !auth.accepts(b"alpha"));
        std::fs::remove_file(&path).unwrap();
        assert!(auth.reload().is_err());
        assert!(
            auth.accepts(b"gamma"),
            "a failed reload keeps the old tokens"
        );
    }
}
