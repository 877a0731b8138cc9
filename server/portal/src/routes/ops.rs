use axum::Json;
use axum::extract::State;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use portal_protocol::api::{ErrorBody, Health};

use crate::app::AppState;
use crate::error::{AppError, AppResult};

/// Liveness: the process is up and serving.
#[utoipa::path(get, path = "/healthz", tag = "operations", security(()),
    responses((status = 200, body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health { status: "ok".into() })
}

/// Readiness: the database answers.
#[utoipa::path(get, path = "/readyz", tag = "operations", security(()),
    responses((status = 200, body = Health), (status = 503, body = ErrorBody)))]
pub async fn readyz(State(app): State<AppState>) -> AppResult<Json<Health>> {
    app.store.ping().await.map_err(|e| AppError::Unavailable(format!("database unreachable: {e}")))?;
    Ok(Json(Health { status: "ready".into() }))
}

/// Prometheus text exposition; behind a bearer token when `metrics_token` is set.
pub async fn metrics(State(app): State<AppState>, headers: axum::http::HeaderMap) -> Response {
    if let Some(token) = &app.config.metrics_token {
        let given = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(|v| v.strip_prefix("Bearer "));
        if !given.is_some_and(|g| crate::auth::secrets::constant_time_eq(g.as_bytes(), token.as_bytes())) {
            return AppError::Unauthorized("the metrics need the scraper's bearer token (metrics_token)".into()).into_response();
        }
    }
    // The robots' wear comes from the database; without it the rest is still served.
    match app.store.robot_wear(None).await {
        Ok(wear) => app.metrics.set_wear(&wear),
        Err(e) => tracing::warn!(error = %e, "reading the robots' wear for /metrics failed"),
    }
    let mut res = app.metrics.render().into_response();
    res.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("application/openmetrics-text; version=1.0.0; charset=utf-8"));
    res
}
