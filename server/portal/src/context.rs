//! The per-request context every page and API handler sees: who is calling (browser session,
//! API token or nobody), the CSRF token their forms must echo, and a pending flash message.
//!
//! Four layers, in request order: [`identify`] builds it, [`flash`] adds the pending flash,
//! [`error_pages`] turns error responses of page routes into HTML error pages on the way out
//! (API routes keep their JSON), and [`csrf`] enforces the CSRF token on state-changing
//! requests.

use axum::body::Body;
use axum::extract::{FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Redirect, Response};
use base64::Engine;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use cookie::{Cookie, SameSite};
use portal_protocol::worker::ROBOT_TOKEN_PREFIX;
use portal_store::{User, now_millis};
use portal_web::pages::ErrorPage;
use portal_web::{Flash, FlashKind, Layout, Viewer};

use crate::auth::secrets;
use crate::error::{AppError, ErrorInfo};

pub const SESSION_COOKIE: &str = "portal_session";
pub const CSRF_COOKIE: &str = "portal_csrf";
pub const FLASH_COOKIE: &str = "portal_flash";
pub const CSRF_HEADER: &str = "x-csrf-token";
pub const CSRF_FIELD: &str = "_csrf";
/// Largest form body read for its CSRF field; page forms are small.
const MAX_FORM_BYTES: usize = 64 * 1024;

#[derive(Debug, Clone)]
pub enum Principal {
    Anonymous,
    /// `csrf` is bound to the session row, so it changes at every login.
    Session {
        user: User,
        token_hash: String,
        csrf: String,
    },
    ApiToken {
        user: User,
    },
    /// A robot cell's worker, authenticated by its robot token.
    Robot {
        robot: portal_store::Robot,
    },
}

#[derive(Debug, Clone)]
pub struct RequestContext {
    pub principal: Principal,
    pub csrf: String,
    pub flash: Option<Flash>,
    pub path: String,
}

impl RequestContext {
    pub fn user(&self) -> Option<&User> {
        match &self.principal {
            Principal::Anonymous | Principal::Robot { .. } => None,
            Principal::Session { user, .. } | Principal::ApiToken { user } => Some(user),
        }
    }

    pub fn robot(&self) -> Option<&portal_store::Robot> {
        match &self.principal {
            Principal::Robot { robot } => Some(robot),
            _ => None,
        }
    }

    pub fn viewer(&self) -> Option<Viewer> {
        self.user().map(|u| Viewer { id: u.id, display_name: u.display_name.clone(), email: u.email.clone(), role: u.role })
    }

    /// The page chrome for a page titled `title`, with the pending flash message.
    pub fn layout(&self, title: impl Into<String>) -> Layout {
        Layout::new(title, &self.path, self.viewer(), self.csrf.clone()).with_flash(self.flash.clone())
    }
}

impl<S: Send + Sync> FromRequestParts<S> for RequestContext {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        parts
            .extensions
            .get::<RequestContext>()
            .cloned()
            .ok_or_else(|| AppError::Internal(anyhow::anyhow!("request context middleware not installed")))
    }
}

fn cookie<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v)
}

/// `Some(Err)` for an Authorization header that is present but not `Bearer <token>`.
fn bearer(headers: &HeaderMap) -> Option<Result<&str, AppError>> {
    let value = headers.get(header::AUTHORIZATION)?;
    let parsed = value
        .to_str()
        .ok()
        .and_then(|v| v.strip_prefix("Bearer ").or_else(|| v.strip_prefix("bearer ")))
        .map(str::trim)
        .filter(|t| !t.is_empty() && t.len() <= 256);
    Some(parsed.ok_or_else(|| AppError::Unauthorized("the Authorization header must be `Bearer <API token>`".into())))
}

pub fn encode_flash(kind: FlashKind, text: &str) -> String {
    let k = match kind {
        FlashKind::Success => 's',
        FlashKind::Error => 'e',
        FlashKind::Info => 'i',
    };
    format!("{k}.{}", URL_SAFE_NO_PAD.encode(text.as_bytes()))
}

fn decode_flash(value: &str) -> Option<Flash> {
    let (k, b64) = value.split_once('.')?;
    let kind = match k {
        "s" => FlashKind::Success,
        "e" => FlashKind::Error,
        "i" => FlashKind::Info,
        _ => return None,
    };
    let bytes = URL_SAFE_NO_PAD.decode(b64).ok()?;
    let text: String = String::from_utf8(bytes).ok()?.chars().take(500).collect();
    Some(Flash { kind, text })
}

/// A redirect that shows `text` on the next page.
pub fn redirect_with_flash(to: &str, kind: FlashKind, text: &str) -> Response {
    let mut res = Redirect::to(to).into_response();
    let c = Cookie::build((FLASH_COOKIE, encode_flash(kind, text)))
        .path("/")
        .http_only(true)
        .same_site(SameSite::Lax)
        .max_age(cookie::time::Duration::seconds(60))
        .build();
    append_cookie(&mut res, &c);
    res
}

pub fn append_cookie(res: &mut Response, c: &Cookie<'_>) {
    if let Ok(v) = c.to_string().parse() {
        res.headers_mut().append(header::SET_COOKIE, v);
    }
}

/// The session cookie, living `ttl_secs` (the session's own lifetime).
pub fn session_cookie(ttl_secs: u64, secret: String) -> Cookie<'static> {
    Cookie::build((SESSION_COOKIE, secret))
        .path("/")
        .http_only(true)
        .same_site(SameSite::Lax)
        .max_age(cookie::time::Duration::seconds(ttl_secs as i64))
        .build()
}

pub fn removal_cookie(name: &'static str) -> Cookie<'static> {
    Cookie::build((name, "")).path("/").max_age(cookie::time::Duration::ZERO).build()
}

fn is_state_changing(method: &Method) -> bool {
    !matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS)
}

/// Checks the CSRF token of a state-changing request: the `X-CSRF-Token` header, or the
/// `_csrf` field of a urlencoded form (the body is read and handed on unchanged).
async fn check_csrf(req: Request, expected: &str) -> Result<Request, AppError> {
    let missing = || AppError::Forbidden("the form's security token is missing or stale; reload the page and try again".into());
    if let Some(h) = req.headers().get(CSRF_HEADER) {
        return if secrets::constant_time_eq(h.as_bytes(), expected.as_bytes()) { Ok(req) } else { Err(missing()) };
    }
    let is_form = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/x-www-form-urlencoded"));
    if !is_form {
        return Err(missing());
    }
    let (parts, body) = req.into_parts();
    let bytes = axum::body::to_bytes(body, MAX_FORM_BYTES)
        .await
        .map_err(|_| AppError::PayloadTooLarge(format!("a form has at most {MAX_FORM_BYTES} bytes")))?;
    let ok = url::form_urlencoded::parse(&bytes)
        .find(|(k, _)| k == CSRF_FIELD)
        .is_some_and(|(_, v)| secrets::constant_time_eq(v.as_bytes(), expected.as_bytes()));
    if !ok {
        return Err(missing());
    }
    Ok(Request::from_parts(parts, Body::from(bytes)))
}

// The request flow, outermost first (`routes::router` adds them in this order):
// `identify` → `flash` → `error_pages` → `csrf` → the handler.

/// What [`identify`] needs: the store its credentials are looked up in, and whether cookies
/// must be `Secure`.
#[derive(Clone)]
pub struct Identify {
    store: std::sync::Arc<dyn portal_store::Store>,
    secure_cookies: bool,
}

impl Identify {
    pub fn new(store: std::sync::Arc<dyn portal_store::Store>, config: &crate::config::Config) -> Self {
        Identify { store, secure_cookies: config.secure_cookies() }
    }
}

/// Identifies the caller (robot token, API token, browser session or nobody) and the CSRF
/// token their forms must echo, and puts the [`RequestContext`] in the request. A bad bearer
/// token is refused here; a dead session cookie is removed.
pub async fn identify(State(app): State<Identify>, mut req: Request, next: Next) -> Response {
    let path = req.uri().path().to_owned();
    let is_api = path.starts_with("/api/");
    let now = now_millis();
    let mut cookies_out: Vec<Cookie<'static>> = Vec::new();

    let session_secret = cookie(req.headers(), SESSION_COOKIE).map(str::to_owned);
    // The scraper's bearer token is not an account's: `/metrics` checks it itself.
    let credentials = if path == "/metrics" { None } else { bearer(req.headers()) };
    let principal = match credentials {
        Some(Err(e)) => return e.into_response(),
        Some(Ok(token)) if token.starts_with(ROBOT_TOKEN_PREFIX) => match app.store.robot_by_token(&secrets::fingerprint(token)).await {
            Ok(Some(robot)) => Principal::Robot { robot },
            Ok(None) => {
                return AppError::Unauthorized("unknown or revoked robot token".into()).into_response();
            }
            Err(e) => return AppError::from(e).into_response(),
        },
        Some(Ok(token)) => match app.store.user_by_api_token(&secrets::fingerprint(token), now).await {
            Ok(Some(user)) => Principal::ApiToken { user },
            Ok(None) => {
                return AppError::Unauthorized("invalid, expired or revoked API token".into()).into_response();
            }
            Err(e) => return AppError::from(e).into_response(),
        },
        None => match session_secret {
            Some(secret) => {
                let token_hash = secrets::fingerprint(&secret);
                match app.store.session(&token_hash, now).await {
                    Ok(Some(s)) => Principal::Session { user: s.user, token_hash, csrf: s.csrf_token },
                    Ok(None) => {
                        // Expired, logged out elsewhere, or the account was disabled.
                        cookies_out.push(removal_cookie(SESSION_COOKIE));
                        Principal::Anonymous
                    }
                    Err(e) => return AppError::from(e).into_response(),
                }
            }
            None => Principal::Anonymous,
        },
    };

    let csrf = match &principal {
        Principal::Session { csrf, .. } => csrf.clone(),
        _ => match cookie(req.headers(), CSRF_COOKIE).filter(|v| v.len() >= 32 && v.len() <= 64) {
            Some(v) => v.to_owned(),
            None => {
                let fresh = secrets::random_token("");
                // API clients never need it; a fresh value that was never sent cannot match.
                if !is_api {
                    cookies_out
                        .push(Cookie::build((CSRF_COOKIE, fresh.clone())).path("/").http_only(true).same_site(SameSite::Strict).build());
                }
                fresh
            }
        },
    };
    req.extensions_mut().insert(RequestContext { flash: None, principal, csrf, path });
    let mut res = next.run(req).await;
    for c in &cookies_out {
        append_cookie(&mut res, c);
    }
    if app.secure_cookies {
        secure_every_cookie(&mut res);
    }
    res
}

/// Behind an `https://` public URL every cookie the response sets carries `Secure`, whichever
/// handler or layer built it (session, CSRF, flash and removal cookies): the one place that
/// decides it, so cookie builders leave it out.
fn secure_every_cookie(res: &mut Response) {
    let all: Vec<header::HeaderValue> = res.headers().get_all(header::SET_COOKIE).iter().cloned().collect();
    res.headers_mut().remove(header::SET_COOKIE);
    for v in all {
        let secure = v.to_str().is_ok_and(|s| s.split(';').any(|part| part.trim().eq_ignore_ascii_case("secure")));
        let v = if secure {
            v
        } else {
            let mut bytes = v.as_bytes().to_vec();
            bytes.extend_from_slice(b"; Secure");
            header::HeaderValue::from_bytes(&bytes).unwrap_or(v)
        };
        res.headers_mut().append(header::SET_COOKIE, v);
    }
}

/// Hands a pending flash message to the request, and consumes it with the first HTML page
/// that could show it (unless that response sets a new one).
pub async fn flash(mut req: Request, next: Next) -> Response {
    let flash_in = cookie(req.headers(), FLASH_COOKIE).map(str::to_owned);
    if let Some(ctx) = req.extensions_mut().get_mut::<RequestContext>() {
        ctx.flash = flash_in.as_deref().and_then(decode_flash);
    }
    let mut res = next.run(req).await;
    let shows_pages = res.headers().get(header::CONTENT_TYPE).is_some_and(|v| v.as_bytes().starts_with(b"text/html"));
    let sets_flash = res.headers().get_all(header::SET_COOKIE).iter().any(|v| v.as_bytes().starts_with(FLASH_COOKIE.as_bytes()));
    if flash_in.is_some() && !sets_flash && shows_pages {
        append_cookie(&mut res, &removal_cookie(FLASH_COOKIE));
    }
    res
}

/// Error responses of page routes become HTML error pages (or a sign-in redirect); API routes
/// keep their JSON.
pub async fn error_pages(req: Request, next: Next) -> Response {
    let ctx = req.extensions().get::<RequestContext>().cloned();
    let res = next.run(req).await;
    match ctx {
        Some(ctx) if !is_machine_path(&ctx.path) => render_html_errors(&ctx, res),
        _ => res,
    }
}

/// The API and what probes and scrapers read: their errors stay JSON, never a sign-in redirect.
fn is_machine_path(path: &str) -> bool {
    path.starts_with("/api/") || matches!(path, "/metrics" | "/healthz" | "/readyz")
}

/// State-changing requests from browsers must echo the CSRF token (header or form field);
/// token-authenticated calls cannot be forged by a page and need none. Nor does a signed-out
/// call to the API: it rides on no one's credentials, and no API route that changes anything
/// is open to it, so it is told to authenticate (401) rather than about a form's token.
pub async fn csrf(req: Request, next: Next) -> Response {
    let Some(ctx) = req.extensions().get::<RequestContext>().cloned() else { return next.run(req).await };
    let rides_on_nothing = matches!(ctx.principal, Principal::Anonymous) && is_machine_path(req.uri().path());
    let needs_csrf = is_state_changing(req.method())
        && !rides_on_nothing
        && !matches!(ctx.principal, Principal::ApiToken { .. } | Principal::Robot { .. });
    if !needs_csrf {
        return next.run(req).await;
    }
    match check_csrf(req, &ctx.csrf).await {
        Ok(checked) => next.run(checked).await,
        Err(e) => e.into_response(),
    }
}

/// Browsers get a page, not JSON: sign-in redirects for 401 and a styled error page otherwise.
fn render_html_errors(ctx: &RequestContext, res: Response) -> Response {
    let Some(info) = res.extensions().get::<ErrorInfo>().cloned() else { return res };
    if info.status == StatusCode::UNAUTHORIZED && ctx.user().is_none() {
        let next = url::form_urlencoded::byte_serialize(ctx.path.as_bytes()).collect::<String>();
        return Redirect::to(&format!("/login?next={next}")).into_response();
    }
    let heading = match info.status {
        StatusCode::NOT_FOUND => "Page not found",
        StatusCode::FORBIDDEN => "Not allowed",
        StatusCode::TOO_MANY_REQUESTS => "Slow down",
        StatusCode::PAYLOAD_TOO_LARGE => "Too large",
        s if s.is_server_error() => "Something went wrong",
        _ => "That did not work",
    };
    let page =
        ErrorPage { layout: ctx.layout(heading), status: info.status.as_u16(), heading: heading.into(), message: sentence(&info.message) };
    let mut html = (info.status, page).into_response();
    for (name, value) in res.headers() {
        if name == header::RETRY_AFTER || name == header::SET_COOKIE {
            html.headers_mut().append(name, value.clone());
        }
    }
    html
}

/// `s` with its first letter upper-cased (messages are written lower-case for JSON errors).
pub fn capitalize(s: &str) -> String {
    let mut c = s.chars();
    c.next().map(|f| f.to_uppercase().chain(c).collect()).unwrap_or_default()
}

/// `s` as a sentence: capitalised, ending with a full stop.
fn sentence(s: &str) -> String {
    let mut out = capitalize(s);
    if !out.is_empty() && !out.ends_with('.') {
        out.push('.');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flash_round_trip_and_garbage() {
        let v = encode_flash(FlashKind::Error, "nope <b>");
        let f = decode_flash(&v).unwrap();
        assert_eq!(f.kind, FlashKind::Error);
        assert_eq!(f.text, "nope <b>");
        assert!(decode_flash("x.abc").is_none());
        assert!(decode_flash("s.!!!").is_none());
        assert!(decode_flash("nodot").is_none());
    }

    #[test]
    fn bearer_parsing() {
        let mut h = HeaderMap::new();
        assert!(bearer(&h).is_none());
        h.insert(header::AUTHORIZATION, "Bearer abc".parse().unwrap());
        assert_eq!(bearer(&h).unwrap().unwrap(), "abc");
        h.insert(header::AUTHORIZATION, "Basic abc".parse().unwrap());
        assert!(bearer(&h).unwrap().is_err());
    }
}
