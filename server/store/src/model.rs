//! Rows as the rest of the portal sees them. Timestamps are Unix milliseconds, UTC.

use portal_protocol::Role;
use serde::Serialize;

pub fn now_millis() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct User {
    pub id: i64,
    pub email: String,
    pub display_name: String,
    #[sqlx(try_from = "String")]
    pub role: Role,
    pub disabled: bool,
    pub created_at: i64,
}

#[derive(Debug, Clone)]
pub struct NewUser {
    /// Already normalised (trimmed, lower-case) and validated by the caller.
    pub email: String,
    pub display_name: String,
    /// A PHC-format argon2id hash.
    pub password_hash: String,
    pub role: Role,
}

/// A user together with the password hash, for login only.
#[derive(Debug, Clone)]
pub struct Credentials {
    pub user: User,
    pub password_hash: String,
}

/// Who performed an audited action: a signed-in admin, or `None` for the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AuditActor(pub Option<i64>);

impl AuditActor {
    pub const CLI: AuditActor = AuditActor(None);
    pub fn user(id: i64) -> Self {
        AuditActor(Some(id))
    }
}

#[derive(Debug, Clone)]
pub struct NewSession {
    /// SHA-256 (hex) of the cookie value; the cookie itself is never stored.
    pub token_hash: String,
    pub user_id: i64,
    pub csrf_token: String,
    pub created_at: i64,
    pub expires_at: i64,
}

#[derive(Debug, Clone)]
pub struct Session {
    pub user: User,
    pub csrf_token: String,
    pub expires_at: i64,
}

#[derive(Debug, Clone)]
pub struct NewApiToken {
    pub user_id: i64,
    pub name: String,
    /// SHA-256 (hex) of the secret.
    pub token_hash: String,
    /// The first characters of the secret, shown in lists so users can tell tokens apart.
    pub prefix: String,
    pub created_at: i64,
    pub expires_at: Option<i64>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct ApiToken {
    pub id: i64,
    pub user_id: i64,
    pub name: String,
    pub prefix: String,
    pub created_at: i64,
    pub expires_at: Option<i64>,
    pub last_used_at: Option<i64>,
    pub revoked_at: Option<i64>,
}

impl ApiToken {
    pub fn is_live(&self, now: i64) -> bool {
        self.revoked_at.is_none() && self.expires_at.is_none_or(|t| t > now)
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct AuditEntry {
    pub id: i64,
    pub actor_id: Option<i64>,
    /// The actor's email at read time; `None` for command-line actions.
    pub actor_email: Option<String>,
    pub action: String,
    pub target: String,
    pub detail: String,
    pub created_at: i64,
}
