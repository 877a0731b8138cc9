//! The offline metric's private set (TOTO §6.4): per task, scripted-expert demonstrations the
//! portal records for the purpose at fixed seeds of its own, on the same training conditions
//! as a release's training split, and never puts in any release (`datasets::plan` refuses
//! them). Nobody but an admin can read them, so no submitter can train on them. The set is
//! frozen with the SHA-256 of every recording as `<task>-v<N>`; a new version (another number
//! of demonstrations wanted, a recording deleted and replaced) means every submission is
//! measured again (`validation.rs`).

use std::sync::Arc;

use portal_protocol::{EpisodeSource, Task};
use portal_store::{Episode, Store};

use crate::episodes::commissioned::{self, Requests};
use crate::workers::WorkerHub;

/// Seeds per task reserved for the set.
pub const MAX_DEMOS: u32 = 1000;
const SEED_BASE: i64 = 8_000_000_000_000;

/// The seeds of a task's set: fixed, and far from the starter release's
/// (7 000 000 000 000 …), the evaluation grids' (below 10 000) and ad-hoc demonstrations'
/// (random 32-bit values).
pub fn seeds(task: Task, n: u32) -> Vec<i64> {
    let base = SEED_BASE + i64::from(MAX_DEMOS) * Task::ALL.iter().position(|t| *t == task).unwrap_or(0) as i64;
    (0..i64::from(n.min(MAX_DEMOS))).map(|i| base + i).collect()
}

/// Whether `e` was recorded for the set: such an episode is never released.
pub fn is_held_out(e: &Episode) -> bool {
    let end = SEED_BASE + i64::from(MAX_DEMOS) * Task::ALL.len() as i64;
    e.source == EpisodeSource::Expert && e.seed.is_some_and(|s| (SEED_BASE..end).contains(&s))
}

/// What recording the set uses: the store, the cells connected here, and how many
/// demonstrations a task's set holds.
pub struct MetricSet {
    pub store: Arc<dyn Store>,
    pub workers: Arc<WorkerHub>,
    pub wanted: u32,
    pub stale_after_ms: i64,
}

impl MetricSet {
    /// One round: asks idle cells for the demonstrations still missing, and freezes a task's
    /// new version once its demonstrations are all there and differ from the current set.
    /// `true` once every task the cells here run has its current set.
    pub async fn step(&self, requests: &mut Requests) -> anyhow::Result<bool> {
        let wanted = self.wanted.min(MAX_DEMOS);
        if wanted == 0 {
            return Ok(true);
        }
        let store = self.store.as_ref();
        let cells = commissioned::cells(store, &self.workers, self.stale_after_ms).await?;
        let mut done = !cells.tasks.is_empty();
        for task in cells.tasks {
            let recorded = commissioned::recorded(store, task, &seeds(task, MAX_DEMOS), wanted).await?;
            if !recorded.complete() {
                requests.ask(&self.workers, &cells.idle, task, &recorded);
                done = false;
                continue;
            }
            requests.settle(&recorded);
            let episodes: Vec<(String, String)> = recorded.taken.iter().map(|e| (e.id.clone(), e.sha256.clone())).collect();
            let current = store.validation_set(task.as_str()).await?;
            if episodes.is_empty() || current.is_some_and(|s| s.episodes == episodes) {
                continue;
            }
            match store.freeze_validation_set(task.as_str(), &episodes).await {
                Ok(set) => tracing::info!(set = %set.label(), episodes = episodes.len(), "offline metric set frozen"),
                // Another server froze it first; the next round compares with theirs.
                Err(portal_store::StoreError::Conflict(_)) => done = false,
                Err(e) => return Err(e.into()),
            }
        }
        Ok(done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sets_seeds_are_its_own_and_at_training_conditions() {
        let starter: Vec<i64> = Task::ALL.into_iter().flat_map(|t| crate::datasets::starter::seeds(t, 1000)).collect();
        for task in Task::ALL {
            let split = portal_sim::split::of(task);
            for seed in seeds(task, MAX_DEMOS) {
                assert!(!starter.contains(&seed));
                let c = crate::episodes::demo::training_conditions(task, seed as u64);
                assert_eq!(split.held_out_reason(&c.target, &c.material, &c.location), None);
                let mut e = portal_store::testing::episode("e", task.as_str());
                e.recording.seed = Some(seed);
                assert!(is_held_out(&e));
                // A teleoperated take or a trial's rollout never is, whatever its seed.
                e.recording.source = EpisodeSource::Teleop;
                assert!(!is_held_out(&e));
            }
        }
        let mut e = portal_store::testing::episode("e", "pouring");
        for seed in [None, Some(3), Some(7_000_000_000_000), Some(u32::MAX as i64)] {
            e.recording.seed = seed;
            assert!(!is_held_out(&e), "{seed:?}");
        }
    }
}
