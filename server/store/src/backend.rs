//! The `Store` implementation: every query, written once for both backends (`crate::db`).

use portal_protocol::Role;

use crate::{StoreError, User};

#[derive(sqlx::FromRow)]
pub(crate) struct SessionRow {
    #[sqlx(flatten)]
    pub user: User,
    pub csrf_token: String,
    pub expires_at: i64,
}

#[derive(sqlx::FromRow)]
pub(crate) struct CredentialsRow {
    #[sqlx(flatten)]
    pub user: User,
    pub password_hash: String,
}

/// The rule both role changes and disabling enforce: an admin account can only stop being an
/// active admin while another active admin remains.
/// The columns of [`crate::Robot`], written once for every query that returns robots.
macro_rules! robot_columns {
    () => {
        "id, name, robot_type, sim, cell_class, tasks, cameras, token_prefix, hold, connection_id, busy, last_seen_at, agent, created_at"
    };
}
pub(crate) use robot_columns;

macro_rules! episode_columns {
    () => {
        "id, robot_id, task, source, actor, target, material, location, seed, reward_g, success, \
         duration_ms, steps, frames, bytes, sha256, blob_key, qa_status, qa_detail, metadata, created_at, video_key, video"
    };
}
pub(crate) use episode_columns;

macro_rules! submission_columns {
    () => {
        "id, user_id, task, cell_class, name, method, representation, description, paper_url, code_url, anonymous, baseline, \
         state, priority, package_key, package_sha256, package_bytes, manifest, inference_ms, error, created_at, \
         started_at, finished_at, offline_mse, offline_episodes, offline_queries, offline_set"
    };
}
pub(crate) use submission_columns;

macro_rules! board_columns {
    () => {
        "task, cell_class, opened_by, opened_at"
    };
}
pub(crate) use board_columns;

/// Queued trials of active submissions on one board: `$1` the cell class, `$2` the robot's
/// tasks as `,a,b,`; append `AND …` or `ORDER BY …`.
macro_rules! queued_select {
    () => {
        "SELECT t.id AS trial_id, t.submission_id, t.position, s.user_id, s.priority, s.created_at \
         FROM trials t JOIN submissions s ON s.id = t.submission_id \
         WHERE t.state = 'queued' AND s.state IN ('queued', 'running') AND s.cell_class = $1 \
           AND $2 LIKE ('%,' || s.task || ',%') "
    };
}
pub(crate) use queued_select;

/// A trial joined with its conditions; `FROM trials t JOIN trial_conditions c`.
macro_rules! trial_select {
    () => {
        "SELECT t.id, t.submission_id, t.position, t.state, t.robot_id, t.lease_id, t.lease_expires_at, t.attempts, \
         t.reward_g, t.success, t.duration_ms, t.inference_ms, t.episode_id, t.error, t.cause, t.started_at, t.finished_at, \
         c.split, c.task, c.target, c.material, c.location, c.seed, e.video \
         FROM trials t JOIN trial_conditions c ON c.id = t.condition_id LEFT JOIN episodes e ON e.id = t.episode_id "
    };
}
pub(crate) use trial_select;

pub(crate) fn user_target(u: &User) -> String {
    format!("user #{} <{}>", u.id, u.email)
}

pub(crate) fn robot_target(r: &crate::Robot) -> String {
    format!("robot #{} {}", r.id, r.name)
}

pub(crate) fn check_last_admin(target: &User, active_admin_ids: &[i64], stays_active_admin: bool) -> Result<(), StoreError> {
    let is_active_admin = target.role == Role::Admin && !target.disabled;
    if is_active_admin && !stays_active_admin && active_admin_ids.iter().all(|&id| id == target.id) {
        return Err(StoreError::Refused("this is the last active admin; make another user admin first".into()));
    }
    Ok(())
}

use crate::db::{Exec, Tx, sql};

#[async_trait::async_trait]
impl crate::Store for crate::SqlStore {
    fn backend(&self) -> &'static str {
        self.db.dialect().name
    }

    async fn ping(&self) -> crate::StoreResult<()> {
        sql("SELECT 1").execute(&self.db).await?;
        Ok(())
    }

    async fn close(&self) {
        self.db.close().await;
    }

    async fn create_user(&self, new: crate::NewUser, audit: Option<crate::AuditActor>) -> crate::StoreResult<crate::User> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let user: crate::User = sql("INSERT INTO users (email, display_name, password_hash, role, created_at) \
             VALUES ($1, $2, $3, $4, $5) \
             RETURNING id, email, display_name, role, disabled, created_at")
        .bind(&new.email)
        .bind(&new.display_name)
        .bind(&new.password_hash)
        .bind(new.role.as_str())
        .bind(now)
        .fetch_one(&mut tx)
        .await
        .map_err(|e| crate::error::conflict_on_unique(e, "an account with this email already exists"))?;
        if let Some(actor) = audit {
            audit_insert(&mut tx, actor, "user.create", &crate::backend::user_target(&user), &format!("role={}", user.role), now).await?;
        }
        tx.commit().await?;
        Ok(user)
    }

    async fn user(&self, id: i64) -> crate::StoreResult<Option<crate::User>> {
        Ok(sql("SELECT id, email, display_name, role, disabled, created_at FROM users WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.db)
            .await?)
    }

    async fn credentials_by_email(&self, email: &str) -> crate::StoreResult<Option<crate::Credentials>> {
        let row: Option<crate::backend::CredentialsRow> = sql("SELECT id, email, display_name, role, disabled, created_at, password_hash \
             FROM users WHERE email = $1")
        .bind(email)
        .fetch_optional(&self.db)
        .await?;
        Ok(row.map(|r| crate::Credentials { user: r.user, password_hash: r.password_hash }))
    }

    async fn list_users(&self) -> crate::StoreResult<Vec<crate::User>> {
        Ok(sql("SELECT id, email, display_name, role, disabled, created_at FROM users ORDER BY id").fetch_all(&self.db).await?)
    }

    async fn set_display_name(&self, user_id: i64, display_name: &str) -> crate::StoreResult<crate::User> {
        sql("UPDATE users SET display_name = $2 WHERE id = $1 \
             RETURNING id, email, display_name, role, disabled, created_at")
        .bind(user_id)
        .bind(display_name)
        .fetch_optional(&self.db)
        .await?
        .ok_or(crate::StoreError::NotFound("user"))
    }

    async fn set_user_role(&self, actor: crate::AuditActor, user_id: i64, role: portal_protocol::Role) -> crate::StoreResult<crate::User> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let target = admin_change_target(&mut tx, user_id, role == portal_protocol::Role::Admin).await?;
        let user: crate::User = sql("UPDATE users SET role = $2 WHERE id = $1 \
             RETURNING id, email, display_name, role, disabled, created_at")
        .bind(user_id)
        .bind(role.as_str())
        .fetch_one(&mut tx)
        .await?;
        audit_insert(&mut tx, actor, "user.role", &crate::backend::user_target(&user), &format!("{} -> {}", target.role, role), now)
            .await?;
        tx.commit().await?;
        Ok(user)
    }

    async fn set_user_disabled(&self, actor: crate::AuditActor, user_id: i64, disabled: bool) -> crate::StoreResult<crate::User> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        admin_change_target(&mut tx, user_id, !disabled).await?;
        let user: crate::User = sql("UPDATE users SET disabled = $2 WHERE id = $1 \
             RETURNING id, email, display_name, role, disabled, created_at")
        .bind(user_id)
        .bind(disabled)
        .fetch_one(&mut tx)
        .await?;
        if disabled {
            sql("DELETE FROM sessions WHERE user_id = $1").bind(user_id).execute(&mut tx).await?;
        }
        let action = if disabled { "user.disable" } else { "user.enable" };
        audit_insert(&mut tx, actor, action, &crate::backend::user_target(&user), "", now).await?;
        tx.commit().await?;
        Ok(user)
    }

    async fn create_session(&self, new: crate::NewSession) -> crate::StoreResult<()> {
        sql("INSERT INTO sessions (token_hash, user_id, csrf_token, created_at, expires_at) \
             VALUES ($1, $2, $3, $4, $5)")
        .bind(&new.token_hash)
        .bind(new.user_id)
        .bind(&new.csrf_token)
        .bind(new.created_at)
        .bind(new.expires_at)
        .execute(&self.db)
        .await?;
        Ok(())
    }

    async fn session(&self, token_hash: &str, now: i64) -> crate::StoreResult<Option<crate::Session>> {
        let row: Option<crate::backend::SessionRow> = sql("SELECT u.id, u.email, u.display_name, u.role, u.disabled, u.created_at, \
                    s.csrf_token, s.expires_at \
             FROM sessions s JOIN users u ON u.id = s.user_id \
             WHERE s.token_hash = $1 AND s.expires_at > $2 AND u.disabled = FALSE")
        .bind(token_hash)
        .bind(now)
        .fetch_optional(&self.db)
        .await?;
        Ok(row.map(|r| crate::Session { user: r.user, csrf_token: r.csrf_token, expires_at: r.expires_at }))
    }

    async fn delete_session(&self, token_hash: &str) -> crate::StoreResult<()> {
        sql("DELETE FROM sessions WHERE token_hash = $1").bind(token_hash).execute(&self.db).await?;
        Ok(())
    }

    async fn purge_expired_sessions(&self, now: i64) -> crate::StoreResult<u64> {
        Ok(sql("DELETE FROM sessions WHERE expires_at <= $1").bind(now).execute(&self.db).await?)
    }

    async fn create_api_token(&self, new: crate::NewApiToken) -> crate::StoreResult<crate::ApiToken> {
        Ok(sql("INSERT INTO api_tokens (user_id, name, token_hash, prefix, created_at, expires_at) \
             VALUES ($1, $2, $3, $4, $5, $6) \
             RETURNING id, user_id, name, prefix, created_at, expires_at, last_used_at, revoked_at")
        .bind(new.user_id)
        .bind(&new.name)
        .bind(&new.token_hash)
        .bind(&new.prefix)
        .bind(new.created_at)
        .bind(new.expires_at)
        .fetch_one(&self.db)
        .await
        .map_err(|e| crate::error::conflict_on_unique(e, "token collision; try again"))?)
    }

    async fn list_api_tokens(&self, user_id: i64) -> crate::StoreResult<Vec<crate::ApiToken>> {
        Ok(sql("SELECT id, user_id, name, prefix, created_at, expires_at, last_used_at, revoked_at \
             FROM api_tokens WHERE user_id = $1 ORDER BY id DESC")
        .bind(user_id)
        .fetch_all(&self.db)
        .await?)
    }

    async fn revoke_api_token(&self, user_id: i64, token_id: i64, now: i64) -> crate::StoreResult<()> {
        let done = sql("UPDATE api_tokens SET revoked_at = COALESCE(revoked_at, $3) \
             WHERE id = $1 AND user_id = $2")
        .bind(token_id)
        .bind(user_id)
        .bind(now)
        .execute(&self.db)
        .await?;
        if done == 0 {
            return Err(crate::StoreError::NotFound("API token"));
        }
        Ok(())
    }

    async fn user_by_api_token(&self, token_hash: &str, now: i64) -> crate::StoreResult<Option<crate::User>> {
        #[derive(sqlx::FromRow)]
        struct Row {
            #[sqlx(flatten)]
            user: crate::User,
            token_id: i64,
            last_used_at: Option<i64>,
        }
        let row: Option<Row> = sql("SELECT u.id, u.email, u.display_name, u.role, u.disabled, u.created_at, \
                    t.id AS token_id, t.last_used_at \
             FROM api_tokens t JOIN users u ON u.id = t.user_id \
             WHERE t.token_hash = $1 AND t.revoked_at IS NULL \
               AND (t.expires_at IS NULL OR t.expires_at > $2) AND u.disabled = FALSE")
        .bind(token_hash)
        .bind(now)
        .fetch_optional(&self.db)
        .await?;
        let Some(row) = row else { return Ok(None) };
        // Last-used is informational: refresh it at most once a minute rather than
        // turning every API read into a write.
        if row.last_used_at.is_none_or(|t| now - t > 60_000) {
            sql("UPDATE api_tokens SET last_used_at = $2 WHERE id = $1").bind(row.token_id).bind(now).execute(&self.db).await?;
        }
        Ok(Some(row.user))
    }

    async fn create_robot(&self, new: crate::NewRobot, actor: crate::AuditActor) -> crate::StoreResult<crate::Robot> {
        let now = crate::now_millis();
        let tasks: Vec<&str> = new.tasks.iter().map(|t| t.as_str()).collect();
        let mut tx = self.db.begin_write().await?;
        let robot: crate::Robot = sql(concat!(
            "INSERT INTO robots (name, robot_type, sim, tasks, token_hash, token_prefix, created_at, cell_class) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8) \
             RETURNING ",
            crate::backend::robot_columns!()
        ))
        .bind(&new.name)
        .bind(&new.robot_type)
        .bind(new.sim)
        .bind(tasks.join(","))
        .bind(&new.token_hash)
        .bind(&new.token_prefix)
        .bind(now)
        .bind(new.cell_class.as_str())
        .fetch_one(&mut tx)
        .await
        .map_err(|e| crate::error::conflict_on_unique(e, "a robot with this name already exists"))?;
        let detail = format!("type={} tasks={} sim={}", robot.robot_type, robot.tasks, robot.sim);
        event_insert(&mut tx, robot.id, "registered", &detail, now).await?;
        audit_insert(&mut tx, actor, "robot.create", &crate::backend::robot_target(&robot), &detail, now).await?;
        tx.commit().await?;
        Ok(robot)
    }

    async fn robots(&self) -> crate::StoreResult<Vec<crate::Robot>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::backend::robot_columns!(),
            " \
             FROM robots ORDER BY name"
        ))
        .fetch_all(&self.db)
        .await?)
    }

    async fn robot(&self, id: i64) -> crate::StoreResult<Option<crate::Robot>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::backend::robot_columns!(),
            " \
             FROM robots WHERE id = $1"
        ))
        .bind(id)
        .fetch_optional(&self.db)
        .await?)
    }

    async fn robot_by_token(&self, token_hash: &str) -> crate::StoreResult<Option<crate::Robot>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::backend::robot_columns!(),
            " \
             FROM robots WHERE token_hash = $1"
        ))
        .bind(token_hash)
        .fetch_optional(&self.db)
        .await?)
    }

    async fn rotate_robot_token(
        &self,
        actor: crate::AuditActor,
        id: i64,
        token_hash: &str,
        token_prefix: &str,
    ) -> crate::StoreResult<crate::Robot> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        // Dropping the connection id makes the old worker's next heartbeat fail.
        let robot: crate::Robot = sql(concat!(
            "UPDATE robots SET token_hash = $2, token_prefix = $3, connection_id = NULL, busy = FALSE \
             WHERE id = $1 \
             RETURNING ",
            crate::backend::robot_columns!()
        ))
        .bind(id)
        .bind(token_hash)
        .bind(token_prefix)
        .fetch_optional(&mut tx)
        .await?
        .ok_or(crate::StoreError::NotFound("robot"))?;
        event_insert(&mut tx, id, "token_rotated", "a new token was issued; the old one no longer works", now).await?;
        audit_insert(&mut tx, actor, "robot.token", &crate::backend::robot_target(&robot), "", now).await?;
        tx.commit().await?;
        Ok(robot)
    }

    async fn robot_connected(&self, id: i64, connection_id: &str, cameras: &[String], agent: &str, now: i64) -> crate::StoreResult<()> {
        let mut tx = self.db.begin_write().await?;
        let done = sql("UPDATE robots SET connection_id = $2, cameras = $3, agent = $4, last_seen_at = $5, busy = FALSE \
             WHERE id = $1")
        .bind(id)
        .bind(connection_id)
        .bind(cameras.join(","))
        .bind(agent)
        .bind(now)
        .execute(&mut tx)
        .await?;
        if done == 0 {
            return Err(crate::StoreError::NotFound("robot"));
        }
        event_insert(&mut tx, id, "connected", agent, now).await?;
        tx.commit().await?;
        Ok(())
    }

    async fn robot_heartbeat(&self, id: i64, connection_id: &str, busy: bool, now: i64) -> crate::StoreResult<bool> {
        let done = sql("UPDATE robots SET last_seen_at = $3, busy = $4 WHERE id = $1 AND connection_id = $2")
            .bind(id)
            .bind(connection_id)
            .bind(now)
            .bind(busy)
            .execute(&self.db)
            .await?;
        Ok(done == 1)
    }

    async fn robot_disconnected(&self, id: i64, connection_id: &str, reason: &str, now: i64) -> crate::StoreResult<()> {
        let mut tx = self.db.begin_write().await?;
        let done = sql("UPDATE robots SET connection_id = NULL, busy = FALSE WHERE id = $1 AND connection_id = $2")
            .bind(id)
            .bind(connection_id)
            .execute(&mut tx)
            .await?;
        // A replaced connection ends quietly: the new one already logged "connected".
        if done == 1 {
            event_insert(&mut tx, id, "disconnected", reason, now).await?;
        }
        tx.commit().await?;
        Ok(())
    }

    async fn set_robot_hold(
        &self,
        actor: Option<crate::AuditActor>,
        id: i64,
        hold: Option<crate::Hold>,
        reason: &str,
    ) -> crate::StoreResult<crate::Robot> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let robot: crate::Robot = sql(concat!(
            "UPDATE robots SET hold = $2 WHERE id = $1 \
             RETURNING ",
            crate::backend::robot_columns!()
        ))
        .bind(id)
        .bind(hold.map(|h| h.as_str()))
        .fetch_optional(&mut tx)
        .await?
        .ok_or(crate::StoreError::NotFound("robot"))?;
        let kind = hold.map(|h| h.as_str()).unwrap_or("cleared");
        event_insert(&mut tx, id, kind, reason, now).await?;
        if let Some(actor) = actor {
            audit_insert(&mut tx, actor, &format!("robot.{kind}"), &crate::backend::robot_target(&robot), reason, now).await?;
        }
        tx.commit().await?;
        Ok(robot)
    }

    async fn record_self_check(&self, id: i64, passed: bool, detail: &str) -> crate::StoreResult<crate::Robot> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let kind = if passed { "self_check_passed" } else { "self_check_failed" };
        event_insert(&mut tx, id, kind, detail, now).await?;
        let text = if passed {
            concat!("SELECT ", crate::backend::robot_columns!(), " FROM robots WHERE id = $1")
        } else {
            concat!(
                "UPDATE robots SET hold = 'quarantined' WHERE id = $1 \
             RETURNING ",
                crate::backend::robot_columns!()
            )
        };
        let robot: crate::Robot = sql(text).bind(id).fetch_optional(&mut tx).await?.ok_or(crate::StoreError::NotFound("robot"))?;
        if !passed {
            event_insert(&mut tx, id, "quarantined", "self-check failed", now).await?;
        }
        tx.commit().await?;
        Ok(robot)
    }

    async fn record_robot_event(&self, id: i64, kind: &str, detail: &str) -> crate::StoreResult<()> {
        event_insert(&mut &self.db, id, kind, detail, crate::now_millis()).await
    }

    async fn robot_events(&self, id: i64, limit: i64) -> crate::StoreResult<Vec<crate::RobotEvent>> {
        Ok(sql("SELECT id, robot_id, kind, detail, created_at FROM robot_events \
             WHERE robot_id = $1 ORDER BY id DESC LIMIT $2")
        .bind(id)
        .bind(limit)
        .fetch_all(&self.db)
        .await?)
    }

    async fn insert_episode(&self, new: crate::NewEpisode) -> crate::StoreResult<(crate::Episode, bool)> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let existing: Option<crate::Episode> = sql(concat!("SELECT ", crate::backend::episode_columns!(), " FROM episodes WHERE id = $1"))
            .bind(&new.id)
            .fetch_optional(&mut tx)
            .await?;
        if let Some(e) = existing {
            return if e.sha256 == new.sha256 && e.robot_id == new.robot_id {
                Ok((e, true))
            } else {
                Err(crate::StoreError::Conflict("an episode with this id and different contents exists".into()))
            };
        }
        let episode: crate::Episode = sql(concat!(
            "INSERT INTO episodes (id, robot_id, task, source, actor, target, material, location, \
             seed, reward_g, success, duration_ms, steps, frames, bytes, sha256, blob_key, \
             qa_status, qa_detail, metadata, created_at, video_key, video) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19, $20, $21, $22, $23) \
             RETURNING ",
            crate::backend::episode_columns!()
        ))
        .bind(&new.id)
        .bind(new.robot_id)
        .bind(&new.task)
        .bind(&new.source)
        .bind(&new.actor)
        .bind(&new.target)
        .bind(&new.material)
        .bind(&new.location)
        .bind(new.seed)
        .bind(new.reward_g)
        .bind(new.success)
        .bind(new.duration_ms)
        .bind(new.steps)
        .bind(new.frames)
        .bind(new.bytes)
        .bind(&new.sha256)
        .bind(&new.blob_key)
        .bind(&new.qa_status)
        .bind(&new.qa_detail)
        .bind(&new.metadata)
        .bind(now)
        .bind(&new.video_key)
        .bind(&new.video)
        .fetch_one(&mut tx)
        .await?;
        let detail =
            format!("episode {} ({} by {}, {} bytes, QA {})", episode.id, episode.source, episode.actor, episode.bytes, episode.qa_status);
        event_insert(&mut tx, new.robot_id, "episode_recorded", &detail, now).await?;
        tx.commit().await?;
        Ok((episode, false))
    }

    async fn episode(&self, id: &str) -> crate::StoreResult<Option<crate::Episode>> {
        Ok(sql(concat!("SELECT ", crate::backend::episode_columns!(), " FROM episodes WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.db)
            .await?)
    }

    async fn episodes(&self, filter: crate::EpisodeFilter) -> crate::StoreResult<Vec<crate::Episode>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::backend::episode_columns!(),
            " FROM episodes \
             WHERE ($1 IS NULL OR robot_id = $1) AND ($2 IS NULL OR task = $2) \
             ORDER BY created_at DESC, id LIMIT $3"
        ))
        .bind(filter.robot_id)
        .bind(filter.task)
        .bind(filter.limit.clamp(1, 1000))
        .fetch_all(&self.db)
        .await?)
    }

    async fn ensure_trial_grid(&self, task: &str, conditions: &[crate::NewCondition]) -> crate::StoreResult<()> {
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

    async fn trial_grid(&self, task: &str) -> crate::StoreResult<Vec<crate::TrialCondition>> {
        Ok(sql("SELECT id, task, position, split, target, material, location, seed FROM trial_conditions \
             WHERE task = $1 ORDER BY position")
        .bind(task)
        .fetch_all(&self.db)
        .await?)
    }

    async fn create_submission(
        &self,
        new: crate::NewSubmission,
        quota: Option<crate::Quota>,
        now: i64,
    ) -> crate::StoreResult<crate::Submission> {
        let mut tx = self.db.begin_write().await?;
        if let Some(q) = quota {
            let (today, active): (i64, i64) = sql("SELECT \
                   (SELECT COUNT(*) FROM submissions WHERE user_id = $1 AND created_at > $2), \
                   (SELECT COUNT(*) FROM submissions WHERE user_id = $1 AND state IN ('queued', 'running'))")
            .bind(new.user_id)
            .bind(now - 24 * 3600 * 1000)
            .fetch_one(&mut tx)
            .await?;
            if today >= q.per_day {
                return Err(crate::StoreError::Refused(format!(
                    "daily quota reached: {today} of {} submissions in the last 24 hours",
                    q.per_day
                )));
            }
            if active >= q.concurrent {
                return Err(crate::StoreError::Refused(format!(
                    "{active} of your submissions are still queued or running (at most {} at a time); wait for one to finish or cancel one",
                    q.concurrent
                )));
            }
        }
        let open: Option<i64> = sql("SELECT opened_at FROM boards WHERE task = $1 AND cell_class = $2")
            .bind(&new.task)
            .bind(new.cell_class.as_str())
            .scalar_optional(&mut tx)
            .await?;
        if open.is_none() {
            return Err(crate::StoreError::BoardClosed { task: new.task.clone(), cell_class: new.cell_class.to_string() });
        }
        let grid: Vec<(i64, i64)> =
            sql("SELECT id, position FROM trial_conditions WHERE task = $1 ORDER BY position").bind(&new.task).fetch_all(&mut tx).await?;
        if grid.is_empty() {
            return Err(crate::StoreError::Refused(format!("task {} has no trial grid", new.task)));
        }
        let sub: crate::Submission = sql(concat!(
            "INSERT INTO submissions (user_id, task, name, method, representation, description, paper_url, code_url, \
             anonymous, baseline, state, package_key, package_sha256, package_bytes, manifest, inference_ms, created_at, cell_class) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, 'queued', $11, $12, $13, $14, $15, $16, $17) RETURNING ",
            crate::backend::submission_columns!()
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
        .fetch_one(&mut tx)
        .await?;
        for (condition_id, position) in grid {
            sql("INSERT INTO trials (submission_id, condition_id, position, state) VALUES ($1, $2, $3, 'queued')")
                .bind(sub.id)
                .bind(condition_id)
                .bind(position)
                .execute(&mut tx)
                .await?;
        }
        tx.commit().await?;
        Ok(sub)
    }

    async fn submission(&self, id: i64) -> crate::StoreResult<Option<crate::Submission>> {
        Ok(sql(concat!("SELECT ", crate::backend::submission_columns!(), " FROM submissions WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.db)
            .await?)
    }

    async fn submissions(&self, user_id: Option<i64>, limit: i64) -> crate::StoreResult<Vec<crate::Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::backend::submission_columns!(),
            " FROM submissions \
             WHERE ($1 IS NULL OR user_id = $1) ORDER BY created_at DESC, id DESC LIMIT $2"
        ))
        .bind(user_id)
        .bind(limit.clamp(1, 10_000))
        .fetch_all(&self.db)
        .await?)
    }

    async fn finished_submissions(
        &self,
        task: &str,
        cell_class: &portal_protocol::CellClass,
    ) -> crate::StoreResult<Vec<crate::Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::backend::submission_columns!(),
            " FROM submissions \
             WHERE task = $1 AND cell_class = $2 AND state = 'finished' ORDER BY finished_at, id"
        ))
        .bind(task)
        .bind(cell_class.as_str())
        .fetch_all(&self.db)
        .await?)
    }

    async fn trial_results(&self, task: &str, cell_class: &portal_protocol::CellClass) -> crate::StoreResult<Vec<crate::TrialResult>> {
        Ok(sql("SELECT t.submission_id, t.position, c.split, t.state, t.reward_g, t.success \
             FROM trials t JOIN submissions s ON s.id = t.submission_id JOIN trial_conditions c ON c.id = t.condition_id \
             WHERE s.task = $1 AND s.cell_class = $2 AND s.state = 'finished' ORDER BY t.submission_id, t.position")
        .bind(task)
        .bind(cell_class.as_str())
        .fetch_all(&self.db)
        .await?)
    }

    async fn leaderboard_version(&self, task: &str, cell_class: &portal_protocol::CellClass) -> crate::StoreResult<(i64, i64)> {
        Ok(sql(
            "SELECT COUNT(*), COALESCE(MAX(finished_at), 0) FROM submissions WHERE task = $1 AND cell_class = $2 AND state = 'finished'",
        )
        .bind(task)
        .bind(cell_class.as_str())
        .fetch_one(&self.db)
        .await?)
    }

    async fn set_offline_metric(&self, id: i64, set: &str, mse: Option<f64>, episodes: i64, queries: i64) -> crate::StoreResult<()> {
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

    async fn validation_set(&self, task: &str) -> crate::StoreResult<Option<crate::ValidationSet>> {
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
        Ok(Some(crate::ValidationSet { task: task.to_owned(), version, created_at, episodes }))
    }

    async fn freeze_validation_set(&self, task: &str, episodes: &[(String, String)]) -> crate::StoreResult<crate::ValidationSet> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let latest: Option<i64> = sql("SELECT MAX(version) FROM validation_sets WHERE task = $1").bind(task).scalar(&mut tx).await?;
        let version = latest.unwrap_or(0) + 1;
        sql("INSERT INTO validation_sets (task, version, created_at) VALUES ($1, $2, $3)")
            .bind(task)
            .bind(version)
            .bind(now)
            .execute(&mut tx)
            .await
            .map_err(|e| crate::error::conflict_on_unique(e, "another server froze this validation set version first"))?;
        for (position, (episode_id, sha256)) in episodes.iter().enumerate() {
            sql("INSERT INTO validation_episodes (task, version, position, episode_id, sha256) VALUES ($1, $2, $3, $4, $5)")
                .bind(task)
                .bind(version)
                .bind(position as i64)
                .bind(episode_id)
                .bind(sha256)
                .execute(&mut tx)
                .await?;
        }
        tx.commit().await?;
        Ok(crate::ValidationSet { task: task.to_owned(), version, created_at: now, episodes: episodes.to_vec() })
    }

    async fn expert_episodes_with_seeds(&self, task: &str, seeds: &[i64]) -> crate::StoreResult<Vec<crate::Episode>> {
        // Seeds are numbers; one text parameter keeps any number of them in one query text.
        let list = format!(",{},", seeds.iter().map(i64::to_string).collect::<Vec<_>>().join(","));
        Ok(sql(concat!(
            "SELECT ",
            crate::backend::episode_columns!(),
            " FROM episodes \
             WHERE task = $1 AND source = 'expert' AND seed IS NOT NULL AND $2 LIKE ('%,' || CAST(seed AS TEXT) || ',%') \
             ORDER BY created_at, id"
        ))
        .bind(task)
        .bind(list)
        .fetch_all(&self.db)
        .await?)
    }

    async fn submissions_to_measure(&self, task: &str, set: &str, limit: i64) -> crate::StoreResult<Vec<crate::Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::backend::submission_columns!(),
            " FROM submissions \
             WHERE task = $1 AND package_key IS NOT NULL AND (offline_set IS NULL OR offline_set <> $2) \
             ORDER BY id LIMIT $3"
        ))
        .bind(task)
        .bind(set)
        .bind(limit)
        .fetch_all(&self.db)
        .await?)
    }

    async fn baselines(&self, task: &str, cell_class: &portal_protocol::CellClass) -> crate::StoreResult<Vec<crate::Submission>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::backend::submission_columns!(),
            " FROM submissions \
             WHERE task = $1 AND cell_class = $2 AND baseline IS NOT NULL ORDER BY id"
        ))
        .bind(task)
        .bind(cell_class.as_str())
        .fetch_all(&self.db)
        .await?)
    }

    async fn ensure_board(&self, task: &str, cell_class: &portal_protocol::CellClass) -> crate::StoreResult<()> {
        sql("INSERT INTO boards (task, cell_class, opened_by, opened_at) VALUES ($1, $2, NULL, $3) \
             ON CONFLICT (task, cell_class) DO NOTHING")
        .bind(task)
        .bind(cell_class.as_str())
        .bind(crate::now_millis())
        .execute(&self.db)
        .await?;
        Ok(())
    }

    async fn open_board(
        &self,
        task: &str,
        cell_class: &portal_protocol::CellClass,
        actor: crate::AuditActor,
    ) -> crate::StoreResult<crate::Board> {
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
        let board: crate::Board =
            sql(concat!("SELECT ", crate::backend::board_columns!(), " FROM boards WHERE task = $1 AND cell_class = $2"))
                .bind(task)
                .bind(cell_class.as_str())
                .fetch_one(&mut tx)
                .await?;
        tx.commit().await?;
        Ok(board)
    }

    async fn boards(&self) -> crate::StoreResult<Vec<crate::Board>> {
        Ok(sql(concat!("SELECT ", crate::backend::board_columns!(), " FROM boards ORDER BY task, cell_class")).fetch_all(&self.db).await?)
    }

    async fn trials(&self, submission_id: i64) -> crate::StoreResult<Vec<crate::Trial>> {
        Ok(sql(concat!(crate::backend::trial_select!(), "WHERE t.submission_id = $1 ORDER BY t.position"))
            .bind(submission_id)
            .fetch_all(&self.db)
            .await?)
    }

    async fn trial(&self, id: i64) -> crate::StoreResult<Option<crate::Trial>> {
        Ok(sql(concat!(crate::backend::trial_select!(), "WHERE t.id = $1")).bind(id).fetch_optional(&self.db).await?)
    }

    async fn lease_trial(
        &self,
        robot_id: i64,
        cell_class: &portal_protocol::CellClass,
        tasks: &[String],
        lease_id: &str,
        terms: crate::LeaseTerms,
    ) -> crate::StoreResult<Option<crate::Trial>> {
        let crate::LeaseTerms { now, lease_ms, usage_window_ms } = terms;
        if tasks.is_empty() {
            return Ok(None);
        }
        // Any number of tasks in one parameter: task names are plain words (no commas).
        let task_list = format!(",{},", tasks.join(","));
        let mut tx = self.db.begin_write().await?;
        let holding: Option<i64> =
            sql("SELECT id FROM trials WHERE robot_id = $1 AND state = 'running' LIMIT 1").bind(robot_id).scalar_optional(&mut tx).await?;
        if holding.is_some() {
            return Ok(None);
        }
        let mut heads: Vec<crate::QueuedTrial> = sql(concat!(
            crate::backend::queued_select!(),
            "AND t.position = \
             (SELECT MIN(h.position) FROM trials h WHERE h.submission_id = t.submission_id AND h.state = 'queued')"
        ))
        .bind(cell_class.as_str())
        .bind(&task_list)
        .fetch_all(&mut tx)
        .await?;
        let usage = usage_since(&mut tx, now - usage_window_ms).await?;
        // The order is decided in Rust (`queue::next`), the same function that predicts
        // queue positions. Claiming is optimistic: a trial another server claimed
        // meanwhile updates no row, and the next head is tried.
        let trial_id = loop {
            let Some(pick) = crate::queue::next(&heads, &usage).cloned() else { return Ok(None) };
            let updated = sql("UPDATE trials SET state = 'running', robot_id = $1, lease_id = $2, lease_expires_at = $3, \
                 attempts = attempts + 1, started_at = $4 WHERE id = $5 AND state = 'queued'")
            .bind(robot_id)
            .bind(lease_id)
            .bind(now + lease_ms)
            .bind(now)
            .bind(pick.trial_id)
            .execute(&mut tx)
            .await?;
            if updated == 1 {
                break pick.trial_id;
            }
            heads.retain(|h| h.trial_id != pick.trial_id);
        };
        // Busy until the worker says otherwise: nothing else is offered to it meanwhile.
        sql("UPDATE robots SET busy = TRUE WHERE id = $1").bind(robot_id).execute(&mut tx).await?;
        sql("UPDATE submissions SET state = 'running', started_at = COALESCE(started_at, $1) \
             WHERE id = (SELECT submission_id FROM trials WHERE id = $2) AND state = 'queued'")
        .bind(now)
        .bind(trial_id)
        .execute(&mut tx)
        .await?;
        let trial = trial_by_id(&mut tx, trial_id).await?;
        tx.commit().await?;
        Ok(Some(trial))
    }

    async fn queue(
        &self,
        task: &str,
        cell_class: &portal_protocol::CellClass,
        now: i64,
        usage_window_ms: i64,
    ) -> crate::StoreResult<crate::QueueSnapshot> {
        let queued: Vec<crate::QueuedTrial> = sql(concat!(crate::backend::queued_select!(), "ORDER BY t.submission_id, t.position"))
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
        Ok(crate::QueueSnapshot { queued, usage, running })
    }

    async fn renew_leases(&self, robot_id: i64, now: i64, lease_ms: i64) -> crate::StoreResult<u64> {
        Ok(sql("UPDATE trials SET lease_expires_at = $1 WHERE robot_id = $2 AND state = 'running'")
            .bind(now + lease_ms)
            .bind(robot_id)
            .execute(&self.db)
            .await?)
    }

    async fn finish_trial(
        &self,
        trial_id: i64,
        lease_id: &str,
        outcome: crate::TrialOutcome,
        max_attempts: i64,
        now: i64,
    ) -> crate::StoreResult<bool> {
        let mut tx = self.db.begin_write().await?;
        let held: Option<(i64, i64)> =
            sql("SELECT submission_id, attempts FROM trials WHERE id = $1 AND lease_id = $2 AND state = 'running'")
                .bind(trial_id)
                .bind(lease_id)
                .fetch_optional(&mut tx)
                .await?;
        let Some((submission_id, attempts)) = held else { return Ok(false) };
        match outcome {
            crate::TrialOutcome::Finished { reward_g, success, duration_ms, inference_ms, episode_id, stop } => {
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
            crate::TrialOutcome::PolicyFailed { error, episode_id, cause } => {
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
            crate::TrialOutcome::RobotFault { error } => {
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
        }
        settle_submission(&mut tx, submission_id, now).await?;
        tx.commit().await?;
        Ok(true)
    }

    async fn expire_leases(&self, now: i64, max_attempts: i64) -> crate::StoreResult<Vec<i64>> {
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

    async fn cancel_submission(&self, id: i64, actor: crate::AuditActor) -> crate::StoreResult<(crate::Submission, Vec<i64>)> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let sub: crate::Submission = sql(concat!("SELECT ", crate::backend::submission_columns!(), " FROM submissions WHERE id = $1"))
            .bind(id)
            .fetch_optional(&mut tx)
            .await?
            .ok_or(crate::StoreError::NotFound("submission"))?;
        if !sub.is_active() {
            return Err(crate::StoreError::Refused(format!(
                "the submission is {}; only queued or running ones can be cancelled",
                sub.state
            )));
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
        let sub: crate::Submission = sql(concat!(
            "UPDATE submissions SET state = 'cancelled', finished_at = $1 WHERE id = $2 RETURNING ",
            crate::backend::submission_columns!()
        ))
        .bind(now)
        .bind(id)
        .fetch_one(&mut tx)
        .await?;
        audit_insert(&mut tx, actor, "submission.cancel", &format!("submission #{id}"), "", now).await?;
        tx.commit().await?;
        Ok((sub, robots))
    }

    async fn set_submission_priority(&self, id: i64, priority: i64, actor: crate::AuditActor) -> crate::StoreResult<crate::Submission> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let sub: crate::Submission =
            sql(concat!("UPDATE submissions SET priority = $1 WHERE id = $2 RETURNING ", crate::backend::submission_columns!()))
                .bind(priority)
                .bind(id)
                .fetch_optional(&mut tx)
                .await?
                .ok_or(crate::StoreError::NotFound("submission"))?;
        audit_insert(&mut tx, actor, "submission.priority", &format!("submission #{id}"), &priority.to_string(), now).await?;
        tx.commit().await?;
        Ok(sub)
    }

    async fn requeue_trial(&self, id: i64, actor: crate::AuditActor) -> crate::StoreResult<crate::Trial> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let found: Option<(i64, String)> =
            sql("SELECT submission_id, state FROM trials WHERE id = $1").bind(id).fetch_optional(&mut tx).await?;
        let (submission_id, state) = found.ok_or(crate::StoreError::NotFound("trial"))?;
        let ended = state.parse::<portal_protocol::TrialState>().is_ok_and(|s| !s.is_open() && s != portal_protocol::TrialState::Cancelled);
        if !ended {
            return Err(crate::StoreError::Refused(format!(
                "the trial is {state}; only finished, failed or faulted trials can be re-queued"
            )));
        }
        sql("UPDATE trials SET state = 'queued', attempts = 0, robot_id = NULL, reward_g = NULL, success = NULL, \
             duration_ms = NULL, inference_ms = NULL, episode_id = NULL, error = '', cause = NULL, started_at = NULL, finished_at = NULL \
             WHERE id = $1")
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

    async fn audit_log(&self, limit: i64) -> crate::StoreResult<Vec<crate::AuditEntry>> {
        Ok(sql("SELECT a.id, a.actor_id, u.email AS actor_email, a.action, a.target, a.detail, \
                    a.created_at \
             FROM audit_log a LEFT JOIN users u ON u.id = a.actor_id \
             ORDER BY a.id DESC LIMIT $1")
        .bind(limit)
        .fetch_all(&self.db)
        .await?)
    }
}

/// Inside a write transaction: locks the active admins, loads the user about to change
/// and refuses when the change would leave no active admin.
async fn admin_change_target(conn: &mut Tx, user_id: i64, stays_active_admin: bool) -> crate::StoreResult<crate::User> {
    let admins: Vec<i64> = sql(conn.dialect().lock_active_admins).scalars(&mut *conn).await?;
    let target: crate::User = sql("SELECT id, email, display_name, role, disabled, created_at FROM users WHERE id = $1")
        .bind(user_id)
        .fetch_optional(&mut *conn)
        .await?
        .ok_or(crate::StoreError::NotFound("user"))?;
    crate::backend::check_last_admin(&target, &admins, stays_active_admin)?;
    Ok(target)
}

/// A submission whose trials have all ended is finished (or failed, when every trial
/// was a robot fault); one with trials left keeps running.
async fn settle_submission(conn: &mut Tx, submission_id: i64, now: i64) -> crate::StoreResult<()> {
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
        sql("UPDATE submissions SET state = $1, finished_at = $2 WHERE id = $3 AND state IN ('queued', 'running')")
            .bind(state)
            .bind(now)
            .bind(submission_id)
            .execute(&mut *conn)
            .await?;
    }
    Ok(())
}

/// Trials each user started since `since` (fair share's usage).
async fn usage_since(conn: &mut impl Exec, since: i64) -> crate::StoreResult<crate::Usage> {
    let rows: Vec<(i64, i64)> = sql("SELECT s.user_id, COUNT(*) FROM trials t JOIN submissions s ON s.id = t.submission_id \
         WHERE t.started_at > $1 GROUP BY s.user_id")
    .bind(since)
    .fetch_all(&mut *conn)
    .await?;
    Ok(rows.into_iter().collect())
}

async fn trial_by_id(conn: &mut impl Exec, id: i64) -> crate::StoreResult<crate::Trial> {
    Ok(sql(concat!(crate::backend::trial_select!(), "WHERE t.id = $1")).bind(id).fetch_one(&mut *conn).await?)
}

async fn event_insert(conn: &mut impl Exec, robot_id: i64, kind: &str, detail: &str, now: i64) -> crate::StoreResult<()> {
    sql("INSERT INTO robot_events (robot_id, kind, detail, created_at) VALUES ($1, $2, $3, $4)")
        .bind(robot_id)
        .bind(kind)
        .bind(detail)
        .bind(now)
        .execute(&mut *conn)
        .await?;
    Ok(())
}

async fn audit_insert(
    conn: &mut impl Exec,
    actor: crate::AuditActor,
    action: &str,
    target: &str,
    detail: &str,
    now: i64,
) -> crate::StoreResult<()> {
    sql("INSERT INTO audit_log (actor_id, action, target, detail, created_at) \
         VALUES ($1, $2, $3, $4, $5)")
    .bind(actor.0)
    .bind(action)
    .bind(target)
    .bind(detail)
    .bind(now)
    .execute(&mut *conn)
    .await?;
    Ok(())
}
