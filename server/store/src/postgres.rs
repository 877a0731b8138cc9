use std::time::Duration;

use sqlx::postgres::PgPoolOptions;

use crate::db::Db;
use crate::{SqlStore, StoreResult};

/// PostgreSQL, for several `portal serve` instances sharing one database.
pub struct PostgresStore;

impl PostgresStore {
    /// Connects and runs the migrations (sqlx serialises concurrent migrators with an
    /// advisory lock, so several servers may start at once).
    pub async fn connect(url: &str) -> StoreResult<SqlStore> {
        let pool = PgPoolOptions::new().max_connections(16).acquire_timeout(Duration::from_secs(10)).connect(url).await?;
        sqlx::migrate!("../../migrations/postgres").run(&pool).await?;
        Ok(SqlStore::new(Db::Postgres(pool)))
    }
}
