//! Who may see or act on a submission, and its status as clients see it.

use portal_protocol::Role;
use portal_protocol::api::SubmissionStatus;
use portal_store::{Store, Submission, User};

use crate::error::{AppError, AppResult};

/// Who may see a submission: its submitter and admins; everyone for baselines and for
/// finished public entries on the board (not private or withdrawn ones).
pub fn may_view(user: Option<&User>, sub: &Submission) -> bool {
    let finished = sub.state == portal_protocol::SubmissionState::Finished;
    let public = crate::results::shown_publicly(sub.baseline.is_some(), sub.visibility, sub.withdrawn_at, finished);
    crate::results::may_view(user, sub.user_id, public)
}

/// Loads a submission its caller may see. Others get 404, so ids do not reveal what exists.
pub async fn visible(store: &dyn Store, user: Option<&User>, id: i64) -> AppResult<Submission> {
    match store.submission(id).await? {
        Some(s) if may_view(user, &s) => Ok(s),
        _ => Err(AppError::not_found("submission")),
    }
}

/// Loads a submission its caller may act on (cancel, download): the owner's, or any for admins.
pub async fn owned(store: &dyn Store, user: &User, id: i64) -> AppResult<Submission> {
    match store.submission(id).await? {
        Some(s) if s.user_id == user.id || user.role == Role::Admin => Ok(s),
        _ => Err(AppError::not_found("submission")),
    }
}

/// Takes the caller's finished public entry off the board (admins may withdraw any); the
/// submission stays, visible to its owner and admins, and is shown as withdrawn to admins.
pub async fn withdraw(store: &dyn Store, user: &User, id: i64) -> AppResult<Submission> {
    let sub = owned(store, user, id).await?;
    if sub.baseline.is_some() {
        let state = "a built-in baseline".to_owned();
        return Err(portal_store::StoreError::WrongState { what: "submission", state, allowed: "uploaded", action: "withdrawn" }.into());
    }
    Ok(store.withdraw_submission(sub.id, portal_store::AuditActor::user(user.id), portal_store::now_millis()).await?)
}

/// A submission's status as the API and its page show it: trials, results, queue position and
/// start estimate (from the scheduler's own order), offline metric.
pub async fn status(app: &crate::app::AppState, sub: &Submission) -> AppResult<SubmissionStatus> {
    let store = app.store.as_ref();
    let trials = store.trials(sub.id).await?;
    let now = portal_store::now_millis();
    // Only a submission still queued or running has a wait, and only the wait needs the robots.
    let wait = if sub.is_active() {
        let robots = store.robots().await?;
        let version = *app.results_changed.borrow();
        let queue = app.queues.board(store, &sub.task, &sub.cell_class, version, now).await?;
        super::queue::wait(&queue, sub, &robots, now, app.robot_stale_after_ms())
    } else {
        None
    };
    let (queue_position, estimated_start) = (wait.map(|w| w.position), wait.map(|w| w.estimated_start));
    let counted: Vec<portal_store::TrialResult> = trials.iter().map(portal_store::Trial::result).collect();
    let results = crate::results::stats::results(&counted);
    let breakdown =
        crate::results::breakdown::by_condition(counted.iter().zip(&trials).map(|(r, t)| (r, crate::results::breakdown::trial_factors(t))));
    Ok(crate::views::submission_status(sub, trials, queue_position, estimated_start, results, breakdown))
}
