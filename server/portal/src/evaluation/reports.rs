//! A robot's trial result is believed only with its evidence: the recording this robot
//! uploaded for this very trial. The lease itself is checked by the store (`finish_trial`);
//! here, the episode a result names must be in the catalogue, uploaded by the reporting robot,
//! recorded for the trial and submission (its metadata), under the trial's conditions and
//! seed, and with the reward the result claims. Anything else is refused and alerts admins.

use portal_store::{Episode, Store, Trial, TrialOutcome};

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
}

fn grams(v: Option<f64>) -> String {
    v.map_or_else(|| "no reward".into(), |g| format!("{g:.3}"))
}

/// Checks the recording `outcome` names against `trial`, for `robot_id`.
pub fn vouch(robot_id: i64, trial: &Trial, episode: Option<&Episode>, outcome: &TrialOutcome) -> Result<(), ReportRefused> {
    let (episode_id, reward) = match outcome {
        TrialOutcome::RobotFault { .. } => return Ok(()),
        // A policy can fail before anything was recorded (it did not load, its first query broke).
        TrialOutcome::PolicyFailed { episode_id: None, .. } => return Ok(()),
        TrialOutcome::PolicyFailed { episode_id: Some(id), .. } => (id, None),
        TrialOutcome::Finished { episode_id: None, .. } => return Err(ReportRefused::NoEpisode),
        TrialOutcome::Finished { episode_id: Some(id), reward_g, .. } => (id, Some(*reward_g)),
    };
    let e = episode.filter(|e| e.id == *episode_id).ok_or_else(|| ReportRefused::UnknownEpisode(episode_id.clone()))?;
    if e.robot_id != robot_id {
        return Err(ReportRefused::OtherRobot(e.id.clone()));
    }
    let meta: std::collections::BTreeMap<String, String> = serde_json::from_str(&e.metadata).unwrap_or_default();
    let named = |key: &str| meta.get(key).and_then(|v| v.trim().parse::<i64>().ok());
    if named("trial_id") != Some(trial.id) || named("submission_id") != Some(trial.submission_id) {
        let recorded = match (meta.get("trial_id"), meta.get("submission_id")) {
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
    Ok(())
}

/// Loads what [`vouch`] needs and checks it.
pub async fn check(store: &dyn Store, robot_id: i64, trial_id: i64, outcome: &TrialOutcome) -> anyhow::Result<Result<(), ReportRefused>> {
    let Some(trial) = store.trial(trial_id).await?.filter(|t| t.robot_id == Some(robot_id)) else {
        // A stale or foreign lease: the store decides (ignored, or refused as another's).
        return Ok(Ok(()));
    };
    let id = match outcome {
        TrialOutcome::Finished { episode_id: Some(id), .. } | TrialOutcome::PolicyFailed { episode_id: Some(id), .. } => Some(id),
        _ => None,
    };
    let episode = match id {
        Some(id) => store.episode(id).await?,
        None => None,
    };
    Ok(vouch(robot_id, &trial, episode.as_ref(), outcome))
}
