//! Persistence for the portal.
//!
//! [`Store`] is the one interface the web app and the admin commands use for relational data.
//! [`SqlStore`] implements it once, on SQLite (the embedded default, [`SqliteStore::open`]) or
//! PostgreSQL (for several servers at scale, [`PostgresStore::connect`]); the same tests run
//! on both. Large artifacts go to the [`BlobStore`].

mod backend;
pub mod blob;
mod db;
mod error;
pub mod model;
mod postgres;
pub mod queue;
mod sqlite;

use std::sync::Arc;

use async_trait::async_trait;
use portal_protocol::{CellClass, Role};

pub use blob::{BlobConfig, BlobStore};
pub use error::{StoreError, StoreResult};
pub use model::*;
pub use postgres::PostgresStore;
pub use queue::{LeaseTerms, QueueSnapshot, QueuedTrial, Usage};
pub use sqlite::SqliteStore;

/// Where relational data lives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DatabaseConfig {
    /// A SQLite file, created on first use.
    Sqlite { path: std::path::PathBuf },
    /// A `postgres://` URL.
    Postgres { url: String },
}

impl DatabaseConfig {
    pub fn describe(&self) -> String {
        match self {
            DatabaseConfig::Sqlite { path } => format!("sqlite:{}", path.display()),
            DatabaseConfig::Postgres { url } => match url::Url::parse(url) {
                // Never log the password.
                Ok(mut u) => {
                    let _ = u.set_password(None);
                    u.to_string()
                }
                Err(_) => "postgres:<unparsable url>".into(),
            },
        }
    }
}

/// The relational store on either backend; every query is written once for both
/// (`db.rs` holds what differs).
pub struct SqlStore {
    db: db::Db,
}

/// Opens the configured database and brings its schema up to date.
pub async fn open(config: &DatabaseConfig) -> StoreResult<Arc<dyn Store>> {
    Ok(match config {
        DatabaseConfig::Sqlite { path } => Arc::new(SqliteStore::open(path).await?),
        DatabaseConfig::Postgres { url } => Arc::new(PostgresStore::connect(url).await?),
    })
}

/// Relational persistence. Every method is a complete unit of work: a method that writes
/// several rows does so in one transaction, so a failure leaves nothing half-written.
#[async_trait]
pub trait Store: Send + Sync + 'static {
    /// `sqlite` or `postgres`.
    fn backend(&self) -> &'static str;
    /// Cheap round trip used by `/readyz`.
    async fn ping(&self) -> StoreResult<()>;
    async fn close(&self);

    // --- users ---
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

    // --- browser sessions ---
    async fn create_session(&self, new: NewSession) -> StoreResult<()>;
    /// The live session with this token hash and its (enabled) user.
    async fn session(&self, token_hash: &str, now: i64) -> StoreResult<Option<Session>>;
    async fn delete_session(&self, token_hash: &str) -> StoreResult<()>;
    /// Removes expired sessions; returns how many.
    async fn purge_expired_sessions(&self, now: i64) -> StoreResult<u64>;

    // --- API tokens ---
    async fn create_api_token(&self, new: NewApiToken) -> StoreResult<ApiToken>;
    async fn list_api_tokens(&self, user_id: i64) -> StoreResult<Vec<ApiToken>>;
    /// Revokes one of the user's own tokens. Not found if it is not theirs.
    async fn revoke_api_token(&self, user_id: i64, token_id: i64, now: i64) -> StoreResult<()>;
    /// The enabled user owning a live (unrevoked, unexpired) token; marks it used.
    async fn user_by_api_token(&self, token_hash: &str, now: i64) -> StoreResult<Option<User>>;

    // --- robot cells ---
    /// Registers a robot (audited). Conflict when the name is taken.
    async fn create_robot(&self, new: NewRobot, actor: AuditActor) -> StoreResult<Robot>;
    async fn robots(&self) -> StoreResult<Vec<Robot>>;
    async fn robot(&self, id: i64) -> StoreResult<Option<Robot>>;
    async fn robot_by_token(&self, token_hash: &str) -> StoreResult<Option<Robot>>;
    /// Replaces the robot's token (audited); the old token stops working at once.
    async fn rotate_robot_token(&self, actor: AuditActor, id: i64, token_hash: &str, token_prefix: &str) -> StoreResult<Robot>;
    /// Records a new live connection, replacing any previous one.
    async fn robot_connected(&self, id: i64, connection_id: &str, cameras: &[String], agent: &str, now: i64) -> StoreResult<()>;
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

    // --- episodes ---
    /// Catalogues a recording with a `recorded` history entry for its robot. Returns the row
    /// and whether it was already there: the same id with the same SHA-256 is a repeated
    /// upload and changes nothing; the same id with another SHA-256 is a conflict.
    async fn insert_episode(&self, new: NewEpisode) -> StoreResult<(Episode, bool)>;
    async fn episode(&self, id: &str) -> StoreResult<Option<Episode>>;
    /// Newest first.
    async fn episodes(&self, filter: EpisodeFilter) -> StoreResult<Vec<Episode>>;

    // --- evaluation ---
    /// Stores the task's grid positions that are missing (existing ones never change).
    async fn ensure_trial_grid(&self, task: &str, conditions: &[NewCondition]) -> StoreResult<()>;
    async fn trial_grid(&self, task: &str) -> StoreResult<Vec<TrialCondition>>;
    /// Creates a queued submission with one trial per grid position, in one transaction.
    /// Refuses ([`StoreError::BoardClosed`]) a board that is not open. With a quota, refuses ([`StoreError::Refused`]) a user over their daily or concurrent
    /// limit; nothing is written then.
    async fn create_submission(&self, new: NewSubmission, quota: Option<Quota>, now: i64) -> StoreResult<Submission>;
    async fn submission(&self, id: i64) -> StoreResult<Option<Submission>>;
    /// Newest first; all users' when `user_id` is `None`.
    async fn submissions(&self, user_id: Option<i64>, limit: i64) -> StoreResult<Vec<Submission>>;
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
        tasks: &[String],
        lease_id: &str,
        terms: LeaseTerms,
    ) -> StoreResult<Option<Trial>>;
    /// Every queued trial of the board's active submissions for robots running `task`, and
    /// each user's usage in the window: what [`queue::lease_order`] predicts the order from.
    async fn queue(&self, task: &str, cell_class: &CellClass, now: i64, usage_window_ms: i64) -> StoreResult<QueueSnapshot>;
    /// Extends the leases a robot holds (its heartbeats); returns how many.
    async fn renew_leases(&self, robot_id: i64, now: i64, lease_ms: i64) -> StoreResult<u64>;
    /// Records how a leased trial ended; `false` when the lease is no longer valid (expired
    /// and re-queued, or cancelled), in which case nothing changes.
    async fn finish_trial(&self, trial_id: i64, lease_id: &str, outcome: TrialOutcome, max_attempts: i64, now: i64) -> StoreResult<bool>;
    /// Re-queues trials whose lease expired (or marks them robot faults after
    /// `max_attempts`); returns their ids.
    async fn expire_leases(&self, now: i64, max_attempts: i64) -> StoreResult<Vec<i64>>;
    /// Cancels a queued or running submission and its unfinished trials; returns the robots
    /// that were running one of them.
    async fn cancel_submission(&self, id: i64, actor: AuditActor) -> StoreResult<(Submission, Vec<i64>)>;
    /// Admin priority override (audited).
    async fn set_submission_priority(&self, id: i64, priority: i64, actor: AuditActor) -> StoreResult<Submission>;
    /// Admin: puts one finished, failed or faulted trial back in the queue (audited).
    async fn requeue_trial(&self, id: i64, actor: AuditActor) -> StoreResult<Trial>;

    // --- boards and results ---
    /// Opens the board for the portal itself (each task's simulated board, at start); an
    /// open board stays as it is.
    async fn ensure_board(&self, task: &str, cell_class: &CellClass) -> StoreResult<()>;
    /// An admin opens a board for submissions (audited the first time).
    async fn open_board(&self, task: &str, cell_class: &CellClass, actor: AuditActor) -> StoreResult<Board>;
    /// Every open board, by task and class.
    async fn boards(&self) -> StoreResult<Vec<Board>>;
    /// The board's finished submissions, oldest first: the leaderboard's entries.
    async fn finished_submissions(&self, task: &str, cell_class: &CellClass) -> StoreResult<Vec<Submission>>;
    /// Every trial of the board's finished submissions, by submission and grid position.
    async fn trial_results(&self, task: &str, cell_class: &CellClass) -> StoreResult<Vec<TrialResult>>;
    /// Changes whenever the board does: (finished submissions, latest finish).
    async fn leaderboard_version(&self, task: &str, cell_class: &CellClass) -> StoreResult<(i64, i64)>;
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
    /// The board's built-in baseline submissions, in any state.
    async fn baselines(&self, task: &str, cell_class: &CellClass) -> StoreResult<Vec<Submission>>;

    // --- audit log ---
    async fn audit_log(&self, limit: i64) -> StoreResult<Vec<AuditEntry>>;
}
