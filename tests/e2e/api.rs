use portal_protocol::Role;
use portal_protocol::api::{CreatedToken, Me, TokenInfo};
use reqwest::StatusCode;

use crate::harness::*;

#[tokio::test]
async fn tokens_over_the_api() {
    let t = TestServer::start().await;
    let u = t.create_user("api@example.org", Role::Operator).await;
    let api = t.api(&t.token_for(&u).await);
    let me: Me = api.get(t.url("/api/v1/me")).send().await.unwrap().json().await.unwrap();
    assert_eq!((me.id, me.email.as_str(), me.role), (u.id, "api@example.org", Role::Operator));

    let res = api.post(t.url("/api/v1/tokens")).json(&serde_json::json!({"name": "ci", "expires_days": 7})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::CREATED);
    let created: CreatedToken = res.json().await.unwrap();
    assert!(created.secret.starts_with("pat_"));
    assert!(created.token.expires_at.is_some());
    let list: Vec<TokenInfo> = api.get(t.url("/api/v1/tokens")).send().await.unwrap().json().await.unwrap();
    assert_eq!(list.len(), 2);
    let body = api.get(t.url("/api/v1/tokens")).send().await.unwrap().text().await.unwrap();
    assert!(!body.contains(&created.secret), "secrets are never listed");
    // Every API time is UTC ISO 8601 to the millisecond, the same text as the CSV exports.
    let raw: serde_json::Value = serde_json::from_str(&body).unwrap();
    for field in ["created_at", "expires_at"] {
        let text = raw[0][field].as_str().or(raw[1][field].as_str()).unwrap_or_else(|| panic!("{field} is text: {body}"));
        let at = chrono::DateTime::parse_from_rfc3339(text).unwrap_or_else(|e| panic!("{field} {text:?}: {e}"));
        assert!(text.ends_with('Z') && text.len() == "2026-12-17T07:18:45.123Z".len(), "{field}: {text}");
        assert!((at.timestamp_millis() - portal_store::now_millis()).abs() < 8 * 86_400_000, "{field}: {text}");
    }

    let res = api.delete(t.url(&format!("/api/v1/tokens/{}", created.token.id))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::NO_CONTENT);
    let res = t.api(&created.secret).get(t.url("/api/v1/me")).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::UNAUTHORIZED);
}

#[tokio::test]
async fn openapi_documents_every_api_route() {
    let t = TestServer::start().await;
    let doc: serde_json::Value = reqwest::get(t.url("/api/openapi.json")).await.unwrap().json().await.unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    assert!(doc["components"]["securitySchemes"]["bearer"].is_object());
    for spec in portal::routes::route_specs() {
        if !spec.path.starts_with("/api/v1/") {
            continue;
        }
        let method = spec.method.as_str().to_lowercase();
        assert!(doc["paths"][spec.path][&method].is_object(), "{} {} is not in the OpenAPI document", spec.method, spec.path);
    }
    let me = &doc["paths"]["/api/v1/me"]["get"]["responses"]["200"]["content"]["application/json"]["schema"];
    assert_eq!(me["$ref"], "#/components/schemas/Me");
}
