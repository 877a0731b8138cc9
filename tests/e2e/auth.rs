use portal_protocol::Role;
use portal_store::{AuditActor, NewApiToken, now_millis};
use reqwest::StatusCode;

use crate::harness::*;

#[tokio::test]
async fn sign_up_log_out_log_in() {
    let t = TestServer::start().await;
    let b = t.browser();
    let res = b.signup("Ada@Example.org", "Ada Lovelace", PASSWORD).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    assert_eq!(location(&res), "/account");
    let me = b.me().await.expect("signed in after sign-up");
    assert_eq!(me["email"], "ada@example.org");
    assert_eq!(me["display_name"], "Ada Lovelace");
    assert_eq!(me["role"], "researcher");
    let (status, html) = b.get_text("/account").await;
    assert_eq!(status, StatusCode::OK);
    assert!(html.contains("Welcome, Ada Lovelace!"), "flash shown after the redirect");
    let (_, again) = b.get_text("/account").await;
    assert!(!again.contains("Welcome, Ada Lovelace!"), "flash shown once");

    let res = b.submit("/account", "/logout", &[]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    assert!(b.me().await.is_none(), "logged out");
    let res = b.get("/account").await;
    assert_eq!(location(&res), "/login?next=%2Faccount");

    let res = b.login("ada@example.org", PASSWORD).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    assert_eq!(b.me().await.unwrap()["email"], "ada@example.org");
    t.stop().await;
}

#[tokio::test]
async fn login_goes_back_to_next_but_never_off_site() {
    let t = TestServer::start().await;
    t.create_user("bo@example.org", Role::Researcher).await;
    let b = t.browser();
    let csrf = b.csrf("/login").await;
    let res = b.post_form("/login", &[("_csrf", &csrf), ("email", "bo@example.org"), ("password", PASSWORD), ("next", "/account")]).await;
    assert_eq!(location(&res), "/account");
    let b = t.browser();
    let csrf = b.csrf("/login").await;
    let res =
        b.post_form("/login", &[("_csrf", &csrf), ("email", "bo@example.org"), ("password", PASSWORD), ("next", "//evil.example/")]).await;
    assert_eq!(location(&res), "/");
    // A tab or newline that browsers drop would make it `//evil.example/`; CR/LF used to answer 500.
    for next in ["/\t/evil.example/", "/\r\n/evil.example/"] {
        let b = t.browser();
        let csrf = b.csrf("/login").await;
        let res = b.post_form("/login", &[("_csrf", &csrf), ("email", "bo@example.org"), ("password", PASSWORD), ("next", next)]).await;
        assert_eq!((res.status(), location(&res)), (StatusCode::SEE_OTHER, "/".to_owned()), "{next:?}");
        // Signed in, GET /login with it goes home too.
        let res = b.get(&format!("/login?next={}", url::form_urlencoded::byte_serialize(next.as_bytes()).collect::<String>())).await;
        assert_eq!(location(&res), "/", "{next:?}");
    }
}

#[tokio::test]
async fn wrong_password_and_unknown_account_look_the_same() {
    let t = TestServer::start().await;
    t.create_user("cy@example.org", Role::Researcher).await;
    for (email, pw) in [("cy@example.org", "wrong password!"), ("nobody@example.org", PASSWORD)] {
        let b = t.browser();
        let res = b.login(email, pw).await;
        assert_eq!(res.status(), StatusCode::UNAUTHORIZED);
        let html = res.text().await.unwrap();
        assert!(html.contains("Wrong email or password"), "{html}");
        assert!(html.contains(&format!("value=\"{email}\"")), "email kept in the form");
        assert!(b.me().await.is_none());
    }
}

#[tokio::test]
async fn disabled_users_cannot_log_in_and_lose_sessions_and_tokens() {
    let t = TestServer::start().await;
    let admin = t.create_user("root@example.org", Role::Admin).await;
    let user = t.create_user("dee@example.org", Role::Researcher).await;
    let b = t.browser();
    assert_eq!(b.login("dee@example.org", PASSWORD).await.status(), StatusCode::SEE_OTHER);
    let token = t.token_for(&user).await;
    assert_eq!(t.api(&token).get(t.url("/api/v1/me")).send().await.unwrap().status(), StatusCode::OK);

    t.store().set_user_disabled(AuditActor::user(admin.id), user.id, true).await.unwrap();
    assert!(b.me().await.is_none(), "session ended");
    let res = t.api(&token).get(t.url("/api/v1/me")).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::UNAUTHORIZED);
    let res = t.browser().login("dee@example.org", PASSWORD).await;
    assert_eq!(res.status(), StatusCode::UNAUTHORIZED);
    assert!(res.text().await.unwrap().contains("disabled"));
    // Without the password, a disabled account looks like any failed login.
    let res = t.browser().login("dee@example.org", "not the password").await;
    assert!(!res.text().await.unwrap().contains("disabled"));
}

#[tokio::test]
async fn login_attempts_are_rate_limited() {
    let t = TestServer::start_with(|c| c.login_attempts_per_minute = 3).await;
    t.create_user("eve@example.org", Role::Researcher).await;
    let b = t.browser();
    for _ in 0..3 {
        assert_eq!(b.login("eve@example.org", "guess guess guess").await.status(), StatusCode::UNAUTHORIZED);
    }
    let res = b.login("eve@example.org", PASSWORD).await;
    assert_eq!(res.status(), StatusCode::TOO_MANY_REQUESTS);
    assert!(res.headers().contains_key("retry-after"));
    assert!(is_html(&res));
    assert!(b.me().await.is_none(), "even the right password is refused while limited");
}

#[tokio::test]
async fn forms_without_a_valid_csrf_token_are_rejected() {
    let t = TestServer::start().await;
    let user = t.create_user("fay@example.org", Role::Researcher).await;
    let b = t.browser();
    // No token, a wrong token, and a token from another browser.
    let other = t.browser().csrf("/login").await;
    for csrf in [None, Some("x".repeat(43)), Some(other)] {
        let mut fields = vec![("email", "fay@example.org"), ("password", PASSWORD)];
        if let Some(c) = &csrf {
            fields.push(("_csrf", c));
        }
        b.get("/login").await;
        let res = b.post_form("/login", &fields).await;
        assert_eq!(res.status(), StatusCode::FORBIDDEN, "csrf {csrf:?}");
        assert!(res.text().await.unwrap().contains("security token"));
    }
    assert!(b.me().await.is_none());

    // Signed in: the token is bound to the session; an anonymous page's token does not work.
    let s = t.session_for(&user).await;
    let anon_token = t.browser().csrf("/").await;
    let res = s.post_form("/account/tokens", &[("_csrf", &anon_token), ("name", "x")]).await;
    assert_eq!(res.status(), StatusCode::FORBIDDEN);
    assert!(t.store().list_api_tokens(user.id).await.unwrap().is_empty());
    // JSON from a browser session needs the header.
    let res = s.http.post(t.url("/api/v1/tokens")).json(&serde_json::json!({"name": "x"})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::FORBIDDEN);
    let csrf = s.csrf("/account").await;
    let res =
        s.http.post(t.url("/api/v1/tokens")).header("x-csrf-token", csrf).json(&serde_json::json!({"name": "x"})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::CREATED);

    // Signed out, an API call is told to authenticate, not about a form's token: with no
    // credentials, with a signed-out browser's cookies or with a token that is not one.
    let anon = t.browser();
    for (what, req) in [
        ("nothing", anon.http.post(t.url("/api/v1/tokens"))),
        ("a browser's cookies without a session", b.http.post(t.url("/api/v1/tokens"))),
        ("a wrong token", anon.http.post(t.url("/api/v1/submissions")).bearer_auth("portal_not-a-token")),
    ] {
        let res = req.json(&serde_json::json!({"name": "x"})).send().await.unwrap();
        assert_eq!(res.status(), StatusCode::UNAUTHORIZED, "{what}");
        let body: serde_json::Value = res.json().await.unwrap();
        assert_eq!(body["code"], "unauthorized", "{what}: {body}");
    }
    assert_eq!(t.store().list_api_tokens(user.id).await.unwrap().len(), 1, "nothing was made signed out");
}

#[tokio::test]
async fn sessions_expire() {
    let t = TestServer::start_with(|c| c.session_ttl_secs = 1).await;
    t.create_user("gil@example.org", Role::Researcher).await;
    let b = t.browser();
    b.login("gil@example.org", PASSWORD).await;
    assert!(b.me().await.is_some());
    tokio::time::sleep(std::time::Duration::from_millis(1300)).await;
    assert!(b.me().await.is_none(), "expired session no longer authenticates");
    let res = b.get("/account").await;
    assert!(location(&res).starts_with("/login"));
}

#[tokio::test]
async fn each_login_gets_a_new_session() {
    let t = TestServer::start().await;
    let user = t.create_user("hal@example.org", Role::Researcher).await;
    let secret = t.session_secret(&user).await;
    let old = t.browser_with_session(&secret);
    let csrf = old.csrf("/").await;
    let res = old.post_form("/login", &[("_csrf", &csrf), ("email", "hal@example.org"), ("password", PASSWORD)]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    let set = res.headers().get_all("set-cookie").iter().any(|v| v.to_str().unwrap().starts_with("portal_session="));
    assert!(set, "a fresh session cookie is issued");
    assert!(old.me().await.is_some(), "the browser now holds the new session");
    let stale = t.browser_with_session(&secret);
    assert!(stale.me().await.is_none(), "the previous session id no longer works");
}

#[tokio::test]
async fn tokens_are_shown_once_listed_by_prefix_and_revocable() {
    let t = TestServer::start().await;
    let user = t.create_user("ivy@example.org", Role::Researcher).await;
    let b = t.session_for(&user).await;
    let res = b.submit("/account", "/account/tokens", &[("name", "laptop"), ("expires_days", "30")]).await;
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(res.headers()["cache-control"], "no-store");
    let html = res.text().await.unwrap();
    let start = html.find("value=\"pat_").expect("secret shown") + 7;
    let secret = &html[start..start + 47];
    assert!(secret.starts_with("pat_"));

    let (_, listing) = b.get_text("/account").await;
    assert!(listing.contains("laptop"));
    assert!(listing.contains(&secret[..10]), "prefix listed");
    assert!(!listing.contains(secret), "secret never shown again");
    // Only the hash is stored.
    let stored = t.store().user_by_api_token(secret, now_millis()).await.unwrap();
    assert!(stored.is_none(), "the raw secret is not a key in the database");

    let api = t.api(secret);
    let me: serde_json::Value = api.get(t.url("/api/v1/me")).send().await.unwrap().json().await.unwrap();
    assert_eq!(me["email"], "ivy@example.org");
    assert_eq!(me["id"], user.id);

    let id = t.store().list_api_tokens(user.id).await.unwrap()[0].id;
    let res = b.submit("/account", &format!("/account/tokens/{id}/revoke"), &[]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    let (status, code, msg) = json_error(api.get(t.url("/api/v1/me")).send().await.unwrap()).await;
    assert_eq!((status, code.as_str()), (StatusCode::UNAUTHORIZED, "unauthorized"));
    assert!(msg.contains("revoked"));
    let (_, listing) = b.get_text("/account").await;
    assert!(listing.contains("status-revoked"));
}

#[tokio::test]
async fn expired_tokens_and_other_users_tokens_do_not_work() {
    let t = TestServer::start().await;
    let a = t.create_user("jo@example.org", Role::Researcher).await;
    let b = t.create_user("kim@example.org", Role::Researcher).await;
    let secret = "pat_expired_expired_expired_expired_expired__";
    t.store()
        .create_api_token(NewApiToken {
            user_id: a.id,
            name: "old".into(),
            token_hash: portal::auth::secrets::fingerprint(secret),
            prefix: "pat_ex".into(),
            created_at: now_millis() - 10_000,
            expires_at: Some(now_millis() - 1),
        })
        .await
        .unwrap();
    let res = t.api(secret).get(t.url("/api/v1/me")).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::UNAUTHORIZED);

    // Kim cannot revoke Jo's token.
    let jo_token = t.store().list_api_tokens(a.id).await.unwrap()[0].id;
    let kim = t.session_for(&b).await;
    let res = kim.submit("/account", &format!("/account/tokens/{jo_token}/revoke"), &[]).await;
    assert_eq!(res.status(), StatusCode::NOT_FOUND);
    let kim_token = t.token_for(&b).await;
    let res = t.api(&kim_token).delete(t.url(&format!("/api/v1/tokens/{jo_token}"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::NOT_FOUND);
    assert!(t.store().list_api_tokens(a.id).await.unwrap()[0].revoked_at.is_none());
}

#[tokio::test]
async fn closed_sign_up_refuses_new_accounts() {
    let t = TestServer::start_with(|c| c.open_signup = false).await;
    let b = t.browser();
    assert_eq!(b.get("/signup").await.status(), StatusCode::FORBIDDEN);
    let csrf = b.csrf("/login").await;
    let res = b.post_form("/signup", &[("_csrf", &csrf), ("email", "x@example.org"), ("display_name", "X"), ("password", PASSWORD)]).await;
    assert_eq!(res.status(), StatusCode::FORBIDDEN);
    assert!(t.store().list_users().await.unwrap().is_empty());
}

/// A browser whose requests arrive through a proxy that says they come from `client`.
fn browser_from(t: &TestServer, client: &str) -> Browser {
    let mut headers = reqwest::header::HeaderMap::new();
    headers.insert("x-forwarded-for", client.parse().unwrap());
    Browser {
        http: reqwest::Client::builder()
            .cookie_store(true)
            .redirect(reqwest::redirect::Policy::none())
            .default_headers(headers)
            .build()
            .unwrap(),
        base: t.base.clone(),
    }
}

#[tokio::test]
async fn a_flood_from_one_address_does_not_lock_the_owner_out() {
    let t = TestServer::start_with(|c| {
        c.login_attempts_per_minute = 3;
        c.trusted_proxies = vec!["127.0.0.1/32".parse().unwrap()];
    })
    .await;
    t.create_user("owner@example.org", Role::Researcher).await;
    let attacker = browser_from(&t, "198.51.100.7");
    let mut limited = 0;
    for _ in 0..12 {
        if attacker.login("owner@example.org", "guess guess guess").await.status() == StatusCode::TOO_MANY_REQUESTS {
            limited += 1;
        }
    }
    assert_eq!(limited, 9, "the flooding address is stopped after its 3 attempts");
    // The owner, from another address behind the same proxy, signs in.
    let owner = browser_from(&t, "203.0.113.9");
    assert_eq!(owner.login("owner@example.org", PASSWORD).await.status(), StatusCode::SEE_OTHER);
    assert!(owner.me().await.is_some());
    t.stop().await;
}

#[tokio::test]
async fn forwarded_addresses_are_believed_only_from_trusted_proxies() {
    // No trusted proxy: a client that makes up X-Forwarded-For is still one address.
    let t = TestServer::start_with(|c| c.login_attempts_per_minute = 3).await;
    t.create_user("fay@example.org", Role::Researcher).await;
    let mut statuses = Vec::new();
    for i in 0..5 {
        statuses.push(browser_from(&t, &format!("192.0.2.{i}")).login("nobody@example.org", "guess guess guess").await.status());
    }
    assert_eq!(statuses.iter().filter(|s| **s == StatusCode::TOO_MANY_REQUESTS).count(), 2, "{statuses:?}");
    t.stop().await;
}
