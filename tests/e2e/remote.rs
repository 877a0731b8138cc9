//! Remote policies (`docs/remote-policies.md`) against a real openpi-compatible server: the
//! test server in `tests/openpi/policy_server.py` is built on `openpi-client`'s own
//! `msgpack_numpy` and the `websockets` package, and serves the numpy twin of the ONNX fixture
//! `valid.onnx`. Its Python (`PORTAL_TEST_OPENPI_PYTHON`, a venv of its own: openpi-client
//! pins numpy<2) is required in CI (`PORTAL_TEST_OPENPI=required`).

use std::process::Stdio;
use std::time::{Duration, Instant};

use portal_policy::RemoteManifest;
use portal_policy::remote::{Image, Keyed, Resize};
use portal_protocol::Role;
use portal_protocol::api::{SubmissionCreated, SubmissionStatus};
use reqwest::StatusCode;
use reqwest::multipart::{Form, Part};
use tokio::io::AsyncBufReadExt;

use crate::harness::*;

/// The policy server's Python (`PORTAL_TEST_OPENPI_PYTHON`); `None` (skip) without it, unless
/// CI requires it.
pub fn openpi_python() -> Option<std::path::PathBuf> {
    python_in(
        std::env::var("PORTAL_TEST_OPENPI_PYTHON").ok(),
        "openpi_client, websockets",
        "PORTAL_TEST_OPENPI",
        "python3 -m venv /tmp/openpi && /tmp/openpi/bin/pip install openpi-client websockets; PORTAL_TEST_OPENPI_PYTHON=/tmp/openpi/bin/python",
    )
}

/// A running `policy_server.py`; killed when dropped.
pub struct PolicyServer {
    _child: tokio::process::Child,
    port: u16,
}

impl PolicyServer {
    /// `None` (skipped) without the server's Python, unless CI requires it.
    async fn start(mode: &str, extra: &[&str]) -> Option<PolicyServer> {
        let python = openpi_python()?;
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/openpi/policy_server.py");
        let mut child = tokio::process::Command::new(python)
            .arg(script)
            .args(["--port", "0", "--mode", mode])
            .args(extra)
            .stdout(Stdio::piped())
            .kill_on_drop(true)
            .spawn()
            .expect("the policy server starts");
        let mut lines = tokio::io::BufReader::new(child.stdout.take().expect("piped")).lines();
        let line = tokio::time::timeout(Duration::from_secs(30), lines.next_line()).await.expect("it says its port").unwrap().unwrap();
        let port = line.strip_prefix("port ").and_then(|p| p.parse().ok()).unwrap_or_else(|| panic!("{line}"));
        Some(PolicyServer { _child: child, port })
    }

    fn url(&self) -> String {
        format!("ws://127.0.0.1:{}", self.port)
    }
}

/// The remote twin of the ONNX example package: the same 64×64 front image (stretched, as the
/// ONNX path resizes it), the joints, chunks of 8 executed whole at 10 Hz.
fn twin(url: &str) -> RemoteManifest {
    let mut m = RemoteManifest::example(portal_protocol::Task::Pouring, url);
    m.observation.images.insert("front".into(), Image { key: "observation/image".into(), width: 64, height: 64, resize: Resize::Stretch });
    m.observation.gripper = Some(Keyed { key: "observation/gripper_position".into() });
    m
}

fn form(name: &str, package: Vec<u8>) -> Form {
    Form::new().text("task", "pouring").text("name", name.to_owned()).part("package", Part::bytes(package).file_name("policy.tar"))
}

async fn post(t: &TestServer, token: &str, path: &str, form: Form) -> reqwest::Response {
    t.api(token).post(t.url(path)).multipart(form).send().await.unwrap()
}

async fn status(t: &TestServer, token: &str, id: i64) -> SubmissionStatus {
    t.api(token).get(t.url(&format!("/api/v1/submissions/{id}"))).send().await.unwrap().json().await.unwrap()
}

async fn finished(t: &TestServer, token: &str, id: i64, within: Duration) -> SubmissionStatus {
    let deadline = Instant::now() + within;
    loop {
        let s = status(t, token, id).await;
        if s.state == "finished" {
            return s;
        }
        assert!(
            Instant::now() < deadline,
            "not finished in time: {:?}",
            s.trials.iter().map(|t| (&t.state, &t.cause_detail)).collect::<Vec<_>>()
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

#[tokio::test]
async fn a_served_policy_is_checked_over_the_network_and_hostile_servers_are_refused_with_the_reason() {
    let Some(ok) = PolicyServer::start("ok", &[]).await else { return };
    let t = TestServer::start_with(|c| c.allow_private_policy_hosts = true).await;
    let user = t.create_user("served@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let package = |url: &str| portal_policy::package::write_remote(&twin(url));

    let res = post(&t, &token, "/api/v1/submissions/validate", form("twin", package(&ok.url()))).await;
    assert_eq!(res.status(), StatusCode::OK);
    let check: portal_protocol::api::PackageCheck = res.json().await.unwrap();
    assert!(check.valid && check.inference_ms > 0.0, "{check:?}");
    assert_eq!(check.manifest["remote"]["url"], ok.url());

    let mut refused = vec![
        ("no-metadata", vec![], "before sending its metadata".to_owned()),
        ("text-error", vec![], "the policy server reported an error: Traceback".into()),
        ("wrong-shape", vec![], "actions has shape [10, 7]; policy.toml declares [8, 8]".into()),
        ("nan", vec![], "actions holds NaN at step 1, value 3".into()),
        ("huge-claim", vec![], "claims 1073741824 bytes".into()),
        ("too-large", vec![], "the server sent too much".into()),
        // The check's deadline is 4 × the 800 ms horizon: a reply 5 s late is never waited for.
        ("late", vec!["--late-ms", "5000"], "no reply within 3200 ms".into()),
        ("redirect", vec![], "HTTP 302 Found instead of opening a WebSocket (redirects are not followed)".into()),
        ("ok", vec!["--api-key", "sk-test-1"], "HTTP 401 Unauthorized instead of opening a WebSocket".into()),
    ];
    let mut servers = Vec::new();
    for (mode, extra, _) in &refused {
        servers.push(PolicyServer::start(mode, extra).await.expect("started above"));
    }
    refused.push(("closed port", vec![], "connecting to 127.0.0.1:1".into()));
    for (i, (mode, _, says)) in refused.iter().enumerate() {
        let url = servers.get(i).map(PolicyServer::url).unwrap_or_else(|| "ws://127.0.0.1:1".into());
        let started = Instant::now();
        let (code, _, message) = json_error(post(&t, &token, "/api/v1/submissions", form(mode, package(&url))).await).await;
        assert_eq!(code, StatusCode::UNPROCESSABLE_ENTITY, "{mode}: {message}");
        assert!(message.contains(says), "{mode}: {message}");
        assert!(started.elapsed() < Duration::from_secs(15), "{mode} took {:?}", started.elapsed());
    }
    // The contract is checked before anything connects: a package holds policy.toml alone.
    let mut extra = portal_policy::package::write_remote(&twin(&ok.url()));
    extra = {
        let mut b = tar::Builder::new(Vec::new());
        let mut a = tar::Archive::new(&extra[..]);
        for e in a.entries().unwrap() {
            let mut e = e.unwrap();
            let mut h = e.header().clone();
            let mut data = Vec::new();
            std::io::Read::read_to_end(&mut e, &mut data).unwrap();
            b.append_data(&mut h, "policy.toml", &data[..]).unwrap();
        }
        let mut h = tar::Header::new_gnu();
        h.set_size(3);
        h.set_cksum();
        b.append_data(&mut h, "model.onnx", &b"abc"[..]).unwrap();
        b.into_inner().unwrap()
    };
    let (code, _, message) = json_error(post(&t, &token, "/api/v1/submissions", form("extra", extra)).await).await;
    assert_eq!(
        (code, message.contains("holds only policy.toml; leave out model.onnx")),
        (StatusCode::UNPROCESSABLE_ENTITY, true),
        "{message}"
    );
    // Nothing was stored and no quota spent.
    assert!(t.store().submissions(None, 100).await.unwrap().is_empty());
    t.stop().await;

    // A portal that does not allow private hosts refuses the same server by its address.
    let t = TestServer::start().await;
    let user = t.create_user("served@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let (code, _, message) = json_error(post(&t, &token, "/api/v1/submissions", form("local", package(&ok.url()))).await).await;
    assert_eq!(code, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("127.0.0.1, a loopback address; this portal reaches only public policy servers"), "{message}");
    t.stop().await;
}

/// The remote twin of the ONNX example, served behind an API key, submitted beside the example
/// by `submissions::the_example_package_is_evaluated_on_all_36_trials` (so the 36 ONNX trials
/// run once, and the two on two cells at once); `t` must allow private policy hosts. `None`
/// (skipped) without the policy server's Python. Keep the server until [`the_twin_scored_as`].
pub async fn submit_the_remote_twin(t: &TestServer, token: &str) -> Option<(PolicyServer, i64)> {
    // Behind a key, as a proxy in front of openpi would check it: the trials must bring it.
    let ok = PolicyServer::start("ok", &["--api-key", "sk-twin-secret"]).await?;
    let served = || form("served twin", portal_policy::package::write_remote(&twin(&ok.url())));
    let (code, _, message) = json_error(post(t, token, "/api/v1/submissions", served()).await).await;
    assert_eq!((code, message.contains("HTTP 401")), (StatusCode::UNPROCESSABLE_ENTITY, true), "{message}");
    let res = post(t, token, "/api/v1/submissions", served().text("api_key", "sk-twin-secret")).await;
    assert_eq!(res.status(), StatusCode::CREATED);
    let remote: SubmissionCreated = res.json().await.unwrap();
    // Sealed at rest, never shown again.
    let sealed = t.store().submission_secret(remote.id).await.unwrap().expect("kept while it runs");
    assert!(!sealed.sealed.contains(&hex::encode("sk-twin-secret")) && !sealed.sealed.contains("sk-twin-secret"));
    let shown = t.api(token).get(t.url(&format!("/api/v1/submissions/{}", remote.id))).send().await.unwrap().text().await.unwrap();
    assert!(!shown.contains("sk-twin-secret"), "{shown}");
    Some((ok, remote.id))
}

/// The twin scores exactly as the ONNX example did (`onnx`, finished): the simulator is
/// deterministic. Its recordings carry the server's digest and each query's evidence.
pub async fn the_twin_scored_as(t: &TestServer, token: &str, onnx: &SubmissionStatus, twin_id: i64) {
    let b = finished(t, token, twin_id, Duration::from_secs(900)).await;
    assert_eq!((onnx.policy_kind.as_str(), b.policy_kind.as_str()), ("onnx", "remote"));
    assert!(t.store().submission_secret(twin_id).await.unwrap().is_none(), "the key is deleted when the submission finishes");
    assert_eq!((onnx.trials.len(), b.trials.len()), (36, 36));
    for (x, y) in onnx.trials.iter().zip(&b.trials) {
        assert_eq!(x.position, y.position);
        assert_eq!((y.state.as_str(), y.attempts), ("finished", 1), "{y:?}");
        assert_eq!((x.reward_g, x.success), (y.reward_g, y.success), "trial {}: the simulator is deterministic", x.position);
    }
    // Each remote trial's recording says which server answered and what each query cost.
    let trial = t.store().trials(twin_id).await.unwrap().remove(0);
    let episode = t.store().episode(trial.episode_id.as_deref().expect("recorded")).await.unwrap().unwrap();
    let meta = portal::episodes::metadata(&episode);
    let sha = meta.text(portal_recording::metadata::REMOTE_METADATA_SHA256).expect("the metadata digest");
    assert_eq!(sha.len(), 64);
    assert!(meta.text(portal_recording::metadata::REMOTE_ROUND_TRIP_MS_P99).is_some_and(|v| v.parse::<f64>().unwrap() > 0.0));
    let admin = t.create_user("twin-admin@example.org", Role::Admin).await;
    let admin_token = t.token_for(&admin).await;
    let mcap =
        t.api(&admin_token).get(t.url(&format!("/api/v1/episodes/{}/recording", episode.id))).send().await.unwrap().bytes().await.unwrap();
    let recording = portal_recording::reader::Contents::read(&mcap[..]).unwrap();
    let queries: Vec<portal_recording::PolicyQuery> =
        recording.decoded(&portal_recording::Topic::PolicyQuery).unwrap().into_iter().map(|(_, q)| q).collect();
    assert!(!queries.is_empty());
    for q in &queries {
        let r = q.remote.as_ref().expect("a remote query's evidence");
        assert!(r.round_trip_ms > 0.0 && r.server_infer_ms.is_some() && r.policy_infer_ms.is_some(), "{r:?}");
        assert!(r.sent_bytes > 64 * 64 * 3 && r.received_bytes > 8 * 8 * 4, "{r:?}");
    }
}

/// `portal-client serve-policy` from the kit's Python (`PORTAL_TEST_KIT_PYTHON`); killed when
/// dropped.
struct Agent {
    child: tokio::process::Child,
}

impl Agent {
    async fn start(t: &TestServer, token: &str, submission: i64, how: &[&str]) -> Option<Agent> {
        let kit = std::env::var("PORTAL_TEST_KIT_PYTHON").ok().filter(|p| !p.is_empty());
        let install = "pip install -e 'clients/python[test]'";
        let python = python_in(kit, "portal_client.agent", "PORTAL_TEST_KIT", install)?;
        let child = tokio::process::Command::new(python)
            .args(["-m", "portal_client.cli", "--url", &t.url(""), "--token", token, "serve-policy", &submission.to_string()])
            .args(how)
            .stdout(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .expect("the agent starts");
        Some(Agent { child })
    }

    async fn kill(mut self) {
        let _ = self.child.kill().await;
    }
}

/// A served policy drives a policy-assisted take as it drives a trial: the cell fetches the
/// contract through the console session, connects with the sealed API key, and records each
/// query's evidence in the take.
#[tokio::test]
async fn a_served_policy_drives_an_assisted_take_with_its_api_key() {
    use crate::teleop::{Seen, connect, save_take, send_for, start_take_with, welcome};
    use portal_protocol::teleop::{AssistChoice, ToConsole, Verdict};
    let Some(server) = PolicyServer::start("ok", &["--api-key", "sk-assist"]).await else { return };
    let (t, robot_id) = crate::teleop::teleop_server_with(|c| c.allow_private_policy_hosts = true).await;
    let researcher = t.create_user("served-assist@example.org", Role::Researcher).await;
    let manifest = RemoteManifest::example(portal_protocol::Task::Scooping, &server.url());
    let package = portal_policy::package::write_remote(&manifest);
    let served = Form::new()
        .text("task", "scooping")
        .text("name", "served scooper")
        .text("api_key", "sk-assist")
        .part("package", Part::bytes(package).file_name("policy.tar"));
    let res = post(&t, &t.token_for(&researcher).await, "/api/v1/submissions", served).await;
    assert_eq!(res.status(), StatusCode::CREATED, "{}", res.text().await.unwrap());
    let created: SubmissionCreated = res.json().await.unwrap();
    t.execute_sql(&format!("UPDATE submissions SET state = 'finished', finished_at = 1 WHERE id = {}", created.id)).await;

    let operator = t.create_user("assist-op@example.org", Role::Operator).await;
    let mut ws = connect(&t, &t.token_for(&operator).await, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut ws).await else { panic!("not driving") };
    let mut seen = Seen::default();
    let seq = start_take_with(&mut ws, &mut seen, 1, Some(AssistChoice::Submission { id: created.id })).await;
    let seq = send_for(&mut ws, &mut seen, seq, [0.0; 3], false, Duration::from_millis(1500), 30).await;
    let last = seen.states.last().and_then(|(_, s)| s.assist.clone()).expect("an assisted take");
    assert_eq!((last.paused, last.policy), (None, format!("submission #{}", created.id)));
    let (id, _) = save_take(&mut ws, &mut seen, seq, Verdict { success: None, reward_g: None, notes: String::new() }).await;
    let e = t.store().episode(&id).await.unwrap().unwrap();
    let meta: serde_json::Value = serde_json::from_str(&e.metadata).unwrap();
    let queries = meta["policy_queries"].as_str().and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    assert!(queries > 0 && e.source == portal_protocol::EpisodeSource::Assisted, "{meta}");
    assert!(meta["remote_metadata_sha256"].as_str().is_some_and(|s| s.len() == 64), "the served policy's digest, as in a trial: {meta}");
    // Each query's evidence is in the take, as in a trial.
    let admin = t.create_user("assist-admin@example.org", Role::Admin).await;
    let res = t.api(&t.token_for(&admin).await).get(t.url(&format!("/api/v1/episodes/{}/recording", e.id))).send().await.unwrap();
    let bytes = res.bytes().await.unwrap();
    let mut reader = portal_recording::Reader::new(&bytes[..]);
    let (mut evidence, mut trips, mut sent) = (0u64, Vec::new(), 0u64);
    while let Some(m) = reader.next_message().unwrap() {
        if *m.topic() == portal_recording::Topic::PolicyQuery {
            let q: portal_recording::PolicyQuery = m.decode().unwrap();
            evidence += u64::from(q.remote.as_ref().is_some_and(|r| r.sent_bytes > 0 && r.received_bytes > 0));
            if let Some(r) = q.remote {
                trips.push(r.round_trip_ms);
                sent += r.sent_bytes;
            }
        }
    }
    assert_eq!(evidence, queries, "every query's round trip is recorded");
    // And summed up in the metadata as a trial's are, from those same round trips (nearest rank).
    trips.sort_by(f64::total_cmp);
    let at = |q: f64| trips[((trips.len() - 1) as f64 * q).round() as usize];
    let number = |key: &str| meta[key].as_str().and_then(|v| v.parse::<f64>().ok()).unwrap_or_else(|| panic!("{key}: {meta}"));
    assert!((number("remote_round_trip_ms_p50") - at(0.5)).abs() < 0.001, "{meta} {trips:?}");
    assert!((number("remote_round_trip_ms_p99") - at(0.99)).abs() < 0.001, "{meta} {trips:?}");
    assert_eq!(number("remote_sent_bytes") as u64, sent, "{meta}");
    t.stop().await;
}

async fn counted(t: &TestServer, token: &str, id: i64) -> usize {
    status(t, token, id).await.trials.iter().filter(|t| matches!(t.state.as_str(), "finished" | "failed")).count()
}

async fn until(what: &str, within: Duration, mut done: impl AsyncFnMut() -> bool) {
    let deadline = Instant::now() + within;
    while !done().await {
        assert!(Instant::now() < deadline, "{what}: not within {within:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test]
async fn an_agent_dials_out_passes_the_check_serves_trials_and_comes_back_after_it_is_killed() {
    let Some(local) = PolicyServer::start("ok", &[]).await else { return };
    // A portal with its defaults: no private policy hosts. The agent reaches the portal, not
    // the other way round.
    let t = TestServer::start_with(|c| {
        c.sim_cells = 2;
        c.worker_heartbeat_ms = 1000;
        c.trial_lease_ms = 10_000;
    })
    .await;
    let user = t.create_user("agent@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let mut manifest = twin("ws://unused");
    manifest.remote.url = None;
    manifest.remote.agent = true;
    let res = post(&t, &token, "/api/v1/submissions", form("served by an agent", portal_policy::package::write_remote(&manifest))).await;
    assert_eq!(res.status(), StatusCode::CREATED);
    let sub: SubmissionCreated = res.json().await.unwrap();
    let s = status(&t, &token, sub.id).await;
    assert_eq!((s.paused, s.state.as_str()), (Some(portal_protocol::PauseReason::AwaitingAgent), "queued"));
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_eq!(counted(&t, &token, sub.id).await, 0, "nothing runs before the agent's check");
    // Another user's token is refused, and so is a submission that is not an agent's.
    let other = t.create_user("other@example.org", Role::Researcher).await;
    let other_token = t.token_for(&other).await;
    let refused = t.api(&other_token).get(t.url(&format!("/api/v1/submissions/{}/agent", sub.id))).send().await.unwrap();
    assert_eq!(refused.status(), StatusCode::NOT_FOUND);
    // A session nobody asked for, and a cell's relay for a trial it does not hold, are not there.
    let bogus = t.api(&token).get(t.url(&format!("/api/v1/submissions/{}/agent/sessions/made-up", sub.id))).send().await.unwrap();
    assert_eq!(bogus.status(), StatusCode::NOT_FOUND);
    let (_, robot_token) = t.register_robot("stranger", &["pouring"]).await;
    let trial = t.store().trials(sub.id).await.unwrap().remove(0);
    let relay = t.api(&robot_token).get(t.url(&format!("/api/v1/worker/trials/{}/policy", trial.id))).send().await.unwrap();
    assert_eq!(relay.status(), StatusCode::NOT_FOUND);

    // Forwarding to a local openpi server: the check passes through the agent, trials start.
    let agent = Agent::start(&t, &token, sub.id, &["--forward", &local.url()]).await.expect("the kit's Python");
    until("the agent's check", Duration::from_secs(60), async || status(&t, &token, sub.id).await.paused.is_none()).await;
    let s = status(&t, &token, sub.id).await;
    assert!(s.inference_ms.is_some_and(|ms| ms > 0.0), "the check's round trip: {:?}", s.inference_ms);
    until("two trials", Duration::from_secs(120), async || counted(&t, &token, sub.id).await >= 2).await;
    // Killed mid-episode or between trials: a trial it was serving fails as the policy's (its
    // connection closed), the next starts find no agent (not scored).
    agent.kill().await;
    let before = counted(&t, &token, sub.id).await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    // Back, serving a Python object this time: trials go on.
    let policy = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/openpi/hold_policy.py:HoldPolicy");
    let _agent = Agent::start(&t, &token, sub.id, &["--policy", policy]).await.expect("the kit's Python");
    // Its coming back resumes a submission paused for want of it; a start that failed just
    // before it connected may pause it again, and its owner resumes it.
    until("two more trials", Duration::from_secs(180), async || {
        let s = status(&t, &token, sub.id).await;
        if s.paused == Some(portal_protocol::PauseReason::PolicyUnreachable) {
            let _ = t.api(&token).post(t.url(&format!("/api/v1/submissions/{}/resume", sub.id))).send().await.unwrap();
        }
        s.trials.iter().filter(|t| matches!(t.state.as_str(), "finished" | "failed")).count() >= before + 2
    })
    .await;
    let s = status(&t, &token, sub.id).await;
    let finished: Vec<_> = s.trials.iter().filter(|t| t.state == "finished").collect();
    assert!(finished.len() >= 3, "{:?}", s.trials.iter().map(|t| (&t.state, &t.cause_detail)).collect::<Vec<_>>());
    for trial in s.trials.iter().filter(|t| t.state == "failed") {
        assert_eq!(trial.cause, Some(portal_protocol::worker::TrialCause::PolicyError), "{trial:?}");
    }
    let trials = t.store().trials(sub.id).await.unwrap();
    let recorded = trials.iter().rev().find(|t| t.state == portal_protocol::TrialState::Finished).expect("a finished trial");
    let episode = t.store().episode(recorded.episode_id.as_deref().unwrap()).await.unwrap().unwrap();
    let meta = portal::episodes::metadata(&episode);
    assert_eq!(meta.text(portal_recording::metadata::REMOTE_METADATA_SHA256).map(str::len), Some(64));
    // Its page says how it is served and how its round trips are distributed.
    let (_, page) = t.session_for(&user).await.get_text(&format!("/submissions/{}", sub.id)).await;
    assert!(page.contains("agent (portal-client serve-policy)") && page.contains("round trip per trial"), "{page}");
    // Enough: the rest of the grid would only repeat this.
    let cancelled = t.api(&token).post(t.url(&format!("/api/v1/submissions/{}/cancel", sub.id))).send().await.unwrap();
    assert_eq!(cancelled.status(), StatusCode::OK);
    t.stop().await;
}

#[tokio::test]
async fn a_cell_on_one_server_reaches_the_agent_connected_to_another() {
    let Some(local) = PolicyServer::start("ok", &[]).await else { return };
    // A runs the cells; B, on the same database, holds the agent.
    let a = TestServer::start_with(|c| {
        c.sim_cells = 2;
        c.worker_heartbeat_ms = 1000;
        c.trial_lease_ms = 10_000;
    })
    .await;
    let database = a.config.storage.database.clone();
    let b = TestServer::start_with(move |c| c.storage.database = database).await;
    let user = a.create_user("two-servers@example.org", Role::Researcher).await;
    let token = a.token_for(&user).await;
    let mut manifest = twin("ws://unused");
    manifest.remote.url = None;
    manifest.remote.agent = true;
    let res = post(&a, &token, "/api/v1/submissions", form("agent on B", portal_policy::package::write_remote(&manifest))).await;
    assert_eq!(res.status(), StatusCode::CREATED);
    let sub: SubmissionCreated = res.json().await.unwrap();
    let _agent = Agent::start(&b, &token, sub.id, &["--forward", &local.url()]).await.expect("the kit's Python");
    until("the agent's check on B", Duration::from_secs(60), async || status(&a, &token, sub.id).await.paused.is_none()).await;
    assert_eq!(a.store().submission(sub.id).await.unwrap().unwrap().agent_via.as_deref(), Some(b.url("").trim_end_matches('/')));
    until("two trials on A's cell through B", Duration::from_secs(180), async || counted(&a, &token, sub.id).await >= 2).await;
    let s = status(&a, &token, sub.id).await;
    let finished = s.trials.iter().filter(|t| t.state == "finished").count();
    assert!(finished >= 2, "{:?}", s.trials.iter().map(|t| (&t.state, &t.cause_detail)).collect::<Vec<_>>());
    let cancelled = a.api(&token).post(a.url(&format!("/api/v1/submissions/{}/cancel", sub.id))).send().await.unwrap();
    assert_eq!(cancelled.status(), StatusCode::OK);
    b.stop().await;
    a.stop().await;
}

#[tokio::test]
async fn a_session_answers_the_servers_keepalive_pings_while_the_cell_waits() {
    // websockets' own keepalive, every 0.2 s with 0.2 s to answer (openpi's is 20 s and 20 s):
    // a client that did not read its socket while the scene resets would be dropped.
    let Some(server) = PolicyServer::start("ok", &["--ping-interval", "0.2"]).await else { return };
    let m = twin(&server.url());
    let options = portal_remote::remote::Options {
        api_key: None,
        allow_private: true,
        limits: portal_remote::Limits::default(),
        query_timeout: Duration::from_secs(5),
    };
    let mut session = portal_remote::remote::open(&server.url(), &options).await.expect("connected");
    let rgb = vec![100u8; 64 * 64 * 3];
    let frames = [portal_policy::Frame { camera: "front", rgb: &rgb, width: 64, height: 64 }];
    let obs = portal_policy::Observation { frames: &frames, joints: [0.2; 7], gripper: 1.0 };
    for _ in 0..2 {
        // Idle for ten keepalive rounds, then a query on the same connection.
        tokio::time::sleep(Duration::from_secs(2)).await;
        let reply =
            session.infer(portal_remote::observation::encode(&m, &obs).unwrap(), Duration::from_secs(5)).await.expect("still connected");
        let decoded = portal_remote::observation::decode(&m, &reply.value).unwrap();
        assert!((decoded.actions[0][0] - 0.2).abs() < 1e-6, "{:?}", decoded.actions[0]);
    }
    session.close().await;
}
