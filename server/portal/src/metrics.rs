//! Prometheus metrics, served at `/metrics`. Each server owns its registry (no globals), so
//! several servers can run in one process, as the tests do.

use std::sync::atomic::AtomicU64;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    method: String,
    /// The route pattern (e.g. `/admin/users/{id}/role`), never the raw path: bounded cardinality.
    route: String,
    status: u16,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RouteLabels {
    route: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RobotLabels {
    robot: String,
    cell_class: String,
}

/// Each robot's wear and use, from the shared database: gauges set at every scrape, so every
/// server of one deployment reports the same values.
#[derive(Clone, Default)]
struct Wear {
    trials: Family<RobotLabels, Gauge>,
    episodes: Family<RobotLabels, Gauge>,
    control_steps: Family<RobotLabels, Gauge>,
    motion_seconds: Family<RobotLabels, Gauge<f64, AtomicU64>>,
    gripper_cycles: Family<RobotLabels, Gauge>,
}

/// Cheap to clone: the families share their series, the registry is read-only once built.
#[derive(Clone)]
pub struct Metrics {
    registry: std::sync::Arc<Registry>,
    requests: Family<RequestLabels, Counter>,
    latency: Family<RouteLabels, Histogram>,
    wear: Wear,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("portal");
        let requests = Family::<RequestLabels, Counter>::default();
        let latency = Family::<RouteLabels, Histogram>::new_with_constructor(|| Histogram::new(exponential_buckets(0.0005, 2.0, 16)));
        registry.register("http_requests", "HTTP requests served", requests.clone());
        registry.register("http_request_duration_seconds", "Time to produce a response", latency.clone());
        let wear = Wear::default();
        registry.register("robot_trials", "Trial results recorded on the robot so far", wear.trials.clone());
        registry.register("robot_episodes", "Recordings the robot made so far", wear.episodes.clone());
        registry.register("robot_control_steps", "Control steps of the robot's recordings so far", wear.control_steps.clone());
        registry.register("robot_motion_seconds", "Time the robot's arm was in motion so far", wear.motion_seconds.clone());
        registry.register("robot_gripper_cycles", "Gripper close cycles of the robot so far", wear.gripper_cycles.clone());
        Self { registry: std::sync::Arc::new(registry), requests, latency, wear }
    }

    /// Sets the robots' wear gauges to `robots`' values (robots gone since the last scrape
    /// are dropped).
    pub fn set_wear(&self, robots: &[portal_store::RobotWear]) {
        let w = &self.wear;
        w.trials.clear();
        w.episodes.clear();
        w.control_steps.clear();
        w.motion_seconds.clear();
        w.gripper_cycles.clear();
        for wear in robots {
            let labels = RobotLabels { robot: wear.robot.clone(), cell_class: wear.cell_class.clone() };
            w.trials.get_or_create(&labels).set(wear.trials);
            w.episodes.get_or_create(&labels).set(wear.episodes);
            w.control_steps.get_or_create(&labels).set(wear.control_steps);
            w.motion_seconds.get_or_create(&labels).set(wear.motion_ms as f64 / 1000.0);
            w.gripper_cycles.get_or_create(&labels).set(wear.gripper_cycles);
        }
    }

    pub fn render(&self) -> String {
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}

pub async fn track(State(metrics): State<Metrics>, req: Request, next: Next) -> Response {
    let route = req.extensions().get::<MatchedPath>().map(|p| p.as_str().to_owned()).unwrap_or_else(|| "unmatched".into());
    let method = req.method().to_string();
    let start = Instant::now();
    let res = next.run(req).await;
    metrics.latency.get_or_create(&RouteLabels { route: route.clone() }).observe(start.elapsed().as_secs_f64());
    metrics.requests.get_or_create(&RequestLabels { method, route, status: res.status().as_u16() }).inc();
    res
}
