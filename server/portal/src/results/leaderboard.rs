//! The leaderboard of a task: one entry per finished submission, ranked by mean reward with
//! ranks that only separate entries a paired test can tell apart.
//!
//! Building it reads every trial of the task's finished submissions, so boards are cached per
//! task and rebuilt only when the store's version of the task changes (a submission finished)
//! or after [`MAX_AGE`] (display names may change). When the change is only newly finished
//! submissions, the rebuild reads just those and re-ranks in memory. Several servers on one
//! database each keep their own cache and see each other's results through the version check.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use portal_protocol::CellClass;
use portal_protocol::api::LeaderboardRow;
use portal_store::{BoardPhysics, PhysicsBoards, Store, Submission, TrialResult};

use super::stats;

const MAX_AGE: Duration = Duration::from_secs(30);
/// The version is checked at most this often per task: a finished submission shows up within
/// a second, and a busy page costs no query per request.
const RECHECK: Duration = Duration::from_secs(1);

type Grid = HashMap<i64, portal_store::TrialCondition>;
/// Each entry's trials, in grid order; shared between a board and the next one made from it.
type Trials = HashMap<i64, Arc<Vec<TrialResult>>>;

/// One row with what authorization needs and what the JSON must not show.
#[derive(Debug, Clone)]
pub struct Entry {
    pub row: LeaderboardRow,
    pub user_id: i64,
}

impl Entry {
    /// Whether `viewer` may open the entry's submission page (trial rewards and videos).
    pub fn visible_to(&self, viewer: Option<&portal_store::User>) -> bool {
        // Every entry of a board is finished.
        let public = crate::visibility::shown_publicly(self.row.baseline, self.row.visibility, self.row.withdrawn_at, true);
        crate::visibility::may_view(viewer, self.user_id, public)
    }

    /// The rank as the table writes it: `3`, or `3=` when the entry cannot be told apart from
    /// the first entry of its rank group.
    pub fn rank_label(&self) -> String {
        format!("{}{}", self.row.rank, if self.row.paired_p.is_some() { "=" } else { "" })
    }

    /// Rank and name, as the chart, the breakdown's heads and the compare forms name it.
    pub fn label(&self) -> String {
        format!("{} {}", self.rank_label(), self.row.name)
    }
}

/// Which board: a task, a cell class and whose physics' entries (one fingerprint's on a
/// simulated class).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct BoardKey {
    pub task: String,
    pub cell_class: CellClass,
    pub physics: BoardPhysics,
}

#[derive(Debug)]
pub struct Board {
    pub key: BoardKey,
    version: (i64, i64, i64),
    built: Instant,
    /// When the board was last read whole: after [`MAX_AGE`] it is read whole again, for
    /// what the version does not show (display names, offline metrics).
    read_in_full: Instant,
    /// Made from the previous board and what finished since, rather than read whole.
    pub incremental: bool,
    /// When the version was last confirmed unchanged (milliseconds since `built`).
    checked_ms: std::sync::atomic::AtomicU64,
    /// The public board everyone sees: public entries ranked, in rank order.
    pub all: Vec<Entry>,
    /// Each submitter's best public entry, ranked among themselves.
    pub best: Vec<Entry>,
    /// Finished private entries, unranked: they join the ranking only for whoever may see
    /// them (their owner, admins), so a private entry never moves a public rank.
    private: Vec<Entry>,
    /// Public entries their owners withdrew (kept for audit; admins see them, unranked).
    pub withdrawn: Vec<Entry>,
    /// Every entry's trials, for ranking a viewer's own board.
    trials: Trials,
    /// Every finished submission the board was made from (some may have no counted trial).
    members: HashSet<i64>,
    /// The task's trial conditions by grid position, for breakdowns.
    grid: Arc<Grid>,
    /// The validation set whose offline metric the entries show.
    offline_set: Option<String>,
    /// This version's pages as anonymous visitors see them, rendered once each.
    pub pages: crate::page_cache::PageCache,
}

/// The ranked views one viewer sees: the public board, or, for the owner of private entries
/// (and admins), the public entries with those ranked among them.
pub struct Ranked<'a> {
    all: std::borrow::Cow<'a, [Entry]>,
    best: std::borrow::Cow<'a, [Entry]>,
    /// Ranked for this viewer alone (it holds private entries): never cache it publicly.
    pub personal: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum View {
    #[default]
    All,
    Best,
}

impl View {
    pub fn as_str(self) -> &'static str {
        match self {
            View::All => "all",
            View::Best => "best",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sort {
    #[default]
    Rank,
    Name,
    Submitter,
    Reward,
    Success,
    Train,
    Test,
    Trials,
    Date,
}

impl Sort {
    pub const ALL: [Sort; 9] =
        [Sort::Rank, Sort::Name, Sort::Submitter, Sort::Reward, Sort::Success, Sort::Train, Sort::Test, Sort::Trials, Sort::Date];

    pub fn as_str(self) -> &'static str {
        match self {
            Sort::Rank => "rank",
            Sort::Name => "name",
            Sort::Submitter => "submitter",
            Sort::Reward => "reward",
            Sort::Success => "success",
            Sort::Train => "train",
            Sort::Test => "test",
            Sort::Trials => "trials",
            Sort::Date => "date",
        }
    }

    /// The natural direction: best first for scores, A→Z for text, newest first for dates.
    pub fn default_descending(self) -> bool {
        !matches!(self, Sort::Rank | Sort::Name | Sort::Submitter)
    }
}

impl Board {
    /// What `viewer` sees ranked: private entries only join for their owner and admins.
    pub fn for_viewer(&self, viewer: Option<&portal_store::User>) -> Ranked<'_> {
        let theirs: Vec<&Entry> = match viewer {
            Some(u) if u.role == portal_protocol::Role::Admin => self.private.iter().collect(),
            Some(u) => self.private.iter().filter(|e| e.user_id == u.id).collect(),
            None => Vec::new(),
        };
        if theirs.is_empty() {
            return Ranked { all: self.all.as_slice().into(), best: self.best.as_slice().into(), personal: false };
        }
        let (all, best) = rank_views(self.all.iter().chain(theirs).cloned().collect(), &self.trials);
        Ranked { all: all.into(), best: best.into(), personal: true }
    }

    /// An entry's results by condition factor (empty for one not on this board).
    pub fn breakdown(&self, submission_id: i64) -> Vec<portal_protocol::api::FactorStats> {
        let trials = self.trials.get(&submission_id).map(|t| t.as_slice()).unwrap_or_default();
        super::breakdown::by_condition(trials.iter().filter_map(|t| Some((t, super::breakdown::factors(self.grid.get(&t.position)?)))))
    }

    /// The withdrawn entries `viewer` may see: all of them for admins, none for others.
    pub fn withdrawn_for(&self, viewer: Option<&portal_store::User>) -> &[Entry] {
        match viewer {
            Some(u) if u.role == portal_protocol::Role::Admin => &self.withdrawn,
            _ => &[],
        }
    }
}

impl Ranked<'_> {
    /// The entries of `view` that `viewer` may open and compare, but `except`: (id, label).
    pub fn comparable(&self, view: View, viewer: Option<&portal_store::User>, except: Option<i64>) -> Vec<(i64, String)> {
        comparable(self.entries(view).iter(), viewer, except)
    }

    pub fn entries(&self, view: View) -> &[Entry] {
        match view {
            View::All => &self.all,
            View::Best => &self.best,
        }
    }

    /// The entries of `view` in the requested order (ranks stay as computed).
    pub fn sorted(&self, view: View, sort: Sort, descending: bool) -> Vec<&Entry> {
        let mut rows: Vec<&Entry> = self.entries(view).iter().collect();
        if sort == Sort::Rank && !descending {
            return rows;
        }
        let num = |v: Option<f64>| v.unwrap_or(f64::NEG_INFINITY);
        let submitter = |e: &Entry| e.row.submitter.clone().unwrap_or_default().to_lowercase();
        rows.sort_by(|a, b| {
            let (x, y) = (&a.row, &b.row);
            let ord = match sort {
                Sort::Rank => x.rank.cmp(&y.rank),
                Sort::Name => x.name.to_lowercase().cmp(&y.name.to_lowercase()),
                Sort::Submitter => submitter(a).cmp(&submitter(b)),
                Sort::Reward => num(x.reward_mean).total_cmp(&num(y.reward_mean)),
                Sort::Success => num(x.success_rate).total_cmp(&num(y.success_rate)),
                Sort::Train => num(x.train.success_rate).total_cmp(&num(y.train.success_rate)),
                Sort::Test => num(x.test.success_rate).total_cmp(&num(y.test.success_rate)),
                Sort::Trials => x.trials.cmp(&y.trials),
                Sort::Date => x.finished_at.cmp(&y.finished_at),
            };
            // Equal keys keep rank order whichever way the column is sorted.
            let ord = if descending { ord.reverse() } else { ord };
            ord.then(x.rank.cmp(&y.rank)).then(x.submission_id.cmp(&y.submission_id))
        });
        rows
    }
}

/// A value and when it was read.
type ReadAt<T> = (Instant, Arc<T>);

/// The cache, per task, cell class and physics.
#[derive(Default)]
pub struct Leaderboards {
    boards: Mutex<HashMap<BoardKey, Arc<Board>>>,
    /// Each simulated board's physics, re-read at most once a second.
    physics: Mutex<HashMap<(String, CellClass), ReadAt<PhysicsBoards>>>,
    /// One rebuild at a time.
    rebuild: tokio::sync::Mutex<()>,
    /// The open boards (task, cell class) and when they were read: they change only when an
    /// admin opens one, so a page costs no query for them either.
    open: Mutex<Option<(Instant, Arc<Vec<portal_store::Board>>)>>,
}

impl Leaderboards {
    /// Forgets the open boards (this server just opened one); other servers see it within a
    /// second.
    pub fn forget_open_boards(&self) {
        *self.open.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }

    /// The cell classes whose board of `task` is open, the simulated default first, re-read
    /// at most once a second.
    pub async fn cell_classes(&self, store: &dyn Store, task: &str) -> portal_store::StoreResult<Vec<CellClass>> {
        let cached = self.open.lock().unwrap_or_else(|p| p.into_inner()).clone().filter(|(at, _)| at.elapsed() < RECHECK);
        let open = match cached {
            Some((_, open)) => open,
            None => {
                let open = Arc::new(store.boards().await?);
                *self.open.lock().unwrap_or_else(|p| p.into_inner()) = Some((Instant::now(), open.clone()));
                open
            }
        };
        let mut classes: Vec<CellClass> = open.iter().filter(|b| b.task == task).map(|b| b.cell_class.clone()).collect();
        classes.sort_by_key(|c| (c.as_str() != CellClass::SIM_DEFAULT, c.clone()));
        Ok(classes)
    }

    /// The physics of a simulated board (`docs/leaderboard.md`): the fingerprint of its newest
    /// trial result, and its finished entries by physics. Empty for a real class.
    pub async fn physics_boards(
        &self,
        store: &dyn Store,
        task: &str,
        cell_class: &CellClass,
    ) -> portal_store::StoreResult<Arc<PhysicsBoards>> {
        if !cell_class.is_sim() {
            return Ok(Arc::default());
        }
        let id = (task.to_owned(), cell_class.clone());
        let cached = self.physics.lock().unwrap_or_else(|p| p.into_inner()).get(&id).cloned();
        if let Some((_, boards)) = cached.filter(|(at, _)| at.elapsed() < RECHECK) {
            return Ok(boards);
        }
        let boards = Arc::new(store.physics_boards(task, cell_class).await?);
        self.physics.lock().unwrap_or_else(|p| p.into_inner()).insert(id, (Instant::now(), boards.clone()));
        Ok(boards)
    }

    /// The physics a board shows unless asked for another ([`super::physics::current`]).
    pub async fn current_physics(&self, store: &dyn Store, task: &str, cell_class: &CellClass) -> portal_store::StoreResult<BoardPhysics> {
        Ok(super::physics::current(cell_class, &*self.physics_boards(store, task, cell_class).await?))
    }

    /// The board as it is now: its current physics' entries.
    pub async fn get(&self, store: &dyn Store, task: &str, cell_class: &CellClass) -> portal_store::StoreResult<Arc<Board>> {
        let physics = self.current_physics(store, task, cell_class).await?;
        self.get_on(store, task, cell_class, physics).await
    }

    /// The board of one physics (an archived one, or the current).
    pub async fn get_on(
        &self,
        store: &dyn Store,
        task: &str,
        cell_class: &CellClass,
        physics: BoardPhysics,
    ) -> portal_store::StoreResult<Arc<Board>> {
        use std::sync::atomic::Ordering::Relaxed;
        let id = BoardKey { task: task.to_owned(), cell_class: cell_class.clone(), physics };
        let cached = self.boards.lock().unwrap_or_else(|p| p.into_inner()).get(&id).cloned();
        let age_ms = |b: &Board| b.built.elapsed().as_millis() as u64;
        if let Some(b) = &cached
            && b.read_in_full.elapsed() < MAX_AGE
            && age_ms(b).saturating_sub(b.checked_ms.load(Relaxed)) < RECHECK.as_millis() as u64
        {
            return Ok(b.clone());
        }
        let version = store.leaderboard_version(task, cell_class, &id.physics).await?;
        let fresh = |b: &Arc<Board>| b.version == version && b.read_in_full.elapsed() < MAX_AGE;
        if let Some(b) = cached.as_ref().filter(|b| fresh(b)) {
            b.checked_ms.store(age_ms(b), Relaxed);
            return Ok(b.clone());
        }
        // Rebuilding a big board takes a while: while one request rebuilds, the others get
        // the previous board rather than waiting (only the very first build makes them wait).
        let _turn = match (self.rebuild.try_lock(), cached) {
            (Ok(turn), _) => turn,
            (Err(_), Some(stale)) => return Ok(stale),
            (Err(_), None) => self.rebuild.lock().await,
        };
        let current = self.boards.lock().unwrap_or_else(|p| p.into_inner()).get(&id).cloned();
        if let Some(b) = current.as_ref().filter(|b| fresh(b)) {
            return Ok(b.clone());
        }
        let updated = match current.filter(|b| b.read_in_full.elapsed() < MAX_AGE) {
            Some(old) => updated(store, &old, version).await?,
            None => None,
        };
        let board = match updated {
            Some(b) => Arc::new(b),
            None => Arc::new(load(store, &id, version).await?),
        };
        self.boards.lock().unwrap_or_else(|p| p.into_inner()).insert(id, board.clone());
        Ok(board)
    }
}

/// What a board is made of, before ranking.
#[derive(Default)]
struct Parts {
    public: Vec<Entry>,
    private: Vec<Entry>,
    withdrawn: Vec<Entry>,
    trials: Trials,
    members: HashSet<i64>,
}

impl Parts {
    /// Adds finished submissions (replacing any already here) with their trials; `names` has
    /// the display names of their submitters, `offline_set` the current validation set.
    fn add(&mut self, subs: Vec<Submission>, results: Vec<TrialResult>, names: &HashMap<i64, String>, offline_set: Option<&str>) {
        let ids: HashSet<i64> = subs.iter().map(|s| s.id).collect();
        for list in [&mut self.public, &mut self.private, &mut self.withdrawn] {
            list.retain(|e| !ids.contains(&e.row.submission_id));
        }
        for id in &ids {
            self.trials.remove(id);
        }
        let mut read: HashMap<i64, Vec<TrialResult>> = HashMap::new();
        for t in results.into_iter().filter(|t| ids.contains(&t.submission_id)) {
            read.entry(t.submission_id).or_default().push(t);
        }
        for (id, mut trials) in read {
            trials.sort_by_key(|t| t.position);
            self.trials.insert(id, Arc::new(trials));
        }
        for mut s in subs {
            self.members.insert(s.id);
            // One column, one validation set: values measured on an older set are left out
            // until they are measured again on the current one.
            if s.offline_set.is_none() || s.offline_set.as_deref() != offline_set {
                s.offline_mse = None;
                s.offline_set = None;
            }
            let r = stats::results(self.trials.get(&s.id).map(|t| t.as_slice()).unwrap_or_default());
            if r.all.trials == 0 {
                continue;
            }
            let (visibility, withdrawn_at) = (s.visibility, s.withdrawn_at);
            let e = entry(s, r, names);
            match (visibility, withdrawn_at) {
                (_, Some(_)) => self.withdrawn.push(e),
                (portal_protocol::EntryVisibility::Private, None) => self.private.push(e),
                (portal_protocol::EntryVisibility::Public, None) => self.public.push(e),
            }
        }
    }

    fn board(
        mut self,
        key: &BoardKey,
        version: (i64, i64, i64),
        grid: Arc<Grid>,
        offline_set: Option<String>,
        read_in_full: Instant,
    ) -> Board {
        let (all, best) = rank_views(self.public, &self.trials);
        self.withdrawn.sort_by_key(|e| std::cmp::Reverse(e.row.withdrawn_at));
        Board {
            key: key.clone(),
            version,
            built: Instant::now(),
            incremental: false,
            read_in_full,
            checked_ms: Default::default(),
            all,
            best,
            private: self.private,
            withdrawn: self.withdrawn,
            trials: self.trials,
            members: self.members,
            grid,
            offline_set,
            pages: Default::default(),
        }
    }
}

/// Reads the whole board.
async fn load(store: &dyn Store, key: &BoardKey, version: (i64, i64, i64)) -> portal_store::StoreResult<Board> {
    let BoardKey { task, cell_class, physics } = key;
    let subs = store.finished_submissions(task, cell_class, physics, None).await?;
    let current = store.validation_set(task).await?.map(|v| v.label());
    let results = store.trial_results(task, cell_class, physics, None).await?;
    let grid = store.trial_grid(task).await?.into_iter().map(|c| (c.position, c)).collect();
    let names: HashMap<i64, String> = store.list_users().await?.into_iter().map(|u| (u.id, u.display_name)).collect();
    let mut parts = Parts::default();
    parts.add(subs, results, &names, current.as_deref());
    Ok(parts.board(key, version, Arc::new(grid), current, Instant::now()))
}

/// The board after `old`, reading only the submissions that finished since `old` was read
/// (and their trials) and re-ranking in memory; `None` when the change is not only that (an
/// entry withdrawn or gone back to the queue, a new validation set), which needs [`load`].
async fn updated(store: &dyn Store, old: &Board, version: (i64, i64, i64)) -> portal_store::StoreResult<Option<Board>> {
    let ((count, latest, withdrawn), (old_count, old_latest, old_withdrawn)) = (version, old.version);
    if withdrawn != old_withdrawn || latest < old_latest {
        return Ok(None);
    }
    let BoardKey { task, cell_class, physics } = &old.key;
    let current = store.validation_set(task).await?.map(|v| v.label());
    if current != old.offline_set {
        return Ok(None);
    }
    // Ties on the millisecond: what finished at `old_latest` is read again (and replaces itself).
    let subs = store.finished_submissions(task, cell_class, physics, Some(old_latest)).await?;
    let new = subs.iter().filter(|s| !old.members.contains(&s.id)).count() as i64;
    // Anything else that changed (an entry left the board, one finished with an older
    // timestamp) shows in the count.
    if old_count + new != count {
        return Ok(None);
    }
    let results = store.trial_results(task, cell_class, physics, Some(old_latest)).await?;
    let mut names = HashMap::new();
    for user_id in subs.iter().filter(|s| s.baseline.is_none() && !s.anonymous).map(|s| s.user_id).collect::<HashSet<_>>() {
        if let Some(u) = store.user(user_id).await? {
            names.insert(user_id, u.display_name);
        }
    }
    let mut parts = Parts {
        public: old.all.clone(),
        private: old.private.clone(),
        withdrawn: old.withdrawn.clone(),
        trials: old.trials.clone(),
        members: old.members.clone(),
    };
    parts.add(subs, results, &names, current.as_deref());
    let board = parts.board(&old.key, version, old.grid.clone(), current, old.read_in_full);
    Ok(Some(Board { incremental: true, ..board }))
}

/// Of `entries`, those `viewer` may open, but `except`, as compare forms list them.
pub fn comparable<'a>(
    entries: impl IntoIterator<Item = &'a Entry>,
    viewer: Option<&portal_store::User>,
    except: Option<i64>,
) -> Vec<(i64, String)> {
    entries
        .into_iter()
        .filter(|e| Some(e.row.submission_id) != except && e.visible_to(viewer))
        .map(|e| (e.row.submission_id, e.label()))
        .collect()
}

/// Ranks entries into both views: every entry, and each submitter's best.
fn rank_views(mut entries: Vec<Entry>, trials: &Trials) -> (Vec<Entry>, Vec<Entry>) {
    // Best mean reward first; then success rate, then whoever finished first.
    entries.sort_by(|a, b| {
        let key = |v: Option<f64>| v.unwrap_or(f64::NEG_INFINITY);
        key(b.row.reward_mean)
            .total_cmp(&key(a.row.reward_mean))
            .then(key(b.row.success_rate).total_cmp(&key(a.row.success_rate)))
            .then(a.row.finished_at.cmp(&b.row.finished_at))
            .then(a.row.submission_id.cmp(&b.row.submission_id))
    });
    // Best per submitter: baselines and anonymous entries stand alone (grouping an anonymous
    // entry with its owner's named ones would hint at who submitted it).
    let mut seen = HashSet::new();
    let mut best: Vec<Entry> =
        entries.iter().filter(|e| e.row.baseline || e.row.submitter.is_none() || seen.insert(e.user_id)).cloned().collect();
    rank(&mut entries, trials);
    rank(&mut best, trials);
    (entries, best)
}

fn entry(s: Submission, r: portal_protocol::api::Results, names: &HashMap<i64, String>) -> Entry {
    let submitter = crate::visibility::shown_submitter(&s, names.get(&s.user_id).cloned());
    Entry {
        user_id: s.user_id,
        row: LeaderboardRow {
            rank: 0,
            paired_p: None,
            submission_id: s.id,
            cell_class: s.cell_class,
            name: s.name,
            method: s.method,
            representation: s.representation,
            submitter,
            baseline: s.baseline.is_some(),
            baseline_policy: s.baseline,
            paper_url: s.paper_url,
            code_url: s.code_url,
            trials: r.all.trials,
            reward_mean: r.all.reward_mean,
            reward_std: r.all.reward_std,
            reward_ci_low: r.all.reward_ci_low,
            reward_ci_high: r.all.reward_ci_high,
            success_rate: r.all.success_rate,
            success_ci_low: r.all.success_ci_low,
            success_ci_high: r.all.success_ci_high,
            train: r.train,
            test: r.test,
            offline_mse: s.offline_mse,
            offline_metric_set: s.offline_set,
            finished_at: s.finished_at.unwrap_or(s.created_at),
            visibility: s.visibility,
            withdrawn_at: s.withdrawn_at,
        },
    }
}

/// Walks the entries in order: an entry starts a new rank group (rank = its position) when
/// the paired sign test against the current group's first entry rejects "no difference" at
/// [`stats::ALPHA`]; otherwise it shares that entry's rank.
fn rank(entries: &mut [Entry], trials: &Trials) {
    let mut leader: Option<usize> = None;
    for i in 0..entries.len() {
        let of = |e: &Entry| trials.get(&e.row.submission_id).map(|t| t.as_slice()).unwrap_or_default();
        let Some(l) = leader else {
            entries[i].row.rank = 1;
            entries[i].row.paired_p = None;
            leader = Some(i);
            continue;
        };
        let test = stats::paired(of(&entries[l]), of(&entries[i]));
        if test.p_value < stats::ALPHA && test.wins > test.losses {
            entries[i].row.rank = i as u32 + 1;
            entries[i].row.paired_p = None;
            leader = Some(i);
        } else {
            entries[i].row.rank = entries[l].row.rank;
            entries[i].row.paired_p = Some(test.p_value);
        }
    }
}
