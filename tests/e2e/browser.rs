//! Real headless Chromium through chromedriver. Skipped (with a message) when Chromium is not
//! installed, unless `PORTAL_TEST_BROWSER=required`, as in CI, where a missing browser fails.

use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use reqwest::StatusCode;

use crate::harness::*;

fn find(env: &str, candidates: &[&str]) -> Option<PathBuf> {
    if let Ok(p) = std::env::var(env) {
        return Some(PathBuf::from(p));
    }
    candidates.iter().map(PathBuf::from).find(|p| p.exists())
}

/// chromedriver on a free loopback port, with a Chromium session; killed on drop.
pub struct Chrome {
    pub client: Client,
    driver: Child,
    _profile: tempfile::TempDir,
    /// A browser competes for the CPU as a server's cells do: a real-time test runs without
    /// other tests' browsers beside it.
    _competes: Option<crate::harness::realtime::Cells>,
}

impl Drop for Chrome {
    /// Kills chromedriver's whole process group: killing chromedriver alone leaves its
    /// Chromium running (a test that ends without closing its session, or panics, left one
    /// spending CPU under every later test).
    fn drop(&mut self) {
        let group = format!("-{}", self.driver.id());
        let _ = Command::new("kill").args(["-9", "--", &group]).stdout(Stdio::null()).stderr(Stdio::null()).status();
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

impl Chrome {
    /// `None` when no browser is installed and the browser tests are not required.
    pub async fn launch() -> Option<Chrome> {
        let required = std::env::var("PORTAL_TEST_BROWSER").is_ok_and(|v| v == "required");
        let driver = find("PORTAL_TEST_CHROMEDRIVER", &["/usr/bin/chromedriver", "/usr/lib/chromium/chromedriver"]);
        let chromium = find("PORTAL_TEST_CHROMIUM", &["/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome"]);
        let (Some(driver), Some(chromium)) = (driver, chromium) else {
            assert!(!required, "PORTAL_TEST_BROWSER=required but chromium/chromedriver are not installed");
            eprintln!("skipping browser test: chromium and chromedriver not found (apt-get install chromium chromium-driver)");
            return None;
        };
        let competes = crate::harness::realtime::cells().await;
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        // A process group of its own, with the browsers it starts, for `Drop` to end.
        let driver = Command::new(driver)
            .process_group(0)
            .arg(format!("--port={port}"))
            .arg("--allowed-ips=127.0.0.1")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let profile = tempfile::tempdir().unwrap();
        let caps = serde_json::json!({
            "goog:chromeOptions": {
                "binary": chromium,
                "args": [
                    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                    "--disable-quic", "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync", "--window-size=1280,900",
                    format!("--user-data-dir={}", profile.path().display()),
                ]
            }
        });
        let caps = caps.as_object().unwrap().clone().into_iter().collect();
        let url = format!("http://127.0.0.1:{port}");
        let deadline = Instant::now() + Duration::from_secs(30);
        Some(Chrome { client: loop_connect(&url, caps, deadline).await, driver, _profile: profile, _competes: competes })
    }
}

async fn loop_connect(url: &str, caps: fantoccini::wd::Capabilities, deadline: Instant) -> Client {
    loop {
        let mut builder = ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new());
        builder.capabilities(caps.clone());
        match builder.connect(url).await {
            Ok(c) => return c,
            Err(e) if Instant::now() < deadline => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("cannot start a Chromium session: {e}"),
        }
    }
}

async fn fill(c: &Client, css: &str, text: &str) {
    let el = c.wait().for_element(Locator::Css(css)).await.unwrap_or_else(|e| panic!("{css}: {e}"));
    el.clear().await.unwrap();
    el.send_keys(text).await.unwrap();
}

async fn click(c: &Client, css: &str) {
    c.find(Locator::Css(css)).await.unwrap_or_else(|e| panic!("{css}: {e}")).click().await.unwrap();
}

async fn wait_for_path(c: &Client, path: &str) {
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let url = c.current_url().await.unwrap();
        if url.path() == path {
            return;
        }
        assert!(Instant::now() < deadline, "expected to reach {path}, still at {url}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Saves a screenshot when `PORTAL_TEST_SCREENSHOTS` names a directory (for looking at pages).
async fn screenshot(c: &Client, name: &str) {
    if let Ok(dir) = std::env::var("PORTAL_TEST_SCREENSHOTS") {
        let png = c.screenshot().await.unwrap();
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(PathBuf::from(dir).join(format!("{name}.png")), png).unwrap();
    }
}

#[tokio::test]
async fn sign_up_log_in_create_a_token_and_see_it_listed() {
    let Some(chrome) = Chrome::launch().await else { return };
    let t = TestServer::start().await;
    let c = &chrome.client;

    c.goto(&t.url("/")).await.unwrap();
    screenshot(c, "home").await;
    click(c, "a[href='/signup']").await;
    wait_for_path(c, "/signup").await;
    fill(c, "#email", "grace@example.org").await;
    fill(c, "#display_name", "Grace Hopper").await;
    fill(c, "#password", PASSWORD).await;
    click(c, "form.stack button[type=submit]").await;
    wait_for_path(c, "/account").await;
    let flash = c.find(Locator::Css(".flash-success")).await.unwrap().text().await.unwrap();
    assert!(flash.contains("Welcome, Grace Hopper"), "{flash}");

    click(c, "header form[action='/logout'] button").await;
    wait_for_path(c, "/").await;
    c.goto(&t.url("/account")).await.unwrap();
    wait_for_path(c, "/login").await;
    fill(c, "#email", "grace@example.org").await;
    fill(c, "#password", PASSWORD).await;
    click(c, "form.stack button[type=submit]").await;
    wait_for_path(c, "/account").await;

    fill(c, "#token-name", "notebook").await;
    click(c, "form[action='/account/tokens'] button[type=submit]").await;
    let secret_el = c.wait().for_element(Locator::Id("new-token-secret")).await.unwrap();
    let secret = secret_el.prop("value").await.unwrap().unwrap();
    assert!(secret.starts_with("pat_"), "{secret}");
    let row = c.find(Locator::Css("#token-table tbody tr")).await.unwrap().text().await.unwrap();
    assert!(row.contains("notebook") && row.contains("active"), "{row}");
    screenshot(c, "account").await;

    // The token the browser showed works for scripts.
    let res = t.api(&secret).get(t.url("/api/v1/me")).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    // Reloading never shows the secret again.
    c.goto(&t.url("/account")).await.unwrap();
    assert!(!c.source().await.unwrap().contains(&secret));
    chrome.client.clone().close().await.unwrap();
}

#[tokio::test]
async fn a_researcher_submits_through_the_form_and_watches_it_run() {
    let Some(chrome) = Chrome::launch().await else { return };
    let t = TestServer::start_with(|c| {
        c.sim_cells = 2;
        c.worker_heartbeat_ms = 1000;
    })
    .await;
    let c = &chrome.client;
    let dir = tempfile::tempdir().unwrap();
    let package = dir.path().join("example-scooping.tar");
    let bytes = reqwest::get(t.url("/api/v1/tasks/scooping/example-policy")).await.unwrap().bytes().await.unwrap();
    std::fs::write(&package, &bytes).unwrap();

    c.goto(&t.url("/signup")).await.unwrap();
    fill(c, "#email", "ada@example.org").await;
    fill(c, "#display_name", "Ada").await;
    fill(c, "#password", PASSWORD).await;
    click(c, "form.stack button[type=submit]").await;
    wait_for_path(c, "/account").await;

    c.goto(&t.url("/submit")).await.unwrap();
    c.find(Locator::Css("#package")).await.unwrap().send_keys(&package.display().to_string()).await.unwrap();
    fill(c, "#name", "<b>hold</b> & see").await;
    fill(c, "#method", "BC").await;
    click(c, "#submit-button").await;
    // The progress bar shows the upload reaching 100%.
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let v = c.execute("const p = document.getElementById('upload-progress'); return [!p.hidden, p.value];", vec![]).await.unwrap();
        let (shown, value) = (v[0].as_bool().unwrap(), v[1].as_f64().unwrap());
        if shown && value == 100.0 {
            break;
        }
        assert!(Instant::now() < deadline, "progress bar: shown {shown}, value {value}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    screenshot(c, "submit-uploaded").await;
    let deadline = Instant::now() + Duration::from_secs(20);
    while !c.current_url().await.unwrap().path().starts_with("/submissions/") {
        assert!(Instant::now() < deadline, "the page did not open the submission");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // The name is shown as text, not markup; the state moves on to running.
    let h1 = c.find(Locator::Css("h1")).await.unwrap().text().await.unwrap();
    assert_eq!(h1, "<b>hold</b> & see");
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let state = c.find(Locator::Id("submission-state")).await.unwrap().text().await.unwrap();
        if state == "running" || state == "finished" {
            break;
        }
        assert!(Instant::now() < deadline, "state stayed {state}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    screenshot(c, "submission-running").await;

    // Without a reload, the live page fills in the first trial's result and video; the video
    // plays in the page's <video> element and seeks.
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        if c.find(Locator::Css("#trials button.play")).await.is_ok() {
            break;
        }
        assert!(Instant::now() < deadline, "no trial video appeared on the live page");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let reward = c.find(Locator::Css("#trials tbody tr .trial-reward")).await.unwrap().text().await.unwrap();
    assert!(reward.ends_with(" g"), "the first trial's reward is shown: {reward}");
    // A fast policy's inference keeps its significant digits ("0.045 ms", never "0.0 ms"),
    // and facts the submitter left empty are not shown.
    let inference = c.find(Locator::Css("#trials tbody tr .trial-inference")).await.unwrap().text().await.unwrap();
    assert!(inference.ends_with(" ms") && inference != "0.0 ms", "{inference}");
    let facts = c.find(Locator::Id("submission")).await.unwrap().text().await.unwrap();
    assert!(facts.contains("Method") && !facts.contains("Representation"), "{facts}");
    let counted = c.find(Locator::Css("#results .res-trials")).await.unwrap().text().await.unwrap();
    assert_ne!(counted, "0", "aggregates update live");
    click(c, "#trials button.play").await;
    let deadline = Instant::now() + Duration::from_secs(20);
    let (ready, duration) = loop {
        let v = c
            .execute(
                "const v = document.getElementById('player-video'); return [v.readyState, v.duration || 0, v.error ? v.error.code : 0];",
                vec![],
            )
            .await
            .unwrap();
        let (ready, duration, error) = (v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap());
        assert_eq!(error, 0.0, "the video element reports a media error");
        if ready >= 2.0 && duration > 0.0 {
            break (ready, duration);
        }
        assert!(Instant::now() < deadline, "video readyState {ready}, duration {duration}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert!(ready >= 2.0 && (14.0..16.0).contains(&duration), "a scooping trial lasts its 15 s horizon: {duration}");
    let seeked = c
        .execute_async(
            "const [done] = arguments; const v = document.getElementById('player-video'); v.pause(); \
             v.addEventListener('seeked', () => done([v.currentTime, v.readyState]), { once: true }); v.currentTime = 6.0;",
            vec![],
        )
        .await
        .unwrap();
    let (at, ready) = (seeked[0].as_f64().unwrap(), seeked[1].as_f64().unwrap());
    assert!((at - 6.0).abs() < 0.6 && ready >= 1.0, "seeked to {at} (readyState {ready})");
    screenshot(c, "submission-video").await;

    // The same package again: the form links the running entry and offers to enter it anyway.
    let entry = c.current_url().await.unwrap();
    c.goto(&t.url("/submit")).await.unwrap();
    assert!(!c.find(Locator::Id("duplicate-choice")).await.unwrap().is_displayed().await.unwrap(), "no choice before it is needed");
    c.find(Locator::Css("#package")).await.unwrap().send_keys(&package.display().to_string()).await.unwrap();
    fill(c, "#name", "again").await;
    click(c, "#submit-button").await;
    let deadline = Instant::now() + Duration::from_secs(15);
    while !c.find(Locator::Id("duplicate-choice")).await.unwrap().is_displayed().await.unwrap() {
        assert!(Instant::now() < deadline, "the duplicate was not reported");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let link = c.find(Locator::Css("#upload-message a")).await.unwrap().attr("href").await.unwrap();
    assert_eq!(link.as_deref(), Some(entry.path()), "the message links the first entry");
    assert!(c.find(Locator::Id("submit-button")).await.unwrap().is_enabled().await.unwrap(), "the form can be sent again");
    assert_eq!(c.current_url().await.unwrap().path(), "/submit", "nothing was entered");
    c.goto(entry.as_str()).await.unwrap();

    // Cancelled elsewhere (a script with the owner's token): the open page follows, and its
    // Cancel button goes without a reload.
    assert!(c.find(Locator::Css("form[action$='/cancel']")).await.is_ok(), "a running submission can be cancelled");
    let id = c.current_url().await.unwrap().path().trim_start_matches("/submissions/").to_owned();
    let ada = t.store().credentials_by_email("ada@example.org").await.unwrap().unwrap().user;
    let res = t.api(&t.token_for(&ada).await).post(t.url(&format!("/api/v1/submissions/{id}/cancel"))).send().await.unwrap();
    assert!(res.status().is_success(), "{}", res.status());
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let state = c.find(Locator::Id("submission-state")).await.unwrap().text().await.unwrap();
        if state == "cancelled" && c.find(Locator::Css("form[action$='/cancel']")).await.is_err() {
            break;
        }
        assert!(Instant::now() < deadline, "the live page still says {state} or still offers Cancel");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    chrome.client.clone().close().await.unwrap();
    t.stop().await;
}

/// Widths at which no page may need sideways scrolling (a table scrolls inside its wrapper).
async fn fits_width(c: &Client, what: &str) {
    let v = c.execute("return [document.documentElement.scrollWidth, window.innerWidth];", vec![]).await.unwrap();
    let (content, viewport) = (v[0].as_f64().unwrap(), v[1].as_f64().unwrap());
    let wide = c
        .execute(
            "return [...document.querySelectorAll('body *')].filter(e => e.getBoundingClientRect().right > window.innerWidth + 1 && !e.closest('.table-wrap')).slice(0, 5).map(e => e.tagName + '.' + e.className + '#' + e.id + ' ' + Math.round(e.getBoundingClientRect().right));",
            vec![],
        )
        .await
        .unwrap();
    assert!(content <= viewport + 1.0, "{what}: the page is {content} px wide in a {viewport} px window: {wide}");
}

#[tokio::test]
async fn an_admin_opens_a_real_board_and_the_leaderboard_gets_a_tab_for_it() {
    let Some(chrome) = Chrome::launch().await else { return };
    let t = TestServer::start().await;
    let c = &chrome.client;
    t.register_robot_as("real-1", &["pouring"], "panda", false).await;

    c.goto(&t.url("/signup")).await.unwrap();
    fill(c, "#email", "boss@example.org").await;
    fill(c, "#display_name", "Boss").await;
    fill(c, "#password", PASSWORD).await;
    click(c, "form.stack button[type=submit]").await;
    wait_for_path(c, "/account").await;
    let me = t.store().credentials_by_email("boss@example.org").await.unwrap().unwrap().user;
    let cli = portal_store::AuditActor::CLI;
    t.store().set_user_role(cli, me.id, portal_protocol::Role::Admin).await.unwrap();

    for (width, height, name) in [(1280, 900, "desktop"), (390, 844, "phone")] {
        c.set_window_size(width, height).await.unwrap();
        c.goto(&t.url("/admin/boards")).await.unwrap();
        fits_width(c, &format!("/admin/boards ({name})")).await;
        screenshot(c, &format!("admin-boards-{name}")).await;
    }
    c.set_window_size(1280, 900).await.unwrap();
    let rows = c.find(Locator::Css("#boards tbody")).await.unwrap().text().await.unwrap();
    assert!(rows.contains("panda-sim") && !rows.contains("panda-real"), "{rows}");
    c.find(Locator::Css("#board-task option[value='pouring']")).await.unwrap().click().await.unwrap();
    c.find(Locator::Css("#board-class option[value='panda-real']")).await.unwrap().click().await.unwrap();
    click(c, "form[action='/admin/boards'] input[name='baselines']").await;
    click(c, "form[action='/admin/boards'] button[type=submit]").await;
    wait_for_path(c, "/admin/boards").await;
    let flash = c.wait().for_element(Locator::Css(".flash-success")).await.unwrap().text().await.unwrap();
    assert!(flash.contains("panda-real board of pouring is open") && flash.contains("2 baselines"), "{flash}");
    let rows = c.find(Locator::Css("#boards tbody")).await.unwrap().text().await.unwrap();
    assert!(rows.contains("panda-real"), "{rows}");

    // The task's leaderboard offers the new board as a tab; the tab says which cells it ranks.
    c.goto(&t.url("/leaderboard/pouring")).await.unwrap();
    click(c, "nav.cell-classes a[data-cell-class='panda-real']").await;
    let deadline = Instant::now() + Duration::from_secs(15);
    while c.current_url().await.unwrap().query() != Some("cell_class=panda-real") {
        assert!(Instant::now() < deadline, "the tab did not open the real board");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let h1 = c.find(Locator::Css("h1")).await.unwrap().text().await.unwrap();
    assert!(h1.contains("on real panda cells"), "{h1}");
    let current = c.find(Locator::Css("nav.cell-classes a[aria-current='page']")).await.unwrap().text().await.unwrap();
    assert_eq!(current, "panda-real");
    for (width, height, name) in [(1280, 900, "desktop"), (390, 844, "phone")] {
        c.set_window_size(width, height).await.unwrap();
        fits_width(c, &format!("real leaderboard ({name})")).await;
        screenshot(c, &format!("leaderboard-real-{name}")).await;
    }

    // The submit form offers the open cell classes, the simulated one first.
    c.goto(&t.url("/submit")).await.unwrap();
    let options = c.execute("return [...document.querySelectorAll('#cell_class option')].map(o => o.value);", vec![]).await.unwrap();
    assert_eq!(options, serde_json::json!(["panda-sim", "panda-real"]));
    fits_width(c, "/submit (phone)").await;
    chrome.client.clone().close().await.unwrap();
    t.stop().await;
}

/// Holds `key` down for `ms`, as an operator would.
async fn hold_key(c: &Client, key: char, ms: u64) {
    use fantoccini::actions::{InputSource, KeyAction, KeyActions};
    let keys = KeyActions::new("keyboard".into())
        .then(KeyAction::Down { value: key })
        .then(KeyAction::Pause { duration: Duration::from_millis(ms) })
        .then(KeyAction::Up { value: key });
    c.perform_actions(keys).await.unwrap();
}

async fn console_data(c: &Client, name: &str) -> String {
    let v = c.execute(&format!("return document.getElementById('console').dataset['{name}'] || '';"), vec![]).await.unwrap();
    v.as_str().unwrap_or_default().to_owned()
}

async fn wait_console(c: &Client, what: &str, script: &str) -> serde_json::Value {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let v = c.execute(script, vec![]).await.unwrap();
        if !v.is_null() && v != serde_json::Value::Bool(false) {
            return v;
        }
        assert!(Instant::now() < deadline, "waited in vain for {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn ee(v: &str) -> Vec<f64> {
    v.split(',').map(|x| x.parse().unwrap()).collect()
}

/// Signs up in the browser (which stays signed in) and is made an operator.
async fn sign_up_operator(c: &Client, t: &TestServer, email: &str, name: &str) {
    sign_up_as(c, t, email, name, portal_protocol::Role::Operator).await;
}

/// Signs up in the browser, then is given `role` (as an admin would); the account.
async fn sign_up_as(c: &Client, t: &TestServer, email: &str, name: &str, role: portal_protocol::Role) -> portal_store::User {
    c.goto(&t.url("/signup")).await.unwrap();
    fill(c, "#email", email).await;
    fill(c, "#display_name", name).await;
    fill(c, "#password", PASSWORD).await;
    click(c, "form.stack button[type=submit]").await;
    wait_for_path(c, "/account").await;
    let me = t.store().credentials_by_email(email).await.unwrap().unwrap().user;
    t.store().set_user_role(portal_store::AuditActor::CLI, me.id, role).await.unwrap()
}

async fn text_of(c: &Client, css: &str) -> String {
    c.find(Locator::Css(css)).await.unwrap_or_else(|e| panic!("{css}: {e}")).text().await.unwrap()
}

#[tokio::test]
async fn the_console_never_reloads_says_who_ended_its_control_and_its_stop_stops_the_arm_for_watchers_too() {
    use crate::teleop::{Seen, connect, drive, read_for, welcome};
    use portal_protocol::teleop::{HoldReason, ToConsole};
    let Some(chrome) = Chrome::launch().await else { return };
    let (t, robot_id) = crate::teleop::teleop_server().await;
    let c = &chrome.client;
    let olga = sign_up_as(c, &t, "olga@example.org", "Olga", portal_protocol::Role::Operator).await;
    let admin = t.create_user("admin@example.org", portal_protocol::Role::Admin).await;
    let admin_token = t.token_for(&admin).await;
    let console = format!("/robots/{robot_id}/teleop");
    c.goto(&t.url(&console)).await.unwrap();
    wait_console(c, "camera frames", "return Number(document.getElementById('console').dataset.frames || 0) > 2;").await;
    assert_eq!(text_of(c, "#role").await, "you are driving");

    // Enter in the Reward field does not reload the page (the security policy forbids inline
    // handlers; a reload would end the take).
    c.execute("window.__still_here = true;", vec![]).await.unwrap();
    let reward = c.find(Locator::Css("#take-reward")).await.unwrap();
    reward.send_keys(&format!("12{}", char::from(fantoccini::key::Key::Enter))).await.unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert_eq!(
        c.execute("return window.__still_here === true;", vec![]).await.unwrap(),
        serde_json::json!(true),
        "Enter reloaded the console"
    );
    assert_eq!(text_of(c, "#role").await, "you are driving");

    // Save with no take running says so.
    click(c, "#take-save").await;
    assert!(text_of(c, "#take-status").await.contains("No take is running: nothing to save"));

    // G closes the gripper with no motion key held.
    c.execute("document.activeElement.blur();", vec![]).await.unwrap();
    hold_key(c, 'g', 60).await;
    wait_console(c, "the gripper to close on G", "return document.getElementById('gripper').textContent === 'closed';").await;

    // A take whose arm stays still counts down to QA's idle limit: at its start, or (when
    // the arm settled by a millirad as the take began, which QA counts as a move) at its end.
    click(c, "#take-start").await;
    wait_console(c, "the take to start", "return document.getElementById('console').dataset.recording !== '';").await;
    let take = console_data(c, "recording").await;
    let idle = wait_console(c, "the idle countdown", "const r = document.getElementById('console'); return r.dataset.idle ? [r.dataset.idle, document.getElementById('take-idle').textContent] : null;").await;
    let text = idle[1].as_str().unwrap();
    match idle[0].as_str() {
        Some("start") => assert!(text.starts_with("Move within ") && text.contains("QA fails"), "{idle}"),
        Some("end") => assert!(text.starts_with("Idle ") && text.contains("within") && text.contains("QA fails"), "{idle}"),
        _ => panic!("{idle}"),
    }

    // An admin takes over: the console says so at its top, with who, freezes and offers a way back.
    let mut wadmin = connect(&t, &admin_token, robot_id, "?take_over=1").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut wadmin).await else { panic!("the admin should drive") };
    // (The admin's console sends commands at rest meanwhile, as a browser's does: the portal
    // ends a driving console it stops hearing from.)
    let mut seen = Seen::default();
    let browser = async {
        let banner = wait_console(
            c,
            "the take-over banner",
            "const b = document.getElementById('console-banner'); return b.hidden ? null : b.innerText;",
        )
        .await;
        let banner = banner.as_str().unwrap().to_owned();
        assert!(
            banner.contains("taken over by admin@example.org") && banner.contains(&format!("take {take} was kept as interrupted")),
            "{banner}"
        );
        let top = c
            .execute("return document.getElementById('console-banner').getBoundingClientRect().top < window.innerHeight / 2;", vec![])
            .await
            .unwrap();
        assert_eq!(top, serde_json::json!(true), "the notice is not at the top");
        let frozen = c
            .execute("return ['take-start', 'take-save', 'stop'].every((id) => document.getElementById(id).disabled);", vec![])
            .await
            .unwrap();
        assert_eq!(frozen, serde_json::json!(true), "the controls stayed live");
        assert_eq!(text_of(c, "#role").await, "not driving · driven by admin@example.org");
        screenshot(c, "console-taken-over").await;

        // Watching from the banner; the admin drives forward with the deadman held and the
        // watcher's Stop holds the arm.
        click(c, "#banner-watch").await;
        wait_console(
            c,
            "the watching console",
            "return document.getElementById('role').textContent.startsWith('watching · driven by admin@example.org');",
        )
        .await;
    };
    tokio::select! {
        () = browser => {}
        _ = drive(&mut wadmin, &mut seen, 1, [0.0; 3], Duration::from_secs(120), 10) => panic!("the browser's part outlasted the admin's console"),
    }
    // The admin's session starts once the replaced one has uploaded its take and checked
    // itself: keep the console alive at rest until states stream.
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut seq = 1_000;
    while seen.states.is_empty() && seen.closed.is_none() && Instant::now() < deadline {
        seq = drive(&mut wadmin, &mut seen, seq, [0.0; 3], Duration::from_millis(300), 10).await;
    }
    assert!(seen.closed.is_none() && !seen.states.is_empty(), "the admin's console got no state: {:?} {:?}", seen.closed, seen.notices);
    tokio::join!(drive(&mut wadmin, &mut seen, 100_000, [0.1, 0.0, 0.0], Duration::from_millis(2500), 30), async {
        tokio::time::sleep(Duration::from_millis(900)).await;
        click(c, "#stop").await;
    });
    let stopped =
        seen.states.iter().position(|(_, s)| s.holding == Some(HoldReason::Stopped)).expect("the watcher's Stop did not stop the arm");
    let held = &seen.states[stopped..];
    assert!(held.len() > 20 && held.iter().all(|(_, s)| s.holding == Some(HoldReason::Stopped)), "the arm did not stay stopped");
    assert!(crate::teleop::travel(&held[0].1, &held[held.len() - 1].1) < 0.003, "the arm moved after the stop");
    wait_console(
        c,
        "the stop's notice",
        "return document.getElementById('notices').textContent.includes('olga@example.org (watching) stopped the arm');",
    )
    .await;

    // The driver leaves: the watcher is told no one drives, and offered control.
    let _ = futures::SinkExt::close(&mut wadmin).await;
    read_for(&mut wadmin, &mut seen, Duration::from_secs(2), |s| s.closed.is_some()).await;
    wait_console(c, "no one driving", "return document.getElementById('role').textContent === 'watching · no one is driving';").await;
    assert!(text_of(c, "#console-banner").await.contains("No one is driving"));

    // On a phone the camera, the Stop button and the touch pad share the screen; the next take
    // is numbered on from the first.
    c.set_window_size(390, 844).await.unwrap();
    c.goto(&t.url(&console)).await.unwrap();
    wait_console(c, "camera frames on the phone", "return Number(document.getElementById('console').dataset.frames || 0) > 2;").await;
    let fits = c
        .execute(
            "const cam = document.getElementById('camera').getBoundingClientRect(); \
             const pad = document.getElementById('touch-pad').getBoundingClientRect(); \
             return [cam.top >= 0, pad.bottom <= window.innerHeight, cam.height > 150, pad.height > 100, window.innerHeight, pad.bottom];",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(
        fits.as_array().unwrap()[..4],
        [true, true, true, true].map(serde_json::Value::Bool),
        "camera and pad do not share the screen: {fits}"
    );
    wait_console(c, "the gripper's state", "return document.getElementById('gripper').textContent === 'open';").await;
    click(c, "#touch-pad [data-gripper]").await;
    wait_console(c, "the gripper to close on its button", "return document.getElementById('gripper').textContent === 'closed';").await;
    click(c, "#take-start").await;
    let next = wait_console(c, "the next take", "return document.getElementById('console').dataset.recording || null;").await;
    assert_eq!(next.as_str().unwrap().parse::<u32>().unwrap(), take.parse::<u32>().unwrap() + 1, "take numbers restarted");
    screenshot(c, "console-phone-take").await;

    // Saved, the newest take can be deleted by its operator at once: it leaves the catalogue,
    // the audit log says so, and the offer goes away.
    click(c, "#take-save").await;
    let saved = wait_console(
        c,
        "the delete offer",
        "const r = document.getElementById('take-delete-row'); return r.hidden ? null : r.dataset.episode;",
    )
    .await;
    let saved = saved.as_str().unwrap().to_owned();
    assert!(t.store().episode(&saved).await.unwrap().is_some());
    click(c, "#take-delete").await;
    wait_console(c, "the take's delete", "return document.getElementById('take-status').textContent.includes('deleted') || null;").await;
    assert!(t.store().episode(&saved).await.unwrap().is_none(), "the deleted take is still catalogued");
    let audit = t.store().audit_log(10).await.unwrap();
    assert!(audit.iter().any(|a| a.action == "episode.discard" && a.target == format!("episode {saved}")), "{audit:?}");
    assert_eq!(c.execute("return document.getElementById('take-delete-row').hidden;", vec![]).await.unwrap(), serde_json::json!(true));

    // With as many consoles open as one user may (8, from her token), her page's socket is
    // refused before it opens, and the page says what that may have been.
    c.goto(&t.url("/")).await.unwrap();
    let token = t.token_for(&olga).await;
    let mut open = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while open.len() < 8 {
        match connect(&t, &token, robot_id, "?watch=1").await {
            Ok(ws) => open.push(ws),
            // Until the page's own console has given its place back.
            Err(e) => {
                assert!(Instant::now() < deadline, "{e}");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
    c.goto(&t.url(&console)).await.unwrap();
    wait_console(c, "the refusal", "return document.body.textContent.includes('as many consoles open as it serves') || null;").await;
    drop(open);
    t.stop().await;
}

#[tokio::test]
async fn an_operator_drives_the_console_with_the_keyboard_and_finds_the_take_with_its_qa_and_video() {
    // The take must keep its control rate to pass QA: no other test's cells or browsers share
    // the CPU (alone first, so this test's own browser does not count against it).
    let _alone = crate::harness::realtime::alone().await;
    let Some(chrome) = Chrome::launch().await else { return };
    let (t, robot_id) = crate::teleop::teleop_server().await;
    let c = &chrome.client;
    sign_up_operator(c, &t, "olga@example.org", "Olga").await;

    // From the robot list to the console; the camera streams and the console says who drives.
    c.goto(&t.url("/robots")).await.unwrap();
    click(c, &format!("tr[data-robot-id='{robot_id}'] a[href='/robots/{robot_id}/teleop']")).await;
    wait_for_path(c, &format!("/robots/{robot_id}/teleop")).await;
    wait_console(c, "camera frames", "return Number(document.getElementById('console').dataset.frames || 0) > 5;").await;
    let role = c.find(Locator::Css("#role")).await.unwrap().text().await.unwrap();
    assert_eq!(role, "you are driving");
    let bindings = c.find(Locator::Css("#bindings")).await.unwrap().text().await.unwrap();
    assert!(bindings.contains("away from") && bindings.contains("stop"), "{bindings}");
    let picture = "return document.getElementById('camera').toDataURL('image/png');";
    let before_img = c.execute(picture, vec![]).await.unwrap();
    let before = ee(&console_data(c, "ee").await);

    // The operator camera streams at the video's size, not the policy's 128 × 96.
    wait_console(c, "the camera's size", "return document.getElementById('fps').textContent.includes('320×240');").await;

    // The keys move the tool as the picture shows it: the camera faces the robot from across
    // the table (+x), so W (into the picture) moves it towards the base (−x) and A (left on
    // the screen) to −y; the picture changes with the arm.
    assert_eq!(console_data(c, "frame").await, "screen");
    hold_key(c, 'w', 1200).await;
    let moved = format!("return {} - Number((document.getElementById('console').dataset.ee || '0').split(',')[0]) > 0.05;", before[0]);
    wait_console(c, "the arm to move into the picture", &moved).await;
    let after = ee(&console_data(c, "ee").await);
    assert!(before[0] - after[0] > 0.05 && (after[1] - before[1]).abs() < 0.02, "{before:?} → {after:?}");
    let after_img = c.execute(picture, vec![]).await.unwrap();
    assert_ne!(before_img, after_img, "the camera image did not change");
    let y = |v: &[f64]| v[1];
    hold_key(c, 'a', 600).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let left = ee(&console_data(c, "ee").await);
    assert!(y(&after) - y(&left) > 0.03, "A did not move the tool left on the screen: {after:?} → {left:?}");
    // In the base's frame (the operator's choice, kept for next time) A is the base's left, +y.
    c.find(Locator::Css("#frame option[value='base']")).await.unwrap().click().await.unwrap();
    c.execute("document.activeElement.blur();", vec![]).await.unwrap();
    assert!(text_of(c, "#bindings").await.contains("as the base faces"), "the key list did not follow the frame");
    hold_key(c, 'a', 600).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let base_left = ee(&console_data(c, "ee").await);
    assert!(y(&base_left) - y(&left) > 0.03, "A in the base's frame did not move the tool to +y: {left:?} → {base_left:?}");
    c.find(Locator::Css("#frame option[value='screen']")).await.unwrap().click().await.unwrap();
    c.execute("document.activeElement.blur();", vec![]).await.unwrap();
    let rtt = c.find(Locator::Css("#rtt")).await.unwrap().text().await.unwrap();
    assert!(rtt.ends_with(" ms"), "{rtt}");
    screenshot(c, "console-desktop").await;

    // A labelled take: start, drive, judge, save; its QA comes back to the console.
    c.find(Locator::Css("#take-target option[value='blue-round-bowl']")).await.unwrap().click().await.unwrap();
    c.find(Locator::Css("#take-material option[value='rice']")).await.unwrap().click().await.unwrap();
    // By the record-time keys: Enter starts, Backspace re-records, Enter stops and saves.
    let enter = char::from(fantoccini::key::Key::Enter);
    c.execute("document.activeElement.blur();", vec![]).await.unwrap();
    hold_key(c, enter, 30).await;
    wait_console(c, "the take to start on Enter", "return document.getElementById('console').dataset.recording === '1';").await;
    hold_key(c, char::from(fantoccini::key::Key::Backspace), 30).await;
    wait_console(c, "the take to be recorded again on Backspace", "return document.getElementById('console').dataset.recording === '2';")
        .await;
    let labels = c
        .execute("return [document.getElementById('take-target').value, document.getElementById('take-material').value];", vec![])
        .await
        .unwrap();
    assert_eq!(labels, serde_json::json!(["blue-round-bowl", "rice"]), "the redo kept the labels");
    hold_key(c, 's', 900).await;
    hold_key(c, 'a', 900).await;
    c.find(Locator::Css("#take-success option[value='yes']")).await.unwrap().click().await.unwrap();
    fill(c, "#take-notes", "first <b>take</b>").await;
    c.execute("document.activeElement.blur();", vec![]).await.unwrap();
    hold_key(c, enter, 30).await;
    let qa = wait_console(
        c,
        "the take's QA",
        "const q = document.getElementById('take-qa'); return q.dataset.qa ? [q.dataset.qa, q.textContent, q.dataset.episode] : null;",
    )
    .await;
    // The take passes QA: the camera stream is encoded off the control thread, so the cell
    // keeps its control rate with Chromium beside it.
    assert_eq!(qa[0], "passed", "{qa}");
    let episode = qa[2].as_str().unwrap().to_owned();
    // A careful keyboard take is accepted for release on its metrics.
    let e = t.store().episode(&episode).await.unwrap().unwrap();
    eprintln!("quality of a keyboard take: {}", e.quality);
    assert_eq!((e.review, e.review_detail.as_str()), (portal_protocol::ReviewState::Accepted, ""), "{}", e.quality);

    // The operator's demonstrations list it with its QA, notes and a playable video.
    c.goto(&t.url("/teleop/episodes")).await.unwrap();
    let card = c.find(Locator::Css(&format!("article[data-episode-id='{episode}']"))).await.unwrap();
    assert_eq!(card.attr("data-qa").await.unwrap().as_deref(), Some(qa[0].as_str().unwrap()));
    let text = card.text().await.unwrap();
    assert!(text.contains("first <b>take</b>") && text.contains("saved") && text.contains("blue-round-bowl"), "{text}");
    let duration = wait_console(
        c,
        "the video's metadata",
        &format!("const v = document.querySelector(\"article[data-episode-id='{episode}'] video\"); return v && v.readyState >= 1 ? v.duration : null;"),
    )
    .await;
    assert!(duration.as_f64().unwrap() > 1.0, "{duration}");
    screenshot(c, "teleop-episodes-desktop").await;

    // Phone-sized: the console fits, with touch controls; so does the list.
    c.set_window_size(390, 844).await.unwrap();
    c.goto(&t.url(&format!("/robots/{robot_id}/teleop"))).await.unwrap();
    wait_console(c, "camera frames on the phone", "return Number(document.getElementById('console').dataset.frames || 0) > 2;").await;
    fits_width(c, "console (phone)").await;
    let role = c.find(Locator::Css("#role")).await.unwrap().text().await.unwrap();
    assert_eq!(role, "you are driving", "leaving the console released the lock");
    let pad = c.execute("return getComputedStyle(document.getElementById('touch-pad')).display;", vec![]).await.unwrap();
    assert_eq!(pad, "grid");
    screenshot(c, "console-phone").await;
    c.goto(&t.url("/teleop/episodes")).await.unwrap();
    fits_width(c, "/teleop/episodes (phone)").await;
    t.stop().await;
}

/// Reads an assisted take's MCAP file and its release's LeRobot data with the Python `mcap`
/// reader and pyarrow: who drove each recorded step, and each exported row's `intervention`
/// with what the fixed-rate grid over the recorded command times says it must be (the
/// operator's flag of the command nearest each grid time).
const INTERVENTIONS: &str = r#"
import json, sys
import pyarrow.parquet as pq
from mcap.reader import make_reader
mcap_path, data_path, fps = sys.argv[1], sys.argv[2], int(sys.argv[3])
flags, times = {}, []
with open(mcap_path, "rb") as f:
    for _, channel, message in make_reader(f).iter_messages(topics=["/teleop/command", "/robot/command"], log_time_order=True):
        if channel.topic == "/teleop/command":
            flags[message.log_time] = json.loads(message.data)["intervention"]
        else:
            times.append(message.log_time)
period = 1e9 / fps
rows = round((times[-1] - times[0]) / period) + 1
expected = [flags[min(times, key=lambda t: abs(t - (times[0] + k * period)))] for k in range(rows)]
exported = pq.read_table(data_path).to_pydict()["intervention"]
print(json.dumps({"recorded": [flags[t] for t in times], "expected": expected, "exported": exported}))
"#;

#[tokio::test]
async fn an_operator_corrects_a_policy_from_the_browser_and_the_release_shows_exactly_the_steps_they_drove() {
    let _alone = crate::harness::realtime::alone().await;
    let Some(chrome) = Chrome::launch().await else { return };
    let (t, robot_id) = crate::teleop::teleop_server().await;
    let c = &chrome.client;
    let me = sign_up_as(c, &t, "petra@example.org", "Petra", portal_protocol::Role::Operator).await;
    c.goto(&t.url(&format!("/robots/{robot_id}/teleop"))).await.unwrap();
    wait_console(c, "camera frames", "return Number(document.getElementById('console').dataset.frames || 0) > 5;").await;

    // The scripted expert drives the take; the console shows what it commands.
    let chosen = c
        .execute(
            "const s = document.getElementById('take-policy'); const o = [...s.options].find((o) => o.textContent === 'built-in expert'); \
             if (o) s.value = o.value; return o ? o.value : null;",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(chosen, serde_json::json!(r#"{"kind":"baseline","controller":"expert"}"#), "the console offers the cell's expert");
    c.find(Locator::Css("#take-target option[value='blue-round-bowl']")).await.unwrap().click().await.unwrap();
    c.execute("document.activeElement.blur();", vec![]).await.unwrap();
    let before = ee(&console_data(c, "ee").await);
    hold_key(c, char::from(fantoccini::key::Key::Enter), 30).await;
    wait_console(
        c,
        "the policy to drive the take",
        "const d = document.getElementById('console').dataset; return d.recording === '1' && d.assist === 'policy';",
    )
    .await;
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let driven = ee(&console_data(c, "ee").await);
    let moved = (0..3).map(|i| (driven[i] - before[i]).abs()).fold(0.0, f64::max);
    assert!(moved > 0.01, "the policy did not move the arm: {before:?} → {driven:?}");
    let shown = text_of(c, "#assist").await;
    assert!(shown.contains("builtin:expert drives") && shown.contains("hold Shift"), "{shown}");

    // Shift takes over for a second (the arm holds while it is held); releasing it hands back.
    hold_key(c, char::from(fantoccini::key::Key::Shift), 1000).await;
    let taken = wait_console(
        c,
        "the hand-back",
        "const d = document.getElementById('console').dataset; return d.assist === 'policy' ? Number(d.interventions) : null;",
    )
    .await;
    assert!((20..=40).contains(&taken.as_u64().unwrap()), "{taken} steps driven by the operator in a second");
    tokio::time::sleep(Duration::from_millis(1200)).await;

    // Saved with a success label.
    c.find(Locator::Css("#take-success option[value='yes']")).await.unwrap().click().await.unwrap();
    c.execute("document.activeElement.blur();", vec![]).await.unwrap();
    hold_key(c, char::from(fantoccini::key::Key::Enter), 30).await;
    let qa = wait_console(
        c,
        "the take's QA",
        "const q = document.getElementById('take-qa'); return q.dataset.qa ? [q.dataset.qa, q.dataset.episode] : null;",
    )
    .await;
    assert_eq!(qa[0], "passed", "{qa}");
    let e = t.store().episode(qa[1].as_str().unwrap()).await.unwrap().unwrap();
    assert_eq!((e.source, e.success, e.operator_id), (portal_protocol::EpisodeSource::Assisted, Some(true), Some(me.id)));
    let meta: serde_json::Value = serde_json::from_str(&e.metadata).unwrap();
    let interventions: usize = meta["intervention_steps"].as_str().unwrap().parse().unwrap();
    assert!(interventions as u64 >= taken.as_u64().unwrap(), "{meta}");
    screenshot(c, "console-assisted").await;

    // Into a release (accepted first if its metrics held it for review), read back by tools
    // this project did not write.
    let admin = t.create_user("curator@example.org", portal_protocol::Role::Admin).await;
    let admin = t.token_for(&admin).await;
    if e.review != portal_protocol::ReviewState::Accepted {
        let res = t
            .api(&admin)
            .post(t.url(&format!("/api/v1/episodes/{}/review", e.id)))
            .json(&serde_json::json!({"state": "accepted", "note": "an assisted take"}))
            .send()
            .await
            .unwrap();
        assert!(res.status().is_success(), "{}", res.text().await.unwrap());
    }
    let res = t
        .api(&admin)
        .post(t.url("/api/v1/datasets"))
        .json(&crate::datasets::release_request("assisted", "1.0.0", serde_json::json!({"source": "assisted"})))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED, "{}", res.text().await.unwrap());
    let m = crate::datasets::wait_published(&t, "assisted", "1.0.0", Duration::from_secs(120)).await;
    assert_eq!(m.split_episodes.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(), [e.id.as_str()]);
    let Some(python) = crate::datasets::python() else { return };
    let dir = tempfile::tempdir().unwrap();
    crate::datasets::download_all(&t, &m, dir.path()).await;
    let out = std::process::Command::new(python)
        .arg("-c")
        .arg(INTERVENTIONS)
        .arg(dir.path().join(format!("mcap/{}.mcap", e.id)))
        .arg(dir.path().join("lerobot/data/chunk-000/file-000.parquet"))
        .arg("30")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let read: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let recorded: Vec<bool> = serde_json::from_value(read["recorded"].clone()).unwrap();
    assert_eq!(recorded.iter().filter(|f| **f).count(), interventions, "the recording's steps are the metadata's");
    assert_eq!(recorded.windows(2).filter(|w| w[0] != w[1]).count(), 2, "one take-over, one hand-back");
    assert_eq!(read["exported"], read["expected"], "each exported row says who drove its step");
    // A few seconds of scooping earn no grams: the one episode's reward never varies.
    crate::datasets::doctor_finds_nothing_of_the_exports_doing_but(&dir.path().join("lerobot"), &["next.reward: zero variance"]);
    let rows = read["exported"].as_array().unwrap();
    let driven = rows.iter().filter(|v| v.as_bool() == Some(true)).count() as u64;
    crate::datasets::lerobot_loads(&dir.path().join("lerobot"), &m, rows.len() as i64, Some(driven));
    chrome.client.clone().close().await.unwrap();
    t.stop().await;
}

#[tokio::test]
async fn an_admin_builds_a_release_in_the_browser_and_a_visitor_browses_it() {
    let Some(chrome) = Chrome::launch().await else { return };
    let t = TestServer::start().await;
    let c = &chrome.client;
    let (_, robot) = t.register_robot("cell", &["pouring"]).await;
    let mut ids = Vec::new();
    for steps in [30, 45, 60] {
        ids.push(crate::datasets::upload(&t, &robot, "pouring", steps, &[]).await);
    }

    // Before any release, the pages say what there is instead.
    let (_, home) = t.browser().get_text("/").await;
    assert!(home.contains("no dataset release is published yet") && home.contains("href=\"/episodes\""), "{home}");
    c.goto(&t.url("/datasets")).await.unwrap();
    let empty = c.find(Locator::Css(".empty-state")).await.unwrap().text().await.unwrap();
    assert!(empty.contains("No dataset release") && empty.contains("episode catalogue"), "{empty}");

    sign_up_as(c, &t, "curator@example.org", "Curator", portal_protocol::Role::Admin).await;

    for (width, height, name) in [(1280, 900, "desktop"), (390, 844, "phone")] {
        c.set_window_size(width, height).await.unwrap();
        for page in ["/admin/datasets", "/episodes"] {
            c.goto(&t.url(page)).await.unwrap();
            fits_width(c, &format!("{page} ({name})")).await;
            screenshot(c, &format!("{}-{name}", page.trim_start_matches('/').replace('/', "-"))).await;
        }
    }
    c.set_window_size(1280, 900).await.unwrap();
    // The admin sees every episode in the catalogue, with filters.
    c.goto(&t.url("/episodes?task=pouring&steps_min=40")).await.unwrap();
    let cards = c.find_all(Locator::Css("#catalogue article")).await.unwrap();
    assert_eq!(cards.len(), 2, "the 45- and 60-step episodes");

    // A mistyped version comes back with the reason and the values kept.
    c.goto(&t.url("/admin/datasets")).await.unwrap();
    fill(c, "#r-name", "pour-demo").await;
    fill(c, "#r-version", "1.0").await;
    c.find(Locator::Css("#r-task option[value='pouring']")).await.unwrap().click().await.unwrap();
    click(c, "#release-form button[type=submit]").await;
    let error = c.wait().for_element(Locator::Css(".flash-error")).await.unwrap().text().await.unwrap();
    assert!(error.contains("not a semantic version"), "{error}");
    assert_eq!(c.find(Locator::Id("r-name")).await.unwrap().prop("value").await.unwrap().as_deref(), Some("pour-demo"));
    fill(c, "#r-version", "1.0.0").await;
    click(c, "#release-form button[type=submit]").await;
    wait_for_path(c, "/datasets/pour-demo/1.0.0").await;
    let flash = c.find(Locator::Css(".flash")).await.unwrap().text().await.unwrap();
    assert!(flash.contains("Building pour-demo 1.0.0 from 3 episodes"), "the size is known from the start: {flash}");
    crate::datasets::wait_published(&t, "pour-demo", "1.0.0", Duration::from_secs(60)).await;
    // The page opens the published release by itself (or was published when it loaded).
    let deadline = Instant::now() + Duration::from_secs(10);
    while c.find(Locator::Id("release-stats")).await.is_err() {
        assert!(Instant::now() < deadline, "the release page never showed the published release");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }

    // A build in progress (a row no builder works on, so the test sets its pace): the page
    // follows its progress and its failure without a reload.
    let row = portal_store::NewReleaseRow {
        name: "slow".into(),
        version: "1.0.0".into(),
        license: "CC-BY-4.0".into(),
        card: "{}".into(),
        selection: "{}".into(),
        blob_prefix: "datasets/slow/1.0.0/x/".into(),
        created_by: None,
    };
    let slow = t.store().create_release(row).await.unwrap();
    assert!(t.store().release_progress(slow.id, "copying", 0, 4).await.unwrap());
    c.goto(&t.url("/datasets/slow/1.0.0")).await.unwrap();
    c.execute("window.samePage = true;", vec![]).await.unwrap();
    assert_eq!(text_of(c, "#build-progress").await, "copying: 0 of 4");
    assert!(t.store().release_progress(slow.id, "copying", 3, 4).await.unwrap());
    let live = |script: &'static str, what: &'static str| async move {
        let deadline = Instant::now() + Duration::from_secs(10);
        while c.execute(script, vec![]).await.unwrap() != serde_json::Value::Bool(true) {
            assert!(Instant::now() < deadline, "{what}");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    };
    live(
        "return document.getElementById('build-progress').textContent === 'copying: 3 of 4' && document.getElementById('build-bar').value === 3;",
        "the page did not follow the build's progress",
    )
    .await;
    assert!(t.store().fail_release(slow.id, "the disk is full").await.unwrap());
    live(
        "return document.getElementById('build-status').textContent === 'failed' && document.getElementById('build-progress').textContent === 'the disk is full';",
        "the page did not say the build failed",
    )
    .await;
    assert_eq!(c.execute("return window.samePage === true;", vec![]).await.unwrap(), serde_json::Value::Bool(true), "no reload");

    let (_, home) = t.browser().get_text("/").await;
    assert!(home.contains("href=\"/datasets/pour-demo/1.0.0\""), "the home page points at the release: {home}");

    // A visitor (no account) reads the release page and finds its episodes in the catalogue.
    c.delete_all_cookies().await.unwrap();
    for (width, height, name) in [(1280, 900, "desktop"), (390, 844, "phone")] {
        c.set_window_size(width, height).await.unwrap();
        for page in ["/datasets", "/datasets/pour-demo/1.0.0", "/episodes?release=pour-demo@1.0.0", "/docs/datasets", "/docs/benchmarks"] {
            c.goto(&t.url(page)).await.unwrap();
            fits_width(c, &format!("{page} ({name})")).await;
            screenshot(c, &format!("{}-{name}", page.trim_start_matches('/').replace(['/', '?', '=', '@'], "-"))).await;
        }
    }
    // On a phone the release page stays short: one line per file (a digest's start, the whole
    // one in SHA256SUMS), and the statistics, one column per task, are not cut off.
    c.set_window_size(390, 844).await.unwrap();
    c.goto(&t.url("/datasets/pour-demo/1.0.0")).await.unwrap();
    let v = c
        .execute(
            "const t = document.getElementById('release-stats');              return [Math.max(...[...document.querySelectorAll('#release-files code.digest')].map(d => d.getBoundingClientRect().height)),                      t.scrollWidth - t.parentElement.clientWidth];",
            vec![],
        )
        .await
        .unwrap();
    assert!(v[0].as_f64().unwrap() < 24.0, "a digest wraps over lines on a phone: {v:?}");
    assert!(v[1].as_f64().unwrap() <= 1.0, "the statistics table is cut off on a phone: {v:?}");
    c.set_window_size(1280, 900).await.unwrap();
    c.goto(&t.url("/datasets")).await.unwrap();
    click(c, "#releases a[href='/datasets/pour-demo/1.0.0']").await;
    wait_for_path(c, "/datasets/pour-demo/1.0.0").await;
    let stats = c.find(Locator::Css("#release-stats")).await.unwrap().text().await.unwrap().to_lowercase();
    assert!(stats.contains("pouring") && stats.contains("expert: 3"), "{stats}");
    let width = c
        .execute("const t = document.getElementById('release-stats'); return t.scrollWidth - t.parentElement.clientWidth;", vec![])
        .await
        .unwrap();
    assert!(width.as_f64().unwrap() <= 1.0, "the statistics table is cut off on a desktop: {width}");
    let files = c.find_all(Locator::Css("#release-files tbody tr")).await.unwrap();
    assert!(files.len() >= 10, "MCAP masters, LeRobot files and the card: {}", files.len());
    let sections = c.find_all(Locator::Css(".card-sections h3")).await.unwrap();
    assert_eq!(sections.len(), 7, "the seven datasheet sections");
    let changelog = c.find(Locator::Id("changelog")).await.unwrap().text().await.unwrap();
    assert!(changelog.contains("First version: 3 episodes"), "{changelog}");
    c.goto(&t.url("/episodes?release=pour-demo@1.0.0")).await.unwrap();
    let cards = c.find_all(Locator::Css("#catalogue article")).await.unwrap();
    assert_eq!(cards.len(), 3);
    click(c, "#catalogue article h2 a").await;
    let qa = c.wait().for_element(Locator::Id("qa-report")).await.unwrap().text().await.unwrap();
    assert!(qa.contains("passed"), "{qa}");
    assert!(c.find(Locator::Css("form[action$='/delete']")).await.is_err(), "visitors get no delete button");
    fits_width(c, "/episodes/{id} (desktop)").await;
    chrome.client.clone().close().await.unwrap();
    t.stop().await;
}

#[tokio::test]
async fn an_admin_reviews_with_the_keyboard_and_the_next_release_leaves_the_rejected_episode_out() {
    let Some(chrome) = Chrome::launch().await else { return };
    let t = TestServer::start().await;
    let c = &chrome.client;
    let (_, robot) = t.register_robot("cell", &["pouring"]).await;
    let mut ids = Vec::new();
    for steps in [40, 50, 60] {
        ids.push(crate::datasets::upload_sized(&t, &robot, "pouring", steps, &[], (64, 48)).await);
    }
    let me = sign_up_as(c, &t, "curator@example.org", "Curator", portal_protocol::Role::Admin).await;
    // Expert demonstrations that passed QA are accepted on ingest; two are held back here, as
    // ingest holds an operator's take whose metrics are out of bounds.
    let held = portal_protocol::ReviewState::NeedsReview;
    for id in &ids[1..] {
        t.store().review_episode(id, held, "held for the test", me.id, portal_store::now_millis()).await.unwrap();
    }

    for (width, height, name) in [(1280, 900, "desktop"), (390, 844, "phone")] {
        c.set_window_size(width, height).await.unwrap();
        c.goto(&t.url("/admin/review")).await.unwrap();
        fits_width(c, &format!("/admin/review ({name})")).await;
        screenshot(c, &format!("admin-review-{name}")).await;
    }
    c.set_window_size(1280, 900).await.unwrap();
    c.goto(&t.url("/admin/review")).await.unwrap();
    let queue = c.find_all(Locator::Css("#review-queue li")).await.unwrap();
    assert_eq!(queue.len(), 2, "the two held episodes");
    // The newest first, with its video, its command trace (one line per joint) and its metrics.
    let first = c.find(Locator::Css("#review-form")).await.unwrap().attr("action").await.unwrap().unwrap();
    assert_eq!(first, format!("/admin/episodes/{}/review", ids[2]));
    assert_eq!(c.find_all(Locator::Css("#review-trace polyline")).await.unwrap().len(), 7);
    let caption = text_of(c, "#review-trace figcaption").await;
    assert!(caption.contains("over 2.0 s (60 commands)"), "{caption}");
    assert!(c.find(Locator::Id("review-video")).await.is_ok(), "no video to review");
    let metrics = text_of(c, "#review-metrics").await.to_lowercase();
    assert!(metrics.contains("jerk") && metrics.contains("idle steps") && metrics.contains("machine-collected"), "{metrics}");

    // R rejects it and the next one comes up; a reason typed, A accepts that one.
    hold_key(c, 'r', 30).await;
    let flash = c.wait().for_element(Locator::Css(".flash-success")).await.unwrap().text().await.unwrap();
    assert!(flash.contains("rejected"), "{flash}");
    let rejected = t.store().episode(&ids[2]).await.unwrap().unwrap();
    assert_eq!((rejected.review, rejected.reviewed_by), (portal_protocol::ReviewState::Rejected, Some(me.id)));
    let next = c.find(Locator::Css("#review-form")).await.unwrap().attr("action").await.unwrap().unwrap();
    assert_eq!(next, format!("/admin/episodes/{}/review", ids[1]), "the next held episode did not come up");
    fill(c, "#review-note", "checked by hand: fine").await;
    c.execute("document.activeElement.blur();", vec![]).await.unwrap();
    hold_key(c, 'a', 30).await;
    c.wait().for_element(Locator::Id("review-empty")).await.unwrap();
    let accepted = t.store().episode(&ids[1]).await.unwrap().unwrap();
    assert_eq!((accepted.review, accepted.review_detail.as_str()), (portal_protocol::ReviewState::Accepted, "checked by hand: fine"));
    let audit = t.store().audit_log(10).await.unwrap();
    let reviews: Vec<&str> = audit.iter().filter(|a| a.action == "episode.review").map(|a| a.detail.as_str()).collect();
    assert!(
        reviews.contains(&"needs review → rejected") && reviews.contains(&"needs review → accepted: checked by hand: fine"),
        "{reviews:?}"
    );

    // The next release takes the accepted two and says what review left out.
    let admin = t.token_for(&me).await;
    let res = t
        .api(&admin)
        .post(t.url("/api/v1/datasets"))
        .json(&crate::datasets::release_request("reviewed", "1.0.0", serde_json::json!({"task": "pouring"})))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED, "{}", res.text().await.unwrap());
    let m = crate::datasets::wait_published(&t, "reviewed", "1.0.0", Duration::from_secs(60)).await;
    let released: std::collections::BTreeSet<&str> = m.split_episodes.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(released, [ids[0].as_str(), ids[1].as_str()].into_iter().collect(), "the rejected episode was released");
    assert_eq!(m.release.stats[0].left_out_by_review, [("rejected".to_owned(), 1)].into_iter().collect());
    c.goto(&t.url("/datasets/reviewed/1.0.0")).await.unwrap();
    let stats = text_of(c, "#release-stats").await.to_lowercase();
    assert!(stats.contains("left out by review") && stats.contains("rejected: 1"), "{stats}");
    // The catalogue filters on the review state, and the episode's page says it.
    c.goto(&t.url("/episodes?review=rejected")).await.unwrap();
    let cards = c.find_all(Locator::Css("#catalogue article")).await.unwrap();
    assert_eq!(cards.len(), 1, "one rejected episode");
    assert_eq!(cards[0].attr("data-episode-id").await.unwrap().as_deref(), Some(ids[2].as_str()));
    assert_eq!(c.find(Locator::Css("#f-review")).await.unwrap().prop("value").await.unwrap().as_deref(), Some("rejected"));
    c.goto(&t.url(&format!("/episodes/{}", ids[1]))).await.unwrap();
    let state = text_of(c, "#review-state").await;
    assert!(state.contains("accepted") && state.contains("checked by hand: fine"), "{state}");
    chrome.client.clone().close().await.unwrap();
    t.stop().await;
}

/// A page at both widths: it fits (tables scroll inside their wrappers), and its screenshot is
/// saved when asked (`PORTAL_TEST_SCREENSHOTS`).
async fn at_both_widths(c: &Client, url: &str, name: &str) {
    for (width, height, size) in [(1280, 900, "desktop"), (390, 844, "phone")] {
        c.set_window_size(width, height).await.unwrap();
        c.goto(url).await.unwrap();
        fits_width(c, &format!("{name} ({size})")).await;
        // Every item of the menu is in sight, on at most two rows (one on a desktop).
        let items = c
            .execute(
                "return [...document.querySelectorAll('.nav li')].map(li => { const r = li.getBoundingClientRect(); \
                 return [Math.round(r.top), Math.round(r.right), li.textContent.trim()]; });",
                vec![],
            )
            .await
            .unwrap();
        let items: Vec<(i64, i64, String)> = serde_json::from_value(items).unwrap();
        let rows: std::collections::BTreeSet<i64> = items.iter().map(|(top, _, _)| *top).collect();
        assert!(rows.len() <= if size == "desktop" { 1 } else { 2 }, "{name} ({size}): the menu's rows: {items:?}");
        assert!(items.iter().all(|(_, right, _)| *right <= i64::from(width)), "{name} ({size}): an item past the screen's edge: {items:?}");
        screenshot(c, &format!("{name}-{size}")).await;
    }
}

#[tokio::test]
async fn a_researcher_judges_entries_and_an_admin_sees_what_needs_attention_at_desktop_and_phone_sizes() {
    let Some(chrome) = Chrome::launch().await else { return };
    let t = TestServer::start_with(crate::scheduling::quick).await;
    let c = &chrome.client;
    let alice = t.create_user("alice@example.org", portal_protocol::Role::Researcher).await;
    let token = t.token_for(&alice).await;
    let mut subs = Vec::new();
    for (name, visibility) in [("Strong <policy>", "public"), ("Weaker one", "public"), ("My secret", "private")] {
        let form = reqwest::multipart::Form::new()
            .text("task", "scooping")
            .text("name", name)
            .text("method", "BC")
            .text("visibility", visibility)
            .text("allow_duplicate", "true")
            .part(
                "package",
                reqwest::multipart::Part::bytes(crate::scheduling::valid_package(portal_protocol::Task::Scooping)).file_name("p.tar"),
            );
        let res = t.api(&token).post(t.url("/api/v1/submissions")).multipart(form).send().await.unwrap();
        assert_eq!(res.status(), StatusCode::CREATED);
        subs.push(res.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id);
    }
    let mut positions = std::collections::HashMap::new();
    for (k, id) in subs.iter().enumerate() {
        for tr in t.store().trials(*id).await.unwrap() {
            positions.insert(tr.id, (k, tr.position));
        }
    }
    let (robot_id, robot_token) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = crate::scheduling::FakeCell::connect(&t.base, &robot_token, "scooping").await;
    for _ in 0..3 * 36 {
        let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
        let (k, pos) = positions[&leased.trial_id];
        cell.finish(&leased, [40.0, 25.0, 60.0][k] + (pos % 7) as f32).await;
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    while t.store().submission(subs[1]).await.unwrap().unwrap().state != portal_protocol::SubmissionState::Finished {
        assert!(Instant::now() < deadline, "not finished");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // A visitor: the board ranks by reward and says so in its chart; on a phone the rank, entry
    // and reward columns stay in view and a hint says the rest scrolls.
    tokio::time::sleep(Duration::from_millis(1100)).await;
    at_both_widths(c, &t.url("/leaderboard/scooping"), "leaderboard").await;
    let key = c
        .execute(
            "const r = document.querySelector('#leaderboard tbody tr'); \
             return ['.lb-rank', '.lb-name', '.lb-reward'].map(s => r.querySelector(s).getBoundingClientRect().right <= window.innerWidth); ",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(key, serde_json::json!([true, true, true]), "key columns fit a phone");
    // The phone's chart puts each label above its line: every entry's mark, the best one
    // (furthest right) included, is in view without scrolling, at a readable scale.
    let chart = c
        .execute(
            "const k = document.querySelector('.chart-compact'); \
             const marks = [...k.querySelectorAll('.mark-reward path')].map(m => m.getBoundingClientRect()); \
             return [getComputedStyle(document.querySelector('.chart-wide')).display, marks.length > 0, \
                     marks.every(m => m.left >= 0 && m.right <= window.innerWidth), \
                     k.querySelector('svg').getBoundingClientRect().width / 360 > 0.85];",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(chart, serde_json::json!(["none", true, true, true]), "the phone's chart shows every entry");
    let wrap = c.execute("const w = document.getElementById('leaderboard-wrap'); return [w.scrollWidth > w.clientWidth, getComputedStyle(document.querySelector('.scroll-hint')).display];", vec![]).await.unwrap();
    assert_eq!(wrap, serde_json::json!([true, "block"]), "the rest scrolls, with a visible hint");
    let page = c.source().await.unwrap();
    assert!(page.contains("mark-reward") && !page.contains("My secret"), "the reward chart; no private entry");
    c.set_window_size(1280, 900).await.unwrap();
    c.goto(&t.url("/leaderboard/scooping")).await.unwrap();
    let hint = c.execute("return getComputedStyle(document.querySelector('.scroll-hint')).display;", vec![]).await.unwrap();
    assert_eq!(hint, "none", "no hint where everything fits");
    click(c, "#compare-form button[type=submit]").await;
    wait_for_path(c, "/compare").await;
    let verdict = c.find(Locator::Id("verdict")).await.unwrap().text().await.unwrap();
    assert!(verdict.contains("A better on") && verdict.contains("sign test p "), "{verdict}");
    let compare_url = c.current_url().await.unwrap();
    at_both_widths(c, compare_url.as_ref(), "compare").await;
    at_both_widths(c, &t.url(&format!("/submissions/{}", subs[0])), "submission-public").await;
    let h1 = c.find(Locator::Css("h1")).await.unwrap().text().await.unwrap();
    assert_eq!(h1, "Strong <policy>", "text, not markup");
    let rows = c.execute("return document.querySelectorAll('#breakdown tbody tr').length;", vec![]).await.unwrap();
    assert!(rows.as_u64().unwrap() >= 6, "a breakdown by split, location, target and material: {rows}");
    assert!(c.find(Locator::Id("withdraw-form")).await.is_err(), "only the owner may withdraw");

    // Alice signs in: her private entry is on her board, and she may withdraw her public one.
    c.goto(&t.url("/login")).await.unwrap();
    fill(c, "#email", "alice@example.org").await;
    fill(c, "#password", PASSWORD).await;
    click(c, "form.stack button[type=submit]").await;
    wait_for_path(c, "/").await;
    at_both_widths(c, &t.url("/leaderboard/scooping"), "leaderboard-owner").await;
    let notice = c.find(Locator::Id("personal-board")).await.unwrap().text().await.unwrap();
    assert!(notice.contains("private entries that only you"), "{notice}");
    assert!(c.source().await.unwrap().contains("My secret"));
    at_both_widths(c, &t.url("/submit"), "submit").await;
    let visibility =
        c.execute("return [...document.querySelectorAll('#visibility input')].map(i => [i.value, i.checked]);", vec![]).await.unwrap();
    assert_eq!(visibility, serde_json::json!([["public", true], ["private", false]]));
    let radio = c.execute("return document.querySelector('#visibility input').getBoundingClientRect().width;", vec![]).await.unwrap();
    assert!(radio.as_f64().unwrap() < 40.0, "a radio button, not a stretched field: {radio}");
    at_both_widths(c, &t.url(&format!("/submissions/{}", subs[1])), "submission-owner").await;
    c.execute("window.confirm = () => true;", vec![]).await.unwrap();
    click(c, "#withdraw-form button").await;
    let flash = c.wait().for_element(Locator::Css(".flash-success")).await.unwrap().text().await.unwrap();
    assert!(flash.contains("withdrawn"), "{flash}");

    // An admin: the dashboard, the queue with its filters, the robot page, and the re-queue
    // confirmation naming the result it overwrites.
    t.store().set_user_role(portal_store::AuditActor::CLI, alice.id, portal_protocol::Role::Admin).await.unwrap();
    at_both_widths(c, &t.url("/admin"), "admin").await;
    let waiting = c.find(Locator::Css("#stat-queued .n")).await.unwrap().text().await.unwrap();
    assert_eq!(waiting, "0");
    assert!(c.find(Locator::Css("#recent-uploads")).await.unwrap().text().await.unwrap().contains("Weaker one"));
    at_both_widths(c, &t.url("/admin/queue"), "admin-queue").await;
    assert!(c.find(Locator::Id("queue-empty")).await.is_ok(), "nothing is active");
    at_both_widths(c, &t.url("/admin/queue?show=all"), "admin-queue-all").await;
    at_both_widths(c, &t.url(&format!("/admin/robots/{robot_id}")), "admin-robot").await;
    c.set_window_size(1280, 900).await.unwrap();
    c.goto(&t.url("/admin/queue?show=all")).await.unwrap();
    c.execute("document.querySelector('.queue-entry details').open = true;", vec![]).await.unwrap();
    click(c, ".queue-entry form[action$='/requeue'] button").await;
    let loses = c.wait().for_element(Locator::Id("requeue-loses")).await.unwrap().text().await.unwrap();
    assert!(loses.contains(" g") && loses.contains("leaderboard"), "{loses}");
    screenshot(c, "admin-requeue-desktop").await;
    c.set_window_size(390, 844).await.unwrap();
    fits_width(c, "re-queue confirmation (phone)").await;
    screenshot(c, "admin-requeue-phone").await;
    chrome.client.clone().close().await.unwrap();
    t.stop().await;
}
