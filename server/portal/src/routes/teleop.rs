//! The operator console, its WebSocket and the operator's demonstrations.

use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{RawQuery, State};
use axum::http::{HeaderMap, header};
use axum::response::{IntoResponse, Response};
use portal_protocol::RobotMode;
use portal_protocol::teleop::SUBPROTOCOL;
use portal_store::{EpisodeFilter, now_millis};
use portal_web::pages::{TeleopEpisodesPage, TeleopPage};

use super::CurrentUser;
use crate::app::AppState;
use crate::context::{Principal, RequestContext};
use crate::error::{AppError, AppResult};
use crate::extract::PathParams;
use crate::teleop::console::{self, Opening};
use crate::teleop::relay;
use crate::views;
use portal_web::missing;

/// `?watch=1` and `?take_over=1` (`1`, `true` or `yes`); anything else is ignored.
#[derive(Default)]
struct ConsoleQuery {
    take_over: bool,
    watch: bool,
}

impl ConsoleQuery {
    fn parse(raw: Option<&str>) -> Self {
        let mut q = ConsoleQuery::default();
        for (k, v) in url::form_urlencoded::parse(raw.unwrap_or_default().as_bytes()) {
            let on = matches!(&*v, "1" | "true" | "yes");
            match &*k {
                "take_over" => q.take_over = on,
                "watch" => q.watch = on,
                _ => {}
            }
        }
        q
    }
}

pub async fn page(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    RawQuery(raw_query): RawQuery,
) -> AppResult<TeleopPage> {
    let q = ConsoleQuery::parse(raw_query.as_deref());
    let robot = app.store.robot(id).await?.ok_or_else(|| AppError::not_found("robot"))?;
    let now = now_millis();
    let row = views::robot_row(&robot, now, app.config.robot_stale_after_ms());
    let blocked = if robot.mode != RobotMode::Teleop {
        Some(format!("{} is in {} mode; an admin switches it to teleop mode first.", robot.name, robot.mode))
    } else if robot.hold().is_some() {
        Some(format!("{} is quarantined; an admin clears it first.", robot.name))
    } else if !robot.is_connected(now, app.config.robot_stale_after_ms()) {
        Some(format!("{} is offline: its worker is not connected.", robot.name))
    } else {
        None
    };
    let task = robot.task_list().first().copied().unwrap_or(portal_protocol::Task::Scooping);
    let split = portal_sim::split::of(task);
    Ok(TeleopPage {
        layout: ctx.layout(format!("Console · {}", robot.name)),
        robot: row,
        take_over: q.take_over && me.role == portal_protocol::Role::Admin,
        tasks: robot.task_list().iter().map(|t| t.to_string()).collect(),
        targets: split.seen_targets().iter().map(|t| t.id.to_owned()).collect(),
        materials: split.seen_materials().iter().map(|m| m.id.to_owned()).collect(),
        locations: split.train_locations.iter().map(|l| l.as_str().to_owned()).collect(),
        blocked,
    })
}

/// The console's WebSocket, `portal.teleop.v1` (`docs/teleop.md`). Operators and admins
/// only; a browser session must come from the portal's own origin. `?watch=1` watches
/// read-only; `?take_over=1` (admins) takes the control lock from its holder.
#[utoipa::path(get, path = "/api/v1/robots/{id}/teleop", tag = "teleop",
    params(("id" = i64, Path, description = "robot id"),
           ("watch" = Option<bool>, Query, description = "watch read-only"),
           ("take_over" = Option<bool>, Query, description = "admins: take the control lock from its holder")),
    responses(
        (status = 101, description = "switching to the portal.teleop.v1 WebSocket protocol"),
        (status = 400, body = portal_protocol::api::ErrorBody, description = "not a WebSocket upgrade, or the subprotocol is missing"),
        (status = 403, body = portal_protocol::api::ErrorBody, description = "not an operator, or a cross-site browser request"),
        (status = 404, body = portal_protocol::api::ErrorBody, description = "no such robot"),
        (status = 429, body = portal_protocol::api::ErrorBody, description = "the robot has as many consoles open as it serves, in all or to this user")))]
pub async fn socket(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    RawQuery(raw_query): RawQuery,
    headers: HeaderMap,
    upgrade: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> AppResult<Response> {
    // Kept raw: a relayed console passes it on as it came.
    let q = ConsoleQuery::parse(raw_query.as_deref());
    let robot = app.store.robot(id).await?.ok_or_else(|| AppError::not_found("robot"))?;
    if matches!(ctx.principal, Principal::Session { .. }) {
        let origin = headers.get(header::ORIGIN).and_then(|v| v.to_str().ok());
        let host = headers.get(header::HOST).and_then(|v| v.to_str().ok());
        if !crate::teleop::same_origin(origin, &app.config.public_url, host) {
            return Err(AppError::Forbidden("the console must be opened from this portal's own pages".into()));
        }
    }
    let offered = headers
        .get_all(header::SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|p| p.trim() == SUBPROTOCOL);
    let upgrade = upgrade.map_err(|e| AppError::BadRequest(format!("expected a WebSocket upgrade: {e}")))?;
    if !offered {
        return Err(AppError::BadRequest(format!("request the WebSocket subprotocol {SUBPROTOCOL}")));
    }
    let relay_url = app.relay_url();
    let here = relay::Here { workers: &app.workers, relay_url: &relay_url, stale_after_ms: app.config.robot_stale_after_ms() };
    if let Some(request) = relay::target(here, &robot, &headers, raw_query.as_deref())? {
        return Ok(upgrade
            .protocols([SUBPROTOCOL])
            .max_message_size(portal_protocol::teleop::MAX_CLIENT_TEXT_BYTES * 2)
            .read_buffer_size(portal_protocol::worker::READ_BUFFER_BYTES)
            .on_upgrade(move |socket| relay::pump(socket, request))
            .into_response());
    }
    let opening = Opening { control: !q.watch, take_over: q.take_over && me.role == portal_protocol::Role::Admin };
    let slot = app.teleop.admit(robot.id, me.id).map_err(AppError::ConsolesFull)?;
    Ok(upgrade
        .protocols([SUBPROTOCOL])
        .max_message_size(portal_protocol::teleop::MAX_CLIENT_TEXT_BYTES * 2)
        .read_buffer_size(portal_protocol::worker::READ_BUFFER_BYTES)
        .on_upgrade(move |socket| console::serve(app.teleop(), robot, me, opening, slot, socket))
        .into_response())
}

/// An operator's own teleoperated takes, newest first; admins see everyone's.
pub async fn episodes(State(app): State<AppState>, ctx: RequestContext, CurrentUser(me): CurrentUser) -> AppResult<TeleopEpisodesPage> {
    let all = me.role == portal_protocol::Role::Admin;
    let filter = EpisodeFilter { operator_id: (!all).then_some(me.id), takes_only: true, limit: 200, ..Default::default() };
    let episodes = app.store.episodes(filter).await?;
    let robots = app.store.robots().await?;
    let users = if all { app.store.list_users().await? } else { Vec::new() };
    let rows = episodes
        .iter()
        .map(|e| {
            let robot = robots.iter().find(|r| r.id == e.robot_id).map(|r| r.name.clone()).unwrap_or_default();
            let operator = match e.operator_id {
                Some(id) if id == me.id => me.email.clone(),
                Some(id) => users.iter().find(|u| u.id == id).map(|u| u.email.clone()).unwrap_or_else(|| format!("user #{id}")),
                None => missing(),
            };
            views::teleop_episode_row(e, robot, operator)
        })
        .collect();
    Ok(TeleopEpisodesPage { layout: ctx.layout("Demonstrations"), all, episodes: rows })
}

/// An operator deletes their newest take soon after saving it (`episodes::discard_take`).
#[utoipa::path(post, path = "/api/v1/teleop/episodes/{id}/discard", tag = "teleop",
    responses((status = 204, description = "the take left the catalogue; it is kept for admins"),
        (status = 404, body = portal_protocol::api::ErrorBody, description = "not a take of yours"),
        (status = 409, body = portal_protocol::api::ErrorBody, description = "not your newest take, saved over 10 minutes ago, or in a release")))]
pub async fn discard_take(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<String>,
) -> AppResult<axum::http::StatusCode> {
    crate::episodes::discard_take(app.store.as_ref(), &id, &me, now_millis()).await?;
    Ok(axum::http::StatusCode::NO_CONTENT)
}

/// The package of the policy driving an assisted take of console session `session` on the
/// calling robot (robot token): its only way to the package, while that session drives here.
#[utoipa::path(get, path = "/api/v1/worker/teleop/{session}/package", tag = "robots",
    responses((status = 200, content_type = "application/x-tar"), (status = 403, body = portal_protocol::api::ErrorBody, description = "no assisted take of this robot's session fetches a package")))]
pub async fn worker_assist_package(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(session): PathParams<String>,
) -> AppResult<Response> {
    let robot = ctx.robot().cloned().ok_or_else(|| AppError::Unauthorized("this needs a robot token".into()))?;
    let submission = app.teleop().feeds.existing(robot.id).and_then(|f| f.assisted_by(&session));
    let submission =
        submission.ok_or_else(|| AppError::Forbidden("no assisted take of this robot's console session fetches a package".into()))?;
    crate::spool::cell_package(app.store.as_ref(), &app.blobs, submission).await
}
