use std::time::Duration;

use sqlx::postgres::PgPoolOptions;
use sqlx::{PgPool, Postgres, Transaction};

use crate::StoreResult;
use crate::backend::{Dialect, impl_store};

/// PostgreSQL, for several `portal serve` instances sharing one database.
pub struct PostgresStore {
    pool: PgPool,
}

impl PostgresStore {
    /// Connects and runs the migrations (sqlx serialises concurrent migrators with an
    /// advisory lock, so several servers may start at once).
    pub async fn connect(url: &str) -> StoreResult<Self> {
        let pool = PgPoolOptions::new().max_connections(16).acquire_timeout(Duration::from_secs(10)).connect(url).await?;
        sqlx::migrate!("../../migrations/postgres").run(&pool).await?;
        Ok(Self { pool })
    }

    async fn begin_write(&self) -> StoreResult<Transaction<'static, Postgres>> {
        Ok(self.pool.begin().await?)
    }
}

impl Dialect for PostgresStore {
    const NAME: &'static str = "postgres";
    const LOCK_ACTIVE_ADMINS: &'static str = "SELECT id FROM users WHERE role = 'admin' AND disabled = FALSE FOR UPDATE";
    const ROW_LOCK: &'static str = " FOR UPDATE";
}

impl_store!(PostgresStore, Postgres);
