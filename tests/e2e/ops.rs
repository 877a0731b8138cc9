use reqwest::StatusCode;

use crate::harness::*;

#[tokio::test]
async fn health_readiness_metrics_and_request_ids() {
    let t = TestServer::start().await;
    let res = reqwest::get(t.url("/healthz")).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let id = res.headers().get("x-request-id").expect("request id").to_str().unwrap().to_owned();
    assert_eq!(id.len(), 36, "a UUID");
    assert_eq!(reqwest::get(t.url("/readyz")).await.unwrap().status(), StatusCode::OK);
    // A caller's own request id is kept (for tracing across proxies).
    let res = reqwest::Client::new().get(t.url("/healthz")).header("x-request-id", "abc-123").send().await.unwrap();
    assert_eq!(res.headers()["x-request-id"], "abc-123");

    reqwest::get(t.url("/no-such-page")).await.unwrap();
    let metrics = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("portal_http_requests_total"), "{metrics}");
    assert!(metrics.contains("route=\"/healthz\""));
    assert!(metrics.contains("route=\"unmatched\""), "unknown paths do not explode label cardinality");
    assert!(metrics.contains("portal_http_request_duration_seconds_bucket"));
    t.stop().await;
}

#[tokio::test]
async fn errors_are_html_for_pages_and_json_for_the_api() {
    let t = TestServer::start().await;
    let res = reqwest::get(t.url("/definitely/not/here")).await.unwrap();
    assert_eq!(res.status(), StatusCode::NOT_FOUND);
    assert!(is_html(&res));
    let html = res.text().await.unwrap();
    assert!(html.contains("Page not found") && html.contains("<nav"), "a full page with navigation");

    let res = reqwest::get(t.url("/api/v1/nothing")).await.unwrap();
    let (status, code, _) = json_error(res).await;
    assert_eq!((status, code.as_str()), (StatusCode::NOT_FOUND, "not_found"));

    let u = t.create_user("m@example.org", portal_protocol::Role::Researcher).await;
    let res = t.api(&t.token_for(&u).await).delete(t.url("/api/v1/me")).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::METHOD_NOT_ALLOWED);
}

#[tokio::test]
async fn pages_carry_security_headers_and_assets_are_served() {
    let t = TestServer::start().await;
    let res = reqwest::get(t.url("/")).await.unwrap();
    let h = res.headers();
    assert!(h["content-security-policy"].to_str().unwrap().contains("default-src 'self'"));
    assert_eq!(h["x-content-type-options"], "nosniff");
    assert_eq!(h["x-frame-options"], "DENY");
    let cookie = h.get_all("set-cookie").iter().map(|v| v.to_str().unwrap().to_owned()).collect::<Vec<_>>().join("\n");
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");

    let res = reqwest::get(t.url("/static/css/portal.css")).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(res.headers()["content-type"], "text/css; charset=utf-8");
    let etag = res.headers()["etag"].to_str().unwrap().to_owned();
    let res = reqwest::Client::new().get(t.url("/static/css/portal.css")).header("if-none-match", &etag).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::NOT_MODIFIED);
    let res = reqwest::get(t.url("/static/js/portal.js")).await.unwrap();
    assert!(res.headers()["content-type"].to_str().unwrap().starts_with("text/javascript"));
    assert_eq!(reqwest::get(t.url("/static/../Cargo.toml")).await.unwrap().status(), StatusCode::NOT_FOUND);
    assert_eq!(reqwest::get(t.url("/static/nope.css")).await.unwrap().status(), StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn secure_cookies_when_served_over_https() {
    let t = TestServer::start_with(|c| c.public_url = "https://portal.example.org".into()).await;
    t.create_user("sec@example.org", portal_protocol::Role::Researcher).await;
    let res = t.browser().login("sec@example.org", PASSWORD).await;
    let session = res
        .headers()
        .get_all("set-cookie")
        .iter()
        .map(|v| v.to_str().unwrap().to_owned())
        .find(|v| v.starts_with("portal_session="))
        .expect("session cookie");
    assert!(session.contains("Secure") && session.contains("HttpOnly") && session.contains("SameSite=Lax"), "{session}");
    assert_eq!(res.headers()["strict-transport-security"], "max-age=31536000; includeSubDomains");
    // Every cookie carries Secure: the flash of a redirect, the CSRF cookie, removals.
    let b = t.browser();
    let csrf = b.csrf("/signup").await;
    let res = b.post_form("/logout", &[("_csrf", &csrf)]).await;
    let login = t.browser().login("sec@example.org", PASSWORD).await;
    let mut cookies: Vec<String> = Vec::new();
    for r in [&res, &login] {
        cookies.extend(r.headers().get_all("set-cookie").iter().map(|v| v.to_str().unwrap().to_owned()));
    }
    assert!(cookies.iter().any(|c| c.starts_with("portal_flash=")), "{cookies:?}");
    for c in &cookies {
        assert!(c.split(';').any(|p| p.trim() == "Secure"), "{c}");
    }
    // Plain http deployments send no HSTS.
    let plain = TestServer::start().await;
    assert!(plain.browser().get("/").await.headers().get("strict-transport-security").is_none());
}

#[tokio::test]
async fn navigation_follows_the_role() {
    let t = TestServer::start().await;
    let (_, anon) = t.browser().get_text("/").await;
    assert!(anon.contains("href=\"/leaderboard\"") && !anon.contains("href=\"/admin\"") && !anon.contains("href=\"/submit\""));
    let admin = t.create_user("nav@example.org", portal_protocol::Role::Admin).await;
    let (_, html) = t.session_for(&admin).await.get_text("/robots").await;
    assert!(html.contains("href=\"/admin\"") && html.contains("href=\"/submit\""));
    assert!(html.contains("<a href=\"/robots\" aria-current=\"page\">"));
}

/// Every documentation page renders, every link between them (and from the pages that cite
/// them) reaches a page and an anchor that exist, and nothing else is served under `/docs`.
#[tokio::test]
async fn the_documentation_is_served_and_its_links_resolve() {
    let t = TestServer::start().await;
    let b = t.browser();
    let (status, index) = b.get_text("/docs").await;
    assert_eq!(status, reqwest::StatusCode::OK);
    let href = |html: &str| -> Vec<String> {
        html.split("href=\"/docs").skip(1).filter_map(|rest| rest.split('"').next()).map(|s| format!("/docs{s}")).collect()
    };
    let pages: std::collections::BTreeSet<String> = href(&index).into_iter().filter(|h| h != "/docs").collect();
    for p in ["/docs/datasets", "/docs/leaderboard", "/docs/policy-format", "/docs/scheduling", "/docs/architecture"] {
        assert!(pages.contains(p), "{p} listed in {pages:?}");
    }
    let mut bodies = std::collections::BTreeMap::new();
    for p in &pages {
        let (status, html) = b.get_text(p).await;
        assert_eq!(status, reqwest::StatusCode::OK, "{p}");
        assert!(html.contains("id=\"doc\""), "{p}");
        assert!(!html.contains("<script>alert"), "{p}");
        bodies.insert(p.clone(), html);
    }
    let (_, board) = b.get_text("/leaderboard/pouring").await;
    let mut links: Vec<(String, String)> = href(&board).into_iter().map(|l| ("/leaderboard/pouring".to_owned(), l)).collect();
    for (from, html) in &bodies {
        links.extend(href(html).into_iter().map(|l| (from.clone(), l)));
    }
    assert!(links.len() > 20, "{links:?}");
    for (from, link) in links {
        let (page, anchor) = link.split_once('#').map(|(p, a)| (p.to_owned(), Some(a.to_owned()))).unwrap_or((link.clone(), None));
        if page == "/docs" {
            continue;
        }
        let body = bodies.get(&page).unwrap_or_else(|| panic!("{from} links to {link}, which is not a page"));
        if let Some(a) = anchor {
            assert!(body.contains(&format!("id=\"{a}\"")), "{from} links to {link}, whose anchor does not exist");
        }
    }
    for bad in ["/docs/nope", "/docs/..%2FREADME", "/docs/Datasets", "/docs/datasets.md"] {
        assert_eq!(b.get(bad).await.status(), reqwest::StatusCode::NOT_FOUND, "{bad}");
    }
    t.stop().await;
}

#[tokio::test]
async fn the_starter_kit_is_served_as_an_installable_archive_named_on_the_get_started_page() {
    use std::io::Read;
    let t = TestServer::start().await;
    let b = t.browser();
    let file = portal::starter_kit::file_name();
    let (status, page) = b.get_text("/docs/get-started").await;
    assert_eq!(status, reqwest::StatusCode::OK);
    assert!(page.contains(&format!("/downloads/{file}")), "the page names the current archive");
    let res = b.get(&format!("/downloads/{file}")).await;
    assert_eq!(res.status(), reqwest::StatusCode::OK);
    assert_eq!(res.headers()["content-type"], "application/gzip");
    let bytes = res.bytes().await.unwrap();
    let mut tar = Vec::new();
    flate2::read::GzDecoder::new(&bytes[..]).read_to_end(&mut tar).unwrap();
    let mut archive = tar::Archive::new(&tar[..]);
    let names: Vec<String> = archive.entries().unwrap().map(|e| e.unwrap().path().unwrap().display().to_string()).collect();
    let root = format!("portal_client-{}", portal::starter_kit::version());
    assert!(portal::starter_kit::version().starts_with("0.1.0+k"), "{root}");
    for want in ["pyproject.toml", "README.md", "src/portal_client/cli.py", "src/portal_client/bc.py"] {
        assert!(names.contains(&format!("{root}/{want}")), "{want} in {names:?}");
    }
    assert!(
        names.iter().all(|n| n.starts_with(&format!("{root}/")) && !n.contains("__pycache__") && !n.contains(".egg-info")),
        "{names:?}"
    );
    // The archive's pyproject carries the version with the digest of the kit's files.
    let mut pyproject = String::new();
    tar::Archive::new(&tar[..])
        .entries()
        .unwrap()
        .map(|e| e.unwrap())
        .find(|e| e.path().unwrap().ends_with("pyproject.toml"))
        .unwrap()
        .read_to_string(&mut pyproject)
        .unwrap();
    assert!(pyproject.contains(&format!("\nversion = \"{}\"\n", portal::starter_kit::version())), "{pyproject}");
    // Caches revalidate: the same address serves a new kit after an upgrade.
    let res = b.get(&format!("/downloads/{file}")).await;
    assert_eq!(res.headers()["cache-control"], "no-cache");
    let etag = res.headers()["etag"].to_str().unwrap().to_owned();
    let again = reqwest::Client::new().get(t.url(&format!("/downloads/{file}"))).header("if-none-match", &etag).send().await.unwrap();
    assert_eq!(again.status(), reqwest::StatusCode::NOT_MODIFIED);
    assert_eq!(again.headers()["etag"].to_str().unwrap(), etag);
    assert!(again.bytes().await.unwrap().is_empty());
    let other = reqwest::Client::new().get(t.url(&format!("/downloads/{file}"))).header("if-none-match", "\"0000\"").send().await.unwrap();
    assert_eq!(other.status(), reqwest::StatusCode::OK);
    // The old, versioned address is gone: pip would keep what it built from it for good.
    for other in
        ["/downloads/portal_client-0.1.0.tar.gz", "/downloads/portal_client-0.0.0.tar.gz", "/downloads/..%2FCargo.toml", "/downloads/x"]
    {
        assert_eq!(b.get(other).await.status(), reqwest::StatusCode::NOT_FOUND, "{other}");
    }
    // Served by a portal with its own address, the commands name it.
    let named = TestServer::start_with(|c| c.public_url = "https://robots.example.org".into()).await;
    let (_, page) = named.browser().get_text("/docs/get-started").await;
    assert!(page.contains(&format!("pip install https://robots.example.org/downloads/{file}")), "the portal's own address");
    assert!(!page.contains("127.0.0.1:8080"));
    named.stop().await;
    // The home page points a newcomer at the walk-through.
    let (_, home) = b.get_text("/").await;
    assert!(home.contains("href=\"/docs/get-started\""), "home links the get-started page");
    t.stop().await;
}

#[tokio::test]
async fn metrics_can_be_kept_for_the_scraper_alone() {
    let t = TestServer::start_with(|c| c.metrics_token = Some("scrape-secret-42".into())).await;
    let client = reqwest::Client::new();
    let get = |auth: Option<&'static str>| {
        let mut req = client.get(t.url("/metrics"));
        if let Some(a) = auth {
            req = req.header("authorization", a);
        }
        req.send()
    };
    for auth in [None, Some("Bearer wrong"), Some("Bearer scrape-secret-4"), Some("Basic c2NyYXBl")] {
        let res = get(auth).await.unwrap();
        assert_eq!(res.status(), reqwest::StatusCode::UNAUTHORIZED, "{auth:?}");
        assert!(!res.text().await.unwrap().contains("portal_http_requests_total"));
    }
    // An admin's own API token is no scraper token either.
    let admin = t.create_user("ops@example.org", portal_protocol::Role::Admin).await;
    let token = t.token_for(&admin).await;
    assert_eq!(client.get(t.url("/metrics")).bearer_auth(&token).send().await.unwrap().status(), reqwest::StatusCode::UNAUTHORIZED);
    let res = get(Some("Bearer scrape-secret-42")).await.unwrap();
    assert_eq!(res.status(), reqwest::StatusCode::OK);
    assert!(res.text().await.unwrap().contains("portal_http_requests_total"));
    t.stop().await;
}
