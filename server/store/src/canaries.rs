//! Canary runs: blocks of a frozen reference policy each robot runs on fixed conditions, their
//! verdicts, and the re-verification marks a failed block puts on the robot's recent trials.

use async_trait::async_trait;
use portal_protocol::api::{CanaryState, Reverify};

use crate::accounts::audit_insert;
use crate::db::{Tx, placeholders, sql};
use crate::robots::event_insert;
use crate::{AuditActor, Canary, CanaryInputs, CanaryPolicy, CanaryVerdict, NewCanary, SqlStore, StoreError, StoreResult, Trial};

/// A canary block's trials are leased before everything else queued for its robot.
pub const CANARY_PRIORITY: i64 = 2;

const CANARY_COLUMNS: &str = "id, robot_id, submission_id, reason, policy, state, method, trials, successes, mean_reward_g, \
     detail, marked, created_at, judged_at";

#[async_trait]
pub trait CanaryStore: Send + Sync {
    /// Schedules a block in one transaction: a private submission of the built-in controller
    /// with one trial per grid position in `new.positions`, leased only to its robot at
    /// [`CANARY_PRIORITY`], and its canary row. `None` when the robot already has a running
    /// block (another server scheduled it first); nothing is written then.
    async fn start_canary(&self, new: NewCanary, now: i64) -> StoreResult<Option<Canary>>;
    /// A robot's blocks, newest first.
    async fn canaries(&self, robot_id: i64, limit: i64) -> StoreResult<Vec<Canary>>;
    /// Every robot's newest block.
    async fn latest_canaries(&self) -> StoreResult<Vec<Canary>>;
    async fn canary_inputs(&self, robot_id: i64) -> StoreResult<CanaryInputs>;
    /// Running blocks whose submission has ended (finished, failed or cancelled), oldest first.
    async fn ended_canaries(&self, limit: i64) -> StoreResult<Vec<Canary>>;
    /// Records a block's verdict, once: how many trials it marked, or `None` when it was
    /// judged already (by another server) and nothing changes. A failed block, in the same transaction, quarantines its
    /// robot and marks `needed` every trial of other submissions the robot finished since its
    /// last passed block ended (all of them when it never passed one).
    async fn judge_canary(&self, id: i64, verdict: &CanaryVerdict, now: i64) -> StoreResult<Option<i64>>;
    /// The robot's trials marked `needed`, oldest first.
    async fn reverify_trials(&self, robot_id: i64) -> StoreResult<Vec<Trial>>;
    /// Clears the robot's `needed` marks, or those of `trials` among them (audited): the
    /// results stand. Returns how many.
    async fn clear_reverify(&self, robot_id: i64, trials: Option<&[i64]>, actor: AuditActor) -> StoreResult<u64>;
}

async fn canary_by_id(tx: &mut Tx, id: i64) -> StoreResult<Canary> {
    Ok(sql(sqlx::AssertSqlSafe(format!("SELECT {CANARY_COLUMNS} FROM canaries WHERE id = $1"))).bind(id).fetch_one(&mut *tx).await?)
}

#[async_trait]
impl CanaryStore for SqlStore {
    async fn start_canary(&self, new: NewCanary, now: i64) -> StoreResult<Option<Canary>> {
        if new.positions.is_empty() {
            return Err(StoreError::Conflict("a canary block needs at least one grid position".into()));
        }
        let mut tx = self.db.begin_write().await?;
        let running: Option<i64> =
            sql("SELECT id FROM canaries WHERE robot_id = $1 AND state = 'running'").bind(new.robot_id).scalar_optional(&mut tx).await?;
        if running.is_some() {
            return Ok(None);
        }
        let text = format!(
            "SELECT id, position FROM trial_conditions WHERE task = $1 AND position IN ({}) ORDER BY position",
            placeholders(2, new.positions.len())
        );
        let grid: Vec<(i64, i64)> = sql(sqlx::AssertSqlSafe(text)).bind(&new.task).bind_all(&new.positions).fetch_all(&mut tx).await?;
        if grid.len() != new.positions.len() {
            return Err(StoreError::NoTrialGrid { task: new.task.clone() });
        }
        let (baseline, key, sha256, bytes, manifest) = match &new.policy {
            CanaryPolicy::Builtin(c) => (Some(c.as_str()), None, "", 0, "{}"),
            CanaryPolicy::Package { key, sha256, bytes, manifest } => {
                (None, Some(key.as_str()), sha256.as_str(), *bytes, manifest.as_str())
            }
        };
        let submission_id: i64 =
            sql("INSERT INTO submissions (user_id, task, name, method, representation, description, paper_url, code_url, \
             anonymous, baseline, state, package_key, package_sha256, package_bytes, manifest, created_at, cell_class, visibility, \
             priority, canary_robot_id) \
             VALUES ($1, $2, $3, 'canary', '', 'A canary block: the frozen reference policy on fixed conditions.', '', '', \
             FALSE, $4, 'queued', $5, $6, $7, $8, $9, $10, 'private', $11, $12) RETURNING id")
            .bind(new.user_id)
            .bind(&new.task)
            .bind(&new.name)
            .bind(baseline)
            .bind(key)
            .bind(sha256)
            .bind(bytes)
            .bind(manifest)
            .bind(now)
            .bind(new.cell_class.as_str())
            .bind(CANARY_PRIORITY)
            .bind(new.robot_id)
            .scalar(&mut tx)
            .await?;
        for (condition_id, position) in grid {
            sql("INSERT INTO trials (submission_id, condition_id, position, state) VALUES ($1, $2, $3, 'queued')")
                .bind(submission_id)
                .bind(condition_id)
                .bind(position)
                .execute(&mut tx)
                .await?;
        }
        // The partial unique index is what keeps two servers racing on PostgreSQL to one block.
        let inserted: Option<i64> = match sql("INSERT INTO canaries (robot_id, submission_id, reason, policy, state, created_at) \
             VALUES ($1, $2, $3, $4, 'running', $5) RETURNING id")
        .bind(new.robot_id)
        .bind(submission_id)
        .bind(new.reason.as_str())
        .bind(new.policy.label())
        .bind(now)
        .scalar(&mut tx)
        .await
        {
            Ok(id) => Some(id),
            Err(e) if crate::error::is_unique_violation(&e) => None,
            Err(e) => return Err(e.into()),
        };
        let Some(id) = inserted else { return Ok(None) };
        event_insert(&mut tx, new.robot_id, "canary_scheduled", &format!("canary block #{id} ({}): {}", new.reason, new.name), now).await?;
        let canary = canary_by_id(&mut tx, id).await?;
        tx.commit().await?;
        Ok(Some(canary))
    }

    async fn canaries(&self, robot_id: i64, limit: i64) -> StoreResult<Vec<Canary>> {
        let text = format!("SELECT {CANARY_COLUMNS} FROM canaries WHERE robot_id = $1 ORDER BY id DESC LIMIT $2");
        Ok(sql(sqlx::AssertSqlSafe(text)).bind(robot_id).bind(limit.clamp(1, 1000)).fetch_all(&self.db).await?)
    }

    async fn latest_canaries(&self) -> StoreResult<Vec<Canary>> {
        let text =
            format!("SELECT {CANARY_COLUMNS} FROM canaries WHERE id IN (SELECT MAX(id) FROM canaries GROUP BY robot_id) ORDER BY robot_id");
        Ok(sql(sqlx::AssertSqlSafe(text)).fetch_all(&self.db).await?)
    }

    async fn canary_inputs(&self, robot_id: i64) -> StoreResult<CanaryInputs> {
        let text = format!("SELECT {CANARY_COLUMNS} FROM canaries WHERE robot_id = $1 ORDER BY id DESC LIMIT 1");
        let last: Option<Canary> = sql(sqlx::AssertSqlSafe(text)).bind(robot_id).fetch_optional(&self.db).await?;
        let since = last.as_ref().map_or(0, |c| c.created_at);
        let trials_since: i64 = sql("SELECT COUNT(*) FROM trials t JOIN submissions s ON s.id = t.submission_id \
             WHERE t.robot_id = $1 AND t.state IN ('finished', 'failed') AND t.finished_at > $2 AND s.canary_robot_id IS NULL")
        .bind(robot_id)
        .bind(since)
        .scalar(&self.db)
        .await?;
        let returned_at: Option<i64> =
            sql("SELECT MAX(created_at) FROM robot_events WHERE robot_id = $1 AND kind IN ('mode_evaluation', 'cleared')")
                .bind(robot_id)
                .scalar(&self.db)
                .await?;
        Ok(CanaryInputs { last, trials_since, returned_at })
    }

    async fn ended_canaries(&self, limit: i64) -> StoreResult<Vec<Canary>> {
        let text = format!(
            "SELECT {} FROM canaries k JOIN submissions s ON s.id = k.submission_id \
             WHERE k.state = 'running' AND s.state NOT IN ('queued', 'running', 'validating') ORDER BY k.id LIMIT $1",
            CANARY_COLUMNS.split(", ").map(|c| format!("k.{c}")).collect::<Vec<_>>().join(", ")
        );
        Ok(sql(sqlx::AssertSqlSafe(text)).bind(limit.clamp(1, 1000)).fetch_all(&self.db).await?)
    }

    async fn judge_canary(&self, id: i64, verdict: &CanaryVerdict, now: i64) -> StoreResult<Option<i64>> {
        let mut tx = self.db.begin_write().await?;
        let judged = sql("UPDATE canaries SET state = $1, method = $2, trials = $3, successes = $4, mean_reward_g = $5, \
             detail = $6, judged_at = $7 WHERE id = $8 AND state = 'running'")
        .bind(verdict.state.as_str())
        .bind(verdict.method.map(|m| m.as_str()))
        .bind(verdict.trials)
        .bind(verdict.successes)
        .bind(verdict.mean_reward_g)
        .bind(&verdict.detail)
        .bind(now)
        .bind(id)
        .execute(&mut tx)
        .await?;
        if judged == 0 {
            return Ok(None);
        }
        let mut marked = 0;
        let canary = canary_by_id(&mut tx, id).await?;
        let robot = canary.robot_id;
        let summary: String = format!("canary block #{id} {}: {}", verdict.state, verdict.detail).chars().take(2000).collect();
        match verdict.state {
            CanaryState::Failed => {
                let since: Option<i64> =
                    sql("SELECT MAX(t.finished_at) FROM trials t JOIN canaries k ON k.submission_id = t.submission_id \
                     WHERE k.robot_id = $1 AND k.state = 'passed' AND k.id < $2")
                    .bind(robot)
                    .bind(id)
                    .scalar(&mut tx)
                    .await?;
                marked = sql("UPDATE trials SET reverify = $1, reverify_canary_id = $2 \
                     WHERE robot_id = $3 AND state IN ('finished', 'failed') AND finished_at > $4 AND reverify IS NULL \
                     AND submission_id IN (SELECT id FROM submissions WHERE canary_robot_id IS NULL)")
                .bind(Reverify::Needed.as_str())
                .bind(id)
                .bind(robot)
                .bind(since.unwrap_or(0))
                .execute(&mut tx)
                .await? as i64;
                sql("UPDATE canaries SET marked = $1 WHERE id = $2").bind(marked).bind(id).execute(&mut tx).await?;
                sql("UPDATE robots SET hold = 'quarantined' WHERE id = $1").bind(robot).execute(&mut tx).await?;
                event_insert(&mut tx, robot, "canary_failed", &summary, now).await?;
                event_insert(
                    &mut tx,
                    robot,
                    "quarantined",
                    &format!("canary block #{id} failed; {marked} trials need re-verification"),
                    now,
                )
                .await?;
            }
            CanaryState::Passed => event_insert(&mut tx, robot, "canary_passed", &summary, now).await?,
            CanaryState::Cancelled | CanaryState::Running => event_insert(&mut tx, robot, "canary_cancelled", &summary, now).await?,
        }
        tx.commit().await?;
        Ok(Some(marked))
    }

    async fn reverify_trials(&self, robot_id: i64) -> StoreResult<Vec<Trial>> {
        Ok(sql(concat!(crate::columns::trial_select!(), "WHERE t.robot_id = $1 AND t.reverify = 'needed' ORDER BY t.finished_at, t.id"))
            .bind(robot_id)
            .fetch_all(&self.db)
            .await?)
    }

    async fn clear_reverify(&self, robot_id: i64, trials: Option<&[i64]>, actor: AuditActor) -> StoreResult<u64> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let only = match trials {
            Some([]) => return Ok(0),
            Some(ids) => format!(" AND id IN ({})", placeholders(4, ids.len())),
            None => String::new(),
        };
        let text = format!("UPDATE trials SET reverify = $1 WHERE robot_id = $2 AND reverify = $3{only}");
        let cleared = sql(sqlx::AssertSqlSafe(text))
            .bind(Reverify::Cleared.as_str())
            .bind(robot_id)
            .bind(Reverify::Needed.as_str())
            .bind_all(trials.unwrap_or_default())
            .execute(&mut tx)
            .await?;
        audit_insert(&mut tx, actor, "robot.reverify.clear", &format!("robot #{robot_id}"), &format!("{cleared} trials kept"), now).await?;
        tx.commit().await?;
        Ok(cleared)
    }
}
