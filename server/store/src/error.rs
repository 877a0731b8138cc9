use thiserror::Error;

pub type StoreResult<T> = Result<T, StoreError>;

#[derive(Debug, Error)]
pub enum StoreError {
    /// The named thing does not exist (or is not visible to the caller).
    #[error("{0} not found")]
    NotFound(&'static str),
    /// A uniqueness rule was hit, e.g. an email already registered.
    #[error("{0}")]
    Conflict(String),
    /// Demoting or disabling the last active admin.
    #[error("this is the last active admin; make another user admin first")]
    LastAdmin,
    /// The user has made as many submissions as a day allows.
    #[error("daily quota reached: {used} of {limit} submissions in the last 24 hours")]
    DailyQuota { used: i64, limit: i64 },
    /// The user has as many submissions queued or running as are allowed at once.
    #[error("{active} of your submissions are still queued or running (at most {limit} at a time); wait for one to finish or cancel one")]
    ConcurrentQuota { active: i64, limit: i64 },
    /// The task has no trial grid (the server stores it at start; a setup fault).
    #[error("task {task} has no trial grid")]
    NoTrialGrid { task: String },
    /// A robot presented the lease of a running trial that another robot holds (a forged or
    /// crossed report).
    #[error("the lease of trial {trial_id} is held by another robot")]
    LeaseHeldByAnother { trial_id: i64 },
    /// The thing is in a state the change does not apply to, e.g. cancelling a finished
    /// submission.
    #[error("the {what} is {state}; only {allowed} ones can be {action}")]
    WrongState { what: &'static str, state: String, allowed: &'static str, action: &'static str },
    /// A submission for a board (task × cell class) that is not open for submissions.
    #[error(
        "the {cell_class} board of {task} is not open for submissions; only boards an admin opened (and each task's simulated board) take them"
    )]
    BoardClosed { task: String, cell_class: String },
    /// Another operator holds the robot's control lock.
    #[error("in use by {by}")]
    TeleopInUse { by: String, since_ms: i64 },
    /// The robot is running an evaluation trial; it cannot be taken for teleoperation.
    #[error("the robot is running trial {trial_id}; wait for it to finish")]
    RobotBusy { trial_id: i64 },
    /// The episode is evidence something else relies on and stays in the catalogue.
    #[error("this episode is used by {by}; it stays in the catalogue")]
    EpisodeInUse { by: &'static str },
    /// An operator's delete of a take the rules keep (not the newest, too old, released).
    #[error("{why}")]
    TakeKept { why: String },
    /// A release of this name and version exists or is being built.
    #[error("release {name} {version} already exists; choose a new version")]
    ReleaseExists { name: String, version: String },
    #[error("database error: {0}")]
    Database(sqlx::Error),
    /// The database cannot be reached right now (connections refused or cut, the server
    /// restarting, the pool exhausted): the same request may work shortly.
    #[error("the database is unreachable: {0}")]
    Unavailable(sqlx::Error),
    #[error("database migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("blob store error: {0}")]
    Blob(#[from] object_store::Error),
    #[error("blob store configuration: {0}")]
    BlobConfig(String),
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
}

impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> Self {
        match &e {
            sqlx::Error::RowNotFound => StoreError::NotFound("row"),
            _ if is_unreachable(&e) => StoreError::Unavailable(e),
            _ => StoreError::Database(e),
        }
    }
}

/// Errors that say the database is away rather than that the query is wrong: I/O and pool
/// failures, and PostgreSQL's connection exceptions (SQLSTATE class 08) and shutdown states
/// (57P01 admin shutdown, 57P02 crash shutdown, 57P03 cannot connect now).
fn is_unreachable(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_) | sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::WorkerCrashed | sqlx::Error::Tls(_) => true,
        sqlx::Error::Database(db) => db.code().is_some_and(|c| c.starts_with("08") || matches!(&*c, "57P01" | "57P02" | "57P03")),
        _ => false,
    }
}

impl StoreError {
    /// Whether retrying the same operation later may succeed (the database was away).
    pub fn is_transient(&self) -> bool {
        matches!(self, StoreError::Unavailable(_))
    }
}

/// Maps a unique-constraint violation to a readable conflict; other errors pass through.
pub(crate) fn conflict_on_unique(e: sqlx::Error, message: &str) -> StoreError {
    match &e {
        sqlx::Error::Database(db) if db.is_unique_violation() => StoreError::Conflict(message.to_owned()),
        _ => e.into(),
    }
}

pub(crate) fn is_unique_violation(e: &sqlx::Error) -> bool {
    matches!(e, sqlx::Error::Database(db) if db.is_unique_violation())
}
