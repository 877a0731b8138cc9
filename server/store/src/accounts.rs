//! Accounts: users, browser sessions, API tokens and the audit log.

use async_trait::async_trait;

use crate::db::{Exec, Tx, sql};
use crate::{
    ApiToken, AuditActor, AuditEntry, Credentials, NewApiToken, NewSession, NewUser, Role, Session, SqlStore, StoreError, StoreResult, User,
};

#[derive(sqlx::FromRow)]
struct SessionRow {
    #[sqlx(flatten)]
    user: User,
    csrf_token: String,
    expires_at: i64,
}

#[derive(sqlx::FromRow)]
struct CredentialsRow {
    #[sqlx(flatten)]
    user: User,
    password_hash: String,
}

/// Accounts: users, browser sessions, API tokens and the audit log.
#[async_trait]
pub trait AccountStore: Send + Sync {
    /// Fails with [`StoreError::Conflict`] when the email is taken. `actor` is recorded in the
    /// audit log when an admin (or the command line, `None`) creates the account.
    async fn create_user(&self, new: NewUser, audit: Option<AuditActor>) -> StoreResult<User>;
    async fn user(&self, id: i64) -> StoreResult<Option<User>>;
    async fn credentials_by_email(&self, email: &str) -> StoreResult<Option<Credentials>>;
    async fn list_users(&self) -> StoreResult<Vec<User>>;
    async fn set_display_name(&self, user_id: i64, display_name: &str) -> StoreResult<User>;
    /// Changes a role and records it in the audit log. Refuses to demote the last active admin.
    async fn set_user_role(&self, actor: AuditActor, user_id: i64, role: Role) -> StoreResult<User>;
    /// Disables (ending all sessions) or re-enables an account, recorded in the audit log.
    /// Refuses to disable the last active admin.
    async fn set_user_disabled(&self, actor: AuditActor, user_id: i64, disabled: bool) -> StoreResult<User>;
    async fn create_session(&self, new: NewSession) -> StoreResult<()>;
    /// The live session with this token hash and its (enabled) user.
    async fn session(&self, token_hash: &str, now: i64) -> StoreResult<Option<Session>>;
    async fn delete_session(&self, token_hash: &str) -> StoreResult<()>;
    /// Removes expired sessions; returns how many.
    async fn purge_expired_sessions(&self, now: i64) -> StoreResult<u64>;
    async fn create_api_token(&self, new: NewApiToken) -> StoreResult<ApiToken>;
    async fn list_api_tokens(&self, user_id: i64) -> StoreResult<Vec<ApiToken>>;
    /// Revokes one of the user's own tokens. Not found if it is not theirs.
    async fn revoke_api_token(&self, user_id: i64, token_id: i64, now: i64) -> StoreResult<()>;
    /// The enabled user owning a live (unrevoked, unexpired) token; marks it used.
    async fn user_by_api_token(&self, token_hash: &str, now: i64) -> StoreResult<Option<User>>;
    async fn audit_log(&self, limit: i64) -> StoreResult<Vec<AuditEntry>>;
    /// Audits an admin action that writes nothing else here (an e-stop, a request sent to a
    /// robot); actions that change rows audit inside their own transaction instead.
    async fn record_audit(&self, actor: AuditActor, action: &str, target: &str, detail: &str) -> StoreResult<()>;
}

#[async_trait]
impl AccountStore for SqlStore {
    async fn create_user(&self, new: NewUser, audit: Option<AuditActor>) -> StoreResult<User> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let user: User = sql(concat!(
            "INSERT INTO users (email, display_name, password_hash, role, created_at) \
             VALUES ($1, $2, $3, $4, $5) \
             RETURNING ",
            crate::columns::user_columns!()
        ))
        .bind(&new.email)
        .bind(&new.display_name)
        .bind(&new.password_hash)
        .bind(new.role.as_str())
        .bind(now)
        .fetch_one(&mut tx)
        .await
        .map_err(|e| crate::error::conflict_on_unique(e, "an account with this email already exists"))?;
        if let Some(actor) = audit {
            audit_insert(&mut tx, actor, "user.create", &crate::accounts::user_target(&user), &format!("role={}", user.role), now).await?;
        }
        tx.commit().await?;
        Ok(user)
    }

    async fn user(&self, id: i64) -> StoreResult<Option<User>> {
        Ok(sql(concat!("SELECT ", crate::columns::user_columns!(), " FROM users WHERE id = $1")).bind(id).fetch_optional(&self.db).await?)
    }

    async fn credentials_by_email(&self, email: &str) -> StoreResult<Option<Credentials>> {
        let row: Option<CredentialsRow> = sql(concat!(
            "SELECT ",
            crate::columns::user_columns!(),
            ", password_hash \
             FROM users WHERE email = $1"
        ))
        .bind(email)
        .fetch_optional(&self.db)
        .await?;
        Ok(row.map(|r| Credentials { user: r.user, password_hash: r.password_hash }))
    }

    async fn list_users(&self) -> StoreResult<Vec<User>> {
        Ok(sql(concat!("SELECT ", crate::columns::user_columns!(), " FROM users ORDER BY id")).fetch_all(&self.db).await?)
    }

    async fn set_display_name(&self, user_id: i64, display_name: &str) -> StoreResult<User> {
        sql(concat!(
            "UPDATE users SET display_name = $2 WHERE id = $1 \
             RETURNING ",
            crate::columns::user_columns!()
        ))
        .bind(user_id)
        .bind(display_name)
        .fetch_optional(&self.db)
        .await?
        .ok_or(StoreError::NotFound("user"))
    }

    async fn set_user_role(&self, actor: AuditActor, user_id: i64, role: Role) -> StoreResult<User> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let target = admin_change_target(&mut tx, user_id, role == Role::Admin).await?;
        let user: User = sql(concat!(
            "UPDATE users SET role = $2 WHERE id = $1 \
             RETURNING ",
            crate::columns::user_columns!()
        ))
        .bind(user_id)
        .bind(role.as_str())
        .fetch_one(&mut tx)
        .await?;
        audit_insert(&mut tx, actor, "user.role", &crate::accounts::user_target(&user), &format!("{} -> {}", target.role, role), now)
            .await?;
        tx.commit().await?;
        Ok(user)
    }

    async fn set_user_disabled(&self, actor: AuditActor, user_id: i64, disabled: bool) -> StoreResult<User> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        admin_change_target(&mut tx, user_id, !disabled).await?;
        let user: User = sql(concat!(
            "UPDATE users SET disabled = $2 WHERE id = $1 \
             RETURNING ",
            crate::columns::user_columns!()
        ))
        .bind(user_id)
        .bind(disabled)
        .fetch_one(&mut tx)
        .await?;
        if disabled {
            sql("DELETE FROM sessions WHERE user_id = $1").bind(user_id).execute(&mut tx).await?;
        }
        let action = if disabled { "user.disable" } else { "user.enable" };
        audit_insert(&mut tx, actor, action, &crate::accounts::user_target(&user), "", now).await?;
        tx.commit().await?;
        Ok(user)
    }

    async fn create_session(&self, new: NewSession) -> StoreResult<()> {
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

    async fn session(&self, token_hash: &str, now: i64) -> StoreResult<Option<Session>> {
        let row: Option<SessionRow> = sql(concat!(
            "SELECT ",
            crate::columns::user_columns_of_u!(),
            ", s.csrf_token, s.expires_at \
             FROM sessions s JOIN users u ON u.id = s.user_id \
             WHERE s.token_hash = $1 AND s.expires_at > $2 AND u.disabled = FALSE"
        ))
        .bind(token_hash)
        .bind(now)
        .fetch_optional(&self.db)
        .await?;
        Ok(row.map(|r| Session { user: r.user, csrf_token: r.csrf_token, expires_at: r.expires_at }))
    }

    async fn delete_session(&self, token_hash: &str) -> StoreResult<()> {
        sql("DELETE FROM sessions WHERE token_hash = $1").bind(token_hash).execute(&self.db).await?;
        Ok(())
    }

    async fn purge_expired_sessions(&self, now: i64) -> StoreResult<u64> {
        Ok(sql("DELETE FROM sessions WHERE expires_at <= $1").bind(now).execute(&self.db).await?)
    }

    async fn create_api_token(&self, new: NewApiToken) -> StoreResult<ApiToken> {
        Ok(sql(concat!(
            "INSERT INTO api_tokens (user_id, name, token_hash, prefix, created_at, expires_at) \
             VALUES ($1, $2, $3, $4, $5, $6) \
             RETURNING ",
            crate::columns::api_token_columns!()
        ))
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

    async fn list_api_tokens(&self, user_id: i64) -> StoreResult<Vec<ApiToken>> {
        Ok(sql(concat!("SELECT ", crate::columns::api_token_columns!(), " FROM api_tokens WHERE user_id = $1 ORDER BY id DESC"))
            .bind(user_id)
            .fetch_all(&self.db)
            .await?)
    }

    async fn revoke_api_token(&self, user_id: i64, token_id: i64, now: i64) -> StoreResult<()> {
        let done = sql("UPDATE api_tokens SET revoked_at = COALESCE(revoked_at, $3) \
             WHERE id = $1 AND user_id = $2")
        .bind(token_id)
        .bind(user_id)
        .bind(now)
        .execute(&self.db)
        .await?;
        if done == 0 {
            return Err(StoreError::NotFound("API token"));
        }
        Ok(())
    }

    async fn user_by_api_token(&self, token_hash: &str, now: i64) -> StoreResult<Option<User>> {
        #[derive(sqlx::FromRow)]
        struct Row {
            #[sqlx(flatten)]
            user: User,
            token_id: i64,
            last_used_at: Option<i64>,
        }
        let row: Option<Row> = sql(concat!(
            "SELECT ",
            crate::columns::user_columns_of_u!(),
            ", t.id AS token_id, t.last_used_at \
             FROM api_tokens t JOIN users u ON u.id = t.user_id \
             WHERE t.token_hash = $1 AND t.revoked_at IS NULL \
               AND (t.expires_at IS NULL OR t.expires_at > $2) AND u.disabled = FALSE"
        ))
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

    async fn audit_log(&self, limit: i64) -> StoreResult<Vec<AuditEntry>> {
        Ok(sql("SELECT a.id, a.actor_id, u.email AS actor_email, a.action, a.target, a.detail, \
                    a.created_at \
             FROM audit_log a LEFT JOIN users u ON u.id = a.actor_id \
             ORDER BY a.id DESC LIMIT $1")
        .bind(limit)
        .fetch_all(&self.db)
        .await?)
    }

    async fn record_audit(&self, actor: AuditActor, action: &str, target: &str, detail: &str) -> StoreResult<()> {
        audit_insert(&mut &self.db, actor, action, target, detail, crate::now_millis()).await
    }
}

/// Inside a write transaction: locks the active admins, loads the user about to change
/// and refuses when the change would leave no active admin.
pub(crate) async fn admin_change_target(conn: &mut Tx, user_id: i64, stays_active_admin: bool) -> StoreResult<User> {
    let admins: Vec<i64> = sql(conn.dialect().lock_active_admins).scalars(&mut *conn).await?;
    let target: User = sql(concat!("SELECT ", crate::columns::user_columns!(), " FROM users WHERE id = $1"))
        .bind(user_id)
        .fetch_optional(&mut *conn)
        .await?
        .ok_or(StoreError::NotFound("user"))?;
    crate::accounts::check_last_admin(&target, &admins, stays_active_admin)?;
    Ok(target)
}

pub(crate) async fn audit_insert(
    conn: &mut impl Exec,
    actor: AuditActor,
    action: &str,
    target: &str,
    detail: &str,
    now: i64,
) -> StoreResult<()> {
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

/// How the audit log names a user.
pub(crate) fn user_target(u: &User) -> String {
    format!("user #{} <{}>", u.id, u.email)
}

/// The rule both role changes and disabling enforce: an admin account can only stop being an
/// active admin while another active admin remains.
pub(crate) fn check_last_admin(target: &User, active_admin_ids: &[i64], stays_active_admin: bool) -> Result<(), StoreError> {
    let is_active_admin = target.role == Role::Admin && !target.disabled;
    if is_active_admin && !stays_active_admin && active_admin_ids.iter().all(|&id| id == target.id) {
        return Err(StoreError::LastAdmin);
    }
    Ok(())
}
