//! Results: what leaderboards are built from, and the offline metric with its private
//! validation sets (recorded by the portal for the purpose, never released).

use async_trait::async_trait;

use crate::db::sql;
use crate::{BoardPhysics, CellClass, Episode, PhysicsBoard, PhysicsBoards, SqlStore, StoreResult, Submission, TrialResult, ValidationSet};

/// The [`BoardPhysics`] condition on `$col`, with its mode and value in parameters `$mode`
/// and `$value` ([`BoardPhysics::params`]).
macro_rules! physics_filter {
    ($col:literal, $mode:literal, $value:literal) => {
        concat!("(", $mode, " = 0 OR (", $mode, " = 1 AND ", $col, " IS NULL) OR (", $mode, " = 2 AND ", $col, " = ", $value, "))")
    };
}

/// Results: what leaderboards are built from, and the offline metric with its validation sets.
#[async_trait]
pub trait ResultStore: Send + Sync {
    /// The board's finished submissions of `physics`, oldest first: the leaderboard's entries;
    /// with `since` (epoch ms), only those finished then or later (a board's update).
    async fn finished_submissions(
        &self,
        task: &str,
        cell_class: &CellClass,
        physics: &BoardPhysics,
        since: Option<i64>,
    ) -> StoreResult<Vec<Submission>>;
    /// Every trial of those submissions, by submission and grid position.
    async fn trial_results(
        &self,
        task: &str,
        cell_class: &CellClass,
        physics: &BoardPhysics,
        since: Option<i64>,
    ) -> StoreResult<Vec<TrialResult>>;
    /// Changes whenever the board does: (finished submissions, latest finish, withdrawn ones).
    async fn leaderboard_version(&self, task: &str, cell_class: &CellClass, physics: &BoardPhysics) -> StoreResult<(i64, i64, i64)>;
    /// The physics of the board's newest trial result and its finished entries by physics.
    async fn physics_boards(&self, task: &str, cell_class: &CellClass) -> StoreResult<PhysicsBoards>;
    /// Records the offline action error of a submission's policy (TOTO §6.4) and the label of
    /// the validation set it was measured on (`None`: it could not be measured on that set).
    async fn set_offline_metric(&self, id: i64, set: &str, mse: Option<f64>, episodes: i64, queries: i64) -> StoreResult<()>;
    /// The task's current (newest) validation set.
    async fn validation_set(&self, task: &str) -> StoreResult<Option<ValidationSet>>;
    /// Freezes a new version of the task's validation set, in one transaction. Conflict when
    /// another server froze the same version first.
    async fn freeze_validation_set(&self, task: &str, episodes: &[(String, String)]) -> StoreResult<ValidationSet>;
    /// The task's expert demonstrations recorded with any of `seeds`, oldest first.
    async fn expert_episodes_with_seeds(&self, task: &str, seeds: &[i64]) -> StoreResult<Vec<Episode>>;
    /// Uploaded submissions of the task whose offline metric was not measured on `set`.
    async fn submissions_to_measure(&self, task: &str, set: &str, limit: i64) -> StoreResult<Vec<Submission>>;
}

#[async_trait]
impl ResultStore for SqlStore {
    async fn finished_submissions(
        &self,
        task: &str,
        cell_class: &CellClass,
        physics: &BoardPhysics,
        since: Option<i64>,
    ) -> StoreResult<Vec<Submission>> {
        let (mode, value) = physics.params();
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::submission_columns!(),
            " FROM submissions \
             WHERE task = $1 AND cell_class = $2 AND state = 'finished' AND rerun_of IS NULL AND canary_robot_id IS NULL AND ($3 IS NULL OR finished_at >= $3) AND ",
            physics_filter!("physics", "$4", "$5"),
            " ORDER BY finished_at, id"
        ))
        .bind(task)
        .bind(cell_class.as_str())
        .bind(since)
        .bind(mode)
        .bind(value)
        .fetch_all(&self.db)
        .await?)
    }

    async fn trial_results(
        &self,
        task: &str,
        cell_class: &CellClass,
        physics: &BoardPhysics,
        since: Option<i64>,
    ) -> StoreResult<Vec<TrialResult>> {
        let (mode, value) = physics.params();
        Ok(sql(concat!(
            "SELECT t.submission_id, t.position, c.split, t.state, t.reward_g, t.success \
             FROM trials t JOIN submissions s ON s.id = t.submission_id JOIN trial_conditions c ON c.id = t.condition_id \
             WHERE s.task = $1 AND s.cell_class = $2 AND s.state = 'finished' AND s.rerun_of IS NULL AND s.canary_robot_id IS NULL \
               AND ($3 IS NULL OR s.finished_at >= $3) AND ",
            physics_filter!("s.physics", "$4", "$5"),
            " ORDER BY t.submission_id, t.position"
        ))
        .bind(task)
        .bind(cell_class.as_str())
        .bind(since)
        .bind(mode)
        .bind(value)
        .fetch_all(&self.db)
        .await?)
    }

    async fn leaderboard_version(&self, task: &str, cell_class: &CellClass, physics: &BoardPhysics) -> StoreResult<(i64, i64, i64)> {
        let (mode, value) = physics.params();
        Ok(sql(concat!(
            "SELECT COUNT(*), COALESCE(MAX(finished_at), 0), COUNT(withdrawn_at) \
             FROM submissions WHERE task = $1 AND cell_class = $2 AND state = 'finished' AND rerun_of IS NULL AND canary_robot_id IS NULL AND ",
            physics_filter!("physics", "$3", "$4")
        ))
        .bind(task)
        .bind(cell_class.as_str())
        .bind(mode)
        .bind(value)
        .fetch_one(&self.db)
        .await?)
    }

    async fn physics_boards(&self, task: &str, cell_class: &CellClass) -> StoreResult<PhysicsBoards> {
        // The newest result first: recorded_at is indexed, and a board's newest is near the end.
        let current: Option<(String, String, String)> = sql("SELECT p.physics_fingerprint, p.software_name, p.software_version \
             FROM trial_provenance p JOIN trials t ON t.id = p.trial_id JOIN submissions s ON s.id = t.submission_id \
             WHERE s.task = $1 AND s.cell_class = $2 AND s.rerun_of IS NULL AND s.canary_robot_id IS NULL AND p.physics_fingerprint IS NOT NULL \
             ORDER BY p.recorded_at DESC, p.trial_id DESC LIMIT 1")
        .bind(task)
        .bind(cell_class.as_str())
        .fetch_optional(&self.db)
        .await?;
        // Each physics' simulator from one trial recorded under it (the fingerprint is indexed).
        let boards: Vec<PhysicsBoard> = sql("SELECT s.physics, COUNT(*) AS entries, \
               (SELECT p.software_name || ' ' || p.software_version FROM trial_provenance p \
                WHERE p.physics_fingerprint = s.physics LIMIT 1) AS simulator \
             FROM submissions s WHERE s.task = $1 AND s.cell_class = $2 AND s.state = 'finished' AND s.rerun_of IS NULL AND s.canary_robot_id IS NULL \
             GROUP BY s.physics ORDER BY MAX(s.finished_at) DESC")
        .bind(task)
        .bind(cell_class.as_str())
        .fetch_all(&self.db)
        .await?;
        Ok(PhysicsBoards { current: current.map(|(p, name, version)| (p, format!("{name} {version}"))), boards })
    }

    async fn set_offline_metric(&self, id: i64, set: &str, mse: Option<f64>, episodes: i64, queries: i64) -> StoreResult<()> {
        sql("UPDATE submissions SET offline_mse = $1, offline_episodes = $2, offline_queries = $3, offline_set = $5 WHERE id = $4")
            .bind(mse)
            .bind(episodes)
            .bind(queries)
            .bind(id)
            .bind(set)
            .execute(&self.db)
            .await?;
        Ok(())
    }

    async fn validation_set(&self, task: &str) -> StoreResult<Option<ValidationSet>> {
        let head: Option<(i64, i64)> = sql("SELECT version, created_at FROM validation_sets WHERE task = $1 ORDER BY version DESC LIMIT 1")
            .bind(task)
            .fetch_optional(&self.db)
            .await?;
        let Some((version, created_at)) = head else { return Ok(None) };
        let episodes: Vec<(String, String)> =
            sql("SELECT episode_id, sha256 FROM validation_episodes WHERE task = $1 AND version = $2 ORDER BY position")
                .bind(task)
                .bind(version)
                .fetch_all(&self.db)
                .await?;
        Ok(Some(ValidationSet { task: task.to_owned(), version, created_at, episodes }))
    }

    async fn freeze_validation_set(&self, task: &str, episodes: &[(String, String)]) -> StoreResult<ValidationSet> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let set = freeze_in(&mut tx, task, episodes, now).await?;
        tx.commit().await?;
        Ok(set)
    }

    async fn expert_episodes_with_seeds(&self, task: &str, seeds: &[i64]) -> StoreResult<Vec<Episode>> {
        // Seeds are numbers; one text parameter keeps any number of them in one query text.
        let list = format!(",{},", seeds.iter().map(i64::to_string).collect::<Vec<_>>().join(","));
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::episode_columns!(),
            " FROM episodes \
             WHERE task = $1 AND source = 'expert' AND seed IS NOT NULL AND $2 LIKE ('%,' || CAST(seed AS TEXT) || ',%') \
             ORDER BY created_at, id"
        ))
        .bind(task)
        .bind(list)
        .fetch_all(&self.db)
        .await?)
    }

    async fn submissions_to_measure(&self, task: &str, set: &str, limit: i64) -> StoreResult<Vec<Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::submission_columns!(),
            " FROM submissions \
             WHERE task = $1 AND package_key IS NOT NULL AND rerun_of IS NULL AND canary_robot_id IS NULL AND (offline_set IS NULL OR offline_set <> $2) \
             ORDER BY id LIMIT $3"
        ))
        .bind(task)
        .bind(set)
        .bind(limit)
        .fetch_all(&self.db)
        .await?)
    }
}

/// Freezes the task's next validation set version inside `tx`.
async fn freeze_in(tx: &mut crate::db::Tx, task: &str, episodes: &[(String, String)], now: i64) -> StoreResult<ValidationSet> {
    let latest: Option<i64> = sql("SELECT MAX(version) FROM validation_sets WHERE task = $1").bind(task).scalar(&mut *tx).await?;
    let version = latest.unwrap_or(0) + 1;
    sql("INSERT INTO validation_sets (task, version, created_at) VALUES ($1, $2, $3)")
        .bind(task)
        .bind(version)
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(|e| crate::error::conflict_on_unique(e, "another server froze this validation set version first"))?;
    for (position, (episode_id, sha256)) in episodes.iter().enumerate() {
        sql("INSERT INTO validation_episodes (task, version, position, episode_id, sha256) VALUES ($1, $2, $3, $4, $5)")
            .bind(task)
            .bind(version)
            .bind(position as i64)
            .bind(episode_id)
            .bind(sha256)
            .execute(&mut *tx)
            .await?;
    }
    Ok(ValidationSet { task: task.to_owned(), version, created_at: now, episodes: episodes.to_vec() })
}
