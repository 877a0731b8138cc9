use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use portal_web::pages::{AccountPage, FormErrors, OneTimeSecret};
use portal_web::{FlashKind, fmt_time};
use serde::Deserialize;

use super::CurrentUser;
use crate::accounts;
use crate::app::AppState;
use crate::context::{RequestContext, redirect_with_flash};
use crate::error::{AppError, AppResult};
use crate::extract::{PageForm, PathParams};
use crate::views;

async fn render(
    app: &AppState,
    ctx: &RequestContext,
    user: &portal_store::User,
    secret_once: Option<OneTimeSecret>,
    form: (String, String),
    notify_form: Option<portal_protocol::api::Notifications>,
    errors: FormErrors,
) -> AppResult<AccountPage> {
    let tokens = app.store.list_api_tokens(user.id).await?;
    let notify = match notify_form {
        Some(n) => n,
        None => crate::notify::settings(app.store.as_ref(), user.id, app.mailer.is_some()).await?,
    };
    Ok(AccountPage {
        layout: ctx.layout("Account"),
        email: user.email.clone(),
        display_name: user.display_name.clone(),
        role: user.role.to_string(),
        member_since: fmt_time(user.created_at),
        tokens: tokens.iter().map(views::token_row).collect(),
        secret_once,
        token_name: form.0,
        token_expires_days: form.1,
        notify_email: notify.email,
        notify_webhook: notify.webhook_url,
        email_available: notify.email_available,
        errors,
    })
}

pub async fn page(State(app): State<AppState>, ctx: RequestContext, CurrentUser(user): CurrentUser) -> AppResult<AccountPage> {
    render(&app, &ctx, &user, None, Default::default(), None, FormErrors::default()).await
}

#[derive(Deserialize)]
pub struct TokenForm {
    #[serde(default)]
    name: String,
    #[serde(default)]
    expires_days: String,
}

pub async fn create_token(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(user): CurrentUser,
    PageForm(form): PageForm<TokenForm>,
) -> AppResult<Response> {
    let mut errors = FormErrors::default();
    let name = accounts::clean_token_name(&form.name).map_err(|e| errors.add("name", e)).ok();
    let days = match form.expires_days.trim() {
        "" => Some(None),
        s => match s.parse::<u32>() {
            Ok(d) => accounts::check_token_days(Some(d)).map_err(|e| errors.add("expires_days", e)).ok(),
            Err(_) => {
                errors.add("expires_days", "enter a whole number of days, or leave it empty");
                None
            }
        },
    };
    let echo = (form.name.chars().take(accounts::MAX_NAME).collect::<String>(), form.expires_days.chars().take(8).collect::<String>());
    let (Some(name), Some(days)) = (name, days) else {
        let page = render(&app, &ctx, &user, None, echo, None, errors).await?;
        return Ok((StatusCode::UNPROCESSABLE_ENTITY, page).into_response());
    };
    let (token, secret) = accounts::issue_api_token(app.store.as_ref(), user.id, &name, days).await?;
    tracing::info!(user_id = user.id, token_id = token.id, "API token created");
    let shown = OneTimeSecret::api_token(&token.name, secret);
    let page = render(&app, &ctx, &user, Some(shown), Default::default(), None, FormErrors::default()).await?;
    let mut res = page.into_response();
    // The secret is in this page only: keep it out of every cache.
    res.headers_mut().insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    Ok(res)
}

pub async fn revoke_token(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Response> {
    match app.store.revoke_api_token(user.id, id, portal_store::now_millis()).await {
        Ok(()) => {
            tracing::info!(user_id = user.id, token_id = id, "API token revoked");
            Ok(redirect_with_flash("/account#tokens", FlashKind::Success, "Token revoked."))
        }
        Err(portal_store::StoreError::NotFound(_)) => Err(AppError::not_found("API token")),
        Err(e) => Err(e.into()),
    }
}

#[derive(Deserialize)]
pub struct NotificationsForm {
    /// A checkbox: present when ticked.
    #[serde(default)]
    email: Option<String>,
    #[serde(default)]
    webhook_url: String,
}

pub async fn save_notifications(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(user): CurrentUser,
    PageForm(form): PageForm<NotificationsForm>,
) -> AppResult<Response> {
    let set = portal_protocol::api::SetNotifications { email: form.email.is_some(), webhook_url: form.webhook_url.clone() };
    match crate::notify::save(&app.notifier(), user.id, set).await {
        Ok(saved) => {
            let said = match (saved.email, saved.webhook_url.is_empty()) {
                (true, false) => "by e-mail and webhook",
                (true, true) => "by e-mail",
                (false, false) => "by webhook",
                (false, true) => "never (notifications are off)",
            };
            Ok(redirect_with_flash(
                "/account#notifications",
                FlashKind::Success,
                &format!("Saved: you are told when your work is done {said}."),
            ))
        }
        Err(AppError::Invalid(why)) => {
            let mut errors = FormErrors::default();
            errors.add("webhook_url", why);
            let echo = portal_protocol::api::Notifications {
                email: form.email.is_some(),
                webhook_url: form.webhook_url.chars().take(crate::notify::webhook::MAX_URL).collect(),
                email_available: app.mailer.is_some(),
            };
            let page = render(&app, &ctx, &user, None, Default::default(), Some(echo), errors).await?;
            Ok((StatusCode::UNPROCESSABLE_ENTITY, page).into_response())
        }
        Err(e) => Err(e),
    }
}

/// Sends a test notice by the saved choice now, and says how it went.
pub async fn test_notification(State(app): State<AppState>, CurrentUser(user): CurrentUser) -> AppResult<Response> {
    Ok(match app.notifier().test(&user).await {
        Ok(said) => redirect_with_flash("/account#notifications", FlashKind::Success, &said),
        Err(why) => redirect_with_flash("/account#notifications", FlashKind::Error, &format!("No test notification was sent: {why}.")),
    })
}
