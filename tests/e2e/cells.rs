//! Simulated cells: in-process with `portal serve`, and the `portal worker` executable.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use portal_protocol::api::{RobotInfo, RobotStatus};
use portal_store::AuditActor;

use crate::harness::*;

async fn robots(base: &str) -> Vec<RobotInfo> {
    match reqwest::get(format!("{base}/api/v1/robots")).await {
        Ok(res) => res.json().await.unwrap_or_default(),
        Err(_) => Vec::new(),
    }
}

async fn wait_for(base: &str, name: &str, want: RobotStatus, within: Duration) {
    let deadline = Instant::now() + within;
    loop {
        let now = robots(base).await.into_iter().find(|r| r.name == name).map(|r| r.status);
        if now == Some(want) {
            return;
        }
        assert!(Instant::now() < deadline, "{name} is {now:?}, expected {want:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn serve_starts_one_simulated_cell_per_task() {
    let t = TestServer::start_with(|c| c.sim_cells = 2).await;
    let names = [t.cell("scooping"), t.cell("pouring")];
    for name in &names {
        wait_for(&t.base, name, RobotStatus::Idle, Duration::from_secs(60)).await;
    }
    let list = robots(&t.base).await;
    assert_eq!(list.len(), 2);
    assert!(list.iter().all(|r| r.kind == "sim"));
    let port = t.base.rsplit(':').next().unwrap().to_owned();
    assert!(names[0].starts_with("sim-scooping-") && names[0].ends_with(&format!("-{port}")), "host name and port: {}", names[0]);
    let (_, page) = t.browser().get_text("/robots").await;
    assert!(page.contains(&names[0]) && page.contains(&names[1]) && page.contains("idle"));
    // Each cell checked itself on connecting.
    let deadline = Instant::now() + Duration::from_secs(60);
    for r in &list {
        loop {
            let events = t.store().robot_events(r.id, 20).await.unwrap();
            if events.iter().any(|e| e.kind == "self_check_passed") {
                break;
            }
            assert!(!events.iter().any(|e| e.kind == "self_check_failed"), "{events:?}");
            assert!(Instant::now() < deadline, "no self-check from {}", r.name);
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    t.stop().await;
}

struct Worker(Child);

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_worker(base: &str, token: &str, spool: &std::path::Path) -> Worker {
    Worker(
        Command::new(env!("CARGO_BIN_EXE_portal"))
            .args(["worker", "--server", base, "--sim", "pouring", "--max-backoff-secs", "1"])
            .arg("--spool-dir")
            .arg(spool)
            .env("PORTAL_WORKER_TOKEN", token)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("portal worker starts"),
    )
}

#[tokio::test]
async fn cells_keep_their_tokens_across_restarts_and_servers_sharing_a_database_run_their_own() {
    let mut a = TestServer::start_with(|c| c.sim_cells = 2).await;
    let a_cells = [a.cell("scooping"), a.cell("pouring")];
    for name in &a_cells {
        wait_for(&a.base, name, RobotStatus::Idle, Duration::from_secs(60)).await;
    }
    a.stop_server().await;
    a.start_again().await;
    for name in &a_cells {
        wait_for(&a.base, name, RobotStatus::Idle, Duration::from_secs(60)).await;
    }
    let rotations = a.store().audit_log(100).await.unwrap().into_iter().filter(|e| e.action == "robot.token").count();
    assert_eq!(rotations, 0, "a restart reuses the cells' tokens");

    // A second server on the same database and the same data directory runs cells of its own.
    let (db, data_dir) = (a.config.storage.database.clone(), a.config.storage.data_dir.clone());
    let shared = |c: &mut portal::Config| {
        c.sim_cells = 2;
        c.storage = portal::config::StorageConfig { database: db.clone(), ..portal::config::StorageConfig::embedded(&data_dir) };
    };
    let b = TestServer::start_with(shared).await;
    for name in [b.cell("scooping"), b.cell("pouring")] {
        wait_for(&b.base, &name, RobotStatus::Idle, Duration::from_secs(60)).await;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    for name in &a_cells {
        wait_for(&a.base, name, RobotStatus::Idle, Duration::from_secs(5)).await;
    }
    assert_eq!(robots(&a.base).await.len(), 4, "all four cells stay online");

    // A third that takes a's instance name is refused: on a's data directory by its lock, on
    // another by a's connected cells.
    let a_instance = a.server.as_ref().unwrap().instance.clone();
    for own_dir in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let mut config = portal::Config::embedded(if own_dir { dir.path().to_owned() } else { data_dir.clone() });
        config.bind = "127.0.0.1:0".parse().unwrap();
        config.storage.database = db.clone();
        config.checker_exe = Some(env!("CARGO_BIN_EXE_portal").into());
        (config.sim_cells, config.baselines, config.starter_demos, config.offline_demos) = (2, false, 0, 0);
        config.instance_name = Some(a_instance.clone());
        let error = match portal::start(config).await {
            Ok(_) => panic!("a second server named {a_instance} started"),
            Err(e) => format!("{e:#}"),
        };
        let expected = if own_dir { "connected from another live server" } else { "another portal server on this data directory" };
        assert!(error.contains(expected) && error.contains("--instance-name"), "{error}");
    }
    assert_eq!(robots(&a.base).await.len(), 4);
    for name in &a_cells {
        wait_for(&a.base, name, RobotStatus::Idle, Duration::from_secs(5)).await;
    }
    b.stop().await;
    a.stop().await;
}

#[tokio::test]
async fn a_worker_process_connects_survives_a_server_restart_and_goes_offline_when_killed() {
    let mut t = TestServer::start().await;
    let (robot, token) = portal::robots::register(t.store(), AuditActor::CLI, "remote-pour", "panda-sim", true, &["pouring".into()])
        .await
        .unwrap_or_else(|_| panic!("register"));
    let spool = t.config.storage.data_dir.join("worker-spool");
    let worker = spawn_worker(&t.base, &token, &spool);
    wait_for(&t.base, "remote-pour", RobotStatus::Idle, Duration::from_secs(60)).await;

    // Restart the server on the same address and data: the worker reconnects by itself.
    let server = t.server.take().unwrap();
    let addr = server.addr;
    server.shutdown().await.unwrap();
    let mut config = t.config.clone();
    config.bind = addr;
    t.server = Some(portal::start(config).await.expect("restarted"));
    wait_for(&t.base, "remote-pour", RobotStatus::Idle, Duration::from_secs(60)).await;

    // Killing the worker marks the robot offline; a new one brings it back.
    drop(worker);
    wait_for(&t.base, "remote-pour", RobotStatus::Offline, Duration::from_secs(30)).await;
    let _again = spawn_worker(&t.base, &token, &spool);
    wait_for(&t.base, "remote-pour", RobotStatus::Idle, Duration::from_secs(60)).await;
    let kinds: Vec<String> = t.store().robot_events(robot.id, 50).await.unwrap().into_iter().map(|e| e.kind).collect();
    assert!(kinds.iter().filter(|k| *k == "connected").count() >= 3, "{kinds:?}");
}

#[tokio::test]
async fn a_worker_with_a_revoked_token_stops() {
    let t = TestServer::start().await;
    let (robot, token) = portal::robots::register(t.store(), AuditActor::CLI, "revoked-pour", "panda-sim", true, &["pouring".into()])
        .await
        .unwrap_or_else(|_| panic!("register"));
    let mut worker = spawn_worker(&t.base, &token, &t.config.storage.data_dir.join("worker-spool"));
    wait_for(&t.base, "revoked-pour", RobotStatus::Idle, Duration::from_secs(60)).await;
    portal::robots::rotate_token(t.store(), AuditActor::CLI, robot.id).await.unwrap_or_else(|_| panic!("rotate"));
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(status) = worker.0.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "the worker keeps running with a revoked token");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert!(!status.success(), "a refused worker exits with an error");
}

#[tokio::test]
async fn a_worker_process_killed_mid_trial_has_its_trial_run_again_and_counted_once() {
    let t = TestServer::start_with(crate::scheduling::quick).await;
    let (robot, token) = portal::robots::register(t.store(), AuditActor::CLI, "remote-pour", "panda-sim", true, &["pouring".into()])
        .await
        .unwrap_or_else(|_| panic!("register"));
    let researcher = t.create_user("kill@example.org", portal_protocol::Role::Researcher).await;
    let pat = t.token_for(&researcher).await;
    let form = reqwest::multipart::Form::new().text("task", "pouring").text("name", "survives a crash").part(
        "package",
        reqwest::multipart::Part::bytes(crate::scheduling::valid_package(portal_protocol::Task::Pouring)).file_name("p.tar"),
    );
    let res = t.api(&pat).post(t.url("/api/v1/submissions")).multipart(form).send().await.unwrap();
    assert_eq!(res.status(), reqwest::StatusCode::CREATED);
    let sub: portal_protocol::api::SubmissionCreated = res.json().await.unwrap();

    let spool = t.config.storage.data_dir.join("worker-spool");
    let mut worker = spawn_worker(&t.base, &token, &spool);
    // Wait until the cell is in the middle of a trial, then SIGKILL the process.
    let deadline = Instant::now() + Duration::from_secs(60);
    let victim = loop {
        let trials = t.store().trials(sub.id).await.unwrap();
        if let Some(tr) = trials.iter().find(|tr| tr.state == portal_protocol::TrialState::Running && tr.robot_id == Some(robot.id)) {
            break tr.clone();
        }
        assert!(Instant::now() < deadline, "no trial started");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    tokio::time::sleep(Duration::from_millis(300)).await;
    worker.0.kill().unwrap(); // SIGKILL: no goodbye, no result, no upload
    worker.0.wait().unwrap();

    // The lease runs out and the trial goes back to the queue, its attempt counted.
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let tr = t.store().trial(victim.id).await.unwrap().unwrap();
        if tr.state == portal_protocol::TrialState::Queued {
            assert_eq!(tr.attempts, 1);
            break;
        }
        assert!(tr.state == portal_protocol::TrialState::Running && Instant::now() < deadline, "the killed cell's trial: {tr:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // A new worker process runs it (first in grid order) to its end, once.
    let _again = spawn_worker(&t.base, &token, &spool);
    let deadline = Instant::now() + Duration::from_secs(90);
    let done = loop {
        let tr = t.store().trial(victim.id).await.unwrap().unwrap();
        if tr.state == portal_protocol::TrialState::Finished {
            break tr;
        }
        assert!(Instant::now() < deadline, "the re-queued trial did not finish: {tr:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(done.attempts, 2);
    assert!(done.reward_g.is_some() && done.episode_id.is_some());
    let cancelled = t.api(&pat).post(t.url(&format!("/api/v1/submissions/{}/cancel", sub.id))).send().await.unwrap();
    assert_eq!(cancelled.status(), reqwest::StatusCode::OK);
    let status: portal_protocol::api::SubmissionStatus =
        t.api(&pat).get(t.url(&format!("/api/v1/submissions/{}", sub.id))).send().await.unwrap().json().await.unwrap();
    let counted: Vec<_> = status.trials.iter().filter(|tr| tr.id == victim.id).collect();
    assert_eq!(counted.len(), 1);
    assert_eq!(counted[0].state, "finished");
    assert_eq!(
        status.results.all.trials as usize,
        status.trials.iter().filter(|tr| tr.state == "finished" || tr.state == "failed").count()
    );
}

/// Runs a simulated cell with a standing fault in this process, over the real worker protocol.
async fn faulty_cell(t: &TestServer, name: &str, fault: portal_worker::SimFault) -> (i64, tokio::sync::watch::Sender<bool>) {
    let (robot, token) = portal::robots::register(t.store(), AuditActor::CLI, name, "panda-sim", true, &["pouring".into()])
        .await
        .unwrap_or_else(|_| panic!("register"));
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let config = portal_worker::WorkerConfig {
        servers: vec![t.base.clone()],
        token,
        max_backoff: Duration::from_secs(1),
        spool_dir: t.config.storage.data_dir.join(format!("{name}-spool")),
        policies: t.policy_runner(),
    };
    tokio::spawn(portal_worker::run(config, portal_worker::SimRobot::with_fault(portal_protocol::Task::Pouring, fault), stopped));
    (robot.id, stop)
}

#[tokio::test]
async fn a_degraded_simulated_cell_fails_its_self_check_and_is_quarantined() {
    let t = TestServer::start().await;
    for (name, fault, failing) in
        [("blind", portal_worker::SimFault::BlindCamera, "camera"), ("corrupt", portal_worker::SimFault::CorruptPhysics, "physics")]
    {
        let (id, stop) = faulty_cell(&t, name, fault).await;
        wait_for(&t.base, name, RobotStatus::Quarantined, Duration::from_secs(60)).await;
        let events = t.store().robot_events(id, 20).await.unwrap();
        let failed = events.iter().find(|e| e.kind == "self_check_failed").unwrap_or_else(|| panic!("{name}: {events:?}"));
        assert!(failed.detail.contains(&format!("{failing}: FAILED")), "{name}: {}", failed.detail);
        let _ = stop.send(true);
    }
    // A healthy cell next to them passes.
    let (robot, token) = portal::robots::register(t.store(), AuditActor::CLI, "healthy", "panda-sim", true, &["pouring".into()])
        .await
        .unwrap_or_else(|_| panic!("register"));
    let spool = t.config.storage.data_dir.join("healthy-spool");
    let _worker = spawn_worker(&t.base, &token, &spool);
    let deadline = Instant::now() + Duration::from_secs(60);
    while !t.store().robot_events(robot.id, 20).await.unwrap().iter().any(|e| e.kind == "self_check_passed") {
        assert!(Instant::now() < deadline, "the healthy cell never passed its self-check");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    wait_for(&t.base, "healthy", RobotStatus::Idle, Duration::from_secs(10)).await;
}

#[tokio::test]
async fn one_worker_process_runs_a_rack_of_cells() {
    let t = TestServer::start().await;
    let mut tokens = Vec::new();
    for i in 0..3 {
        let (_, token) = portal::robots::register(t.store(), AuditActor::CLI, &format!("rack-{i}"), "panda-sim", true, &["pouring".into()])
            .await
            .unwrap_or_else(|_| panic!("register"));
        tokens.push(token);
    }
    let rack = |extra: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_portal"));
        cmd.args(["worker", "--server", &t.base, "--sim", "pouring", "--cells", "3", "--max-backoff-secs", "1"]).args(extra);
        cmd.env_remove("PORTAL_WORKER_TOKEN").stdout(Stdio::null());
        cmd
    };
    // One token for three cells: refused before anything connects, saying why.
    let out = rack(&["--token", &tokens[0]]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("--cells 3 needs 3 robot tokens") && stderr.contains("1 was given"), "{stderr}");

    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tokens");
    std::fs::write(&file, format!("{}\n\n{}\n{}\n", tokens[0], tokens[1], tokens[2])).unwrap();
    let spool = dir.path().join("spool");
    let child =
        rack(&["--token-file", file.to_str().unwrap(), "--spool-dir", spool.to_str().unwrap()]).stderr(Stdio::null()).spawn().unwrap();
    let _worker = Worker(child);
    for i in 0..3 {
        wait_for(&t.base, &format!("rack-{i}"), RobotStatus::Idle, Duration::from_secs(60)).await;
        assert!(spool.join(format!("cell-{i}")).is_dir(), "each cell has its own spool");
    }
    // Each cell is its own robot with its own self-check.
    for r in robots(&t.base).await {
        let deadline = Instant::now() + Duration::from_secs(60);
        while !t.store().robot_events(r.id, 20).await.unwrap().iter().any(|e| e.kind == "self_check_passed") {
            assert!(Instant::now() < deadline, "no self-check from {}", r.name);
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    t.stop().await;
}

/// A cell that breaks during a trial (its camera is knocked away) fails the self-check it
/// runs before reporting: the trial is void, the cell's fault, and runs again on a healthy
/// cell; the broken cell is quarantined.
#[tokio::test]
async fn a_trial_on_a_cell_that_fails_its_self_check_right_after_is_void_and_runs_again() {
    let t = TestServer::start().await;
    let (broken, _stop) = faulty_cell(&t, "knocked", portal_worker::SimFault::BlindAfterEpisode).await;
    wait_for(&t.base, "knocked", RobotStatus::Idle, Duration::from_secs(60)).await;
    let admin = t.create_user("admin@example.org", portal_protocol::Role::Admin).await;
    let sub = t.store().create_submission(baseline_submission(admin.id, "zero"), None, portal_store::now_millis()).await.unwrap();
    wait_for(&t.base, "knocked", RobotStatus::Quarantined, Duration::from_secs(120)).await;
    // The failed check goes first (the cell is quarantined), the void trial's report after it.
    let deadline = Instant::now() + Duration::from_secs(30);
    let fault = loop {
        let events = t.store().robot_events(broken, 50).await.unwrap();
        if let Some(f) = events.iter().find(|e| e.kind == "robot_fault") {
            break f.clone();
        }
        assert!(Instant::now() < deadline, "no robot fault reported: {events:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(fault.detail.contains("the self-check after the trial failed"), "{}", fault.detail);
    let trials = t.store().trials(sub.id).await.unwrap();
    let voided = trials.iter().find(|tr| tr.attempts > 0).expect("the cell ran a trial");
    assert_eq!((voided.state.as_str(), voided.reward_g), ("queued", None), "the void trial waits for another cell: {voided:?}");
    // A healthy cell runs it again; it counts once, from there.
    let (_, token) = portal::robots::register(t.store(), AuditActor::CLI, "healthy", "panda-sim", true, &["pouring".into()])
        .await
        .unwrap_or_else(|_| panic!("register"));
    let _worker = spawn_worker(&t.base, &token, &t.config.storage.data_dir.join("healthy-spool"));
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let again = t.store().trial(voided.id).await.unwrap().unwrap();
        if again.state == portal_protocol::TrialState::Finished {
            assert_eq!(again.attempts, 2, "{again:?}");
            assert_ne!(again.robot_id, Some(broken));
            break;
        }
        assert!(Instant::now() < deadline, "the void trial did not run again: {again:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}
