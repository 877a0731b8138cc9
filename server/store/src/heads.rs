//! A board's queue heads as the lease round keeps them between rounds (`docs/scheduling.md`,
//! "The lease round"). Reading every active submission's first queued trial costs one index
//! probe per submission, 75–94 ms a round at 10,000 on PostgreSQL; kept here, a round reads them
//! again only when `queue_generation` moved (something joined the queue or moved up in it),
//! and picks by user (the users ordered once per cell's turn, O(log users) per lease after)
//! instead of comparing every head.
//!
//! What it keeps may be stale in one way only: a trial that left the queue (leased by another
//! server, cancelled, its submission paused or finished). The claim checks that, and a head
//! that fails its claim is replaced by the submission's next queued trial.

use std::collections::{BTreeSet, HashMap, HashSet, VecDeque};

use crate::StoreResult;
use crate::db::{Exec, sql};
use crate::queue::{QueuedTrial, Usage};

/// A board: its cell class and its task list as `,a,b,` (`columns::active_on_board`).
pub(crate) type Board = (String, String);

/// A head's place within its user: admin priority first, then the older submission. A user's
/// heads share the user's usage, so only the first of them can be the next lease.
type WithinUser = (i64, i64, i64);

fn within_user(t: &QueuedTrial) -> WithinUser {
    (-t.priority, t.created_at, t.submission_id)
}

/// The order of [`crate::queue::next`]: a user's place is their first head's, with their
/// usage second.
type Candidate = (i64, i64, i64, i64, i64);

fn candidate(head: WithinUser, usage: i64, user: i64) -> Candidate {
    (head.0, usage, head.1, head.2, user)
}

/// The kept heads of one board, as of `generation`.
pub(crate) struct BoardHeads {
    pub generation: i64,
    subs: HashMap<i64, Upcoming>,
    by_user: HashMap<i64, BTreeSet<WithinUser>>,
}

/// What one lease round picks from: the kept heads under this round's usage.
pub(crate) struct Round<'a> {
    heads: &'a mut BoardHeads,
    usage: &'a mut Usage,
    candidates: BTreeSet<Candidate>,
    /// Submissions passed over this round ([`Round::pass_over`]).
    passed_over: HashSet<i64>,
}

impl BoardHeads {
    /// Reads the board's heads: one probe of the `(submission, position)` index per active
    /// submission for its first queued trial.
    pub async fn load(tx: &mut impl Exec, board: &Board, generation: i64) -> StoreResult<Self> {
        let heads: Vec<QueuedTrial> = sql(concat!(
            "SELECT ",
            crate::columns::queued_columns!(),
            " FROM submissions s JOIN trials t ON t.id = \
               (SELECT h.id FROM trials h WHERE h.submission_id = s.id AND h.state = 'queued' ORDER BY h.position LIMIT 1) \
             WHERE ",
            crate::columns::active_on_board!()
        ))
        .bind(&board.0)
        .bind(&board.1)
        .fetch_all(&mut *tx)
        .await?;
        Ok(Self::from_heads(heads, generation))
    }

    fn from_heads(heads: Vec<QueuedTrial>, generation: i64) -> Self {
        let mut out = BoardHeads { generation, subs: HashMap::new(), by_user: HashMap::new() };
        for head in heads {
            out.by_user.entry(head.user_id).or_default().insert(within_user(&head));
            out.subs.insert(head.submission_id, Upcoming::new(head));
        }
        out
    }

    /// A round under `usage` (this round's, which its leases move on).
    pub fn round<'a>(&'a mut self, usage: &'a mut Usage) -> Round<'a> {
        let candidates = self
            .by_user
            .iter()
            .filter_map(|(user, heads)| Some(candidate(*heads.first()?, usage.get(user).copied().unwrap_or(0), *user)))
            .collect();
        Round { heads: self, usage, candidates, passed_over: HashSet::new() }
    }
}

impl Round<'_> {
    /// The trial [`crate::queue::next`] would lease `robot_id` among the board's heads
    /// (those it may run, of submissions not at their session limit).
    pub fn pick(&self, robot_id: i64) -> Option<QueuedTrial> {
        let mut best: Option<(Candidate, &QueuedTrial)> = None;
        for c in &self.candidates {
            // Every head of this user and the rest comes after `c`.
            if best.as_ref().is_some_and(|(b, _)| b <= c) {
                break;
            }
            let (user, usage) = (c.4, c.1);
            for head in &self.heads.by_user[&user] {
                let t = self.heads.subs[&head.2].queued.front().expect("a kept head is queued");
                if self.passed_over.contains(&head.2) || !t.for_robot(robot_id) {
                    continue;
                }
                let key = candidate(*head, usage, user);
                if best.as_ref().is_none_or(|(b, _)| key < *b) {
                    best = Some((key, t));
                }
                break;
            }
        }
        best.map(|(_, t)| t.clone())
    }

    /// Nothing more of `submission_id` this round: it runs as many trials as it may, or its
    /// head is being claimed by another transaction.
    pub fn pass_over(&mut self, submission_id: i64) {
        self.passed_over.insert(submission_id);
    }

    /// `t` (a head) was claimed, counting for its user's usage when `leased`, or failed its
    /// claim (it left the queue): the submission's next queued trial becomes its head, read
    /// when none is kept (`wanted`, as many as robots may still ask this round).
    pub async fn taken(&mut self, tx: &mut impl Exec, t: &QueuedTrial, leased: bool, wanted: i64) -> StoreResult<()> {
        let user = t.user_id;
        let old = self.candidate_of(user);
        if leased {
            *self.usage.entry(user).or_default() += 1;
        }
        let u = self.heads.subs.get_mut(&t.submission_id).expect("a picked head is kept");
        u.pop();
        if u.queued.is_empty() && !u.complete {
            u.fetch_more(tx, wanted).await?;
        }
        if u.queued.is_empty() {
            self.heads.subs.remove(&t.submission_id);
            let heads = self.heads.by_user.get_mut(&user).expect("a kept head's user");
            heads.remove(&within_user(t));
            if heads.is_empty() {
                self.heads.by_user.remove(&user);
            }
        }
        if let Some(old) = old {
            self.candidates.remove(&old);
        }
        if let Some(new) = self.candidate_of(user) {
            self.candidates.insert(new);
        }
        Ok(())
    }

    fn candidate_of(&self, user: i64) -> Option<Candidate> {
        let first = *self.heads.by_user.get(&user)?.first()?;
        Some(candidate(first, self.usage.get(&user).copied().unwrap_or(0), user))
    }
}

/// A submission's next trials are read this many at a time, so a round of one robot rarely
/// reads any.
const READ_AHEAD: i64 = 8;

/// A submission's queued trials that the kept heads know of, in grid order.
struct Upcoming {
    queued: VecDeque<QueuedTrial>,
    /// The last trial taken off `queued`: later ones come after its position.
    last: QueuedTrial,
    /// Nothing after `queued` was queued when it was read.
    complete: bool,
}

impl Upcoming {
    fn new(head: QueuedTrial) -> Self {
        Upcoming { last: head.clone(), queued: VecDeque::from([head]), complete: false }
    }

    fn pop(&mut self) {
        if let Some(t) = self.queued.pop_front() {
            self.last = t;
        }
    }

    /// Reads up to `wanted` (at least [`READ_AHEAD`]) more queued trials after the last one
    /// taken, while the submission is active (a paused or cancelled one has none to offer).
    async fn fetch_more(&mut self, tx: &mut impl Exec, wanted: i64) -> StoreResult<()> {
        let wanted = wanted.max(READ_AHEAD);
        let rows: Vec<(i64, i64)> = sql(concat!(
            "SELECT t.id, t.position FROM trials t JOIN submissions s ON s.id = t.submission_id \
             WHERE t.submission_id = $1 AND t.state = 'queued' AND t.position > $2 AND ",
            crate::columns::submission_active!(),
            " ORDER BY t.position LIMIT $3"
        ))
        .bind(self.last.submission_id)
        .bind(self.last.position)
        .bind(wanted)
        .fetch_all(&mut *tx)
        .await?;
        self.complete = (rows.len() as i64) < wanted;
        let template = self.last.clone();
        self.queued.extend(rows.into_iter().map(|(trial_id, position)| QueuedTrial { trial_id, position, ..template.clone() }));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trial(id: i64, sub: i64, user: i64, priority: i64, created_at: i64, target_robot: Option<i64>) -> QueuedTrial {
        QueuedTrial { trial_id: id, submission_id: sub, position: 0, user_id: user, priority, created_at, target_robot, max_sessions: None }
    }

    /// A pseudo-random board: users with several submissions, priorities, canary targets.
    fn board(seed: u64, n: i64) -> Vec<QueuedTrial> {
        let mut x = seed;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        (0..n)
            .map(|s| {
                let target = (next() % 7 == 0).then(|| (next() % 3) as i64);
                trial(1000 + s, s, (next() % 9) as i64, (next() % 4 == 0) as i64, (next() % 50) as i64, target)
            })
            .collect()
    }

    #[test]
    fn a_pick_is_the_one_the_queue_order_gives() {
        for seed in 1..200u64 {
            let heads = board(seed, 40);
            let usage: Usage = (0..9).map(|u| (u, ((seed + u as u64 * 7) % 5) as i64)).collect();
            let mut kept = BoardHeads::from_heads(heads.clone(), 0);
            let mut round_usage = usage.clone();
            let round = kept.round(&mut round_usage);
            for robot in 0..3 {
                let eligible: Vec<QueuedTrial> = heads.iter().filter(|t| t.for_robot(robot)).cloned().collect();
                let expected = crate::queue::next(&eligible, &usage).cloned();
                assert_eq!(round.pick(robot), expected, "seed {seed}, robot {robot}");
            }
        }
    }

    #[test]
    fn a_submission_passed_over_gives_way_to_the_next_of_its_user() {
        let heads = vec![trial(1, 1, 7, 0, 10, None), trial(2, 2, 7, 0, 20, None), trial(3, 3, 8, 0, 30, None)];
        let mut kept = BoardHeads::from_heads(heads, 0);
        let mut usage = Usage::new();
        let mut round = kept.round(&mut usage);
        assert_eq!(round.pick(0).map(|t| t.trial_id), Some(1));
        round.pass_over(1);
        assert_eq!(round.pick(0).map(|t| t.trial_id), Some(2), "the user's next submission, still ahead of an equal user's newer one");
        round.pass_over(2);
        assert_eq!(round.pick(0).map(|t| t.trial_id), Some(3));
    }
}
