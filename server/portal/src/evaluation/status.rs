//! Who may see or act on a submission, and its status as clients see it.

use portal_protocol::api::SubmissionStatus;
use portal_store::{Store, Submission, User};

use super::queue::QueueCache;
use super::status_cache::StatusCache;
use crate::error::AppResult;

/// Takes the caller's finished public entry off the board (admins may withdraw any); the
/// submission stays, visible to its owner and admins, and is shown as withdrawn to admins.
pub async fn withdraw(store: &dyn Store, user: &User, id: i64) -> AppResult<Submission> {
    let sub = crate::visibility::own_submission(store, user, id).await?;
    if sub.baseline.is_some() {
        let state = "a built-in baseline".to_owned();
        return Err(portal_store::StoreError::WrongState { what: "submission", state, allowed: "uploaded", action: "withdrawn" }.into());
    }
    Ok(store.withdraw_submission(sub.id, portal_store::AuditActor::user(user.id), portal_store::now_millis()).await?)
}

/// What a submission's status is read from: the store, the boards' queue positions and each
/// submission's trials (kept per version of this server's results), and when a robot counts
/// as offline.
#[derive(Clone, Copy)]
pub struct StatusSources<'a> {
    pub store: &'a dyn Store,
    pub queues: &'a QueueCache,
    pub statuses: &'a StatusCache,
    pub results_version: u64,
    pub stale_after_ms: i64,
}

/// A submission's status as the API and its page show it: trials, results, queue position and
/// start estimate (from the scheduler's own order), offline metric.
/// Trial videos are listed for `viewer` only where they may watch them
/// (`visibility::may_view_trial_video`).
pub async fn status(from: StatusSources<'_>, sub: &Submission, viewer: Option<&User>) -> AppResult<SubmissionStatus> {
    let store = from.store;
    let core = from.statuses.core(store, sub, from.results_version).await?;
    let now = portal_store::now_millis();
    // Only a submission still queued or running has a wait.
    let wait = if sub.is_active() {
        let queue = from.queues.board(store, &sub.task, &sub.cell_class, from.results_version, now).await?;
        let own_running = core.trials.iter().filter(|t| t.state == portal_protocol::TrialState::Running).count() as i64;
        super::queue::wait(&queue, sub, &queue.robots, now, from.stale_after_ms, own_running)
    } else {
        None
    };
    let (queue_position, estimated_start) = (wait.as_ref().map(|w| w.position), wait.as_ref().and_then(|w| w.estimated_start));
    let queue_note = wait.and_then(|w| w.note);
    let mut status =
        submission_status(sub, core.trials.clone(), queue_position, estimated_start, core.results.clone(), core.breakdown.clone(), viewer);
    status.queue_note = queue_note;
    if viewer.is_some_and(|u| u.role == portal_protocol::Role::Admin) {
        status.reruns = store
            .reruns_of(sub.id)
            .await?
            .into_iter()
            .map(|r| portal_protocol::api::RerunSummary { id: r.id, state: r.state.to_string(), verdict: r.rerun_verdict() })
            .collect();
    }
    status.reevaluated_as = core.reevaluated_as;
    for t in &mut status.trials {
        t.provenance = core.provenance.get(&t.id).cloned();
    }
    Ok(status)
}

/// A submission and its trials as the API's `SubmissionStatus`.
fn submission_status(
    sub: &portal_store::Submission,
    trials: Vec<portal_store::Trial>,
    queue_position: Option<i64>,
    estimated_start: Option<i64>,
    results: portal_protocol::api::Results,
    breakdown: Vec<portal_protocol::api::FactorStats>,
    viewer: Option<&User>,
) -> portal_protocol::api::SubmissionStatus {
    use portal_protocol::api::{SubmissionStatus, TrialStatus};
    SubmissionStatus {
        success_threshold_g: sub.task.parse().map_or(0.0, portal_protocol::Task::success_threshold_g),
        results,
        breakdown,
        offline: match (sub.offline_mse, sub.offline_episodes, sub.offline_queries, sub.offline_set.clone()) {
            (Some(mse), Some(episodes), Some(queries), Some(offline_metric_set)) => {
                Some(portal_protocol::api::OfflineMetric { mse, offline_metric_set, episodes, queries })
            }
            _ => None,
        },
        id: sub.id,
        rerun_of: sub.rerun_of,
        reevaluation_of: sub.reevaluation_of,
        reevaluated_as: None,
        rerun_verdict: sub.rerun_verdict(),
        rerun_detail: sub.rerun_verdict().map(|_| sub.rerun_detail.clone()),
        reruns: Vec::new(),
        task: sub.task.clone(),
        cell_class: sub.cell_class.clone(),
        name: sub.name.clone(),
        method: sub.method.clone(),
        representation: sub.representation.clone(),
        anonymous: sub.anonymous,
        visibility: sub.visibility,
        withdrawn_at: sub.withdrawn_at,
        state: sub.state.to_string(),
        queue_position,
        estimated_start,
        queue_note: None,
        inference_ms: sub.inference_ms,
        policy_kind: match (&sub.baseline, super::remote::manifest_of(sub)) {
            (Some(_), _) => "builtin",
            (None, Some(_)) => "remote",
            (None, None) => "onnx",
        }
        .into(),
        paused: sub.paused(),
        paused_detail: sub.paused().map(|_| sub.paused_detail.clone()),
        created_at: sub.created_at,
        started_at: sub.started_at,
        finished_at: sub.finished_at,
        trials: trials
            .into_iter()
            .map(|t| {
                let watchable = t.video.is_some() && crate::visibility::may_view_trial_video(viewer, sub, &t);
                TrialStatus {
                    reverify: t.reverify(),
                    cause: t.cause(),
                    cause_detail: t.cause().map(|_| t.error.clone()),
                    id: t.id,
                    position: t.position,
                    state: t.state.to_string(),
                    split: t.split,
                    target: t.target,
                    material: t.material,
                    location: t.location,
                    seed: t.seed,
                    reward_g: t.reward_g,
                    success: t.success,
                    duration_ms: t.duration_ms,
                    inference_ms: t.inference_ms,
                    attempts: t.attempts,
                    video_url: watchable.then(|| format!("/api/v1/trials/{}/video", t.id)),
                    video: t.video.as_deref().filter(|_| watchable).and_then(|v| serde_json::from_str(v).ok()),
                    provenance: None,
                }
            })
            .collect(),
    }
}
