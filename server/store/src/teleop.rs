//! Teleoperation: robot modes and the console sessions that hold a robot's exclusive control
//! lock (SPEC §5). The lock lives in the database, so servers sharing it agree on who drives.

use async_trait::async_trait;

use crate::accounts::audit_insert;
use crate::db::sql;
use crate::robots::{event_insert, robot_target};
use crate::{AuditActor, Robot, RobotMode, SqlStore, StoreError, StoreResult, TeleopSession};

/// Robot modes and console sessions.
#[async_trait]
pub trait TeleopStore: Send + Sync {
    /// Sets a robot's mode with a history and an audit entry. Refuses [`StoreError::RobotBusy`]
    /// when leaving evaluation while a trial runs on it (the lease is checked under the same
    /// lock, so a trial cannot be leased meanwhile); leaving teleop closes any open session.
    async fn set_robot_mode(&self, actor: AuditActor, id: i64, mode: RobotMode, reason: &str) -> StoreResult<Robot>;
    /// Opens a console session holding the robot's control lock until `now + ttl_ms`.
    /// Refuses [`StoreError::WrongState`] unless the robot is in teleop mode and not
    /// quarantined, [`StoreError::RobotBusy`] while a trial runs on it, and
    /// [`StoreError::TeleopInUse`] while another operator's session holds an unexpired lock,
    /// unless `take_over` (an admin) closes that one first; the same operator's own session is
    /// taken over (a reload). Expired sessions are closed on the way.
    async fn open_teleop_session(
        &self,
        id: &str,
        robot_id: i64,
        user_id: i64,
        take_over: bool,
        now: i64,
        ttl_ms: i64,
    ) -> StoreResult<TeleopSession>;
    /// Extends an open session's lock; `false` when it is no longer open (closed, taken over,
    /// expired and replaced).
    async fn renew_teleop_session(&self, id: &str, now: i64, ttl_ms: i64) -> StoreResult<bool>;
    /// Closes a session if it is open; `false` when it already was closed.
    async fn close_teleop_session(&self, id: &str, reason: &str, now: i64) -> StoreResult<bool>;
    async fn teleop_session(&self, id: &str) -> StoreResult<Option<TeleopSession>>;
    /// The session holding the robot's lock at `now`, if any.
    async fn active_teleop_session(&self, robot_id: i64, now: i64) -> StoreResult<Option<TeleopSession>>;
    /// Notes that a session reached take number `take` (never lowers it).
    async fn note_teleop_take(&self, id: &str, take: u32) -> StoreResult<()>;
    /// The highest take number the operator's sessions on the robot reached (0: none yet).
    async fn last_teleop_take(&self, robot_id: i64, user_id: i64) -> StoreResult<u32>;
    /// What session `id` collects: `collection` if this is its first take (set atomically, so
    /// two uploads cannot both be first), else what its first take set. `NotFound` without
    /// such a session.
    async fn claim_session_collection(&self, id: &str, collection: &str) -> StoreResult<String>;
}

#[async_trait]
impl TeleopStore for SqlStore {
    async fn set_robot_mode(&self, actor: AuditActor, id: i64, mode: RobotMode, reason: &str) -> StoreResult<Robot> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let lock = tx.dialect().row_lock;
        let current: Option<String> =
            sql(sqlx::AssertSqlSafe(format!("SELECT mode FROM robots WHERE id = $1{lock}"))).bind(id).scalar_optional(&mut tx).await?;
        let current: RobotMode = current
            .ok_or(StoreError::NotFound("robot"))?
            .parse()
            .map_err(|e: portal_protocol::UnknownValue| StoreError::Conflict(e.to_string()))?;
        if mode != RobotMode::Evaluation
            && let Some(trial_id) = running_trial(&mut tx, id).await?
        {
            return Err(StoreError::RobotBusy { trial_id });
        }
        let robot: Robot = sql(concat!("UPDATE robots SET mode = $2 WHERE id = $1 RETURNING ", crate::columns::robot_columns!()))
            .bind(id)
            .bind(mode.as_str())
            .fetch_one(&mut tx)
            .await?;
        if current == RobotMode::Teleop && mode != RobotMode::Teleop {
            sql("UPDATE teleop_sessions SET state = 'closed', ended_at = $2, end_reason = 'the robot left teleop mode' \
                 WHERE robot_id = $1 AND state = 'open'")
            .bind(id)
            .bind(now)
            .execute(&mut tx)
            .await?;
        }
        event_insert(&mut tx, id, &format!("mode_{mode}"), reason, now).await?;
        audit_insert(&mut tx, actor, &format!("robot.mode.{mode}"), &robot_target(&robot), reason, now).await?;
        tx.commit().await?;
        Ok(robot)
    }

    async fn open_teleop_session(
        &self,
        id: &str,
        robot_id: i64,
        user_id: i64,
        take_over: bool,
        now: i64,
        ttl_ms: i64,
    ) -> StoreResult<TeleopSession> {
        let mut tx = self.db.begin_write().await?;
        let lock = tx.dialect().row_lock;
        let robot: Robot = sql(sqlx::AssertSqlSafe(format!("SELECT {} FROM robots WHERE id = $1{lock}", crate::columns::robot_columns!())))
            .bind(robot_id)
            .fetch_optional(&mut tx)
            .await?
            .ok_or(StoreError::NotFound("robot"))?;
        if robot.mode != RobotMode::Teleop || robot.hold().is_some() {
            let state = match robot.hold() {
                Some(h) => h.to_string(),
                None => format!("in {} mode", robot.mode),
            };
            return Err(StoreError::WrongState { what: "robot", state, allowed: "teleop-mode", action: "driven from the console" });
        }
        if let Some(trial_id) = running_trial(&mut tx, robot_id).await? {
            return Err(StoreError::RobotBusy { trial_id });
        }
        sql("UPDATE teleop_sessions SET state = 'closed', ended_at = $2, end_reason = 'the lock expired' \
             WHERE robot_id = $1 AND state = 'open' AND expires_at < $2")
        .bind(robot_id)
        .bind(now)
        .execute(&mut tx)
        .await?;
        let holder: Option<TeleopSession> =
            sql(concat!(crate::columns::teleop_session_select!(), "WHERE s.robot_id = $1 AND s.state = 'open'"))
                .bind(robot_id)
                .fetch_optional(&mut tx)
                .await?;
        let me: String = sql("SELECT email FROM users WHERE id = $1").bind(user_id).scalar(&mut tx).await?;
        if let Some(h) = holder {
            // The same operator opening a console again (a reload, a second tab, a link that
            // died without a goodbye) takes their own lock over.
            if !take_over && h.user_id != user_id {
                return Err(StoreError::TeleopInUse { by: h.operator_email, since_ms: h.started_at });
            }
            let why = if h.user_id == user_id { format!("reopened by {me}") } else { format!("taken over by {me}") };
            sql("UPDATE teleop_sessions SET state = 'closed', ended_at = $2, end_reason = $3 WHERE id = $1")
                .bind(&h.id)
                .bind(now)
                .bind(&why)
                .execute(&mut tx)
                .await?;
            if h.user_id != user_id {
                event_insert(&mut tx, robot_id, "teleop_taken_over", &format!("{why} from {}", h.operator_email), now).await?;
                audit_insert(&mut tx, AuditActor::user(user_id), "robot.teleop.take_over", &robot_target(&robot), &h.operator_email, now)
                    .await?;
            }
        }
        sql("INSERT INTO teleop_sessions (id, robot_id, user_id, state, started_at, expires_at) VALUES ($1, $2, $3, 'open', $4, $5)")
            .bind(id)
            .bind(robot_id)
            .bind(user_id)
            .bind(now)
            .bind(now + ttl_ms)
            .execute(&mut tx)
            .await
            .map_err(|e| crate::error::conflict_on_unique(e, "another console took the robot at the same moment"))?;
        event_insert(&mut tx, robot_id, "teleop_started", &format!("console session of {me}"), now).await?;
        let session = sql(concat!(crate::columns::teleop_session_select!(), "WHERE s.id = $1")).bind(id).fetch_one(&mut tx).await?;
        tx.commit().await?;
        Ok(session)
    }

    async fn note_teleop_take(&self, id: &str, take: u32) -> StoreResult<()> {
        sql("UPDATE teleop_sessions SET takes = $2 WHERE id = $1 AND takes < $2").bind(id).bind(i64::from(take)).execute(&self.db).await?;
        Ok(())
    }

    async fn last_teleop_take(&self, robot_id: i64, user_id: i64) -> StoreResult<u32> {
        let last: Option<i64> = sql("SELECT MAX(takes) FROM teleop_sessions WHERE robot_id = $1 AND user_id = $2")
            .bind(robot_id)
            .bind(user_id)
            .scalar(&self.db)
            .await?;
        Ok(u32::try_from(last.unwrap_or(0)).unwrap_or(u32::MAX))
    }

    async fn claim_session_collection(&self, id: &str, collection: &str) -> StoreResult<String> {
        let mut tx = self.db.begin_write().await?;
        sql("UPDATE teleop_sessions SET collection = $2 WHERE id = $1 AND collection IS NULL")
            .bind(id)
            .bind(collection)
            .execute(&mut tx)
            .await?;
        let current: Option<Option<String>> =
            sql("SELECT collection FROM teleop_sessions WHERE id = $1").bind(id).scalar_optional(&mut tx).await?;
        tx.commit().await?;
        current.flatten().ok_or(StoreError::NotFound("console session"))
    }

    async fn renew_teleop_session(&self, id: &str, now: i64, ttl_ms: i64) -> StoreResult<bool> {
        let n = sql("UPDATE teleop_sessions SET expires_at = $2 WHERE id = $1 AND state = 'open'")
            .bind(id)
            .bind(now + ttl_ms)
            .execute(&self.db)
            .await?;
        Ok(n == 1)
    }

    async fn close_teleop_session(&self, id: &str, reason: &str, now: i64) -> StoreResult<bool> {
        let mut tx = self.db.begin_write().await?;
        let robot_id: Option<i64> =
            sql("UPDATE teleop_sessions SET state = 'closed', ended_at = $2, end_reason = $3 WHERE id = $1 AND state = 'open' RETURNING robot_id")
                .bind(id)
                .bind(now)
                .bind(reason)
                .scalar_optional(&mut tx)
                .await?;
        if let Some(robot_id) = robot_id {
            event_insert(&mut tx, robot_id, "teleop_ended", reason, now).await?;
        }
        tx.commit().await?;
        Ok(robot_id.is_some())
    }

    async fn teleop_session(&self, id: &str) -> StoreResult<Option<TeleopSession>> {
        Ok(sql(concat!(crate::columns::teleop_session_select!(), "WHERE s.id = $1")).bind(id).fetch_optional(&self.db).await?)
    }

    async fn active_teleop_session(&self, robot_id: i64, now: i64) -> StoreResult<Option<TeleopSession>> {
        Ok(sql(concat!(crate::columns::teleop_session_select!(), "WHERE s.robot_id = $1 AND s.state = 'open' AND s.expires_at >= $2"))
            .bind(robot_id)
            .bind(now)
            .fetch_optional(&self.db)
            .await?)
    }
}

async fn running_trial(tx: &mut crate::db::Tx, robot_id: i64) -> StoreResult<Option<i64>> {
    Ok(sql("SELECT id FROM trials WHERE robot_id = $1 AND state = 'running' LIMIT 1").bind(robot_id).scalar_optional(&mut *tx).await?)
}
