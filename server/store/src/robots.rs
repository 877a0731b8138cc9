//! Robot cells: registration, tokens, live connections, holds, self-checks and history.

use async_trait::async_trait;

use crate::accounts::audit_insert;
use crate::db::{Exec, sql};
use crate::{AuditActor, Hold, NewRobot, Robot, RobotEvent, RobotWear, SqlStore, StoreError, StoreResult};

/// Robot cells: registration, tokens, live connections, holds, self-checks and history.
#[async_trait]
pub trait RobotStore: Send + Sync {
    /// Registers a robot (audited). Conflict when the name is taken.
    async fn create_robot(&self, new: NewRobot, actor: AuditActor) -> StoreResult<Robot>;
    async fn robots(&self) -> StoreResult<Vec<Robot>>;
    async fn robot(&self, id: i64) -> StoreResult<Option<Robot>>;
    async fn robot_by_token(&self, token_hash: &str) -> StoreResult<Option<Robot>>;
    /// Replaces the robot's token (audited); the old token stops working at once.
    async fn rotate_robot_token(&self, actor: AuditActor, id: i64, token_hash: &str, token_prefix: &str) -> StoreResult<Robot>;
    /// Records a new live connection, replacing any previous one; `via` is the base URL of the
    /// server holding it.
    async fn robot_connected(&self, id: i64, connection_id: &str, cameras: &[String], agent: &str, via: &str, now: i64) -> StoreResult<()>;
    /// Refreshes a live connection. `false` when `connection_id` is no longer the robot's
    /// current connection (it was replaced, or the token rotated).
    async fn robot_heartbeat(&self, id: i64, connection_id: &str, busy: bool, now: i64) -> StoreResult<bool>;
    /// Ends a connection if it is still the current one.
    async fn robot_disconnected(&self, id: i64, connection_id: &str, reason: &str, now: i64) -> StoreResult<()>;
    /// Puts a robot on hold or clears it, with a history entry (and an audit entry when an
    /// admin did it).
    async fn set_robot_hold(&self, actor: Option<AuditActor>, id: i64, hold: Option<Hold>, reason: &str) -> StoreResult<Robot>;
    /// Records a self-check; a failed one quarantines the robot.
    async fn record_self_check(&self, id: i64, passed: bool, detail: &str) -> StoreResult<Robot>;
    /// Adds an entry to the robot's history.
    async fn record_robot_event(&self, id: i64, kind: &str, detail: &str) -> StoreResult<()>;
    /// Newest first.
    async fn robot_events(&self, id: i64, limit: i64) -> StoreResult<Vec<RobotEvent>>;
    /// Every robot's events of `kinds` since `since`, newest first.
    async fn recent_robot_events(&self, kinds: &[&str], since: i64, limit: i64) -> StoreResult<Vec<RobotEvent>>;
    /// Each robot's latest self-check (passed or failed), if it ever had one.
    async fn last_self_checks(&self) -> StoreResult<Vec<RobotEvent>>;
    /// Each robot's wear and use so far (every robot, including unused ones, or only
    /// `robot_id`), by robot id.
    async fn robot_wear(&self, robot_id: Option<i64>) -> StoreResult<Vec<RobotWear>>;
}

#[async_trait]
impl RobotStore for SqlStore {
    async fn create_robot(&self, new: NewRobot, actor: AuditActor) -> StoreResult<Robot> {
        let now = crate::now_millis();
        let tasks: Vec<&str> = new.tasks.iter().map(|t| t.as_str()).collect();
        let mut tx = self.db.begin_write().await?;
        let robot: Robot = sql(concat!(
            "INSERT INTO robots (name, robot_type, sim, tasks, token_hash, token_prefix, created_at, cell_class) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8) \
             RETURNING ",
            crate::columns::robot_columns!()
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
        audit_insert(&mut tx, actor, "robot.create", &crate::robots::robot_target(&robot), &detail, now).await?;
        tx.commit().await?;
        Ok(robot)
    }

    async fn robots(&self) -> StoreResult<Vec<Robot>> {
        Ok(sql(concat!("SELECT ", crate::columns::robot_columns!(), " FROM robots ORDER BY name")).fetch_all(&self.db).await?)
    }

    async fn robot(&self, id: i64) -> StoreResult<Option<Robot>> {
        Ok(sql(concat!("SELECT ", crate::columns::robot_columns!(), " FROM robots WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.db)
            .await?)
    }

    async fn robot_by_token(&self, token_hash: &str) -> StoreResult<Option<Robot>> {
        Ok(sql(concat!("SELECT ", crate::columns::robot_columns!(), " FROM robots WHERE token_hash = $1"))
            .bind(token_hash)
            .fetch_optional(&self.db)
            .await?)
    }

    async fn rotate_robot_token(&self, actor: AuditActor, id: i64, token_hash: &str, token_prefix: &str) -> StoreResult<Robot> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        // Dropping the connection id makes the old worker's next heartbeat fail.
        let robot: Robot = sql(concat!(
            "UPDATE robots SET token_hash = $2, token_prefix = $3, connection_id = NULL, busy = FALSE \
             WHERE id = $1 \
             RETURNING ",
            crate::columns::robot_columns!()
        ))
        .bind(id)
        .bind(token_hash)
        .bind(token_prefix)
        .fetch_optional(&mut tx)
        .await?
        .ok_or(StoreError::NotFound("robot"))?;
        event_insert(&mut tx, id, "token_rotated", "a new token was issued; the old one no longer works", now).await?;
        audit_insert(&mut tx, actor, "robot.token", &crate::robots::robot_target(&robot), "", now).await?;
        tx.commit().await?;
        Ok(robot)
    }

    async fn robot_connected(&self, id: i64, connection_id: &str, cameras: &[String], agent: &str, via: &str, now: i64) -> StoreResult<()> {
        let mut tx = self.db.begin_write().await?;
        let done = sql("UPDATE robots SET connection_id = $2, cameras = $3, agent = $4, last_seen_at = $5, busy = FALSE, \
             connected_via = $6 WHERE id = $1")
        .bind(id)
        .bind(connection_id)
        .bind(cameras.join(","))
        .bind(agent)
        .bind(now)
        .bind(via)
        .execute(&mut tx)
        .await?;
        if done == 0 {
            return Err(StoreError::NotFound("robot"));
        }
        event_insert(&mut tx, id, "connected", agent, now).await?;
        tx.commit().await?;
        Ok(())
    }

    async fn robot_heartbeat(&self, id: i64, connection_id: &str, busy: bool, now: i64) -> StoreResult<bool> {
        let done = sql("UPDATE robots SET last_seen_at = $3, busy = $4 WHERE id = $1 AND connection_id = $2")
            .bind(id)
            .bind(connection_id)
            .bind(now)
            .bind(busy)
            .execute(&self.db)
            .await?;
        Ok(done == 1)
    }

    async fn robot_disconnected(&self, id: i64, connection_id: &str, reason: &str, now: i64) -> StoreResult<()> {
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

    async fn set_robot_hold(&self, actor: Option<AuditActor>, id: i64, hold: Option<Hold>, reason: &str) -> StoreResult<Robot> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let robot: Robot = sql(concat!(
            "UPDATE robots SET hold = $2 WHERE id = $1 \
             RETURNING ",
            crate::columns::robot_columns!()
        ))
        .bind(id)
        .bind(hold.map(|h| h.as_str()))
        .fetch_optional(&mut tx)
        .await?
        .ok_or(StoreError::NotFound("robot"))?;
        let kind = hold.map(|h| h.as_str()).unwrap_or("cleared");
        event_insert(&mut tx, id, kind, reason, now).await?;
        if let Some(actor) = actor {
            audit_insert(&mut tx, actor, &format!("robot.{kind}"), &crate::robots::robot_target(&robot), reason, now).await?;
        }
        tx.commit().await?;
        Ok(robot)
    }

    async fn record_self_check(&self, id: i64, passed: bool, detail: &str) -> StoreResult<Robot> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let kind = if passed { "self_check_passed" } else { "self_check_failed" };
        event_insert(&mut tx, id, kind, detail, now).await?;
        let text = if passed {
            concat!("SELECT ", crate::columns::robot_columns!(), " FROM robots WHERE id = $1")
        } else {
            concat!(
                "UPDATE robots SET hold = 'quarantined' WHERE id = $1 \
             RETURNING ",
                crate::columns::robot_columns!()
            )
        };
        let robot: Robot = sql(text).bind(id).fetch_optional(&mut tx).await?.ok_or(StoreError::NotFound("robot"))?;
        if !passed {
            event_insert(&mut tx, id, "quarantined", "self-check failed", now).await?;
        }
        tx.commit().await?;
        Ok(robot)
    }

    async fn record_robot_event(&self, id: i64, kind: &str, detail: &str) -> StoreResult<()> {
        event_insert(&mut &self.db, id, kind, detail, crate::now_millis()).await
    }

    async fn robot_wear(&self, robot_id: Option<i64>) -> StoreResult<Vec<RobotWear>> {
        // PostgreSQL sums BIGINTs as NUMERIC: cast back.
        Ok(sql("SELECT r.id AS robot_id, r.name AS robot, r.cell_class, \
               (SELECT COUNT(*) FROM trial_provenance p WHERE p.robot_id = r.id) AS trials, \
               COUNT(e.id) AS episodes, \
               CAST(COALESCE(SUM(e.steps), 0) AS BIGINT) AS control_steps, \
               CAST(COALESCE(SUM(e.motion_ms), 0) AS BIGINT) AS motion_ms, \
               CAST(COALESCE(SUM(e.gripper_cycles), 0) AS BIGINT) AS gripper_cycles \
             FROM robots r LEFT JOIN episodes e ON e.robot_id = r.id WHERE ($1 IS NULL OR r.id = $1) \
             GROUP BY r.id, r.name, r.cell_class ORDER BY r.id")
        .bind(robot_id)
        .fetch_all(&self.db)
        .await?)
    }

    async fn robot_events(&self, id: i64, limit: i64) -> StoreResult<Vec<RobotEvent>> {
        Ok(sql("SELECT id, robot_id, kind, detail, created_at FROM robot_events \
             WHERE robot_id = $1 ORDER BY id DESC LIMIT $2")
        .bind(id)
        .bind(limit)
        .fetch_all(&self.db)
        .await?)
    }

    async fn recent_robot_events(&self, kinds: &[&str], since: i64, limit: i64) -> StoreResult<Vec<RobotEvent>> {
        let mut events: Vec<RobotEvent> = Vec::new();
        // One indexed query per kind (a handful), merged: no dialect-specific array binding.
        for kind in kinds {
            let mut some: Vec<RobotEvent> = sql("SELECT id, robot_id, kind, detail, created_at FROM robot_events \
                 WHERE kind = $1 AND created_at >= $2 ORDER BY id DESC LIMIT $3")
            .bind(*kind)
            .bind(since)
            .bind(limit)
            .fetch_all(&self.db)
            .await?;
            events.append(&mut some);
        }
        events.sort_by_key(|e| std::cmp::Reverse(e.id));
        events.truncate(limit.max(0) as usize);
        Ok(events)
    }

    async fn last_self_checks(&self) -> StoreResult<Vec<RobotEvent>> {
        // The kinds `record_self_check` writes.
        Ok(sql("SELECT e.id, e.robot_id, e.kind, e.detail, e.created_at FROM robot_events e \
             WHERE e.id = (SELECT MAX(x.id) FROM robot_events x \
                           WHERE x.robot_id = e.robot_id AND x.kind IN ('self_check_passed', 'self_check_failed')) \
             ORDER BY e.robot_id")
        .fetch_all(&self.db)
        .await?)
    }
}

pub(crate) async fn event_insert(conn: &mut impl Exec, robot_id: i64, kind: &str, detail: &str, now: i64) -> StoreResult<()> {
    sql("INSERT INTO robot_events (robot_id, kind, detail, created_at) VALUES ($1, $2, $3, $4)")
        .bind(robot_id)
        .bind(kind)
        .bind(detail)
        .bind(now)
        .execute(&mut *conn)
        .await?;
    Ok(())
}

/// How the audit log names a robot.
pub(crate) fn robot_target(r: &Robot) -> String {
    r.audit_target()
}
