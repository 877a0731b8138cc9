//! Malformed, oversized and hostile input: each gets a clear error and nothing is written.

use portal_protocol::Role;
use reqwest::StatusCode;

use crate::harness::*;

#[tokio::test]
async fn sign_up_rejects_bad_fields_keeps_input_and_writes_nothing() {
    let t = TestServer::start().await;
    let long_email = format!("{}@example.org", "a".repeat(300));
    let long_name = "n".repeat(101);
    let huge_password = "p".repeat(5000);
    let cases: Vec<(&str, &str, &str, &str, &str)> = vec![
        ("not-an-email", "Ann", PASSWORD, "email", "not a valid email"),
        (&long_email, "Ann", PASSWORD, "email", "at most 254"),
        ("ann@example.org", &long_name, PASSWORD, "display_name", "at most 100"),
        ("ann@example.org", "   ", PASSWORD, "display_name", "enter a display name"),
        ("ann@example.org", "Ann", "short", "password", "at least 10"),
        ("ann@example.org", "Ann", &huge_password, "password", "at most 1024"),
    ];
    for (email, name, pw, field, message) in cases {
        let res = t.browser().signup(email, name, pw).await;
        assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY, "{field}");
        let html = res.text().await.unwrap();
        assert!(html.contains(&format!("id=\"{field}-error\"")), "error shown at {field}");
        assert!(html.contains(message), "{field}: expected {message:?}");
        assert!(!html.contains(PASSWORD), "passwords are never echoed");
    }
    assert!(t.store().list_users().await.unwrap().is_empty(), "nothing half-written");
    // A valid name is kept when only the email is wrong.
    let html = t.browser().signup("nope", "Ann Keeps", PASSWORD).await.text().await.unwrap();
    assert!(html.contains("value=\"Ann Keeps\""));
}

#[tokio::test]
async fn duplicate_email_is_refused_case_insensitively() {
    let t = TestServer::start().await;
    assert_eq!(t.browser().signup("Bea@Example.org", "Bea", PASSWORD).await.status(), StatusCode::SEE_OTHER);
    let res = t.browser().signup("  bea@example.ORG ", "Other Bea", PASSWORD).await;
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(res.text().await.unwrap().contains("already exists"));
    let users = t.store().list_users().await.unwrap();
    assert_eq!(users.len(), 1);
    assert_eq!(users[0].display_name, "Bea");
}

#[tokio::test]
async fn api_json_errors_are_clear() {
    let t = TestServer::start().await;
    let u = t.create_user("cal@example.org", Role::Researcher).await;
    let token = t.token_for(&u).await;
    let api = t.api(&token);
    let url = t.url("/api/v1/me");

    let res = api.patch(&url).header("content-type", "application/json").body("{\"display_name\": ").send().await.unwrap();
    let (status, code, msg) = json_error(res).await;
    assert_eq!((status, code.as_str()), (StatusCode::BAD_REQUEST, "bad_request"));
    assert!(msg.contains("malformed JSON"), "{msg}");

    let res = api.patch(&url).header("content-type", "text/plain").body("{}").send().await.unwrap();
    let (status, code, _) = json_error(res).await;
    assert_eq!((status, code.as_str()), (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type"));

    let res = api.patch(&url).json(&serde_json::json!({"display_name": 42})).send().await.unwrap();
    assert_eq!(json_error(res).await.0, StatusCode::UNPROCESSABLE_ENTITY);

    let res = api.patch(&url).json(&serde_json::json!({"role": "admin"})).send().await.unwrap();
    let (status, _, msg) = json_error(res).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "unknown fields are refused, not ignored");
    assert!(msg.contains("role"), "{msg}");

    let res = api.patch(&url).json(&serde_json::json!({"display_name": "x".repeat(101)})).send().await.unwrap();
    let (status, _, msg) = json_error(res).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(msg.contains("at most 100"));

    let huge = format!("{{\"display_name\": \"{}\"}}", "x".repeat(2 * 1024 * 1024));
    let res = api.patch(&url).header("content-type", "application/json").body(huge).send().await.unwrap();
    assert_eq!(json_error(res).await.0, StatusCode::PAYLOAD_TOO_LARGE);

    let res = api.post(t.url("/api/v1/tokens")).json(&serde_json::json!({"name": "t", "expires_days": 0})).send().await.unwrap();
    assert_eq!(json_error(res).await.0, StatusCode::UNPROCESSABLE_ENTITY);
    let res = api.delete(t.url("/api/v1/tokens/not-a-number")).send().await.unwrap();
    assert_eq!(json_error(res).await.0, StatusCode::NOT_FOUND);

    let me: serde_json::Value = api.get(&url).send().await.unwrap().json().await.unwrap();
    assert_eq!(me["display_name"], "cal", "nothing changed");
    assert_eq!(t.store().list_api_tokens(u.id).await.unwrap().len(), 1, "no token half-created");

    let res = api.patch(&url).json(&serde_json::json!({"display_name": "  Cal  "})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(res.json::<serde_json::Value>().await.unwrap()["display_name"], "Cal");
}

#[tokio::test]
async fn malformed_authorization_headers_are_refused() {
    let t = TestServer::start().await;
    let http = reqwest::Client::new();
    for value in ["Basic dXNlcjpwYXNz", "Bearer", "Bearer ", "pat_abc", &format!("Bearer {}", "x".repeat(5000))] {
        let res = http.get(t.url("/api/v1/me")).header("authorization", value).send().await.unwrap();
        let (status, code, _) = json_error(res).await;
        assert_eq!((status, code.as_str()), (StatusCode::UNAUTHORIZED, "unauthorized"), "{value:.20}");
    }
}

#[tokio::test]
async fn hostile_page_forms_get_clear_errors() {
    let t = TestServer::start().await;
    let u = t.create_user("dan@example.org", Role::Researcher).await;
    let b = t.session_for(&u).await;
    // Token form: a name that is too long, a non-number expiry, control characters.
    for (name, days, msg) in [
        ("x".repeat(101), "", "at most 100"),
        ("ok".to_string(), "soon", "whole number"),
        ("bad\u{7}name".to_string(), "", "control characters"),
    ] {
        let res = b.submit("/account", "/account/tokens", &[("name", &name), ("expires_days", days)]).await;
        assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert!(res.text().await.unwrap().contains(msg), "{msg}");
    }
    assert!(t.store().list_api_tokens(u.id).await.unwrap().is_empty());
    // Wrong content type on a page form: CSRF cannot be read from it, so it is refused.
    let res = b.http.post(t.url("/account/tokens")).body("name=x").send().await.unwrap();
    assert_eq!(res.status(), StatusCode::FORBIDDEN);
    // A form body over the limit.
    let csrf = b.csrf("/account").await;
    let big = "n".repeat(200_000);
    let res = b.post_form("/account/tokens", &[("_csrf", &csrf), ("name", &big)]).await;
    assert_eq!(res.status(), StatusCode::PAYLOAD_TOO_LARGE);
    assert!(is_html(&res));
}
