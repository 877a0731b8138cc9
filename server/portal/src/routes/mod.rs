//! The route table: every route with the access it requires. The router is built from this
//! table, and the route × role matrix test reads it, so a route cannot exist without a
//! declared access level, nor be added without the test noticing.

pub mod access;
mod account;
mod admin;
mod agents;
mod api;
mod auth;
mod canaries;
mod datasets;
mod docs;
mod episodes;
mod ops;
mod pages;
mod results;
mod robots;
pub(crate) mod submissions;
mod teleop;

use std::any::Any;
use std::time::Duration;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderName, HeaderValue, Method, Request, header};
use axum::middleware::{from_fn, from_fn_with_state};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, delete, get, patch, post, put};
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::set_header::SetResponseHeaderLayer;
use tower_http::trace::TraceLayer;

pub use access::{Access, CurrentUser};
pub use api::ApiDoc;

use crate::app::AppState;
use crate::context;
use crate::error::AppError;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RouteSpec {
    pub method: Method,
    pub path: &'static str,
    pub access: Access,
}

pub struct RouteTable {
    specs: Vec<RouteSpec>,
    router: Router<AppState>,
}

impl RouteTable {
    fn new() -> Self {
        Self { specs: Vec::new(), router: Router::new() }
    }

    fn add(mut self, method: Method, path: &'static str, access: Access, handler: MethodRouter<AppState>) -> Self {
        self.specs.push(RouteSpec { method, path, access });
        let guarded = handler.route_layer(from_fn_with_state(access, access::require));
        self.router = self.router.route(path, guarded);
        self
    }

    pub fn specs(&self) -> &[RouteSpec] {
        &self.specs
    }

    pub fn into_router(self) -> Router<AppState> {
        self.router
    }
}

/// Every route of the portal.
pub fn table() -> RouteTable {
    use Access::*;
    use Method as M;
    let (signed_in, operator, admin) = (Access::SIGNED_IN, Access::OPERATOR, Access::ADMIN);
    RouteTable::new()
        // Pages
        .add(M::GET, "/", Public, get(pages::home))
        .add(M::GET, "/leaderboard", Public, get(pages::leaderboard))
        .add(M::GET, "/leaderboard/{task}", Public, get(results::page))
        .add(M::GET, "/compare", Public, get(results::compare_page))
        .add(M::GET, "/leaderboard/{task}/chart.svg", Public, get(results::chart_svg))
        .add(M::GET, "/submit", signed_in, get(submissions::submit_page))
        // Public routes that check per submission: baselines are public, others their owner's.
        .add(M::GET, "/submissions/{id}", Public, get(submissions::page))
        .add(M::POST, "/submissions/{id}/cancel", signed_in, post(submissions::cancel_form))
        .add(M::POST, "/submissions/{id}/resume", signed_in, post(submissions::resume_form))
        .add(M::POST, "/submissions/{id}/withdraw", signed_in, post(submissions::withdraw_form))
        .add(M::GET, "/robots", Public, get(robots::page))
        .add(M::GET, "/robots/{id}/teleop", operator, get(teleop::page))
        .add(M::GET, "/teleop/episodes", operator, get(teleop::episodes))
        .add(M::GET, "/episodes", Public, get(episodes::catalogue_page))
        // Public routes that check per episode: released ones are public, the rest admins'
        // (and an operator's own takes).
        .add(M::GET, "/episodes/{id}", Public, get(episodes::episode_page))
        .add(M::GET, "/datasets", Public, get(datasets::page))
        // Published releases are public; building and failed ones are admins'.
        .add(M::GET, "/datasets/{name}/{version}", Public, get(datasets::release_page))
        .add(M::GET, "/datasets/{name}/{version}/SHA256SUMS", Public, get(datasets::sums))
        .add(M::GET, "/datasets/{name}/{version}/files/{*path}", Public, get(datasets::file))
        .add(M::GET, "/docs", Public, get(docs::index))
        .add(M::GET, "/docs/{page}", Public, get(docs::page))
        .add(M::GET, "/downloads/{file}", Public, get(docs::download))
        .add(M::GET, "/login", Public, get(auth::login_page))
        .add(M::POST, "/login", Public, post(auth::login))
        .add(M::GET, "/signup", Public, get(auth::signup_page))
        .add(M::POST, "/signup", Public, post(auth::signup))
        .add(M::POST, "/logout", Public, post(auth::logout))
        .add(M::GET, "/account", signed_in, get(account::page))
        .add(M::POST, "/account/tokens", signed_in, post(account::create_token))
        .add(M::POST, "/account/tokens/{id}/revoke", signed_in, post(account::revoke_token))
        .add(M::POST, "/account/notifications", signed_in, post(account::save_notifications))
        .add(M::POST, "/account/notifications/test", signed_in, post(account::test_notification))
        .add(M::GET, "/admin", admin, get(admin::index))
        .add(M::GET, "/admin/users", admin, get(admin::users))
        .add(M::POST, "/admin/users/{id}/role", admin, post(admin::set_role))
        .add(M::POST, "/admin/users/{id}/disable", admin, post(admin::disable))
        .add(M::POST, "/admin/users/{id}/enable", admin, post(admin::enable))
        .add(M::POST, "/admin/users/{id}/reviewers", admin, post(admin::set_reviewer))
        .add(M::GET, "/admin/audit", admin, get(admin::audit))
        .add(M::GET, "/admin/queue", admin, get(submissions::admin_queue))
        .add(M::POST, "/admin/queue/{id}/priority", admin, post(submissions::admin_priority))
        .add(M::POST, "/admin/trials/{id}/requeue", admin, post(submissions::admin_requeue))
        .add(M::POST, "/admin/submissions/{id}/rerun", admin, post(submissions::rerun_form))
        .add(M::POST, "/admin/submissions/{id}/reevaluate", admin, post(submissions::reevaluate_form))
        .add(M::GET, "/admin/grid", admin, get(submissions::admin_grid))
        .add(M::GET, "/admin/boards", admin, get(admin::boards))
        .add(M::POST, "/admin/boards", admin, post(admin::open_board))
        .add(M::GET, "/admin/datasets", admin, get(datasets::admin_page))
        .add(M::POST, "/admin/datasets", admin, post(datasets::admin_create))
        .add(M::POST, "/admin/episodes/{id}/delete", admin, post(episodes::delete_form))
        .add(M::GET, "/admin/review", admin, get(episodes::review_page))
        .add(M::POST, "/admin/episodes/{id}/review", admin, post(episodes::review_form))
        .add(M::GET, "/review", operator, get(episodes::reviewer_page))
        .add(M::POST, "/review/episodes/{id}/review", operator, post(episodes::reviewer_form))
        .add(M::GET, "/admin/robots", admin, get(robots::admin_page))
        .add(M::POST, "/admin/robots", admin, post(robots::register))
        .add(M::GET, "/admin/robots/{id}", admin, get(robots::admin_detail))
        .add(M::POST, "/admin/robots/{id}/token", admin, post(robots::rotate_token))
        .add(M::POST, "/admin/robots/{id}/hold", admin, post(robots::set_hold))
        .add(M::POST, "/admin/robots/{id}/mode", admin, post(robots::set_mode))
        .add(M::POST, "/admin/robots/{id}/estop", admin, post(robots::estop))
        .add(M::POST, "/admin/robots/{id}/self-check", admin, post(robots::request_self_check))
        .add(M::POST, "/admin/robots/{id}/demonstration", admin, post(episodes::request_demo))
        .add(M::POST, "/admin/robots/{id}/canary", admin, post(canaries::start_form))
        .add(M::POST, "/admin/robots/{id}/reverify", admin, post(canaries::reverify_form))
        // JSON API
        .add(M::GET, "/api/v1/me", signed_in, get(api::me))
        .add(M::PATCH, "/api/v1/me", signed_in, patch(api::update_me))
        .add(M::POST, "/api/v1/teleop/episodes/{id}/discard", operator, post(teleop::discard_take))
        .add(M::GET, "/api/v1/me/notifications", signed_in, get(api::notifications))
        .add(M::PUT, "/api/v1/me/notifications", signed_in, put(api::set_notifications))
        .add(M::GET, "/api/v1/tokens", signed_in, get(api::list_tokens))
        .add(M::POST, "/api/v1/tokens", signed_in, post(api::create_token))
        .add(M::DELETE, "/api/v1/tokens/{id}", signed_in, delete(api::revoke_token))
        .add(M::GET, "/api/v1/admin/users", admin, get(api::admin_users))
        .add(M::PATCH, "/api/v1/admin/users/{id}", admin, patch(api::admin_update_user))
        .add(M::PUT, "/api/v1/admin/users/{id}/reviewers/{reviewer}", admin, put(api::add_reviewer))
        .add(M::DELETE, "/api/v1/admin/users/{id}/reviewers/{reviewer}", admin, delete(api::remove_reviewer))
        .add(M::GET, "/api/v1/robots", Public, get(api::robots))
        .add(M::GET, "/api/v1/worker", Robot, get(robots::worker_socket))
        .add(M::GET, "/api/v1/worker/trials/{id}/policy", Robot, get(agents::relay))
        .add(M::GET, "/api/v1/robots/{id}/teleop", operator, get(teleop::socket))
        .add(M::POST, "/api/v1/robots/{id}/estop", admin, post(robots::api_estop))
        .add(M::POST, "/api/v1/robots/{id}/mode", admin, post(robots::api_set_mode))
        .add(M::GET, "/api/v1/admin/robots/{id}/canaries", admin, get(canaries::list))
        .add(M::POST, "/api/v1/admin/robots/{id}/canaries", admin, post(canaries::start))
        .add(M::POST, "/api/v1/admin/robots/{id}/reverify", admin, post(canaries::reverify))
        .add(M::PUT, "/api/v1/worker/episodes/{id}", Robot, put(episodes::upload))
        .add(M::GET, "/api/v1/worker/trials/{id}/package", Robot, get(submissions::worker_package))
        .add(M::GET, "/api/v1/worker/teleop/{session}/package", Robot, get(teleop::worker_assist_package))
        .add(M::POST, "/api/v1/submissions", signed_in, post(submissions::create).layer(DefaultBodyLimit::disable()))
        .add(M::POST, "/api/v1/submissions/validate", signed_in, post(submissions::validate).layer(DefaultBodyLimit::disable()))
        .add(M::GET, "/api/v1/submissions", signed_in, get(submissions::list))
        .add(M::GET, "/api/v1/submissions/{id}", Public, get(submissions::show))
        .add(M::GET, "/api/v1/submissions/{id}/events", Public, get(results::events))
        .add(M::GET, "/api/v1/trials/{id}/video", Public, get(results::video))
        .add(M::GET, "/api/v1/leaderboard/{task}", Public, get(results::api))
        .add(M::GET, "/api/v1/compare", Public, get(results::compare_api))
        .add(M::GET, "/api/v1/boards", Public, get(results::boards))
        .add(M::POST, "/api/v1/submissions/{id}/cancel", signed_in, post(submissions::cancel))
        .add(M::POST, "/api/v1/submissions/{id}/resume", signed_in, post(submissions::resume))
        .add(M::GET, "/api/v1/submissions/{id}/agent", signed_in, get(agents::control))
        .add(M::GET, "/api/v1/submissions/{id}/agent/sessions/{session}", signed_in, get(agents::session))
        .add(M::POST, "/api/v1/submissions/{id}/withdraw", signed_in, post(submissions::withdraw))
        .add(M::POST, "/api/v1/submissions/{id}/rerun", admin, post(submissions::rerun))
        .add(M::POST, "/api/v1/submissions/{id}/reevaluate", admin, post(submissions::reevaluate))
        .add(M::GET, "/api/v1/submissions/{id}/package", signed_in, get(submissions::package))
        .add(M::GET, "/api/v1/tasks/{task}/example-policy", Public, get(submissions::example))
        .add(M::GET, "/api/v1/episodes", Public, get(episodes::list))
        // Per episode: released ones are public, the rest admins' (and an operator's takes).
        .add(M::GET, "/api/v1/episodes/{id}", Public, get(episodes::show))
        .add(M::DELETE, "/api/v1/episodes/{id}", admin, delete(episodes::delete))
        .add(M::POST, "/api/v1/episodes/{id}/review", operator, post(episodes::api_review))
        .add(M::GET, "/api/v1/episodes/{id}/recording", Public, get(episodes::recording))
        .add(M::GET, "/api/v1/episodes/{id}/video", Public, get(episodes::video))
        .add(M::GET, "/api/v1/datasets", Public, get(datasets::api_list))
        .add(M::POST, "/api/v1/datasets", admin, post(datasets::api_create))
        .add(M::GET, "/api/v1/datasets/{name}/{version}", Public, get(datasets::api_show))
        .add(M::GET, "/api/openapi.json", Public, get(api::openapi))
        // Operations and assets
        .add(M::GET, "/healthz", Public, get(ops::healthz))
        .add(M::GET, "/readyz", Public, get(ops::readyz))
        .add(M::GET, "/metrics", Public, get(ops::metrics))
        .add(M::GET, "/static/{*path}", Public, get(crate::assets::serve))
}

/// The (method, path, access) of every route, for tests and documentation.
pub fn route_specs() -> Vec<RouteSpec> {
    table().specs().to_vec()
}

pub async fn not_found() -> AppError {
    AppError::NotFound("there is nothing at this address".into())
}

pub async fn method_not_allowed() -> Response {
    let mut res = AppError::BadRequest("this method is not allowed here".into()).into_response();
    *res.status_mut() = axum::http::StatusCode::METHOD_NOT_ALLOWED;
    res
}

pub fn panic_response(panic: Box<dyn Any + Send + 'static>) -> Response {
    let detail =
        panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_default();
    AppError::Internal(anyhow::anyhow!("handler panicked: {detail}")).into_response()
}

/// Largest request body accepted by default (routes that take uploads raise their own limit).
pub const DEFAULT_BODY_LIMIT: usize = 1024 * 1024;

const CSP: &str = "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; \
                   connect-src 'self'; media-src 'self'; object-src 'none'; frame-ancestors 'none'; \
                   base-uri 'none'; form-action 'self'";

/// The whole application: the route table behind its middleware stack.
pub fn router(state: AppState) -> Router {
    let request_id = HeaderName::from_static("x-request-id");
    let security_headers = [
        (header::CONTENT_SECURITY_POLICY, CSP),
        (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        (header::X_FRAME_OPTIONS, "DENY"),
        (header::REFERRER_POLICY, "same-origin"),
    ];
    let mut router = table()
        .into_router()
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        // Request order: read gate → identify → flash → error pages → CSRF → handler (outer
        // layers last).
        .layer(from_fn(context::csrf))
        .layer(from_fn(context::error_pages))
        .layer(from_fn(context::flash))
        .layer(from_fn_with_state(context::Identify::new(state.store.clone(), &state.config), context::identify))
        .layer(from_fn_with_state(state.read_slots.clone(), crate::read_gate::gate))
        .layer(from_fn_with_state(state.metrics.clone(), crate::metrics::track))
        .layer(DefaultBodyLimit::max(DEFAULT_BODY_LIMIT))
        .layer(CatchPanicLayer::custom(panic_response));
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
