//! Readers (pages, the public API, downloads) get a bounded share of the database: at most
//! [`READ_SLOTS`] of their requests run at once, the rest wait here, before they take a pool
//! connection. Without it, a few hundred readers fill the pool's queue and the scheduler and
//! the robots' reports (which need a connection for every lease and result) wait behind all of
//! them: under the mixed-load benchmark trial dispatch fell to a tenth. Robots, probes and
//! writes pass straight through. A permit is held until the response starts, not while its
//! body streams.

use axum::extract::{Request, State};
use axum::http::Method;
use axum::middleware::Next;
use axum::response::Response;

/// Read requests served at once; the database pools have 8 (SQLite) and 16 (PostgreSQL).
pub const READ_SLOTS: usize = 6;

fn gated(req: &Request) -> bool {
    let path = req.uri().path();
    matches!(*req.method(), Method::GET | Method::HEAD)
        && !path.starts_with("/api/v1/worker")
        && !matches!(path, "/healthz" | "/readyz" | "/metrics")
}

pub async fn gate(State(slots): State<std::sync::Arc<tokio::sync::Semaphore>>, req: Request, next: Next) -> Response {
    if !gated(&req) {
        return next.run(req).await;
    }
    let _permit = slots.acquire().await.expect("never closed");
    next.run(req).await
}
