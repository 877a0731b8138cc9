//! The one place that knows there are two SQL backends.
//!
//! SQLite and PostgreSQL accept the same SQL for almost everything the portal does (`$N`
//! placeholders, `RETURNING`, `TRUE`/`FALSE`), so each query is written once, as a [`Query`]
//! with its bound values, and runs on whichever backend [`Db`] holds. What genuinely differs
//! lives here too: how a write transaction starts and how rows are locked ([`Db::dialect`]).
//! Domain code never names `Sqlite` or `Postgres`.

use sqlx::postgres::{PgPool, PgRow};
use sqlx::sqlite::{SqlitePool, SqliteRow};
use sqlx::{FromRow, PgConnection, Postgres, SqlSafeStr, SqlStr, Sqlite, SqliteConnection, Transaction};

/// A connection pool of either backend.
pub(crate) enum Db {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// An open write transaction; dropped without [`Tx::commit`] it rolls back.
pub(crate) enum Tx {
    Sqlite(Transaction<'static, Sqlite>),
    Postgres(Transaction<'static, Postgres>),
}

/// SQL that differs between the backends.
pub(crate) struct Dialect {
    pub name: &'static str,
    /// Active admins, locked against concurrent role changes where the backend has row locks
    /// (SQLite serialises writers with `BEGIN IMMEDIATE` instead).
    pub lock_active_admins: &'static str,
    /// Appended to reading a submission row that is about to be settled: PostgreSQL locks it,
    /// so two trials of one submission ending at once on different connections cannot both
    /// see the other still running and leave the submission unsettled.
    pub row_lock: &'static str,
    /// Appended to a subquery that picks a row to claim: PostgreSQL skips a row another
    /// transaction holds instead of waiting for it (SQLite has one writer at a time anyway).
    pub skip_locked: &'static str,
    /// Put before a query to get its plan (`EpisodeStore::explain_episodes`).
    pub explain: &'static str,
}

const SQLITE: Dialect = Dialect {
    name: "sqlite",
    lock_active_admins: "SELECT id FROM users WHERE role = 'admin' AND disabled = FALSE",
    row_lock: "",
    skip_locked: "",
    explain: "EXPLAIN QUERY PLAN ",
};
const POSTGRES: Dialect = Dialect {
    name: "postgres",
    lock_active_admins: "SELECT id FROM users WHERE role = 'admin' AND disabled = FALSE FOR UPDATE",
    row_lock: " FOR UPDATE",
    skip_locked: " FOR UPDATE SKIP LOCKED",
    explain: "EXPLAIN (ANALYZE, BUFFERS) ",
};

impl Db {
    pub fn dialect(&self) -> &'static Dialect {
        match self {
            Db::Sqlite(_) => &SQLITE,
            Db::Postgres(_) => &POSTGRES,
        }
    }

    /// Starts a write transaction. SQLite takes the database lock up front: a deferred
    /// transaction that reads and then writes can fail with SQLITE_BUSY when another writer
    /// got there first.
    pub async fn begin_write(&self) -> sqlx::Result<Tx> {
        Ok(match self {
            Db::Sqlite(pool) => Tx::Sqlite(pool.begin_with("BEGIN IMMEDIATE").await?),
            Db::Postgres(pool) => Tx::Postgres(pool.begin().await?),
        })
    }

    pub async fn close(&self) {
        match self {
            Db::Sqlite(pool) => pool.close().await,
            Db::Postgres(pool) => pool.close().await,
        }
    }
}

impl Tx {
    pub fn dialect(&self) -> &'static Dialect {
        match self {
            Tx::Sqlite(_) => &SQLITE,
            Tx::Postgres(_) => &POSTGRES,
        }
    }

    pub async fn commit(self) -> sqlx::Result<()> {
        match self {
            Tx::Sqlite(tx) => tx.commit().await,
            Tx::Postgres(tx) => tx.commit().await,
        }
    }
}

/// A value bound to a query parameter.
#[derive(Debug, Clone)]
pub(crate) enum Arg {
    Int(Option<i64>),
    Real(Option<f64>),
    Text(Option<String>),
    Bool(Option<bool>),
}

macro_rules! arg_from {
    ($variant:ident: $($t:ty => $conv:expr),* $(,)?) => {
        $(
            impl From<$t> for Arg {
                fn from(v: $t) -> Arg {
                    Arg::$variant(Some($conv(v)))
                }
            }
            impl From<Option<$t>> for Arg {
                fn from(v: Option<$t>) -> Arg {
                    Arg::$variant(v.map($conv))
                }
            }
        )*
    };
}
impl Arg {
    pub fn is_null(&self) -> bool {
        matches!(self, Arg::Int(None) | Arg::Real(None) | Arg::Text(None) | Arg::Bool(None))
    }
}

arg_from!(Int: i64 => |v| v, &i64 => |v: &i64| *v);
arg_from!(Real: f64 => |v| v);
arg_from!(Bool: bool => |v| v);
arg_from!(Text: String => |v| v, &str => str::to_owned, &String => String::clone);

impl From<&Option<String>> for Arg {
    fn from(v: &Option<String>) -> Arg {
        Arg::Text(v.clone())
    }
}

/// Rows a query can return on both backends (every `#[derive(FromRow)]` type).
pub(crate) trait Row: for<'r> FromRow<'r, SqliteRow> + for<'r> FromRow<'r, PgRow> + Send + Unpin {}
impl<T> Row for T where T: for<'r> FromRow<'r, SqliteRow> + for<'r> FromRow<'r, PgRow> + Send + Unpin {}

/// Where a query runs: the pool (`&db`) or an open transaction (`&mut tx`).
pub(crate) trait Exec {
    fn on(&mut self) -> On<'_>;
}

pub(crate) enum On<'a> {
    SqlitePool(&'a SqlitePool),
    Sqlite(&'a mut SqliteConnection),
    PostgresPool(&'a PgPool),
    Postgres(&'a mut PgConnection),
}

impl Exec for &Db {
    fn on(&mut self) -> On<'_> {
        match self {
            Db::Sqlite(pool) => On::SqlitePool(pool),
            Db::Postgres(pool) => On::PostgresPool(pool),
        }
    }
}

impl Exec for Tx {
    fn on(&mut self) -> On<'_> {
        match self {
            Tx::Sqlite(tx) => On::Sqlite(&mut *tx),
            Tx::Postgres(tx) => On::Postgres(&mut *tx),
        }
    }
}

/// So helpers can take `&mut impl Exec` and run several queries on it.
impl<E: Exec + ?Sized> Exec for &mut E {
    fn on(&mut self) -> On<'_> {
        (**self).on()
    }
}

/// One SQL text with its bound values, for either backend.
#[must_use = "a query does nothing until it is run"]
pub(crate) struct Query {
    text: SqlStr,
    args: Vec<Arg>,
}

/// A query. Literal SQL only; text assembled at run time must be wrapped in
/// `sqlx::AssertSqlSafe` after checking it is built from constants.
pub(crate) fn sql(text: impl SqlSafeStr) -> Query {
    Query { text: text.into_sql_str(), args: Vec::new() }
}

/// `count` parameters numbered from `first`, comma-separated: the inside of an `IN (...)`
/// whose values are bound, never spliced in.
pub(crate) fn placeholders(first: usize, count: usize) -> String {
    (first..first + count).map(|i| format!("${i}")).collect::<Vec<_>>().join(", ")
}

/// Binds every argument to a sqlx query builder of either backend.
macro_rules! bound {
    ($query:expr, $args:expr) => {{
        let mut q = $query;
        for a in $args {
            q = match a {
                Arg::Int(v) => q.bind(v),
                Arg::Real(v) => q.bind(v),
                Arg::Text(v) => q.bind(v),
                Arg::Bool(v) => q.bind(v),
            };
        }
        q
    }};
}

/// Runs a builder (`query_as`, `query_scalar`, `query`) with `$method` on whichever backend
/// `$on` is.
macro_rules! run {
    ($on:expr, $build:ident::<$out:ty>, $self:ident, $method:ident) => {
        match $on {
            On::SqlitePool(p) => bound!(sqlx::$build::<Sqlite, $out>($self.text), $self.args).$method(p).await,
            On::Sqlite(c) => bound!(sqlx::$build::<Sqlite, $out>($self.text), $self.args).$method(c).await,
            On::PostgresPool(p) => bound!(sqlx::$build::<Postgres, $out>($self.text), $self.args).$method(p).await,
            On::Postgres(c) => bound!(sqlx::$build::<Postgres, $out>($self.text), $self.args).$method(c).await,
        }
    };
}

impl Query {
    pub fn bind(mut self, value: impl Into<Arg>) -> Self {
        self.args.push(value.into());
        self
    }

    /// Binds each value in turn (the list behind [`placeholders`]).
    pub fn bind_all<A: Into<Arg>>(mut self, values: impl IntoIterator<Item = A>) -> Self {
        self.args.extend(values.into_iter().map(Into::into));
        self
    }

    pub async fn fetch_one<T: Row>(self, mut on: impl Exec) -> sqlx::Result<T> {
        run!(on.on(), query_as::<T>, self, fetch_one)
    }

    pub async fn fetch_optional<T: Row>(self, mut on: impl Exec) -> sqlx::Result<Option<T>> {
        run!(on.on(), query_as::<T>, self, fetch_optional)
    }

    pub async fn fetch_all<T: Row>(self, mut on: impl Exec) -> sqlx::Result<Vec<T>> {
        run!(on.on(), query_as::<T>, self, fetch_all)
    }

    /// The first column of the one row.
    pub async fn scalar<T>(self, mut on: impl Exec) -> sqlx::Result<T>
    where
        (T,): Row,
        T: Send + Unpin,
    {
        run!(on.on(), query_scalar::<T>, self, fetch_one)
    }

    /// The first column of the row, if there is one.
    pub async fn scalar_optional<T>(self, mut on: impl Exec) -> sqlx::Result<Option<T>>
    where
        (T,): Row,
        T: Send + Unpin,
    {
        run!(on.on(), query_scalar::<T>, self, fetch_optional)
    }

    /// The first column of every row.
    pub async fn scalars<T>(self, mut on: impl Exec) -> sqlx::Result<Vec<T>>
    where
        (T,): Row,
        T: Send + Unpin,
    {
        run!(on.on(), query_scalar::<T>, self, fetch_all)
    }

    /// Runs a statement; the number of rows it changed.
    pub async fn execute(self, mut on: impl Exec) -> sqlx::Result<u64> {
        Ok(match on.on() {
            On::SqlitePool(p) => bound!(sqlx::query::<Sqlite>(self.text), self.args).execute(p).await?.rows_affected(),
            On::Sqlite(c) => bound!(sqlx::query::<Sqlite>(self.text), self.args).execute(c).await?.rows_affected(),
            On::PostgresPool(p) => bound!(sqlx::query::<Postgres>(self.text), self.args).execute(p).await?.rows_affected(),
            On::Postgres(c) => bound!(sqlx::query::<Postgres>(self.text), self.args).execute(c).await?.rows_affected(),
        })
    }
}
