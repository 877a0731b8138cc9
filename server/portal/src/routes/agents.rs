//! The sockets of policies served by their owner's agent (`evaluation/agents.rs`,
//! `docs/remote-policies.md`): the agent's control and session sockets (the owner's API token)
//! and the cell's side of a trial (the robot's token).

use axum::extract::State;
use axum::extract::ws::WebSocketUpgrade;
use axum::http::{HeaderMap, header};
use axum::response::Response;
use portal_protocol::TrialState;

use crate::app::AppState;
use crate::context::RequestContext;
use crate::error::{AppError, AppResult};
use crate::evaluation::agents::{self, SUBPROTOCOL};
use crate::extract::PathParams;
use crate::routes::access::CurrentUser;

type Upgrade = Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>;

fn offers(headers: &HeaderMap, protocol: &str) -> bool {
    headers
        .get_all(header::SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|p| p.trim() == protocol)
}

/// The agent's own submission, if it is one served by an agent and still running.
async fn agent_submission(
    app: &AppState,
    user: &portal_store::User,
    id: i64,
) -> AppResult<(portal_store::Submission, portal_policy::RemoteManifest)> {
    let sub = crate::visibility::own_submission(app.store.as_ref(), user, id).await?;
    let manifest = agents::agent_manifest(&sub)
        .ok_or_else(|| AppError::Invalid(format!("submission #{id} is not served by an agent (its policy.toml has no agent = true)")))?;
    if !sub.is_active() {
        return Err(portal_store::StoreError::WrongState {
            what: "submission",
            state: sub.state.to_string(),
            allowed: "queued or running",
            action: "served",
        }
        .into());
    }
    Ok((sub, manifest))
}

/// `portal-client serve-policy` connects here (subprotocol `portal.agent.v1`) and is told
/// which sessions to open.
#[utoipa::path(get, path = "/api/v1/submissions/{id}/agent", tag = "submissions",
    responses((status = 101, description = "switching to the portal.agent.v1 WebSocket protocol"),
               (status = 404, body = portal_protocol::api::ErrorBody), (status = 409, body = portal_protocol::api::ErrorBody),
               (status = 422, body = portal_protocol::api::ErrorBody, description = "not a policy served by an agent")))]
pub async fn control(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams(id): PathParams<i64>,
    headers: HeaderMap,
    upgrade: Upgrade,
) -> AppResult<Response> {
    let (sub, manifest) = agent_submission(&app, &user, id).await?;
    let upgrade = upgrade.map_err(|e| AppError::BadRequest(format!("expected a WebSocket upgrade: {e}")))?;
    if !offers(&headers, SUBPROTOCOL) {
        return Err(AppError::BadRequest(format!("request the WebSocket subprotocol {SUBPROTOCOL}")));
    }
    let agents = app.agents();
    Ok(upgrade
        .protocols([SUBPROTOCOL])
        .max_message_size(64 * 1024)
        .on_upgrade(move |socket| agents::serve_control(agents, sub, manifest, socket)))
}

/// The agent opens one of these per session it was asked for, and serves openpi's protocol
/// on it.
#[utoipa::path(get, path = "/api/v1/submissions/{id}/agent/sessions/{session}", tag = "submissions",
    responses((status = 101, description = "the session, in openpi's wire format"), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn session(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams((id, session)): PathParams<(i64, String)>,
    upgrade: Upgrade,
) -> AppResult<Response> {
    let (sub, _) = agent_submission(&app, &user, id).await?;
    if !app.agents.expects(sub.id, &session) {
        return Err(AppError::not_found("agent session"));
    }
    let upgrade = upgrade.map_err(|e| AppError::BadRequest(format!("expected a WebSocket upgrade: {e}")))?;
    let limits = portal_remote::Limits::default();
    let hub = app.agents.clone();
    Ok(upgrade.max_message_size(limits.max_reply_bytes).on_upgrade(move |socket| async move { hub.deliver(sub.id, &session, socket) }))
}

/// A cell's session with a policy served by an agent, for the trial it holds the lease of:
/// relayed to the agent frame for frame. `503` when the agent cannot give one (the cell then
/// reports the policy unreachable).
#[utoipa::path(get, path = "/api/v1/worker/trials/{id}/policy", tag = "robots",
    responses((status = 101, description = "the session, in openpi's wire format"), (status = 404, body = portal_protocol::api::ErrorBody),
              (status = 503, body = portal_protocol::api::ErrorBody, description = "the policy's agent is not connected")))]
pub async fn relay(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(id): PathParams<i64>,
    headers: HeaderMap,
    upgrade: Upgrade,
) -> AppResult<Response> {
    let robot = ctx.robot().cloned().ok_or_else(|| AppError::Unauthorized("this needs a robot token".into()))?;
    let trial = app.store.trial(id).await?.filter(|t| t.robot_id == Some(robot.id) && t.state == TrialState::Running);
    let trial = trial.ok_or_else(|| AppError::not_found("running trial of this robot"))?;
    let sub = app.store.submission(trial.submission_id).await?.ok_or_else(|| AppError::not_found("submission"))?;
    if agents::agent_manifest(&sub).is_none() {
        return Err(AppError::not_found("agent policy"));
    }
    let upgrade = upgrade
        .map_err(|e| AppError::BadRequest(format!("expected a WebSocket upgrade: {e}")))?
        .max_message_size(portal_remote::Limits::default().max_reply_bytes);
    // The agent holds its control socket on another server of this portal: the cell is relayed
    // there, once (a relayed request is served where it lands).
    let relayed = headers.contains_key(crate::teleop::relay::RELAYED_HEADER);
    if !app.agents.is_connected(sub.id)
        && !relayed
        && let Some(via) = sub.agent_via.as_deref().filter(|v| *v != app.relay_url())
    {
        let auth = headers.get(header::AUTHORIZATION).cloned().ok_or_else(|| AppError::Unauthorized("this needs a robot token".into()))?;
        let other = agents::connect_to_agent_server(via, id, auth).await.map_err(AppError::Unavailable)?;
        return Ok(upgrade.on_upgrade(move |cell| agents::pipe(other, cell)));
    }
    let agent = app.agents.open_session(sub.id).await.map_err(AppError::Unavailable)?;
    Ok(upgrade.on_upgrade(move |cell| agents::pipe_sockets(cell, agent)))
}
