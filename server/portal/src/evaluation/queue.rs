//! What a submitter is told about the wait: the queue position and start estimate, predicted
//! with the same order the scheduler leases by (`portal_store::queue`).

use portal_protocol::Task;
use portal_store::{Robot, Store, StoreResult, Submission};

use super::scheduler::USAGE_WINDOW_MS;

/// The prediction for one submission.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wait {
    /// Trials of other submissions leased before this one's next trial.
    pub position: i64,
    /// When that trial is expected to start, Unix milliseconds.
    pub estimated_start: i64,
}

/// `None` unless the submission has a queued trial.
pub async fn wait(store: &dyn Store, sub: &Submission, robots: &[Robot], now: i64, stale_after_ms: i64) -> StoreResult<Option<Wait>> {
    if !sub.is_active() {
        return Ok(None);
    }
    let snapshot = store.queue(&sub.task, &sub.cell_class, now, USAGE_WINDOW_MS).await?;
    let Some(position) = snapshot.position(sub.id) else { return Ok(None) };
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
    let estimated_start = now + (position * per_trial_ms + snapshot.running * per_trial_ms / 2) / cells;
    Ok(Some(Wait { position, estimated_start }))
}
