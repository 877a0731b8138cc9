//! The scheduler with cells that speak the real worker protocol over real WebSockets but
//! finish trials at once (so ordering, leases and races are tested quickly): fair share, a
//! worker lost mid-trial, cancellation, and two servers sharing one database.

use std::collections::{BTreeMap, HashSet};
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use portal_protocol::Role;
use portal_protocol::api::{SubmissionCreated, SubmissionStatus};
use portal_protocol::worker::{self, ServerMessage, TrialReport, WorkerMessage};
use reqwest::multipart::{Form, Part};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

use portal_recording::metadata as keys;

use crate::harness::*;

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A robot cell that answers every trial immediately with a reward of its choosing, after
/// uploading a small recording of it as its evidence (the server believes nothing else).
pub(crate) struct FakeCell {
    ws: Ws,
    seq: u64,
    token: String,
    base: String,
    /// The camera size of its recordings: the default 16 × 12 is too small for a video.
    pub(crate) frame: (u32, u32),
    /// Its cell class, which its recordings name.
    class: String,
    /// What its recordings name as its software: a simulator or a driver, by its sim flag.
    pub(crate) software: portal_protocol::provenance::CellSoftware,
}

#[derive(Clone)]
pub(crate) struct Leased {
    pub trial_id: i64,
    pub lease_id: String,
    pub submission_id: i64,
    pub conditions: worker::EpisodeConditions,
    /// What its recording names as the policy: the package's SHA-256 or `builtin:<controller>`.
    pub policy: String,
    pub grid_version: u32,
}

impl FakeCell {
    pub(crate) async fn connect(base: &str, token: &str, task: &str) -> FakeCell {
        Self::connect_as(base, token, task, "panda-sim", true).await
    }

    /// A cell announcing its own robot type and sim flag (its cell class).
    pub(crate) async fn connect_as(base: &str, token: &str, task: &str, robot_type: &str, sim: bool) -> FakeCell {
        let mut req = format!("{}/api/v1/worker", base.replace("http://", "ws://")).into_client_request().unwrap();
        req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
        req.headers_mut().insert("sec-websocket-protocol", worker::SUBPROTOCOL.parse().unwrap());
        let (mut ws, _) = tokio_tungstenite::connect_async_with_config(req, None, true).await.unwrap();
        let hello = WorkerMessage::Hello {
            protocol: worker::VERSION,
            robot_type: robot_type.into(),
            tasks: vec![task.into()],
            cameras: vec!["front".into()],
            sim,
            agent: "fake-cell".into(),
        };
        ws.send(Message::text(hello.encode())).await.unwrap();
        let class = portal_protocol::CellClass::of(robot_type, sim).unwrap().to_string();
        use portal_protocol::provenance::CellSoftware;
        let software = if sim {
            CellSoftware::Simulator { name: "fake-sim".into(), version: "0.0.1".into(), fingerprint: format!("sha256:{}", "f".repeat(64)) }
        } else {
            CellSoftware::Driver { name: "fake-driver".into(), version: "0.0.1".into(), calibration: "undeclared".into() }
        };
        let mut cell = FakeCell { ws, seq: 0, token: token.into(), base: base.into(), frame: (16, 12), class, software };
        assert!(matches!(cell.next().await, Some(ServerMessage::Welcome { .. })));
        cell.heartbeat(false).await;
        cell
    }

    pub(crate) async fn heartbeat(&mut self, busy: bool) {
        self.seq += 1;
        let _ = self.ws.send(Message::text(WorkerMessage::Heartbeat { seq: self.seq, busy }.encode())).await;
    }

    /// The next server message within a second, heartbeating meanwhile.
    async fn next(&mut self) -> Option<ServerMessage> {
        match tokio::time::timeout(Duration::from_millis(1000), self.ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => Some(ServerMessage::decode(&t).unwrap()),
            Ok(_) => None,
            Err(_) => {
                self.heartbeat(false).await;
                None
            }
        }
    }

    pub(crate) async fn next_trial(&mut self, within: Duration) -> Option<Leased> {
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if let Some(ServerMessage::RunTrial { trial_id, lease_id, submission_id, conditions, policy, grid_version }) = self.next().await
            {
                let policy = match policy {
                    worker::TrialPolicy::Package { sha256, .. } | worker::TrialPolicy::Remote { sha256, .. } => sha256,
                    worker::TrialPolicy::Builtin { controller } => format!("builtin:{}", controller.as_str()),
                };
                self.heartbeat(true).await;
                return Some(Leased { trial_id, lease_id, submission_id, conditions, policy, grid_version });
            }
        }
        None
    }

    /// The next result acknowledgement within `within`: (trial, lease).
    pub(crate) async fn next_ack(&mut self, within: Duration) -> Option<(i64, String)> {
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if let Some(ServerMessage::ResultAck { trial_id, lease_id }) = self.next().await {
                return Some((trial_id, lease_id));
            }
        }
        None
    }

    pub(crate) async fn finish(&mut self, leased: &Leased, reward: f32) {
        let report = TrialReport::Finished {
            episode_id: uuid::Uuid::new_v4().to_string(),
            reward_g: Some(reward),
            success: Some(reward > 20.0),
            duration_ms: 15_000,
            inference_ms: Some(1.5),
            stop: None,
        };
        self.report(leased, report).await;
    }

    /// Reports the result, uploading the recording it names first: one that says what the
    /// report says (reward, success, why it stopped), as a real cell's does.
    pub(crate) async fn report(&mut self, leased: &Leased, report: TrialReport) {
        match &report {
            TrialReport::Finished { episode_id, reward_g, success, stop, .. } => {
                let cause = stop.as_ref().map(|s| s.cause.to_string()).unwrap_or_default();
                let success = success.map(|s| s.to_string()).unwrap_or_default();
                self.upload_recording_with(leased, episode_id, *reward_g, &[("stop_cause", &cause), ("success", &success)]).await;
            }
            TrialReport::PolicyFailed { episode_id: Some(id), cause, .. } => {
                let cause = cause.unwrap_or(worker::TrialCause::PolicyError).to_string();
                self.upload_recording_with(leased, id, Some(0.0), &[("stop_cause", &cause), ("success", "false")]).await;
            }
            _ => {}
        }
        self.report_only(leased, report).await;
    }

    /// Reports without uploading anything.
    pub(crate) async fn report_only(&mut self, leased: &Leased, report: TrialReport) {
        let msg = WorkerMessage::TrialResult { trial_id: leased.trial_id, lease_id: leased.lease_id.clone(), report };
        self.ws.send(Message::text(msg.encode())).await.unwrap();
        self.heartbeat(false).await;
    }
}

impl FakeCell {
    /// A recording of `leased` under its conditions, with the trial in its metadata, uploaded
    /// as this robot. Best effort: a trial this cell holds no lease on may be refused.
    pub(crate) async fn upload_recording(&self, leased: &Leased, id: &str, reward: Option<f32>) {
        self.upload_recording_with(leased, id, reward, &[]).await;
    }

    pub(crate) async fn upload_recording_with(
        &self,
        leased: &Leased,
        id: &str,
        reward: Option<f32>,
        overrides: &[(&str, &str)],
    ) -> reqwest::StatusCode {
        let c = &leased.conditions;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.mcap");
        let (seed, trial, sub) = (c.seed.to_string(), leased.trial_id.to_string(), leased.submission_id.to_string());
        let grid = leased.grid_version.to_string();
        let reward = reward.map(|r| r.to_string()).unwrap_or_default();
        let success = if reward.parse::<f32>().is_ok_and(|r| r > 20.0) { "true" } else { "false" };
        let mut meta: Vec<(&str, &str)> = vec![
            ("target", &c.target),
            ("material", &c.material),
            ("location", &c.location),
            ("seed", &seed),
            ("source", "policy"),
            ("actor", "fake-cell policy"),
            ("reward_g", &reward),
            ("success", success),
            ("trial_id", &trial),
            ("submission_id", &sub),
            ("policy", &leased.policy),
            ("cell_class", &self.class),
            ("grid_version", &grid),
        ];
        let produced: Vec<(&str, String)> = keys::software(&self.software)
            .into_iter()
            .chain(keys::worker_build(&portal_protocol::build::Build { version: "0.0.1".into(), commit: "fake".into() }))
            .collect();
        meta.extend(produced.iter().map(|(k, v)| (*k, v.as_str())));
        meta.extend_from_slice(overrides);
        crate::episodes::synthetic_recording_sized(&path, &c.task, 3, &meta, self.frame);
        let body = std::fs::read(&path).unwrap();
        let res = reqwest::Client::new()
            .put(format!("{}/api/v1/worker/episodes/{id}", self.base))
            .bearer_auth(&self.token)
            .header(worker::SHA256_HEADER, crate::episodes::sha256_hex(&body))
            .body(body)
            .send()
            .await
            .unwrap();
        res.status()
    }
}

/// The trial once it is finished (within 10 s).
async fn finished_trial(t: &TestServer, id: i64) -> portal_store::Trial {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let trial = t.store().trial(id).await.unwrap().unwrap();
        if trial.state == portal_protocol::TrialState::Finished {
            return trial;
        }
        assert!(Instant::now() < deadline, "trial {id} did not finish: {trial:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

pub(crate) fn valid_package(task: portal_protocol::Task) -> Vec<u8> {
    let model = std::fs::read(format!("{}/../../tests/fixtures/policies/valid.onnx", env!("CARGO_MANIFEST_DIR"))).unwrap();
    portal_policy::package::write(&portal_policy::Manifest::example(task), &model)
}

pub(crate) async fn submit(t: &TestServer, token: &str, name: &str) -> i64 {
    let form = Form::new()
        .text("task", "scooping")
        .text("name", name.to_owned())
        // One package, several entries on purpose.
        .text("allow_duplicate", "true")
        .part("package", Part::bytes(valid_package(portal_protocol::Task::Scooping)).file_name("p.tar"));
    let res = t.api(token).post(t.url("/api/v1/submissions")).multipart(form).send().await.unwrap();
    assert_eq!(res.status(), reqwest::StatusCode::CREATED);
    res.json::<SubmissionCreated>().await.unwrap().id
}

pub(crate) async fn status(t: &TestServer, token: &str, id: i64) -> SubmissionStatus {
    t.api(token).get(t.url(&format!("/api/v1/submissions/{id}"))).send().await.unwrap().json().await.unwrap()
}

/// The submission's status once it is finished (within 10 s): the last result a cell sent
/// may still be on its way in.
async fn finished_status(t: &TestServer, token: &str, id: i64) -> SubmissionStatus {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let s = status(t, token, id).await;
        if s.state == "finished" {
            return s;
        }
        assert!(Instant::now() < deadline, "submission {id} is still {}", s.state);
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A result recorded straight on the store, for trials leased without a cell.
pub(crate) fn direct_finish() -> portal_store::TrialOutcome {
    portal_store::TrialOutcome::Finished {
        reward_g: Some(1.0),
        success: Some(false),
        duration_ms: 1,
        inference_ms: None,
        episode_id: None,
        stop: None,
    }
}

pub(crate) fn quick(c: &mut portal::Config) {
    c.worker_heartbeat_ms = 500;
    c.trial_lease_ms = 1500;
    c.concurrent_submissions = 10;
}

#[tokio::test]
async fn one_users_burst_does_not_starve_anothers_first_submission() {
    let t = TestServer::start_with(quick).await;
    let (a, b) = (t.create_user("a@example.org", Role::Researcher).await, t.create_user("b@example.org", Role::Researcher).await);
    let (at, bt) = (t.token_for(&a).await, t.token_for(&b).await);
    let mut a_subs = Vec::new();
    for n in 0..5 {
        a_subs.push(submit(&t, &at, &format!("a{n}")).await);
    }
    let b_sub = submit(&t, &bt, "b0").await;
    // Fair share: B's first trial goes right after A's first, whatever A queued behind it.
    let s = status(&t, &bt, b_sub).await;
    assert_eq!(s.queue_position, Some(1));
    assert_eq!(status(&t, &at, a_subs[0]).await.queue_position, Some(0));
    // A's and B's trials alternate; A's second submission starts after both first ones.
    assert_eq!(status(&t, &at, a_subs[1]).await.queue_position, Some(72));
    // No cell can run them yet: no time is made up.
    assert_eq!(s.estimated_start, None);
    assert!(s.queue_note.as_deref().unwrap_or("").contains("no panda-sim cell for scooping can run it now"), "{:?}", s.queue_note);

    let (_, token) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &token, "scooping").await;
    // Status readers share a board's queue (with the robots it counted) for up to a second.
    let connected = Instant::now();
    let mut s = status(&t, &bt, b_sub).await;
    while s.estimated_start.is_none() && connected.elapsed() < Duration::from_secs(2) {
        tokio::time::sleep(Duration::from_millis(100)).await;
        s = status(&t, &bt, b_sub).await;
    }
    assert!(s.estimated_start.is_some() && s.queue_note.is_none(), "{s:?}");
    assert!(connected.elapsed() < Duration::from_millis(1500), "the new cell counted only after {:?}", connected.elapsed());
    let mut order = Vec::new();
    while order.len() < 6 {
        let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
        order.push(leased.submission_id);
        cell.finish(&leased, 30.0).await;
    }
    let b_first = order.iter().position(|s| *s == b_sub).expect("B ran within the first six trials");
    let a_second = order.iter().position(|s| *s == a_subs[1]);
    assert!(a_second.is_none_or(|a2| b_first < a2), "order: {order:?}");
    assert_eq!(order[0], a_subs[0], "the oldest submission goes first: {order:?}");
    assert_eq!(b_first, 1, "then the user who has had nothing: {order:?}");

    // An admin's priority override jumps the queue (from the next lease on: one is already
    // on its way to the cell).
    let in_flight = cell.next_trial(Duration::from_secs(10)).await.unwrap();
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    t.store().set_submission_priority(a_subs[4], 10, portal_store::AuditActor::user(admin.id)).await.unwrap();
    cell.finish(&in_flight, 30.0).await;
    let leased = cell.next_trial(Duration::from_secs(10)).await.unwrap();
    assert_eq!(leased.submission_id, a_subs[4]);
    t.stop().await;
}

#[tokio::test]
async fn predicted_queue_order_is_the_order_trials_start() {
    use portal::evaluation::scheduler::USAGE_WINDOW_MS;
    let cell_class = portal_protocol::CellClass::sim_default();
    let t = TestServer::start_with(quick).await;
    let [a, b, c] = [
        t.create_user("a@example.org", Role::Researcher).await,
        t.create_user("b@example.org", Role::Researcher).await,
        t.create_user("c@example.org", Role::Researcher).await,
    ];
    let (at, bt, ct) = (t.token_for(&a).await, t.token_for(&b).await, t.token_for(&c).await);
    let (robot_id, token) = t.register_robot("cell", &["scooping"]).await;
    // Usage in the window before the queue forms: C ran 3 trials, B 1, A none (leased and
    // finished straight on the store while no cell is connected).
    let run_direct = |n: usize| {
        let cell_class = cell_class.clone();
        let store = t.store();
        async move {
            let mut ran = Vec::new();
            for _ in 0..n {
                let now = portal_store::now_millis();
                let leased = store
                    .lease_trial(
                        robot_id,
                        &cell_class,
                        &[portal_protocol::Task::Scooping],
                        "direct",
                        portal_store::LeaseTerms { now, lease_ms: 60_000, usage_window_ms: USAGE_WINDOW_MS },
                    )
                    .await
                    .unwrap()
                    .expect("a queued trial");
                let done = direct_finish();
                assert!(store.finish_trial(leased.robot_id.unwrap(), leased.id, "direct", done, None, 3, now).await.unwrap());
                ran.push(leased.submission_id);
            }
            ran
        }
    };
    let c1 = submit(&t, &ct, "c1").await;
    assert_eq!(run_direct(3).await, [c1; 3]);
    let b1 = submit(&t, &bt, "b1").await;
    assert_eq!(run_direct(1).await, [b1], "B has used less than C");
    let a1 = submit(&t, &at, "a1").await;
    let c2 = submit(&t, &ct, "c2").await;

    let snapshot = t.store().queue("scooping", &cell_class, portal_store::now_millis(), USAGE_WINDOW_MS).await.unwrap();
    assert_eq!(snapshot.usage.get(&c.id), Some(&3));
    let predicted = portal_store::queue::lease_order(&snapshot.queued, &snapshot.usage);
    assert_eq!(predicted.len(), 36 * 4 - 4);
    let sub_of: std::collections::HashMap<i64, i64> = snapshot.queued.iter().map(|q| (q.trial_id, q.submission_id)).collect();
    // What each submitter is told is where its next trial stands in that order.
    for (sub, tok) in [(a1, &at), (b1, &bt), (c1, &ct), (c2, &ct)] {
        let first = predicted.iter().position(|id| sub_of[id] == sub).unwrap() as i64;
        assert_eq!(status(&t, tok, sub).await.queue_position, Some(first), "submission {sub}");
    }
    assert_eq!(sub_of[&predicted[0]], a1, "A has used the cells least");

    // The scheduler starts trials in exactly the predicted order.
    let mut cell = FakeCell::connect(&t.base, &token, "scooping").await;
    let mut started = Vec::new();
    while started.len() < 24 {
        let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
        started.push(leased.trial_id);
        cell.finish(&leased, 30.0).await;
    }
    assert_eq!(started, predicted[..24], "submissions: {:?}", started.iter().map(|id| sub_of[id]).collect::<Vec<_>>());
    t.stop().await;
}

#[tokio::test]
async fn a_lost_workers_trial_is_requeued_and_completed_once() {
    let t = TestServer::start_with(quick).await;
    let user = t.create_user("r@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let id = submit(&t, &token, "s").await;
    let (_, t1) = t.register_robot("cell-1", &["scooping"]).await;
    let (_, t2) = t.register_robot("cell-2", &["scooping"]).await;
    let mut lost = FakeCell::connect(&t.base, &t1, "scooping").await;
    let taken = lost.next_trial(Duration::from_secs(10)).await.expect("a trial for the first cell");
    drop(lost); // the worker dies mid-trial

    let mut cell = FakeCell::connect(&t.base, &t2, "scooping").await;
    let mut done: BTreeMap<i64, usize> = BTreeMap::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    while done.len() < 36 {
        assert!(Instant::now() < deadline, "only {} trials done", done.len());
        if let Some(leased) = cell.next_trial(Duration::from_secs(1)).await {
            *done.entry(leased.trial_id).or_default() += 1;
            cell.finish(&leased, 25.0).await;
        }
    }
    assert!(done.values().all(|n| *n == 1), "each trial ran once on the healthy cell: {done:?}");
    // The re-queued trial is often the last one.
    let s = finished_status(&t, &token, id).await;
    let retried = s.trials.iter().find(|tr| tr.id == taken.trial_id).unwrap();
    assert_eq!((retried.state.as_str(), retried.attempts, retried.reward_g), ("finished", 2, Some(25.0)));

    // A late answer under the lost lease changes nothing.
    let mut back = FakeCell::connect(&t.base, &t1, "scooping").await;
    back.finish(&taken, 99.0).await;
    // The portal acknowledges it once it has decided (here: ignored, the lease is gone).
    assert_eq!(back.next_ack(Duration::from_secs(10)).await, Some((taken.trial_id, taken.lease_id.clone())), "the late result was decided");
    let s = status(&t, &token, id).await;
    assert_eq!(s.state, "finished");
    assert_eq!(s.trials.iter().find(|tr| tr.id == taken.trial_id).unwrap().reward_g, Some(25.0));
    drop(back.token);
    t.stop().await;
}

#[tokio::test]
async fn cancelling_a_running_submission_stops_its_trial_on_the_cell() {
    let t = TestServer::start_with(quick).await;
    let user = t.create_user("r@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let id = submit(&t, &token, "s").await;
    let (_, robot) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &robot, "scooping").await;
    let leased = cell.next_trial(Duration::from_secs(10)).await.unwrap();
    assert_eq!(status(&t, &token, id).await.state, "running");
    let res = t.api(&token).post(t.url(&format!("/api/v1/submissions/{id}/cancel"))).send().await.unwrap();
    assert_eq!(res.status(), reqwest::StatusCode::OK);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(ServerMessage::CancelTrial { trial_id }) = cell.next().await {
            assert_eq!(trial_id, leased.trial_id);
            break;
        }
        assert!(Instant::now() < deadline, "no cancel_trial reached the cell");
    }
    assert!(cell.next_trial(Duration::from_secs(2)).await.is_none(), "nothing more is dispatched");
    assert!(status(&t, &token, id).await.trials.iter().all(|t| t.state == "cancelled"));
    t.stop().await;
}

#[tokio::test]
async fn two_servers_on_one_database_never_run_a_trial_twice() {
    // Leases long enough that a loaded machine never lets one expire: this test is about races
    // between servers, not about expiry.
    let steady = |c: &mut portal::Config| {
        quick(c);
        c.trial_lease_ms = 20_000;
    };
    let a = TestServer::start_with(steady).await;
    let db = a.config.storage.database.clone();
    let b = TestServer::start_with(|c| {
        steady(c);
        c.storage.database = db;
    })
    .await;
    let user = a.create_user("r@example.org", Role::Researcher).await;
    let token = a.token_for(&user).await;
    let id = submit(&a, &token, "s").await;
    let mut cells = Vec::new();
    for (i, server) in [&a, &b, &a, &b, &a, &b].iter().enumerate() {
        let (_, robot) = a.register_robot(&format!("cell-{i}"), &["scooping"]).await;
        cells.push(FakeCell::connect(&server.base, &robot, "scooping").await);
    }
    // All cells work at once; each keeps what it was given.
    let runs = futures::future::join_all(cells.into_iter().map(|mut cell| async move {
        let mut got = Vec::new();
        while let Some(leased) = cell.next_trial(Duration::from_secs(4)).await {
            got.push(leased.trial_id);
            cell.finish(&leased, 21.0).await;
        }
        got
    }))
    .await;
    let all: Vec<i64> = runs.iter().flatten().copied().collect();
    let unique: HashSet<i64> = all.iter().copied().collect();
    assert_eq!(all.len(), 36, "{runs:?}");
    assert_eq!(unique.len(), 36, "no trial ran twice: {runs:?}");
    assert!(runs.iter().filter(|r| !r.is_empty()).count() >= 2, "both servers dispatched: {runs:?}");
    assert_eq!(status(&a, &token, id).await.state, "finished");
    b.stop().await;
    a.stop().await;
}

#[tokio::test]
async fn admins_see_the_queue_and_grid_and_requeue_a_trial() {
    let t = TestServer::start_with(quick).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let user = t.create_user("r@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let id = submit(&t, &token, "queued <one>").await;
    let browser = t.session_for(&admin).await;
    let (status_code, grid) = browser.get_text("/admin/grid").await;
    assert_eq!(status_code, reqwest::StatusCode::OK);
    assert!(grid.contains("pasta") && grid.contains("back-centre") && grid.contains("test"));
    let (_, queue) = browser.get_text("/admin/queue").await;
    assert!(
        queue.contains("queued &#60;one&#62;") && queue.contains("r@example.org") && queue.contains("0 of 36 trials done"),
        "escaped and listed: {queue}"
    );
    // The queue lists active submissions by default, filters, and pages older ones.
    let done = submit(&t, &token, "cancelled one").await;
    assert_eq!(t.api(&token).post(t.url(&format!("/api/v1/submissions/{done}/cancel"))).send().await.unwrap().status(), 200);
    let (_, active) = browser.get_text("/admin/queue").await;
    assert!(active.contains(&format!("id=\"submission-{id}\"")) && !active.contains(&format!("id=\"submission-{done}\"")));
    let (_, all) = browser.get_text("/admin/queue?show=all").await;
    assert!(all.contains(&format!("id=\"submission-{done}\"")));
    let (_, pouring) = browser.get_text("/admin/queue?show=all&task=pouring").await;
    assert!(!pouring.contains(&format!("id=\"submission-{id}\"")), "task filter");
    let (_, nobody) = browser.get_text("/admin/queue?owner=nobody%40example.org").await;
    assert!(nobody.contains("id=\"queue-empty\""), "an unknown owner matches nothing");
    let (_, theirs) = browser.get_text("/admin/queue?owner=R%40Example.org").await;
    assert!(theirs.contains(&format!("id=\"submission-{id}\"")), "owner filter, any case");
    assert_eq!(browser.get("/admin/queue?task=juggling").await.status(), reqwest::StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(browser.get("/admin/queue?show=everything").await.status(), reqwest::StatusCode::BAD_REQUEST);
    for i in 0..26 {
        let new = portal_store::NewSubmission { name: format!("old {i}"), baseline: None, ..baseline_submission(admin.id, "zero") };
        let old = t.store().create_submission(new, None, portal_store::now_millis()).await.unwrap();
        t.store().cancel_submission(old.id, portal_store::AuditActor::CLI).await.unwrap();
    }
    let (_, first_page) = browser.get_text("/admin/queue?show=all").await;
    assert_eq!(first_page.matches("class=\"queue-entry\"").count(), 25);
    let older = first_page
        .split("rel=\"next\"")
        .next()
        .unwrap()
        .rsplit("href=\"")
        .next()
        .unwrap()
        .split('"')
        .next()
        .unwrap()
        .replace("&#38;", "&")
        .replace("&amp;", "&");
    let (_, second_page) = browser.get_text(&older).await;
    assert!(
        second_page.contains(&format!("id=\"submission-{id}\"")) && second_page.contains(&format!("id=\"submission-{done}\"")),
        "{older}"
    );
    assert!(!second_page.contains("old 25"), "no row on both pages");

    let res = browser.submit("/admin/queue", &format!("/admin/queue/{id}/priority"), &[("priority", "5")]).await;
    assert_eq!(res.status(), reqwest::StatusCode::SEE_OTHER);
    assert_eq!(t.store().submission(id).await.unwrap().unwrap().priority, 5);
    let res = browser.submit("/admin/queue", &format!("/admin/queue/{id}/priority"), &[("priority", "1000")]).await;
    assert_eq!(res.status(), reqwest::StatusCode::UNPROCESSABLE_ENTITY);

    let (_, robot) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &robot, "scooping").await;
    let first = cell.next_trial(Duration::from_secs(10)).await.unwrap();
    cell.finish(&first, 10.0).await;
    let second = cell.next_trial(Duration::from_secs(10)).await.unwrap();
    // Re-queueing the finished first trial asks first, naming the result it overwrites; it is
    // leased again after the one in flight only once confirmed.
    let requeue = format!("/admin/trials/{}/requeue", first.trial_id);
    let res = browser.submit("/admin/queue", &requeue, &[]).await;
    assert_eq!(res.status(), reqwest::StatusCode::OK);
    let ask = res.text().await.unwrap();
    assert!(ask.contains("id=\"requeue-loses\"") && ask.contains("10.0 g") && ask.contains("name=\"confirm\" value=\"yes\""), "{ask}");
    assert_eq!(t.store().trial(first.trial_id).await.unwrap().unwrap().state, portal_protocol::TrialState::Finished, "nothing changed yet");
    let res = browser.submit("/admin/queue", &requeue, &[("confirm", "yes")]).await;
    assert_eq!(res.status(), reqwest::StatusCode::SEE_OTHER);
    cell.finish(&second, 10.0).await;
    let again = cell.next_trial(Duration::from_secs(10)).await.unwrap();
    assert_eq!(again.trial_id, first.trial_id);
    let audit: Vec<String> = t.store().audit_log(10).await.unwrap().into_iter().map(|e| e.action).collect();
    assert!(audit.contains(&"trial.requeue".to_owned()) && audit.contains(&"submission.priority".to_owned()), "{audit:?}");
    // The dashboard: what waits and since when, what runs, the robots and the recent uploads.
    let (_, home) = browser.get_text("/admin").await;
    let stat = |id: &str| home.split(&format!("id=\"{id}\"><span class=\"n\">")).nth(1).unwrap().split('<').next().unwrap().to_owned();
    assert_eq!(stat("stat-running"), "1", "the re-queued trial runs");
    assert_eq!(stat("stat-queued"), "34");
    assert!(home.contains("oldest since"), "when the oldest waiting submission arrived");
    let uploads = home.split("id=\"recent-uploads\"").nth(1).unwrap();
    assert!(uploads.contains("old 25") && uploads.contains("old 18") && !uploads.contains("old 17"), "the 8 newest uploads");
    assert!(home.split("id=\"dashboard-robots\"").nth(1).unwrap().contains(">cell</a>"));
    t.stop().await;
}

#[tokio::test]
async fn an_evaluation_resumes_after_a_server_restart() {
    let mut t = TestServer::start_with(quick).await;
    let user = t.create_user("r@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let id = submit(&t, &token, "s").await;
    let (_, robot) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &robot, "scooping").await;
    for _ in 0..5 {
        let leased = cell.next_trial(Duration::from_secs(10)).await.unwrap();
        cell.finish(&leased, 30.0).await;
    }
    t.stop_server().await;
    t.start_again().await;
    let mut cell = FakeCell::connect(&t.base, &robot, "scooping").await;
    let mut ran = 5;
    let mut ids = Vec::new();
    while let Some(leased) = cell.next_trial(Duration::from_secs(5)).await {
        ids.push(leased.trial_id);
        cell.finish(&leased, 30.0).await;
        ran += 1;
    }
    let s = status(&t, &token, id).await;
    assert_eq!(s.state, "finished");
    assert!(s.trials.iter().all(|t| t.state == "finished" && t.attempts <= 2), "{:?}", s.trials);
    // A result the old server had not recorded when it stopped is run again; nothing else is.
    assert!((36..=37).contains(&ran), "{ran} runs: {ids:?}");
    assert_eq!(ids.iter().collect::<HashSet<_>>().len(), ids.len(), "{ids:?}");
    t.stop().await;
}

#[tokio::test]
async fn failing_on_purpose_never_raises_a_score() {
    use portal_protocol::worker::{Stop, TrialCause};
    let t = TestServer::start_with(quick).await;
    let user = t.create_user("crash@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let honest = submit(&t, &token, "honest").await;
    let crasher = submit(&t, &token, "crashes on its worst trials").await;
    let (_, cell_token) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &cell_token, "scooping").await;
    let reward = |p: i64| 10.0 + p as f32;
    let mut done = 0;
    while done < 72 {
        let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
        done += 1;
        let p = t.store().trial(leased.trial_id).await.unwrap().unwrap().position;
        if leased.submission_id == crasher && p < 6 {
            // Its six worst conditions: three inference failures and three collisions, which
            // are no success whatever they measured.
            let report = if p < 3 {
                let episode_id = Some(uuid::Uuid::new_v4().to_string());
                TrialReport::PolicyFailed { error: "inference returned NaN".into(), episode_id, cause: None, loading: false }
            } else {
                TrialReport::Finished {
                    episode_id: uuid::Uuid::new_v4().to_string(),
                    reward_g: Some(reward(p)),
                    success: Some(false),
                    duration_ms: 4_000,
                    inference_ms: Some(1.0),
                    stop: Some(Stop { cause: TrialCause::Collision, detail: "the tool went 40 mm into the table at 4.0 s".into() }),
                }
            };
            cell.report(&leased, report).await;
        } else {
            cell.finish(&leased, reward(p)).await;
        }
    }
    let (h, c) = (finished_status(&t, &token, honest).await, finished_status(&t, &token, crasher).await);
    assert_eq!(c.results.all.trials, 36, "every trial counts, the failed ones included");
    assert!(c.results.all.reward_mean.unwrap() <= h.results.all.reward_mean.unwrap());
    assert!(c.results.all.success_rate.unwrap() <= h.results.all.success_rate.unwrap());
    let by_position = |s: &SubmissionStatus, p: i64| s.trials.iter().find(|tr| tr.position == p).unwrap().clone();
    let failed = by_position(&c, 1);
    assert_eq!((failed.state.as_str(), failed.cause, failed.reward_g), ("failed", Some(TrialCause::PolicyError), Some(0.0)));
    let hit = by_position(&c, 4);
    assert_eq!(
        (hit.state.as_str(), hit.cause, hit.success, hit.reward_g),
        ("finished", Some(TrialCause::Collision), Some(false), Some(reward(4) as f64))
    );
    let detail = hit.cause_detail.unwrap();
    assert!(detail.contains("into the table"));
    // On the page the detail is written out, not a tooltip a phone cannot show.
    let (_, page) = t.session_for(&user).await.get_text(&format!("/submissions/{crasher}")).await;
    let escaped = detail.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&#34;").replace('\'', "&#39;");
    assert!(page.contains(&format!("<div class=\"muted trial-cause-detail\">{escaped}</div>")), "{detail}");
    assert_eq!((by_position(&c, 10).cause, by_position(&h, 4).cause), (None, None), "trials that ran to their end have no cause");
    // The JSON spells it for clients.
    let raw: serde_json::Value =
        t.api(&token).get(t.url(&format!("/api/v1/submissions/{crasher}"))).send().await.unwrap().json().await.unwrap();
    let raw_trials = raw["trials"].as_array().unwrap();
    assert!(raw_trials.iter().any(|tr| tr["cause"] == "collision") && raw_trials.iter().any(|tr| tr["cause"] == "policy_error"));
    t.stop().await;
}

#[tokio::test]
async fn busy_heartbeats_renew_a_lease_and_silence_loses_it() {
    let t = TestServer::start_with(quick).await;
    let user = t.create_user("long@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let id = submit(&t, &token, "slow trials").await;
    let (robot_id, cell_token) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &cell_token, "scooping").await;
    let lease_ms = t.config.trial_lease_ms;

    // A trial that takes three lease periods, with busy heartbeats, keeps its lease.
    let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
    let first_expiry = t.store().trial(leased.trial_id).await.unwrap().unwrap().lease_expires_at.unwrap();
    let until = Instant::now() + Duration::from_millis(3 * lease_ms);
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(300)).await;
        cell.heartbeat(true).await;
    }
    let held = t.store().trial(leased.trial_id).await.unwrap().unwrap();
    assert_eq!((held.state.as_str(), held.robot_id, held.attempts), ("running", Some(robot_id), 1), "still leased to the cell");
    assert!(held.lease_expires_at.unwrap() > first_expiry + 2 * lease_ms as i64 - 500, "the heartbeats moved the expiry on");
    cell.finish(&leased, 30.0).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let done = t.store().trial(leased.trial_id).await.unwrap().unwrap();
    assert_eq!((done.state.as_str(), done.attempts, done.reward_g), ("finished", 1, Some(30.0)));

    // A cell that stops heartbeating (a hung worker) loses the lease: the trial is queued
    // again for the next healthy cell.
    let leased = cell.next_trial(Duration::from_secs(10)).await.expect("another trial");
    let deadline = Instant::now() + Duration::from_millis(lease_ms + 5000);
    loop {
        let lost = t.store().trial(leased.trial_id).await.unwrap().unwrap();
        if lost.state == portal_protocol::TrialState::Queued {
            assert_eq!((lost.attempts, lost.robot_id, lost.lease_id), (1, None, None));
            break;
        }
        assert!(Instant::now() < deadline, "the silent cell kept its lease: {lost:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(status(&t, &token, id).await.state, "running");
    t.stop().await;
}

#[tokio::test]
async fn a_result_for_another_robots_lease_is_refused_and_recorded() {
    let t = TestServer::start_with(quick).await;
    let user = t.create_user("forged@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    submit(&t, &token, "one").await;
    let (_, a_token) = t.register_robot("cell-a", &["scooping"]).await;
    let mut a = FakeCell::connect(&t.base, &a_token, "scooping").await;
    let leased = a.next_trial(Duration::from_secs(10)).await.expect("a trial");
    // Another cell presents a's lease (a forged or crossed report).
    let (b_id, b_token) = t.register_robot("cell-b", &["scooping"]).await;
    let mut b = FakeCell::connect(&t.base, &b_token, "scooping").await;
    b.finish(&leased, 99.0).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    while !t.store().robot_events(b_id, 20).await.unwrap().iter().any(|e| e.kind == "report_refused") {
        assert!(Instant::now() < deadline, "the refusal was never recorded");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let trial = t.store().trial(leased.trial_id).await.unwrap().unwrap();
    assert_eq!((trial.state, trial.reward_g), (portal_protocol::TrialState::Running, None), "nothing changed");
    // The holder's own report is taken.
    a.finish(&leased, 30.0).await;
    assert_eq!(finished_trial(&t, leased.trial_id).await.reward_g, Some(30.0), "the holder's result is recorded");
    t.stop().await;
}

#[tokio::test]
async fn every_decided_result_is_acknowledged_and_one_sent_again_changes_nothing() {
    let t = TestServer::start_with(quick).await;
    let user = t.create_user("acked@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    submit(&t, &token, "acknowledged").await;
    let (_, robot) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &robot, "scooping").await;
    let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
    let report = TrialReport::Finished {
        episode_id: uuid::Uuid::new_v4().to_string(),
        reward_g: Some(31.0),
        success: Some(true),
        duration_ms: 15_000,
        inference_ms: Some(1.5),
        stop: None,
    };
    cell.report(&leased, report.clone()).await;
    let ack = Some((leased.trial_id, leased.lease_id.clone()));
    assert_eq!(cell.next_ack(Duration::from_secs(10)).await, ack, "a recorded result is acknowledged");
    let recorded = finished_trial(&t, leased.trial_id).await;
    assert_eq!((recorded.reward_g, recorded.attempts), (Some(31.0), 1));
    // The acknowledgement was lost on the way, so the cell sends the same result again (to
    // this server or another): it is acknowledged again and changes nothing.
    cell.report_only(&leased, report).await;
    assert_eq!(cell.next_ack(Duration::from_secs(10)).await, ack, "a result sent again is acknowledged");
    assert_eq!(t.store().trial(leased.trial_id).await.unwrap().unwrap(), recorded, "and changes nothing");
    // A refused result is decided too: the cell must not keep sending it.
    let forged = Leased { lease_id: "not-a-lease".into(), ..leased.clone() };
    cell.report_only(&forged, TrialReport::RobotFault { error: "made up".into() }).await;
    assert_eq!(cell.next_ack(Duration::from_secs(10)).await, Some((leased.trial_id, "not-a-lease".into())));
    assert_eq!(t.store().trial(leased.trial_id).await.unwrap().unwrap(), recorded);
    t.stop().await;
}

#[tokio::test]
async fn a_result_is_believed_only_with_the_recording_this_robot_made_of_that_trial() {
    let t = TestServer::start().await;
    let user = t.create_user("honest@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let id = submit(&t, &token, "checked").await;
    let (a_id, a_token) = t.register_robot("cell-a", &["scooping"]).await;
    let (_, b_token) = t.register_robot("cell-b", &["scooping"]).await;
    let mut a = FakeCell::connect(&t.base, &a_token, "scooping").await;
    let leased = a.next_trial(Duration::from_secs(10)).await.expect("a trial");
    let b = FakeCell::connect(&t.base, &b_token, "scooping").await;
    let claimed = |episode: &str, reward: f32, success: bool, stop: Option<worker::Stop>| TrialReport::Finished {
        episode_id: episode.into(),
        reward_g: Some(reward),
        success: Some(success),
        duration_ms: 15_000,
        inference_ms: Some(1.0),
        stop,
    };
    let finished = |episode: &str, reward: f32| claimed(episode, reward, false, None);
    let other_trial = status(&t, &token, id).await.trials.iter().map(|tr| tr.id).find(|tr| *tr != leased.trial_id).unwrap();
    let (other, seed) = (other_trial.to_string(), (leased.conditions.seed + 1).to_string());
    let new_id = || uuid::Uuid::new_v4().to_string();
    let ok = |s: reqwest::StatusCode| assert!(s.is_success(), "{s}");

    let (unknown, by_b, elsewhere, reseeded, modest) = (new_id(), new_id(), new_id(), new_id(), new_id());
    let (failed, collided, clean) = (new_id(), new_id(), new_id());
    let (impostor, anonymous, real) = (new_id(), new_id(), new_id());
    let (unfingerprinted, mixed, unbuilt, other_grid) = (new_id(), new_id(), new_id(), new_id());
    // Recordings that do not say what moved the cell, say a simulator and a driver at once,
    // name no worker build, or come from another grid.
    ok(a.upload_recording_with(&leased, &unfingerprinted, Some(10.0), &[("physics_fingerprint", "")]).await);
    ok(a.upload_recording_with(&leased, &mixed, Some(10.0), &[("driver", "franka"), ("driver_version", "2"), ("calibration", "x")]).await);
    ok(a.upload_recording_with(&leased, &unbuilt, Some(10.0), &[("worker_commit", "")]).await);
    ok(a.upload_recording_with(&leased, &other_grid, Some(10.0), &[("grid_version", "0")]).await);
    // Recordings of another policy, of none named, and claiming a real cell.
    let another = "0".repeat(64);
    ok(a.upload_recording_with(&leased, &impostor, Some(10.0), &[("policy", &another)]).await);
    ok(a.upload_recording_with(&leased, &anonymous, Some(10.0), &[("policy", "")]).await);
    ok(a.upload_recording_with(&leased, &real, Some(10.0), &[("cell_class", "panda-real")]).await);
    // Another robot's recording, even one that claims the trial.
    ok(b.upload_recording_with(&leased, &by_b, Some(10.0), &[]).await);
    ok(a.upload_recording_with(&leased, &elsewhere, Some(10.0), &[("trial_id", &other)]).await);
    ok(a.upload_recording_with(&leased, &reseeded, Some(10.0), &[("seed", &seed)]).await);
    ok(a.upload_recording_with(&leased, &modest, Some(3.0), &[]).await);
    // Recordings of an episode that ended in the policy's failure, one the cell stopped for a
    // collision, and one that ran to its end without a success.
    ok(a.upload_recording_with(&leased, &failed, Some(0.0), &[("stop_cause", "policy_error"), ("success", "false")]).await);
    ok(a.upload_recording_with(&leased, &collided, Some(10.0), &[("stop_cause", "collision")]).await);
    ok(a.upload_recording_with(&leased, &clean, Some(30.0), &[("success", "false")]).await);
    let collision = || Some(worker::Stop { cause: worker::TrialCause::Collision, detail: "the tool hit the table".into() });
    let policy_failed =
        |episode_id: Option<String>, cause| TrialReport::PolicyFailed { error: "x".into(), episode_id, cause, loading: false };
    let cases: Vec<(&str, TrialReport)> = vec![
        ("is not in the catalogue", finished(&unknown, 10.0)),
        ("uploaded by another robot", finished(&by_b, 10.0)),
        ("not for trial", finished(&elsewhere, 10.0)),
        ("but the trial runs under", finished(&reseeded, 10.0)),
        ("claims 50.000 g but its recording says 3.000", finished(&modest, 50.0)),
        ("names the policy 0000000000", finished(&impostor, 10.0)),
        ("names the policy nothing", finished(&anonymous, 10.0)),
        ("names the cell class panda-real, but the trial's is panda-sim", finished(&real, 10.0)),
        ("does not say which simulator or driver moved the cell", finished(&unfingerprinted, 10.0)),
        ("does not say which simulator or driver moved the cell", finished(&mixed, 10.0)),
        ("does not say which worker build recorded it", finished(&unbuilt, 10.0)),
        ("names the grid version 0, but the trial's is 1", finished(&other_grid, 10.0)),
        ("is not in the catalogue", policy_failed(Some(unknown.clone()), None)),
        // A success its recording does not show, a stop it does not show, a stop it hides.
        ("claims success true but its recording says false", claimed(&clean, 30.0, true, None)),
        ("stopped: collision but its recording says it ran to its end", claimed(&clean, 30.0, false, collision())),
        ("ran to its end but its recording says it stopped: collision", finished(&collided, 10.0)),
        ("ran to its end but its recording says it stopped: policy_error", finished(&failed, 0.0)),
        // A policy failure is taken with its recording only (unless it failed loading).
        ("must name the recording of the episode up to the failure", policy_failed(None, None)),
        (
            "stopped: unstable_physics but its recording says it stopped: policy_error",
            policy_failed(Some(failed.clone()), Some(worker::TrialCause::UnstablePhysics)),
        ),
    ];
    for (n, (says, report)) in cases.into_iter().enumerate() {
        a.report_only(&leased, report).await;
        a.heartbeat(true).await;
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let refused: Vec<_> =
                t.store().robot_events(a_id, 50).await.unwrap().into_iter().filter(|e| e.kind == "report_refused").collect();
            if refused.len() > n {
                assert!(refused[0].detail.contains(says), "case {n}: {}", refused[0].detail);
                assert!(refused[0].detail.contains(&format!("trial {}", leased.trial_id)), "{}", refused[0].detail);
                break;
            }
            assert!(Instant::now() < deadline, "case {n} ({says}) was not refused");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let trial = t.store().trial(leased.trial_id).await.unwrap().unwrap();
        assert_eq!((trial.state.as_str(), trial.reward_g), ("running", None), "case {n} changed nothing");
    }

    // With its own recording, the same result is taken.
    a.finish(&leased, 12.0).await;
    assert_eq!(finished_trial(&t, leased.trial_id).await.reward_g, Some(12.0), "the genuine result is taken");
    // So is a policy's failure with the recording that shows it, and one that failed loading,
    // before its first step, with none.
    for loading in [false, true] {
        let leased = a.next_trial(Duration::from_secs(10)).await.expect("a trial");
        let episode_id = (!loading).then(new_id);
        let report = TrialReport::PolicyFailed { error: "NaN actions".into(), episode_id, cause: None, loading };
        a.report(&leased, report).await;
        let deadline = Instant::now() + Duration::from_secs(10);
        let trial = loop {
            let trial = t.store().trial(leased.trial_id).await.unwrap().unwrap();
            if trial.state == portal_protocol::TrialState::Failed {
                break trial;
            }
            assert!(Instant::now() < deadline, "loading {loading}: the failure was not taken: {trial:?}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        assert_eq!((trial.cause(), trial.reward_g), (Some(worker::TrialCause::PolicyError), Some(0.0)), "loading {loading}: {trial:?}");
    }
    drop(b);
    t.stop().await;
}

/// The scripted expert's trials at held-out conditions keep their rewards on the board, but
/// their videos would demonstrate what must stay held out: admins only. Its other videos, and
/// every policy's own, stay public.
#[tokio::test]
async fn the_experts_videos_at_held_out_conditions_are_for_admins_only() {
    let t = TestServer::start().await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let admin_token = t.token_for(&admin).await;
    let expert = t.store().create_submission(baseline_submission(admin.id, "expert"), None, portal_store::now_millis()).await.unwrap();
    let (_, token) = t.register_robot("cell", &["pouring"]).await;
    let mut cell = FakeCell::connect(&t.base, &token, "pouring").await;
    cell.frame = (32, 24);
    for _ in 0..36 {
        let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
        cell.finish(&leased, 42.0).await;
    }
    let url = t.url(&format!("/api/v1/submissions/{}", expert.id));
    let deadline = Instant::now() + Duration::from_secs(20);
    let public: SubmissionStatus = loop {
        let s: SubmissionStatus = reqwest::get(&url).await.unwrap().json().await.unwrap();
        if s.trials.iter().all(|tr| tr.state == "finished") {
            break s;
        }
        assert!(Instant::now() < deadline, "{:?}", s.trials.iter().map(|t| &t.state).collect::<Vec<_>>());
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let split = portal_sim::split::of(portal_protocol::Task::Pouring);
    let (held, seen): (Vec<_>, Vec<_>) =
        public.trials.iter().partition(|tr| split.held_out_reason(&tr.target, &tr.material, &tr.location).is_some());
    assert!(!held.is_empty() && !seen.is_empty());
    assert!(public.trials.iter().all(|tr| tr.reward_g == Some(42.0)), "every reward is public");
    assert!(seen.iter().all(|tr| tr.video_url.is_some()), "training conditions' videos are public");
    assert!(held.iter().all(|tr| tr.video_url.is_none() && tr.video.is_none()), "no held-out video is listed");
    for tr in &held {
        let video = t.url(&format!("/api/v1/trials/{}/video", tr.id));
        assert_eq!(reqwest::get(&video).await.unwrap().status(), reqwest::StatusCode::NOT_FOUND);
        let res = t.api(&admin_token).get(&video).send().await.unwrap();
        assert_eq!(res.status(), reqwest::StatusCode::OK);
        assert_eq!(res.headers()["cache-control"], "private, max-age=3600");
    }
    let as_admin: SubmissionStatus = t.api(&admin_token).get(&url).send().await.unwrap().json().await.unwrap();
    assert!(as_admin.trials.iter().all(|tr| tr.video_url.is_some()), "admins see them all");
    t.stop().await;
}
