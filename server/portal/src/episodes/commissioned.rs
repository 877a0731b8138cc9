//! Expert demonstrations the portal records for itself: the offline metric's private set
//! (`results::metric_set`) and the starter release (`datasets::starter`). Each asks for fixed
//! seeds per task at the task's training conditions; a request goes to one idle simulated cell
//! connected here at a time, so evaluation always comes first, and one left unanswered is asked
//! again after a while. Both purposes share one [`Requests`], so a cell never gets two.

use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};

use portal_protocol::api::RobotStatus;
use portal_protocol::worker::{Controller, ServerMessage};
use portal_protocol::{QaStatus, Task};
use portal_store::{Episode, Robot, Store, StoreResult};

use crate::workers::{WorkerCommand, WorkerHub};

/// The controller that records every commissioned demonstration.
pub const ACTOR: &str = "scripted-expert";
/// A requested demonstration that has not arrived is asked for again after this long.
const RETRY_AFTER: Duration = Duration::from_secs(180);

/// The simulated cells connected to this server: the tasks they run, and the idle ones.
pub struct Cells {
    pub tasks: Vec<Task>,
    pub idle: Vec<Robot>,
}

/// The simulated cells connected here.
pub async fn cells(store: &dyn Store, workers: &WorkerHub, stale_after_ms: i64) -> StoreResult<Cells> {
    let now = portal_store::now_millis();
    let cells: Vec<Robot> = store.robots().await?.into_iter().filter(|r| r.sim && workers.is_connected_here(r.id)).collect();
    let tasks = Task::ALL.into_iter().filter(|t| cells.iter().any(|c| c.runs(*t))).collect();
    let idle = cells.into_iter().filter(|r| r.status(now, stale_after_ms) == RobotStatus::Idle).collect();
    Ok(Cells { tasks, idle })
}

/// What the catalogue holds of a task's commissioned seeds, taken in seed order until
/// `wanted` are passed or missing.
#[derive(Debug, Default)]
pub struct Recorded {
    /// The demonstrations that passed QA, in seed order.
    pub taken: Vec<Episode>,
    /// Seeds with no demonstration yet.
    pub missing: Vec<i64>,
    /// Seeds that have one, passed or not (a request for them is answered).
    pub answered: Vec<i64>,
}

impl Recorded {
    pub fn complete(&self) -> bool {
        self.missing.is_empty()
    }
}

/// How far `seeds` (in order) are towards `wanted` passed demonstrations of `task`. A seed
/// whose demonstration failed QA is passed over for the next, never asked again.
pub async fn recorded(store: &dyn Store, task: Task, seeds: &[i64], wanted: u32) -> StoreResult<Recorded> {
    let wanted = wanted as usize;
    let looked_at = &seeds[..(wanted * 2).min(seeds.len())];
    let found = store.expert_episodes_with_seeds(task.as_str(), looked_at).await?;
    Ok(take(found, seeds, wanted, portal_sim::fingerprint::physics()))
}

/// Only demonstrations recorded under `physics` (this server's simulator) count: one from an
/// earlier simulator is of other physics, and is recorded again.
fn take(found: Vec<Episode>, seeds: &[i64], wanted: usize, physics: &str) -> Recorded {
    let mut by_seed: BTreeMap<i64, Vec<Episode>> = BTreeMap::new();
    let current = |e: &Episode| crate::episodes::metadata(e).text(portal_recording::metadata::PHYSICS_FINGERPRINT) == Some(physics);
    for e in found.into_iter().filter(|e| e.actor == ACTOR && current(e)) {
        by_seed.entry(e.seed.unwrap_or_default()).or_default().push(e);
    }
    let mut out = Recorded { answered: by_seed.keys().copied().collect(), ..Recorded::default() };
    for seed in seeds {
        if out.taken.len() + out.missing.len() >= wanted {
            break;
        }
        match by_seed.remove(seed) {
            Some(es) => out.taken.extend(es.into_iter().find(|e| e.qa_status == QaStatus::Passed)),
            None => out.missing.push(*seed),
        }
    }
    out
}

/// The requests out: seed → (cell, when asked).
#[derive(Default)]
pub struct Requests {
    asked: HashMap<i64, (i64, Instant)>,
}

impl Requests {
    /// Asks free idle cells that run `task` for its missing seeds; an answered request frees
    /// its cell, an expired one is asked again.
    pub fn ask(&mut self, workers: &WorkerHub, idle: &[Robot], task: Task, recorded: &Recorded) {
        self.settle(recorded);
        let busy: Vec<i64> = self.asked.values().map(|(robot, _)| *robot).collect();
        let mut free = idle.iter().filter(|c| c.runs(task) && !busy.contains(&c.id));
        let pending: Vec<i64> = recorded.missing.iter().copied().filter(|s| !self.asked.contains_key(s)).collect();
        for seed in &pending {
            let Some(cell) = free.next() else { break };
            let conditions = super::demo::training_conditions(task, *seed as u64);
            let msg = ServerMessage::RecordEpisode { request_id: *seed as u64, controller: Controller::Expert, conditions };
            if workers.send(cell.id, WorkerCommand::Send(msg)) {
                self.asked.insert(*seed, (cell.id, Instant::now()));
            }
        }
    }

    /// Forgets the requests `recorded` has answered, freeing their cells; each purpose settles
    /// every task it looks at, complete or not, or its last requests would hold their cells
    /// until they expired.
    pub fn settle(&mut self, recorded: &Recorded) {
        self.asked.retain(|seed, (_, at)| at.elapsed() < RETRY_AFTER && !recorded.answered.contains(seed));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PHYSICS: &str = "sha256:new";

    fn episode(id: &str, seed: i64, qa: QaStatus) -> Episode {
        let mut e = portal_store::testing::episode(id, "pouring");
        e.recording.seed = Some(seed);
        e.recording.actor = ACTOR.into();
        e.recording.qa_status = qa;
        e.recording.metadata = serde_json::json!({ portal_recording::metadata::PHYSICS_FINGERPRINT: PHYSICS }).to_string();
        e
    }

    #[test]
    fn a_demonstration_of_earlier_physics_is_recorded_again() {
        let mut old = episode("old", 1, QaStatus::Passed);
        old.recording.metadata = serde_json::json!({ portal_recording::metadata::PHYSICS_FINGERPRINT: "sha256:old" }).to_string();
        let r = take(vec![old, episode("b", 2, QaStatus::Passed)], &[1, 2], 2, PHYSICS);
        assert_eq!((r.taken.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(), r.missing), (vec!["b"], vec![1]));
    }

    #[test]
    fn an_answered_request_frees_its_cell_for_the_next_purpose() {
        let mut requests = Requests::default();
        requests.asked.insert(7, (1, Instant::now()));
        requests.asked.insert(8, (2, Instant::now()));
        requests.settle(&take(vec![episode("a", 7, QaStatus::Passed)], &[7], 1, PHYSICS));
        assert_eq!(requests.asked.keys().collect::<Vec<_>>(), vec![&8], "cell 1 is free again, cell 2 still asked");
    }

    #[test]
    fn a_failed_seed_is_passed_over_and_the_rest_are_missing_in_order() {
        let found = vec![episode("a", 1, QaStatus::Passed), episode("b", 2, QaStatus::Failed), episode("c", 4, QaStatus::Passed)];
        let r = take(found, &[1, 2, 3, 4, 5, 6], 4, PHYSICS);
        let ids: Vec<&str> = r.taken.iter().map(|e| e.id.as_str()).collect();
        // 1 and 4 passed, 2 failed (passed over), 3 and 5 missing: the four wanted.
        assert_eq!((ids, r.missing, r.answered), (vec!["a", "c"], vec![3, 5], vec![1, 2, 4]));
        assert!(!take(Vec::new(), &[1, 2], 2, PHYSICS).complete());
        assert!(take(vec![episode("a", 1, QaStatus::Passed)], &[1, 2], 1, PHYSICS).complete());
    }
}
