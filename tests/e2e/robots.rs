//! Robot registry and the `portal.worker.v1` WebSocket, with real WebSocket clients.

use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use portal_protocol::Role;
use portal_protocol::api::RobotStatus;
use portal_protocol::worker::{self, ServerMessage, WorkerMessage, close};
use reqwest::StatusCode;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};

use crate::harness::*;

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn register(t: &TestServer, name: &str, tasks: &[&str]) -> (i64, String) {
    t.register_robot(name, tasks).await
}

async fn connect_raw(t: &TestServer, token: &str, subprotocol: Option<&str>) -> Result<Ws, tungstenite::Error> {
    let mut req = format!("{}/api/v1/worker", t.base.replace("http://", "ws://")).into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    if let Some(p) = subprotocol {
        req.headers_mut().insert("sec-websocket-protocol", p.parse().unwrap());
    }
    tokio_tungstenite::connect_async_with_config(req, None, true).await.map(|(ws, _)| ws)
}

fn hello(tasks: &[&str]) -> String {
    WorkerMessage::Hello {
        protocol: worker::VERSION,
        robot_type: "panda-sim".into(),
        tasks: tasks.iter().map(|s| s.to_string()).collect(),
        cameras: vec!["front".into()],
        sim: true,
        agent: "e2e-test-worker".into(),
    }
    .encode()
}

/// Connects and completes hello → welcome.
async fn connect(t: &TestServer, token: &str, tasks: &[&str]) -> (Ws, ServerMessage) {
    let mut ws = connect_raw(t, token, Some(worker::SUBPROTOCOL)).await.expect("upgrade");
    ws.send(Message::text(hello(tasks))).await.unwrap();
    let welcome = next_server_message(&mut ws).await;
    (ws, welcome)
}

async fn next_server_message(ws: &mut Ws) -> ServerMessage {
    loop {
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("a message in time") {
            Some(Ok(Message::Text(t))) => return ServerMessage::decode(&t).expect("server messages decode"),
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            other => panic!("expected a server message, got {other:?}"),
        }
    }
}

/// The close code the server ends the connection with.
async fn close_code(ws: &mut Ws) -> (u16, String) {
    loop {
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("closed in time") {
            Some(Ok(Message::Close(Some(frame)))) => return (u16::from(frame.code), frame.reason.to_string()),
            Some(Ok(Message::Close(None))) | None => return (1005, String::new()),
            Some(Ok(_)) => continue,
            Some(Err(e)) => panic!("connection failed instead of closing: {e}"),
        }
    }
}

async fn status_of(t: &TestServer, id: i64) -> RobotStatus {
    let robots: Vec<portal_protocol::api::RobotInfo> = reqwest::get(t.url("/api/v1/robots")).await.unwrap().json().await.unwrap();
    robots.into_iter().find(|r| r.id == id).expect("listed").status
}

async fn wait_status(t: &TestServer, id: i64, want: RobotStatus) {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let now = status_of(t, id).await;
        if now == want {
            return;
        }
        assert!(Instant::now() < deadline, "robot {id} stayed {now:?}, expected {want:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn admins_register_robots_and_everyone_sees_them() {
    let t = TestServer::start().await;
    let admin = t.create_user("robo-admin@example.org", Role::Admin).await;
    let a = t.session_for(&admin).await;
    let res = a
        .submit(
            "/admin/robots",
            "/admin/robots",
            &[("name", "Panda-1"), ("robot_type", "panda"), ("task", "pouring"), ("task", "scooping")],
        )
        .await;
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(res.headers()["cache-control"], "no-store");
    let html = res.text().await.unwrap();
    let at = html.find("value=\"rbt_").expect("token shown once") + 7;
    let token = &html[at..at + 47];
    assert!(!a.get_text("/admin/robots").await.1.contains(token), "never shown again");

    // Bad input is explained and registers nothing.
    for (fields, msg) in [
        (vec![("name", "panda-1"), ("robot_type", "panda"), ("task", "pouring")], "already exists"),
        (vec![("name", "panda 2"), ("robot_type", "panda"), ("task", "pouring")], "only letters"),
        (vec![("name", "panda-3"), ("robot_type", "panda")], "at least one task"),
        (vec![("name", "panda-4"), ("robot_type", "panda"), ("task", "juggling")], "unknown task"),
    ] {
        let res = a.submit("/admin/robots", "/admin/robots", &fields).await;
        assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY, "{msg}");
        assert!(res.text().await.unwrap().contains(msg), "{msg}");
    }

    let robots: Vec<serde_json::Value> = reqwest::get(t.url("/api/v1/robots")).await.unwrap().json().await.unwrap();
    assert_eq!(robots.len(), 1);
    let r = &robots[0];
    assert_eq!(r["name"], "panda-1");
    assert_eq!(r["kind"], "real");
    assert_eq!(r["cell_class"], "panda-real");
    assert_eq!(r["status"], "offline");
    assert_eq!(r["tasks"], serde_json::json!(["scooping", "pouring"]));
    let (_, public) = t.browser().get_text("/robots").await;
    assert!(public.contains("panda-1") && public.contains("offline"));
    assert!(!public.contains("rbt_"), "token prefixes are for admins only");
    assert_eq!(t.store().audit_log(5).await.unwrap()[0].action, "robot.create");

    // The token from the page is the worker's credential, for a real panda cell only: a
    // simulated worker with it would put simulated results on the real board.
    let mut ws = connect_raw(&t, token, Some(worker::SUBPROTOCOL)).await.expect("upgrade");
    ws.send(Message::text(hello(&["pouring"]))).await.unwrap();
    let (code, reason) = close_code(&mut ws).await;
    assert_eq!(code, worker::close::BAD_MESSAGE);
    assert!(reason.contains("registered as a panda-real cell"), "{reason}");
    let real =
        hello(&["pouring"]).replace("\"robot_type\":\"panda-sim\"", "\"robot_type\":\"panda\"").replace("\"sim\":true", "\"sim\":false");
    let mut ws = connect_raw(&t, token, Some(worker::SUBPROTOCOL)).await.expect("upgrade");
    ws.send(Message::text(real)).await.unwrap();
    let welcome = next_server_message(&mut ws).await;
    assert!(matches!(welcome, ServerMessage::Welcome { ref name, .. } if name == "panda-1"));
}

#[tokio::test]
async fn a_worker_connects_reports_and_goes_offline_when_it_leaves() {
    let t = TestServer::start().await;
    let (id, token) = register(&t, "sim-pouring", &["pouring"]).await;
    assert_eq!(status_of(&t, id).await, RobotStatus::Offline);
    let (mut ws, welcome) = connect(&t, &token, &["pouring"]).await;
    let ServerMessage::Welcome { robot_id, heartbeat_interval_ms, .. } = welcome else { panic!("{welcome:?}") };
    assert_eq!((robot_id, heartbeat_interval_ms), (id, 5000));
    wait_status(&t, id, RobotStatus::Idle).await;
    ws.send(Message::text(WorkerMessage::Heartbeat { seq: 1, busy: true }.encode())).await.unwrap();
    wait_status(&t, id, RobotStatus::Busy).await;
    ws.send(Message::text(WorkerMessage::Heartbeat { seq: 2, busy: false }.encode())).await.unwrap();
    wait_status(&t, id, RobotStatus::Idle).await;
    drop(ws); // the worker process dies: the TCP connection ends
    wait_status(&t, id, RobotStatus::Offline).await;
    let kinds: Vec<String> = t.store().robot_events(id, 10).await.unwrap().into_iter().map(|e| e.kind).collect();
    assert_eq!(kinds, ["disconnected", "connected", "registered"]);
    // ...and it comes back.
    let (_ws, _) = connect(&t, &token, &["pouring"]).await;
    wait_status(&t, id, RobotStatus::Idle).await;
}

#[tokio::test]
async fn protocol_violations_get_clear_close_reasons() {
    let t = TestServer::start().await;
    let (id, token) = register(&t, "strict", &["pouring"]).await;
    let wrong_version = hello(&["pouring"]).replace(&format!("\"protocol\":{}", worker::VERSION), "\"protocol\":99");
    let speaks = format!("protocol {}", worker::VERSION);
    let cases: Vec<(&str, Message, u16, &str)> = vec![
        ("wrong version", Message::text(wrong_version), close::UNSUPPORTED_VERSION, &speaks),
        ("not json", Message::text("hello there"), close::BAD_MESSAGE, "malformed"),
        ("unknown type", Message::text(r#"{"type":"launch"}"#), close::BAD_MESSAGE, "malformed"),
        ("heartbeat first", Message::text(WorkerMessage::Heartbeat { seq: 1, busy: false }.encode()), close::BAD_MESSAGE, "hello"),
        ("binary first", Message::binary(vec![1u8, 2, 3]), close::BAD_MESSAGE, "hello"),
        ("unregistered task", Message::text(hello(&["scooping"])), close::BAD_MESSAGE, "not registered"),
        ("oversized", Message::text(format!("{{\"type\":\"hello\",\"x\":\"{}\"}}", "y".repeat(100_000))), close::BAD_MESSAGE, "limit"),
    ];
    for (what, msg, code, reason) in cases {
        let mut ws = connect_raw(&t, &token, Some(worker::SUBPROTOCOL)).await.unwrap();
        ws.send(msg).await.unwrap();
        let (got, why) = close_code(&mut ws).await;
        assert_eq!(got, code, "{what}: {why}");
        assert!(why.contains(reason), "{what}: {why:?} should mention {reason:?}");
    }
    // After a good hello: a second hello, garbage and binary frames also end the connection.
    for (what, msg) in [
        ("second hello", Message::text(hello(&["pouring"]))),
        ("garbage", Message::text("{\"type\":\"heartbeat\",\"seq\":\"x\"}")),
        ("binary", Message::binary(vec![0u8; 10])),
    ] {
        let (mut ws, _) = connect(&t, &token, &["pouring"]).await;
        ws.send(msg).await.unwrap();
        assert_eq!(close_code(&mut ws).await.0, close::BAD_MESSAGE, "{what}");
    }
    wait_status(&t, id, RobotStatus::Offline).await;

    // Refused before the upgrade: no subprotocol, a wrong token, a user's token.
    match connect_raw(&t, &token, None).await {
        Err(tungstenite::Error::Http(res)) => assert_eq!(res.status(), 400),
        other => panic!("expected HTTP 400, got {other:?}"),
    }
    match connect_raw(&t, "rbt_not-a-real-token-at-all-not-at-all-no", Some(worker::SUBPROTOCOL)).await {
        Err(tungstenite::Error::Http(res)) => assert_eq!(res.status(), 401),
        other => panic!("expected HTTP 401, got {other:?}"),
    }
    let user = t.create_user("not-a-robot@example.org", Role::Admin).await;
    match connect_raw(&t, &t.token_for(&user).await, Some(worker::SUBPROTOCOL)).await {
        Err(tungstenite::Error::Http(res)) => assert_eq!(res.status(), 401),
        other => panic!("expected HTTP 401, got {other:?}"),
    }
    assert_eq!(reqwest::get(t.url("/healthz")).await.unwrap().status(), StatusCode::OK);
}

#[tokio::test]
async fn a_second_connection_replaces_the_first() {
    let t = TestServer::start().await;
    let (id, token) = register(&t, "twice", &["scooping"]).await;
    let (mut first, _) = connect(&t, &token, &["scooping"]).await;
    let (mut second, _) = connect(&t, &token, &["scooping"]).await;
    let (code, why) = close_code(&mut first).await;
    assert_eq!(code, close::REPLACED, "{why}");
    second.send(Message::text(WorkerMessage::Heartbeat { seq: 1, busy: true }.encode())).await.unwrap();
    wait_status(&t, id, RobotStatus::Busy).await;
}

#[tokio::test]
async fn a_new_token_disconnects_the_old_worker() {
    let t = TestServer::start().await;
    let admin = t.create_user("rot@example.org", Role::Admin).await;
    let (id, token) = register(&t, "rotating", &["pouring"]).await;
    let (mut ws, _) = connect(&t, &token, &["pouring"]).await;
    let a = t.session_for(&admin).await;
    let res = a.submit(&format!("/admin/robots/{id}"), &format!("/admin/robots/{id}/token"), &[]).await;
    assert_eq!(res.status(), StatusCode::OK);
    let html = res.text().await.unwrap();
    let at = html.find("value=\"rbt_").expect("new token shown") + 7;
    let new_token = html[at..at + 47].to_owned();
    assert_eq!(close_code(&mut ws).await.0, close::REVOKED);
    match connect_raw(&t, &token, Some(worker::SUBPROTOCOL)).await {
        Err(tungstenite::Error::Http(res)) => assert_eq!(res.status(), 401),
        other => panic!("the old token must not work: {other:?}"),
    }
    let (_ws, _) = connect(&t, &new_token, &["pouring"]).await;
    wait_status(&t, id, RobotStatus::Idle).await;
}

#[tokio::test]
async fn a_failed_self_check_quarantines_until_an_admin_clears_it() {
    let (hook_url, mut alerts) = webhook().await;
    let t = TestServer::start_with(|c| c.alert_webhook_url = Some(hook_url)).await;
    let admin = t.create_user("check@example.org", Role::Admin).await;
    let (id, token) = register(&t, "checked", &["pouring"]).await;
    let (mut ws, _) = connect(&t, &token, &["pouring"]).await;
    let a = t.session_for(&admin).await;
    let res = a.submit(&format!("/admin/robots/{id}"), &format!("/admin/robots/{id}/self-check"), &[]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    let ServerMessage::RunSelfCheck { request_id } = next_server_message(&mut ws).await else { panic!("expected run_self_check") };
    let report = WorkerMessage::SelfCheck {
        request_id: Some(request_id),
        passed: false,
        checks: vec![
            worker::CheckOutcome { name: "physics".into(), passed: true, detail: String::new() },
            worker::CheckOutcome { name: "camera".into(), passed: false, detail: "frame is all black".into() },
        ],
    };
    ws.send(Message::text(report.encode())).await.unwrap();
    wait_status(&t, id, RobotStatus::Quarantined).await;
    let (_, admin_home) = a.get_text("/admin").await;
    assert!(admin_home.contains("checked") && admin_home.contains("quarantined"), "admins are alerted");
    // The dashboard counts the quarantine of the last 24 hours and shows the failed check.
    let quarantines = admin_home.split("id=\"stat-quarantines\"><span class=\"n\">").nth(1).unwrap();
    assert!(quarantines.starts_with("1<"), "one quarantine today");
    let robots = admin_home.split("id=\"dashboard-robots\"").nth(1).unwrap();
    assert!(robots.contains("class=\"check-failed\"") && robots.contains("failed "), "the last self-check, failed");
    assert!(admin_home.contains("id=\"quarantines\"") && admin_home.contains("self-check failed"));
    let (_, page) = a.get_text(&format!("/admin/robots/{id}")).await;
    assert!(page.contains("camera: FAILED (frame is all black)"), "the failure is explained");
    let alert = tokio::time::timeout(Duration::from_secs(10), alerts.recv()).await.expect("a webhook alert").unwrap();
    let alert: serde_json::Value = serde_json::from_str(&alert).unwrap();
    assert_eq!(alert["event"], "robot.quarantined");
    assert_eq!(alert["robot"]["name"], "checked");
    assert!(alert["reason"].as_str().unwrap().contains("frame is all black"), "{alert}");

    // Reconnecting does not clear a quarantine; an admin does.
    drop(ws);
    let (_ws, _) = connect(&t, &token, &["pouring"]).await;
    assert_eq!(status_of(&t, id).await, RobotStatus::Quarantined);
    let res = a.submit(&format!("/admin/robots/{id}"), &format!("/admin/robots/{id}/hold"), &[("hold", "clear")]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    wait_status(&t, id, RobotStatus::Idle).await;
    let res = a.submit(&format!("/admin/robots/{id}"), &format!("/admin/robots/{id}/hold"), &[("hold", "explode")]).await;
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let audit: Vec<String> = t.store().audit_log(5).await.unwrap().into_iter().map(|e| e.action).collect();
    assert!(audit.contains(&"robot.cleared".to_string()) && audit.contains(&"robot.self_check".to_string()), "{audit:?}");
}

#[tokio::test]
async fn silent_workers_time_out_and_shutdown_says_going_away() {
    let t = TestServer::start_with(|c| c.worker_heartbeat_ms = 200).await;
    let (id, token) = register(&t, "quiet", &["pouring"]).await;
    let (mut ws, _) = connect(&t, &token, &["pouring"]).await;
    let (code, _) = close_code(&mut ws).await;
    assert_eq!(code, close::HEARTBEAT_TIMEOUT);
    wait_status(&t, id, RobotStatus::Offline).await;

    let (mut ws, _) = connect(&t, &token, &["pouring"]).await;
    let stopping = tokio::spawn(async move { close_code(&mut ws).await });
    tokio::time::sleep(Duration::from_millis(50)).await;
    let mut t = t;
    t.server.take().unwrap().shutdown().await.unwrap();
    assert_eq!(stopping.await.unwrap().0, close::GOING_AWAY);
    let store = portal_store::open(&t.config.storage.database).await.unwrap();
    let kinds: Vec<String> = store.robot_events(id, 1).await.unwrap().into_iter().map(|e| e.kind).collect();
    assert_eq!(kinds, ["disconnected"], "the disconnect is recorded before the server stops");
}
