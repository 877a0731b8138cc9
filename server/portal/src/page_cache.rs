//! Rendered pages that every anonymous visitor sees alike but for their CSRF token (the page
//! chrome carries it), kept per board version so a busy public page is rendered once rather
//! than per request. A page is rendered with [`csrf_marker`] in the token's place and split
//! there; answering puts the visitor's own token back. Conditional requests are answered from
//! the same entry: its ETag names the entry and the token, so a revisiting browser gets `304`.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

/// Entries per cache; past it the cache starts again (the common pages come straight back).
const MAX_PAGES: usize = 256;

/// What a page carrying a visitor's token may be cached as: by their browser only, and
/// revalidated (with its ETag) before reuse.
pub const CACHE_CONTROL: &str = "private, no-cache";

/// Stands for the visitor's CSRF token while a shared page is rendered: random per process,
/// so no stored text (an entry's name, say) can be mistaken for it.
pub fn csrf_marker() -> &'static str {
    static MARKER: OnceLock<String> = OnceLock::new();
    MARKER.get_or_init(|| format!("csrf{}", uuid::Uuid::new_v4().simple()))
}

/// Whether the request's `If-None-Match` names `etag` (quoted; a weak `W/` form matches too):
/// then the answer is `304`.
pub fn etag_matches(request: &HeaderMap, etag: &str) -> bool {
    request
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|t| t.trim().trim_start_matches("W/") == etag)
}

/// One rendered page, split where the CSRF token goes.
pub struct CachedPage {
    parts: Vec<String>,
    /// Unique per rendering, for ETags.
    id: u64,
}

impl CachedPage {
    fn new(html: &str) -> CachedPage {
        static NEXT: AtomicU64 = AtomicU64::new(1);
        let parts = html.split(csrf_marker()).map(str::to_owned).collect();
        CachedPage { parts, id: NEXT.fetch_add(1, Ordering::Relaxed) }
    }

    fn etag(&self, csrf: &str) -> String {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        csrf.hash(&mut h);
        format!("\"p{:x}-{:x}\"", self.id, h.finish())
    }

    /// The page for a visitor whose token is `csrf`; `304` when their `If-None-Match` names it.
    pub fn respond(&self, csrf: &str, request: &HeaderMap) -> Response {
        let etag = self.etag(csrf);
        let headers = |res: &mut Response| {
            let h = res.headers_mut();
            h.insert(header::ETAG, HeaderValue::from_str(&etag).expect("ascii"));
            h.insert(header::CACHE_CONTROL, HeaderValue::from_static(CACHE_CONTROL));
        };
        if etag_matches(request, &etag) {
            let mut res = StatusCode::NOT_MODIFIED.into_response();
            headers(&mut res);
            return res;
        }
        let len = self.parts.iter().map(String::len).sum::<usize>() + csrf.len() * (self.parts.len() - 1);
        let mut body = String::with_capacity(len);
        for (i, part) in self.parts.iter().enumerate() {
            if i > 0 {
                body.push_str(csrf);
            }
            body.push_str(part);
        }
        let mut res = axum::response::Html(body).into_response();
        headers(&mut res);
        res
    }
}

/// Rendered pages by what the request shows; dropped with what they were rendered from.
#[derive(Default)]
pub struct PageCache {
    pages: Mutex<HashMap<String, Arc<CachedPage>>>,
}

impl std::fmt::Debug for PageCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PageCache({} pages)", self.pages.lock().unwrap_or_else(|p| p.into_inner()).len())
    }
}

impl PageCache {
    pub fn get(&self, key: &str) -> Option<Arc<CachedPage>> {
        self.pages.lock().unwrap_or_else(|p| p.into_inner()).get(key).cloned()
    }

    /// Keeps `html` (rendered with [`csrf_marker`] for the token) under `key`.
    pub fn insert(&self, key: String, html: &str) -> Arc<CachedPage> {
        let page = Arc::new(CachedPage::new(html));
        let mut pages = self.pages.lock().unwrap_or_else(|p| p.into_inner());
        if pages.len() >= MAX_PAGES {
            pages.clear();
        }
        pages.insert(key, page.clone());
        page
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn body(res: Response) -> String {
        String::from_utf8(axum::body::to_bytes(res.into_body(), 1 << 20).await.unwrap().to_vec()).unwrap()
    }

    #[tokio::test]
    async fn each_visitor_gets_their_own_token_and_a_matching_etag_gets_304() {
        let cache = PageCache::default();
        let html = format!("<meta content=\"{m}\"><p>x</p><input value=\"{m}\">", m = csrf_marker());
        let page = cache.insert("k".into(), &html);
        assert!(cache.get("k").is_some() && cache.get("other").is_none());

        let a = page.respond("tokenA", &HeaderMap::new());
        let etag_a = a.headers()[header::ETAG].to_str().unwrap().to_owned();
        assert_eq!(a.headers()[header::CACHE_CONTROL], "private, no-cache");
        assert_eq!(body(a).await, "<meta content=\"tokenA\"><p>x</p><input value=\"tokenA\">");
        let b = page.respond("tokenB", &HeaderMap::new());
        assert_ne!(b.headers()[header::ETAG].to_str().unwrap(), etag_a, "an ETag is per token");

        let mut conditional = HeaderMap::new();
        conditional.insert(header::IF_NONE_MATCH, HeaderValue::from_str(&format!("\"other\", W/{etag_a}")).unwrap());
        assert_eq!(page.respond("tokenA", &conditional).status(), StatusCode::NOT_MODIFIED);
        assert_eq!(page.respond("tokenB", &conditional).status(), StatusCode::OK, "another visitor's ETag does not match");
        // A new rendering (a new board version) has a new ETag.
        let again = cache.insert("k".into(), &html);
        assert_eq!(again.respond("tokenA", &conditional).status(), StatusCode::OK);
    }
}
