//! The starter release (TOTO §3.3: "train offline" needs data from day one): on the first
//! start of a portal with simulated cells, the scripted expert records `starter_demos`
//! demonstrations per task at fixed seeds on the training conditions, and they are published
//! as `toto-sim` 1.0.0. Recording runs in the background, one request per idle cell at a time,
//! so serving and evaluation are never delayed; progress shows on `/datasets`.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use portal_protocol::api::RobotStatus;
use portal_protocol::dataset::{DatasetCard, NewRelease};
use portal_protocol::worker::{Controller, ServerMessage};
use portal_protocol::{QaStatus, ReleaseState, Task};

use super::build::Builder;
use crate::workers::{WorkerCommand, WorkerHub};

pub const NAME: &str = "toto-sim";
pub const VERSION: &str = "1.0.0";
pub const LICENSE: &str = "CC-BY-4.0";
/// Seeds per task reserved for starter demonstrations.
pub const MAX_DEMOS: u32 = 1000;
const ROUND: Duration = Duration::from_secs(1);
/// A requested demonstration that has not arrived is asked for again after this long.
const RETRY_AFTER: Duration = Duration::from_secs(180);

/// The seeds of a task's starter demonstrations, fixed and far from every other seed the
/// portal uses (grid seeds are below 10 000, ad-hoc demonstrations random 32-bit values).
pub fn seeds(task: Task, n: u32) -> Vec<i64> {
    let base = 7_000_000_000_000 + 1_000 * Task::ALL.iter().position(|t| *t == task).unwrap_or(0) as i64;
    (0..i64::from(n.min(MAX_DEMOS))).map(|i| base + i).collect()
}

/// Per task: demonstrations recorded and wanted, while the starter release is being made.
#[derive(Default)]
pub struct Progress(Mutex<Option<Vec<(Task, u32, u32)>>>);

impl Progress {
    pub fn get(&self) -> Option<Vec<(Task, u32, u32)>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
    fn set(&self, v: Option<Vec<(Task, u32, u32)>>) {
        *self.0.lock().unwrap_or_else(|p| p.into_inner()) = v;
    }
}

/// What making the starter release uses: the builder it hands the release to, the cells
/// connected here, where progress shows, and how many demonstrations a task gets.
pub struct Starter {
    pub builder: Builder,
    pub workers: Arc<WorkerHub>,
    pub progress: Arc<Progress>,
    pub wanted: u32,
    pub stale_after_ms: i64,
}

/// Records the starter demonstrations and publishes the release, or returns at once when
/// none are wanted.
pub async fn run(app: Starter) {
    let wanted = app.wanted.min(MAX_DEMOS);
    if wanted == 0 {
        return;
    }
    let mut asked: HashMap<i64, (i64, Instant)> = HashMap::new();
    loop {
        match round(&app, wanted, &mut asked).await {
            Ok(true) => {
                app.progress.set(None);
                return;
            }
            Ok(false) => {}
            Err(e) => tracing::warn!(error = %e, "making the starter release failed; trying again"),
        }
        tokio::time::sleep(ROUND).await;
    }
}

/// One round; `true` once the starter release is published (by any server).
async fn round(app: &Starter, wanted: u32, asked: &mut HashMap<i64, (i64, Instant)>) -> anyhow::Result<bool> {
    let store = app.builder.store.as_ref();
    let releases = store.releases(true).await?;
    let ours = || releases.iter().filter(|r| r.name == NAME);
    if ours().any(|r| r.state == ReleaseState::Published) {
        return Ok(true);
    }
    let now = portal_store::now_millis();
    let cells: Vec<portal_store::Robot> =
        store.robots().await?.into_iter().filter(|r| r.sim && app.workers.is_connected_here(r.id)).collect();
    // Every task a simulated cell runs is in the release; requests go to idle cells only, so
    // evaluation always comes first.
    let tasks: Vec<Task> = Task::ALL.into_iter().filter(|t| cells.iter().any(|c| c.runs(*t))).collect();
    let cells: Vec<portal_store::Robot> = cells.into_iter().filter(|r| r.status(now, app.stale_after_ms) == RobotStatus::Idle).collect();
    if tasks.is_empty() {
        return Ok(false);
    }
    asked.retain(|_, (_, at)| at.elapsed() < RETRY_AFTER);
    let mut include = Vec::new();
    let mut progress = Vec::new();
    let mut complete = true;
    for task in &tasks {
        let seeds = seeds(*task, MAX_DEMOS);
        let recorded = store.expert_episodes_with_seeds(task.as_str(), &seeds[..(wanted as usize * 2).min(seeds.len())]).await?;
        let mut by_seed: BTreeMap<i64, Vec<&portal_store::Episode>> = BTreeMap::new();
        for e in recorded.iter().filter(|e| e.actor == "scripted-expert") {
            by_seed.entry(e.seed.unwrap_or_default()).or_default().push(e);
        }
        // An answered request frees its cell.
        asked.retain(|seed, _| !by_seed.contains_key(seed));
        // Seeds in order; a seed whose demonstration failed QA is passed over, not retried.
        let (mut taken, mut missing) = (Vec::new(), Vec::new());
        for seed in &seeds {
            if taken.len() + missing.len() >= wanted as usize {
                break;
            }
            match by_seed.get(seed) {
                Some(es) => {
                    if let Some(e) = es.iter().find(|e| e.qa_status == QaStatus::Passed) {
                        taken.push(e.id.clone());
                    }
                }
                None => missing.push(*seed),
            }
        }
        progress.push((*task, taken.len() as u32, wanted));
        if !missing.is_empty() {
            complete = false;
            let busy: Vec<i64> = asked.values().map(|(robot, _)| *robot).collect();
            let mut free = cells.iter().filter(|c| c.runs(*task) && !busy.contains(&c.id));
            let pending: Vec<i64> = missing.iter().copied().filter(|s| !asked.contains_key(s)).collect();
            for seed in &pending {
                let Some(cell) = free.next() else { break };
                let conditions = crate::episodes::demo::training_conditions(*task, *seed as u64);
                let msg = ServerMessage::RecordEpisode { request_id: *seed as u64, controller: Controller::Expert, conditions };
                if app.workers.send(cell.id, WorkerCommand::Send(msg)) {
                    asked.insert(*seed, (cell.id, Instant::now()));
                }
            }
        }
        include.extend(taken);
    }
    app.progress.set(Some(progress));
    if !complete || ours().any(|r| r.state == ReleaseState::Building) {
        return Ok(false);
    }
    match super::start(&app.builder, None, request(include)).await {
        Ok(r) => tracing::info!(release = %r.name, version = %r.version, "starter demonstrations recorded; building the starter release"),
        // Another server started it first.
        Err(crate::error::AppError::Conflict(_)) => {}
        Err(e) => return Err(anyhow::anyhow!("{e}")),
    }
    Ok(false)
}

fn request(include: Vec<String>) -> NewRelease {
    NewRelease {
        name: NAME.into(),
        version: VERSION.into(),
        license: LICENSE.into(),
        card: card(),
        filter: None,
        include,
        exclude: Vec::new(),
        validation_percent: None,
    }
}

/// The starter release's dataset card (Gebru et al.'s datasheet sections).
pub fn card() -> DatasetCard {
    DatasetCard {
        motivation: "A first offline dataset for the portal's simulated TOTO tasks, so a researcher can train a policy before any \
                     real robot data is released and then test it online on the same simulated cells (TOTO: train offline, test online)."
            .into(),
        composition: "Scripted-expert demonstrations of each task at fixed seeds, on the training conditions of the task's split only \
                      (seen targets, seen materials, training locations; lighting varies). Each episode holds joint states, joint \
                      commands, RGB camera images and the task reward. Held-out evaluation conditions are never included."
            .into(),
        collection_process: "Recorded by the portal itself on its simulated robot cells, with the scripted expert controller \
                             at the cell's control rate; every recording passed the portal's QA checks (complete MCAP file, \
                             finite joint values, camera images, matching step counts) before release."
            .into(),
        preprocessing: "None beyond the recording: the MCAP masters are released as recorded. The LeRobot export is derived \
                        from them: one row per control step (state at or before the command, the command as action, reward so \
                        far), and video frames re-encoded at exactly the control rate."
            .into(),
        uses: "Training and validating policies offline for the portal's simulated leaderboards; the validation split is the \
               offline-metric set the portal measures every submission on. Not suited to claims about real-robot behaviour."
            .into(),
        distribution: "Downloadable from this portal as individual files with SHA-256 checksums, under CC-BY-4.0.".into(),
        maintenance: "Maintained by the portal's administrators. A published version never changes; corrections and additions \
                      appear as new versions with a changelog."
            .into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_are_fixed_distinct_and_at_training_conditions() {
        let (a, b) = (seeds(Task::Scooping, 50), seeds(Task::Pouring, 50));
        assert_eq!((a.len(), b.len()), (50, 50));
        assert!(a.iter().all(|s| !b.contains(s)));
        assert_eq!(seeds(Task::Scooping, 5000).len(), MAX_DEMOS as usize);
        for task in Task::ALL {
            let split = portal_sim::split::of(task);
            for seed in seeds(task, 50) {
                let c = crate::episodes::demo::training_conditions(task, seed as u64);
                assert_eq!(split.held_out_reason(&c.target, &c.material, &c.location), None);
            }
        }
        assert!(crate::datasets::check_request(&request(vec![])).is_ok(), "the starter request is valid");
    }
}
