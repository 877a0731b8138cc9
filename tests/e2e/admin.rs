use portal_protocol::Role;
use portal_store::AuditActor;
use reqwest::StatusCode;

use crate::harness::*;

#[tokio::test]
async fn admins_change_roles_disable_users_and_every_change_is_audited() {
    let t = TestServer::start().await;
    let admin = t.create_user("root@example.org", Role::Admin).await;
    let user = t.create_user("op@example.org", Role::Researcher).await;
    let a = t.session_for(&admin).await;

    let (status, html) = a.get_text("/admin/users").await;
    assert_eq!(status, StatusCode::OK);
    assert!(html.contains("op@example.org") && html.contains("root@example.org"));

    let res = a.submit("/admin/users", &format!("/admin/users/{}/role", user.id), &[("role", "operator")]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    assert_eq!(t.store().user(user.id).await.unwrap().unwrap().role, Role::Operator);
    let (_, html) = a.get_text("/admin/users").await;
    assert!(html.contains("op@example.org is now operator."));

    let u = t.session_for(&user).await;
    assert!(u.me().await.is_some());
    let res = a.submit("/admin/users", &format!("/admin/users/{}/disable", user.id), &[]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    assert!(u.me().await.is_none(), "disabled users are signed out");
    a.submit("/admin/users", &format!("/admin/users/{}/enable", user.id), &[]).await;
    assert!(!t.store().user(user.id).await.unwrap().unwrap().disabled);

    let res = a.submit("/admin/users", &format!("/admin/users/{}/role", user.id), &[("role", "superuser")]).await;
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);

    let log = t.store().audit_log(10).await.unwrap();
    let actions: Vec<&str> = log.iter().map(|e| e.action.as_str()).collect();
    assert_eq!(actions, ["user.enable", "user.disable", "user.role"]);
    assert!(log.iter().all(|e| e.actor_id == Some(admin.id)));
    assert_eq!(log[2].detail, "researcher -> operator");
    let (_, html) = a.get_text("/admin/audit").await;
    assert!(html.contains("user.disable") && html.contains("researcher -&#62; operator"));
}

#[tokio::test]
async fn the_last_admin_cannot_be_demoted_or_disabled() {
    let t = TestServer::start().await;
    let admin = t.create_user("only@example.org", Role::Admin).await;
    let a = t.session_for(&admin).await;
    let res = a.submit("/admin/users", &format!("/admin/users/{}/role", admin.id), &[("role", "researcher")]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    let (_, html) = a.get_text("/admin/users").await;
    assert!(html.contains("last active admin"), "the refusal is explained");
    let res = a.submit("/admin/users", &format!("/admin/users/{}/disable", admin.id), &[]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    let me = t.store().user(admin.id).await.unwrap().unwrap();
    assert_eq!((me.role, me.disabled), (Role::Admin, false));

    // Over the API: 409 with the reason.
    let token = t.token_for(&admin).await;
    let res = t
        .api(&token)
        .patch(t.url(&format!("/api/v1/admin/users/{}", admin.id)))
        .json(&serde_json::json!({"disabled": true}))
        .send()
        .await
        .unwrap();
    let (status, _, msg) = json_error(res).await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(msg.contains("last active admin"));

    // With a second admin, the first may step down.
    let second = t.create_user("second@example.org", Role::Admin).await;
    t.store().set_user_role(AuditActor::user(second.id), admin.id, Role::Researcher).await.unwrap();
}

#[tokio::test]
async fn admin_api_lists_and_updates_users() {
    let t = TestServer::start().await;
    let admin = t.create_user("boss@example.org", Role::Admin).await;
    let user = t.create_user("worker@example.org", Role::Researcher).await;
    let api = t.api(&t.token_for(&admin).await);
    let users: Vec<serde_json::Value> = api.get(t.url("/api/v1/admin/users")).send().await.unwrap().json().await.unwrap();
    assert_eq!(users.len(), 2);
    let res = api
        .patch(t.url(&format!("/api/v1/admin/users/{}", user.id)))
        .json(&serde_json::json!({"role": "operator", "disabled": true}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let v: serde_json::Value = res.json().await.unwrap();
    assert_eq!((v["role"].as_str(), v["disabled"].as_bool()), (Some("operator"), Some(true)));
    let res = api.patch(t.url("/api/v1/admin/users/424242")).json(&serde_json::json!({"role": "admin"})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::NOT_FOUND);
    let res = api.patch(t.url(&format!("/api/v1/admin/users/{}", user.id))).json(&serde_json::json!({"role": "god"})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
}

#[tokio::test]
async fn user_provided_text_is_escaped_everywhere() {
    let t = TestServer::start().await;
    let admin = t.create_user("esc@example.org", Role::Admin).await;
    let evil = "<script>alert(1)</script>\"'&";
    t.store().set_display_name(admin.id, evil).await.unwrap();
    let a = t.session_for(&admin).await;
    let s = a.csrf("/account").await;
    a.post_form("/account/tokens", &[("_csrf", &s), ("name", "<img src=x onerror=alert(2)>")]).await;
    for page in ["/", "/account", "/admin/users"] {
        let (_, html) = a.get_text(page).await;
        assert!(!html.contains("<script>alert(1)"), "{page} leaks raw markup");
        assert!(!html.contains("<img src=x"), "{page} leaks raw markup");
        assert!(html.contains("&#60;script&#62;alert(1)&#60;/script&#62;"), "{page} shows the escaped name");
    }
}
