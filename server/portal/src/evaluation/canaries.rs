//! Canary runs (`docs/scheduling.md`, Canary runs): each cell regularly runs a frozen
//! reference policy (the scripted expert on simulated cells, the ONNX reference policy on real
//! ones) on a fixed block of training conditions, as a private submission only it is leased.
//! A block is due on a new cell, after the configured number of trials or hours, and when the
//! cell comes back to evaluation (from teleop or maintenance, or a cleared hold).
//!
//! Under this server's own physics a block is judged exactly: every reward and success must
//! equal, bit for bit, what this server's simulator gives for the same conditions. A real cell,
//! or one declaring other physics, is judged against its own history instead ([`history`]). A
//! failed block quarantines the cell, alerts, and marks the trials it ran since its last good
//! block as needing re-verification. Each server schedules and judges blocks for the cells
//! connected to it; one running block per robot (a unique index) and a verdict written once
//! keep two servers from doing either twice.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use portal_protocol::api::{CanaryMethod, CanaryReason, CanaryState};
use portal_protocol::worker::Controller;
use portal_protocol::{RobotMode, Task};
use portal_store::{Canary, CanaryInputs, CanaryVerdict, NewCanary, Robot, Store, StoreError, StoreResult, Trial};

use crate::alerts::Alerts;
use crate::error::AppResult;
use crate::signals::Signals;
use crate::workers::WorkerHub;

/// At most this many differing trials are named in a verdict.
const NAMED: usize = 6;

/// When blocks are due and how big they are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanaryConfig {
    /// Trials per block; 0 turns canaries off.
    pub block: u32,
    /// A block after this many trials of other submissions on the cell; 0 never.
    pub every_trials: u32,
    /// A block after this many hours since the last; 0 never.
    pub every_hours: u32,
}

/// A cell's frozen reference policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reference {
    /// The scripted expert (simulated cells: it needs the simulator's state).
    Expert,
    /// The ONNX reference policy shipped with the portal (`evaluation/reference.rs`).
    Onnx,
}

impl Reference {
    /// As recordings and blocks name it: `builtin:expert` or the package's SHA-256.
    pub fn label(self, task: Task) -> String {
        match self {
            Reference::Expert => format!("builtin:{}", Controller::Expert.as_str()),
            Reference::Onnx => super::reference::sha256_hex(&super::reference::package(task)),
        }
    }
}

/// The frozen reference policy of a cell: the scripted expert on simulated cells, the ONNX
/// reference policy on real ones.
pub fn reference_policy(robot: &Robot) -> Reference {
    if robot.sim { Reference::Expert } else { Reference::Onnx }
}

/// Why the robot's next block is due at `now`, if it is.
pub fn due(inputs: &CanaryInputs, config: &CanaryConfig, now: i64) -> Option<CanaryReason> {
    if config.block == 0 {
        return None;
    }
    let Some(last) = &inputs.last else { return Some(CanaryReason::First) };
    if last.state == CanaryState::Running {
        return None;
    }
    if inputs.returned_at.is_some_and(|at| at > last.created_at) {
        return Some(CanaryReason::Returned);
    }
    if config.every_trials > 0 && inputs.trials_since >= i64::from(config.every_trials) {
        return Some(CanaryReason::Trials);
    }
    if config.every_hours > 0 && now - last.created_at >= i64::from(config.every_hours) * 3_600_000 {
        return Some(CanaryReason::Hours);
    }
    None
}

/// The block's grid positions: the first `n` at training conditions (never held-out ones),
/// the same for every block of the task.
pub fn positions(grid: &[portal_store::TrialCondition], n: u32) -> Vec<i64> {
    grid.iter().filter(|c| c.split == "train").take(n as usize).map(|c| c.position).collect()
}

/// What a trial of the expert gives under some conditions, as results record it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Expected {
    pub reward_g: Option<f64>,
    pub success: Option<bool>,
}

impl Expected {
    fn matches(&self, t: &Trial) -> bool {
        t.state == portal_protocol::TrialState::Finished
            && t.reward_g.map(f64::to_bits) == self.reward_g.map(f64::to_bits)
            && t.success == self.success
    }
}

fn outcome(reward: Option<f64>, success: Option<bool>) -> String {
    let reward = reward.map_or_else(|| "no reward".to_owned(), |g| format!("{g:.3} g"));
    let success = match success {
        Some(true) => "success",
        Some(false) => "no success",
        None => "success unknown",
    };
    format!("{reward}, {success}")
}

/// Judges a block exactly: each counted trial against what this server's simulator gives.
pub fn judge_exact(trials: &[&Trial], expected: &HashMap<i64, Expected>) -> CanaryVerdict {
    let mut differing = Vec::new();
    for t in trials {
        let Some(e) = expected.get(&t.id) else { continue };
        if !e.matches(t) {
            differing.push(format!(
                "trial {} ({} at {}, seed {}): {} {}, expected {}",
                t.position + 1,
                t.target,
                t.location,
                t.seed,
                t.state,
                outcome(t.reward_g, t.success),
                outcome(e.reward_g, e.success)
            ));
        }
    }
    let mut verdict = summary(trials, CanaryMethod::Exact);
    if differing.is_empty() {
        let which = if trials.len() == 1 { "its one trial".to_owned() } else { format!("all {} trials", trials.len()) };
        verdict.detail = format!("{which} gave this server's simulator's rewards bit for bit");
    } else {
        verdict.state = CanaryState::Failed;
        let more = differing.len().saturating_sub(NAMED);
        verdict.detail = format!(
            "{} of {} trials differ from this server's simulator: {}{}",
            differing.len(),
            trials.len(),
            differing[..differing.len().min(NAMED)].join("; "),
            if more > 0 { format!("; and {more} more") } else { String::new() }
        );
    }
    verdict
}

/// A passed verdict with the block's counts.
fn summary(trials: &[&Trial], method: CanaryMethod) -> CanaryVerdict {
    let rewards: Vec<f64> = trials.iter().filter_map(|t| t.reward_g).collect();
    CanaryVerdict {
        state: CanaryState::Passed,
        method: Some(method),
        trials: trials.len() as i64,
        successes: trials.iter().filter(|t| t.success == Some(true)).count() as i64,
        mean_reward_g: (!rewards.is_empty()).then(|| rewards.iter().sum::<f64>() / rewards.len() as f64),
        detail: String::new(),
    }
}

/// The sequential test for cells this server cannot reproduce exactly, against the cell's own
/// passed blocks of the same policy.
pub mod history {
    use super::*;

    /// Passed blocks needed before a block is tested; before that each passes and adds to
    /// the history.
    pub const MIN_BLOCKS: usize = 3;
    /// One-sided 95 %.
    const Z: f64 = 1.645;

    /// Wilson score interval's upper bound for `k` successes in `n` trials.
    pub fn wilson_upper(k: i64, n: i64) -> f64 {
        if n == 0 {
            return 1.0;
        }
        let (n, p) = (n as f64, k as f64 / n as f64);
        let z2 = Z * Z;
        let centre = p + z2 / (2.0 * n);
        let margin = Z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
        ((centre + margin) / (1.0 + z2 / n)).min(1.0)
    }

    /// Fails the block when its success rate's upper bound falls below the history's rate,
    /// or its mean reward lies more than three standard deviations of the history's block
    /// means (at least 5 % of their mean, and 0.5 g) below that mean.
    pub fn judge(block: CanaryVerdict, past: &[Canary]) -> CanaryVerdict {
        let mut v = CanaryVerdict { method: Some(CanaryMethod::History), ..block };
        let past: Vec<&Canary> = past.iter().filter(|c| c.state == CanaryState::Passed && c.trials.unwrap_or(0) > 0).collect();
        if past.len() < MIN_BLOCKS {
            v.detail = format!("building the cell's history: {} of {MIN_BLOCKS} passed blocks before blocks are tested", past.len());
            return v;
        }
        let (k, n): (i64, i64) = past.iter().fold((0, 0), |(k, n), c| (k + c.successes.unwrap_or(0), n + c.trials.unwrap_or(0)));
        let rate = k as f64 / n as f64;
        let upper = wilson_upper(v.successes, v.trials);
        let means: Vec<f64> = past.iter().filter_map(|c| c.mean_reward_g).collect();
        let mean = means.iter().sum::<f64>() / means.len().max(1) as f64;
        let sd = (means.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / (means.len().max(2) - 1) as f64).sqrt();
        let floor = mean - 3.0 * sd.max(0.05 * mean.abs()).max(0.5);
        let mut problems = Vec::new();
        if upper < rate {
            problems.push(format!(
                "{} of {} succeeded (95 % upper bound {:.0} %) against the cell's {:.0} % over {} blocks",
                v.successes,
                v.trials,
                upper * 100.0,
                rate * 100.0,
                past.len()
            ));
        }
        if let Some(m) = v.mean_reward_g
            && !means.is_empty()
            && m < floor
        {
            problems.push(format!("mean reward {m:.2} g is below {floor:.2} g (the cell's blocks average {mean:.2} g)"));
        }
        if problems.is_empty() {
            v.detail = format!(
                "{} of {} succeeded, mean reward {}, within the cell's history of {} blocks",
                v.successes,
                v.trials,
                v.mean_reward_g.map_or_else(|| "none".to_owned(), |m| format!("{m:.2} g")),
                past.len()
            );
        } else {
            v.state = CanaryState::Failed;
            v.detail = problems.join("; ");
        }
        v
    }
}

/// The expert's outcome under `trial`'s conditions on this server's own simulator.
fn simulate(task: Task, trial: &Trial, scratch: &crate::spool::ScratchDir) -> anyhow::Result<Expected> {
    let mut robot = portal_worker::SimRobot::new(task);
    let recording = crate::spool::TempFile::new(scratch, "canary-reference");
    let provenance = portal_worker::Provenance { robot: "canary-reference".into(), actor: "scripted-expert".into(), extra: Vec::new() };
    let conditions = super::scheduler::conditions_of(trial);
    let out = portal_worker::episode::run(&mut robot, Controller::Expert, &conditions, &provenance, recording.path())
        .map_err(|e| anyhow::anyhow!("the reference simulation failed: {e}"))?;
    // As results record a trial: a stopped one is never a success.
    let success = if out.stop.is_some() { Some(false) } else { out.success };
    Ok(Expected { reward_g: out.reward_g.filter(|g| g.is_finite()).map(f64::from), success })
}

/// Trial conditions as the reference outcomes are keyed: task, target, material, location, seed.
type ConditionsKey = (String, String, String, String, i64);

/// The scripted expert's outcomes on this server's simulator, by conditions: deterministic, so
/// each is computed once per server.
pub type References = Arc<Mutex<HashMap<ConditionsKey, Expected>>>;

/// What scheduling and judging canaries uses.
#[derive(Clone)]
pub struct Canaries {
    pub store: Arc<dyn Store>,
    /// Where the ONNX reference policy's package is kept for cells to download.
    pub blobs: portal_store::BlobStore,
    pub workers: Arc<WorkerHub>,
    pub alerts: Alerts,
    pub signals: Arc<Signals>,
    pub config: CanaryConfig,
    pub stale_after_ms: i64,
    /// Where the reference simulations write their (discarded) recordings.
    pub scratch: Arc<crate::spool::ScratchDir>,
    /// The expert's outcome by (task, target, material, location, seed), from this server's
    /// simulator: deterministic, so computed once.
    pub references: References,
}

impl Canaries {
    /// The physics fingerprint of this server's simulator.
    pub fn physics() -> &'static str {
        portal_sim::fingerprint::physics()
    }

    /// Schedules a block on the robot now, for `reason`. `None` when one is running already.
    /// Refuses ([`StoreError::WrongState`]) a cell without a reference policy.
    pub async fn request(&self, robot: &Robot, reason: CanaryReason) -> AppResult<Option<Canary>> {
        let Some(task) = robot.task_list().first().copied() else {
            let (state, allowed) = ("registered for no task".to_owned(), "a cell registered for a task");
            return Err(StoreError::WrongState { what: "robot", state, allowed, action: "given a canary block" }.into());
        };
        let policy = match reference_policy(robot) {
            Reference::Expert => portal_store::CanaryPolicy::Builtin(Controller::Expert.as_str().into()),
            Reference::Onnx => {
                // Content-addressed: every server stores the same bytes under the same key.
                let package = super::reference::package(task);
                let sha256 = super::reference::sha256_hex(&package);
                let key = format!("canary/{sha256}.tar");
                let bytes = package.len() as i64;
                if !self.blobs.exists(&key).await? {
                    self.blobs.put(&key, package.into()).await?;
                }
                portal_store::CanaryPolicy::Package { key, sha256, bytes, manifest: super::reference::manifest(task) }
            }
        };
        let grid = self.store.trial_grid(task.as_str()).await?;
        let positions = positions(&grid, self.config.block.max(1));
        let user = super::baselines::system_user(self.store.as_ref()).await?;
        let new = NewCanary {
            robot_id: robot.id,
            user_id: user.id,
            reason,
            task: task.as_str().into(),
            cell_class: robot.cell_class.clone(),
            policy,
            positions,
            name: format!("canary: {} ({reason})", robot.name).chars().take(120).collect(),
        };
        let canary = self.store.start_canary(new, portal_store::now_millis()).await?;
        if let Some(c) = &canary {
            tracing::info!(robot = %robot.name, canary = c.id, %reason, "canary block scheduled");
            self.signals.wake_scheduler();
        }
        Ok(canary)
    }

    /// Schedules the blocks due on cells connected here; returns how many.
    pub async fn schedule(&self) -> AppResult<usize> {
        if self.config.block == 0 {
            return Ok(0);
        }
        let now = portal_store::now_millis();
        let mut scheduled = 0;
        for robot in self.store.robots().await? {
            if !self.workers.is_connected_here(robot.id)
                || !robot.is_connected(now, self.stale_after_ms)
                || robot.mode != RobotMode::Evaluation
                || robot.hold().is_some()
            {
                continue;
            }
            let inputs = self.store.canary_inputs(robot.id).await?;
            if let Some(reason) = due(&inputs, &self.config, now)
                && self.request(&robot, reason).await?.is_some()
            {
                scheduled += 1;
            }
        }
        Ok(scheduled)
    }

    /// The expected outcome of each trial run under this server's physics; `None` when a
    /// trial ran under other physics (or its provenance is missing).
    async fn expected(&self, canary: &Canary, trials: &[&Trial]) -> anyhow::Result<Option<HashMap<i64, Expected>>> {
        let provenance = self.store.trial_provenance(canary.submission_id).await?;
        let ours = Self::physics();
        if trials.iter().any(|t| provenance.get(&t.id).and_then(|p| p.software.fingerprint()) != Some(ours)) {
            return Ok(None);
        }
        let mut out = HashMap::new();
        for t in trials {
            let key = (t.task.clone(), t.target.clone(), t.material.clone(), t.location.clone(), t.seed);
            let known = self.references.lock().expect("canary references lock").get(&key).copied();
            let e = match known {
                Some(e) => e,
                None => {
                    let task: Task = t.task.parse().map_err(|e: String| anyhow::anyhow!(e))?;
                    let (trial, scratch) = ((*t).clone(), self.scratch.clone());
                    let e = tokio::task::spawn_blocking(move || simulate(task, &trial, &scratch)).await??;
                    self.references.lock().expect("canary references lock").insert(key, e);
                    e
                }
            };
            out.insert(t.id, e);
        }
        Ok(Some(out))
    }

    async fn verdict(&self, canary: &Canary) -> anyhow::Result<CanaryVerdict> {
        let trials = self.store.trials(canary.submission_id).await?;
        let counted: Vec<&Trial> = trials.iter().filter(|t| t.state.counts()).collect();
        if counted.is_empty() {
            return Ok(CanaryVerdict {
                state: CanaryState::Cancelled,
                method: None,
                trials: 0,
                successes: 0,
                mean_reward_g: None,
                detail: "no trial of the block was counted (cancelled, or robot faults)".into(),
            });
        }
        Ok(match self.expected(canary, &counted).await? {
            Some(expected) => judge_exact(&counted, &expected),
            None => {
                let past = self.store.canaries(canary.robot_id, 50).await?;
                let past: Vec<Canary> = past.into_iter().filter(|c| c.id != canary.id && c.policy == canary.policy).collect();
                history::judge(summary(&counted, CanaryMethod::History), &past)
            }
        })
    }

    /// Judges every block whose trials have ended; a failure this server recorded first
    /// alerts. Returns how many it judged.
    pub async fn judge(&self) -> anyhow::Result<usize> {
        let mut judged = 0;
        for canary in self.store.ended_canaries(20).await? {
            let verdict = self.verdict(&canary).await?;
            let now = portal_store::now_millis();
            let Some(marked) = self.store.judge_canary(canary.id, &verdict, now).await? else { continue };
            judged += 1;
            tracing::info!(canary = canary.id, robot_id = canary.robot_id, state = %verdict.state, detail = %verdict.detail, "canary block judged");
            if verdict.state == CanaryState::Failed
                && let Some(robot) = self.store.robot(canary.robot_id).await?
            {
                tracing::warn!(robot = %robot.name, canary = canary.id, marked, "canary failed; robot quarantined");
                self.alerts.canary_failed(&robot, canary.id, marked, &verdict.detail);
            }
            self.signals.results_changed();
        }
        Ok(judged)
    }

    /// Schedules and judges blocks every few seconds until the server stops.
    pub async fn run(self) {
        let mut tick = tokio::time::interval(Duration::from_secs(2));
        loop {
            tick.tick().await;
            if let Err(e) = self.judge().await {
                tracing::warn!(error = %e, "judging canary blocks failed; trying again");
            }
            if let Err(e) = self.schedule().await {
                tracing::warn!(error = %e, "scheduling canary blocks failed; trying again");
            }
        }
    }
}

/// Where a cell's canary runs stand, for the admin dashboard.
#[derive(Debug, Clone, PartialEq)]
pub enum Standing {
    /// Its newest block failed (it stays quarantined until an admin clears it).
    Failing(Canary),
    Running(Canary),
    /// A block is due and is scheduled within seconds.
    Due(CanaryReason),
}

impl Standing {
    pub fn as_str(&self) -> &'static str {
        match self {
            Standing::Failing(_) => "failing",
            Standing::Running(_) => "running",
            Standing::Due(_) => "due",
        }
    }
}

/// The cells whose canary runs need a look: failing, running or due, by robot.
pub async fn standings(store: &dyn Store, config: &CanaryConfig, robots: &[Robot], now: i64) -> StoreResult<Vec<(i64, Standing)>> {
    let latest: HashMap<i64, Canary> = store.latest_canaries().await?.into_iter().map(|c| (c.robot_id, c)).collect();
    let mut out = Vec::new();
    for r in robots {
        match latest.get(&r.id) {
            Some(c) if c.state == CanaryState::Failed => out.push((r.id, Standing::Failing(c.clone()))),
            Some(c) if c.state == CanaryState::Running => out.push((r.id, Standing::Running(c.clone()))),
            _ if r.mode == RobotMode::Evaluation && r.hold().is_none() => {
                if let Some(reason) = due(&store.canary_inputs(r.id).await?, config, now) {
                    out.push((r.id, Standing::Due(reason)));
                }
            }
            _ => {}
        }
    }
    Ok(out)
}

/// Acts on a robot's marked trials, or on `trials` among them: re-queues them (each
/// audited; the mark goes with the old result) or clears their marks (the results stand).
/// Returns how many.
pub async fn reverify(
    store: &dyn Store,
    robot_id: i64,
    action: portal_protocol::api::ReverifyAction,
    trials: Option<&[i64]>,
    actor: portal_store::AuditActor,
) -> StoreResult<usize> {
    use portal_protocol::api::ReverifyAction;
    match action {
        ReverifyAction::Clear => Ok(store.clear_reverify(robot_id, trials, actor).await? as usize),
        ReverifyAction::Requeue => {
            let marked = store.reverify_trials(robot_id).await?;
            let chosen: Vec<&Trial> = marked.iter().filter(|t| trials.is_none_or(|ids| ids.contains(&t.id))).collect();
            for t in &chosen {
                store.requeue_trial(t.id, actor).await?;
            }
            Ok(chosen.len())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use portal_protocol::TrialState;

    fn canary(state: CanaryState, created_at: i64, trials: i64, successes: i64, mean: f64) -> Canary {
        Canary {
            id: created_at,
            robot_id: 1,
            submission_id: created_at,
            reason: CanaryReason::Trials,
            policy: "builtin:expert".into(),
            state,
            method_text: None,
            trials: Some(trials),
            successes: Some(successes),
            mean_reward_g: Some(mean),
            detail: String::new(),
            marked: 0,
            created_at,
            judged_at: Some(created_at + 1),
        }
    }

    const CONFIG: CanaryConfig = CanaryConfig { block: 3, every_trials: 50, every_hours: 24 };

    #[test]
    fn a_block_is_due_first_after_a_return_after_n_trials_and_after_h_hours_but_never_twice() {
        let now = 100 * 3_600_000;
        assert_eq!(due(&CanaryInputs::default(), &CONFIG, now), Some(CanaryReason::First));
        let last = canary(CanaryState::Passed, now - 3_600_000, 3, 3, 40.0);
        let inputs = |trials_since, returned_at| CanaryInputs { last: Some(last.clone()), trials_since, returned_at };
        assert_eq!(due(&inputs(0, None), &CONFIG, now), None);
        assert_eq!(due(&inputs(49, None), &CONFIG, now), None);
        assert_eq!(due(&inputs(50, None), &CONFIG, now), Some(CanaryReason::Trials));
        assert_eq!(due(&inputs(0, Some(now - 10)), &CONFIG, now), Some(CanaryReason::Returned));
        assert_eq!(due(&inputs(0, Some(now - 7_200_000)), &CONFIG, now), None, "a return before the last block");
        assert_eq!(due(&inputs(0, None), &CONFIG, now + 23 * 3_600_000), Some(CanaryReason::Hours));
        let running = CanaryInputs { last: Some(canary(CanaryState::Running, 0, 3, 0, 0.0)), trials_since: 500, returned_at: Some(now) };
        assert_eq!(due(&running, &CONFIG, now), None, "one block at a time");
        let off = CanaryConfig { block: 0, ..CONFIG };
        assert_eq!(due(&CanaryInputs::default(), &off, now), None);
        let never = CanaryConfig { every_trials: 0, every_hours: 0, ..CONFIG };
        assert_eq!(due(&inputs(10_000, None), &never, now + 1000 * 3_600_000), None);
    }

    fn trial(id: i64, reward: f64, success: bool) -> Trial {
        let mut t = portal_store::testing::trial(id, 1, id - 1);
        (t.state, t.reward_g, t.success) = (TrialState::Finished, Some(reward), Some(success));
        t
    }

    #[test]
    fn an_exact_block_must_reproduce_every_reward_bit_for_bit() {
        let trials = [trial(1, 31.5, true), trial(2, 12.25, false)];
        let refs: Vec<&Trial> = trials.iter().collect();
        let mut expected: HashMap<i64, Expected> =
            trials.iter().map(|t| (t.id, Expected { reward_g: t.reward_g, success: t.success })).collect();
        let v = judge_exact(&refs, &expected);
        assert_eq!((v.state, v.trials, v.successes, v.mean_reward_g), (CanaryState::Passed, 2, 1, Some(21.875)));
        expected.get_mut(&2).unwrap().reward_g = Some(f64::from_bits(12.25f64.to_bits() + 1));
        let v = judge_exact(&refs, &expected);
        assert_eq!(v.state, CanaryState::Failed);
        assert!(v.detail.starts_with("1 of 2 trials differ from this server's simulator: trial 2 ("), "{}", v.detail);
    }

    #[test]
    fn the_history_test_waits_for_three_blocks_then_catches_a_drop() {
        let block = |successes: i64, mean: f64| CanaryVerdict {
            state: CanaryState::Passed,
            method: None,
            trials: 10,
            successes,
            mean_reward_g: Some(mean),
            detail: String::new(),
        };
        let past: Vec<Canary> = (0..2).map(|i| canary(CanaryState::Passed, i, 10, 9, 40.0 + i as f64)).collect();
        let v = history::judge(block(0, 0.0), &past);
        assert_eq!(v.state, CanaryState::Passed, "two blocks are no history yet");
        assert!(v.detail.contains("2 of 3"), "{}", v.detail);
        let mut past: Vec<Canary> = (0..5).map(|i| canary(CanaryState::Passed, i, 10, 9, 40.0 + i as f64)).collect();
        past.push(canary(CanaryState::Failed, 9, 10, 0, 0.0));
        assert_eq!(history::judge(block(9, 41.0), &past).state, CanaryState::Passed);
        assert_eq!(history::judge(block(8, 39.5), &past).state, CanaryState::Passed);
        let v = history::judge(block(4, 41.0), &past);
        assert_eq!(v.state, CanaryState::Failed, "4 of 10 against 90 %: {}", v.detail);
        let v = history::judge(block(9, 20.0), &past);
        assert_eq!(v.state, CanaryState::Failed, "the reward fell: {}", v.detail);
        assert!(v.detail.contains("mean reward 20.00 g"), "{}", v.detail);
        assert!((history::wilson_upper(0, 3) - 0.474).abs() < 0.01);
    }
}
