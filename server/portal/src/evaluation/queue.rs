//! What a submitter is told about the wait: the queue position and start estimate, predicted
//! with the same order the scheduler leases by (`portal_store::queue`).
//!
//! Predicting reads every queued trial of the board and replays the lease order over them, so
//! one board's positions are computed once and shared by every reader (status pages, their
//! live events) while they are fresh: under [`ALWAYS_FRESH_FOR`] old, or under [`FRESH_FOR`]
//! with no trial started or ended on this server since. One reader recomputes a stale board
//! while the others keep the positions before it.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use portal_protocol::{CellClass, RobotMode, Task};
use portal_store::{Robot, Store, StoreResult, Submission};

use super::scheduler::USAGE_WINDOW_MS;

/// How long a board's positions serve readers while nothing started or ended here (other
/// servers' leases move them too).
pub const FRESH_FOR: Duration = Duration::from_secs(1);
/// How long they serve readers whatever happened: under load trials start and end many times
/// a second, and recomputing for each would put every reader behind the computation.
pub const ALWAYS_FRESH_FOR: Duration = Duration::from_millis(250);

/// Whether what was computed `at`, when this server's results version was `computed`, still
/// serves readers at results version `now`.
pub fn fresh(at: Instant, computed: u64, now: u64) -> bool {
    at.elapsed() < ALWAYS_FRESH_FOR || (computed == now && at.elapsed() < FRESH_FOR)
}

/// One board's queue as readers see it.
#[derive(Debug, Default)]
pub struct BoardQueue {
    /// Queue position of every submission with a queued trial.
    pub positions: HashMap<i64, i64>,
    /// Trials of the board running now.
    pub running: i64,
    /// The median time a trial of the board recently took on a cell (lease to result).
    pub trial_ms: Option<i64>,
    /// The robots when the positions were computed: which cells can take the board's trials
    /// (read once per board and freshness, not once per status read).
    pub robots: Vec<Robot>,
}

#[derive(Clone)]
struct Cached {
    at: Instant,
    version: u64,
    queue: Arc<BoardQueue>,
}

#[derive(Default)]
struct Slot {
    cached: std::sync::Mutex<Option<Cached>>,
    /// Held by the one reader computing the board's queue.
    computing: tokio::sync::Mutex<()>,
}

/// Every board's shared [`BoardQueue`].
#[derive(Default)]
pub struct QueueCache {
    boards: std::sync::Mutex<HashMap<(String, CellClass), Arc<Slot>>>,
}

impl QueueCache {
    /// The board's queue: a fresh one as is; otherwise computed by one reader while the others
    /// keep the one before (or, when there is none yet, wait for it).
    pub async fn board(
        &self,
        store: &dyn Store,
        task: &str,
        cell_class: &CellClass,
        version: u64,
        now: i64,
    ) -> StoreResult<Arc<BoardQueue>> {
        let slot = self.boards.lock().expect("queue cache lock").entry((task.to_owned(), cell_class.clone())).or_default().clone();
        let current = || slot.cached.lock().expect("queue slot lock").clone();
        let fresh = |c: &Cached| fresh(c.at, c.version, version);
        if let Some(c) = current().filter(fresh) {
            return Ok(c.queue);
        }
        let _computing = match slot.computing.try_lock() {
            Ok(guard) => guard,
            Err(_) => match current() {
                Some(stale) => return Ok(stale.queue),
                None => {
                    let guard = slot.computing.lock().await;
                    if let Some(c) = current().filter(fresh) {
                        return Ok(c.queue);
                    }
                    guard
                }
            },
        };
        let snapshot = store.queue(task, cell_class, now, USAGE_WINDOW_MS).await?;
        let robots = store.robots().await?;
        let queue = Arc::new(BoardQueue {
            positions: snapshot.positions(),
            running: snapshot.running,
            trial_ms: snapshot.median_trial_ms(),
            robots,
        });
        *slot.cached.lock().expect("queue slot lock") = Some(Cached { at: Instant::now(), version, queue: queue.clone() });
        Ok(queue)
    }
}

/// The prediction for one submission.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Wait {
    /// Trials of other submissions leased before this one's next trial.
    pub position: i64,
    /// When that trial is expected to start, Unix milliseconds; `None` when no cell can take
    /// it now (then [`Wait::note`] says why).
    pub estimated_start: Option<i64>,
    pub note: Option<String>,
}

/// Before a board's first trial ends there is no measured time per trial: the task's horizon
/// and the setup around it are the first guess.
fn first_guess_ms(task: &str) -> i64 {
    task.parse::<Task>().map(|t| (t.horizon_s() * 1000.0) as i64 + 3000).unwrap_or(20_000)
}

/// `None` unless the submission has a queued trial. The trials ahead (and those running, about
/// half done) are shared out over the cells that can take the board's trials now: of its
/// class and task, in evaluation mode, without a hold, connected. The time per trial is the
/// board's recent median on its cells. A paused submission has no estimate (the note says
/// why), and one running as many trials as its `max_sessions` allows (`own_running`) starts its
/// next no sooner than one of those ends.
pub fn wait(queue: &BoardQueue, sub: &Submission, robots: &[Robot], now: i64, stale_after_ms: i64, own_running: i64) -> Option<Wait> {
    if !sub.is_active() {
        return None;
    }
    let position = *queue.positions.get(&sub.id)?;
    if let Some(reason) = sub.paused() {
        let note = match reason {
            portal_protocol::PauseReason::PolicyUnreachable => "paused: its policy server could not be reached; it starts when resumed",
            portal_protocol::PauseReason::AwaitingAgent => {
                "paused: it starts once its agent (portal-client serve-policy) has connected and passed the check"
            }
        };
        return Some(Wait { position, estimated_start: None, note: Some(note.into()) });
    }
    let cells = robots
        .iter()
        .filter(|r| {
            r.cell_class == sub.cell_class
                && sub.task.parse().is_ok_and(|t| r.runs(t))
                && r.mode == RobotMode::Evaluation
                && r.hold().is_none()
                && r.is_connected(now, stale_after_ms)
        })
        .count() as i64;
    if cells == 0 {
        let note = format!(
            "no {} cell for {} can run it now (none is connected, healthy and in evaluation mode); it starts when one can",
            sub.cell_class, sub.task
        );
        return Some(Wait { position, estimated_start: None, note: Some(note) });
    }
    let per_trial_ms = queue.trial_ms.unwrap_or_else(|| first_guess_ms(&sub.task));
    let mut estimated_start = now + (position * per_trial_ms + queue.running * per_trial_ms / 2) / cells;
    if sub.max_sessions.is_some_and(|max| own_running >= max) {
        // Its own running trials, about half done, hold every session it may have.
        estimated_start = estimated_start.max(now + per_trial_ms / 2);
    }
    Some(Wait { position, estimated_start: Some(estimated_start), note: None })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_cells_that_can_take_the_trials_count_and_none_is_said() {
        let queue = BoardQueue { positions: [(1, 4)].into(), running: 2, trial_ms: Some(10_000), ..Default::default() };
        let sub = portal_store::testing::submission(1, "pouring");
        let now = 1_000_000;
        let mut evaluating = portal_store::testing::robot(1, "pouring", now);
        let mut teleop = portal_store::testing::robot(2, "pouring", now);
        teleop.mode = RobotMode::Teleop;
        let w = wait(&queue, &sub, &[evaluating.clone(), teleop.clone()], now, 15_000, 0).unwrap();
        // 4 trials ahead and 2 half-done, at the board's 10 s per trial, on the one cell.
        assert_eq!(w, Wait { position: 4, estimated_start: Some(now + 50_000), note: None });
        let w = wait(&queue, &sub, &[teleop], now, 15_000, 0).unwrap();
        assert_eq!((w.position, w.estimated_start), (4, None));
        assert!(w.note.unwrap().contains("no panda-sim cell for pouring can run it now"));
        evaluating.last_seen_at = Some(now - 60_000);
        assert_eq!(
            wait(&queue, &sub, &[evaluating.clone()], now, 15_000, 0).unwrap().estimated_start,
            None,
            "an offline cell does not count"
        );
        // Before any trial ended, the task's horizon and setup.
        let fresh = BoardQueue { trial_ms: None, ..queue };
        let w = wait(&fresh, &sub, &[portal_store::testing::robot(1, "pouring", now)], now, 15_000, 0).unwrap();
        assert_eq!(w.estimated_start, Some(now + 5 * (12_000 + 3000)));
    }

    #[test]
    fn a_remote_policy_at_its_session_limit_or_paused_waits_for_itself() {
        let now = 1_000_000;
        let cells: Vec<_> = (1..=4).map(|i| portal_store::testing::robot(i, "pouring", now)).collect();
        // First in line, nothing else running, four cells: it would start at once...
        let queue = BoardQueue { positions: [(1, 0)].into(), running: 1, trial_ms: Some(10_000), ..Default::default() };
        let mut sub = portal_store::testing::submission(1, "pouring");
        sub.max_sessions = Some(1);
        assert_eq!(wait(&queue, &sub, &cells, now, 15_000, 0).unwrap().estimated_start, Some(now + 1_250));
        // ...but its one session is busy with its own running trial.
        assert_eq!(wait(&queue, &sub, &cells, now, 15_000, 1).unwrap().estimated_start, Some(now + 5_000));
        sub.paused_text = Some("awaiting_agent".into());
        let w = wait(&queue, &sub, &cells, now, 15_000, 0).unwrap();
        assert_eq!(w.estimated_start, None);
        assert!(w.note.unwrap().contains("its agent"));
    }
}
