//! Scheduler dispatch rate with 100 connected workers, against the database's own rate for the
//! same lease-and-finish transactions without any worker, in the same run.
//!
//! `cargo bench -p portal --bench dispatch` (workers, submissions and servers as arguments,
//! default 100, 10 and 1; with 2 servers on the same database the workers are spread over
//! both). Each worker speaks portal.worker.v1 over a real WebSocket and answers every trial
//! at once, so the measurement is the portal's scheduling path: lease, dispatch message,
//! result, settle. SQLite by default; `PORTAL_TEST_DATABASE_URL` for PostgreSQL.

mod common;
use common::{database, queued_submission};

use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use portal_protocol::Role;
use portal_protocol::worker::{ServerMessage, TrialReport, WorkerMessage};
use portal_store::TrialOutcome;
use tokio_tungstenite::tungstenite::Message;

/// Behaves as the real worker does on the wire: a heartbeat at the interval the server's
/// welcome names, and one as soon as a job is done (the cell is free again).
async fn worker(base: String, token: String, heartbeat_ms: u64, stop: tokio::sync::watch::Receiver<bool>) -> usize {
    let mut ws = common::connect_worker(&base, &token, "panda", "scooping").await;
    let mut seq = 0;
    let mut done = 0;
    let mut tick = tokio::time::interval(Duration::from_millis(heartbeat_ms));
    loop {
        tokio::select! {
            _ = tick.tick() => {
                seq += 1;
                if ws.send(Message::text(WorkerMessage::Heartbeat { seq, busy: false }.encode())).await.is_err() { return done }
                if *stop.borrow() { return done }
            }
            msg = ws.next() => match msg {
                Some(Ok(Message::Text(t))) => {
                    if let Ok(ServerMessage::RunTrial { trial_id, lease_id, .. }) = ServerMessage::decode(&t) {
                        // A result without a recording to check (a finished trial needs the
                        // recording it names: `evaluation/reports.rs`), so the measurement stays
                        // the scheduling path; `mixed_load` runs trials with their recordings.
                        let report = TrialReport::PolicyFailed { error: "bench".into(), episode_id: None, cause: None, loading: true };
                        let _ = ws.send(Message::text(WorkerMessage::TrialResult { trial_id, lease_id, report }.encode())).await;
                        seq += 1;
                        let _ = ws.send(Message::text(WorkerMessage::Heartbeat { seq, busy: false }.encode())).await;
                        done += 1;
                    }
                }
                Some(Ok(_)) => {}
                _ => return done,
            }
        }
    }
}

#[tokio::main]
async fn main() {
    let (workers, submissions): (usize, usize) = (common::arg(1, 100), common::arg(2, 10));
    let servers = common::arg(3, 1usize).max(1);
    let dir = tempfile::tempdir().unwrap();
    let mut config = portal::Config::embedded(dir.path());
    config.bind = "127.0.0.1:0".parse().unwrap();
    config.sim_cells = 0;
    // Canary blocks would be trials of their own on every new cell.
    config.canary_trials = 0;
    config.worker_heartbeat_ms = 2000;
    config.storage.database = database(dir.path(), "dispatch").await;
    let server = portal::start(config.clone()).await.unwrap();
    // More servers on the same database, each with its own data directory and scheduler.
    let mut others = Vec::new();
    for k in 1..servers {
        let mut c = config.clone();
        c.storage.data_dir = dir.path().join(format!("server-{k}"));
        others.push(portal::start(c).await.unwrap());
    }
    let store = server.state.store.clone();
    let base = format!("http://{}", server.addr);
    let bases: Vec<String> = std::iter::once(base.clone()).chain(others.iter().map(|s| format!("http://{}", s.addr))).collect();
    let input = portal::accounts::SignUp {
        email: "bench@example.org".into(),
        display_name: "bench".into(),
        password: "a long bench password".into(),
    };
    let user = portal::accounts::sign_up(store.as_ref(), input, Role::Admin, None).await.ok().unwrap();

    // Baseline: the same lease + finish transactions straight on the store, one robot.
    let (probe, _) = portal::robots::register(store.as_ref(), portal_store::AuditActor::CLI, "probe", "panda", true, &["scooping".into()])
        .await
        .ok()
        .unwrap();
    let trials = submissions * 36;
    store.ensure_board("scooping", &portal_protocol::CellClass::sim_default()).await.unwrap();
    for n in 0..submissions {
        store.create_submission(queued_submission(user.id, "scooping", n), None, portal_store::now_millis()).await.unwrap();
    }
    let started = Instant::now();
    let mut direct = 0;
    while let Some(t) = store
        .lease_trial(
            probe.id,
            &probe.cell_class,
            &[portal_protocol::Task::Scooping],
            "lease",
            portal_store::LeaseTerms { now: portal_store::now_millis(), lease_ms: 60_000, usage_window_ms: 86_400_000 },
        )
        .await
        .unwrap()
    {
        let outcome = TrialOutcome::Finished {
            reward_g: Some(1.0),
            success: Some(false),
            duration_ms: 1,
            inference_ms: None,
            episode_id: None,
            stop: None,
        };
        store.finish_trial(probe.id, t.id, "lease", outcome, None, 3, portal_store::now_millis()).await.unwrap();
        direct += 1;
    }
    let direct_rate = direct as f64 / started.elapsed().as_secs_f64();
    assert_eq!(direct, trials);

    // Through the scheduler, with `workers` connected cells.
    let tokens: Vec<String> =
        common::register_cells(store.as_ref(), "cell", workers, "panda", "scooping").await.into_iter().map(|(_, t)| t).collect();
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    // Workers spread evenly over the servers.
    let handles: Vec<_> = tokens
        .into_iter()
        .enumerate()
        .map(|(i, t)| tokio::spawn(worker(bases[i % bases.len()].clone(), t, config.worker_heartbeat_ms, stop.clone())))
        .collect();
    // Wait for every cell to be idle before the clock starts.
    let stale = server.state.config.robot_stale_after_ms();
    loop {
        let now = portal_store::now_millis();
        let idle = store
            .robots()
            .await
            .unwrap()
            .iter()
            .filter(|r| r.name.starts_with("cell-") && r.status(now, stale) == portal_protocol::api::RobotStatus::Idle)
            .count();
        if idle == workers {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut ids = Vec::new();
    for n in 0..submissions {
        ids.push(store.create_submission(queued_submission(user.id, "scooping", n), None, portal_store::now_millis()).await.unwrap().id);
    }
    server.state.signals.wake_scheduler();
    for s in &others {
        s.state.signals.wake_scheduler();
    }
    let started = Instant::now();
    loop {
        let mut all = true;
        for id in &ids {
            all &= store.submission(*id).await.unwrap().unwrap().state == portal_protocol::SubmissionState::Finished;
        }
        if all {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let elapsed = started.elapsed().as_secs_f64();
    let _ = stop_tx.send(true);
    let mut per_worker = Vec::new();
    for h in handles {
        per_worker.push(h.await.unwrap());
    }
    let busy = per_worker.iter().filter(|n| **n > 0).count();
    let rate = trials as f64 / elapsed;
    println!("backend: {}, servers: {servers}", store.backend());
    println!("direct store lease+finish (1 robot, no network): {direct_rate:.0} trials/s");
    println!(
        "scheduler with {workers} WebSocket workers: {trials} trials in {elapsed:.2} s = {rate:.0} trials/s ({busy} workers got work)"
    );
    println!("ratio scheduler/direct: {:.2}", rate / direct_rate);
    for s in others {
        s.shutdown().await.unwrap();
    }
    server.shutdown().await.unwrap();
}
