//! A robot's trial result is believed only with its evidence: the recording this robot
//! uploaded for this very trial. The lease itself is checked by the store (`finish_trial`);
//! here, the episode a result names must be in the catalogue, uploaded by the reporting robot,
//! recorded for the trial and submission (its metadata), under the trial's conditions and
//! seed, and say what the result claims: the reward, success and why the episode stopped (a
//! collision, a protective stop, the policy's failure). A policy failure needs its recording
//! too, unless the policy failed loading, before its first step; a robot fault needs none.
//! Anything else is refused and alerts admins. A believed result is stored with what produced
//! it, read from the same recording ([`provenance`]).

use std::sync::Arc;
use std::time::Duration;

use portal_protocol::provenance::TrialProvenance;
use portal_protocol::worker::TrialCause;
use portal_recording::metadata as keys;
use portal_store::{Episode, Robot, Store, StoreError, StoreResult, Trial, TrialOutcome, now_millis};

use crate::alerts::Alerts;
use crate::signals::Signals;

/// Why a result was refused; each names what did not match.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReportRefused {
    #[error("a finished trial must name the recording it made")]
    NoEpisode,
    #[error("episode {0:.64} is not in the catalogue")]
    UnknownEpisode(String),
    #[error("episode {0:.64} was uploaded by another robot")]
    OtherRobot(String),
    #[error("episode {episode:.64} was recorded for {recorded}, not for trial {trial_id} of submission {submission_id}")]
    OtherTrial { episode: String, recorded: String, trial_id: i64, submission_id: i64 },
    #[error("episode {episode:.64} was recorded under {recorded}, but the trial runs under {expected}")]
    OtherConditions { episode: String, recorded: String, expected: String },
    #[error("the result claims {claimed} g but its recording says {recorded}")]
    RewardMismatch { claimed: String, recorded: String },
    #[error("the result claims success {claimed} but its recording says {recorded}")]
    SuccessMismatch { claimed: String, recorded: String },
    #[error("the result says the episode {claimed} but its recording says it {recorded}")]
    StopMismatch { claimed: String, recorded: String },
    #[error("a policy failure during the episode must name the recording of the episode up to the failure")]
    NoFailureRecording,
    #[error("episode {episode:.64} names {what} {recorded:.80}, but the trial's is {expected}")]
    OtherProducer { episode: String, what: &'static str, recorded: String, expected: String },
    #[error("episode {episode:.64} does not say {what}")]
    NoProvenance { episode: String, what: &'static str },
}

/// What must have produced a trial's recording: its submission's policy and cell class.
#[derive(Debug, Clone, PartialEq)]
pub struct Producer {
    /// The package's SHA-256, or `builtin:<controller>` for a baseline.
    pub policy: String,
    pub cell_class: String,
}

impl Producer {
    pub fn of(sub: &portal_store::Submission) -> Producer {
        let policy = match &sub.baseline {
            Some(controller) => format!("builtin:{controller}"),
            None => sub.package_sha256.clone(),
        };
        Producer { policy, cell_class: sub.cell_class.to_string() }
    }
}

fn success(v: Option<bool>) -> String {
    v.map_or_else(|| "unknown".into(), |s| s.to_string())
}

fn stopped(cause: Option<TrialCause>) -> String {
    cause.map_or_else(|| "ran to its end".into(), |c| format!("stopped: {c}"))
}

fn grams(v: Option<f64>) -> String {
    v.map_or_else(|| "no reward".into(), |g| format!("{g:.3}"))
}

/// Checks the recording `outcome` names against `trial`, for `robot_id`.
pub fn vouch(
    robot_id: i64,
    trial: &Trial,
    producer: &Producer,
    episode: Option<&Episode>,
    outcome: &TrialOutcome,
) -> Result<(), ReportRefused> {
    // What the recording must say: the reward (finished trials), success, and why it stopped.
    let (episode_id, reward, claimed_success, claimed_stop) = match outcome {
        // Nothing ran: there is nothing to record, and nothing is scored.
        TrialOutcome::RobotFault { .. } | TrialOutcome::PolicyUnreachable { .. } => return Ok(()),
        // Only a policy that did not load failed before anything was recorded; the runner's
        // verdict is the evidence then.
        TrialOutcome::PolicyFailed { episode_id: None, loading: true, .. } => return Ok(()),
        TrialOutcome::PolicyFailed { episode_id: None, .. } => return Err(ReportRefused::NoFailureRecording),
        TrialOutcome::PolicyFailed { episode_id: Some(id), cause, .. } => (id, None, Some(false), Some(*cause)),
        TrialOutcome::Finished { episode_id: None, .. } => return Err(ReportRefused::NoEpisode),
        TrialOutcome::Finished { episode_id: Some(id), reward_g, success, stop, .. } => {
            (id, Some(*reward_g), *success, stop.as_ref().map(|(cause, _)| *cause))
        }
    };
    let e = episode.filter(|e| e.id == *episode_id).ok_or_else(|| ReportRefused::UnknownEpisode(episode_id.clone()))?;
    if e.robot_id != robot_id {
        return Err(ReportRefused::OtherRobot(e.id.clone()));
    }
    let meta = crate::episodes::metadata(e);
    if meta.trial_id() != Some(trial.id) || meta.submission_id() != Some(trial.submission_id) {
        let recorded = match (meta.get(keys::TRIAL_ID), meta.get(keys::SUBMISSION_ID)) {
            (Some(t), Some(s)) => format!("trial {t:.20} of submission {s:.20}"),
            _ => "no trial".into(),
        };
        return Err(ReportRefused::OtherTrial { episode: e.id.clone(), recorded, trial_id: trial.id, submission_id: trial.submission_id });
    }
    let conditions = |t: &str, m: &str, l: &str, s: Option<i64>| format!("{t}/{m}/{l} seed {}", s.map_or("none".into(), |s| s.to_string()));
    let (recorded, expected) = (
        conditions(&e.target, &e.material, &e.location, e.seed),
        conditions(&trial.target, &trial.material, &trial.location, Some(trial.seed)),
    );
    if e.task != trial.task || recorded != expected {
        return Err(ReportRefused::OtherConditions { episode: e.id.clone(), recorded, expected });
    }
    // It was produced by the trial's policy on a cell of the trial's class.
    for (what, key, expected) in
        [("the policy", keys::POLICY, &producer.policy), ("the cell class", keys::CELL_CLASS, &producer.cell_class)]
    {
        let recorded = meta.text(key).unwrap_or("nothing");
        if recorded != expected.as_str() {
            return Err(ReportRefused::OtherProducer {
                episode: e.id.clone(),
                what,
                recorded: recorded.into(),
                expected: expected.clone(),
            });
        }
    }
    if let Some(claimed) = reward {
        let agree = match (claimed, e.reward_g) {
            (Some(a), Some(b)) => (a - b).abs() <= 0.01 + 1e-4 * b.abs(),
            (None, None) => true,
            _ => false,
        };
        if !agree {
            return Err(ReportRefused::RewardMismatch { claimed: grams(claimed), recorded: grams(e.reward_g) });
        }
    }
    let recorded_stop = meta.text(keys::STOP_CAUSE).map(|c| c.parse::<TrialCause>());
    let recorded_stop = match recorded_stop {
        None => None,
        Some(Ok(c)) => Some(c),
        Some(Err(_)) => {
            return Err(ReportRefused::StopMismatch { claimed: stopped(claimed_stop), recorded: "stopped for an unknown reason".into() });
        }
    };
    if recorded_stop != claimed_stop {
        return Err(ReportRefused::StopMismatch { claimed: stopped(claimed_stop), recorded: stopped(recorded_stop) });
    }
    // A stopped or failed episode is no success on either side; otherwise both say the same.
    let agrees =
        if claimed_stop.is_some() { claimed_success != Some(true) && e.success != Some(true) } else { claimed_success == e.success };
    if !agrees {
        return Err(ReportRefused::SuccessMismatch { claimed: success(claimed_success), recorded: success(e.success) });
    }
    Ok(())
}

/// What produced the result [`vouch`] believed, read from its recording `e`: the cell's
/// software, the worker's build and the grid, with `robot`, this server's build and the
/// `producer` the recording was matched with. A recording that does not say all of it is
/// refused, as is one of another grid.
pub fn provenance(robot: &Robot, trial: &Trial, producer: &Producer, e: &Episode, now: i64) -> Result<TrialProvenance, ReportRefused> {
    let meta = crate::episodes::metadata(e);
    let missing = |what| ReportRefused::NoProvenance { episode: e.id.clone(), what };
    let software = meta.cell_software().ok_or_else(|| missing("which simulator or driver moved the cell"))?;
    let worker = meta.worker_build().ok_or_else(|| missing("which worker build recorded it"))?;
    let grid_version = meta.grid_version().ok_or_else(|| missing("which grid of trial conditions the trial is from"))?;
    if grid_version != crate::evaluation::grid::VERSION {
        return Err(ReportRefused::OtherProducer {
            episode: e.id.clone(),
            what: "the grid version",
            recorded: grid_version.to_string(),
            expected: crate::evaluation::grid::VERSION.to_string(),
        });
    }
    // The recording names these exactly: `vouch` matched them.
    let Producer { policy, cell_class } = producer.clone();
    Ok(TrialProvenance {
        episode_id: e.id.clone(),
        robot_id: robot.id,
        robot: robot.name.clone(),
        cell_class,
        software,
        worker,
        server: portal_protocol::build::Build::this(),
        grid_version,
        seed: trial.seed,
        policy,
        recorded_at: now,
    })
}

/// Loads what [`vouch`] needs and checks it; for a result with a recording, what produced it.
pub async fn check(
    store: &dyn Store,
    robot: &Robot,
    trial_id: i64,
    outcome: &TrialOutcome,
) -> StoreResult<Result<Option<TrialProvenance>, ReportRefused>> {
    let robot_id = robot.id;
    let Some(trial) = store.trial(trial_id).await?.filter(|t| t.robot_id == Some(robot_id)) else {
        // A stale or foreign lease: the store decides (ignored, or refused as another's).
        return Ok(Ok(None));
    };
    let id = match outcome {
        TrialOutcome::Finished { episode_id: Some(id), .. } | TrialOutcome::PolicyFailed { episode_id: Some(id), .. } => Some(id),
        _ => None,
    };
    let episode = match id {
        Some(id) => store.episode(id).await?,
        None => None,
    };
    let Some(sub) = store.submission(trial.submission_id).await? else { return Ok(Ok(None)) };
    let producer = Producer::of(&sub);
    if let Err(refused) = vouch(robot_id, &trial, &producer, episode.as_ref(), outcome) {
        return Ok(Err(refused));
    }
    // Only a robot fault and a policy that failed loading have no recording to read.
    Ok(match &episode {
        Some(e) if !matches!(outcome, TrialOutcome::RobotFault { .. }) => provenance(robot, &trial, &producer, e, now_millis()).map(Some),
        _ => Ok(None),
    })
}

/// How long a result is kept and retried while the database is away. Past the lease, the
/// trial is re-queued once the database is back (and a late result for it is ignored).
const KEEP_RESULT_FOR: Duration = Duration::from_secs(600);

/// What taking trial results uses: the store, the alerts for refused ones, the wake-ups of
/// this server's scheduler and live pages, and how often a trial may be attempted.
#[derive(Clone)]
pub struct Reports {
    pub store: Arc<dyn Store>,
    pub alerts: Alerts,
    pub signals: Arc<Signals>,
    pub max_attempts: i64,
}

impl Reports {
    /// Takes a robot's result for `trial_id`: checked, then recorded under its lease, and
    /// `acknowledge` runs once it is decided (recorded, refused, or for a lease no longer
    /// valid: a result sent again is idempotent), so the worker may forget it. A result that
    /// cannot be checked or recorded because the database is away is kept in memory and
    /// retried until it is back, so a short outage neither loses a result nor runs its trial
    /// again; unacknowledged, the worker still holds it for the next server if this one dies.
    pub async fn accept(
        &self,
        robot: &Robot,
        trial_id: i64,
        lease_id: &str,
        outcome: TrialOutcome,
        acknowledge: impl FnOnce() + Send + 'static,
    ) {
        match self.try_accept(robot, trial_id, lease_id, outcome.clone()).await {
            Ok(()) => acknowledge(),
            Err(e) if e.is_transient() => {
                tracing::warn!(robot_id = robot.id, trial = trial_id, error = %e, "the database is away; the trial result is kept and retried");
                let (reports, robot, lease_id) = (self.clone(), robot.clone(), lease_id.to_owned());
                tokio::spawn(async move {
                    let (started, mut pause) = (tokio::time::Instant::now(), Duration::from_millis(250));
                    loop {
                        tokio::time::sleep(pause).await;
                        match reports.try_accept(&robot, trial_id, &lease_id, outcome.clone()).await {
                            Err(e) if e.is_transient() && started.elapsed() < KEEP_RESULT_FOR => {
                                pause = (pause * 2).min(Duration::from_secs(5))
                            }
                            Err(e) => {
                                tracing::error!(robot_id = robot.id, trial = trial_id, error = %e, "recording a trial result failed");
                                return;
                            }
                            Ok(()) => {
                                acknowledge();
                                tracing::info!(robot_id = robot.id, trial = trial_id, "trial result recorded once the database was back");
                                reports.signals.results_changed();
                                reports.signals.wake_scheduler();
                                return;
                            }
                        }
                    }
                });
            }
            Err(e) => tracing::error!(robot_id = robot.id, trial = trial_id, error = %e, "recording a trial result failed"),
        }
    }

    async fn try_accept(&self, robot: &Robot, trial_id: i64, lease_id: &str, outcome: TrialOutcome) -> StoreResult<()> {
        let provenance = match check(self.store.as_ref(), robot, trial_id, &outcome).await? {
            Ok(provenance) => provenance,
            Err(refused) => {
                self.refuse(robot, trial_id, &refused.to_string()).await;
                return Ok(());
            }
        };
        let fault = match &outcome {
            TrialOutcome::RobotFault { error } => Some(error.clone()),
            _ => None,
        };
        match self.store.finish_trial(robot.id, trial_id, lease_id, outcome, provenance.as_ref(), self.max_attempts, now_millis()).await {
            Ok(true) => {
                tracing::info!(robot_id = robot.id, trial = trial_id, "trial result recorded");
                // The cell's fault count: its history's `robot_fault` entries.
                if let Some(error) = fault {
                    let detail = format!("trial {trial_id} failed on this cell (not the policy's doing): {error}");
                    if let Err(e) = self.store.record_robot_event(robot.id, "robot_fault", &detail).await {
                        tracing::warn!(robot_id = robot.id, error = %e, "recording a robot fault failed");
                    }
                }
            }
            Ok(false) => tracing::warn!(robot_id = robot.id, trial = trial_id, "a result for a lease that is no longer valid; ignored"),
            Err(e @ StoreError::LeaseHeldByAnother { .. }) => self.refuse(robot, trial_id, &format!("it has no lease for it ({e})")).await,
            Err(e) => return Err(e),
        }
        Ok(())
    }

    /// A refused report: an event on the robot and an alert to admins.
    async fn refuse(&self, robot: &Robot, trial_id: i64, why: &str) {
        let why = format!("reported a result for trial {trial_id} that was refused: {why}");
        tracing::warn!(robot_id = robot.id, "{why}");
        if let Err(e) = self.store.record_robot_event(robot.id, "report_refused", &why).await {
            tracing::error!(robot_id = robot.id, error = %e, "recording a refused report failed");
        }
        self.alerts.robot_report_refused(robot, &why);
    }
}
