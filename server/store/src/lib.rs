//! Persistence for the portal.
//!
//! [`Store`] is the one interface the web app and the admin commands use for relational data,
//! made of one trait per domain ([`AccountStore`], [`RobotStore`], [`EpisodeStore`],
//! [`EvaluationStore`], [`ResultStore`], [`NotificationStore`], ...), each in its own file
//! with its SQL.
//! [`SqlStore`] implements it once, on SQLite (the embedded default, [`SqliteStore::open`]) or
//! PostgreSQL (for several servers at scale, [`PostgresStore::connect`]); the same tests run
//! on both. Large artifacts go to the [`BlobStore`].

mod accounts;
pub mod blob;
mod canaries;
mod columns;
mod datasets;
mod db;
mod episodes;
mod error;
mod evaluation;
mod heads;
pub mod model;
mod notifications;
mod postgres;
pub mod queue;
mod results;
mod robots;
mod sqlite;
mod teleop;
#[cfg(feature = "testing")]
pub mod testing;

use std::sync::Arc;

use async_trait::async_trait;
use portal_protocol::{CellClass, Role, Task};

pub use accounts::AccountStore;
pub use blob::{BlobConfig, BlobStore};
pub use canaries::{CANARY_PRIORITY, CanaryStore};
pub use datasets::DatasetStore;
pub use episodes::EpisodeStore;
pub use error::{StoreError, StoreResult};
pub use evaluation::{EvaluationStore, QUOTA_WINDOW_MS};
pub use model::*;
pub use notifications::{Ended, NotificationSettings, NotificationStore};
pub use postgres::PostgresStore;
pub use queue::{LeaseRequest, LeaseTerms, QueueSnapshot, QueuedTrial, Usage};
pub use results::ResultStore;
pub use robots::RobotStore;
pub use sqlite::SqliteStore;
pub use teleop::TeleopStore;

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
    /// Each board's queue heads, kept between lease rounds (`heads.rs`).
    heads: std::sync::Mutex<std::collections::HashMap<heads::Board, heads::BoardHeads>>,
}

impl SqlStore {
    fn new(db: db::Db) -> Self {
        SqlStore { db, heads: Default::default() }
    }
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
pub trait Store:
    AccountStore
    + RobotStore
    + EpisodeStore
    + EvaluationStore
    + ResultStore
    + TeleopStore
    + DatasetStore
    + CanaryStore
    + NotificationStore
    + Send
    + Sync
    + 'static
{
    /// `sqlite` or `postgres`.
    fn backend(&self) -> &'static str;
    /// Cheap round trip used by `/readyz`.
    async fn ping(&self) -> StoreResult<()>;
    async fn close(&self);
}

#[async_trait]
impl Store for SqlStore {
    fn backend(&self) -> &'static str {
        self.db.dialect().name
    }

    async fn ping(&self) -> crate::StoreResult<()> {
        db::sql("SELECT 1").execute(&self.db).await?;
        Ok(())
    }

    async fn close(&self) {
        self.db.close().await;
    }
}
