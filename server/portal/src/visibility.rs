//! Who may see what: every visibility rule of the portal, in one place, each a function of
//! the viewer and the thing (and the store where the answer needs it). Handlers and domain
//! modules ask here; none decides it itself. Unseen things are "not found", so ids never
//! reveal what exists.

use portal_protocol::{EntryVisibility, Role, SubmissionState};
use portal_store::{Episode, EpisodeVisibility, Store, Submission, Trial, User};

use crate::error::{AppError, AppResult};

/// Shown instead of the built-in baselines' owner account.
pub const BASELINE_SUBMITTER: &str = "Portal baseline";

/// The name a submission is shown under on public pages: the baselines' owner name, nobody
/// for an anonymous entry, else the submitter's display name (`display_name`, looked up by the
/// caller only for entries that show one).
pub fn shown_submitter(s: &Submission, display_name: Option<String>) -> Option<String> {
    if s.baseline.is_some() {
        Some(BASELINE_SUBMITTER.to_owned())
    } else if s.anonymous {
        None
    } else {
        Some(display_name.unwrap_or_else(|| format!("user {}", s.user_id)))
    }
}

/// Whether a submission's page, trials and videos are everyone's: baselines always; uploads
/// once finished, if public and not withdrawn.
pub fn shown_publicly(baseline: bool, visibility: EntryVisibility, withdrawn_at: Option<i64>, finished: bool) -> bool {
    baseline || (finished && visibility == EntryVisibility::Public && withdrawn_at.is_none())
}

/// Who sees a submission's page, trial results and videos: its submitter and admins; everyone
/// for `public` ones ([`shown_publicly`]).
pub fn may_view(viewer: Option<&User>, owner_id: i64, public: bool) -> bool {
    public || viewer.is_some_and(|u| u.id == owner_id || u.role == Role::Admin)
}

/// Who may see a submission: its submitter and admins; everyone for baselines and for
/// finished public entries on the board (not private or withdrawn ones). A canary block (a
/// cell's health check, run with the scripted expert) is admins' only.
pub fn may_view_submission(viewer: Option<&User>, sub: &Submission) -> bool {
    let finished = sub.state == SubmissionState::Finished;
    let public = sub.canary_robot_id.is_none() && shown_publicly(sub.baseline.is_some(), sub.visibility, sub.withdrawn_at, finished);
    may_view(viewer, sub.user_id, public)
}

/// Whether a trial shows a held-out condition being done right: the scripted expert's trials
/// at a test location or with a held-out object or material. Their rewards are results like
/// any other, but a video of the expert there would be a demonstration of what must stay held
/// out (TOTO §3.4), so only admins see it. Policies' own videos are results and stay public.
pub fn demonstrates_held_out(sub: &Submission, trial: &Trial) -> bool {
    sub.baseline.as_deref() == Some(portal_protocol::worker::Controller::Expert.as_str())
        && trial
            .task
            .parse()
            .is_ok_and(|task| portal_sim::split::of(task).held_out_reason(&trial.target, &trial.material, &trial.location).is_some())
}

/// Who sees a trial's video: whoever sees its submission, except that a video that
/// [`demonstrates_held_out`] is for admins only.
pub fn may_view_trial_video(viewer: Option<&User>, sub: &Submission, trial: &Trial) -> bool {
    may_view_submission(viewer, sub) && (!demonstrates_held_out(sub, trial) || viewer.is_some_and(|u| u.role == Role::Admin))
}

/// The submission `id` if `viewer` may see it.
pub async fn submission(store: &dyn Store, viewer: Option<&User>, id: i64) -> AppResult<Submission> {
    match store.submission(id).await? {
        Some(s) if may_view_submission(viewer, &s) => Ok(s),
        _ => Err(AppError::not_found("submission")),
    }
}

/// The submission `id` if `user` may act on it (cancel, download, withdraw): the owner's, or
/// any for admins.
pub async fn own_submission(store: &dyn Store, user: &User, id: i64) -> AppResult<Submission> {
    match store.submission(id).await? {
        Some(s) if s.user_id == user.id || user.role == Role::Admin => Ok(s),
        _ => Err(AppError::not_found("submission")),
    }
}

/// Which episodes a viewer's catalogue queries see (SPEC §6): admins every episode; anyone
/// else the episodes of published releases, and an operator also the takes they drove.
/// Evaluation rollouts and unreleased demonstrations therefore stay with admins until a
/// release carries them. `None` is a visitor who is not signed in.
pub fn episodes_seen_by(viewer: Option<&User>) -> EpisodeVisibility {
    match viewer {
        Some(u) if u.role == Role::Admin => EpisodeVisibility::All,
        viewer => EpisodeVisibility::Released { operator: viewer.map(|u| u.id) },
    }
}

/// Whether `viewer` may see episode `e` (its page, recording and video): what
/// [`episodes_seen_by`] lists, and the takes of the operators `viewer` reviews.
pub async fn may_view_episode(store: &dyn Store, viewer: Option<&User>, e: &Episode) -> AppResult<bool> {
    Ok(match episodes_seen_by(viewer) {
        EpisodeVisibility::All => true,
        EpisodeVisibility::Released { operator } if operator.is_some() && e.operator_id == operator => true,
        EpisodeVisibility::Released { operator: Some(viewer) } if reviews_take(store, viewer, e).await? => true,
        EpisodeVisibility::Released { .. } => store.episode_released(&e.id).await?,
    })
}

/// Whether `reviewer` is a reviewer an admin gave the operator of take `e` (never of their own).
pub async fn reviews_take(store: &dyn Store, reviewer: i64, e: &Episode) -> AppResult<bool> {
    Ok(match e.operator_id.filter(|o| *o != reviewer && e.source.is_take()) {
        Some(operator) => store.is_take_reviewer(operator, reviewer).await?,
        None => false,
    })
}

/// The episode `id` if `viewer` may see it.
pub async fn episode(store: &dyn Store, viewer: Option<&User>, id: &str) -> AppResult<Episode> {
    let not_found = || AppError::not_found("episode");
    let e = store.episode(id).await?.ok_or_else(not_found)?;
    if may_view_episode(store, viewer, &e).await? { Ok(e) } else { Err(not_found()) }
}
