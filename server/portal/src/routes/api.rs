//! The JSON API under `/api/v1`, documented by the OpenAPI document at `/api/openapi.json`.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::IntoResponse;
use portal_protocol::api::{
    AdminUser, CreatedToken, ErrorBody, Health, Me, NewToken, RobotInfo, RobotStatus, TokenInfo, UpdateMe, UpdateUser,
};
use portal_store::AuditActor;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use super::CurrentUser;
use crate::accounts;
use crate::app::AppState;
use crate::error::{AppError, AppResult};
use crate::extract::{ApiJson, PathParams};
use crate::views;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "Robot Benchmark Portal API",
        description = "Authenticate with `Authorization: Bearer <token>`; create tokens on your account page or with `portal admin create-token`. Errors are `{\"error\", \"code\"}` objects."
    ),
    paths(
        me, update_me, notifications, set_notifications, list_tokens, create_token, revoke_token, admin_users, admin_update_user, add_reviewer, remove_reviewer, robots,
        super::robots::worker_socket, super::robots::api_estop, super::robots::api_set_mode,
        super::canaries::list, super::canaries::start, super::canaries::reverify,
        super::submissions::create, super::submissions::validate, super::submissions::list, super::submissions::show, super::submissions::cancel, super::submissions::resume, super::agents::control, super::agents::session, super::agents::relay, super::submissions::withdraw, super::submissions::rerun, super::submissions::reevaluate,
        super::submissions::package, super::submissions::example, super::submissions::worker_package,
        super::episodes::upload, super::episodes::list, super::episodes::show, super::episodes::recording, super::episodes::video, super::episodes::delete, super::episodes::api_review,
        super::datasets::api_list, super::datasets::api_show, super::datasets::api_create, super::datasets::file,
        super::teleop::socket, super::teleop::discard_take, super::teleop::worker_assist_package,
        super::results::api, super::results::compare_api, super::results::boards, super::results::video, super::results::events,
        super::ops::healthz, super::ops::readyz
    ),
    components(schemas(portal_protocol::api::SubmissionStatus, portal_protocol::api::TrialStatus, portal_protocol::api::SubmissionCreated, portal_protocol::api::PackageCheck, portal_protocol::api::EpisodeInfo, portal_protocol::api::EpisodeReceipt, portal_protocol::dataset::EpisodePage, portal_protocol::dataset::ReleaseInfo, portal_protocol::dataset::ReleaseManifest, portal_protocol::dataset::NewRelease, portal_protocol::dataset::DatasetCard, portal_protocol::dataset::Selection, portal_protocol::dataset::TaskStats, portal_protocol::dataset::Changelog, portal_protocol::dataset::ManifestFile, portal_protocol::dataset::ReleaseEpisodeInfo, portal_protocol::dataset::BuildProgress, portal_protocol::ReleaseState, portal_protocol::DataSplit, portal_protocol::EpisodeSource, portal_protocol::QaStatus, portal_protocol::ReviewState, portal_protocol::EpisodeQuality, portal_protocol::dataset::ReviewDecision, portal_protocol::api::Leaderboard, portal_protocol::api::LeaderboardRow, portal_protocol::api::BoardInfo, portal_protocol::CellClass, portal_protocol::api::Stats, portal_protocol::api::Results, portal_protocol::api::VideoInfo, portal_protocol::api::OfflineMetric, RobotInfo, RobotStatus, portal_protocol::RobotMode, portal_protocol::api::CanaryInfo, portal_protocol::api::CanaryReason, portal_protocol::api::CanaryState, portal_protocol::api::CanaryMethod, portal_protocol::api::ReverifyRequest, portal_protocol::api::ReverifyReport, portal_protocol::api::ReverifyAction, portal_protocol::api::Reverify, portal_protocol::api::EStopRequest, portal_protocol::api::EStopReport, portal_protocol::api::ModeRequest, portal_protocol::api::ModeReport, portal_protocol::api::AfterStop, portal_protocol::api::Delivery, portal_protocol::teleop::Limits, Me, UpdateMe, portal_protocol::api::Notifications, portal_protocol::api::SetNotifications, portal_protocol::api::QuotaStatus, TokenInfo, NewToken, CreatedToken, AdminUser, UpdateUser, ErrorBody, Health)),
    modifiers(&BearerAuth),
    security(("bearer" = []))
)]
pub struct ApiDoc;

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme("bearer", SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()));
    }
}

pub async fn openapi() -> impl IntoResponse {
    Json(ApiDoc::openapi())
}

/// The caller's account.
#[utoipa::path(get, path = "/api/v1/me", tag = "account",
    responses((status = 200, body = Me), (status = 401, body = ErrorBody)))]
pub async fn me(State(app): State<AppState>, CurrentUser(user): CurrentUser) -> AppResult<Json<Me>> {
    let quota = app.submissions().quota_status(&user).await?;
    Ok(Json(views::me(&user, quota)))
}

/// Change the caller's display name.
#[utoipa::path(patch, path = "/api/v1/me", tag = "account", request_body = UpdateMe,
    responses((status = 200, body = Me), (status = 400, body = ErrorBody), (status = 415, body = ErrorBody), (status = 422, body = ErrorBody)))]
pub async fn update_me(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    ApiJson(body): ApiJson<UpdateMe>,
) -> AppResult<Json<Me>> {
    let mut user = user;
    if let Some(name) = body.display_name {
        let name = accounts::clean_display_name(&name).map_err(AppError::Invalid)?;
        user = app.store.set_display_name(user.id, &name).await?;
    }
    let quota = app.submissions().quota_status(&user).await?;
    Ok(Json(views::me(&user, quota)))
}

/// How the caller is told that their work is done (`docs/notifications.md`).
#[utoipa::path(get, path = "/api/v1/me/notifications", tag = "account",
    responses((status = 200, body = portal_protocol::api::Notifications), (status = 401, body = ErrorBody)))]
pub async fn notifications(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
) -> AppResult<Json<portal_protocol::api::Notifications>> {
    Ok(Json(crate::notify::settings(app.store.as_ref(), user.id, app.mailer.is_some()).await?))
}

/// Sets the whole choice: e-mail (where the portal sends it) and/or a webhook URL.
#[utoipa::path(put, path = "/api/v1/me/notifications", tag = "account", request_body = portal_protocol::api::SetNotifications,
    responses((status = 200, body = portal_protocol::api::Notifications), (status = 401, body = ErrorBody), (status = 415, body = ErrorBody),
        (status = 422, body = ErrorBody, description = "e-mail on a portal that sends none, or a webhook URL that is not a public http(s) endpoint")))]
pub async fn set_notifications(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    ApiJson(body): ApiJson<portal_protocol::api::SetNotifications>,
) -> AppResult<Json<portal_protocol::api::Notifications>> {
    Ok(Json(crate::notify::save(&app.notifier(), user.id, body).await?))
}

/// The caller's API tokens, newest first (secrets are never returned).
#[utoipa::path(get, path = "/api/v1/tokens", tag = "account",
    responses((status = 200, body = [TokenInfo]), (status = 401, body = ErrorBody)))]
pub async fn list_tokens(State(app): State<AppState>, CurrentUser(user): CurrentUser) -> AppResult<Json<Vec<TokenInfo>>> {
    let tokens = app.store.list_api_tokens(user.id).await?;
    Ok(Json(tokens.iter().map(views::token_info).collect()))
}

/// Create an API token; the response holds its secret, which is never shown again.
#[utoipa::path(post, path = "/api/v1/tokens", tag = "account", request_body = NewToken,
    responses((status = 201, body = CreatedToken), (status = 422, body = ErrorBody)))]
pub async fn create_token(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    ApiJson(body): ApiJson<NewToken>,
) -> AppResult<(StatusCode, Json<CreatedToken>)> {
    let (token, secret) = accounts::issue_api_token(app.store.as_ref(), user.id, &body.name, body.expires_days).await?;
    Ok((StatusCode::CREATED, Json(CreatedToken { token: views::token_info(&token), secret })))
}

/// Revoke one of the caller's tokens.
#[utoipa::path(delete, path = "/api/v1/tokens/{id}", tag = "account",
    params(("id" = i64, Path, description = "token id")),
    responses((status = 204), (status = 404, body = ErrorBody)))]
pub async fn revoke_token(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<StatusCode> {
    app.store.revoke_api_token(user.id, id, portal_store::now_millis()).await.map_err(|e| match e {
        portal_store::StoreError::NotFound(_) => AppError::not_found("API token"),
        e => e.into(),
    })?;
    Ok(StatusCode::NO_CONTENT)
}

/// Every account (admins only).
#[utoipa::path(get, path = "/api/v1/admin/users", tag = "admin",
    responses((status = 200, body = [AdminUser]), (status = 403, body = ErrorBody)))]
pub async fn admin_users(State(app): State<AppState>) -> AppResult<Json<Vec<AdminUser>>> {
    let users = app.store.list_users().await?;
    Ok(Json(users.iter().map(views::admin_user).collect()))
}

/// Change a user's role or disable/enable them (admins only; audited).
#[utoipa::path(patch, path = "/api/v1/admin/users/{id}", tag = "admin", request_body = UpdateUser,
    params(("id" = i64, Path, description = "user id")),
    responses((status = 200, body = AdminUser), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
pub async fn admin_update_user(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    ApiJson(body): ApiJson<UpdateUser>,
) -> AppResult<Json<AdminUser>> {
    let actor = AuditActor::user(me.id);
    let mut user = app.store.user(id).await?.ok_or_else(|| AppError::not_found("user"))?;
    if let Some(role) = body.role.filter(|r| *r != user.role) {
        user = app.store.set_user_role(actor, id, role).await?;
    }
    if let Some(disabled) = body.disabled.filter(|d| *d != user.disabled) {
        user = app.store.set_user_disabled(actor, id, disabled).await?;
    }
    Ok(Json(views::admin_user(&user)))
}

/// Lets user `reviewer` review the takes of operator `id` (admins only; audited): they then
/// see those takes and decide their review state. Idempotent.
#[utoipa::path(put, path = "/api/v1/admin/users/{id}/reviewers/{reviewer}", tag = "admin",
    params(("id" = i64, Path, description = "the operator"), ("reviewer" = i64, Path, description = "the reviewer")),
    responses((status = 204), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody, description = "oneself, or a user who records or reviews no takes")))]
pub async fn add_reviewer(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams((id, reviewer)): PathParams<(i64, i64)>,
) -> AppResult<StatusCode> {
    crate::episodes::review::set_reviewer(app.store.as_ref(), &me, id, reviewer, true).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// No longer lets user `reviewer` review operator `id`'s takes (admins only; audited).
#[utoipa::path(delete, path = "/api/v1/admin/users/{id}/reviewers/{reviewer}", tag = "admin",
    params(("id" = i64, Path, description = "the operator"), ("reviewer" = i64, Path, description = "the reviewer")),
    responses((status = 204), (status = 404, body = ErrorBody)))]
pub async fn remove_reviewer(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams((id, reviewer)): PathParams<(i64, i64)>,
) -> AppResult<StatusCode> {
    crate::episodes::review::set_reviewer(app.store.as_ref(), &me, id, reviewer, false).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Every registered robot cell and its status (public).
#[utoipa::path(get, path = "/api/v1/robots", tag = "robots", security(()),
    responses((status = 200, body = [RobotInfo])))]
pub async fn robots(State(app): State<AppState>) -> AppResult<Json<Vec<RobotInfo>>> {
    let now = portal_store::now_millis();
    let rows = app.store.robots().await?;
    Ok(Json(rows.iter().map(|r| views::robot_info(r, now, app.config.robot_stale_after_ms())).collect()))
}
