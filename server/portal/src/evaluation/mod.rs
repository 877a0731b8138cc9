//! Evaluation: the trial grid, policy submissions and the scheduler that runs their trials on
//! robot cells (`docs/scheduling.md`).

pub mod agents;
pub mod baselines;
pub mod boards;
pub mod canaries;
pub mod grid;
pub mod queue;
pub mod reevaluations;
pub mod reference;
pub mod remote;
pub mod reports;
pub mod reruns;
pub mod sandbox;
pub mod scheduler;
pub mod status;
pub mod status_cache;
pub mod submit;
pub mod uploads;

use portal_protocol::worker::{TrialCause, TrialReport};
use portal_store::TrialOutcome;

/// Text from a worker is bounded and stripped of control characters before it is stored.
fn clean_text(s: &str) -> String {
    portal_protocol::text::printable(s, 1000)
}

/// What a worker's report means for the store; `pause_after` is `--remote-failed-starts`.
pub fn trial_outcome(report: TrialReport, pause_after: i64) -> TrialOutcome {
    let finite = |v: Option<f32>| v.filter(|x| x.is_finite()).map(f64::from);
    match report {
        TrialReport::Finished { episode_id, reward_g, success, duration_ms, inference_ms, stop } => TrialOutcome::Finished {
            reward_g: finite(reward_g),
            success,
            duration_ms: duration_ms.min(i64::MAX as u64) as i64,
            inference_ms: finite(inference_ms),
            episode_id: Some(clean_text(&episode_id)),
            stop: stop.map(|s| (s.cause, clean_text(&s.detail))),
        },
        TrialReport::PolicyFailed { error, episode_id, cause, loading } => TrialOutcome::PolicyFailed {
            error: clean_text(&error),
            episode_id: episode_id.map(|e| clean_text(&e)),
            cause: cause.unwrap_or(TrialCause::PolicyError),
            loading,
        },
        TrialReport::RobotFault { error } => TrialOutcome::RobotFault { error: clean_text(&error) },
        TrialReport::PolicyUnreachable { error } => TrialOutcome::PolicyUnreachable { error: clean_text(&error), pause_after },
    }
}
