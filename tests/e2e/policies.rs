//! Policies run in limited child processes (`portal_policy::isolated`, `portal policy-runner`):
//! a policy over its memory, CPU or per-query budget fails with the limit it broke, its process
//! is gone, and the worker running it goes on with the next trial.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use portal_policy::isolated::Limits;
use portal_policy::{Act, Isolated, Manifest, Runner};
use portal_protocol::api::{RobotInfo, RobotStatus};
use portal_protocol::{Role, Task, worker::TrialCause};
use portal_store::AuditActor;
use reqwest::multipart::{Form, Part};

use crate::harness::*;
use crate::scheduling::status;

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(format!("{}/../../tests/fixtures/policies/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

fn package(task: Task, model: &str) -> Vec<u8> {
    portal_policy::package::write(&Manifest::example(task), &fixture(model))
}

fn runner(memory_mib: u64, cpu_secs: u64, query: Duration) -> Runner {
    Runner {
        exe: env!("CARGO_BIN_EXE_portal").into(),
        limits: Limits {
            memory_bytes: memory_mib << 20,
            cpu_secs,
            load_timeout: Duration::from_secs(60),
            query_timeout: query,
            max_model_bytes: 64 << 20,
        },
    }
}

fn saved(dir: &Path, model: &str) -> PathBuf {
    let path = dir.join(format!("{model}.tar.gz"));
    std::fs::write(&path, package(Task::Pouring, model)).unwrap();
    path
}

/// One query on a mid-grey frame at the manifest's size.
fn query(p: &mut Isolated) -> Result<portal_policy::Query, String> {
    let (w, h) = (p.manifest().observation.image.width, p.manifest().observation.image.height);
    ask(p, &vec![128; (w * h * 3) as usize], w, h).map_err(|f| f.to_string())
}

/// One query on `rgb` from the front camera, at joints of 0.1 rad.
fn ask(p: &mut Isolated, rgb: &[u8], width: u32, height: u32) -> Result<portal_policy::Query, portal_policy::Failure> {
    let frames = [portal_policy::Frame { camera: "front", rgb, width, height }];
    p.act(&portal_policy::Observation { frames: &frames, joints: [0.1; 7], gripper: 0.0 })
}

fn gone(pid: u32) -> bool {
    // Reaped by `Isolated`, so not even a zombie is left.
    !Path::new(&format!("/proc/{pid}")).exists()
}

#[test]
fn a_policy_answers_from_its_own_limited_process() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = runner(256, 10, Duration::from_secs(5)).start(&saved(dir.path(), "valid.onnx")).unwrap();
    assert_ne!(p.pid(), std::process::id());
    assert_eq!(p.manifest(), &Manifest::example(Task::Pouring));
    for _ in 0..3 {
        let q = query(&mut p).unwrap();
        assert_eq!(q.actions.len(), 8);
        assert!((q.actions[0][0] - 0.1).abs() < 1e-6, "the valid fixture holds the joints: {:?}", q.actions[0]);
        assert!(q.latency_ms >= 0.0 && q.latency_ms < 5_000.0);
    }
    let pid = p.pid();
    drop(p);
    assert!(gone(pid));
}

/// The slow fixture (about 2 GFLOP, ~35 ms of CPU per query here) against a 10 ms deadline:
/// never within it on this hardware. A loaded machine (CI runs this beside servers, ffmpeg and
/// Chromium) may truly starve the policy of its 10 ms, and then the miss is rightly the host's;
/// so it gets tries spread over several seconds, for a load burst to pass, until it misses the
/// deadline computing. Each try checks what every miss must do: the deadline ends the query,
/// the child is killed, and the stopped policy keeps its reason.
fn missed_while_computing(dir: &Path) -> Result<portal_policy::Failure, Vec<String>> {
    let mut starved = Vec::new();
    let give_up = Instant::now() + Duration::from_secs(30);
    while starved.len() < 80 && Instant::now() < give_up {
        let mut p = runner(1024, 60, SLOW_DEADLINE).start(&saved(dir, "slow.onnx")).unwrap();
        let (w, h) = (p.manifest().observation.image.width, p.manifest().observation.image.height);
        let started = Instant::now();
        let failure = ask(&mut p, &vec![128; (w * h * 3) as usize], w, h).unwrap_err();
        assert!(started.elapsed() < Duration::from_secs(2), "the deadline, not the query, ended it");
        assert!(gone(p.pid()), "the child was killed");
        assert_eq!(query(&mut p).unwrap_err(), failure.to_string(), "a stopped policy keeps its reason");
        if !failure.is_host() {
            return Ok(failure);
        }
        assert!(failure.to_string().contains("the cell's host was too busy"), "{failure}");
        starved.push(failure.to_string());
        std::thread::sleep(Duration::from_millis(200));
    }
    Err(starved)
}

const SLOW_DEADLINE: Duration = Duration::from_millis(10);

#[test]
fn a_policy_too_slow_for_its_query_deadline_fails_and_is_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let failure =
        missed_while_computing(dir.path()).unwrap_or_else(|starved| panic!("the slow policy was starved on every try: {starved:?}"));
    assert!(failure.to_string().contains("longer than 10 ms to answer a query"), "{failure}");
}

#[test]
fn a_policy_slow_at_its_check_is_refused_by_the_time_it_computed() {
    let dir = tempfile::tempdir().unwrap();
    // About 2 GFLOP per query against a 5 ms budget; the query deadline is far away. Its CPU
    // time is read from its own process: slow on a CPU, not just late on a busy machine.
    let mut slow = runner(1024, 60, Duration::from_secs(30)).start(&saved(dir.path(), "slow.onnx")).unwrap();
    let q = query(&mut slow).unwrap();
    let cpu = q.cpu_ms.expect("the child's CPU time is read on Linux");
    assert!(cpu > 5.0 && q.latency_ms > 5.0, "{q:?}");
    let refused = portal_policy::model::validate(&mut slow, portal_policy::Stub::of(&Manifest::example(Task::Pouring)), 5.0).unwrap_err();
    assert!(!refused.is_host(), "{refused}");
    assert!(refused.to_string().contains("of it on a CPU (run 1 on stub observations); the limit is 5 ms"), "{refused}");
    // A quick one passes the same check.
    let mut valid = runner(256, 10, Duration::from_secs(5)).start(&saved(dir.path(), "valid.onnx")).unwrap();
    let v = portal_policy::model::validate(&mut valid, portal_policy::Stub::of(&Manifest::example(Task::Pouring)), 500.0).unwrap();
    assert!(v.latency_ms_median <= v.latency_ms_max, "{v:?}");
}

#[test]
fn a_deadline_missed_because_the_host_starved_the_policy_is_the_hosts_fault() {
    let dir = tempfile::tempdir().unwrap();
    let frame = |p: &Isolated| {
        let image = &p.manifest().observation.image;
        (vec![128u8; (image.width * image.height * 3) as usize], image.width, image.height)
    };
    // A slow policy that spends its deadline computing is charged with it (the test above); a
    // quick one that gets no CPU at all (stopped, as on a host too busy to schedule it) misses
    // the same kind of deadline through no fault of its own.
    let mut quick = runner(256, 60, Duration::from_millis(300)).start(&saved(dir.path(), "valid.onnx")).unwrap();
    let stopped = std::process::Command::new("kill").args(["-STOP", &quick.pid().to_string()]).status().unwrap();
    assert!(stopped.success());
    let (rgb, w, h) = frame(&quick);
    let failure = ask(&mut quick, &rgb, w, h).unwrap_err();
    assert!(failure.is_host(), "{failure}");
    assert!(failure.to_string().contains("the cell's host was too busy"), "{failure}");
    assert!(gone(quick.pid()), "the child was killed all the same");
    // A runner that cannot be started at all is the host's failure too.
    let mut missing = runner(256, 10, Duration::from_secs(5));
    missing.exe = dir.path().join("no-such-portal");
    let failure = missing.start(&saved(dir.path(), "valid.onnx")).err().expect("no runner");
    assert!(failure.is_host() && failure.to_string().contains("starting the policy runner"), "{failure}");
}

#[test]
fn a_policy_over_its_memory_or_cpu_limit_fails_with_the_limit_it_broke() {
    let dir = tempfile::tempdir().unwrap();
    // 128 MiB of address space runs the valid policy but not one that expands 64 MiB per query.
    let mut p = runner(128, 60, Duration::from_secs(30)).start(&saved(dir.path(), "valid.onnx")).unwrap();
    query(&mut p).unwrap();
    let mut p = runner(128, 60, Duration::from_secs(30)).start(&saved(dir.path(), "greedy.onnx")).unwrap();
    let error = query(&mut p).unwrap_err();
    assert!(error.contains("128 MiB of memory"), "{error}");
    assert!(gone(p.pid()));

    // One second of CPU in all: a policy that passes any single-query check runs out over a trial.
    let mut p = runner(1024, 1, Duration::from_secs(30)).start(&saved(dir.path(), "slow.onnx")).unwrap();
    let error = (0..1000).find_map(|_| query(&mut p).err()).expect("the CPU limit stops it");
    assert!(error.contains("1 s of CPU time"), "{error}");
    assert!(gone(p.pid()));
}

#[test]
fn a_package_the_runner_cannot_load_is_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let error = runner(256, 10, Duration::from_secs(5)).start(&saved(dir.path(), "not_onnx.onnx")).err().expect("refused");
    assert!(!error.is_host() && error.to_string().contains("not a readable ONNX file"), "{error}");
    let path = dir.path().join("missing.tar.gz");
    let error = runner(256, 10, Duration::from_secs(5)).start(&path).err().expect("refused");
    assert!(!error.is_host() && error.to_string().contains("reading the package"), "{error}");
}

async fn robot(base: &str, name: &str) -> RobotInfo {
    let list: Vec<RobotInfo> = reqwest::get(format!("{base}/api/v1/robots")).await.unwrap().json().await.unwrap();
    list.into_iter().find(|r| r.name == name).expect("listed")
}

#[tokio::test]
async fn a_worker_survives_a_policy_over_its_budget_and_runs_the_next_one() {
    let t = TestServer::start().await;
    let (robot_row, token) = portal::robots::register(t.store(), AuditActor::CLI, "small-cell", "panda-sim", true, &["pouring".into()])
        .await
        .unwrap_or_else(|_| panic!("register"));
    // A cell with less memory for policies than the portal checks with (a robot's own computer).
    let mut policies = t.policy_runner();
    policies.limits.memory_bytes = 128 << 20;
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let config = portal_worker::WorkerConfig {
        servers: vec![t.base.clone()],
        token,
        max_backoff: Duration::from_secs(1),
        spool_dir: t.config.storage.data_dir.join("small-cell-spool"),
        policies,
    };
    tokio::spawn(portal_worker::run(config, portal_worker::SimRobot::new(Task::Pouring), stopped));

    let user = t.create_user("greedy@example.org", Role::Researcher).await;
    let pat = t.token_for(&user).await;
    let upload = |name: &str, model: &str| {
        Form::new()
            .text("task", "pouring")
            .text("name", name.to_owned())
            .part("package", Part::bytes(package(Task::Pouring, model)).file_name("p.tar.gz"))
    };
    let res = t.api(&pat).post(t.url("/api/v1/submissions")).multipart(upload("greedy", "greedy.onnx")).send().await.unwrap();
    assert_eq!(res.status(), 201, "the portal's own check allows 4 GiB: {}", res.text().await.unwrap());
    let greedy = res.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id;

    let deadline = Instant::now() + Duration::from_secs(120);
    let failed = loop {
        let s = status(&t, &pat, greedy).await;
        let failed: Vec<_> = s.trials.into_iter().filter(|tr| tr.state == "failed").collect();
        if failed.len() >= 2 {
            break failed;
        }
        assert!(Instant::now() < deadline, "no failed trials yet");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    for tr in &failed {
        assert_eq!(tr.cause, Some(TrialCause::PolicyError), "{tr:?}");
        assert!(tr.cause_detail.as_deref().unwrap_or("").contains("128 MiB of memory"), "{tr:?}");
    }
    // The cell was never blamed and is still connected.
    let r = robot(&t.base, "small-cell").await;
    assert!(matches!(r.status, RobotStatus::Idle | RobotStatus::Busy), "{:?}", r.status);
    let events = t.store().robot_events(robot_row.id, 50).await.unwrap();
    assert!(!events.iter().any(|e| e.kind == "quarantined" || e.kind == "self_check_failed"), "{events:?}");

    // The same worker then runs a policy within its budget.
    let res = t.api(&pat).post(t.url(&format!("/api/v1/submissions/{greedy}/cancel"))).send().await.unwrap();
    assert!(res.status().is_success(), "{}", res.status());
    let res = t.api(&pat).post(t.url("/api/v1/submissions")).multipart(upload("modest", "valid.onnx")).send().await.unwrap();
    let modest = res.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id;
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let s = status(&t, &pat, modest).await;
        if s.trials.iter().any(|tr| tr.state == "finished") {
            break;
        }
        assert!(Instant::now() < deadline, "the worker ran nothing after the greedy policy");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let _ = stop.send(true);
    t.stop().await;
}

/// A cell that cannot start the policy runner (here: it is missing; out of processes or file
/// descriptors alike) is at fault, not the policy: the trial goes back to the queue, the
/// cell's history counts the fault, and nothing counts against the submission.
#[tokio::test]
async fn a_cell_that_cannot_start_the_policy_runner_is_at_fault_not_the_policy() {
    let t = TestServer::start_with(|c| c.trial_max_attempts = 2).await;
    let (robot_row, token) = portal::robots::register(t.store(), AuditActor::CLI, "no-runner", "panda-sim", true, &["pouring".into()])
        .await
        .unwrap_or_else(|_| panic!("register"));
    let mut policies = t.policy_runner();
    policies.exe = t.config.storage.data_dir.join("no-such-portal");
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let config = portal_worker::WorkerConfig {
        servers: vec![t.base.clone()],
        token,
        max_backoff: Duration::from_secs(1),
        spool_dir: t.config.storage.data_dir.join("no-runner-spool"),
        policies,
    };
    tokio::spawn(portal_worker::run(config, portal_worker::SimRobot::new(Task::Pouring), stopped));
    let user = t.create_user("researcher@example.org", Role::Researcher).await;
    let pat = t.token_for(&user).await;
    let form = Form::new()
        .text("task", "pouring")
        .text("name", "fine")
        .part("package", Part::bytes(package(Task::Pouring, "valid.onnx")).file_name("p.tar.gz"));
    let res = t.api(&pat).post(t.url("/api/v1/submissions")).multipart(form).send().await.unwrap();
    assert_eq!(res.status(), 201, "{}", res.text().await.unwrap());
    let id = res.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id;
    // Two attempts on the only cell, then the trial is a robot fault.
    let deadline = Instant::now() + Duration::from_secs(120);
    let gave_up = loop {
        let s = status(&t, &pat, id).await;
        assert!(s.trials.iter().all(|tr| tr.state != "failed" && tr.cause.is_none()), "the policy was blamed: {:?}", s.trials);
        if let Some(tr) = s.trials.iter().find(|tr| tr.state == "robot_fault") {
            break tr.clone();
        }
        assert!(Instant::now() < deadline, "no trial gave up");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(gave_up.attempts, 2, "{gave_up:?}");
    let faults: Vec<_> = t.store().robot_events(robot_row.id, 50).await.unwrap().into_iter().filter(|e| e.kind == "robot_fault").collect();
    assert!(faults.len() >= 2, "the cell's fault count moved once per attempt: {faults:?}");
    assert!(faults.iter().all(|e| e.detail.contains("starting the policy runner")), "{faults:?}");
    let _ = stop.send(true);
    t.stop().await;
}
