//! Application state and the assembled router with its middleware stack.

use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderName, HeaderValue, Request, header};
use axum::middleware::{from_fn, from_fn_with_state};
use portal_store::{BlobStore, Store};
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::set_header::SetResponseHeaderLayer;
use tower_http::trace::TraceLayer;

use crate::auth::ratelimit::LoginLimiter;
use crate::config::Config;
use crate::metrics::Metrics;
use crate::workers::WorkerHub;
use crate::{context, metrics, routes};

/// What every handler and background task shares; handlers get it as [`AppState`].
pub struct App {
    /// Relational data: accounts, robots, episodes, submissions, trials, boards.
    pub store: Arc<dyn Store>,
    /// Large artifacts: policy packages, recordings, videos.
    pub blobs: BlobStore,
    pub config: Config,
    /// Failed sign-ins per account and per client address.
    pub limiter: LoginLimiter,
    /// Bounds policy uploads per user and at once (`evaluation/uploads.rs`).
    pub uploads: Arc<crate::evaluation::uploads::UploadGate>,
    /// This server's own directory for temporary files (`spool::ScratchDir`).
    pub scratch: crate::spool::ScratchDir,
    /// Checks policy packages in limited child processes (`evaluation/sandbox.rs`).
    pub sandbox: Arc<crate::evaluation::sandbox::Sandbox>,
    /// Counters and histograms for `/metrics`.
    pub metrics: Metrics,
    /// The robot workers connected to this server, by robot id.
    pub workers: WorkerHub,
    /// Outgoing alert webhooks (quarantined cells, refused robot reports).
    pub alerts: crate::alerts::Alerts,
    /// Wakes this server's scheduler (a new submission, a finished trial, an idle robot).
    pub scheduler_wake: tokio::sync::Notify,
    /// Bumped whenever a trial starts or ends here; live submission pages wait on it.
    pub results_changed: tokio::sync::watch::Sender<u64>,
    /// Read requests served at once (`read_gate.rs`).
    pub read_slots: tokio::sync::Semaphore,
    /// Boards' queue positions, shared by status readers (`evaluation/queue.rs`).
    pub queues: crate::evaluation::queue::QueueCache,
    /// Built leaderboards, rebuilt when their board changes.
    pub leaderboards: crate::results::Leaderboards,
    /// Teleop relays of the robots connected here.
    pub teleop: crate::teleop::hub::TeleopHub,
    /// Release builds running here.
    pub builds: crate::datasets::build::Builds,
    /// How far the starter release's demonstrations are, while they are recorded.
    pub starter: crate::datasets::starter::Progress,
    /// The address this server listens on, once bound.
    pub listening: std::sync::OnceLock<std::net::SocketAddr>,
}

/// The shared [`App`], cheap to clone (one reference count).
#[derive(Clone)]
pub struct AppState(Arc<App>);

impl std::ops::Deref for AppState {
    type Target = App;
    fn deref(&self) -> &App {
        &self.0
    }
}

impl App {
    pub fn notify_results(&self) {
        self.results_changed.send_modify(|n| *n = n.wrapping_add(1));
    }

    /// How other servers of this portal reach this one: `relay_url`, or the address it listens
    /// on (loopback when it listens on all addresses, which only suits one host).
    pub fn relay_url(&self) -> String {
        if let Some(u) = &self.config.relay_url {
            return u.trim_end_matches('/').to_owned();
        }
        let addr = self.listening.get().copied().unwrap_or(self.config.bind);
        let addr = if addr.ip().is_unspecified() { std::net::SocketAddr::from(([127, 0, 0, 1], addr.port())) } else { addr };
        format!("http://{addr}")
    }

    /// A robot counts as offline once three heartbeats are missed.
    pub fn robot_stale_after_ms(&self) -> i64 {
        (self.config.worker_heartbeat_ms * 3) as i64
    }
}

impl AppState {
    pub fn new(config: Config, store: Arc<dyn Store>, blobs: BlobStore) -> std::io::Result<Self> {
        Ok(AppState(Arc::new(App {
            scratch: crate::spool::ScratchDir::create(&config.storage.data_dir)?,
            limiter: LoginLimiter::new(config.login_attempts_per_minute),
            uploads: Arc::new(crate::evaluation::uploads::UploadGate::new(config.uploads_per_hour, config.concurrent_uploads)),
            sandbox: Arc::new(crate::evaluation::sandbox::Sandbox::new(
                match &config.checker_exe {
                    Some(exe) => exe.clone(),
                    // This executable; where it cannot be found, the one on the PATH.
                    None => std::env::current_exe().unwrap_or_else(|_| "portal".into()),
                },
                crate::evaluation::sandbox::Limits {
                    memory_bytes: config.validation_memory_mib << 20,
                    cpu_secs: config.validation_cpu_secs.max(1),
                    wall: std::time::Duration::from_secs(config.validation_timeout_secs.max(1)),
                    max_model_bytes: config.max_package_bytes,
                    max_inference_ms: config.max_inference_ms,
                },
                config.concurrent_validations as usize,
            )),
            metrics: Metrics::new(),
            workers: WorkerHub::default(),
            scheduler_wake: tokio::sync::Notify::new(),
            results_changed: tokio::sync::watch::Sender::new(0),
            leaderboards: crate::results::Leaderboards::default(),
            queues: Default::default(),
            read_slots: tokio::sync::Semaphore::new(crate::read_gate::READ_SLOTS),
            teleop: Default::default(),
            builds: Default::default(),
            starter: Default::default(),
            listening: std::sync::OnceLock::new(),
            alerts: crate::alerts::Alerts::new(config.alert_webhook_url.as_deref(), &config.public_url),
            config,
            store,
            blobs,
        })))
    }
}

/// Largest request body accepted by default (routes that take uploads raise their own limit).
pub const DEFAULT_BODY_LIMIT: usize = 1024 * 1024;

const CSP: &str = "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; \
                   connect-src 'self'; media-src 'self'; object-src 'none'; frame-ancestors 'none'; \
                   base-uri 'none'; form-action 'self'";

pub fn router(state: AppState) -> Router {
    let request_id = HeaderName::from_static("x-request-id");
    let security_headers = [
        (header::CONTENT_SECURITY_POLICY, CSP),
        (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        (header::X_FRAME_OPTIONS, "DENY"),
        (header::REFERRER_POLICY, "same-origin"),
    ];
    let mut router = routes::table()
        .into_router()
        .fallback(routes::not_found)
        .method_not_allowed_fallback(routes::method_not_allowed)
        // Request order: read gate → identify → flash → error pages → CSRF → handler (outer
        // layers last).
        .layer(from_fn(context::csrf))
        .layer(from_fn(context::error_pages))
        .layer(from_fn(context::flash))
        .layer(from_fn_with_state(state.clone(), context::identify))
        .layer(from_fn_with_state(state.clone(), crate::read_gate::gate))
        .layer(from_fn_with_state(state.clone(), metrics::track))
        .layer(DefaultBodyLimit::max(DEFAULT_BODY_LIMIT))
        .layer(CatchPanicLayer::custom(routes::panic_response));
    for (name, value) in security_headers {
        router = router.layer(SetResponseHeaderLayer::if_not_present(name, HeaderValue::from_static(value)));
    }
    if state.config.secure_cookies() {
        // Served over https: browsers that saw it once never fall back to plain http.
        router = router.layer(SetResponseHeaderLayer::if_not_present(
            header::STRICT_TRANSPORT_SECURITY,
            HeaderValue::from_static("max-age=31536000; includeSubDomains"),
        ));
    }
    router
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(|req: &Request<_>| {
                    let id = req.headers().get("x-request-id").and_then(|v| v.to_str().ok()).unwrap_or("-");
                    tracing::info_span!("request", method = %req.method(), uri = %req.uri(), request_id = %id)
                })
                .on_response(|res: &axum::http::Response<_>, latency: Duration, _span: &tracing::Span| {
                    tracing::info!(status = res.status().as_u16(), latency_ms = latency.as_millis() as u64, "response");
                }),
        )
        .layer(PropagateRequestIdLayer::new(request_id.clone()))
        .layer(SetRequestIdLayer::new(request_id, MakeRequestUuid))
        .with_state(state)
}
