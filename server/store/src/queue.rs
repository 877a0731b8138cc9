//! The order trials are leased in (`docs/scheduling.md`), as one pure function that both the
//! lease and the queue prediction shown to submitters use, so a predicted position is the
//! position the scheduler will actually give the trial (as long as nothing new arrives).
//!
//! Within a submission trials run in grid order, so only each active submission's first
//! queued trial (its *head*) competes: admin priority first, then the user who used the cells
//! least (trials started in the usage window), then the older submission.

use std::collections::HashMap;

/// A queued trial of an active submission, with what the order needs.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct QueuedTrial {
    pub trial_id: i64,
    pub submission_id: i64,
    pub position: i64,
    pub user_id: i64,
    pub priority: i64,
    pub created_at: i64,
    /// Only this robot may be leased it (a canary block's trial).
    pub target_robot: Option<i64>,
    /// Its submission runs at most this many trials at once.
    pub max_sessions: Option<i64>,
}

impl QueuedTrial {
    /// Whether `robot_id` may be leased it.
    pub fn for_robot(&self, robot_id: i64) -> bool {
        self.target_robot.is_none_or(|r| r == robot_id)
    }
}

/// What a board's queue looks like now.
#[derive(Debug, Clone, Default)]
pub struct QueueSnapshot {
    /// Every queued trial of the board's active submissions.
    pub queued: Vec<QueuedTrial>,
    pub usage: Usage,
    /// Trials of the board running now.
    pub running: i64,
    /// How long the board's recently ended trials took on their cells (lease to result, ms),
    /// newest first: what a wait is estimated from.
    pub recent_trial_ms: Vec<i64>,
}

/// How many recent trials a board's time per trial is the median of.
pub const RECENT_TRIALS: i64 = 50;

impl QueueSnapshot {
    /// The median time a trial of this board has recently taken on a cell; `None` before any
    /// ended.
    pub fn median_trial_ms(&self) -> Option<i64> {
        let mut times = self.recent_trial_ms.clone();
        times.sort_unstable();
        (!times.is_empty()).then(|| times[times.len() / 2])
    }

    /// How many trials of other submissions will be leased before `submission_id`'s next
    /// one; `None` when it has none queued.
    pub fn position(&self, submission_id: i64) -> Option<i64> {
        self.positions().get(&submission_id).copied()
    }

    /// [`Self::position`] of every submission with a queued trial, from one pass of the lease
    /// order: its first trial's place in it.
    pub fn positions(&self) -> HashMap<i64, i64> {
        let submission: HashMap<i64, i64> = self.queued.iter().map(|t| (t.trial_id, t.submission_id)).collect();
        let mut positions = HashMap::new();
        for (place, trial) in lease_order(&self.queued, &self.usage).iter().enumerate() {
            positions.entry(submission[trial]).or_insert(place as i64);
        }
        positions
    }
}

/// When a lease is taken and for how long, and the fair-share window it is ordered by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LeaseTerms {
    pub now: i64,
    /// The lease expires this long after `now` unless heartbeats renew it.
    pub lease_ms: i64,
    /// Usage counts the trials each user started this far back.
    pub usage_window_ms: i64,
}

/// An idle robot asking for its next trial ([`crate::EvaluationStore::lease_trials`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LeaseRequest {
    pub robot_id: i64,
    pub cell_class: portal_protocol::CellClass,
    pub tasks: Vec<portal_protocol::Task>,
    /// The lease the trial is leased under; the robot names it in its result.
    pub lease_id: String,
}

/// Trials each user started in the usage window.
pub type Usage = HashMap<i64, i64>;

fn key(t: &QueuedTrial, usage: &Usage) -> (i64, i64, i64, i64, i64) {
    (-t.priority, usage.get(&t.user_id).copied().unwrap_or(0), t.created_at, t.submission_id, t.position)
}

/// The head that is leased next among `heads` (one queued trial per submission, or more:
/// only the lowest position of each submission can win).
pub fn next<'a>(heads: &'a [QueuedTrial], usage: &Usage) -> Option<&'a QueuedTrial> {
    heads.iter().min_by_key(|t| key(t, usage))
}

/// The order in which `queued` (every queued trial of one board's active submissions) would
/// be leased from now on if nothing else arrived: repeated [`next`], each lease counting as
/// one more trial of its user's usage.
///
/// Computed in O(n log n): only a user's best head can be the next lease (their heads share
/// the user's usage, the key's second part), so one candidate per user is kept in an ordered
/// set, and a lease re-keys only its own user.
pub fn lease_order(queued: &[QueuedTrial], usage: &Usage) -> Vec<i64> {
    use std::collections::BTreeSet;
    // A head within its user: priority (highest first), age, submission, position.
    type Head = (i64, i64, i64, i64);
    let head = |t: &QueuedTrial| (-t.priority, t.created_at, t.submission_id, t.position);
    let mut usage = usage.clone();
    let mut by_sub: HashMap<i64, Vec<&QueuedTrial>> = HashMap::new();
    for t in queued {
        by_sub.entry(t.submission_id).or_default().push(t);
    }
    let mut heads: HashMap<i64, BTreeSet<Head>> = HashMap::new();
    for trials in by_sub.values_mut() {
        // Popped from the back: the lowest position last.
        trials.sort_by_key(|t| std::cmp::Reverse(t.position));
        let first = trials.last().expect("grouped from at least one");
        heads.entry(first.user_id).or_default().insert(head(first));
    }
    // Each user's best head under the full key, with the user's usage in second place.
    let candidate = |user: i64, h: &Head, usage: &Usage| (h.0, usage.get(&user).copied().unwrap_or(0), h.1, h.2, h.3, user);
    let mut candidates: BTreeSet<(i64, i64, i64, i64, i64, i64)> =
        heads.iter().map(|(user, hs)| candidate(*user, hs.first().expect("non-empty"), &usage)).collect();
    let mut order = Vec::with_capacity(queued.len());
    while let Some((np, _, created, sub, pos, user)) = candidates.pop_first() {
        let trials = by_sub.get_mut(&sub).expect("a head's submission");
        let t = trials.pop().expect("a head is queued");
        order.push(t.trial_id);
        let mine = heads.get_mut(&user).expect("the user's heads");
        mine.remove(&(np, created, sub, pos));
        if let Some(after) = trials.last() {
            mine.insert(head(after));
        }
        *usage.entry(user).or_default() += 1;
        if let Some(best) = mine.first() {
            candidates.insert(candidate(user, best, &usage));
        }
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(trial_id: i64, submission_id: i64, position: i64, user_id: i64, created_at: i64) -> QueuedTrial {
        QueuedTrial { trial_id, submission_id, position, user_id, priority: 0, created_at, target_robot: None, max_sessions: None }
    }

    #[test]
    fn fair_share_alternates_and_priority_wins() {
        // User 1 submitted first with three trials; user 2 later with two; user 1 has used
        // the cells for one trial already today.
        let q = [t(10, 1, 0, 1, 100), t(11, 1, 1, 1, 100), t(12, 1, 2, 1, 100), t(20, 2, 0, 2, 200), t(21, 2, 1, 2, 200)];
        let usage = Usage::from([(1, 1)]);
        assert_eq!(lease_order(&q, &usage), [20, 10, 21, 11, 12]);
        assert_eq!(lease_order(&q, &Usage::new()), [10, 20, 11, 21, 12]);
        let mut urgent = q.to_vec();
        for x in urgent.iter_mut().filter(|x| x.submission_id == 1) {
            x.priority = 5;
        }
        assert_eq!(lease_order(&urgent, &usage), [10, 11, 12, 20, 21]);
        assert_eq!(next(&q, &usage).map(|t| t.trial_id), Some(20));
        assert!(lease_order(&[], &usage).is_empty());
    }

    /// The definition: repeated [`next`] over the heads, each lease counting as usage.
    fn lease_order_by_definition(queued: &[QueuedTrial], usage: &Usage) -> Vec<i64> {
        let mut usage = usage.clone();
        let mut left = queued.to_vec();
        let mut order = Vec::new();
        loop {
            let heads: Vec<QueuedTrial> = left
                .iter()
                .filter(|t| !left.iter().any(|o| o.submission_id == t.submission_id && o.position < t.position))
                .cloned()
                .collect();
            let Some(pick) = next(&heads, &usage).cloned() else { break };
            order.push(pick.trial_id);
            *usage.entry(pick.user_id).or_default() += 1;
            left.retain(|t| t.trial_id != pick.trial_id);
        }
        order
    }

    #[test]
    fn the_fast_order_is_the_definition() {
        // A small deterministic generator: users, priorities and ages collide on purpose.
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut rand = |n: i64| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % n as u64) as i64
        };
        for _ in 0..200 {
            let mut q = Vec::new();
            let mut id = 0;
            for sub in 0..rand(8) + 1 {
                let (user, priority, created) = (rand(3), rand(2) * 5, rand(4));
                for position in 0..rand(5) + 1 {
                    id += 1;
                    q.push(QueuedTrial {
                        trial_id: id,
                        submission_id: sub,
                        position,
                        user_id: user,
                        priority,
                        created_at: created,
                        target_robot: None,
                        max_sessions: None,
                    });
                }
            }
            let usage = Usage::from([(0, rand(3)), (1, rand(3))]);
            assert_eq!(lease_order(&q, &usage), lease_order_by_definition(&q, &usage), "{q:?} {usage:?}");
        }
    }
}
