//! An admin's e-stop and mode change reach the robot's own server at once. They are carried out
//! where the robot's worker is connected; from any other server of the portal the request is
//! relayed there with the admin's own credentials (that server checks them and the admin role
//! as for its own requests, and never relays further). When no server can reach the worker, the
//! change is made in the database, the robot is quarantined, and the admin is told.
//!
//! An e-stop stops whatever moves the arm: a console session holds and ends (its take kept as
//! interrupted), and an evaluation trial ends `stopped_by_admin`, never scored, re-queued or
//! dropped as the admin chose. A robot in evaluation mode is then quarantined until an admin
//! clears it, so the scheduler gives it nothing more; one in teleop mode moves again only when
//! an operator opens a console and drives.

use std::sync::Arc;
use std::time::Duration;

use axum::http::HeaderMap;
use portal_protocol::api::{AfterStop, Delivery, EStopReport, EStopRequest, ModeReport, ModeRequest};
use portal_protocol::{Hold, RobotMode};
use portal_store::{AuditActor, Robot, Store, User};

use crate::alerts::Alerts;
use crate::context::{CSRF_HEADER, Principal, RequestContext};
use crate::error::{AppError, AppResult};
use crate::teleop::Teleop;
use crate::teleop::relay::RELAYED_HEADER;

/// How long the robot's server has to carry a relayed request out (it waits up to 0.5 s to see
/// a console's arm hold).
const RELAY_TIMEOUT: Duration = Duration::from_secs(3);

/// The admin's credentials as their request carried them, to relay it with.
#[derive(Debug, Clone)]
pub struct Forward {
    /// `authorization` (an API token) or `cookie` (a browser session), and its value.
    auth: (&'static str, String),
    /// A browser session's CSRF token, which the other server checks like this one did.
    csrf: Option<String>,
    /// The request itself came from another server: it is never relayed again.
    pub relayed: bool,
}

impl Forward {
    pub fn of(headers: &HeaderMap, ctx: &RequestContext) -> Forward {
        let header = |name: &str| headers.get(name).and_then(|v| v.to_str().ok()).map(str::to_owned);
        let auth = match (header("authorization"), header("cookie")) {
            (Some(a), _) => ("authorization", a),
            (None, Some(c)) => ("cookie", c),
            (None, None) => ("authorization", String::new()),
        };
        let csrf = matches!(ctx.principal, Principal::Session { .. }).then(|| ctx.csrf.clone());
        Forward { auth, csrf, relayed: headers.contains_key(RELAYED_HEADER) }
    }
}

/// Where a robot's worker is, from this server.
enum Route {
    Here,
    /// Connected to the server at this address.
    Elsewhere(String),
    /// Not connected to any live server.
    Nowhere,
}

/// What the stops use of this server.
#[derive(Clone)]
pub struct Stops {
    pub store: Arc<dyn Store>,
    pub teleop: Teleop,
    pub alerts: Alerts,
    pub http: reqwest::Client,
    /// How other servers reach this one.
    pub relay_url: String,
    pub stale_after_ms: i64,
}

impl Stops {
    fn route(&self, robot: &Robot) -> Route {
        if self.teleop.workers.is_connected_here(robot.id) {
            return Route::Here;
        }
        let live = robot.is_connected(portal_store::now_millis(), self.stale_after_ms);
        match robot.connected_via.as_deref() {
            Some(via) if live && via != self.relay_url => Route::Elsewhere(via.trim_end_matches('/').to_owned()),
            _ => Route::Nowhere,
        }
    }

    /// An admin's e-stop of `robot`; `then` says what becomes of an evaluation trial it ends.
    /// Audited by the server that carried it out (or found it undeliverable), with what it did.
    pub async fn estop(&self, robot: &Robot, by: &User, then: AfterStop, forward: &Forward) -> AppResult<EStopReport> {
        let done = self.carry_out_estop(robot, by, then, forward).await?;
        if done.delivery != Delivery::Relayed {
            self.store.record_audit(AuditActor::user(by.id), "robot.estop", &robot.audit_target(), &done.message).await?;
        }
        Ok(done)
    }

    async fn carry_out_estop(&self, robot: &Robot, by: &User, then: AfterStop, forward: &Forward) -> AppResult<EStopReport> {
        let reason = format!("e-stopped by {}", by.email);
        match self.route(robot) {
            Route::Here => {
                if let Some(console) = self.teleop.estop_here(robot, &reason).await? {
                    let trial = self.end_trial(robot, by, then, &reason).await?;
                    let held = trial.is_some() || robot.mode == RobotMode::Evaluation;
                    if held && trial.is_none() {
                        // The scheduler (or a commissioned recording) would move it again.
                        self.hold(robot, by, &format!("{reason}; clear the hold when the cell is safe to run again")).await?;
                    }
                    return Ok(report(robot.id, console, trial, then, held, Delivery::Here));
                }
            }
            _ if forward.relayed => return Err(AppError::WorkerElsewhere),
            Route::Elsewhere(via) => {
                let body = EStopRequest { trial: Some(then) };
                match self.relay::<EStopReport>(&via, &format!("/api/v1/robots/{}/estop", robot.id), &body, forward).await {
                    Ok(mut done) => {
                        done.delivery = Delivery::Relayed;
                        done.message = format!("{} (through the server it is connected to, {via})", done.message);
                        return Ok(done);
                    }
                    Err(why) => return self.undeliverable_estop(robot, by, then, &reason, &why).await,
                }
            }
            Route::Nowhere => {}
        }
        self.undeliverable_estop(robot, by, then, &reason, "its worker is not connected to any server of the portal").await
    }

    /// Ends the trial the robot runs, if any, and holds the robot.
    async fn end_trial(&self, robot: &Robot, by: &User, then: AfterStop, reason: &str) -> AppResult<Option<i64>> {
        let actor = AuditActor::user(by.id);
        let Some(trial) = self.store.stop_running_trial(robot.id, actor, reason, portal_store::now_millis()).await? else {
            return Ok(None);
        };
        if then == AfterStop::Requeue {
            self.store.requeue_trial(trial.id, actor).await?;
        }
        self.hold(robot, by, &format!("{reason} during trial {}; clear the hold when the cell is safe to run again", trial.id)).await?;
        self.teleop.signals.wake_scheduler();
        self.teleop.signals.results_changed();
        Ok(Some(trial.id))
    }

    /// Quarantines the robot after a stop, so nothing is given to it until an admin clears it.
    async fn hold(&self, robot: &Robot, by: &User, why: &str) -> AppResult<()> {
        let held = self.store.set_robot_hold(Some(AuditActor::user(by.id)), robot.id, Some(Hold::Quarantined), why).await?;
        self.alerts.robot_quarantined(&held, why);
        Ok(())
    }

    /// No server reaches the worker: the database is told (the console session closed, the
    /// trial ended) and the robot quarantined.
    async fn undeliverable_estop(&self, robot: &Robot, by: &User, then: AfterStop, reason: &str, why: &str) -> AppResult<EStopReport> {
        let now = portal_store::now_millis();
        let mut console = crate::teleop::ConsoleStop::default();
        if let Some(s) = self.store.active_teleop_session(robot.id, now).await? {
            self.store.close_teleop_session(&s.id, reason, now).await?;
            console.stopped = true;
        }
        let trial = self.end_trial(robot, by, then, reason).await?;
        if trial.is_none() {
            self.hold(
                robot,
                by,
                &format!("{reason}, but the stop could not be delivered ({why}); clear the hold once the cell is checked"),
            )
            .await?;
        }
        self.store.record_robot_event(robot.id, "estop_undelivered", &format!("{reason}: {why}")).await?;
        tracing::error!(robot_id = robot.id, %why, "an e-stop could not be delivered");
        let mut done = report(robot.id, console, trial, then, false, Delivery::Undeliverable);
        done.message = format!(
            "The stop could not be delivered: {why}. {} is quarantined; check the cell before clearing it. {}",
            robot.name, done.message
        );
        Ok(done)
    }

    /// An admin's mode change of robot `robot_id`.
    pub async fn set_mode(&self, robot_id: i64, by: &User, mode: RobotMode, forward: &Forward) -> AppResult<ModeReport> {
        let robot = self.store.robot(robot_id).await?.ok_or_else(|| AppError::not_found("robot"))?;
        let changed =
            |console_stopped: bool, delivery: Delivery, message: String| ModeReport { robot_id, mode, console_stopped, delivery, message };
        let said = |stopped: bool| {
            let ended = if stopped { "; the console driving it ended" } else { "" };
            format!("{} is in {mode} mode{ended}.", robot.name)
        };
        match self.route(&robot) {
            Route::Here => {
                let (_, stopped) = self.teleop.set_mode(by, robot_id, mode).await?;
                Ok(changed(stopped, Delivery::Here, said(stopped)))
            }
            _ if forward.relayed => Err(AppError::WorkerElsewhere),
            Route::Elsewhere(via) => {
                let body = ModeRequest { mode };
                match self.relay::<ModeReport>(&via, &format!("/api/v1/robots/{robot_id}/mode"), &body, forward).await {
                    Ok(mut done) => {
                        done.delivery = Delivery::Relayed;
                        Ok(done)
                    }
                    Err(why) => {
                        // The database changes here; a console still driving over there cannot
                        // be told, so the robot is held until an admin has looked.
                        let (_, stopped) = self.teleop.set_mode(by, robot_id, mode).await?;
                        let mut message = said(stopped);
                        if stopped {
                            let hold = format!(
                                "switched to {mode} mode by {} while a console drove it, which could not be told ({why})",
                                by.email
                            );
                            let held =
                                self.store.set_robot_hold(Some(AuditActor::user(by.id)), robot_id, Some(Hold::Quarantined), &hold).await?;
                            self.alerts.robot_quarantined(&held, &hold);
                            message = format!("{message} Its server could not be reached ({why}); {} is quarantined.", robot.name);
                        }
                        Ok(changed(stopped, Delivery::Undeliverable, message))
                    }
                }
            }
            Route::Nowhere => {
                let (_, stopped) = self.teleop.set_mode(by, robot_id, mode).await?;
                Ok(changed(stopped, Delivery::Offline, said(stopped)))
            }
        }
    }

    /// POSTs `body` to `path` on the robot's server as the admin; `Err` says why it was not done
    /// there (unreachable, an error, or the worker not there after all).
    async fn relay<T: serde::de::DeserializeOwned>(
        &self,
        via: &str,
        path: &str,
        body: &impl serde::Serialize,
        forward: &Forward,
    ) -> Result<T, String> {
        let mut req = self
            .http
            .post(format!("{via}{path}"))
            .timeout(RELAY_TIMEOUT)
            .header(RELAYED_HEADER, "1")
            .header("content-type", "application/json")
            .header(forward.auth.0, forward.auth.1.as_str())
            .body(serde_json::to_vec(body).map_err(|e| format!("the request could not be written: {e}"))?);
        if let Some(csrf) = &forward.csrf {
            req = req.header(CSRF_HEADER, csrf.as_str());
        }
        let res = req.send().await.map_err(|e| format!("its server {via} could not be reached: {e}"))?;
        let status = res.status();
        let bytes = res.bytes().await.map_err(|e| format!("its server {via} did not answer in full: {e}"))?;
        if !status.is_success() {
            let said = serde_json::from_slice::<portal_protocol::api::ErrorBody>(&bytes).map(|b| b.error).unwrap_or_default();
            return Err(format!("its server {via} answered {status}: {said}"));
        }
        serde_json::from_slice(&bytes).map_err(|e| format!("its server {via} answered with something unreadable: {e}"))
    }
}

/// What the admin is told; `held`: the robot was quarantined though no trial ended.
fn report(
    robot_id: i64,
    console: crate::teleop::ConsoleStop,
    trial: Option<i64>,
    then: AfterStop,
    held: bool,
    delivery: Delivery,
) -> EStopReport {
    let mut said = Vec::new();
    if console.stopped {
        said.push(
            if console.hold_confirmed { "the arm holds and the console session ended" } else { "the console session ended" }.to_owned(),
        );
    }
    if let Some(id) = trial {
        let then = match then {
            AfterStop::Requeue => "re-queued",
            AfterStop::Drop => "dropped",
        };
        said.push(format!("trial {id} was stopped (not scored) and {then}; the robot is quarantined until you clear it"));
    }
    if said.is_empty() {
        said.push("nothing was moving the arm".into());
    }
    if held && trial.is_none() {
        said.push("the robot is quarantined until you clear it, so the scheduler gives it nothing".into());
    }
    let mut message = said.join("; ");
    if let Some(first) = message.get(..1) {
        message = format!("{}{}.", first.to_uppercase(), &message[1..]);
    }
    EStopReport {
        robot_id,
        console_stopped: console.stopped,
        hold_confirmed: console.hold_confirmed,
        trial_id: trial,
        trial: trial.map(|_| then),
        delivery,
        message,
    }
}
