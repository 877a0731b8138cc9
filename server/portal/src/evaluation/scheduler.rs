//! Dispatching trials to robot cells (`docs/scheduling.md`).
//!
//! Every server runs this loop for the workers connected to it. Each round it re-queues
//! trials whose lease expired (a lost worker), then offers each idle, healthy robot connected
//! here the next trial it can run, as chosen by [`portal_store::Store::lease_trial`] (admin
//! priority, then fair share by recent use, then age). The lease is a row update in the
//! database, so servers sharing one database never hand out the same trial twice; heartbeats
//! from a busy worker renew its lease, and the worker's `trial_result` ends it.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use portal_protocol::api::RobotStatus;
use portal_protocol::worker::{EpisodeConditions, ServerMessage};
use portal_store::{LeaseRequest, Store, Submission, Trial, TrialOutcome, now_millis};

use crate::signals::Signals;
use crate::workers::{WorkerCommand, WorkerHub};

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

/// At most this many robots are leased trials in one transaction: a round with more idle
/// robots takes several, so no transaction holds SQLite's write lock (or PostgreSQL's row
/// locks) for long while results wait.
const LEASES_PER_TRANSACTION: usize = 32;

/// What dispatching uses: the store (queue and leases), this server's worker links, the
/// wake-ups, and the lease terms.
#[derive(Clone)]
pub struct Dispatcher {
    pub store: Arc<dyn Store>,
    pub workers: Arc<WorkerHub>,
    pub signals: Arc<Signals>,
    pub max_attempts: i64,
    pub remote: super::remote::RemoteTerms,
    pub secrets: std::sync::Arc<crate::secrets::Secrets>,
    pub lease_ms: i64,
    pub stale_after_ms: i64,
}

impl Dispatcher {
    /// One round; returns how many trials were dispatched.
    pub async fn dispatch_round(&self) -> anyhow::Result<usize> {
        let now = now_millis();
        let max_attempts = self.max_attempts;
        let expired = self.store.expire_leases(now, max_attempts).await?;
        if !expired.is_empty() {
            tracing::warn!(trials = ?expired, "trial leases expired; re-queued");
        }
        let mut robots = self.store.robots().await?;
        robots.retain(|r| self.workers.is_connected_here(r.id) && r.status(now, self.stale_after_ms) == RobotStatus::Idle);
        let requests: Vec<LeaseRequest> = robots
            .iter()
            .map(|r| LeaseRequest {
                robot_id: r.id,
                cell_class: r.cell_class.clone(),
                tasks: r.task_list(),
                lease_id: uuid::Uuid::new_v4().to_string(),
            })
            .collect();
        let names: HashMap<i64, &str> = robots.iter().map(|r| (r.id, r.name.as_str())).collect();
        let lease_ms = self.lease_ms;
        let mut submissions: HashMap<i64, Submission> = HashMap::new();
        let mut dispatched = 0;
        let terms = portal_store::LeaseTerms { now, lease_ms, usage_window_ms: USAGE_WINDOW_MS };
        for chunk in requests.chunks(LEASES_PER_TRANSACTION) {
            // From here on the leases are committed: each is sent, given back, or (when even that
            // fails) left to expire, and a failure with one trial must not strand the others.
            for (robot_id, trial) in self.store.lease_trials(chunk, terms).await? {
                let lease_id = &chunk.iter().find(|r| r.robot_id == robot_id).expect("leased for a request").lease_id;
                if !submissions.contains_key(&trial.submission_id) {
                    match self.store.submission(trial.submission_id).await {
                        Ok(Some(sub)) => {
                            submissions.insert(sub.id, sub);
                        }
                        Ok(None) => {
                            tracing::warn!(trial = trial.id, "a leased trial's submission is gone; the lease will expire");
                            continue;
                        }
                        Err(e) => {
                            tracing::warn!(trial = trial.id, error = %e, "reading a leased trial's submission failed; the lease will expire and re-queue it");
                            continue;
                        }
                    }
                }
                let sub = &submissions[&trial.submission_id];
                let api_key = super::remote::api_key(&*self.store, &self.secrets, sub).await;
                if self.workers.send(robot_id, WorkerCommand::Send(run_trial(&trial, lease_id, sub, &self.remote, api_key))) {
                    tracing::info!(trial = trial.id, submission = sub.id, robot = %names[&robot_id], "trial dispatched");
                    self.signals.results_changed();
                    dispatched += 1;
                } else {
                    let outcome = TrialOutcome::RobotFault { error: "the robot's connection went away before dispatch".into() };
                    if let Err(e) = self.store.finish_trial(robot_id, trial.id, lease_id, outcome, None, max_attempts, now).await {
                        tracing::warn!(trial = trial.id, error = %e, "giving back an undelivered lease failed; it will expire and re-queue the trial");
                    }
                }
            }
        }
        Ok(dispatched)
    }
}

/// The message that hands a leased trial to its cell.
fn run_trial(
    trial: &Trial,
    lease_id: &str,
    sub: &Submission,
    remote: &super::remote::RemoteTerms,
    api_key: Option<String>,
) -> ServerMessage {
    let (url, relay) = (format!("/api/v1/worker/trials/{}/package", trial.id), format!("/api/v1/worker/trials/{}/policy", trial.id));
    ServerMessage::RunTrial {
        trial_id: trial.id,
        lease_id: lease_id.to_owned(),
        submission_id: sub.id,
        policy: super::remote::trial_policy(sub, url, Some(relay), remote, api_key),
        conditions: conditions_of(trial),
        grid_version: super::grid::VERSION,
    }
}

impl Dispatcher {
    /// Runs rounds until `stop` is set; woken early by new submissions and finished trials.
    ///
    /// A stop is only seen between rounds: a round cancelled halfway could leave a trial leased
    /// in the database but never sent to its cell, so nobody would renew it and it would run a
    /// second time once its lease expired.
    pub async fn run(self, mut stop: tokio::sync::watch::Receiver<bool>) {
        while !*stop.borrow() {
            match self.dispatch_round().await {
                Ok(n) if n > 0 => continue,
                Ok(_) => {}
                Err(e) => tracing::warn!(error = %e, "a scheduling round failed"),
            }
            tokio::select! {
                _ = tokio::time::timeout(ROUND, self.signals.scheduler_woken()) => {}
                _ = stop.changed() => {}
            }
        }
    }
}
