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

use portal_protocol::{CellClass, Task};
use portal_store::{Robot, Store, StoreResult, Submission};

use super::scheduler::USAGE_WINDOW_MS;

/// How long a board's positions serve readers while nothing started or ended here (other
/// servers' leases move them too).
pub const FRESH_FOR: Duration = Duration::from_secs(1);
/// How long they serve readers whatever happened: under load trials start and end many times
/// a second, and recomputing for each would put every reader behind the computation.
pub const ALWAYS_FRESH_FOR: Duration = Duration::from_millis(250);

/// One board's queue as readers see it.
#[derive(Debug, Default)]
pub struct BoardQueue {
    /// Queue position of every submission with a queued trial.
    pub positions: HashMap<i64, i64>,
    /// Trials of the board running now.
    pub running: i64,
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
        let fresh = |c: &Cached| c.at.elapsed() < ALWAYS_FRESH_FOR || (c.version == version && c.at.elapsed() < FRESH_FOR);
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
        let queue = Arc::new(BoardQueue { positions: snapshot.positions(), running: snapshot.running });
        *slot.cached.lock().expect("queue slot lock") = Some(Cached { at: Instant::now(), version, queue: queue.clone() });
        Ok(queue)
    }
}

/// The prediction for one submission.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wait {
    /// Trials of other submissions leased before this one's next trial.
    pub position: i64,
    /// When that trial is expected to start, Unix milliseconds.
    pub estimated_start: i64,
}

/// `None` unless the submission has a queued trial.
pub fn wait(queue: &BoardQueue, sub: &Submission, robots: &[Robot], now: i64, stale_after_ms: i64) -> Option<Wait> {
    if !sub.is_active() {
        return None;
    }
    let position = *queue.positions.get(&sub.id)?;
    let cells = robots
        .iter()
        .filter(|r| {
            r.cell_class == sub.cell_class
                && sub.task.parse().is_ok_and(|t| r.runs(t))
                && r.hold().is_none()
                && r.is_connected(now, stale_after_ms)
        })
        .count()
        .max(1) as i64;
    // A trial takes about the task's horizon plus setup on a cell.
    let per_trial_ms = sub.task.parse::<Task>().map(|t| (t.horizon_s() * 1000.0) as i64 + 3000).unwrap_or(20_000);
    // The trials ahead (and any running, about half done) shared out over the board's cells.
    let estimated_start = now + (position * per_trial_ms + queue.running * per_trial_ms / 2) / cells;
    Some(Wait { position, estimated_start })
}
