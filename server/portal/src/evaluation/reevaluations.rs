//! Re-evaluation on new physics (`docs/leaderboard.md`, Boards and physics): when a simulated
//! board's physics changes, its entries stay on the archived board of their physics; an admin
//! can run a chosen entry again as a new entry of its owner, which lands on the board of the
//! physics it runs under. A server whose simulator has new physics does so for its boards'
//! baselines by itself (`baselines::ensure_on`).

use portal_protocol::SubmissionState;
use portal_store::{AuditActor, Store, StoreError, Submission};

use crate::error::{AppError, AppResult};

/// Checks that `sub` is an entry to re-evaluate on its board's current physics.
pub async fn check(store: &dyn Store, sub: &Submission) -> AppResult<()> {
    let refuse = |state: String| StoreError::WrongState {
        what: "submission",
        state,
        allowed: "a finished entry of a simulated board's archived physics",
        action: "re-evaluated",
    };
    if sub.rerun_of.is_some() || sub.canary_robot_id.is_some() {
        return Err(refuse(if sub.rerun_of.is_some() { "an exact re-run" } else { "a canary block" }.into()).into());
    }
    if !sub.cell_class.is_sim() {
        return Err(refuse(format!("evaluated on {} cells (one board, no physics)", sub.cell_class)).into());
    }
    if sub.state != SubmissionState::Finished || sub.withdrawn_at.is_some() {
        return Err(refuse(if sub.withdrawn_at.is_some() { "withdrawn".into() } else { sub.state.to_string() }).into());
    }
    let current = store.physics_boards(&sub.task, &sub.cell_class).await?.current.map(|(p, _)| p);
    if current.is_some() && current == sub.physics {
        return Err(refuse("on the board of the current physics already".into()).into());
    }
    Ok(())
}

/// Queues a re-evaluation of entry `id` for `actor` (an admin): the new entry.
pub async fn request(store: &dyn Store, actor: AuditActor, id: i64) -> AppResult<Submission> {
    let sub = store.submission(id).await?.ok_or_else(|| AppError::not_found("submission"))?;
    check(store, &sub).await?;
    if let Some(copy) = store.reevaluation_of(id).await? {
        return Err(AppError::Conflict(format!("submission #{id} was re-evaluated already, as #{}", copy.id)));
    }
    Ok(store.reevaluate(id, actor, portal_store::now_millis()).await?)
}
