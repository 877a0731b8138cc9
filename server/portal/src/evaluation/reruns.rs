//! Exact re-runs (`docs/leaderboard.md`, Exact re-runs): an admin runs a finished simulated
//! submission again, as a copy on no board. The simulator is deterministic, so every trial the
//! copy ran under the original's physics fingerprint must give the same reward and success bit
//! for bit; one that does not is a reproducibility alert naming the trials, both cells and
//! their provenance. The verdict is written once, by whichever server compares it first.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use portal_protocol::api::RerunVerdict;
use portal_protocol::provenance::TrialProvenance;
use portal_protocol::{EntryVisibility, SubmissionState};
use portal_store::{AuditActor, NewSubmission, Store, StoreError, StoreResult, Submission, Trial, User};

use crate::alerts::Alerts;
use crate::error::{AppError, AppResult};
use crate::signals::Signals;

/// At most this many differing trials are named in a verdict; the rest are counted.
const NAMED: usize = 10;

/// Queues an exact re-run of finished submission `id` for `admin`: a private copy of it (same
/// package or built-in controller, task and cell class) at admin priority, on no board and
/// under no quota. Refuses ([`StoreError::WrongState`]) an unfinished submission, one of a
/// real cell class (real cells are not deterministic) and a re-run itself.
pub async fn request(store: &dyn Store, admin: &User, id: i64) -> AppResult<Submission> {
    let sub = store.submission(id).await?.ok_or_else(|| AppError::not_found("submission"))?;
    let refuse = |state: String, allowed| StoreError::WrongState { what: "submission", state, allowed, action: "re-run exactly" };
    if sub.rerun_of.is_some() {
        return Err(refuse("a re-run".into(), "an original submission").into());
    }
    if !sub.cell_class.is_sim() {
        return Err(refuse(format!("evaluated on {} cells", sub.cell_class), "evaluated on simulated cells").into());
    }
    if sub.state != SubmissionState::Finished {
        return Err(refuse(sub.state.to_string(), "finished").into());
    }
    let new = NewSubmission {
        user_id: admin.id,
        task: sub.task.clone(),
        cell_class: sub.cell_class.clone(),
        name: format!("re-run of #{}: {}", sub.id, sub.name).chars().take(120).collect(),
        method: sub.method.clone(),
        representation: sub.representation.clone(),
        description: String::new(),
        paper_url: String::new(),
        code_url: String::new(),
        anonymous: false,
        visibility: EntryVisibility::Private,
        baseline: sub.baseline.clone(),
        package_key: sub.package_key.clone(),
        package_sha256: sub.package_sha256.clone(),
        package_bytes: sub.package_bytes,
        manifest: sub.manifest.clone(),
        inference_ms: sub.inference_ms,
        rerun_of: Some(sub.id),
        max_sessions: sub.max_sessions,
        secret: None,
        paused: None,
    };
    let copy = store.create_submission(new, None, portal_store::now_millis()).await?;
    store
        .record_audit(AuditActor::user(admin.id), "submission.rerun", &format!("submission #{}", sub.id), &format!("as #{}", copy.id))
        .await?;
    Ok(copy)
}

/// A submission's trials and what produced each.
pub struct Run<'a> {
    pub trials: &'a [Trial],
    pub provenance: &'a HashMap<i64, TrialProvenance>,
}

/// How one trial of a re-run compares with the original's.
fn outcome(t: &Trial) -> String {
    let reward = t.reward_g.map_or_else(|| "no reward".to_owned(), |g| format!("{g:.3} g"));
    let success = match t.success {
        Some(true) => "success",
        Some(false) => "no success",
        None => "success unknown",
    };
    format!("{} {reward}, {success}", t.state)
}

fn produced_by(p: &TrialProvenance) -> String {
    format!(
        "robot {} ({}, physics {}, worker {}, server {})",
        p.robot,
        p.software.label(),
        p.software.fingerprint().unwrap_or("none"),
        p.worker.short(),
        p.server.short()
    )
}

/// Compares a re-run with its original position by position: trials both counted and ran
/// under the same physics fingerprint must agree exactly (state, reward bits, success).
pub fn compare(original: Run<'_>, rerun: Run<'_>) -> (RerunVerdict, String) {
    let by_position: HashMap<i64, &Trial> = original.trials.iter().map(|t| (t.position, t)).collect();
    let (mut compared, mut other_physics, mut differing) = (0usize, 0usize, Vec::new());
    for r in rerun.trials {
        let Some(o) = by_position.get(&r.position) else { continue };
        if !o.state.counts() || !r.state.counts() {
            continue;
        }
        let (Some(po), Some(pr)) = (original.provenance.get(&o.id), rerun.provenance.get(&r.id)) else { continue };
        if po.software.fingerprint().is_none() || po.software.fingerprint() != pr.software.fingerprint() {
            other_physics += 1;
            continue;
        }
        compared += 1;
        let same = o.state == r.state && o.reward_g.map(f64::to_bits) == r.reward_g.map(f64::to_bits) && o.success == r.success;
        if !same {
            differing.push(format!(
                "trial {} (seed {}): {} on {} vs {} on {}",
                r.position + 1,
                r.seed,
                outcome(o),
                produced_by(po),
                outcome(r),
                produced_by(pr)
            ));
        }
    }
    let skipped =
        if other_physics > 0 { format!("; {other_physics} ran under other physics and were not compared") } else { String::new() };
    if compared == 0 {
        return (RerunVerdict::Incomparable, format!("no trial ran under the original's physics{skipped}"));
    }
    if differing.is_empty() {
        return (RerunVerdict::Reproduced, format!("all {compared} trials compared reproduced bit for bit{skipped}"));
    }
    let more = differing.len().saturating_sub(NAMED);
    let mut detail = format!(
        "{} of {compared} trials compared differ{skipped}: {}",
        differing.len(),
        differing[..differing.len().min(NAMED)].join("; ")
    );
    if more > 0 {
        detail.push_str(&format!("; and {more} more"));
    }
    (RerunVerdict::Mismatch, detail)
}

/// What judging re-runs uses.
#[derive(Clone)]
pub struct Reruns {
    pub store: Arc<dyn Store>,
    pub alerts: Alerts,
    pub signals: Arc<Signals>,
}

impl Reruns {
    /// Compares every finished re-run not compared yet; a mismatch this server recorded first
    /// alerts admins and enters both cells' histories. Returns how many it judged.
    pub async fn judge(&self) -> StoreResult<usize> {
        let store = self.store.as_ref();
        let mut judged = 0;
        for rerun in store.unjudged_reruns(20).await? {
            let Some(original_id) = rerun.rerun_of else { continue };
            let (ot, op) = (store.trials(original_id).await?, store.trial_provenance(original_id).await?);
            let (rt, rp) = (store.trials(rerun.id).await?, store.trial_provenance(rerun.id).await?);
            let (verdict, detail) = compare(Run { trials: &ot, provenance: &op }, Run { trials: &rt, provenance: &rp });
            if !store.judge_rerun(rerun.id, verdict, &detail).await? {
                continue;
            }
            judged += 1;
            tracing::info!(rerun = rerun.id, original = original_id, %verdict, "exact re-run compared");
            if verdict == RerunVerdict::Mismatch {
                let text = format!("Re-run #{} of submission #{original_id} did not reproduce it: {detail}", rerun.id);
                self.alerts.reproducibility(rerun.id, original_id, &text, &detail);
                let robots: std::collections::BTreeSet<i64> = op.values().chain(rp.values()).map(|p| p.robot_id).collect();
                let entry: String = text.chars().take(2000).collect();
                for robot in robots {
                    if let Err(e) = store.record_robot_event(robot, "rerun_mismatch", &entry).await {
                        tracing::warn!(robot_id = robot, error = %e, "recording a re-run mismatch in the robot's history failed");
                    }
                }
            }
            self.signals.results_changed();
        }
        Ok(judged)
    }

    /// Judges re-runs every few seconds until the server stops.
    pub async fn run(self) {
        let mut tick = tokio::time::interval(Duration::from_secs(2));
        loop {
            tick.tick().await;
            if let Err(e) = self.judge().await {
                tracing::warn!(error = %e, "comparing re-runs failed; trying again");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use portal_protocol::TrialState;
    use portal_protocol::build::Build;
    use portal_protocol::provenance::CellSoftware;

    fn trial(id: i64, position: i64, reward: f64) -> Trial {
        let mut t = portal_store::testing::trial(id, 1, position);
        (t.state, t.reward_g, t.success) = (TrialState::Finished, Some(reward), Some(reward > 20.0));
        t
    }

    fn record(robot: &str, fingerprint: &str) -> TrialProvenance {
        let build = Build { version: "0.1.0".into(), commit: "c".repeat(40) };
        TrialProvenance {
            episode_id: "e".into(),
            robot_id: 1,
            robot: robot.into(),
            cell_class: "panda-sim".into(),
            software: CellSoftware::Simulator { name: "portal-sim".into(), version: "0.1.0".into(), fingerprint: fingerprint.into() },
            worker: build.clone(),
            server: build,
            grid_version: 1,
            seed: 0,
            policy: "builtin:expert".into(),
            recorded_at: 0,
        }
    }

    #[test]
    fn only_trials_of_one_physics_are_compared_and_they_must_agree_bit_for_bit() {
        let original: Vec<Trial> = (0..3).map(|p| trial(p + 1, p, 10.0 + p as f64)).collect();
        let op: HashMap<i64, TrialProvenance> = original.iter().map(|t| (t.id, record("sim-1", "sha256:a"))).collect();
        let same: Vec<Trial> = (0..3).map(|p| trial(p + 11, p, 10.0 + p as f64)).collect();
        let sp: HashMap<i64, TrialProvenance> = same.iter().map(|t| (t.id, record("sim-2", "sha256:a"))).collect();
        let run = |trials, provenance| Run { trials, provenance };
        let (v, detail) = compare(run(&original, &op), run(&same, &sp));
        assert_eq!((v, detail.as_str()), (RerunVerdict::Reproduced, "all 3 trials compared reproduced bit for bit"));
        // One ulp off on one trial.
        let mut off = same.clone();
        off[1].reward_g = Some(f64::from_bits(11.0f64.to_bits() + 1));
        let (v, detail) = compare(run(&original, &op), run(&off, &sp));
        assert_eq!(v, RerunVerdict::Mismatch);
        assert!(detail.starts_with("1 of 3 trials compared differ: trial 2 (seed "), "{detail}");
        assert!(detail.contains("robot sim-1 (portal-sim 0.1.0, physics sha256:a") && detail.contains("robot sim-2"), "{detail}");
        // Under other physics nothing is compared; a trial the re-run did not count is skipped.
        let other: HashMap<i64, TrialProvenance> = same.iter().map(|t| (t.id, record("sim-3", "sha256:b"))).collect();
        let (v, detail) = compare(run(&original, &op), run(&off, &other));
        assert_eq!(
            (v, detail.as_str()),
            (RerunVerdict::Incomparable, "no trial ran under the original's physics; 3 ran under other physics and were not compared")
        );
        let mut faulted = off.clone();
        faulted[1].state = TrialState::RobotFault;
        assert_eq!(compare(run(&original, &op), run(&faulted, &sp)).0, RerunVerdict::Reproduced);
    }
}
