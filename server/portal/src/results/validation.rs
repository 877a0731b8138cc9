//! The offline metric's validation sets (TOTO §6.4): per task a fixed, versioned list of
//! expert demonstrations, recorded deterministically at training conditions (seeds from
//! [`seeds`], conditions from the task's split) on the simulated cells, then frozen with the
//! SHA-256 of every recording. Until dataset releases provide one, version 1 is made this way
//! on the first start with simulated cells; a new version means re-measuring every
//! submission, and boards show only values measured on the current version.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use portal_protocol::Task;
use portal_protocol::api::RobotStatus;
use portal_protocol::worker::{Controller, ServerMessage};
use portal_store::{Episode, ValidationSet};

use crate::app::AppState;
use crate::workers::Command;

/// Demonstrations in a set.
pub const SET_SIZE: usize = 12;
/// A requested demonstration that has not arrived is asked for again after this long.
const RETRY_AFTER: Duration = Duration::from_secs(600);
const ROUND: Duration = Duration::from_secs(5);
/// Submissions re-measured per round, so one round never runs for long.
const MEASURE_PER_ROUND: i64 = 20;

/// The seeds of the task's validation demonstrations: fixed, and far from any other seed the
/// portal uses (grid seeds are below 10 000, demonstration seeds are random 32-bit values).
pub fn seeds(task: Task) -> Vec<i64> {
    let base = 7_000_000_000_000 + 1_000 * Task::ALL.iter().position(|t| *t == task).unwrap_or(0) as i64;
    (0..SET_SIZE as i64).map(|i| base + i).collect()
}

/// The recorded demonstration for each validation seed, once they are all in: the scripted
/// expert's, QA passed, the first one per seed.
pub fn complete(task: Task, recorded: &[Episode]) -> Option<Vec<(String, String)>> {
    let mut by_seed: HashMap<i64, &Episode> = HashMap::new();
    for e in recorded.iter().filter(|e| e.qa_status == portal_protocol::QaStatus::Passed && e.actor == "scripted-expert") {
        if let Some(seed) = e.seed {
            by_seed.entry(seed).or_insert(e);
        }
    }
    seeds(task).iter().map(|s| by_seed.get(s).map(|e| (e.id.clone(), e.sha256.clone()))).collect()
}

/// Keeps every task's validation set in place: records what is missing, freezes a complete
/// set, and re-measures the submissions not measured on the current set.
pub async fn run(app: AppState) {
    let mut requested: HashMap<(Task, i64), Instant> = HashMap::new();
    loop {
        for task in Task::ALL {
            if let Err(e) = step(&app, task, &mut requested).await {
                tracing::warn!(%task, error = %e, "keeping the validation set failed");
            }
        }
        tokio::time::sleep(ROUND).await;
    }
}

async fn step(app: &AppState, task: Task, requested: &mut HashMap<(Task, i64), Instant>) -> anyhow::Result<()> {
    let set = match app.store.validation_set(task.as_str()).await? {
        Some(set) => set,
        None => match freeze_or_record(app, task, requested).await? {
            Some(set) => set,
            None => return Ok(()),
        },
    };
    for sub in app.store.submissions_to_measure(task.as_str(), &set.label(), MEASURE_PER_ROUND).await? {
        match super::offline::measure(app, &sub).await {
            Ok(Some(mse)) => tracing::info!(submission = sub.id, set = %set.label(), mse, "offline action error measured"),
            // Unmeasurable (a broken package): marked so it is not tried every round.
            Ok(None) => app.store.set_offline_metric(sub.id, &set.label(), None, 0, 0).await?,
            Err(e) => tracing::warn!(submission = sub.id, error = %e, "measuring the offline metric failed"),
        }
    }
    Ok(())
}

async fn freeze_or_record(
    app: &AppState,
    task: Task,
    requested: &mut HashMap<(Task, i64), Instant>,
) -> anyhow::Result<Option<ValidationSet>> {
    let recorded = app.store.expert_episodes_with_seeds(task.as_str(), &seeds(task)).await?;
    if let Some(episodes) = complete(task, &recorded) {
        return match app.store.freeze_validation_set(task.as_str(), &episodes).await {
            Ok(set) => {
                tracing::info!(set = %set.label(), "validation set frozen");
                Ok(Some(set))
            }
            // Another server froze it first.
            Err(portal_store::StoreError::Conflict(_)) => Ok(app.store.validation_set(task.as_str()).await?),
            Err(e) => Err(e.into()),
        };
    }
    let have: Vec<i64> = recorded.iter().filter_map(|e| e.seed).collect();
    let now = portal_store::now_millis();
    let cells: Vec<i64> = app
        .store
        .robots()
        .await?
        .into_iter()
        .filter(|r| r.sim && r.runs(task) && app.workers.is_connected_here(r.id))
        .filter(|r| matches!(r.status(now, app.robot_stale_after_ms()), RobotStatus::Idle | RobotStatus::Busy))
        .map(|r| r.id)
        .collect();
    for (i, seed) in seeds(task).into_iter().filter(|s| !have.contains(s)).enumerate() {
        if requested.get(&(task, seed)).is_some_and(|at| at.elapsed() < RETRY_AFTER) || cells.is_empty() {
            continue;
        }
        let conditions = crate::episodes::demo::training_conditions(task, seed as u64);
        let msg = ServerMessage::RecordEpisode { request_id: seed as u64, controller: Controller::Expert, conditions };
        if app.workers.send(cells[i % cells.len()], Command::Send(msg)) {
            requested.insert((task, seed), Instant::now());
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_are_fixed_distinct_and_at_training_conditions() {
        let (a, b) = (seeds(Task::Scooping), seeds(Task::Pouring));
        assert_eq!((a.len(), b.len()), (SET_SIZE, SET_SIZE));
        assert!(a.iter().all(|s| !b.contains(s)));
        assert_eq!(a, seeds(Task::Scooping));
        for task in Task::ALL {
            let split = portal_sim::split::of(task);
            for seed in seeds(task) {
                let c = crate::episodes::demo::training_conditions(task, seed as u64);
                assert_eq!(split.held_out_reason(&c.target, &c.material, &c.location), None);
            }
        }
    }
}
