//! Canary runs of a robot (`docs/scheduling.md`, Canary runs): its blocks, a block on demand,
//! and what becomes of the trials a failed block marked. Admins only.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use portal_protocol::api::{CanaryInfo, CanaryReason, ReverifyAction, ReverifyReport, ReverifyRequest};
use portal_store::AuditActor;
use portal_web::FlashKind;

use super::CurrentUser;
use crate::app::AppState;
use crate::context::redirect_with_flash;
use crate::error::{AppError, AppResult};
use crate::extract::{ApiJson, PageForm, PathParams};

async fn robot(app: &AppState, id: i64) -> AppResult<portal_store::Robot> {
    app.store.robot(id).await?.ok_or_else(|| AppError::not_found("robot"))
}

/// A robot's canary blocks, newest first (at most 100).
#[utoipa::path(get, path = "/api/v1/admin/robots/{id}/canaries", tag = "robots",
    params(("id" = i64, Path, description = "robot id")),
    responses((status = 200, body = [CanaryInfo]), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn list(State(app): State<AppState>, PathParams(id): PathParams<i64>) -> AppResult<Json<Vec<CanaryInfo>>> {
    robot(&app, id).await?;
    Ok(Json(app.store.canaries(id, 100).await?.iter().map(crate::views::canary_info).collect()))
}

/// Schedules a canary block on the robot now; it runs before anything else queued for it.
#[utoipa::path(post, path = "/api/v1/admin/robots/{id}/canaries", tag = "robots",
    params(("id" = i64, Path, description = "robot id")),
    responses((status = 201, body = CanaryInfo), (status = 404, body = portal_protocol::api::ErrorBody),
        (status = 409, body = portal_protocol::api::ErrorBody, description = "a block is running already, or the cell has no reference policy")))]
pub async fn start(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<(StatusCode, Json<CanaryInfo>)> {
    let robot = robot(&app, id).await?;
    match app.canaries().request(&robot, CanaryReason::Admin).await? {
        Some(c) => {
            app.store.record_audit(AuditActor::user(me.id), "robot.canary", &robot.audit_target(), &format!("block #{}", c.id)).await?;
            Ok((StatusCode::CREATED, Json(crate::views::canary_info(&c))))
        }
        None => Err(AppError::Conflict(format!("robot {} is running a canary block already", robot.name))),
    }
}

pub async fn start_form(State(app): State<AppState>, me: CurrentUser, PathParams(id): PathParams<i64>) -> AppResult<Response> {
    let to = format!("/admin/robots/{id}#canaries");
    Ok(match start(State(app), me, PathParams(id)).await {
        Ok((_, Json(c))) => {
            redirect_with_flash(&to, FlashKind::Success, &format!("Canary block #{} is queued; it runs next on this cell.", c.id))
        }
        Err(e @ AppError::Conflict(_)) => {
            redirect_with_flash(&to, FlashKind::Error, &format!("{}.", crate::context::capitalize(&e.to_string())))
        }
        Err(e) => return Err(e),
    })
}

/// Re-queues or clears the robot's trials marked for re-verification (all of them, or those
/// listed).
#[utoipa::path(post, path = "/api/v1/admin/robots/{id}/reverify", tag = "robots", request_body = ReverifyRequest,
    params(("id" = i64, Path, description = "robot id")),
    responses((status = 200, body = ReverifyReport), (status = 404, body = portal_protocol::api::ErrorBody),
        (status = 422, body = portal_protocol::api::ErrorBody)))]
pub async fn reverify(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    ApiJson(req): ApiJson<ReverifyRequest>,
) -> AppResult<Json<ReverifyReport>> {
    robot(&app, id).await?;
    if req.trials.as_ref().is_some_and(|t| t.len() > 10_000) {
        return Err(AppError::Invalid("at most 10000 trials at once".into()));
    }
    let n =
        crate::evaluation::canaries::reverify(app.store.as_ref(), id, req.action, req.trials.as_deref(), AuditActor::user(me.id)).await?;
    if req.action == ReverifyAction::Requeue && n > 0 {
        app.signals.wake_scheduler();
    }
    app.signals.results_changed();
    let still_marked = app.store.reverify_trials(id).await?.len() as i64;
    Ok(Json(ReverifyReport { action: req.action, trials: n as i64, still_marked }))
}

#[derive(serde::Deserialize)]
pub struct ReverifyForm {
    #[serde(default)]
    action: String,
}

pub async fn reverify_form(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    PageForm(form): PageForm<ReverifyForm>,
) -> AppResult<Response> {
    let action: ReverifyAction =
        form.action.parse().map_err(|_| AppError::Invalid(format!("unknown action {:.20}; expected requeue or clear", form.action)))?;
    let Json(done) = reverify(State(app), CurrentUser(me), PathParams(id), ApiJson(ReverifyRequest { action, trials: None })).await?;
    let msg = match action {
        ReverifyAction::Requeue => format!("{} trials are queued again; their old results are replaced when they run.", done.trials),
        ReverifyAction::Clear => format!("{} trials keep their results; the marks are cleared.", done.trials),
    };
    Ok(redirect_with_flash(&format!("/admin/robots/{id}#canaries"), FlashKind::Success, &msg))
}
