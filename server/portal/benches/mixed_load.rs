//! A bounded mixed load on loopback: readers on leaderboards and submission pages, uploaders
//! sending real policy packages, and cells running trials over the worker protocol, all at
//! once for a fixed time. Reports per-route p50/p99 against the same routes measured unloaded
//! in the same run, every 5xx, the process's RSS over the run, and whether anything accepted
//! was lost.
//!
//! `cargo bench -p portal --bench mixed_load` (arguments: seconds, readers, uploaders, cells;
//! default 60 200 20 100). SQLite by default; `PORTAL_TEST_DATABASE_URL` for PostgreSQL.
//!
//! The cells speak the worker protocol themselves and hold each trial for `TRIAL_TIME` before
//! uploading a real MCAP recording of it (the evidence a result needs) and reporting: the
//! server does all of its work for a trial (lease, dispatch, recording checks and video,
//! report check, result), while the cells' own work (physics, policy processes) stays off the
//! two cores the server and every client here share.

mod common;
use common::{arg, database, queued_submission, register_robots, status_mib};

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use portal_protocol::worker::{self, ServerMessage, TrialReport, WorkerMessage};
use portal_protocol::{Role, Task};
use tokio_tungstenite::tungstenite::Message;

const TRIAL_TIME: Duration = Duration::from_secs(2);

/// Latencies (ms) and statuses by route.
#[derive(Default)]
struct Record {
    latencies: HashMap<&'static str, Vec<f64>>,
    statuses: HashMap<&'static str, BTreeMap<u16, usize>>,
}

impl Record {
    fn add(&mut self, route: &'static str, ms: f64, status: u16) {
        self.latencies.entry(route).or_default().push(ms);
        *self.statuses.entry(route).or_default().entry(status).or_default() += 1;
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// A trial a bench cell runs.
struct Running {
    trial_id: i64,
    lease_id: String,
    submission_id: i64,
    conditions: worker::EpisodeConditions,
    /// What the recording names as the policy.
    policy: String,
    grid_version: u32,
    since: Instant,
}

/// A recording of one trial with its conditions, result and provenance in the metadata.
fn recording(path: &std::path::Path, r: &Running) {
    let (trial_id, submission_id, c) = (r.trial_id, r.submission_id, &r.conditions);
    use portal_recording::EpisodeRecorder;
    let mut rec = EpisodeRecorder::create(path).unwrap();
    let frame = portal_sim::camera::RgbdFrame { width: 64, height: 48, rgb: vec![128; 64 * 48 * 3], depth_mm: vec![900; 64 * 48] };
    let steps = 30u64;
    for i in 0..steps {
        let t = i * 100_000_000;
        let q = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];
        rec.joint_state(t, &q, 0.0).unwrap();
        if i % 3 == 0 {
            rec.camera(t, "front", &portal_worker::episode::rgbd(&frame)).unwrap();
        }
        rec.action(t, &q, 0.0).unwrap();
    }
    rec.reward(steps * 100_000_000, 1.0).unwrap();
    let (seed, trial, sub, grid) = (c.seed.to_string(), trial_id.to_string(), submission_id.to_string(), r.grid_version.to_string());
    let software = portal_protocol::provenance::CellSoftware::Simulator {
        name: "bench-sim".into(),
        version: "0".into(),
        fingerprint: format!("sha256:{}", "0".repeat(64)),
    };
    let mut meta: BTreeMap<String, String> = [
        ("task", c.task.as_str()),
        ("target", &c.target),
        ("material", &c.material),
        ("location", &c.location),
        ("seed", &seed),
        ("source", "policy"),
        ("actor", "bench cell"),
        ("steps", "30"),
        ("frames", "10"),
        ("duration_s", "3.0"),
        ("reward_g", "1"),
        ("success", "false"),
        ("trial_id", &trial),
        ("submission_id", &sub),
        ("policy", &r.policy),
        ("cell_class", "panda-sim"),
        ("grid_version", &grid),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v.to_owned()))
    .collect();
    let produced = portal_recording::metadata::software(&software)
        .into_iter()
        .chain(portal_recording::metadata::worker_build(&portal_protocol::build::Build::this()));
    meta.extend(produced.map(|(k, v)| (k.to_owned(), v)));
    rec.finish(meta.into()).unwrap();
}

/// A cell: runs every trial it is given for `TRIAL_TIME`, uploads its recording, reports.
/// Returns the trials it reported.
async fn cell(base: String, token: String, stop: tokio::sync::watch::Receiver<bool>, record: Arc<Mutex<Record>>) -> Vec<i64> {
    let mut ws = common::connect_worker(&base, &token, "panda-sim", "pouring").await;
    let (client, dir) = (reqwest::Client::new(), tempfile::tempdir().unwrap());
    let (mut seq, mut reported) = (0u64, Vec::new());
    let mut tick = tokio::time::interval(Duration::from_millis(1000));
    let mut running: Option<Running> = None;
    loop {
        tokio::select! {
            _ = tick.tick() => {
                if *stop.borrow() && running.is_none() {
                    return reported;
                }
                if let Some(run) = running.take_if(|r| r.since.elapsed() >= TRIAL_TIME) {
                    let (trial_id, lease_id) = (run.trial_id, run.lease_id.clone());
                    let id = uuid::Uuid::new_v4().to_string();
                    let path = dir.path().join(format!("{id}.mcap"));
                    recording(&path, &run);
                    let body = std::fs::read(&path).unwrap();
                    let sha = portal_store_sha(&body);
                    let sent = Instant::now();
                    let res = client
                        .put(format!("{base}/api/v1/worker/episodes/{id}"))
                        .bearer_auth(&token)
                        .header(worker::SHA256_HEADER, sha)
                        .body(body)
                        .send()
                        .await;
                    let status = res.as_ref().map(|r| r.status().as_u16()).unwrap_or(0);
                    record.lock().unwrap().add("PUT /api/v1/worker/episodes/{id}", sent.elapsed().as_secs_f64() * 1e3, status);
                    if status == 201 || status == 200 {
                        let report = TrialReport::Finished { episode_id: id, reward_g: Some(1.0), success: Some(false), duration_ms: 3_000, inference_ms: None, stop: None };
                        if ws.send(Message::text(WorkerMessage::TrialResult { trial_id, lease_id, report }.encode())).await.is_err() {
                            return reported;
                        }
                        reported.push(trial_id);
                    }
                }
                seq += 1;
                let busy = running.is_some();
                if ws.send(Message::text(WorkerMessage::Heartbeat { seq, busy }.encode())).await.is_err() {
                    return reported;
                }
            }
            msg = ws.next() => match msg {
                Some(Ok(Message::Text(t))) => {
                    // Past the end a cell takes no new work (its lease runs out and the trial is
                    // queued again), so the run ends when the running trials do.
                    if let Ok(ServerMessage::RunTrial { trial_id, lease_id, submission_id, conditions, policy, grid_version }) =
                        ServerMessage::decode(&t)
                        && !*stop.borrow()
                    {
                        let policy = match policy {
                            worker::TrialPolicy::Package { sha256, .. } | worker::TrialPolicy::Remote { sha256, .. } => sha256,
                            worker::TrialPolicy::Builtin { controller } => format!("builtin:{}", controller.as_str()),
                        };
                        running = Some(Running { trial_id, lease_id, submission_id, conditions, policy, grid_version, since: Instant::now() });
                    }
                }
                Some(Ok(_)) => {}
                _ => return reported,
            }
        }
    }
}

fn portal_store_sha(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

/// GETs `path` and records it under `route`.
async fn read(client: &reqwest::Client, base: &str, route: &'static str, path: &str, record: &Mutex<Record>) {
    let sent = Instant::now();
    let status = match client.get(format!("{base}{path}")).send().await {
        Ok(res) => {
            let status = res.status().as_u16();
            let _ = res.bytes().await;
            status
        }
        Err(_) => 0,
    };
    record.lock().unwrap().add(route, sent.elapsed().as_secs_f64() * 1e3, status);
}

#[tokio::main]
async fn main() {
    let (seconds, readers, uploaders, cells): (u64, usize, usize, usize) = (arg(1, 60), arg(2, 200), arg(3, 20), arg(4, 100));
    let dir = tempfile::tempdir().unwrap();
    let mut config = portal::Config::embedded(dir.path().join("data"));
    config.bind = "127.0.0.1:0".parse().unwrap();
    config.sim_cells = 0;
    // Canary blocks would be trials of their own on every new cell.
    config.canary_trials = 0;
    config.checker_exe = Some(env!("CARGO_BIN_EXE_portal").into());
    config.worker_heartbeat_ms = 2_000;
    config.trial_lease_ms = 30_000;
    // Each uploader is its own researcher with room to keep uploading for the whole run.
    config.uploads_per_hour = 100_000;
    config.submissions_per_day = 100_000;
    config.concurrent_submissions = 100_000;
    config.concurrent_uploads = uploaders;
    config.storage.database = database(dir.path(), "mixed").await;
    let server = portal::start(config).await.unwrap();
    let store = server.state.store.clone();
    let base = format!("http://{}", server.addr);
    portal::evaluation::baselines::ensure(server.state.store.as_ref(), &server.state.signals).await.unwrap();
    let baselines: Vec<i64> =
        store.baselines("pouring", &portal_protocol::CellClass::sim_default()).await.unwrap().iter().map(|s| s.id).collect();

    // Trials for the cells for the whole run, queued by their own researcher.
    let signup = |n: usize| portal::accounts::SignUp {
        email: format!("bench{n}@example.org"),
        display_name: format!("bench {n}"),
        password: "a long bench password".into(),
    };
    let owner = portal::accounts::sign_up(store.as_ref(), signup(0), Role::Researcher, None).await.ok().unwrap();
    let needed = (cells as u64 * seconds).div_ceil(TRIAL_TIME.as_secs() * 36) as usize + 1;
    for n in 0..needed {
        store.create_submission(queued_submission(owner.id, "pouring", n), None, portal_store::now_millis()).await.unwrap();
    }
    let mut tokens = Vec::new();
    for n in 1..=uploaders {
        let u = portal::accounts::sign_up(store.as_ref(), signup(n), Role::Researcher, None).await.ok().unwrap();
        tokens.push(portal::accounts::issue_api_token(store.as_ref(), u.id, "bench", None).await.ok().unwrap().1);
    }
    let model = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/policies/valid.onnx")).unwrap();
    let package = portal_policy::package::write(&portal_policy::Manifest::example(Task::Pouring), &model);

    let routes: Vec<(&'static str, String)> = vec![
        ("GET /leaderboard/{task}", "/leaderboard/pouring".into()),
        ("GET /api/v1/leaderboard/{task}", "/api/v1/leaderboard/pouring".into()),
        ("GET /submissions/{id}", format!("/submissions/{}", baselines[0])),
        ("GET /api/v1/submissions/{id}", format!("/api/v1/submissions/{}", baselines[0])),
    ];

    // Unloaded: the same routes one request at a time.
    let client = reqwest::Client::new();
    let idle = Mutex::new(Record::default());
    for _ in 0..100 {
        for (route, path) in &routes {
            read(&client, &base, route, path, &idle).await;
        }
    }

    // Loaded.
    let record = Arc::new(Mutex::new(Record::default()));
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    let cell_tokens = register_robots(store.as_ref(), "cell", cells, "pouring").await;
    let rss_start = status_mib("VmRSS");
    let started = Instant::now();
    let cell_handles: Vec<_> = cell_tokens.into_iter().map(|t| tokio::spawn(cell(base.clone(), t, stop.clone(), record.clone()))).collect();
    let mut reader_handles = Vec::new();
    for r in 0..readers {
        let (base, routes, record, stop, client) = (base.clone(), routes.clone(), record.clone(), stop.clone(), reqwest::Client::new());
        reader_handles.push(tokio::spawn(async move {
            let mut i = r;
            while !*stop.borrow() {
                let (route, path) = &routes[i % routes.len()];
                read(&client, &base, route, path, &record).await;
                i += 1;
            }
        }));
    }
    let accepted = Arc::new(Mutex::new(Vec::new()));
    let mut upload_handles = Vec::new();
    for token in tokens {
        let (base, record, stop, package, accepted) = (base.clone(), record.clone(), stop.clone(), package.clone(), accepted.clone());
        upload_handles.push(tokio::spawn(async move {
            let client = reqwest::Client::new();
            let mut n = 0;
            while !*stop.borrow() {
                n += 1;
                let form = reqwest::multipart::Form::new()
                    .text("task", "pouring")
                    .text("name", format!("upload {n}"))
                    .part("package", reqwest::multipart::Part::bytes(package.clone()).file_name("p.tar.gz"));
                let sent = Instant::now();
                let res = client.post(format!("{base}/api/v1/submissions")).bearer_auth(&token).multipart(form).send().await;
                let ms = sent.elapsed().as_secs_f64() * 1e3;
                match res {
                    Ok(res) => {
                        let status = res.status().as_u16();
                        record.lock().unwrap().add("POST /api/v1/submissions", ms, status);
                        if status == 201 {
                            let created: portal_protocol::api::SubmissionCreated = res.json().await.unwrap();
                            accepted.lock().unwrap().push(created.id);
                        } else if status == 429 {
                            // Busy checking packages: back off as a client would (Retry-After, capped).
                            let wait = res.headers().get("retry-after").and_then(|v| v.to_str().ok()?.parse().ok()).unwrap_or(1u64);
                            tokio::time::sleep(Duration::from_secs(wait.min(2))).await;
                        }
                    }
                    Err(_) => record.lock().unwrap().add("POST /api/v1/submissions", ms, 0),
                }
            }
        }));
    }
    let mut rss = vec![(0u64, rss_start)];
    while started.elapsed() < Duration::from_secs(seconds) {
        tokio::time::sleep(Duration::from_secs(10).min(Duration::from_secs(seconds).saturating_sub(started.elapsed()))).await;
        rss.push((started.elapsed().as_secs(), status_mib("VmRSS")));
    }
    let _ = stop_tx.send(true);
    for h in reader_handles.into_iter().chain(upload_handles) {
        h.await.unwrap();
    }
    let mut reported = Vec::new();
    for h in cell_handles {
        reported.extend(h.await.unwrap());
    }
    let elapsed = started.elapsed().as_secs_f64();

    // Nothing lost: every accepted upload is a submission, every reported result is recorded.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let accepted = accepted.lock().unwrap().clone();
    let mut missing_uploads = 0;
    for id in &accepted {
        missing_uploads += usize::from(store.submission(*id).await.unwrap().is_none());
    }
    // Results still in flight are given up to 30 s to land.
    let settle = Instant::now();
    let (mut unrecorded, mut states) = (reported.clone(), BTreeMap::new());
    while !unrecorded.is_empty() && settle.elapsed() < Duration::from_secs(30) {
        states.clear();
        let mut left = Vec::new();
        for id in unrecorded {
            let t = store.trial(id).await.unwrap().unwrap();
            if t.state != portal_protocol::TrialState::Finished {
                *states.entry(t.state.as_str().to_owned()).or_insert(0) += 1;
                left.push(id);
            }
        }
        unrecorded = left;
        if !unrecorded.is_empty() {
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    }
    let settled_in = settle.elapsed().as_secs_f64();
    let unrecorded = unrecorded.len();
    rss.push((elapsed as u64 + 2, status_mib("VmRSS")));

    println!("backend: {}, {seconds} s: {readers} readers, {uploaders} uploaders, {cells} cells (one process, 2 cores)", store.backend());
    println!("| route | requests | 5xx | other non-2xx | p50 ms | p99 ms | unloaded p99 ms | p99 ratio |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut record = std::mem::take(&mut *record.lock().unwrap());
    let mut idle = std::mem::take(&mut *idle.lock().unwrap());
    let mut names: Vec<&'static str> = record.latencies.keys().copied().collect();
    names.sort();
    let mut total_5xx = 0;
    for name in names {
        let statuses = record.statuses[name].clone();
        let count: usize = statuses.values().sum();
        let server_errors: usize = statuses.iter().filter(|(s, _)| **s >= 500 || **s == 0).map(|(_, n)| n).sum();
        let other: usize = statuses.iter().filter(|(s, _)| (300..500).contains(*s)).map(|(_, n)| n).sum();
        total_5xx += server_errors;
        let v = record.latencies.get_mut(name).unwrap();
        let (p50, p99) = (percentile(v, 0.5), percentile(v, 0.99));
        let idle_p99 = idle.latencies.get_mut(name).map(|v| percentile(v, 0.99)).unwrap_or(f64::NAN);
        println!("| {name} | {count} | {server_errors} | {other} | {p50:.1} | {p99:.1} | {idle_p99:.1} | {:.1}× |", p99 / idle_p99);
        if other > 0 {
            println!("|  (statuses: {statuses:?}) | | | | | | | |");
        }
    }
    println!("5xx and failed connections in all: {total_5xx}");
    println!("accepted uploads: {} ({missing_uploads} missing from the database)", accepted.len());
    println!("results recorded within {settled_in:.1} s of the end; not recorded after it: {unrecorded} {states:?}");
    println!(
        "trials reported: {} in {seconds} s of load (+{:.0} s to finish the running ones) = {:.1}/s",
        reported.len(),
        elapsed - seconds as f64,
        reported.len() as f64 / seconds as f64
    );
    println!("RSS MiB over the run (s, MiB): {}", rss.iter().map(|(s, m)| format!("{s}: {m:.0}")).collect::<Vec<_>>().join(", "));
    server.shutdown().await.unwrap();
}
