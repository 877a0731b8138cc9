use std::net::SocketAddr;

use axum::extract::{ConnectInfo, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Redirect, Response};
use portal_protocol::Role;
use portal_web::FlashKind;
use portal_web::pages::{FormErrors, LoginPage, SignupPage};
use serde::Deserialize;

use crate::accounts::{self, SignUp, SignUpError};
use crate::app::AppState;
use crate::context::{
    Principal, RequestContext, SESSION_COOKIE, append_cookie, capitalize, redirect_with_flash, removal_cookie, session_cookie,
};
use crate::error::{AppError, AppResult};
use crate::extract::{PageForm, QueryParams};

/// Only a path on this site, so a crafted link cannot bounce a fresh login to another one.
/// The candidate is parsed the way browsers parse it (WHATWG: tabs and newlines dropped, `\`
/// read as `/`), must stay on the same origin, and what is returned is the parsed path and
/// query, percent-encoded, never the raw text.
fn safe_next(next: Option<&str>) -> String {
    let Some(n) = next.filter(|n| n.starts_with('/') && n.len() < 2000) else { return "/".to_owned() };
    let base = url::Url::parse("http://portal.invalid/").expect("a valid base URL");
    match base.join(n) {
        Ok(u) if u.origin() == base.origin() => match u.query() {
            Some(q) => format!("{}?{q}", u.path()),
            None => u.path().to_owned(),
        },
        _ => "/".to_owned(),
    }
}

#[derive(Deserialize)]
pub struct NextQuery {
    next: Option<String>,
}

pub async fn login_page(ctx: RequestContext, QueryParams(q): QueryParams<NextQuery>) -> Response {
    if ctx.user().is_some() {
        return Redirect::to(&safe_next(q.next.as_deref())).into_response();
    }
    LoginPage { layout: ctx.layout("Log in"), email: String::new(), next: safe_next(q.next.as_deref()), error: None }.into_response()
}

#[derive(Deserialize)]
pub struct LoginForm {
    #[serde(default)]
    email: String,
    #[serde(default)]
    password: String,
    next: Option<String>,
}

pub async fn login(
    State(app): State<AppState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: axum::http::HeaderMap,
    ctx: RequestContext,
    PageForm(form): PageForm<LoginForm>,
) -> AppResult<Response> {
    let account = form.email.trim().to_lowercase();
    let client = crate::auth::client::client_ip(peer.ip(), &headers, &app.config.trusted_proxies);
    app.limiter.check(client, Some(&account)).map_err(|retry_after_secs| AppError::RateLimited { retry_after_secs })?;
    let next = safe_next(form.next.as_deref());
    let user = match accounts::authenticate(app.store.as_ref(), &form.email, &form.password).await? {
        Ok(user) => user,
        Err(failure) => {
            tracing::info!(email = %account, reason = ?failure, "login refused");
            let page = LoginPage {
                layout: ctx.layout("Log in"),
                email: form.email.chars().take(accounts::MAX_EMAIL).collect(),
                next,
                error: Some(capitalize(failure.message())),
            };
            return Ok((StatusCode::UNAUTHORIZED, page).into_response());
        }
    };
    // A new session id at every login (no session fixation); the old one, if any, ends.
    if let Principal::Session { token_hash, .. } = &ctx.principal {
        app.store.delete_session(token_hash).await?;
    }
    let secret = accounts::start_session(app.store.as_ref(), &user, app.config.session_ttl_secs).await?;
    tracing::info!(user_id = user.id, "logged in");
    let mut res = redirect_with_flash(&next, FlashKind::Success, &format!("Welcome back, {}.", user.display_name));
    append_cookie(&mut res, &session_cookie(app.config.session_ttl_secs, secret));
    Ok(res)
}

pub async fn signup_page(State(app): State<AppState>, ctx: RequestContext) -> AppResult<Response> {
    if !app.config.open_signup {
        return Err(AppError::Forbidden("sign-up is closed on this portal; ask an admin for an account".into()));
    }
    if ctx.user().is_some() {
        return Ok(Redirect::to("/account").into_response());
    }
    Ok(SignupPage { layout: ctx.layout("Sign up"), email: String::new(), display_name: String::new(), errors: FormErrors::default() }
        .into_response())
}

#[derive(Deserialize)]
pub struct SignupForm {
    #[serde(default)]
    email: String,
    #[serde(default)]
    display_name: String,
    #[serde(default)]
    password: String,
}

pub async fn signup(
    State(app): State<AppState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: axum::http::HeaderMap,
    ctx: RequestContext,
    PageForm(form): PageForm<SignupForm>,
) -> AppResult<Response> {
    if !app.config.open_signup {
        return Err(AppError::Forbidden("sign-up is closed on this portal; ask an admin for an account".into()));
    }
    let client = crate::auth::client::client_ip(peer.ip(), &headers, &app.config.trusted_proxies);
    app.limiter.check(client, None).map_err(|retry_after_secs| AppError::RateLimited { retry_after_secs })?;
    // Echo back what was typed (bounded), never the password.
    let email_echo: String = form.email.chars().take(accounts::MAX_EMAIL).collect();
    let name_echo: String = form.display_name.chars().take(accounts::MAX_NAME).collect();
    let input = SignUp { email: form.email, display_name: form.display_name, password: form.password };
    match accounts::sign_up(app.store.as_ref(), input, Role::Researcher, None).await {
        Ok(user) => {
            tracing::info!(user_id = user.id, "signed up");
            let secret = accounts::start_session(app.store.as_ref(), &user, app.config.session_ttl_secs).await?;
            let mut res =
                redirect_with_flash("/account", FlashKind::Success, &format!("Welcome, {}! Your account is ready.", user.display_name));
            append_cookie(&mut res, &session_cookie(app.config.session_ttl_secs, secret));
            Ok(res)
        }
        Err(SignUpError::Invalid(errors)) => Ok((
            StatusCode::UNPROCESSABLE_ENTITY,
            SignupPage { layout: ctx.layout("Sign up"), email: email_echo, display_name: name_echo, errors },
        )
            .into_response()),
        Err(SignUpError::Other(e)) => Err(e),
    }
}

pub async fn logout(State(app): State<AppState>, ctx: RequestContext) -> AppResult<Response> {
    if let Principal::Session { token_hash, .. } = &ctx.principal {
        app.store.delete_session(token_hash).await?;
    }
    let mut res = redirect_with_flash("/", FlashKind::Info, "You are logged out.");
    append_cookie(&mut res, &removal_cookie(SESSION_COOKIE));
    Ok(res)
}

#[cfg(test)]
mod tests {
    #[test]
    fn next_is_local_only() {
        use super::safe_next;
        assert_eq!(safe_next(Some("/account")), "/account");
        assert_eq!(safe_next(Some("//evil.example")), "/");
        assert_eq!(safe_next(Some("https://evil.example")), "/");
        assert_eq!(safe_next(Some("/\\evil.example")), "/");
        assert_eq!(safe_next(None), "/");
        // Browsers drop tabs and newlines, so these are `//evil.example/`.
        assert_eq!(safe_next(Some("/\t/evil.example/")), "/");
        assert_eq!(safe_next(Some("/\r\n/evil.example/")), "/");
        assert_eq!(safe_next(Some("/\n\\evil.example")), "/");
        // What stays on the site comes back parsed: no raw control characters in a header.
        assert_eq!(safe_next(Some("/account?tab=tokens")), "/account?tab=tokens");
        assert_eq!(safe_next(Some("/a\r\nSet-Cookie: x")), "/aSet-Cookie:%20x");
        assert_eq!(safe_next(Some("/leaderboard/scooping?cell_class=panda-real")), "/leaderboard/scooping?cell_class=panda-real");
    }
}
