//! Evaluation: the trial grid, submissions and their trials, leases and the queue, boards and baselines.

use async_trait::async_trait;
use portal_protocol::Hold;
use portal_protocol::api::{CanaryState, Reverify};
use portal_protocol::{EntryVisibility, SubmissionState};

use crate::accounts::audit_insert;
use std::collections::{HashMap, HashSet};

use portal_protocol::provenance::{CellSoftware, TrialProvenance};

use crate::columns::provenance_columns;
use crate::db::{Exec, Tx, placeholders, sql};
use crate::heads;
use crate::model::ProvenanceRow;
use crate::{
    AuditActor, Board, CellClass, LeaseRequest, LeaseTerms, NewCondition, NewSubmission, QueueOverview, QueueSnapshot, QueuedTrial, Quota,
    QuotaUsage, RobotMode, SealedSecret, SqlStore, StoreError, StoreResult, Submission, SubmissionFilter, Task, Trial, TrialCondition,
    TrialOutcome, Usage,
};

/// Evaluation: the trial grid, submissions and their trials, leases and the queue, boards and baselines.
/// The window the daily quota counts submissions in.
pub const QUOTA_WINDOW_MS: i64 = 24 * 3600 * 1000;

/// Trials queued per `INSERT` statement when a submission's grid is queued.
const TRIAL_ROWS_PER_INSERT: usize = 250;

/// The statement that queues `rows` trials of one submission: `$1` is the submission, then a
/// condition and a position per row.
fn insert_trials_sql(rows: usize) -> String {
    let values: Vec<String> = (0..rows).map(|i| format!("($1, {}, 'queued')", placeholders(2 + 2 * i, 2))).collect();
    format!("INSERT INTO trials (submission_id, condition_id, position, state) VALUES {}", values.join(", "))
}

/// A user's submissions in the window, the oldest of them, and the active ones.
/// A submission cancelled before any of its trials was leased used no cell: it gives its
/// place in the daily quota back.
const USAGE_SQL: &str = "SELECT \
    (SELECT COUNT(*) FROM submissions s WHERE s.user_id = $1 AND s.created_at > $2 AND NOT (s.state = 'cancelled' \
        AND NOT EXISTS (SELECT 1 FROM trials t WHERE t.submission_id = s.id AND t.attempts > 0))), \
    (SELECT MIN(created_at) FROM submissions s WHERE s.user_id = $1 AND s.created_at > $2 AND NOT (s.state = 'cancelled' \
        AND NOT EXISTS (SELECT 1 FROM trials t WHERE t.submission_id = s.id AND t.attempts > 0))), \
    (SELECT COUNT(*) FROM submissions WHERE user_id = $1 AND state IN ('queued', 'running'))";

#[async_trait]
pub trait EvaluationStore: Send + Sync {
    /// Stores the task's grid positions that are missing (existing ones never change).
    async fn ensure_trial_grid(&self, task: &str, conditions: &[NewCondition]) -> StoreResult<()>;
    async fn trial_grid(&self, task: &str) -> StoreResult<Vec<TrialCondition>>;
    /// Creates a queued submission with one trial per grid position, in one transaction.
    /// Refuses ([`StoreError::BoardClosed`]) a board that is not open. With a quota, refuses ([`StoreError::DailyQuota`], [`StoreError::ConcurrentQuota`]) a user over their daily or concurrent
    /// limit; nothing is written then.
    async fn create_submission(&self, new: NewSubmission, quota: Option<Quota>, now: i64) -> StoreResult<Submission>;
    async fn submission(&self, id: i64) -> StoreResult<Option<Submission>>;
    /// What counts against a user's quota at `now`: submissions created in the last 24 hours
    /// (and when the oldest of them was), and those queued or running.
    async fn submission_usage(&self, user_id: i64, now: i64) -> StoreResult<QuotaUsage>;
    /// Newest first; all users' when `user_id` is `None`.
    async fn submissions(&self, user_id: Option<i64>, limit: i64) -> StoreResult<Vec<Submission>>;
    /// The user's newest entry of this very package (by its SHA-256) on the task's board of
    /// `cell_class` that still counts: not rejected, cancelled or failed, and not a re-run.
    async fn same_package(&self, user_id: i64, package_sha256: &str, task: &str, cell_class: &CellClass)
    -> StoreResult<Option<Submission>>;
    /// In grid order.
    async fn trials(&self, submission_id: i64) -> StoreResult<Vec<Trial>>;
    async fn trial(&self, id: i64) -> StoreResult<Option<Trial>>;
    /// Leases the next trial for an idle robot of `cell_class` that runs `tasks` (only
    /// submissions evaluated on that class): admin priority first, then
    /// the user who used the cells least in the last `usage_window_ms`, then the oldest
    /// submission. `None` when nothing is queued or the robot already holds a lease. No trial
    /// is ever leased twice, even by servers racing on one database.
    async fn lease_trial(
        &self,
        robot_id: i64,
        cell_class: &CellClass,
        tasks: &[Task],
        lease_id: &str,
        terms: LeaseTerms,
    ) -> StoreResult<Option<Trial>> {
        let request = LeaseRequest { robot_id, cell_class: cell_class.clone(), tasks: tasks.to_vec(), lease_id: lease_id.to_owned() };
        Ok(self.lease_trials(std::slice::from_ref(&request), terms).await?.pop().map(|(_, trial)| trial))
    }
    /// [`Self::lease_trial`] for several robots in one transaction, in the order given, with
    /// the same result as leasing for each in turn (each lease counts in fair share before
    /// the next robot's pick); a robot named twice is leased at most one trial. Returns the
    /// trials leased, each with its robot, in request order.
    async fn lease_trials(&self, requests: &[LeaseRequest], terms: LeaseTerms) -> StoreResult<Vec<(i64, Trial)>>;
    /// Every queued trial of the board's active submissions for robots running `task`, each
    /// user's usage in the window (what [`queue::lease_order`] predicts the order from), and
    /// how long the board's last [`queue::RECENT_TRIALS`] trials took (what waits are timed by).
    async fn queue(&self, task: &str, cell_class: &CellClass, now: i64, usage_window_ms: i64) -> StoreResult<QueueSnapshot>;
    /// Extends the leases a robot holds (its heartbeats); returns how many.
    async fn renew_leases(&self, robot_id: i64, now: i64, lease_ms: i64) -> StoreResult<u64>;
    /// Gives every running trial's lease at least `lease_ms` from `now` (a starting server:
    /// its workers could not heartbeat while it was down); returns how many were extended.
    async fn extend_leases_to(&self, now: i64, lease_ms: i64) -> StoreResult<u64>;
    /// Records how a leased trial ended, reported by `robot_id`, and (for a finished or failed
    /// trial) what produced the result, in one transaction; `false` when the lease is no
    /// longer valid (expired and re-queued, or cancelled), in which case nothing changes.
    /// Refuses ([`StoreError::LeaseHeldByAnother`]) a running trial's lease presented by a
    /// robot that does not hold it. A trial that runs again replaces its record.
    #[allow(clippy::too_many_arguments)]
    async fn finish_trial(
        &self,
        robot_id: i64,
        trial_id: i64,
        lease_id: &str,
        outcome: TrialOutcome,
        provenance: Option<&TrialProvenance>,
        max_attempts: i64,
        now: i64,
    ) -> StoreResult<bool>;
    /// What produced each result of a submission's trials, by trial id.
    async fn trial_provenance(&self, submission_id: i64) -> StoreResult<HashMap<i64, TrialProvenance>>;
    /// Finished exact re-runs not compared yet, oldest first.
    async fn unjudged_reruns(&self, limit: i64) -> StoreResult<Vec<Submission>>;
    /// Records a finished re-run's verdict; `false` when it already has one (another server
    /// compared it first), in which case nothing changes.
    async fn judge_rerun(&self, id: i64, verdict: portal_protocol::api::RerunVerdict, detail: &str) -> StoreResult<bool>;
    /// The re-runs of a submission, newest first.
    async fn reruns_of(&self, id: i64) -> StoreResult<Vec<Submission>>;
    /// Queues entry `id` again as a new entry (audited): the same owner, package or built-in
    /// controller, name, visibility and offline metric, every grid trial, at priority 1 and
    /// under no quota; it lands on the board of the physics it runs under. Refuses
    /// ([`StoreError::Conflict`]) an entry that was re-evaluated already. The caller checks
    /// that the entry is one to re-evaluate.
    async fn reevaluate(&self, id: i64, actor: AuditActor, now: i64) -> StoreResult<Submission>;
    /// The entry that re-evaluates `id`, if any.
    async fn reevaluation_of(&self, id: i64) -> StoreResult<Option<Submission>>;
    /// Re-queues trials whose lease expired (or marks them robot faults after
    /// `max_attempts`); returns their ids.
    async fn expire_leases(&self, now: i64, max_attempts: i64) -> StoreResult<Vec<i64>>;
    /// Cancels a queued or running submission and its unfinished trials; returns the robots
    /// that were running one of them.
    async fn cancel_submission(&self, id: i64, actor: AuditActor) -> StoreResult<(Submission, Vec<i64>)>;
    /// Admin priority override (audited).
    async fn set_submission_priority(&self, id: i64, priority: i64, actor: AuditActor) -> StoreResult<Submission>;
    /// Takes a finished public entry off every board (audited); the submission, its trials
    /// and videos stay for its owner and admins. Refuses ([`StoreError::WrongState`]) one
    /// that is private, unfinished or already withdrawn.
    async fn withdraw_submission(&self, id: i64, actor: AuditActor, now: i64) -> StoreResult<Submission>;
    /// Says which server (its relay URL) holds the agent of submission `id` now.
    async fn agent_connected(&self, id: i64, via: &str) -> StoreResult<()>;
    /// Forgets that `via` holds the agent of `id`, unless another server took it over since.
    async fn agent_disconnected(&self, id: i64, via: &str) -> StoreResult<()>;
    /// Records a submission's latency at its check (an agent's policy is checked after upload).
    async fn set_inference_ms(&self, id: i64, ms: f64) -> StoreResult<()>;
    /// Ends a pause for `reason` only (e.g. its agent connected and passed the check);
    /// `false` when it was not paused for it.
    async fn clear_pause(&self, id: i64, reason: portal_protocol::PauseReason) -> StoreResult<bool>;
    /// Says why a submission stays paused for `reason`, e.g. what its agent's check found.
    async fn note_pause(&self, id: i64, reason: portal_protocol::PauseReason, detail: &str) -> StoreResult<()>;
    /// A remote policy's sealed API key, while its submission is queued or running.
    async fn submission_secret(&self, id: i64) -> StoreResult<Option<SealedSecret>>;
    /// Lets a submission paused `policy_unreachable` be leased again (audited), its failed starts
    /// forgotten. Refuses ([`StoreError::WrongState`]) any other (one waiting for its agent is
    /// resumed by the agent's check, never by hand).
    async fn resume_submission(&self, id: i64, actor: AuditActor, now: i64) -> StoreResult<Submission>;
    /// Admin: puts one finished, failed or faulted trial back in the queue (audited).
    async fn requeue_trial(&self, id: i64, actor: AuditActor) -> StoreResult<Trial>;
    /// An admin's e-stop of `robot_id` (audited): the trial it runs, if any, ends
    /// `stopped_by_admin` with `reason`, its lease void (a late result for it is ignored) and
    /// never counted. Returns that trial.
    async fn stop_running_trial(&self, robot_id: i64, actor: AuditActor, reason: &str, now: i64) -> StoreResult<Option<Trial>>;
    /// Opens the board for the portal itself (each task's simulated board, at start); an
    /// open board stays as it is.
    async fn ensure_board(&self, task: &str, cell_class: &CellClass) -> StoreResult<()>;
    /// An admin opens a board for submissions (audited the first time).
    async fn open_board(&self, task: &str, cell_class: &CellClass, actor: AuditActor) -> StoreResult<Board>;
    /// Every open board, by task and class.
    async fn boards(&self) -> StoreResult<Vec<Board>>;
    /// What the admin dashboard shows of the queue at `now`: trials waiting and running, when
    /// the oldest waiting one's submission arrived, and trials that failed since `since`.
    async fn queue_overview(&self, since: i64) -> StoreResult<QueueOverview>;
    /// A page of submissions for the admin queue, newest first: `active` only queued and
    /// running ones; `task` and `user_id` narrow it; `before` is the last id of the previous
    /// page (keyset paging).
    async fn submissions_page(&self, filter: &SubmissionFilter) -> StoreResult<Vec<Submission>>;
    /// The trials that recorded these episodes: (episode id, trial id, submission id).
    async fn trials_of_episodes(&self, episode_ids: &[String]) -> StoreResult<Vec<(String, i64, i64)>>;
    /// The board's built-in baseline submissions, in any state.
    async fn baselines(&self, task: &str, cell_class: &CellClass) -> StoreResult<Vec<Submission>>;
}

#[async_trait]
impl EvaluationStore for SqlStore {
    async fn ensure_trial_grid(&self, task: &str, conditions: &[NewCondition]) -> StoreResult<()> {
        let mut tx = self.db.begin_write().await?;
        for c in conditions {
            sql("INSERT INTO trial_conditions (task, position, split, target, material, location, seed) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT (task, position) DO NOTHING")
            .bind(task)
            .bind(c.position)
            .bind(&c.split)
            .bind(&c.target)
            .bind(&c.material)
            .bind(&c.location)
            .bind(c.seed)
            .execute(&mut tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    async fn trial_grid(&self, task: &str) -> StoreResult<Vec<TrialCondition>> {
        Ok(sql("SELECT id, task, position, split, target, material, location, seed FROM trial_conditions \
             WHERE task = $1 ORDER BY position")
        .bind(task)
        .fetch_all(&self.db)
        .await?)
    }

    async fn submission_usage(&self, user_id: i64, now: i64) -> StoreResult<QuotaUsage> {
        let (today, oldest, active): (i64, Option<i64>, i64) =
            sql(USAGE_SQL).bind(user_id).bind(now - QUOTA_WINDOW_MS).fetch_one(&self.db).await?;
        Ok(QuotaUsage { today, oldest_today: oldest, active })
    }

    async fn create_submission(&self, new: NewSubmission, quota: Option<Quota>, now: i64) -> StoreResult<Submission> {
        let mut tx = self.db.begin_write().await?;
        if let Some(q) = quota {
            let (today, _, active): (i64, Option<i64>, i64) =
                sql(USAGE_SQL).bind(new.user_id).bind(now - QUOTA_WINDOW_MS).fetch_one(&mut tx).await?;
            if today >= q.per_day {
                return Err(StoreError::DailyQuota { used: today, limit: q.per_day });
            }
            if active >= q.concurrent {
                return Err(StoreError::ConcurrentQuota { active, limit: q.concurrent });
            }
        }
        let open: Option<i64> = sql("SELECT opened_at FROM boards WHERE task = $1 AND cell_class = $2")
            .bind(&new.task)
            .bind(new.cell_class.as_str())
            .scalar_optional(&mut tx)
            .await?;
        if open.is_none() {
            return Err(StoreError::BoardClosed { task: new.task.clone(), cell_class: new.cell_class.to_string() });
        }
        let grid: Vec<(i64, i64)> =
            sql("SELECT id, position FROM trial_conditions WHERE task = $1 ORDER BY position").bind(&new.task).fetch_all(&mut tx).await?;
        if grid.is_empty() {
            return Err(StoreError::NoTrialGrid { task: new.task.clone() });
        }
        let sub: Submission = sql(concat!(
            "INSERT INTO submissions (user_id, task, name, method, representation, description, paper_url, code_url, \
             anonymous, baseline, state, package_key, package_sha256, package_bytes, manifest, inference_ms, created_at, cell_class, visibility, \
             rerun_of, priority, max_sessions, paused) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, 'queued', $11, $12, $13, $14, $15, $16, $17, $18, $19, \
             CASE WHEN $19 IS NULL THEN 0 ELSE 1 END, $20, $21) RETURNING ",
            crate::columns::submission_columns!()
        ))
        .bind(new.user_id)
        .bind(&new.task)
        .bind(&new.name)
        .bind(&new.method)
        .bind(&new.representation)
        .bind(&new.description)
        .bind(&new.paper_url)
        .bind(&new.code_url)
        .bind(new.anonymous)
        .bind(&new.baseline)
        .bind(&new.package_key)
        .bind(&new.package_sha256)
        .bind(new.package_bytes)
        .bind(&new.manifest)
        .bind(new.inference_ms)
        .bind(now)
        .bind(new.cell_class.as_str())
        .bind(new.visibility.as_str())
        .bind(new.rerun_of)
        .bind(new.max_sessions)
        .bind(new.paused.map(|p| p.as_str()))
        .fetch_one(&mut tx)
        .await?;
        if let Some(secret) = &new.secret {
            sql("INSERT INTO submission_secrets (submission_id, nonce, sealed) VALUES ($1, $2, $3)")
                .bind(sub.id)
                .bind(&secret.nonce)
                .bind(&secret.sealed)
                .execute(&mut tx)
                .await?;
        }
        // One statement per few hundred trials, not one per trial: a submission's whole grid
        // is queued in one or two round trips. 2 parameters a row stays far below either
        // backend's limit on bound parameters.
        for rows in grid.chunks(TRIAL_ROWS_PER_INSERT) {
            sql(sqlx::AssertSqlSafe(insert_trials_sql(rows.len())))
                .bind(sub.id)
                .bind_all(rows.iter().flat_map(|&(c, p)| [c, p]))
                .execute(&mut tx)
                .await?;
        }
        tx.commit().await?;
        Ok(sub)
    }

    async fn submission(&self, id: i64) -> StoreResult<Option<Submission>> {
        Ok(sql(concat!("SELECT ", crate::columns::submission_columns!(), " FROM submissions WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.db)
            .await?)
    }

    async fn submissions(&self, user_id: Option<i64>, limit: i64) -> StoreResult<Vec<Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::submission_columns!(),
            " FROM submissions \
             WHERE ($1 IS NULL OR user_id = $1) ORDER BY created_at DESC, id DESC LIMIT $2"
        ))
        .bind(user_id)
        .bind(limit.clamp(1, 10_000))
        .fetch_all(&self.db)
        .await?)
    }

    async fn same_package(
        &self,
        user_id: i64,
        package_sha256: &str,
        task: &str,
        cell_class: &CellClass,
    ) -> StoreResult<Option<Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::submission_columns!(),
            " FROM submissions \
             WHERE user_id = $1 AND package_sha256 = $2 AND task = $3 AND cell_class = $4 AND rerun_of IS NULL \
               AND state NOT IN ($5, $6, $7) \
             ORDER BY created_at DESC, id DESC LIMIT 1"
        ))
        .bind(user_id)
        .bind(package_sha256)
        .bind(task)
        .bind(cell_class.as_str())
        .bind(SubmissionState::Rejected.as_str())
        .bind(SubmissionState::Cancelled.as_str())
        .bind(SubmissionState::Failed.as_str())
        .fetch_optional(&self.db)
        .await?)
    }

    async fn trials(&self, submission_id: i64) -> StoreResult<Vec<Trial>> {
        Ok(sql(concat!(crate::columns::trial_select!(), "WHERE t.submission_id = $1 ORDER BY t.position"))
            .bind(submission_id)
            .fetch_all(&self.db)
            .await?)
    }

    async fn trial(&self, id: i64) -> StoreResult<Option<Trial>> {
        Ok(sql(concat!(crate::columns::trial_select!(), "WHERE t.id = $1")).bind(id).fetch_optional(&self.db).await?)
    }

    async fn lease_trials(&self, requests: &[LeaseRequest], terms: LeaseTerms) -> StoreResult<Vec<(i64, Trial)>> {
        let LeaseTerms { now, lease_ms, usage_window_ms } = terms;
        let requests: Vec<&LeaseRequest> = requests.iter().filter(|r| !r.tasks.is_empty()).collect();
        if requests.is_empty() {
            return Ok(Vec::new());
        }
        let robot_ids: Vec<i64> = requests.iter().map(|r| r.robot_id).collect();
        let mut tx = self.db.begin_write().await?;
        // Only a robot in evaluation mode, on no hold and running no trial is leased one,
        // decided under the robots' row locks that mode changes take too
        // (`TeleopStore::set_robot_mode`); taken in id order, so two transactions locking
        // several robots cannot deadlock.
        let lock = tx.dialect().row_lock;
        let text = format!(
            "SELECT r.id, r.mode FROM robots r WHERE r.hold IS NULL AND r.id IN ({}) \
             AND NOT EXISTS (SELECT 1 FROM trials t WHERE t.robot_id = r.id AND t.state = 'running') ORDER BY r.id{lock}",
            placeholders(1, robot_ids.len())
        );
        let modes: Vec<(i64, String)> = sql(sqlx::AssertSqlSafe(text)).bind_all(&robot_ids).fetch_all(&mut tx).await?;
        let mut free: HashSet<i64> =
            modes.into_iter().filter(|(_, mode)| mode == RobotMode::Evaluation.as_str()).map(|(id, _)| id).collect();
        if free.is_empty() {
            return Ok(Vec::new());
        }
        let mut usage = usage_since(&mut tx, now - usage_window_ms).await?;
        // A trial is claimed while it is queued and its submission active: a kept head may
        // have left the queue since it was read (`heads.rs`).
        let claim = format!(
            concat!(
                "UPDATE trials SET state = 'running', robot_id = $1, lease_id = $2, lease_expires_at = $3, \
                 attempts = attempts + 1, started_at = $4, user_id = $6 \
                 WHERE id = (SELECT t.id FROM trials t WHERE t.id = $5 AND t.state = 'queued' AND EXISTS \
                   (SELECT 1 FROM submissions s WHERE s.id = t.submission_id AND ",
                crate::columns::submission_active!(),
                "){})"
            ),
            tx.dialect().skip_locked
        );
        // Each board's heads: kept from an earlier round while nothing joined the queue or
        // moved up in it since, read again otherwise. This transaction's own leases move them
        // on in memory; they are kept for the next round only once it commits.
        let generation: i64 = sql("SELECT generation FROM queue_generation WHERE id = 1").scalar(&mut tx).await?;
        let mut boards: HashMap<heads::Board, heads::BoardHeads> = HashMap::new();
        let mut leased: Vec<(i64, i64, i64)> = Vec::new();
        for (index, r) in requests.iter().enumerate() {
            if !free.remove(&r.robot_id) {
                continue;
            }
            // Any number of tasks in one parameter: task names are plain words (no commas).
            let task_list = format!(",{},", r.tasks.iter().map(|t| t.as_str()).collect::<Vec<_>>().join(","));
            let board = (r.cell_class.as_str().to_owned(), task_list);
            if !boards.contains_key(&board) {
                let kept = self.heads.lock().unwrap_or_else(|p| p.into_inner()).remove(&board).filter(|k| k.generation == generation);
                let heads = match kept {
                    Some(k) => k,
                    None => heads::BoardHeads::load(&mut tx, &board, generation).await?,
                };
                boards.insert(board.clone(), heads);
            }
            // The round's usage is the one every board's picks move on.
            let mut round = boards.get_mut(&board).expect("loaded above").round(&mut usage);
            // A submission may have more queued trials than are kept: the next ones are read
            // when its kept ones are used up, as many as robots are still asking.
            let wanted = (requests.len() - index) as i64;
            let picked = loop {
                // The order is `queue::next`'s, the function that predicts queue positions.
                // Claiming is optimistic: a trial another server claimed meanwhile, or is
                // claiming in a transaction still open, updates no row, and the next head is
                // tried. Never waiting for another's claim is what keeps two servers' batches,
                // claiming in different orders, from deadlocking.
                let Some(pick) = round.pick(r.robot_id) else { break None };
                // A submission limited to `max_sessions` trials at once (a served policy) is
                // counted under its row's lock, this transaction's own leases included; one
                // another server holds is passed over this round rather than waited for.
                if let Some(max) = pick.max_sessions {
                    let room: Option<i64> = sql(sqlx::AssertSqlSafe(format!(
                        "SELECT $2 - (SELECT COUNT(*) FROM trials r WHERE r.submission_id = s.id AND r.state = 'running') \
                         FROM submissions s WHERE s.id = $1{}",
                        tx.dialect().skip_locked
                    )))
                    .bind(pick.submission_id)
                    .bind(max)
                    .scalar_optional(&mut tx)
                    .await?;
                    if room.is_none_or(|left| left <= 0) {
                        round.pass_over(pick.submission_id);
                        continue;
                    }
                }
                let claimed = sql(sqlx::AssertSqlSafe(claim.clone()))
                    .bind(r.robot_id)
                    .bind(&r.lease_id)
                    .bind(now + lease_ms)
                    .bind(now)
                    .bind(pick.trial_id)
                    .bind(pick.user_id)
                    .execute(&mut tx)
                    .await?;
                if claimed == 1 {
                    round.taken(&mut tx, &pick, true, wanted).await?;
                    break Some(pick);
                }
                // Not claimed: it left the queue (the head is replaced by the next), or another
                // server's transaction is claiming it now (and may yet roll back): then its
                // submission waits for the next round, its head kept.
                let queued: Option<i64> = sql(concat!(
                    "SELECT t.id FROM trials t JOIN submissions s ON s.id = t.submission_id WHERE t.id = $1 AND t.state = 'queued' AND ",
                    crate::columns::submission_active!()
                ))
                .bind(pick.trial_id)
                .scalar_optional(&mut tx)
                .await?;
                if queued.is_some() {
                    round.pass_over(pick.submission_id);
                } else {
                    round.taken(&mut tx, &pick, false, wanted).await?;
                }
            };
            if let Some(pick) = picked {
                leased.push((r.robot_id, pick.trial_id, pick.submission_id));
            }
        }
        if leased.is_empty() {
            // Nothing written: what the round learnt of the heads (those that left the queue)
            // holds as it is.
            self.keep_heads(boards);
            return Ok(Vec::new());
        }
        // Busy until the worker says otherwise: nothing else is offered to it meanwhile.
        let robots: Vec<i64> = leased.iter().map(|l| l.0).collect();
        let text = format!("UPDATE robots SET busy = TRUE WHERE id IN ({})", placeholders(1, robots.len()));
        sql(sqlx::AssertSqlSafe(text)).bind_all(&robots).execute(&mut tx).await?;
        let mut subs: Vec<i64> = leased.iter().map(|l| l.2).collect();
        subs.sort_unstable();
        subs.dedup();
        let text = format!(
            "UPDATE submissions SET state = 'running', started_at = COALESCE(started_at, $1) WHERE state = 'queued' AND id IN ({})",
            placeholders(2, subs.len())
        );
        sql(sqlx::AssertSqlSafe(text)).bind(now).bind_all(&subs).execute(&mut tx).await?;
        let ids: Vec<i64> = leased.iter().map(|l| l.1).collect();
        let text = format!(concat!(crate::columns::trial_select!(), "WHERE t.id IN ({})"), placeholders(1, ids.len()));
        let mut trials: HashMap<i64, Trial> =
            sql(sqlx::AssertSqlSafe(text)).bind_all(&ids).fetch_all::<Trial>(&mut tx).await?.into_iter().map(|t| (t.id, t)).collect();
        tx.commit().await?;
        self.keep_heads(boards);
        Ok(leased.into_iter().filter_map(|(robot, trial, _)| Some((robot, trials.remove(&trial)?))).collect())
    }

    async fn queue(&self, task: &str, cell_class: &CellClass, now: i64, usage_window_ms: i64) -> StoreResult<QueueSnapshot> {
        let queued: Vec<QueuedTrial> = sql(concat!(crate::columns::queued_select!(), "ORDER BY t.submission_id, t.position"))
            .bind(cell_class.as_str())
            .bind(format!(",{task},"))
            .fetch_all(&self.db)
            .await?;
        let usage = usage_since(&mut &self.db, now - usage_window_ms).await?;
        let running: i64 = sql("SELECT COUNT(*) FROM trials t JOIN submissions s ON s.id = t.submission_id \
             WHERE t.state = 'running' AND s.task = $1 AND s.cell_class = $2")
        .bind(task)
        .bind(cell_class.as_str())
        .scalar(&self.db)
        .await?;
        let recent_trial_ms: Vec<i64> =
            sql("SELECT t.finished_at - t.started_at FROM trials t JOIN submissions s ON s.id = t.submission_id \
             WHERE t.state IN ('finished', 'failed') AND s.task = $1 AND s.cell_class = $2 \
             AND t.started_at IS NOT NULL AND t.finished_at >= t.started_at ORDER BY t.finished_at DESC LIMIT $3")
            .bind(task)
            .bind(cell_class.as_str())
            .bind(crate::queue::RECENT_TRIALS)
            .scalars(&self.db)
            .await?;
        Ok(QueueSnapshot { queued, usage, running, recent_trial_ms })
    }

    async fn renew_leases(&self, robot_id: i64, now: i64, lease_ms: i64) -> StoreResult<u64> {
        Ok(sql("UPDATE trials SET lease_expires_at = $1 WHERE robot_id = $2 AND state = 'running'")
            .bind(now + lease_ms)
            .bind(robot_id)
            .execute(&self.db)
            .await?)
    }

    async fn extend_leases_to(&self, now: i64, lease_ms: i64) -> StoreResult<u64> {
        Ok(sql("UPDATE trials SET lease_expires_at = $1 WHERE state = 'running' AND lease_expires_at < $1")
            .bind(now + lease_ms)
            .execute(&self.db)
            .await?)
    }

    async fn finish_trial(
        &self,
        robot_id: i64,
        trial_id: i64,
        lease_id: &str,
        outcome: TrialOutcome,
        provenance: Option<&TrialProvenance>,
        max_attempts: i64,
        now: i64,
    ) -> StoreResult<bool> {
        let mut tx = self.db.begin_write().await?;
        let held: Option<(i64, i64)> =
            sql("SELECT submission_id, attempts FROM trials WHERE id = $1 AND lease_id = $2 AND robot_id = $3 AND state = 'running'")
                .bind(trial_id)
                .bind(lease_id)
                .bind(robot_id)
                .fetch_optional(&mut tx)
                .await?;
        let Some((submission_id, attempts)) = held else {
            let holder: Option<Option<i64>> = sql("SELECT robot_id FROM trials WHERE id = $1 AND lease_id = $2 AND state = 'running'")
                .bind(trial_id)
                .bind(lease_id)
                .scalar_optional(&mut tx)
                .await?;
            return match holder {
                Some(_) => Err(StoreError::LeaseHeldByAnother { trial_id }),
                None => Ok(false),
            };
        };
        let scored = !matches!(outcome, TrialOutcome::RobotFault { .. } | TrialOutcome::PolicyUnreachable { .. });
        if scored {
            // The policy was reached: a pause counts failed starts in a row.
            sql("UPDATE submissions SET failed_starts = 0 WHERE id = $1 AND failed_starts > 0")
                .bind(submission_id)
                .execute(&mut tx)
                .await?;
        }
        match outcome {
            TrialOutcome::Finished { reward_g, success, duration_ms, inference_ms, episode_id, stop } => {
                // A stopped trial is never a success, whatever the cell said.
                let success = if stop.is_some() { Some(false) } else { success };
                let (cause, detail) = match &stop {
                    Some((c, d)) => (Some(c.as_str()), d.as_str()),
                    None => (None, ""),
                };
                sql("UPDATE trials SET state = 'finished', reward_g = $1, success = $2, duration_ms = $3, \
                     inference_ms = $4, episode_id = $5, finished_at = $6, lease_id = NULL, lease_expires_at = NULL, \
                     cause = $8, error = $9 WHERE id = $7")
                .bind(reward_g)
                .bind(success)
                .bind(duration_ms)
                .bind(inference_ms)
                .bind(episode_id)
                .bind(now)
                .bind(trial_id)
                .bind(cause)
                .bind(detail)
                .execute(&mut tx)
                .await?;
            }
            TrialOutcome::PolicyFailed { error, episode_id, cause, .. } => {
                sql("UPDATE trials SET state = 'failed', reward_g = 0, success = FALSE, error = $1, episode_id = $2, \
                     finished_at = $3, lease_id = NULL, lease_expires_at = NULL, cause = $5 WHERE id = $4")
                .bind(error)
                .bind(episode_id)
                .bind(now)
                .bind(trial_id)
                .bind(cause.as_str())
                .execute(&mut tx)
                .await?;
            }
            TrialOutcome::RobotFault { error } => {
                let state = if attempts >= max_attempts { "robot_fault" } else { "queued" };
                sql("UPDATE trials SET state = $1, error = $2, robot_id = NULL, lease_id = NULL, lease_expires_at = NULL, \
                     finished_at = CASE WHEN $1 = 'robot_fault' THEN $3 ELSE NULL END WHERE id = $4")
                .bind(state)
                .bind(error)
                .bind(now)
                .bind(trial_id)
                .execute(&mut tx)
                .await?;
            }
            TrialOutcome::PolicyUnreachable { error, pause_after } => {
                sql("UPDATE trials SET state = 'queued', error = $1, robot_id = NULL, lease_id = NULL, lease_expires_at = NULL, \
                     attempts = attempts - 1 WHERE id = $2")
                .bind(&error)
                .bind(trial_id)
                .execute(&mut tx)
                .await?;
                sql("UPDATE submissions SET failed_starts = failed_starts + 1, \
                     paused = CASE WHEN failed_starts + 1 >= $1 THEN 'policy_unreachable' ELSE paused END, \
                     paused_detail = CASE WHEN failed_starts + 1 >= $1 THEN $2 ELSE paused_detail END WHERE id = $3")
                .bind(pause_after)
                .bind(&error)
                .bind(submission_id)
                .execute(&mut tx)
                .await?;
            }
        }
        if let Some(p) = provenance.filter(|_| scored) {
            insert_provenance(&mut tx, trial_id, p).await?;
        }
        if scored {
            mark_if_quarantined(&mut tx, robot_id, trial_id).await?;
        }
        settle_submission(&mut tx, submission_id, now).await?;
        tx.commit().await?;
        Ok(true)
    }

    async fn unjudged_reruns(&self, limit: i64) -> StoreResult<Vec<Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::submission_columns!(),
            " FROM submissions WHERE rerun_of IS NOT NULL AND state = 'finished' AND rerun_verdict IS NULL ORDER BY finished_at, id LIMIT $1"
        ))
        .bind(limit)
        .fetch_all(&self.db)
        .await?)
    }

    async fn judge_rerun(&self, id: i64, verdict: portal_protocol::api::RerunVerdict, detail: &str) -> StoreResult<bool> {
        let changed = sql("UPDATE submissions SET rerun_verdict = $1, rerun_detail = $2 \
             WHERE id = $3 AND rerun_of IS NOT NULL AND rerun_verdict IS NULL")
        .bind(verdict.as_str())
        .bind(detail)
        .bind(id)
        .execute(&self.db)
        .await?;
        Ok(changed == 1)
    }

    async fn reevaluate(&self, id: i64, actor: AuditActor, now: i64) -> StoreResult<Submission> {
        let mut tx = self.db.begin_write().await?;
        let copied = sql(concat!(
            "INSERT INTO submissions (user_id, task, cell_class, name, method, representation, description, paper_url, code_url, \
             anonymous, baseline, state, priority, package_key, package_sha256, package_bytes, manifest, inference_ms, created_at, \
             offline_mse, offline_episodes, offline_queries, offline_set, visibility, reevaluation_of, max_sessions) \
             SELECT user_id, task, cell_class, name, method, representation, description, paper_url, code_url, \
             anonymous, baseline, 'queued', 1, package_key, package_sha256, package_bytes, manifest, inference_ms, $1, \
             offline_mse, offline_episodes, offline_queries, offline_set, visibility, id, max_sessions FROM submissions WHERE id = $2 \
             RETURNING ",
            crate::columns::submission_columns!()
        ))
        .bind(now)
        .bind(id)
        .fetch_optional(&mut tx)
        .await;
        let copy: Submission = match copied {
            Ok(Some(copy)) => copy,
            Ok(None) => return Err(StoreError::NotFound("submission")),
            Err(e) if crate::error::is_unique_violation(&e) => {
                return Err(StoreError::Conflict(format!("submission #{id} was re-evaluated already")));
            }
            Err(e) => return Err(e.into()),
        };
        let grid: Vec<(i64, i64)> =
            sql("SELECT id, position FROM trial_conditions WHERE task = $1 ORDER BY position").bind(&copy.task).fetch_all(&mut tx).await?;
        for rows in grid.chunks(TRIAL_ROWS_PER_INSERT) {
            sql(sqlx::AssertSqlSafe(insert_trials_sql(rows.len())))
                .bind(copy.id)
                .bind_all(rows.iter().flat_map(|&(c, p)| [c, p]))
                .execute(&mut tx)
                .await?;
        }
        audit_insert(&mut tx, actor, "submission.reevaluate", &format!("submission #{id}"), &format!("as #{}", copy.id), now).await?;
        tx.commit().await?;
        Ok(copy)
    }

    async fn reevaluation_of(&self, id: i64) -> StoreResult<Option<Submission>> {
        Ok(sql(concat!("SELECT ", crate::columns::submission_columns!(), " FROM submissions WHERE reevaluation_of = $1"))
            .bind(id)
            .fetch_optional(&self.db)
            .await?)
    }

    async fn reruns_of(&self, id: i64) -> StoreResult<Vec<Submission>> {
        Ok(sql(concat!("SELECT ", crate::columns::submission_columns!(), " FROM submissions WHERE rerun_of = $1 ORDER BY id DESC"))
            .bind(id)
            .fetch_all(&self.db)
            .await?)
    }

    async fn trial_provenance(&self, submission_id: i64) -> StoreResult<HashMap<i64, TrialProvenance>> {
        let rows: Vec<ProvenanceRow> = sql(concat!(
            "SELECT ",
            provenance_columns!(),
            " FROM trial_provenance WHERE trial_id IN (SELECT id FROM trials WHERE submission_id = $1)"
        ))
        .bind(submission_id)
        .fetch_all(&self.db)
        .await?;
        Ok(rows.into_iter().map(ProvenanceRow::into_record).collect())
    }

    async fn expire_leases(&self, now: i64, max_attempts: i64) -> StoreResult<Vec<i64>> {
        // Almost every scheduling round finds none: looking first keeps those rounds off
        // SQLite's write lock, which every lease and result queues for. What expired is read
        // again under the lock.
        let any: Option<i64> = sql("SELECT id FROM trials WHERE state = 'running' AND lease_expires_at < $1 LIMIT 1")
            .bind(now)
            .scalar_optional(&self.db)
            .await?;
        if any.is_none() {
            return Ok(Vec::new());
        }
        let mut tx = self.db.begin_write().await?;
        let expired: Vec<(i64, i64, i64)> =
            sql("SELECT id, submission_id, attempts FROM trials WHERE state = 'running' AND lease_expires_at < $1")
                .bind(now)
                .fetch_all(&mut tx)
                .await?;
        for (id, submission_id, attempts) in &expired {
            let state = if *attempts >= max_attempts { "robot_fault" } else { "queued" };
            sql("UPDATE trials SET state = $1, error = 'the robot stopped reporting (lease expired)', robot_id = NULL, \
                 lease_id = NULL, lease_expires_at = NULL, finished_at = CASE WHEN $1 = 'robot_fault' THEN $2 ELSE NULL END \
                 WHERE id = $3")
            .bind(state)
            .bind(now)
            .bind(id)
            .execute(&mut tx)
            .await?;
            settle_submission(&mut tx, *submission_id, now).await?;
        }
        tx.commit().await?;
        Ok(expired.into_iter().map(|(id, _, _)| id).collect())
    }

    async fn cancel_submission(&self, id: i64, actor: AuditActor) -> StoreResult<(Submission, Vec<i64>)> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let sub: Submission = sql(concat!("SELECT ", crate::columns::submission_columns!(), " FROM submissions WHERE id = $1"))
            .bind(id)
            .fetch_optional(&mut tx)
            .await?
            .ok_or(StoreError::NotFound("submission"))?;
        if !sub.is_active() {
            return Err(StoreError::WrongState {
                what: "submission",
                state: sub.state.to_string(),
                allowed: "queued or running",
                action: "cancelled",
            });
        }
        let robots: Vec<i64> = sql("SELECT robot_id FROM trials WHERE submission_id = $1 AND state = 'running' AND robot_id IS NOT NULL")
            .bind(id)
            .scalars(&mut tx)
            .await?;
        sql("UPDATE trials SET state = 'cancelled', lease_id = NULL, lease_expires_at = NULL, finished_at = $1 \
             WHERE submission_id = $2 AND state IN ('queued', 'running')")
        .bind(now)
        .bind(id)
        .execute(&mut tx)
        .await?;
        let sub: Submission = sql(concat!(
            "UPDATE submissions SET state = 'cancelled', finished_at = $1 WHERE id = $2 RETURNING ",
            crate::columns::submission_columns!()
        ))
        .bind(now)
        .bind(id)
        .fetch_one(&mut tx)
        .await?;
        sql("DELETE FROM submission_secrets WHERE submission_id = $1").bind(id).execute(&mut tx).await?;
        audit_insert(&mut tx, actor, "submission.cancel", &format!("submission #{id}"), "", now).await?;
        tx.commit().await?;
        Ok((sub, robots))
    }

    async fn queue_overview(&self, since: i64) -> StoreResult<QueueOverview> {
        let (queued, running, oldest): (i64, i64, Option<i64>) = sql("SELECT \
             (SELECT COUNT(*) FROM trials t JOIN submissions s ON s.id = t.submission_id \
               WHERE t.state = 'queued' AND s.state IN ('queued', 'running')), \
             (SELECT COUNT(*) FROM trials WHERE state = 'running'), \
             (SELECT MIN(s.created_at) FROM submissions s WHERE s.state IN ('queued', 'running') \
               AND EXISTS (SELECT 1 FROM trials t WHERE t.submission_id = s.id AND t.state = 'queued'))")
        .fetch_one(&self.db)
        .await?;
        let (failed, faults): (i64, i64) = sql("SELECT \
             (SELECT COUNT(*) FROM trials WHERE state = 'failed' AND finished_at >= $1), \
             (SELECT COUNT(*) FROM trials WHERE state = 'robot_fault' AND finished_at >= $1)")
        .bind(since)
        .fetch_one(&self.db)
        .await?;
        Ok(QueueOverview { queued, running, oldest_queued_since: oldest, policy_failures: failed, robot_faults: faults })
    }

    async fn submissions_page(&self, f: &SubmissionFilter) -> StoreResult<Vec<Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::submission_columns!(),
            " FROM submissions \
             WHERE ($1 = 0 OR state IN ('queued', 'running', 'validating')) AND ($2 IS NULL OR task = $2) \
               AND ($3 IS NULL OR user_id = $3) AND ($4 IS NULL OR id < $4) \
             ORDER BY id DESC LIMIT $5"
        ))
        .bind(i64::from(f.active))
        .bind(&f.task)
        .bind(f.user_id)
        .bind(f.before)
        .bind(f.limit)
        .fetch_all(&self.db)
        .await?)
    }

    async fn trials_of_episodes(&self, episode_ids: &[String]) -> StoreResult<Vec<(String, i64, i64)>> {
        if episode_ids.is_empty() {
            return Ok(Vec::new());
        }
        // Placeholders only: the ids themselves are bound.
        let text = format!("SELECT episode_id, id, submission_id FROM trials WHERE episode_id IN ({})", placeholders(1, episode_ids.len()));
        Ok(sql(sqlx::AssertSqlSafe(text)).bind_all(episode_ids).fetch_all(&self.db).await?)
    }

    async fn set_submission_priority(&self, id: i64, priority: i64, actor: AuditActor) -> StoreResult<Submission> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let sub: Submission =
            sql(concat!("UPDATE submissions SET priority = $1 WHERE id = $2 RETURNING ", crate::columns::submission_columns!()))
                .bind(priority)
                .bind(id)
                .fetch_optional(&mut tx)
                .await?
                .ok_or(StoreError::NotFound("submission"))?;
        audit_insert(&mut tx, actor, "submission.priority", &format!("submission #{id}"), &priority.to_string(), now).await?;
        tx.commit().await?;
        Ok(sub)
    }

    async fn withdraw_submission(&self, id: i64, actor: AuditActor, now: i64) -> StoreResult<Submission> {
        let mut tx = self.db.begin_write().await?;
        let withdrawn: Option<Submission> = sql(concat!(
            "UPDATE submissions SET withdrawn_at = $1 \
             WHERE id = $2 AND state = 'finished' AND visibility = 'public' AND withdrawn_at IS NULL RETURNING ",
            crate::columns::submission_columns!()
        ))
        .bind(now)
        .bind(id)
        .fetch_optional(&mut tx)
        .await?;
        let Some(sub) = withdrawn else {
            let found: Option<Submission> =
                sql(concat!("SELECT ", crate::columns::submission_columns!(), " FROM submissions WHERE id = $1"))
                    .bind(id)
                    .fetch_optional(&mut tx)
                    .await?;
            let found = found.ok_or(StoreError::NotFound("submission"))?;
            let state = match (found.withdrawn_at, found.visibility) {
                (Some(_), _) => "already withdrawn".to_owned(),
                (None, EntryVisibility::Private) => "private".to_owned(),
                (None, EntryVisibility::Public) => found.state.to_string(),
            };
            return Err(StoreError::WrongState { what: "submission", state, allowed: "finished public", action: "withdrawn" });
        };
        audit_insert(&mut tx, actor, "submission.withdraw", &format!("submission #{id}"), &sub.name, now).await?;
        tx.commit().await?;
        Ok(sub)
    }

    async fn agent_connected(&self, id: i64, via: &str) -> StoreResult<()> {
        sql("UPDATE submissions SET agent_via = $1 WHERE id = $2").bind(via).bind(id).execute(&self.db).await?;
        Ok(())
    }

    async fn agent_disconnected(&self, id: i64, via: &str) -> StoreResult<()> {
        sql("UPDATE submissions SET agent_via = NULL WHERE id = $1 AND agent_via = $2").bind(id).bind(via).execute(&self.db).await?;
        Ok(())
    }

    async fn set_inference_ms(&self, id: i64, ms: f64) -> StoreResult<()> {
        sql("UPDATE submissions SET inference_ms = $1 WHERE id = $2").bind(ms).bind(id).execute(&self.db).await?;
        Ok(())
    }

    async fn clear_pause(&self, id: i64, reason: portal_protocol::PauseReason) -> StoreResult<bool> {
        let n = sql("UPDATE submissions SET paused = NULL, paused_detail = '', failed_starts = 0 WHERE id = $1 AND paused = $2")
            .bind(id)
            .bind(reason.as_str())
            .execute(&self.db)
            .await?;
        Ok(n == 1)
    }

    async fn note_pause(&self, id: i64, reason: portal_protocol::PauseReason, detail: &str) -> StoreResult<()> {
        sql("UPDATE submissions SET paused_detail = $1 WHERE id = $2 AND paused = $3")
            .bind(detail)
            .bind(id)
            .bind(reason.as_str())
            .execute(&self.db)
            .await?;
        Ok(())
    }

    async fn submission_secret(&self, id: i64) -> StoreResult<Option<SealedSecret>> {
        Ok(sql("SELECT nonce, sealed FROM submission_secrets WHERE submission_id = $1").bind(id).fetch_optional(&self.db).await?)
    }

    async fn resume_submission(&self, id: i64, actor: AuditActor, now: i64) -> StoreResult<Submission> {
        let mut tx = self.db.begin_write().await?;
        let resumed: Option<Submission> = sql(concat!(
            "UPDATE submissions SET paused = NULL, paused_detail = '', failed_starts = 0 WHERE id = $1 AND paused = 'policy_unreachable' RETURNING ",
            crate::columns::submission_columns!()
        ))
        .bind(id)
        .fetch_optional(&mut tx)
        .await?;
        let Some(sub) = resumed else {
            let state: Option<String> = sql("SELECT state FROM submissions WHERE id = $1").bind(id).scalar_optional(&mut tx).await?;
            let state = state.ok_or(StoreError::NotFound("submission"))?;
            return Err(StoreError::WrongState {
                what: "submission",
                state,
                allowed: "paused because its policy was unreachable",
                action: "resumed",
            });
        };
        audit_insert(&mut tx, actor, "submission.resume", &format!("submission #{id}"), &sub.name, now).await?;
        tx.commit().await?;
        Ok(sub)
    }

    async fn requeue_trial(&self, id: i64, actor: AuditActor) -> StoreResult<Trial> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let found: Option<(i64, String)> =
            sql("SELECT submission_id, state FROM trials WHERE id = $1").bind(id).fetch_optional(&mut tx).await?;
        let (submission_id, state) = found.ok_or(StoreError::NotFound("trial"))?;
        if !state.parse::<portal_protocol::TrialState>().is_ok_and(portal_protocol::TrialState::can_requeue) {
            return Err(StoreError::WrongState {
                what: "trial",
                state: state.to_string(),
                allowed: "finished, failed, faulted or stopped by an admin",
                action: "re-queued",
            });
        }
        sql("UPDATE trials SET state = 'queued', attempts = 0, robot_id = NULL, reward_g = NULL, success = NULL, \
             duration_ms = NULL, inference_ms = NULL, episode_id = NULL, error = '', cause = NULL, started_at = NULL, finished_at = NULL, \
             reverify = NULL, reverify_canary_id = NULL WHERE id = $1")
        .bind(id)
        .execute(&mut tx)
        .await?;
        sql("UPDATE submissions SET state = 'running', finished_at = NULL WHERE id = $1 AND state IN ('finished', 'failed')")
            .bind(submission_id)
            .execute(&mut tx)
            .await?;
        audit_insert(&mut tx, actor, "trial.requeue", &format!("trial #{id} of submission #{submission_id}"), "", now).await?;
        let trial = trial_by_id(&mut tx, id).await?;
        tx.commit().await?;
        Ok(trial)
    }

    async fn stop_running_trial(&self, robot_id: i64, actor: AuditActor, reason: &str, now: i64) -> StoreResult<Option<Trial>> {
        let mut tx = self.db.begin_write().await?;
        let running: Option<(i64, i64)> =
            sql("SELECT id, submission_id FROM trials WHERE robot_id = $1 AND state = 'running' ORDER BY id LIMIT 1")
                .bind(robot_id)
                .fetch_optional(&mut tx)
                .await?;
        let Some((id, submission_id)) = running else { return Ok(None) };
        sql("UPDATE trials SET state = 'stopped_by_admin', error = $1, lease_id = NULL, lease_expires_at = NULL, finished_at = $2 \
             WHERE id = $3")
        .bind(reason)
        .bind(now)
        .bind(id)
        .execute(&mut tx)
        .await?;
        settle_submission(&mut tx, submission_id, now).await?;
        audit_insert(&mut tx, actor, "trial.estop", &format!("trial #{id} of submission #{submission_id}"), reason, now).await?;
        let trial = trial_by_id(&mut tx, id).await?;
        tx.commit().await?;
        Ok(Some(trial))
    }

    async fn ensure_board(&self, task: &str, cell_class: &CellClass) -> StoreResult<()> {
        sql("INSERT INTO boards (task, cell_class, opened_by, opened_at) VALUES ($1, $2, NULL, $3) \
             ON CONFLICT (task, cell_class) DO NOTHING")
        .bind(task)
        .bind(cell_class.as_str())
        .bind(crate::now_millis())
        .execute(&self.db)
        .await?;
        Ok(())
    }

    async fn open_board(&self, task: &str, cell_class: &CellClass, actor: AuditActor) -> StoreResult<Board> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let inserted = sql("INSERT INTO boards (task, cell_class, opened_by, opened_at) VALUES ($1, $2, $3, $4) \
             ON CONFLICT (task, cell_class) DO NOTHING")
        .bind(task)
        .bind(cell_class.as_str())
        .bind(actor.0)
        .bind(now)
        .execute(&mut tx)
        .await?;
        if inserted == 1 {
            audit_insert(&mut tx, actor, "board.open", &format!("board {task}/{cell_class}"), "", now).await?;
        }
        let board: Board = sql(concat!("SELECT ", crate::columns::board_columns!(), " FROM boards WHERE task = $1 AND cell_class = $2"))
            .bind(task)
            .bind(cell_class.as_str())
            .fetch_one(&mut tx)
            .await?;
        tx.commit().await?;
        Ok(board)
    }

    async fn boards(&self) -> StoreResult<Vec<Board>> {
        Ok(sql(concat!("SELECT ", crate::columns::board_columns!(), " FROM boards ORDER BY task, cell_class")).fetch_all(&self.db).await?)
    }

    async fn baselines(&self, task: &str, cell_class: &CellClass) -> StoreResult<Vec<Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::submission_columns!(),
            " FROM submissions \
             WHERE task = $1 AND cell_class = $2 AND baseline IS NOT NULL AND rerun_of IS NULL AND canary_robot_id IS NULL ORDER BY id"
        ))
        .bind(task)
        .bind(cell_class.as_str())
        .fetch_all(&self.db)
        .await?)
    }
}

/// Writes (or replaces) the record of what produced trial `trial_id`'s result.
async fn insert_provenance(tx: &mut Tx, trial_id: i64, p: &TrialProvenance) -> StoreResult<()> {
    let (name, version) = match &p.software {
        CellSoftware::Simulator { name, version, .. } | CellSoftware::Driver { name, version, .. } => (name, version),
    };
    let calibration = match &p.software {
        CellSoftware::Driver { calibration, .. } => Some(calibration.as_str()),
        CellSoftware::Simulator { .. } => None,
    };
    sql(concat!(
        "INSERT INTO trial_provenance (",
        provenance_columns!(),
        ") VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18) \
         ON CONFLICT (trial_id) DO UPDATE SET episode_id = excluded.episode_id, robot_id = excluded.robot_id, \
         robot_name = excluded.robot_name, cell_class = excluded.cell_class, software_kind = excluded.software_kind, \
         software_name = excluded.software_name, software_version = excluded.software_version, \
         physics_fingerprint = excluded.physics_fingerprint, calibration = excluded.calibration, \
         worker_version = excluded.worker_version, worker_commit = excluded.worker_commit, \
         server_version = excluded.server_version, server_commit = excluded.server_commit, \
         grid_version = excluded.grid_version, seed = excluded.seed, policy = excluded.policy, recorded_at = excluded.recorded_at"
    ))
    .bind(trial_id)
    .bind(&p.episode_id)
    .bind(p.robot_id)
    .bind(&p.robot)
    .bind(&p.cell_class)
    .bind(p.software.kind().as_str())
    .bind(name)
    .bind(version)
    .bind(p.software.fingerprint())
    .bind(calibration)
    .bind(&p.worker.version)
    .bind(&p.worker.commit)
    .bind(&p.server.version)
    .bind(&p.server.commit)
    .bind(i64::from(p.grid_version))
    .bind(p.seed)
    .bind(&p.policy)
    .bind(p.recorded_at)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// A trial leased before its cell's canary block failed and finished after the verdict is as
/// suspect as those the verdict marked: it is marked too, against that block.
async fn mark_if_quarantined(tx: &mut Tx, robot_id: i64, trial_id: i64) -> StoreResult<()> {
    let failed: Option<i64> = sql("SELECT k.id FROM canaries k JOIN robots r ON r.id = k.robot_id \
         WHERE k.robot_id = $1 AND r.hold = $2 AND k.state = $3 AND NOT EXISTS \
         (SELECT 1 FROM canaries l WHERE l.robot_id = k.robot_id AND l.id > k.id AND l.state = $4) \
         ORDER BY k.id DESC LIMIT 1")
    .bind(robot_id)
    .bind(Hold::Quarantined.as_str())
    .bind(CanaryState::Failed.as_str())
    .bind(CanaryState::Passed.as_str())
    .scalar_optional(&mut *tx)
    .await?;
    let Some(canary) = failed else { return Ok(()) };
    let marked = sql("UPDATE trials SET reverify = $1, reverify_canary_id = $2 WHERE id = $3 AND reverify IS NULL \
         AND submission_id IN (SELECT id FROM submissions WHERE canary_robot_id IS NULL)")
    .bind(Reverify::Needed.as_str())
    .bind(canary)
    .bind(trial_id)
    .execute(&mut *tx)
    .await?;
    if marked > 0 {
        sql("UPDATE canaries SET marked = marked + 1 WHERE id = $1").bind(canary).execute(&mut *tx).await?;
    }
    Ok(())
}

/// A submission whose trials have all ended is finished (or failed, when every trial
/// was a robot fault); one with trials left keeps running.
pub(crate) async fn settle_submission(conn: &mut Tx, submission_id: i64, now: i64) -> StoreResult<()> {
    let lock = format!("SELECT id FROM submissions WHERE id = $1{}", conn.dialect().row_lock);
    sql(sqlx::AssertSqlSafe(lock)).bind(submission_id).execute(&mut *conn).await?;
    let (open, faulted, total): (i64, i64, i64) = sql("SELECT \
           COALESCE(SUM(CASE WHEN state IN ('queued', 'running') THEN 1 ELSE 0 END), 0), \
           COALESCE(SUM(CASE WHEN state = 'robot_fault' THEN 1 ELSE 0 END), 0), \
           COUNT(*) \
         FROM trials WHERE submission_id = $1")
    .bind(submission_id)
    .fetch_one(&mut *conn)
    .await?;
    if open == 0 {
        let state = if faulted == total { "failed" } else { "finished" };
        // Its board is the physics its counted trials ran under (`docs/leaderboard.md`);
        // 'mixed' is `MIXED_PHYSICS`.
        sql("UPDATE submissions SET state = $1, finished_at = $2, physics = (\
               SELECT CASE WHEN COUNT(DISTINCT p.physics_fingerprint) > 1 THEN 'mixed' ELSE MIN(p.physics_fingerprint) END \
               FROM trial_provenance p JOIN trials t ON t.id = p.trial_id \
               WHERE t.submission_id = $3 AND t.state IN ('finished', 'failed')) \
             WHERE id = $3 AND state IN ('queued', 'running')")
        .bind(state)
        .bind(now)
        .bind(submission_id)
        .execute(&mut *conn)
        .await?;
        // An ended submission's API key is of no more use: it is not kept.
        sql("DELETE FROM submission_secrets WHERE submission_id = $1").bind(submission_id).execute(&mut *conn).await?;
    }
    Ok(())
}

impl SqlStore {
    /// Keeps a round's heads for the next round, once what it leased is committed.
    fn keep_heads(&self, boards: HashMap<heads::Board, heads::BoardHeads>) {
        self.heads.lock().unwrap_or_else(|p| p.into_inner()).extend(boards);
    }
}

/// Trials each user started since `since` (fair share's usage).
pub(crate) async fn usage_since(conn: &mut impl Exec, since: i64) -> StoreResult<Usage> {
    // The owner kept on the trial when it was leased (migration 0032): the window's trials
    // alone, from `trials_started_user`.
    let rows: Vec<(i64, i64)> = sql("SELECT user_id, COUNT(*) FROM trials WHERE started_at > $1 AND user_id IS NOT NULL GROUP BY user_id")
        .bind(since)
        .fetch_all(&mut *conn)
        .await?;
    Ok(rows.into_iter().collect())
}

pub(crate) async fn trial_by_id(conn: &mut impl Exec, id: i64) -> StoreResult<Trial> {
    Ok(sql(concat!(crate::columns::trial_select!(), "WHERE t.id = $1")).bind(id).fetch_one(&mut *conn).await?)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_grid_is_queued_with_one_submission_parameter_and_two_per_trial() {
        assert_eq!(
            super::insert_trials_sql(3),
            "INSERT INTO trials (submission_id, condition_id, position, state) VALUES \
             ($1, $2, $3, 'queued'), ($1, $4, $5, 'queued'), ($1, $6, $7, 'queued')"
        );
    }
}
