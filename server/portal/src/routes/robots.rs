use axum::body::Bytes;
use axum::extract::State;
use axum::extract::ws::WebSocketUpgrade;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use portal_protocol::Task;
use portal_protocol::worker::{self, ServerMessage};
use portal_store::{AuditActor, Hold, RobotMode, now_millis};
use portal_web::FlashKind;
use portal_web::pages::{AdminRobotPage, AdminRobotsPage, FormErrors, OneTimeSecret, RobotsPage, TaskChoice};

use super::CurrentUser;
use crate::app::AppState;
use crate::context::{RequestContext, redirect_with_flash};
use crate::error::{AppError, AppResult};
use crate::extract::PathParams;
use crate::workers::WorkerCommand;
use crate::{robots, views};

pub async fn page(State(app): State<AppState>, ctx: RequestContext) -> AppResult<RobotsPage> {
    let now = now_millis();
    let rows = app.store.robots().await?;
    Ok(RobotsPage {
        layout: ctx.layout("Robots"),
        robots: rows.iter().map(|r| views::robot_row(r, now, app.config.robot_stale_after_ms())).collect(),
    })
}

struct RegisterForm {
    name: String,
    robot_type: String,
    sim: bool,
    tasks: Vec<String>,
}

impl RegisterForm {
    fn blank() -> Self {
        RegisterForm { name: String::new(), robot_type: "panda".into(), sim: false, tasks: Vec::new() }
    }

    /// Repeated `task` checkboxes do not fit serde's form decoding, so parse by hand.
    fn parse(body: &[u8]) -> Self {
        let mut f = RegisterForm { name: String::new(), robot_type: String::new(), sim: false, tasks: Vec::new() };
        for (k, v) in url::form_urlencoded::parse(body) {
            match &*k {
                "name" => f.name = v.chars().take(200).collect(),
                "robot_type" => f.robot_type = v.chars().take(200).collect(),
                "sim" => f.sim = v == "true",
                "task" if f.tasks.len() < 16 => f.tasks.push(v.chars().take(40).collect()),
                _ => {}
            }
        }
        f
    }
}

async fn admin_list(
    app: &AppState,
    ctx: &RequestContext,
    form: RegisterForm,
    secret_once: Option<OneTimeSecret>,
    errors: FormErrors,
) -> AppResult<AdminRobotsPage> {
    let now = now_millis();
    let rows = app.store.robots().await?;
    Ok(AdminRobotsPage {
        layout: ctx.layout("Robot cells"),
        robots: rows.iter().map(|r| views::robot_row(r, now, app.config.robot_stale_after_ms())).collect(),
        secret_once,
        tasks: Task::ALL.iter().map(|t| TaskChoice { name: t.as_str(), checked: form.tasks.iter().any(|x| x == t.as_str()) }).collect(),
        name: form.name,
        robot_type: form.robot_type,
        sim: form.sim,
        errors,
    })
}

pub async fn admin_page(State(app): State<AppState>, ctx: RequestContext) -> AppResult<AdminRobotsPage> {
    admin_list(&app, &ctx, RegisterForm::blank(), None, FormErrors::default()).await
}

fn no_store(page: impl IntoResponse) -> Response {
    let mut res = page.into_response();
    res.headers_mut().insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    res
}

pub async fn register(State(app): State<AppState>, ctx: RequestContext, CurrentUser(me): CurrentUser, body: Bytes) -> AppResult<Response> {
    let form = RegisterForm::parse(&body);
    let mut errors = FormErrors::default();
    if let Err(e) = robots::clean_robot_name(&form.name) {
        errors.add("name", e);
    }
    if let Err(e) = robots::clean_robot_type(&form.robot_type) {
        errors.add("robot_type", e);
    }
    if let Err(e) = robots::parse_tasks(&form.tasks) {
        errors.add("tasks", e);
    }
    if !errors.is_empty() {
        let page = admin_list(&app, &ctx, form, None, errors).await?;
        return Ok((StatusCode::UNPROCESSABLE_ENTITY, page).into_response());
    }
    match robots::register(app.store.as_ref(), AuditActor::user(me.id), &form.name, &form.robot_type, form.sim, &form.tasks).await {
        Ok((robot, secret)) => {
            tracing::info!(robot_id = robot.id, robot = %robot.name, "robot registered");
            let issued = OneTimeSecret::robot_token(&robot.name, secret);
            Ok(no_store(admin_list(&app, &ctx, RegisterForm::blank(), Some(issued), FormErrors::default()).await?))
        }
        // Every field was checked above; what remains is a taken name.
        Err(AppError::Conflict(m)) => {
            let mut errors = FormErrors::default();
            errors.add("name", m);
            let page = admin_list(&app, &ctx, form, None, errors).await?;
            Ok((StatusCode::UNPROCESSABLE_ENTITY, page).into_response())
        }
        Err(e) => Err(e),
    }
}

/// Episodes per page of a robot's page.
const EPISODE_PAGE: i64 = 25;

#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotPageQuery {
    /// The cursor of the previous page's last episode.
    episodes_after: Option<String>,
}

async fn detail(
    app: &AppState,
    ctx: &RequestContext,
    id: i64,
    secret_once: Option<OneTimeSecret>,
    q: RobotPageQuery,
) -> AppResult<AdminRobotPage> {
    let robot = app.store.robot(id).await?.ok_or_else(|| AppError::not_found("robot"))?;
    let events = app.store.robot_events(id, 200).await?;
    let last_self_check = events
        .iter()
        .find(|e| e.kind.starts_with("self_check"))
        .map(|e| {
            format!(
                "{} — {}{}",
                portal_web::fmt_time(e.created_at),
                if e.kind == "self_check_passed" { "passed" } else { "FAILED" },
                if e.detail.is_empty() { String::new() } else { format!(": {}", e.detail) }
            )
        })
        .unwrap_or_else(|| "never".into());
    let after = q.episodes_after.as_deref().map(crate::datasets::catalogue::parse_cursor).transpose()?;
    let filter = portal_store::EpisodeFilter { robot_id: Some(id), after, limit: EPISODE_PAGE + 1, ..Default::default() };
    let episodes = app.store.episodes(filter).await?;
    // Evaluation recordings link to the submission whose trial they are.
    let ids: Vec<String> = episodes.iter().filter(|e| e.source == portal_protocol::EpisodeSource::Policy).map(|e| e.id.clone()).collect();
    let trials: std::collections::HashMap<String, i64> =
        app.store.trials_of_episodes(&ids).await?.into_iter().map(|(episode, _, submission)| (episode, submission)).collect();
    let wear = app.store.robot_wear(Some(id)).await?.pop().unwrap_or_default();
    let canaries = app.store.canaries(id, 100).await?;
    let marked = app.store.reverify_trials(id).await?;
    Ok(AdminRobotPage {
        wear: views::wear_rows(&wear),
        canary_policy: robot.task_list().first().map(|task| crate::evaluation::canaries::reference_policy(&robot).label(*task)),
        canary_chart: views::canary_chart(&canaries),
        canaries: views::canary_rows(&canaries),
        marked: views::marked_rows(&marked),
        layout: ctx.layout(format!("Robot {}", robot.name)),
        robot: views::robot_row(&robot, now_millis(), app.config.robot_stale_after_ms()),
        last_self_check,
        events: events.iter().map(views::event_row).collect(),
        episodes_first_href: q.episodes_after.is_some().then(|| format!("/admin/robots/{id}#episodes")),
        episodes_older_href: (episodes.len() as i64 > EPISODE_PAGE)
            .then(|| episodes.get(EPISODE_PAGE as usize - 1))
            .flatten()
            .map(|e| format!("/admin/robots/{id}?episodes_after={}#episodes", crate::datasets::catalogue::cursor_of(e))),
        episodes: episodes
            .iter()
            .take(EPISODE_PAGE as usize)
            .map(|e| portal_web::pages::EpisodeRow { submission: trials.get(&e.id).copied(), ..views::episode_row(e) })
            .collect(),
        secret_once,
    })
}

pub async fn admin_detail(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(id): PathParams<i64>,
    crate::extract::QueryParams(q): crate::extract::QueryParams<RobotPageQuery>,
) -> AppResult<AdminRobotPage> {
    detail(&app, &ctx, id, None, q).await
}

pub async fn rotate_token(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Response> {
    let (robot, secret) = robots::rotate_token(app.store.as_ref(), AuditActor::user(me.id), id).await?;
    app.workers.send(id, WorkerCommand::Close(worker::close::REVOKED, "the robot token was revoked".into()));
    let issued = OneTimeSecret::robot_token(&robot.name, secret);
    Ok(no_store(detail(&app, &ctx, id, Some(issued), RobotPageQuery::default()).await?))
}

#[derive(serde::Deserialize)]
pub struct HoldForm {
    #[serde(default)]
    hold: String,
}

pub async fn set_hold(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    crate::extract::PageForm(form): crate::extract::PageForm<HoldForm>,
) -> AppResult<Response> {
    let hold =
        match form.hold.as_str() {
            "clear" => None,
            other => Some(other.parse::<Hold>().map_err(|_| {
                AppError::Invalid(format!("unknown hold {other:.20}; expected quarantined or clear (maintenance is a mode)"))
            })?),
        };
    let said = match hold {
        Some(Hold::Quarantined) => "quarantined",
        None => "cleared",
    };
    let reason = format!("by {}", me.email);
    let robot = app.store.set_robot_hold(Some(AuditActor::user(me.id)), id, hold, &reason).await?;
    Ok(redirect_with_flash(&format!("/admin/robots/{id}"), FlashKind::Success, &format!("{} is {said}.", robot.name)))
}

#[derive(serde::Deserialize)]
pub struct ModeForm {
    #[serde(default)]
    mode: String,
}

/// Admin: evaluation (the scheduler leases it trials), teleop (operators drive it) or
/// maintenance, carried out by the robot's own server (`stops`).
pub async fn set_mode(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    ctx: RequestContext,
    headers: HeaderMap,
    PathParams(id): PathParams<i64>,
    crate::extract::PageForm(form): crate::extract::PageForm<ModeForm>,
) -> AppResult<Response> {
    let mode: RobotMode = form
        .mode
        .parse()
        .map_err(|_| AppError::Invalid(format!("unknown mode {:.20}; expected evaluation, teleop or maintenance", form.mode)))?;
    let to = format!("/admin/robots/{id}");
    match app.stops().set_mode(id, &me, mode, &crate::stops::Forward::of(&headers, &ctx)).await {
        Ok(done) => Ok(redirect_with_flash(&to, flash_kind(done.delivery), &done.message)),
        Err(e @ AppError::Conflict(_)) => {
            Ok(redirect_with_flash(&to, FlashKind::Error, &format!("{}.", crate::context::capitalize(&e.to_string()))))
        }
        Err(e) => Err(e),
    }
}

/// `POST /api/v1/robots/{id}/mode`: the same for API clients (and for another server of the
/// portal relaying an admin's click).
#[utoipa::path(post, path = "/api/v1/robots/{id}/mode", tag = "robots", request_body = portal_protocol::api::ModeRequest,
    params(("id" = i64, Path, description = "robot id")),
    responses((status = 200, body = portal_protocol::api::ModeReport), (status = 404, body = portal_protocol::api::ErrorBody),
        (status = 409, body = portal_protocol::api::ErrorBody, description = "a trial runs on it, or (relayed) its worker is not connected here")))]
pub async fn api_set_mode(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    ctx: RequestContext,
    headers: HeaderMap,
    PathParams(id): PathParams<i64>,
    crate::extract::ApiJson(req): crate::extract::ApiJson<portal_protocol::api::ModeRequest>,
) -> AppResult<axum::Json<portal_protocol::api::ModeReport>> {
    Ok(axum::Json(app.stops().set_mode(id, &me, req.mode, &crate::stops::Forward::of(&headers, &ctx)).await?))
}

#[derive(serde::Deserialize)]
pub struct EStopForm {
    #[serde(default)]
    trial: String,
}

/// Admin e-stop (`stops::Stops::estop`): whatever moves the arm stops, on the robot's own server.
pub async fn estop(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    ctx: RequestContext,
    headers: HeaderMap,
    PathParams(id): PathParams<i64>,
    crate::extract::PageForm(form): crate::extract::PageForm<EStopForm>,
) -> AppResult<Response> {
    let then = after_stop(&form.trial)?;
    let robot = app.store.robot(id).await?.ok_or_else(|| AppError::not_found("robot"))?;
    let done = app.stops().estop(&robot, &me, then, &crate::stops::Forward::of(&headers, &ctx)).await?;
    Ok(redirect_with_flash(&format!("/admin/robots/{id}"), flash_kind(done.delivery), &done.message))
}

/// `POST /api/v1/robots/{id}/estop`: the same for API clients (and for another server of the
/// portal relaying an admin's click).
#[utoipa::path(post, path = "/api/v1/robots/{id}/estop", tag = "robots", request_body = portal_protocol::api::EStopRequest,
    params(("id" = i64, Path, description = "robot id")),
    responses((status = 200, body = portal_protocol::api::EStopReport), (status = 404, body = portal_protocol::api::ErrorBody),
        (status = 409, body = portal_protocol::api::ErrorBody, description = "(relayed) its worker is not connected here")))]
pub async fn api_estop(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    ctx: RequestContext,
    headers: HeaderMap,
    PathParams(id): PathParams<i64>,
    crate::extract::ApiJson(req): crate::extract::ApiJson<portal_protocol::api::EStopRequest>,
) -> AppResult<axum::Json<portal_protocol::api::EStopReport>> {
    let robot = app.store.robot(id).await?.ok_or_else(|| AppError::not_found("robot"))?;
    let then = req.trial.unwrap_or(portal_protocol::api::AfterStop::Requeue);
    Ok(axum::Json(app.stops().estop(&robot, &me, then, &crate::stops::Forward::of(&headers, &ctx)).await?))
}

fn after_stop(raw: &str) -> AppResult<portal_protocol::api::AfterStop> {
    if raw.is_empty() {
        return Ok(portal_protocol::api::AfterStop::Requeue);
    }
    raw.parse().map_err(|_| AppError::Invalid(format!("unknown choice {raw:.20} for the stopped trial; expected requeue or drop")))
}

fn flash_kind(delivery: portal_protocol::api::Delivery) -> FlashKind {
    match delivery {
        portal_protocol::api::Delivery::Undeliverable => FlashKind::Error,
        _ => FlashKind::Success,
    }
}

pub async fn request_self_check(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Response> {
    let robot = app.store.robot(id).await?.ok_or_else(|| AppError::not_found("robot"))?;
    let request_id = now_millis() as u64;
    let to = format!("/admin/robots/{id}");
    if app.workers.send(id, WorkerCommand::Send(ServerMessage::RunSelfCheck { request_id })) {
        app.store.record_audit(AuditActor::user(me.id), "robot.self_check", &robot.audit_target(), "requested").await?;
        Ok(redirect_with_flash(
            &to,
            FlashKind::Info,
            &format!("Self-check requested from {}; its result appears in the history.", robot.name),
        ))
    } else {
        Ok(redirect_with_flash(
            &to,
            FlashKind::Error,
            &format!("{} is not connected to this server; start its worker and try again.", robot.name),
        ))
    }
}

/// The WebSocket robot workers connect to: `Authorization: Bearer <robot token>`, subprotocol
/// `portal.worker.v1` (messages in docs/protocol.md).
#[utoipa::path(get, path = "/api/v1/worker", tag = "robots",
    responses(
        (status = 101, description = "switching to the portal.worker.v1 WebSocket protocol"),
        (status = 400, body = portal_protocol::api::ErrorBody, description = "not a WebSocket upgrade, or the subprotocol is missing"),
        (status = 401, body = portal_protocol::api::ErrorBody, description = "missing, unknown or revoked robot token")))]
pub async fn worker_socket(
    State(app): State<AppState>,
    ctx: RequestContext,
    headers: HeaderMap,
    upgrade: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> AppResult<Response> {
    let robot = ctx.robot().cloned().ok_or_else(|| AppError::Unauthorized("this needs a robot token".into()))?;
    let offered = headers
        .get_all(header::SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|p| p.trim() == worker::SUBPROTOCOL);
    let upgrade = upgrade.map_err(|e| AppError::BadRequest(format!("expected a WebSocket upgrade: {e}")))?;
    if !offered {
        return Err(AppError::BadRequest(format!("request the WebSocket subprotocol {}", worker::SUBPROTOCOL)));
    }
    Ok(upgrade
        .protocols([worker::SUBPROTOCOL])
        .max_message_size(4 * 1024 * 1024)
        .read_buffer_size(worker::READ_BUFFER_BYTES)
        .on_upgrade(move |socket| crate::workers::serve_socket(app.worker_links(), robot, socket)))
}
