//! Dispatching trials to robot cells (`docs/scheduling.md`).
//!
//! Every server runs this loop for the workers connected to it. Each round it re-queues
//! trials whose lease expired (a lost worker), then offers each idle, healthy robot connected
//! here the next trial it can run, as chosen by [`portal_store::Store::lease_trial`] (admin
//! priority, then fair share by recent use, then age). The lease is a row update in the
//! database, so servers sharing one database never hand out the same trial twice; heartbeats
//! from a busy worker renew its lease, and the worker's `trial_result` ends it.

use std::time::Duration;

use portal_protocol::api::RobotStatus;
use portal_protocol::worker::{Controller, EpisodeConditions, ServerMessage, TrialPolicy};
use portal_store::{Trial, TrialOutcome, now_millis};

use crate::app::AppState;
use crate::workers::Command;

/// Fair share looks at how many trials each user started in this window.
pub const USAGE_WINDOW_MS: i64 = 24 * 3600 * 1000;
const ROUND: Duration = Duration::from_millis(500);

pub fn conditions_of(t: &Trial) -> EpisodeConditions {
    EpisodeConditions {
        task: t.task.clone(),
        target: t.target.clone(),
        material: t.material.clone(),
        location: t.location.clone(),
        seed: t.seed as u64,
        lighting_intensity: 1.0,
        lighting_azimuth_deg: 30.0,
    }
}

/// One round; returns how many trials were dispatched.
pub async fn dispatch_round(app: &AppState) -> anyhow::Result<usize> {
    let now = now_millis();
    let max_attempts = app.config.trial_max_attempts as i64;
    let expired = app.store.expire_leases(now, max_attempts).await?;
    if !expired.is_empty() {
        tracing::warn!(trials = ?expired, "trial leases expired; re-queued");
    }
    let mut dispatched = 0;
    for robot in app.store.robots().await? {
        if !app.workers.is_connected_here(robot.id) || robot.status(now, app.robot_stale_after_ms()) != RobotStatus::Idle {
            continue;
        }
        let lease_id = uuid::Uuid::new_v4().to_string();
        let lease_ms = app.config.trial_lease_ms as i64;
        let Some(trial) = app
            .store
            .lease_trial(
                robot.id,
                &robot.cell_class,
                &robot.task_list(),
                &lease_id,
                portal_store::LeaseTerms { now, lease_ms, usage_window_ms: USAGE_WINDOW_MS },
            )
            .await?
        else {
            continue;
        };
        let Some(sub) = app.store.submission(trial.submission_id).await? else { continue };
        let msg = ServerMessage::RunTrial {
            trial_id: trial.id,
            lease_id: lease_id.clone(),
            submission_id: sub.id,
            policy: match sub.baseline.as_deref().and_then(Controller::parse) {
                Some(controller) => TrialPolicy::Builtin { controller },
                None => {
                    TrialPolicy::Package { url: format!("/api/v1/worker/trials/{}/package", trial.id), sha256: sub.package_sha256.clone() }
                }
            },
            conditions: conditions_of(&trial),
        };
        if app.workers.send(robot.id, Command::Send(msg)) {
            tracing::info!(trial = trial.id, submission = sub.id, robot = %robot.name, "trial dispatched");
            app.notify_results();
            dispatched += 1;
        } else {
            let outcome = TrialOutcome::RobotFault { error: "the robot's connection went away before dispatch".into() };
            app.store.finish_trial(robot.id, trial.id, &lease_id, outcome, max_attempts, now).await?;
        }
    }
    Ok(dispatched)
}

/// Runs rounds until `stop` is set; woken early by new submissions and finished trials.
///
/// A stop is only seen between rounds: a round cancelled halfway could leave a trial leased
/// in the database but never sent to its cell, so nobody would renew it and it would run a
/// second time once its lease expired.
pub async fn run(app: AppState, mut stop: tokio::sync::watch::Receiver<bool>) {
    while !*stop.borrow() {
        match dispatch_round(&app).await {
            Ok(n) if n > 0 => continue,
            Ok(_) => {}
            Err(e) => tracing::warn!(error = %e, "a scheduling round failed"),
        }
        tokio::select! {
            _ = tokio::time::timeout(ROUND, app.scheduler_wake.notified()) => {}
            _ = stop.changed() => {}
        }
    }
}
