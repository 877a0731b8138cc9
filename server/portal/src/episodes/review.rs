//! Review before release (docs/datasets.md, "Review"): every catalogued episode is accepted,
//! rejected or left for review. Ingest decides from QA and the quality metrics; an admin
//! changes the decision on the review page. Only accepted episodes enter a release.
//!
//! Machine-collected episodes (expert demonstrations, policy rollouts, replays) are judged by
//! QA alone: their metrics describe a program, not an operator's care. Human-collected takes
//! are also held for review when a metric is far from what a careful take looks like.

use portal_protocol::{EpisodeQuality, EpisodeSource, QaStatus, ReviewState, Role};
use portal_store::{Episode, EpisodeFilter, NewEpisode, Store, User};

use crate::error::{AppError, AppResult};

/// Longer or shorter than this many times the median take of its task.
pub const MAX_DURATION_RATIO: f64 = 3.0;
/// Takes of a task needed before lengths are compared, and the most compared with.
pub const DURATION_PEERS: usize = 5;
const DURATION_PEERS_MAX: i64 = 200;
/// Jerk of the joint positions above which the motion shakes rather than drives (rad/s³ RMS
/// at the nominal period). A keyboard take in the simulator measured 510 (each key press is a
/// step in velocity); a joint shaking by 0.02 rad every step measures 2160.
pub const MAX_JERK_RMS: f64 = 1500.0;
/// Share of control steps without motion.
pub const MAX_IDLE_SHARE: f64 = 0.6;
/// Share of camera frames the console link dropped: the operator drove half-blind.
pub const MAX_DROPPED_FRAME_SHARE: f64 = 0.2;
/// Share of control steps that came late (more than twice the period).
pub const MAX_LATENCY_SPIKE_SHARE: f64 = 0.05;
/// The operator link's 99th-percentile round trip.
pub const MAX_RTT_P99_MS: f64 = 300.0;
/// Share of a policy-assisted take the operator drove: above it, a teleoperated take.
pub const MAX_INTERVENTION_SHARE: f64 = 0.5;
/// The longest reason a reviewer may give.
pub const MAX_NOTE_CHARS: usize = 500;

/// Whether people collected the episode (their takes are reviewed on their metrics).
pub fn human_collected(source: EpisodeSource) -> bool {
    source == EpisodeSource::Teleop
}

/// The metrics of `q` outside the bounds above, each as a sentence.
pub fn flags(q: &EpisodeQuality) -> Vec<String> {
    let mut out = Vec::new();
    let pct = |x: f64| format!("{:.0}%", x * 100.0);
    if let Some(r) = q.duration_ratio
        && !(1.0 / MAX_DURATION_RATIO..=MAX_DURATION_RATIO).contains(&r)
    {
        out.push(format!("{r:.2}× the median length of this task's takes"));
    }
    if let Some(j) = q.jerk_rms.filter(|j| *j > MAX_JERK_RMS) {
        out.push(format!("jerky motion ({j:.0} rad/s³ RMS, above {MAX_JERK_RMS:.0})"));
    }
    if let Some(i) = q.idle_share.filter(|i| *i > MAX_IDLE_SHARE) {
        out.push(format!("still for {} of the take", pct(i)));
    }
    if let Some(d) = q.dropped_frame_share.filter(|d| *d > MAX_DROPPED_FRAME_SHARE) {
        out.push(format!("the console dropped {} of the camera frames", pct(d)));
    }
    if let Some(l) = q.latency_spike_share.filter(|l| *l > MAX_LATENCY_SPIKE_SHARE) {
        out.push(format!("{} of the control steps came late", pct(l)));
    }
    if let Some(r) = q.rtt_p99_ms.filter(|r| *r > MAX_RTT_P99_MS) {
        out.push(format!("the operator's link took {r:.0} ms at p99"));
    }
    if let Some(s) = q.intervention_share.filter(|s| *s > MAX_INTERVENTION_SHARE) {
        out.push(format!("the operator drove {} of the take", pct(s)));
    }
    out
}

/// The review state ingest gives an episode, and its reason.
pub fn automatic(source: EpisodeSource, qa: QaStatus, q: &EpisodeQuality) -> (ReviewState, String) {
    if qa == QaStatus::Failed {
        return (ReviewState::Rejected, "failed QA".into());
    }
    let flags = if human_collected(source) { flags(q) } else { Vec::new() };
    if flags.is_empty() { (ReviewState::Accepted, String::new()) } else { (ReviewState::NeedsReview, flags.join("; ")) }
}

/// The median length of the task's latest accepted human takes, when there are enough.
async fn median_duration_ms(store: &dyn Store, task: &str) -> AppResult<Option<f64>> {
    let filter = EpisodeFilter {
        task: Some(task.to_owned()),
        source: Some(EpisodeSource::Teleop),
        review: Some(ReviewState::Accepted),
        limit: DURATION_PEERS_MAX,
        ..Default::default()
    };
    let mut d: Vec<i64> = store.episodes(filter).await?.iter().map(|e| e.duration_ms).filter(|d| *d > 0).collect();
    if d.len() < DURATION_PEERS {
        return Ok(None);
    }
    d.sort_unstable();
    let m = d.len() / 2;
    Ok(Some(if d.len() % 2 == 1 { d[m] as f64 } else { (d[m - 1] + d[m]) as f64 / 2.0 }))
}

/// Completes `new`'s quality metrics with what needs the catalogue and gives it its review
/// state.
pub async fn on_ingest(store: &dyn Store, new: &mut NewEpisode, mut quality: EpisodeQuality) -> AppResult<()> {
    if human_collected(new.source)
        && new.duration_ms > 0
        && let Some(median) = median_duration_ms(store, &new.task).await?
    {
        quality.duration_ratio = Some((new.duration_ms as f64 / median * 1000.0).round() / 1000.0);
    }
    let (state, why) = automatic(new.source, new.qa_status, &quality);
    new.review = state;
    new.review_detail = why;
    new.quality = serde_json::to_string(&quality).expect("metrics serialise");
    Ok(())
}

/// An episode's stored quality metrics.
pub fn quality(e: &Episode) -> EpisodeQuality {
    serde_json::from_str(&e.quality).unwrap_or_default()
}

/// An admin's decision on episode `id`, with their reason. Accepting an episode that failed
/// QA is refused: QA's checks are what any reader of a release relies on.
pub async fn decide(store: &dyn Store, id: &str, state: ReviewState, note: &str, by: &User, now: i64) -> AppResult<Episode> {
    if by.role != Role::Admin {
        return Err(AppError::Forbidden("only admins review episodes".into()));
    }
    if note.chars().count() > MAX_NOTE_CHARS {
        return Err(AppError::Invalid(format!("a review note has at most {MAX_NOTE_CHARS} characters")));
    }
    let note = portal_protocol::text::printable(note.trim(), MAX_NOTE_CHARS);
    let e = store.episode(id).await?.ok_or_else(|| AppError::not_found("episode"))?;
    if state == ReviewState::Accepted && e.qa_status == QaStatus::Failed {
        return Err(AppError::ReviewRefused(format!(
            "episode {id} failed QA ({}); a release never takes it, so it cannot be accepted",
            portal_protocol::text::printable(&e.qa_detail, 200)
        )));
    }
    let e = store.review_episode(id, state, &note, by.id, now).await?;
    tracing::info!(episode = id, review = %state, by = by.id, "episode reviewed");
    Ok(e)
}

/// Episodes shown in a queue at most.
pub const QUEUE_LENGTH: i64 = 100;

/// The review queue of `state` (newest first), optionally of one task.
pub async fn queue(store: &dyn Store, state: ReviewState, task: Option<&str>) -> AppResult<Vec<Episode>> {
    let filter = EpisodeFilter { review: Some(state), task: task.map(str::to_owned), limit: QUEUE_LENGTH, ..Default::default() };
    Ok(store.episodes(filter).await?)
}

/// The ids before and after `current` in `queue`; when `current` has left it (just decided),
/// the queue's first is next.
pub fn neighbours<'a>(queue: &'a [Episode], current: &str) -> (Option<&'a str>, Option<&'a str>) {
    match queue.iter().position(|e| e.id == current) {
        Some(i) => (i.checked_sub(1).map(|p| queue[p].id.as_str()), queue.get(i + 1).map(|e| e.id.as_str())),
        None => (None, queue.first().map(|e| e.id.as_str())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn qa_failures_are_rejected_and_only_human_takes_are_held_on_their_metrics() {
        let careless = EpisodeQuality { idle_share: Some(0.9), jerk_rms: Some(1900.0), ..Default::default() };
        assert_eq!(automatic(EpisodeSource::Teleop, QaStatus::Failed, &careless).0, ReviewState::Rejected);
        let (state, why) = automatic(EpisodeSource::Teleop, QaStatus::Passed, &careless);
        assert_eq!(state, ReviewState::NeedsReview);
        assert_eq!(why, "jerky motion (1900 rad/s³ RMS, above 1500); still for 90% of the take");
        assert_eq!(automatic(EpisodeSource::Expert, QaStatus::Passed, &careless), (ReviewState::Accepted, String::new()));
        let careful = EpisodeQuality { idle_share: Some(0.2), jerk_rms: Some(30.0), duration_ratio: Some(1.1), ..Default::default() };
        assert_eq!(automatic(EpisodeSource::Teleop, QaStatus::Passed, &careful), (ReviewState::Accepted, String::new()));
    }

    #[test]
    fn neighbours_in_the_queue() {
        let q: Vec<Episode> = ["a", "b", "c"].iter().map(|id| portal_store::testing::episode(id, "scooping")).collect();
        assert_eq!(neighbours(&q, "a"), (None, Some("b")));
        assert_eq!(neighbours(&q, "b"), (Some("a"), Some("c")));
        assert_eq!(neighbours(&q, "c"), (Some("b"), None));
        assert_eq!(neighbours(&q, "gone"), (None, Some("a")));
        assert_eq!(neighbours(&[], "gone"), (None, None));
    }

    #[test]
    fn every_metric_has_its_bound() {
        let q = EpisodeQuality {
            duration_ratio: Some(0.2),
            jerk_rms: Some(MAX_JERK_RMS + 1.0),
            idle_share: Some(0.61),
            dropped_frame_share: Some(0.5),
            latency_spike_share: Some(0.06),
            rtt_p99_ms: Some(450.0),
            intervention_share: Some(0.9),
            ..Default::default()
        };
        assert_eq!(flags(&q).len(), 7, "{:?}", flags(&q));
        let at_bounds = EpisodeQuality {
            duration_ratio: Some(MAX_DURATION_RATIO),
            jerk_rms: Some(MAX_JERK_RMS),
            idle_share: Some(MAX_IDLE_SHARE),
            dropped_frame_share: Some(MAX_DROPPED_FRAME_SHARE),
            latency_spike_share: Some(MAX_LATENCY_SPIKE_SHARE),
            rtt_p99_ms: Some(MAX_RTT_P99_MS),
            intervention_share: Some(MAX_INTERVENTION_SHARE),
            ..Default::default()
        };
        assert!(flags(&at_bounds).is_empty(), "{:?}", flags(&at_bounds));
    }
}
