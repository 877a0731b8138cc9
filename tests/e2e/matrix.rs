//! Route × role matrix. `EXPECTED` is written down here independently of the app's route
//! table: a route added to the app without an entry here fails `every_route_has_an_entry`,
//! and `each_role_gets_exactly_what_the_matrix_says` calls every route as every role.

use portal::routes::Access;
use portal_protocol::Role;
use reqwest::{Method, StatusCode};

use crate::harness::*;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Min {
    Anyone,
    Researcher,
    Operator,
    Admin,
    /// Robot workers only: every user is turned away.
    Robot,
}

const EXPECTED: &[(&str, &str, Min)] = &[
    ("GET", "/", Min::Anyone),
    ("GET", "/leaderboard", Min::Anyone),
    ("GET", "/leaderboard/{task}", Min::Anyone),
    ("GET", "/leaderboard/{task}/chart.svg", Min::Anyone),
    ("GET", "/compare", Min::Anyone),
    ("GET", "/submit", Min::Researcher),
    // Public routes that decide per submission (baselines are public, others 404).
    ("GET", "/submissions/{id}", Min::Anyone),
    ("POST", "/submissions/{id}/cancel", Min::Researcher),
    ("POST", "/submissions/{id}/resume", Min::Researcher),
    ("POST", "/submissions/{id}/withdraw", Min::Researcher),
    ("GET", "/robots", Min::Anyone),
    ("GET", "/robots/{id}/teleop", Min::Operator),
    ("GET", "/teleop/episodes", Min::Operator),
    ("GET", "/episodes", Min::Anyone),
    // Released episodes are public, the rest admins' (and an operator's own takes).
    ("GET", "/episodes/{id}", Min::Anyone),
    ("GET", "/datasets", Min::Anyone),
    // Published releases are public; building and failed ones answer 404 except to admins.
    ("GET", "/datasets/{name}/{version}", Min::Anyone),
    ("GET", "/datasets/{name}/{version}/SHA256SUMS", Min::Anyone),
    ("GET", "/datasets/{name}/{version}/files/{*path}", Min::Anyone),
    ("GET", "/docs", Min::Anyone),
    ("GET", "/docs/{page}", Min::Anyone),
    ("GET", "/downloads/{file}", Min::Anyone),
    ("GET", "/login", Min::Anyone),
    ("POST", "/login", Min::Anyone),
    ("GET", "/signup", Min::Anyone),
    ("POST", "/signup", Min::Anyone),
    ("POST", "/logout", Min::Anyone),
    ("GET", "/account", Min::Researcher),
    ("POST", "/account/tokens", Min::Researcher),
    ("POST", "/account/tokens/{id}/revoke", Min::Researcher),
    ("POST", "/account/notifications", Min::Researcher),
    ("POST", "/account/notifications/test", Min::Researcher),
    ("GET", "/admin", Min::Admin),
    ("GET", "/admin/users", Min::Admin),
    ("POST", "/admin/users/{id}/role", Min::Admin),
    ("POST", "/admin/users/{id}/disable", Min::Admin),
    ("POST", "/admin/users/{id}/enable", Min::Admin),
    ("POST", "/admin/users/{id}/reviewers", Min::Admin),
    ("GET", "/admin/audit", Min::Admin),
    ("GET", "/admin/queue", Min::Admin),
    ("POST", "/admin/queue/{id}/priority", Min::Admin),
    ("POST", "/admin/trials/{id}/requeue", Min::Admin),
    ("POST", "/admin/submissions/{id}/rerun", Min::Admin),
    ("GET", "/admin/grid", Min::Admin),
    ("GET", "/admin/boards", Min::Admin),
    ("POST", "/admin/boards", Min::Admin),
    ("GET", "/admin/datasets", Min::Admin),
    ("POST", "/admin/datasets", Min::Admin),
    ("POST", "/admin/episodes/{id}/delete", Min::Admin),
    ("GET", "/admin/review", Min::Admin),
    ("POST", "/admin/episodes/{id}/review", Min::Admin),
    // An operator's reviewer's page and decisions (each decides per episode).
    ("GET", "/review", Min::Operator),
    ("POST", "/review/episodes/{id}/review", Min::Operator),
    ("GET", "/admin/robots", Min::Admin),
    ("POST", "/admin/robots", Min::Admin),
    ("GET", "/admin/robots/{id}", Min::Admin),
    ("POST", "/admin/robots/{id}/token", Min::Admin),
    ("POST", "/admin/robots/{id}/hold", Min::Admin),
    ("POST", "/admin/robots/{id}/mode", Min::Admin),
    ("POST", "/admin/robots/{id}/estop", Min::Admin),
    ("POST", "/admin/robots/{id}/self-check", Min::Admin),
    ("POST", "/admin/robots/{id}/canary", Min::Admin),
    ("POST", "/admin/submissions/{id}/reevaluate", Min::Admin),
    ("POST", "/api/v1/submissions/{id}/reevaluate", Min::Admin),
    ("POST", "/admin/robots/{id}/reverify", Min::Admin),
    ("POST", "/admin/robots/{id}/demonstration", Min::Admin),
    ("GET", "/api/v1/me", Min::Researcher),
    ("PATCH", "/api/v1/me", Min::Researcher),
    ("GET", "/api/v1/me/notifications", Min::Researcher),
    ("PUT", "/api/v1/me/notifications", Min::Researcher),
    ("GET", "/api/v1/tokens", Min::Researcher),
    ("POST", "/api/v1/tokens", Min::Researcher),
    ("DELETE", "/api/v1/tokens/{id}", Min::Researcher),
    ("GET", "/api/v1/admin/users", Min::Admin),
    ("PATCH", "/api/v1/admin/users/{id}", Min::Admin),
    ("PUT", "/api/v1/admin/users/{id}/reviewers/{reviewer}", Min::Admin),
    ("DELETE", "/api/v1/admin/users/{id}/reviewers/{reviewer}", Min::Admin),
    ("GET", "/api/v1/robots", Min::Anyone),
    ("GET", "/api/v1/worker", Min::Robot),
    ("GET", "/api/v1/robots/{id}/teleop", Min::Operator),
    ("POST", "/api/v1/teleop/episodes/{id}/discard", Min::Operator),
    ("POST", "/api/v1/robots/{id}/estop", Min::Admin),
    ("POST", "/api/v1/robots/{id}/mode", Min::Admin),
    ("GET", "/api/v1/admin/robots/{id}/canaries", Min::Admin),
    ("POST", "/api/v1/admin/robots/{id}/canaries", Min::Admin),
    ("POST", "/api/v1/admin/robots/{id}/reverify", Min::Admin),
    ("PUT", "/api/v1/worker/episodes/{id}", Min::Robot),
    ("GET", "/api/v1/worker/trials/{id}/package", Min::Robot),
    ("GET", "/api/v1/worker/teleop/{session}/package", Min::Robot),
    ("GET", "/api/v1/worker/trials/{id}/policy", Min::Robot),
    ("POST", "/api/v1/submissions", Min::Researcher),
    ("POST", "/api/v1/submissions/validate", Min::Researcher),
    ("GET", "/api/v1/submissions", Min::Researcher),
    ("GET", "/api/v1/submissions/{id}", Min::Anyone),
    ("GET", "/api/v1/submissions/{id}/events", Min::Anyone),
    ("GET", "/api/v1/trials/{id}/video", Min::Anyone),
    ("GET", "/api/v1/leaderboard/{task}", Min::Anyone),
    ("GET", "/api/v1/compare", Min::Anyone),
    ("GET", "/api/v1/boards", Min::Anyone),
    ("POST", "/api/v1/submissions/{id}/cancel", Min::Researcher),
    ("POST", "/api/v1/submissions/{id}/resume", Min::Researcher),
    ("GET", "/api/v1/submissions/{id}/agent", Min::Researcher),
    ("GET", "/api/v1/submissions/{id}/agent/sessions/{session}", Min::Researcher),
    ("POST", "/api/v1/submissions/{id}/withdraw", Min::Researcher),
    ("POST", "/api/v1/submissions/{id}/rerun", Min::Admin),
    ("GET", "/api/v1/submissions/{id}/package", Min::Researcher),
    ("GET", "/api/v1/tasks/{task}/example-policy", Min::Anyone),
    // In the caller's view: released episodes for everyone, all for admins.
    ("GET", "/api/v1/episodes", Min::Anyone),
    // Released episodes for anyone, an operator's own takes, the rest 404 except to admins.
    ("GET", "/api/v1/episodes/{id}", Min::Anyone),
    ("DELETE", "/api/v1/episodes/{id}", Min::Admin),
    ("POST", "/api/v1/episodes/{id}/review", Min::Operator),
    ("GET", "/api/v1/episodes/{id}/recording", Min::Anyone),
    ("GET", "/api/v1/episodes/{id}/video", Min::Anyone),
    ("GET", "/api/v1/datasets", Min::Anyone),
    ("POST", "/api/v1/datasets", Min::Admin),
    ("GET", "/api/v1/datasets/{name}/{version}", Min::Anyone),
    ("GET", "/api/openapi.json", Min::Anyone),
    ("GET", "/healthz", Min::Anyone),
    ("GET", "/readyz", Min::Anyone),
    ("GET", "/metrics", Min::Anyone),
    ("GET", "/static/{*path}", Min::Anyone),
];

fn as_access(m: Min) -> Access {
    match m {
        Min::Anyone => Access::Public,
        Min::Researcher => Access::Role(Role::Researcher),
        Min::Operator => Access::Role(Role::Operator),
        Min::Admin => Access::Role(Role::Admin),
        Min::Robot => Access::Robot,
    }
}

#[test]
fn every_route_has_an_entry() {
    let specs = portal::routes::route_specs();
    for spec in &specs {
        let entry = EXPECTED
            .iter()
            .find(|(m, p, _)| *m == spec.method.as_str() && *p == spec.path)
            .unwrap_or_else(|| panic!("{} {} has no entry in the role matrix", spec.method, spec.path));
        assert_eq!(as_access(entry.2), spec.access, "{} {} access differs", spec.method, spec.path);
    }
    for (m, p, _) in EXPECTED {
        assert!(specs.iter().any(|s| s.method.as_str() == *m && s.path == *p), "the matrix lists {m} {p}, which the app does not serve");
    }
}

/// True when the response is the access layer turning the caller away.
async fn denied(res: reqwest::Response, path: &str) -> bool {
    let status = res.status();
    if status == StatusCode::SEE_OTHER {
        return location(&res).starts_with("/login?next=");
    }
    if status == StatusCode::FORBIDDEN {
        return true;
    }
    if status == StatusCode::UNAUTHORIZED && path.starts_with("/api/") {
        let body: serde_json::Value = res.json().await.unwrap_or_default();
        return body["code"] == "unauthorized";
    }
    false
}

#[tokio::test]
async fn each_role_gets_exactly_what_the_matrix_says() {
    let t = TestServer::start().await;
    let mut users = vec![(None, None)];
    for (i, role) in Role::ALL.into_iter().enumerate() {
        let u = t.create_user(&format!("matrix{i}@example.org"), role).await;
        users.push((Some(role), Some(u)));
    }
    for (method, path, min) in EXPECTED {
        // Ids that exist nowhere: handlers answer 404, which is past the access check.
        let concrete = path.replace("{id}", "999999").replace("{task}", "scooping").replace("{*path}", "css/portal.css");
        for (role, user) in &users {
            // A fresh session each time: some routes (log out) end the one they are called with.
            let client = match user {
                Some(u) => t.session_for(u).await,
                None => t.browser(),
            };
            let csrf = client.csrf("/").await;
            let req = client.http.request(Method::from_bytes(method.as_bytes()).unwrap(), t.url(&concrete)).header("x-csrf-token", &csrf);
            let req = if concrete.starts_with("/api/") && *method != "GET" && *method != "DELETE" {
                req.json(&serde_json::json!({}))
            } else if *method == "POST" {
                req.form(&[("_csrf", csrf.as_str())])
            } else {
                req
            };
            let res = req.send().await.unwrap();
            let status = res.status();
            let allowed = as_access(*min).allows(*role);
            assert_eq!(
                !denied(res, &concrete).await,
                allowed,
                "{method} {concrete} as {role:?}: status {status}, expected {}",
                if allowed { "allowed" } else { "denied" }
            );
        }
    }
}
