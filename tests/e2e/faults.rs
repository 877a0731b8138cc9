//! Fault drills with real processes: a `portal serve` killed with SIGKILL in the middle of
//! uploads, then started again on the same data.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use portal_protocol::worker::SHA256_HEADER;
use portal_store::DatabaseConfig;

use crate::cli::{run, storage_args};
use crate::episodes::{sha256_hex, synthetic_recording};
use crate::harness::*;

const PORTAL: &str = env!("CARGO_BIN_EXE_portal");

/// A `portal serve` process.
pub(crate) struct Serve {
    child: Child,
    pub addr: String,
    _lines: Receiver<String>,
}

impl Serve {
    pub(crate) fn start(dir: &Path, db: &DatabaseConfig) -> Serve {
        Self::start_with(dir, db, &[])
    }

    /// With more settings in its environment.
    pub(crate) fn start_with(dir: &Path, db: &DatabaseConfig, env: &[(&str, String)]) -> Serve {
        let mut cmd = Command::new(PORTAL);
        cmd.arg("serve")
            .env("PORTAL_BIND", "127.0.0.1:0")
            .env("PORTAL_DATA_DIR", dir)
            .env("PORTAL_LOG_FORMAT", "json")
            .env("PORTAL_SIM_CELLS", "0")
            .env("PORTAL_BASELINES", "false")
            .env("PORTAL_STARTER_DEMOS", "0")
            // A canary block would run on each new cell first: trials these tests do not count.
            .env("PORTAL_CANARY_TRIALS", "0")
            .env_remove("RUST_LOG")
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        if let DatabaseConfig::Postgres { url } = db {
            cmd.env("PORTAL_DATABASE_URL", url);
        }
        cmd.envs(env.iter().map(|(k, v)| (k, v)));
        let mut child = cmd.spawn().unwrap();
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel::<String>();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let deadline = Instant::now() + Duration::from_secs(60);
        let addr = loop {
            let line = lines.recv_timeout(deadline.saturating_duration_since(Instant::now())).expect("the server logs its address");
            let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_default();
            if v["message"] == "portal listening" {
                break v["addr"].as_str().unwrap().to_owned();
            }
        };
        Serve { child, addr, _lines: lines }
    }

    pub(crate) fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    /// SIGKILL: no shutdown code runs.
    pub(crate) fn kill(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Waits until a temporary file whose name starts with `prefix` holds at least `bytes`.
fn wait_for_temp(dir: &Path, prefix: &str, bytes: u64) {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let found = upload_temp_files(dir)
            .into_iter()
            .any(|p| p.file_name().unwrap().to_string_lossy().starts_with(prefix) && std::fs::metadata(&p).is_ok_and(|m| m.len() >= bytes));
        if found {
            return;
        }
        assert!(Instant::now() < deadline, "no {prefix} upload in progress: {:?}", upload_temp_files(dir));
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Sends a request's head and the first `sent` bytes of its `body`, and leaves it hanging.
fn cut_request(addr: &str, head: &str, body: &[u8], sent: usize) -> TcpStream {
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(head.as_bytes()).unwrap();
    s.write_all(&body[..sent]).unwrap();
    s.flush().unwrap();
    s
}

#[tokio::test]
async fn a_server_killed_mid_upload_leaves_nothing_behind_and_the_retries_complete() {
    let dir = tempfile::tempdir().unwrap();
    let db = test_database(dir.path()).await;
    let base = storage_args(&db.config, dir.path());
    let with = |extra: &[&str]| -> Vec<String> { base.iter().cloned().chain(extra.iter().map(|s| s.to_string())).collect() };
    let (ok, _, err) = run(&with(&["admin", "create-user", "--email", "drill@example.org"]), "a long enough password\n");
    assert!(ok, "{err}");
    let (ok, out, err) = run(&with(&["admin", "create-token", "--email", "drill@example.org"]), "");
    assert!(ok, "{err}");
    let pat = out.trim().to_owned();
    let (ok, out, err) = run(&with(&["admin", "create-robot", "--name", "drill-cell", "--task", "pouring", "--sim"]), "");
    assert!(ok, "{err}");
    let robot_token = out.trim().to_owned();

    let server = Serve::start(dir.path(), &db.config);
    let blobs_before = files(&dir.path().join("blobs")).len();

    // A 4 MiB package upload, cut after 2 MiB.
    let boundary = "drillboundary";
    let mut form = Vec::new();
    for (name, value) in [("task", "pouring"), ("name", "cut off")] {
        write!(form, "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n").unwrap();
    }
    write!(
        form,
        "--{boundary}\r\nContent-Disposition: form-data; name=\"package\"; filename=\"p.tar.gz\"\r\nContent-Type: application/gzip\r\n\r\n"
    )
    .unwrap();
    form.extend((0..4u32 << 20).map(|i| (i * 31 % 251) as u8));
    write!(form, "\r\n--{boundary}--\r\n").unwrap();
    let head = format!(
        "POST /api/v1/submissions HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {pat}\r\nContent-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {}\r\n\r\n",
        server.addr,
        form.len()
    );
    let _package = cut_request(&server.addr, &head, &form, 2 << 20);
    wait_for_temp(dir.path(), "package-", 1 << 20);

    // A robot's recording, cut halfway.
    let recording = dir.path().join("recording.mcap");
    synthetic_recording(&recording, "pouring", 600);
    let bytes = std::fs::read(&recording).unwrap();
    let id = uuid::Uuid::new_v4().to_string();
    let head = format!(
        "PUT /api/v1/worker/episodes/{id} HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {robot_token}\r\n{SHA256_HEADER}: {}\r\nContent-Type: application/octet-stream\r\nContent-Length: {}\r\n\r\n",
        server.addr,
        sha256_hex(&bytes),
        bytes.len()
    );
    let _episode = cut_request(&server.addr, &head, &bytes, bytes.len() / 2);
    // Half an episode may still sit in the server's 1 MiB write buffer: its file is enough.
    wait_for_temp(dir.path(), "episode-", 0);

    server.kill();
    assert!(upload_temp_files(dir.path()).len() >= 2, "the kill left half-written uploads: {:?}", upload_temp_files(dir.path()));

    let server = Serve::start(dir.path(), &db.config);
    // Swept before the new server listens: no temporary file, no blob, no row.
    assert_eq!(upload_temp_files(dir.path()), Vec::<PathBuf>::new());
    assert_eq!(files(&dir.path().join("blobs")).len(), blobs_before, "no blob");
    let store = portal_store::open(&db.config).await.unwrap();
    assert!(store.episode(&id).await.unwrap().is_none(), "no episode row");
    assert_eq!(store.submissions(None, 100).await.unwrap().len(), 0, "no submission row");
    let client = reqwest::Client::new();

    // The researcher uploads again; the worker, whose spool still holds the recording it
    // never had confirmed, uploads it again by itself.
    let package = crate::scheduling::valid_package(portal_protocol::Task::Pouring);
    let form = reqwest::multipart::Form::new()
        .text("task", "pouring")
        .text("name", "second try")
        .part("package", reqwest::multipart::Part::bytes(package).file_name("p.tar.gz"));
    let res = client.post(server.url("/api/v1/submissions")).bearer_auth(&pat).multipart(form).send().await.unwrap();
    assert_eq!(res.status(), 201, "{}", res.text().await.unwrap());
    let scratch: Vec<_> = std::fs::read_dir(dir.path().join("tmp")).unwrap().flatten().map(|e| e.file_name()).collect();
    assert_eq!(scratch.len(), 1, "only the live server's scratch directory: {scratch:?}");
    assert_eq!(upload_temp_files(dir.path()), Vec::<PathBuf>::new(), "the accepted upload's temporary file is gone too");
    let spool = dir.path().join("worker-spool");
    std::fs::create_dir_all(&spool).unwrap();
    std::fs::copy(&recording, spool.join(format!("{id}.mcap"))).unwrap();
    let mut worker = Command::new(PORTAL)
        .args(["worker", "--server", &server.url(""), "--token", &robot_token, "--sim", "pouring", "--max-backoff-secs", "1"])
        .arg("--spool-dir")
        .arg(&spool)
        .env_remove("RUST_LOG")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let stored = loop {
        if let Some(e) = store.episode(&id).await.unwrap() {
            break e;
        }
        assert!(Instant::now() < deadline, "the worker's retry never arrived");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(stored.recording.sha256, sha256_hex(&bytes));
    while spool.join(format!("{id}.mcap")).exists() {
        assert!(Instant::now() < deadline, "the worker kept a confirmed recording");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let _ = worker.kill();
    let _ = worker.wait();
    assert_eq!(store.submissions(None, 100).await.unwrap().len(), 1);
    drop(server);
}

/// A TCP relay in front of the real PostgreSQL server that can cut every connection and refuse
/// new ones, then let them through again: what a database restart looks like from the portal.
struct Relay {
    port: u16,
    up: std::sync::Arc<std::sync::atomic::AtomicBool>,
    cut: tokio::sync::watch::Sender<u64>,
}

impl Relay {
    async fn start(upstream: String) -> Relay {
        use std::sync::atomic::Ordering;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let up = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
        let cut = tokio::sync::watch::Sender::new(0u64);
        let (open, cuts) = (up.clone(), cut.clone());
        tokio::spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                if !open.load(Ordering::SeqCst) {
                    continue; // dropped: the connection ends at once
                }
                let (mut cut_now, upstream) = (cuts.subscribe(), upstream.clone());
                tokio::spawn(async move {
                    let Ok(mut outbound) = tokio::net::TcpStream::connect(&upstream).await else { return };
                    tokio::select! {
                        _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound) => {}
                        _ = cut_now.changed() => {}
                    }
                });
            }
        });
        Relay { port, up, cut }
    }

    fn down(&self) {
        self.up.store(false, std::sync::atomic::Ordering::SeqCst);
        self.cut.send_modify(|n| *n += 1);
    }

    fn back(&self) {
        self.up.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

async fn wait_status(url: &str, want: u16, within: Duration) -> Duration {
    let (started, client) = (Instant::now(), reqwest::Client::new());
    loop {
        let got = client.get(url).timeout(Duration::from_secs(30)).send().await.map(|r| r.status().as_u16()).unwrap_or(0);
        if got == want {
            return started.elapsed();
        }
        assert!(started.elapsed() < within, "{url} answered {got}, not {want}, for {within:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn postgres_going_away_and_back_loses_no_result_and_runs_no_trial_twice() {
    use crate::scheduling::{FakeCell, quick, status, submit};
    use portal_protocol::worker::TrialReport;
    let dir = tempfile::tempdir().unwrap();
    let db = test_database(dir.path()).await;
    let DatabaseConfig::Postgres { url } = &db.config else {
        assert!(skip_without(false, "PORTAL_TEST_POSTGRES", "PostgreSQL (PORTAL_TEST_DATABASE_URL)"));
        return;
    };
    let mut proxied = url::Url::parse(url).unwrap();
    let relay = Relay::start(format!("{}:{}", proxied.host_str().unwrap(), proxied.port().unwrap_or(5432))).await;
    proxied.set_host(Some("127.0.0.1")).unwrap();
    proxied.set_port(Some(relay.port)).unwrap();
    let proxied = DatabaseConfig::Postgres { url: proxied.to_string() };
    let t = TestServer::start_with(|c| {
        quick(c);
        // Heartbeats as deployed: the cell below pauses them while the test probes the outage.
        c.worker_heartbeat_ms = 5_000;
        c.trial_lease_ms = 30_000;
        c.storage.database = proxied.clone();
    })
    .await;
    let user = t.create_user("outage@example.org", portal_protocol::Role::Researcher).await;
    let token = t.token_for(&user).await;
    let sub = submit(&t, &token, "through an outage").await;
    let (_, cell_token) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &cell_token, "scooping").await;
    let mut leased_ids = Vec::new();
    for _ in 0..10 {
        let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
        leased_ids.push(leased.trial_id);
        cell.finish(&leased, 12.0).await;
    }

    // A trial ends while the database is away: its recording is in, its result is not yet.
    let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
    leased_ids.push(leased.trial_id);
    let episode_id = uuid::Uuid::new_v4().to_string();
    cell.upload_recording(&leased, &episode_id, Some(12.0)).await;
    relay.down();
    let noticed = wait_status(&t.url("/readyz"), 503, Duration::from_secs(30)).await;
    let report = TrialReport::Finished {
        episode_id,
        reward_g: Some(12.0),
        success: Some(false),
        duration_ms: 15_000,
        inference_ms: Some(1.5),
        stop: None,
    };
    cell.report_only(&leased, report).await;
    cell.heartbeat(false).await;
    // Requests fail cleanly meanwhile: a bounded wait, a 503 that says why, nothing half done.
    let started = Instant::now();
    let res = t.api(&token).get(t.url(&format!("/api/v1/submissions/{sub}"))).send().await.unwrap();
    let waited = started.elapsed();
    assert_eq!(res.status(), 503);
    assert!(res.headers().contains_key("retry-after"));
    let body: serde_json::Value = res.json().await.unwrap();
    assert_eq!(body["code"], "database_unavailable", "{body}");
    assert!(waited < Duration::from_secs(15), "a request waited {waited:?}");
    let page = reqwest::get(t.url("/leaderboard")).await.unwrap();
    assert_eq!(page.status(), 503);
    assert!(page.text().await.unwrap().contains("database"), "the page says what is wrong");
    cell.heartbeat(false).await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    cell.heartbeat(false).await;
    relay.back();
    let recovered = wait_status(&t.url("/readyz"), 200, Duration::from_secs(30)).await;

    // The scheduler resumes; the cell runs the rest.
    while leased_ids.len() < 36 {
        let Some(leased) = cell.next_trial(Duration::from_secs(20)).await else { break };
        leased_ids.push(leased.trial_id);
        cell.finish(&leased, 12.0).await;
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    let s = loop {
        let s = status(&t, &token, sub).await;
        if s.state == "finished" {
            break s;
        }
        assert!(Instant::now() < deadline, "the submission is {} after the outage", s.state);
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let distinct: std::collections::HashSet<_> = leased_ids.iter().collect();
    assert_eq!((leased_ids.len(), distinct.len()), (36, 36), "every trial leased once: {leased_ids:?}");
    assert_eq!(s.trials.iter().filter(|tr| tr.state == "finished" && tr.attempts == 1).count(), 36, "{:?}", s.trials);
    assert_eq!(s.results.all.trials, 36);
    eprintln!(
        "outage drill: 503 after {noticed:?}, a request during it waited {waited:?}, ready again {recovered:?} after the database was"
    );
    t.stop().await;
}

/// A trial result as the front saw it: (connection number, trial, lease, episode).
type SeenResult = (usize, i64, String, Option<String>);
type Shared<T> = std::sync::Arc<std::sync::Mutex<Vec<T>>>;

/// A server in front of the portal that passes HTTP through and relays worker WebSockets,
/// reading what the worker sends: it swallows the first trial result and drops both sides of
/// that connection without a close, as a server dying with the result in flight would.
struct LossyFront {
    url: String,
    /// Every trial result the worker sent.
    results: Shared<SeenResult>,
    /// Every acknowledgement the portal sent: (trial, lease).
    acks: Shared<(i64, String)>,
}

#[derive(Clone)]
struct Front {
    upstream: String,
    http: reqwest::Client,
    connections: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    swallowed: std::sync::Arc<std::sync::atomic::AtomicBool>,
    results: Shared<SeenResult>,
    acks: Shared<(i64, String)>,
}

impl LossyFront {
    async fn start(upstream: &str) -> LossyFront {
        use axum::extract::{State, WebSocketUpgrade};
        use axum::http::HeaderMap;
        let front = Front {
            upstream: upstream.to_owned(),
            http: reqwest::Client::new(),
            connections: Default::default(),
            swallowed: Default::default(),
            results: Default::default(),
            acks: Default::default(),
        };
        let (results, acks) = (front.results.clone(), front.acks.clone());
        let ws = |State(f): State<Front>, headers: HeaderMap, up: WebSocketUpgrade| async move {
            let auth = headers.get("authorization").cloned();
            up.protocols([portal_protocol::worker::SUBPROTOCOL]).on_upgrade(move |socket| relay(f, socket, auth))
        };
        let app = axum::Router::new().route("/api/v1/worker", axum::routing::get(ws)).fallback(pass).with_state(front);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        tokio::spawn(async move { axum::serve(listener, app).await });
        LossyFront { url, results, acks }
    }
}

/// Relays one worker connection to the portal, reading both ways.
async fn relay(f: Front, mut down: axum::extract::ws::WebSocket, auth: Option<axum::http::HeaderValue>) {
    use axum::extract::ws::Message as Down;
    use futures::{SinkExt, StreamExt};
    use portal_protocol::worker::{ServerMessage, TrialReport, WorkerMessage};
    use tokio_tungstenite::tungstenite::Message as Up;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let n = f.connections.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let mut req = format!("{}/api/v1/worker", f.upstream.replace("http://", "ws://")).into_client_request().unwrap();
    if let Some(auth) = auth {
        req.headers_mut().insert("authorization", auth.to_str().unwrap().parse().unwrap());
    }
    req.headers_mut().insert("sec-websocket-protocol", portal_protocol::worker::SUBPROTOCOL.parse().unwrap());
    let Ok((mut up, _)) = tokio_tungstenite::connect_async(req).await else { return };
    loop {
        tokio::select! {
            m = down.recv() => match m {
                Some(Ok(Down::Text(t))) => {
                    if let Ok(WorkerMessage::TrialResult { trial_id, lease_id, report }) = WorkerMessage::decode(&t) {
                        let episode = match &report {
                            TrialReport::Finished { episode_id, .. } => Some(episode_id.clone()),
                            _ => None,
                        };
                        f.results.lock().unwrap().push((n, trial_id, lease_id, episode));
                        if !f.swallowed.swap(true, std::sync::atomic::Ordering::SeqCst) {
                            return; // the "server" died with it: both sides drop, no close
                        }
                    }
                    if up.send(Up::text(t.as_str())).await.is_err() {
                        return;
                    }
                }
                Some(Ok(Down::Binary(b))) => {
                    if up.send(Up::binary(b)).await.is_err() {
                        return;
                    }
                }
                Some(Ok(_)) => {}
                _ => return,
            },
            m = up.next() => match m {
                Some(Ok(Up::Text(t))) => {
                    if let Ok(ServerMessage::ResultAck { trial_id, lease_id }) = ServerMessage::decode(&t) {
                        f.acks.lock().unwrap().push((trial_id, lease_id));
                    }
                    if down.send(Down::Text(t.as_str().into())).await.is_err() {
                        return;
                    }
                }
                Some(Ok(Up::Binary(b))) => {
                    if down.send(Down::Binary(b)).await.is_err() {
                        return;
                    }
                }
                Some(Ok(_)) => {}
                _ => return,
            },
        }
    }
}

/// Passes a plain HTTP request (uploads, package downloads) through to the portal.
async fn pass(axum::extract::State(f): axum::extract::State<Front>, req: axum::extract::Request) -> axum::response::Response {
    let url = format!("{}{}", f.upstream, req.uri().path_and_query().map(|p| p.as_str()).unwrap_or("/"));
    let mut out = f.http.request(req.method().clone(), url);
    for (k, v) in req.headers() {
        if k != "host" {
            out = out.header(k, v);
        }
    }
    let body = axum::body::to_bytes(req.into_body(), usize::MAX).await.unwrap();
    let res = out.body(body).send().await.unwrap();
    let mut back = axum::response::Response::builder().status(res.status());
    for (k, v) in res.headers() {
        if k != "transfer-encoding" && k != "connection" {
            back = back.header(k, v);
        }
    }
    back.body(axum::body::Body::from(res.bytes().await.unwrap())).unwrap()
}

#[tokio::test]
async fn a_result_lost_with_its_server_is_sent_again_and_its_trial_never_runs_twice() {
    use crate::scheduling::{quick, submit};
    let t = TestServer::start_with(|c| {
        quick(c);
        // Long enough that a re-run would need the lease to lapse, short enough that one would.
        c.trial_lease_ms = 5_000;
    })
    .await;
    let (_, robot) = t.register_robot("cell", &["scooping"]).await;
    let front = LossyFront::start(&t.base).await;
    let spool = tempfile::tempdir().unwrap();
    let mut worker = Command::new(PORTAL)
        .args(["worker", "--sim", "scooping", "--max-backoff-secs", "1", "--token", &robot, "--server", &front.url])
        .arg("--spool-dir")
        .arg(spool.path())
        .env_remove("PORTAL_WORKER_TOKEN")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let user = t.create_user("lost@example.org", portal_protocol::Role::Researcher).await;
    let token = t.token_for(&user).await;
    let sub = submit(&t, &token, "lost in flight").await;

    // The first result dies with its "server"; the worker sends it again on its next
    // connection, and the portal acknowledges it.
    let deadline = Instant::now() + Duration::from_secs(180);
    let (trial_id, lease_id, episode) = loop {
        let first = front.results.lock().unwrap().first().cloned();
        if let Some((_, trial, lease, episode)) = first
            && front.acks.lock().unwrap().contains(&(trial, lease.clone()))
        {
            break (trial, lease, episode);
        }
        assert!(Instant::now() < deadline, "no result was sent again and acknowledged: {:?}", front.results.lock().unwrap());
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let sent: Vec<usize> = front.results.lock().unwrap().iter().filter(|r| r.1 == trial_id && r.2 == lease_id).map(|r| r.0).collect();
    assert!(sent.len() >= 2 && sent[0] < sent[1], "sent again on a later connection: {sent:?}");
    let trial = t.store().trial(trial_id).await.unwrap().unwrap();
    assert_eq!(trial.state, portal_protocol::TrialState::Finished, "{trial:?}");
    assert_eq!(trial.attempts, 1, "the trial ran once: {trial:?}");
    assert_eq!(trial.episode_id, episode, "its result is the first run's");
    let _ = t.api(&token).post(t.url(&format!("/api/v1/submissions/{sub}/cancel"))).send().await;
    let _ = worker.kill();
    let _ = worker.wait();
    t.stop().await;
}

#[tokio::test]
async fn a_worker_killed_mid_take_leaves_an_interrupted_readable_take_and_nothing_corrupt() {
    use crate::teleop::{Seen, connect, drive, start_take, welcome};
    // A cell process of its own that must keep its link through the take: no other test's
    // cells compete with it for the CPU.
    let _alone = crate::harness::realtime::alone().await;
    let t = TestServer::start().await;
    let (robot_id, robot) = t.register_robot("cell", &["scooping"]).await;
    let spool = tempfile::tempdir().unwrap();
    let spawn = || {
        Command::new(PORTAL)
            .args(["worker", "--sim", "scooping", "--max-backoff-secs", "1", "--token", &robot, "--server", &t.base])
            .arg("--spool-dir")
            .arg(spool.path())
            .env_remove("PORTAL_WORKER_TOKEN")
            .env_remove("RUST_LOG")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    };
    let connected = || async {
        let deadline = Instant::now() + Duration::from_secs(60);
        while !t.store().robot(robot_id).await.unwrap().unwrap().is_connected(portal_store::now_millis(), 5000) {
            assert!(Instant::now() < deadline, "the worker never connected");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    };
    let mut worker = spawn();
    connected().await;
    t.store().set_robot_mode(portal_store::AuditActor::CLI, robot_id, portal_protocol::RobotMode::Teleop, "test").await.unwrap();
    let operator = t.create_user("op@example.org", portal_protocol::Role::Operator).await;
    let token = t.token_for(&operator).await;
    let mut ws = connect(&t, &token, robot_id, "").await.unwrap();
    welcome(&mut ws).await;
    let mut seen = Seen::default();
    let seq = start_take(&mut ws, &mut seen, 1).await;
    drive(&mut ws, &mut seen, seq, [0.0, 0.0, -0.05], Duration::from_secs(3), 30).await;

    // SIGKILL in the middle of the take: no shutdown code runs, the recording is cut mid-chunk.
    worker.kill().unwrap();
    worker.wait().unwrap();
    let names = || -> Vec<String> {
        std::fs::read_dir(spool.path()).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect()
    };
    let left = names();
    assert!(left.iter().any(|n| n.ends_with(".mcap.partial")) && left.iter().any(|n| n.ends_with(".take.json")), "{left:?}");

    // Started again, the worker salvages the take and uploads it.
    let mut worker = spawn();
    let deadline = Instant::now() + Duration::from_secs(90);
    let filter = || portal_store::EpisodeFilter { source: Some(portal_protocol::EpisodeSource::Teleop), limit: 10, ..Default::default() };
    let e = loop {
        if let Some(e) = t.store().episodes(filter()).await.unwrap().into_iter().next() {
            break e;
        }
        assert!(Instant::now() < deadline, "the salvaged take never arrived; spool: {:?}", names());
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let meta: serde_json::Value = serde_json::from_str(&e.metadata).unwrap();
    assert_eq!(meta["outcome"], "interrupted");
    assert!(meta["end_reason"].as_str().unwrap().contains("the worker stopped during the take"), "{meta}");
    assert_eq!((e.operator_id, meta["take"].as_str()), (Some(operator.id), Some("1")), "the take keeps its operator and number");
    assert!(e.steps >= 30, "{} steps salvaged of about 90", e.steps);
    assert!(!e.qa_detail.contains("summary") && !e.qa_detail.contains("backwards"), "{}", e.qa_detail);

    // Readable by a reader this project did not write: whole, with its summary and metadata.
    let res = t.api(&token).get(t.url(&format!("/api/v1/episodes/{}/recording", e.id))).send().await.unwrap();
    let bytes = res.bytes().await.unwrap();
    if let Some(python) = crate::datasets::python() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("take.mcap");
        std::fs::write(&file, &bytes).unwrap();
        let script = "import json, sys\nfrom mcap.reader import make_reader\nr = make_reader(open(sys.argv[1], 'rb'))\n\
                      s = r.get_summary()\nn = sum(1 for _ in r.iter_messages())\n\
                      m = {x.name: dict(x.metadata) for x in r.iter_metadata()}\n\
                      print(json.dumps({'messages': n, 'counted': s.statistics.message_count, 'outcome': m['episode']['outcome']}))";
        let out = std::process::Command::new(python).arg("-c").arg(script).arg(&file).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let read: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(read["messages"], read["counted"], "{read}");
        assert_eq!(read["outcome"], "interrupted");
    }
    // Nothing is left behind or set aside as corrupt.
    let deadline = Instant::now() + Duration::from_secs(20);
    while !names().is_empty() {
        assert!(Instant::now() < deadline, "the spool kept {:?}", names());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let _ = worker.kill();
    let _ = worker.wait();
    t.stop().await;
}
