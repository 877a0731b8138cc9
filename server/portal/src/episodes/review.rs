//! Review before release (docs/datasets.md, "Review"): every catalogued episode is accepted,
//! rejected or left for review. Ingest decides from QA and the quality metrics; an admin, or a
//! reviewer an admin gave an operator, changes the decision on the review page. Only accepted
//! episodes enter a release.
//!
//! Machine-collected episodes (expert demonstrations, policy rollouts, replays) are judged by
//! QA alone: their metrics describe a program, not an operator's care. Human-collected takes
//! are also held for review when a metric is far from what a careful take looks like.

use portal_protocol::{EpisodeQuality, EpisodeSource, QaStatus, ReviewState};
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
    source.is_take()
}

/// One quality metric against the bound that holds a take for review.
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub label: &'static str,
    /// The measured value as people read it (a dash when not measured).
    pub value: String,
    pub bound: String,
    /// Beyond its bound.
    pub out: bool,
    /// Why the take is held, when `out`.
    pub reason: String,
}

/// Every metric of `q` that has a bound, in the order the review page lists them.
pub fn checks(q: &EpisodeQuality) -> Vec<Check> {
    let fixed = |x: Option<f64>, unit: &str, digits: usize| x.map(|v| format!("{v:.digits$}{unit}")).unwrap_or_else(portal_web::missing);
    let share = |x: Option<f64>| x.map(|v| format!("{:.1} %", v * 100.0)).unwrap_or_else(portal_web::missing);
    let pct = |x: f64| format!("{:.0}%", x * 100.0);
    let check = |label, value, bound, out: Option<f64>, reason: &dyn Fn(f64) -> String| Check {
        label,
        value,
        bound,
        out: out.is_some(),
        reason: out.map(reason).unwrap_or_default(),
    };
    let ratio = 1.0 / MAX_DURATION_RATIO..=MAX_DURATION_RATIO;
    vec![
        check(
            "Length against the task's median take",
            fixed(q.duration_ratio, "×", 2),
            format!("{:.2}× or {:.0}×", 1.0 / MAX_DURATION_RATIO, MAX_DURATION_RATIO),
            q.duration_ratio.filter(|r| !ratio.contains(r)),
            &|r| format!("{r:.2}× the median length of this task's takes"),
        ),
        check(
            "Jerk (RMS)",
            fixed(q.jerk_rms, " rad/s³", 0),
            format!("{MAX_JERK_RMS:.0} rad/s³"),
            q.jerk_rms.filter(|j| *j > MAX_JERK_RMS),
            &|j| format!("jerky motion ({j:.0} rad/s³ RMS, above {MAX_JERK_RMS:.0})"),
        ),
        check("Idle steps", share(q.idle_share), share(Some(MAX_IDLE_SHARE)), q.idle_share.filter(|i| *i > MAX_IDLE_SHARE), &|i| {
            format!("still for {} of the take", pct(i))
        }),
        check(
            "Camera frames the console dropped",
            share(q.dropped_frame_share),
            share(Some(MAX_DROPPED_FRAME_SHARE)),
            q.dropped_frame_share.filter(|d| *d > MAX_DROPPED_FRAME_SHARE),
            &|d| format!("the console dropped {} of the camera frames", pct(d)),
        ),
        check(
            "Late control steps (over twice the period)",
            share(q.latency_spike_share),
            share(Some(MAX_LATENCY_SPIKE_SHARE)),
            q.latency_spike_share.filter(|l| *l > MAX_LATENCY_SPIKE_SHARE),
            &|l| format!("{} of the control steps came late", pct(l)),
        ),
        check(
            "Operator link round trip, p99",
            fixed(q.rtt_p99_ms, " ms", 0),
            format!("{MAX_RTT_P99_MS:.0} ms"),
            q.rtt_p99_ms.filter(|r| *r > MAX_RTT_P99_MS),
            &|r| format!("the operator's link took {r:.0} ms at p99"),
        ),
        check(
            "Steps the operator drove (assisted takes)",
            share(q.intervention_share),
            share(Some(MAX_INTERVENTION_SHARE)),
            q.intervention_share.filter(|s| *s > MAX_INTERVENTION_SHARE),
            &|s| format!("the operator drove {} of the take", pct(s)),
        ),
    ]
}

/// The metrics of `q` outside their bounds, each as a sentence.
pub fn flags(q: &EpisodeQuality) -> Vec<String> {
    checks(q).into_iter().filter(|c| c.out).map(|c| c.reason).collect()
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
        takes_only: true,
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
        quality.duration_ratio = Some(super::qa::round3(new.duration_ms as f64 / median));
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
    if note.chars().count() > MAX_NOTE_CHARS {
        return Err(AppError::Invalid(format!("a review note has at most {MAX_NOTE_CHARS} characters")));
    }
    let note = portal_protocol::text::printable(note.trim(), MAX_NOTE_CHARS);
    let e = store.episode(id).await?.ok_or_else(|| AppError::not_found("episode"))?;
    if !may_review(store, by, &e).await? {
        // One's own take is seen, not judged; anything else one may not review is not there.
        return Err(if crate::visibility::may_view_episode(store, Some(by), &e).await? {
            AppError::Forbidden("you review other operators' takes as their reviewer; an admin decides on this one".into())
        } else {
            AppError::not_found("episode")
        });
    }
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

/// Whose episodes a reviewer decides on: every one for admins; for anyone else the takes of
/// the operators an admin made them a reviewer of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    All,
    TakesOf { reviewer: i64 },
}

impl Scope {
    pub fn of(user: &User) -> Scope {
        if user.role == portal_protocol::Role::Admin { Scope::All } else { Scope::TakesOf { reviewer: user.id } }
    }
}

/// Whether `user` may decide episode `e`'s review state: admins any; an operator's reviewer
/// that operator's takes (never their own).
pub async fn may_review(store: &dyn Store, user: &User, e: &Episode) -> AppResult<bool> {
    Ok(match Scope::of(user) {
        Scope::All => true,
        Scope::TakesOf { reviewer } => crate::visibility::reviews_take(store, reviewer, e).await?,
    })
}

/// Makes `reviewer` a reviewer of `operator`'s takes, or no longer (`assigned`), as admin `by`
/// (audited). An operator does not review their own takes, and only operators and admins
/// review. `true` when something changed.
pub async fn set_reviewer(store: &dyn Store, by: &User, operator: i64, reviewer: i64, assigned: bool) -> AppResult<bool> {
    use portal_protocol::Role;
    if operator == reviewer {
        return Err(AppError::ReviewRefused("an operator's takes are reviewed by someone else, not by the operator".into()));
    }
    let (who, judge) = (store.user(operator).await?, store.user(reviewer).await?);
    let (Some(who), Some(judge)) = (who, judge) else { return Err(AppError::not_found("user")) };
    if assigned && who.role < Role::Operator {
        return Err(AppError::ReviewRefused(format!("{} is a {}, who records no takes to review", who.email, who.role)));
    }
    if assigned && judge.role < Role::Operator {
        return Err(AppError::ReviewRefused(format!("{} is a {}; reviewers are operators or admins", judge.email, judge.role)));
    }
    Ok(store.set_take_reviewer(portal_store::AuditActor::user(by.id), operator, reviewer, assigned, portal_store::now_millis()).await?)
}

/// Episodes shown in a queue at most.
pub const QUEUE_LENGTH: i64 = 100;

/// The review queue of `state` (newest first), optionally of one task, of what `scope` decides.
pub async fn queue(store: &dyn Store, scope: Scope, state: ReviewState, task: Option<&str>) -> AppResult<Vec<Episode>> {
    let reviewer_id = match scope {
        Scope::All => None,
        Scope::TakesOf { reviewer } => Some(reviewer),
    };
    let filter =
        EpisodeFilter { review: Some(state), task: task.map(str::to_owned), reviewer_id, limit: QUEUE_LENGTH, ..Default::default() };
    Ok(store.episodes(filter).await?)
}

/// What the review page shows: one state's queue, newest first, and the episode under review.
pub struct Reviewing {
    pub queue: Vec<Episode>,
    pub current: Option<UnderReview>,
}

/// The episode under review, with what its page shows beside it.
pub struct UnderReview {
    pub episode: Episode,
    /// Its neighbours in the queue (after a decision, the queue's first is next).
    pub prev: Option<String>,
    pub next: Option<String>,
    pub robot: String,
    pub operator: String,
    /// Who decided last by hand (`None`: as ingest decided).
    pub reviewer: Option<String>,
    pub trace: Result<Option<super::trace::Trace>, String>,
}

/// The queue of `state` (of `task`, when given) and episode `id` in it, or its first.
pub async fn open(
    store: &dyn Store,
    blobs: &portal_store::BlobStore,
    reviewer: &User,
    state: ReviewState,
    task: Option<&str>,
    id: Option<&str>,
) -> AppResult<Reviewing> {
    let queue = queue(store, Scope::of(reviewer), state, task).await?;
    let episode = match id {
        Some(id) => match store.episode(id).await? {
            Some(e) if may_review(store, reviewer, &e).await? => Some(e),
            _ => return Err(AppError::not_found("episode")),
        },
        None => queue.first().cloned(),
    };
    let Some(episode) = episode else { return Ok(Reviewing { queue, current: None }) };
    let (prev, next) = neighbours(&queue, &episode.id);
    let (prev, next) = (prev.map(str::to_owned), next.map(str::to_owned));
    let email = async |id: Option<i64>| -> AppResult<Option<String>> {
        Ok(match id {
            Some(id) => store.user(id).await?.map(|u| u.email),
            None => None,
        })
    };
    let robot = store.robot(episode.robot_id).await?.map(|r| r.name).unwrap_or_default();
    let operator = email(episode.operator_id).await?.unwrap_or_default();
    let reviewer = email(episode.reviewed_by).await?;
    let trace = super::trace::load(blobs, &episode).await;
    Ok(Reviewing { queue, current: Some(UnderReview { episode, prev, next, robot, operator, reviewer, trace }) })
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
