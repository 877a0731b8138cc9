//! The documentation pages.

use portal_web::pages::{DocsPage, TocEntry};

use axum::extract::State;

use crate::app::AppState;
use crate::context::RequestContext;
use crate::docs;
use crate::error::{AppError, AppResult};
use crate::extract::PathParams;

fn all_pages() -> Vec<(String, String)> {
    docs::pages().iter().map(|p| (format!("/docs/{}", p.name), p.title.clone())).collect()
}

pub async fn index(ctx: RequestContext) -> DocsPage {
    DocsPage {
        layout: ctx.layout("Documentation"),
        title: "Documentation".into(),
        toc: vec![],
        html: String::new(),
        pages: all_pages(),
        current: "/docs".into(),
    }
}

pub async fn page(State(app): State<AppState>, ctx: RequestContext, PathParams(name): PathParams<String>) -> AppResult<DocsPage> {
    let p = docs::page(&name).ok_or_else(|| AppError::NotFound("there is no documentation page of that name; see /docs".into()))?;
    Ok(DocsPage {
        layout: ctx.layout(p.title.clone()),
        toc: p.toc.iter().map(|(level, text, anchor)| TocEntry { level: *level, text: text.clone(), anchor: anchor.clone() }).collect(),
        html: docs::with_address(&p.html, &app.config.public_url),
        pages: all_pages(),
        current: format!("/docs/{name}"),
        title: p.title.clone(),
    })
}

/// The starter kit as a source archive: `pip install <portal>/downloads/portal_client.tar.gz`.
/// Caches must ask again (`no-cache`) and are answered by `ETag`: the same address serves a
/// new kit after the portal is upgraded.
pub async fn download(headers: axum::http::HeaderMap, PathParams(file): PathParams<String>) -> AppResult<axum::response::Response> {
    use crate::starter_kit;
    use axum::http::{HeaderValue, StatusCode, header};
    use axum::response::IntoResponse;
    if file != starter_kit::file_name() {
        return Err(AppError::NotFound(format!(
            "there is no download named {file:.80}; the starter kit is /downloads/{}",
            starter_kit::file_name()
        )));
    }
    let etag = format!("\"{}\"", starter_kit::digest());
    let fresh = crate::page_cache::etag_matches(&headers, &etag);
    let mut res = if fresh { StatusCode::NOT_MODIFIED.into_response() } else { starter_kit::archive().into_response() };
    let h = res.headers_mut();
    if !fresh {
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/gzip"));
        if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{file}\"")) {
            h.insert(header::CONTENT_DISPOSITION, v);
        }
    }
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    if let Ok(v) = HeaderValue::from_str(&etag) {
        h.insert(header::ETAG, v);
    }
    Ok(res)
}
