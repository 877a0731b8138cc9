//! The starter release (TOTO §3.3: "train offline" needs data from day one): on the first
//! start of a portal with simulated cells, the scripted expert records `starter_demos`
//! demonstrations per task at fixed seeds on the training conditions, and they are published
//! as `toto-sim` 2.0.0 (1.0.0 was recorded on the kinematic arm of simulator 1; a portal
//! upgraded from it keeps that release and records this one). Recording runs in the background (`episodes::commissioned`), one
//! request per idle cell at a time, so serving and evaluation are never delayed; progress shows
//! on `/datasets`.

use std::sync::{Arc, Mutex};

use portal_protocol::dataset::{DatasetCard, NewRelease};
use portal_protocol::{ReleaseState, Task};

use super::build::Builder;
use crate::episodes::commissioned::{self, Requests};
use crate::workers::WorkerHub;

pub const NAME: &str = "toto-sim";
pub const VERSION: &str = "2.0.0";
pub const LICENSE: &str = "CC-BY-4.0";
/// Seeds per task reserved for starter demonstrations.
pub const MAX_DEMOS: u32 = 1000;

/// The seeds of a task's starter demonstrations, fixed and far from every other seed the
/// portal uses (grid seeds are below 10 000, the offline metric's set from
/// 8 000 000 000 000, ad-hoc demonstrations random 32-bit values).
pub fn seeds(task: Task, n: u32) -> Vec<i64> {
    let base = 7_000_000_000_000 + 1_000 * Task::ALL.iter().position(|t| *t == task).unwrap_or(0) as i64;
    (0..i64::from(n.min(MAX_DEMOS))).map(|i| base + i).collect()
}

/// Per task: demonstrations recorded and wanted, while the starter release is being made, and
/// when this server first saw how many were recorded (for the pace).
#[derive(Default)]
pub struct Progress(Mutex<ProgressState>);

#[derive(Default)]
struct ProgressState {
    tasks: Option<Vec<(Task, u32, u32)>>,
    first: Option<(std::time::Instant, u32)>,
}

impl Progress {
    pub fn get(&self) -> Option<Vec<(Task, u32, u32)>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).tasks.clone()
    }

    fn set(&self, v: Option<Vec<(Task, u32, u32)>>) {
        let mut state = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let recorded = v.as_ref().map(|t| t.iter().map(|(_, done, _)| done).sum::<u32>());
        state.first = match (state.first, recorded) {
            (_, None) => None,
            (None, Some(n)) => Some((std::time::Instant::now(), n)),
            (first, Some(_)) => first,
        };
        state.tasks = v;
    }

    /// Where the starter release stands, for a researcher asking for it before it exists:
    /// "recorded: pouring 12 of 50, scooping 10 of 50 demonstrations; about 4 min to go", or
    /// that it is being built. `None` when no starter release is being made here.
    pub fn describe(&self) -> Option<String> {
        let state = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let tasks = state.tasks.as_ref()?;
        let (done, wanted) = tasks.iter().fold((0, 0), |(d, w), (_, done, wanted)| (d + done, w + wanted));
        if done >= wanted {
            return Some(format!(
                "{NAME} {VERSION}: all {wanted} demonstrations are recorded and the release is being built; it is published within minutes"
            ));
        }
        let each = tasks.iter().map(|(task, done, wanted)| format!("{task} {done} of {wanted}")).collect::<Vec<_>>().join(", ");
        let eta = state.first.and_then(|(at, first)| {
            let (since, paced) = (at.elapsed().as_secs_f64(), f64::from(done.saturating_sub(first)));
            (paced >= 1.0).then(|| since / paced * f64::from(wanted - done))
        });
        let eta = match eta {
            Some(s) => format!("about {} min to go", (s / 60.0).ceil().max(1.0)),
            // Cells run evaluation trials (the built-in baselines' first) before recordings.
            None => "the cells record them when they have no trials to run; how long it takes shows once a few are recorded".to_owned(),
        };
        Some(format!("{NAME} {VERSION} is being recorded by this portal's simulated cells: {each} demonstrations; {eta}"))
    }
}

/// What to answer someone asking for release `name` `version` before it is published, when
/// that is the starter release and this portal makes it (`wanted` demonstrations a task): how
/// far along it is, or that no cell has started on it yet.
pub fn not_published_yet(progress: &Progress, wanted: u32, name: &str, version: &str) -> Option<String> {
    if (name, version) != (NAME, VERSION) {
        return None;
    }
    progress.describe().or_else(|| {
        (wanted > 0).then(|| {
            format!(
                "{NAME} {VERSION} is not recorded yet: this portal records it on its simulated cells once they are connected; /datasets shows how far along it is"
            )
        })
    })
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

impl Starter {
    /// One round: asks idle cells for the demonstrations still missing, and starts the build
    /// once every task has its share. `true` once the starter release is published (by any
    /// server), or when none is wanted.
    pub async fn step(&self, requests: &mut Requests) -> anyhow::Result<bool> {
        let wanted = self.wanted.min(MAX_DEMOS);
        if wanted == 0 {
            return Ok(true);
        }
        let store = self.builder.store.as_ref();
        let releases = store.releases(true).await?;
        let ours = || releases.iter().filter(|r| r.name == NAME && r.version == VERSION);
        if ours().any(|r| r.state == ReleaseState::Published) {
            self.progress.set(None);
            return Ok(true);
        }
        // Every task a simulated cell runs is in the release.
        let cells = commissioned::cells(store, &self.workers, self.stale_after_ms).await?;
        if cells.tasks.is_empty() {
            return Ok(false);
        }
        let mut include = Vec::new();
        let mut progress = Vec::new();
        let mut complete = true;
        for task in cells.tasks {
            let recorded = commissioned::recorded(store, task, &seeds(task, MAX_DEMOS), wanted).await?;
            progress.push((task, recorded.taken.len() as u32, wanted));
            if recorded.complete() {
                requests.settle(&recorded);
            } else {
                complete = false;
                requests.ask(&self.workers, &cells.idle, task, &recorded);
            }
            include.extend(recorded.taken.into_iter().map(|e| e.recording.id));
        }
        self.progress.set(Some(progress));
        if !complete || ours().any(|r| r.state == ReleaseState::Building) {
            return Ok(false);
        }
        match super::start(&self.builder, None, request(include)).await {
            Ok(r) => {
                tracing::info!(release = %r.name, version = %r.version, "starter demonstrations recorded; building the starter release")
            }
            // Another server started it first.
            Err(crate::error::AppError::Conflict(_)) => {}
            Err(e) => return Err(anyhow::anyhow!("{e}")),
        }
        Ok(false)
    }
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
        uses: "Training and validating policies offline for the portal's simulated leaderboards; the validation split is for \
               researchers' own validation (the portal's offline metric uses a private set recorded at the same conditions, \
               never released). Not suited to claims about real-robot behaviour."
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
    fn progress_says_how_far_along_and_then_that_it_is_built() {
        let p = Progress::default();
        assert_eq!(p.describe(), None);
        p.set(Some(vec![(Task::Pouring, 0, 50), (Task::Scooping, 2, 50)]));
        let said = p.describe().unwrap();
        assert!(said.contains("pouring 0 of 50, scooping 2 of 50 demonstrations") && said.contains("once a few are recorded"), "{said}");
        p.set(Some(vec![(Task::Pouring, 10, 50), (Task::Scooping, 12, 50)]));
        assert!(p.describe().unwrap().contains("min to go"), "a pace once more are recorded");
        p.set(Some(vec![(Task::Pouring, 50, 50), (Task::Scooping, 50, 50)]));
        assert!(p.describe().unwrap().contains("being built"));
        p.set(None);
        assert_eq!(p.describe(), None);
    }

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
