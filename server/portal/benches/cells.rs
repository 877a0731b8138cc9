//! Evaluation throughput of a rack of simulated cells in one `portal worker --cells N`
//! process, against the single-cell rate measured in the same run, for N = 1, 2, 4, 8.
//!
//! `cargo bench -p portal --bench cells` (arguments: seconds per point, default 60; the cell
//! counts, default 1 2 4 8). Each point starts a fresh portal (SQLite) with no cells of its
//! own, registers N robots, queues enough submissions of the example policy to keep them busy,
//! starts the real `portal worker` executable with N cells, and counts the trials that finish
//! in the window after every cell is idle. Every trial is a real one: physics, camera, the
//! policy in its own limited process, the MCAP recording, its upload, the video.

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use portal_protocol::{Role, Task};

async fn point(cells: usize, seconds: u64) -> f64 {
    let dir = tempfile::tempdir().unwrap();
    let mut config = portal::Config::embedded(dir.path().join("data"));
    config.bind = "127.0.0.1:0".parse().unwrap();
    config.sim_cells = 0;
    config.baselines = false;
    config.canary_trials = 0;
    config.starter_demos = 0;
    config.checker_exe = Some(env!("CARGO_BIN_EXE_portal").into());
    (config.submissions_per_day, config.concurrent_submissions, config.uploads_per_hour) = (1000, 1000, 1000);
    let server = portal::start(config).await.unwrap();
    let store = server.state.store.clone();
    let base = format!("http://{}", server.addr);
    let (_, token) = common::user_with_token(store.as_ref(), "bench", Role::Researcher).await;

    let tokens = common::register_robots(store.as_ref(), "rack", cells, "pouring").await;
    let token_file = dir.path().join("tokens");
    std::fs::write(&token_file, tokens.join("\n")).unwrap();
    let mut worker = Command::new(env!("CARGO_BIN_EXE_portal"))
        .args(["worker", "--server", &base, "--sim", "pouring", "--cells", &cells.to_string()])
        .arg("--token-file")
        .arg(&token_file)
        .arg("--spool-dir")
        .arg(dir.path().join("spool"))
        .env("RUST_LOG", "error")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stale = server.state.config.robot_stale_after_ms();
    loop {
        let now = portal_store::now_millis();
        let idle = store.robots().await.unwrap().iter().filter(|r| r.status(now, stale) == portal_protocol::api::RobotStatus::Idle).count();
        if idle == cells {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // More trials than the window can run (about 1 s each on a cell).
    let model = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/policies/valid.onnx")).unwrap();
    let package = portal_policy::package::write(&portal_policy::Manifest::example(Task::Pouring), &model);
    let client = reqwest::Client::new();
    let mut ids = Vec::new();
    for n in 0..(cells as u64 * seconds).div_ceil(36) + 1 {
        let form = reqwest::multipart::Form::new()
            .text("task", "pouring")
            .text("name", format!("rack {n}"))
            .part("package", reqwest::multipart::Part::bytes(package.clone()).file_name("p.tar.gz"));
        let res = client.post(format!("{base}/api/v1/submissions")).bearer_auth(&token).multipart(form).send().await.unwrap();
        assert_eq!(res.status(), 201);
        ids.push(res.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id);
    }
    let finished = async || {
        let mut n = 0;
        for id in &ids {
            n += store.trials(*id).await.unwrap().iter().filter(|t| t.state == portal_protocol::TrialState::Finished).count();
        }
        n
    };
    let (started, before) = (Instant::now(), finished().await);
    tokio::time::sleep(Duration::from_secs(seconds)).await;
    let done = finished().await - before;
    let per_minute = done as f64 * 60.0 / started.elapsed().as_secs_f64();
    let _ = worker.kill();
    let _ = worker.wait();
    server.shutdown().await.unwrap();
    per_minute
}

#[tokio::main]
async fn main() {
    let mut args = std::env::args().skip(1).filter(|a| a != "--bench");
    let seconds: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(60);
    let mut counts: Vec<usize> = args.filter_map(|a| a.parse().ok()).collect();
    if counts.is_empty() {
        counts = vec![1, 2, 4, 8];
    }
    println!("cores: {}", std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0));
    println!("| cells | trials/min | × one cell | per cell |");
    println!("|---|---|---|---|");
    let mut one = None;
    for cells in counts {
        let rate = point(cells, seconds).await;
        let base = *one.get_or_insert(rate / cells as f64);
        println!("| {cells} | {rate:.0} | {:.2} | {:.0} |", rate / base, rate / cells as f64);
    }
}
