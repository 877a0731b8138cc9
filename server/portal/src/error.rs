//! The portal's one error type. Handlers return `Result<_, AppError>`; the response is JSON
//! (`{"error", "code"}`) and carries an [`ErrorInfo`] extension so the page layer can re-render
//! it as an HTML error page for browsers (see `context::render_html_errors`).

use axum::Json;
use axum::extract::rejection::{FormRejection, JsonRejection, PathRejection, QueryRejection};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use portal_protocol::api::ErrorBody;
use portal_store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum AppError {
    #[error("{0}")]
    BadRequest(String),
    /// Well-formed but invalid input (a field too long, an unknown role, ...).
    #[error("{0}")]
    Invalid(String),
    #[error("{0}")]
    Unauthorized(String),
    #[error("{0}")]
    Forbidden(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    PayloadTooLarge(String),
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// Two entries that ran on different boards or physics, which are never compared.
    #[error("{0}")]
    NotComparable(String),
    /// The user entered this very package on this board already; a second entry needs
    /// `allow_duplicate` (or a re-run of the first).
    #[error(
        "you entered this package on this board already: submission #{id} \"{name}\" (/submissions/{id}). To enter it again as a new entry (say, a remote policy now serving another model), send allow_duplicate=true (portal-client submit --allow-duplicate; on the submit page, tick \"Enter this package again\"); it counts against your quota"
    )]
    DuplicatePackage { id: i64, name: String },
    /// A take whose collection (task, cell class, cameras, rate) is not its console session's:
    /// takes of one session are never mixed.
    #[error("{0}")]
    SessionMixed(String),
    /// A review decision the rules refuse (accepting an episode that failed QA).
    #[error("{0}")]
    ReviewRefused(String),
    /// A per-user limit (daily submissions, concurrent submissions).
    #[error("{0}")]
    QuotaExceeded(String),
    #[error("too many attempts; try again in {retry_after_secs} s")]
    RateLimited { retry_after_secs: u64 },
    /// A robot has as many consoles open as it serves, in all or to this user.
    #[error("{0}")]
    ConsolesFull(String),
    /// Every upload slot of this server is taken (uploads are bounded to bound their disk use).
    #[error("the server is receiving as many uploads as it takes at once; try again in {retry_after_secs} s")]
    UploadsBusy { retry_after_secs: u64 },
    /// Every package-checking slot of this server is taken (checks run in limited child processes).
    #[error("the server is checking as many packages as it checks at once; try again in {retry_after_secs} s")]
    ValidationsBusy { retry_after_secs: u64 },
    /// A request relayed from another server of the portal for a robot whose worker is not
    /// connected here after all (it moved): the asking server handles it.
    #[error("the robot's worker is not connected to this server")]
    WorkerElsewhere,
    #[error("the service is not ready: {0}")]
    Unavailable(String),
    /// The database is away for the moment (restarting, unreachable); nothing was changed.
    #[error("the portal's database is unreachable for the moment; nothing was changed, try again in a few seconds")]
    DatabaseUnavailable,
    #[error("internal error")]
    Internal(#[from] anyhow::Error),
}

pub type AppResult<T> = Result<T, AppError>;

/// What a response failed with, for layers that render errors differently (HTML pages).
#[derive(Debug, Clone)]
pub struct ErrorInfo {
    pub status: StatusCode,
    pub message: String,
}

impl AppError {
    pub fn status(&self) -> StatusCode {
        match self {
            AppError::BadRequest(_) => StatusCode::BAD_REQUEST,
            AppError::Invalid(_) | AppError::NotComparable(_) | AppError::SessionMixed(_) => StatusCode::UNPROCESSABLE_ENTITY,
            AppError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            AppError::Forbidden(_) => StatusCode::FORBIDDEN,
            AppError::NotFound(_) => StatusCode::NOT_FOUND,
            AppError::Conflict(_) | AppError::WorkerElsewhere | AppError::DuplicatePackage { .. } | AppError::ReviewRefused(_) => {
                StatusCode::CONFLICT
            }
            AppError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            AppError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            AppError::RateLimited { .. }
            | AppError::UploadsBusy { .. }
            | AppError::ValidationsBusy { .. }
            | AppError::QuotaExceeded(_)
            | AppError::ConsolesFull(_) => StatusCode::TOO_MANY_REQUESTS,
            AppError::Unavailable(_) | AppError::DatabaseUnavailable => StatusCode::SERVICE_UNAVAILABLE,
            AppError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn code(&self) -> &'static str {
        match self {
            AppError::BadRequest(_) => "bad_request",
            AppError::Invalid(_) => "invalid_input",
            AppError::NotComparable(_) => "not_comparable",
            AppError::Unauthorized(_) => "unauthorized",
            AppError::Forbidden(_) => "forbidden",
            AppError::NotFound(_) => "not_found",
            AppError::Conflict(_) => "conflict",
            AppError::WorkerElsewhere => "worker_elsewhere",
            AppError::DuplicatePackage { .. } => "duplicate_package",
            AppError::ReviewRefused(_) => "review_refused",
            AppError::SessionMixed(_) => "session_mixed",
            AppError::PayloadTooLarge(_) => "payload_too_large",
            AppError::UnsupportedMediaType(_) => "unsupported_media_type",
            AppError::RateLimited { .. } => "rate_limited",
            AppError::UploadsBusy { .. } => "uploads_busy",
            AppError::ValidationsBusy { .. } => "validations_busy",
            AppError::QuotaExceeded(_) => "quota_exceeded",
            AppError::ConsolesFull(_) => "consoles_full",
            AppError::Unavailable(_) => "unavailable",
            AppError::DatabaseUnavailable => "database_unavailable",
            AppError::Internal(_) => "internal",
        }
    }

    pub fn not_found(what: &str) -> Self {
        AppError::NotFound(format!("{what} not found"))
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        let status = self.status();
        if let AppError::Internal(e) = &self {
            // The client learns nothing about internals; the log has the chain.
            tracing::error!(error = ?e, "request failed");
        }
        let message = self.to_string();
        let mut response = (status, Json(ErrorBody { error: message.clone(), code: self.code().into() })).into_response();
        match &self {
            AppError::Unauthorized(_) => {
                response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            AppError::RateLimited { retry_after_secs }
            | AppError::UploadsBusy { retry_after_secs }
            | AppError::ValidationsBusy { retry_after_secs } => {
                if let Ok(v) = HeaderValue::from_str(&retry_after_secs.to_string()) {
                    response.headers_mut().insert(header::RETRY_AFTER, v);
                }
            }
            AppError::DatabaseUnavailable => {
                response.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
            }
            // Where the entry it duplicates is, for clients to link to.
            AppError::DuplicatePackage { id, .. } => {
                if let Ok(v) = HeaderValue::from_str(&format!("/submissions/{id}")) {
                    response.headers_mut().insert(header::LOCATION, v);
                }
            }
            _ => {}
        }
        response.extensions_mut().insert(ErrorInfo { status, message });
        response
    }
}

impl From<StoreError> for AppError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound(what) => AppError::NotFound(format!("{what} not found")),
            StoreError::Conflict(m) => AppError::Conflict(m),
            e @ (StoreError::LastAdmin | StoreError::WrongState { .. } | StoreError::LeaseHeldByAnother { .. }) => {
                AppError::Conflict(e.to_string())
            }
            e @ (StoreError::DailyQuota { .. } | StoreError::ConcurrentQuota { .. }) => AppError::QuotaExceeded(e.to_string()),
            e @ StoreError::BoardClosed { .. } => AppError::Invalid(e.to_string()),
            StoreError::TeleopInUse { by, since_ms } => {
                AppError::Conflict(format!("in use by {by} since {}", portal_web::fmt_time(since_ms)))
            }
            e @ (StoreError::RobotBusy { .. }
            | StoreError::ReleaseExists { .. }
            | StoreError::EpisodeInUse { .. }
            | StoreError::TakeKept { .. }) => AppError::Conflict(e.to_string()),
            e @ StoreError::Unavailable(_) => {
                tracing::warn!(error = %e, "request failed: the database is unreachable");
                AppError::DatabaseUnavailable
            }
            other => AppError::Internal(other.into()),
        }
    }
}

impl From<JsonRejection> for AppError {
    fn from(r: JsonRejection) -> Self {
        match r {
            JsonRejection::MissingJsonContentType(_) => {
                AppError::UnsupportedMediaType("expected a JSON body with `Content-Type: application/json`".into())
            }
            JsonRejection::JsonSyntaxError(e) => AppError::BadRequest(format!("malformed JSON: {}", e.body_text())),
            JsonRejection::JsonDataError(e) => AppError::Invalid(e.body_text()),
            other => body_rejection(other.status(), other.body_text()),
        }
    }
}

impl From<FormRejection> for AppError {
    fn from(r: FormRejection) -> Self {
        match r {
            FormRejection::InvalidFormContentType(_) => {
                AppError::UnsupportedMediaType("expected a form body (`application/x-www-form-urlencoded`)".into())
            }
            FormRejection::FailedToDeserializeForm(e) => AppError::Invalid(e.body_text()),
            FormRejection::FailedToDeserializeFormBody(e) => AppError::Invalid(e.body_text()),
            other => body_rejection(other.status(), other.body_text()),
        }
    }
}

impl From<PathRejection> for AppError {
    fn from(r: PathRejection) -> Self {
        AppError::NotFound(format!("no such resource ({})", r.body_text()))
    }
}

impl From<QueryRejection> for AppError {
    fn from(r: QueryRejection) -> Self {
        AppError::BadRequest(r.body_text())
    }
}

fn body_rejection(status: StatusCode, text: String) -> AppError {
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        AppError::PayloadTooLarge("request body too large".into())
    } else {
        AppError::BadRequest(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every refusal of the store has its own variant and one status, set here.
    #[test]
    fn each_store_refusal_maps_to_its_status() {
        let cases: Vec<(StoreError, StatusCode, &str)> = vec![
            (StoreError::LastAdmin, StatusCode::CONFLICT, "last active admin"),
            (StoreError::DailyQuota { used: 5, limit: 5 }, StatusCode::TOO_MANY_REQUESTS, "5 of 5 submissions"),
            (StoreError::ConcurrentQuota { active: 2, limit: 2 }, StatusCode::TOO_MANY_REQUESTS, "at most 2 at a time"),
            (
                StoreError::WrongState { what: "submission", state: "finished".into(), allowed: "queued or running", action: "cancelled" },
                StatusCode::CONFLICT,
                "the submission is finished; only queued or running ones can be cancelled",
            ),
            (
                StoreError::BoardClosed { task: "pouring".into(), cell_class: "panda-real".into() },
                StatusCode::UNPROCESSABLE_ENTITY,
                "not open for submissions",
            ),
            (StoreError::LeaseHeldByAnother { trial_id: 7 }, StatusCode::CONFLICT, "trial 7 is held by another robot"),
            (
                StoreError::TeleopInUse { by: "ada@example.org".into(), since_ms: 0 },
                StatusCode::CONFLICT,
                "in use by ada@example.org since 1970-01-01 00:00 UTC",
            ),
            (StoreError::RobotBusy { trial_id: 3 }, StatusCode::CONFLICT, "running trial 3"),
            (
                StoreError::ReleaseExists { name: "toto-sim".into(), version: "1.0.0".into() },
                StatusCode::CONFLICT,
                "release toto-sim 1.0.0 already exists",
            ),
            (StoreError::EpisodeInUse { by: "an evaluation trial" }, StatusCode::CONFLICT, "an evaluation trial"),
            (StoreError::TakeKept { why: "only your newest take can be deleted".into() }, StatusCode::CONFLICT, "only your newest take"),
            (StoreError::NotFound("robot"), StatusCode::NOT_FOUND, "robot not found"),
            (StoreError::Conflict("an account with this email already exists".into()), StatusCode::CONFLICT, "already exists"),
            (StoreError::NoTrialGrid { task: "pouring".into() }, StatusCode::INTERNAL_SERVER_ERROR, "internal error"),
        ];
        for (e, status, says) in cases {
            let what = format!("{e:?}");
            let app = AppError::from(e);
            assert_eq!(app.status(), status, "{what}");
            assert!(app.to_string().contains(says), "{what}: {app}");
        }
    }
}
