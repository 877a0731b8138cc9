//! The files under `static/`, compiled into the binary so `portal` runs from anywhere.

use axum::extract::Path;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use include_dir::{Dir, include_dir};
use sha2::{Digest, Sha256};

use crate::error::AppError;

static STATIC: Dir<'_> = include_dir!("$CARGO_MANIFEST_DIR/../../static");

fn content_type(path: &str) -> &'static str {
    match path.rsplit('.').next().unwrap_or("") {
        "css" => "text/css; charset=utf-8",
        "js" | "mjs" => "text/javascript; charset=utf-8",
        "svg" => "image/svg+xml",
        "png" => "image/png",
        "jpg" | "jpeg" => "image/jpeg",
        "ico" => "image/x-icon",
        "json" => "application/json",
        "txt" => "text/plain; charset=utf-8",
        "woff2" => "font/woff2",
        _ => "application/octet-stream",
    }
}

/// Content hashes of the embedded files, computed once rather than on every request.
fn etag(path: &str, body: &[u8]) -> String {
    static ETAGS: std::sync::OnceLock<std::collections::HashMap<String, String>> = std::sync::OnceLock::new();
    let etags = ETAGS.get_or_init(|| {
        let mut map = std::collections::HashMap::new();
        let mut stack = vec![&STATIC];
        while let Some(dir) = stack.pop() {
            for f in dir.files() {
                let hash = format!("\"{}\"", &hex::encode(Sha256::digest(f.contents()))[..16]);
                map.insert(f.path().to_string_lossy().into_owned(), hash);
            }
            stack.extend(dir.dirs());
        }
        map
    });
    etags.get(path).cloned().unwrap_or_else(|| format!("\"{}\"", &hex::encode(Sha256::digest(body))[..16]))
}

pub async fn serve(Path(path): Path<String>, headers: HeaderMap) -> Result<Response, AppError> {
    let file = STATIC.get_file(&path).ok_or_else(|| AppError::not_found("file"))?;
    let body = file.contents();
    let etag = etag(&path, body);
    if headers.get(header::IF_NONE_MATCH).is_some_and(|v| v.as_bytes() == etag.as_bytes()) {
        return Ok(StatusCode::NOT_MODIFIED.into_response());
    }
    let mut res = body.into_response();
    let h = res.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type(&path)));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("public, max-age=300"));
    if let Ok(v) = HeaderValue::from_str(&etag) {
        h.insert(header::ETAG, v);
    }
    Ok(res)
}

#[cfg(test)]
mod tests {
    #[test]
    fn stylesheet_and_script_are_embedded() {
        assert!(super::STATIC.get_file("css/portal.css").is_some());
        assert!(super::STATIC.get_file("js/portal.js").is_some());
        assert!(super::STATIC.get_file("../Cargo.toml").is_none());
    }
}
