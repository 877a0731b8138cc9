//! Boards: the (task, cell class) pairs submissions are evaluated and ranked on. Each task's
//! simulated board is opened at start; an admin opens a real class's board once its cells
//! are ready, optionally with the baselines such cells can run.

use portal_protocol::{CellClass, Task};
use portal_store::{AuditActor, Board, Store};

use crate::error::{AppError, AppResult};
use crate::results::Leaderboards;
use crate::signals::Signals;

/// Opens the board of `task` on `cell_class` (which a registered robot must have, so a typo
/// opens nothing) and, when asked, submits the baselines for it. Opening an open board
/// changes nothing.
pub async fn open(
    store: &dyn Store,
    leaderboards: &Leaderboards,
    signals: &Signals,
    actor: AuditActor,
    task: &str,
    cell_class: &str,
    baselines: bool,
) -> AppResult<(Board, usize)> {
    let task: Task = task.trim().parse().map_err(|e: String| AppError::Invalid(format!("task: {e}")))?;
    let cell_class: CellClass = cell_class.trim().parse().map_err(|e| AppError::Invalid(format!("cell class: {e}")))?;
    let robots = store.robots().await?;
    if !robots.iter().any(|r| r.cell_class == cell_class && r.runs(task)) {
        return Err(AppError::Invalid(format!("no registered robot of cell class {cell_class} runs {task}; register one first")));
    }
    let board = store.open_board(task.as_str(), &cell_class, actor).await?;
    leaderboards.forget_open_boards();
    let submitted = if baselines { super::baselines::ensure_on(store, signals, task, &cell_class).await? } else { 0 };
    Ok((board, submitted))
}
