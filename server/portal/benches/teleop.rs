//! Teleoperation: relay round trip, watchdog, camera fan-out (`docs/benchmarks.md`).
//!
//! `cargo bench -p portal --bench teleop [-- sessions hz seconds watchers]` (default 20, 100, 5,
//! 10).
//!
//! Every client disables Nagle's algorithm, as the worker and a browser do.
//!
//! - **Relay**: `sessions` consoles each send commands at `hz` to their own robot, whose worker
//!   (a real WebSocket client speaking `portal.worker.v1`) echoes every command at once as a
//!   teleop state; a console's round trip is command → portal → worker → portal → console.
//!   Baseline in the same run: the same clients against a plain WebSocket echo server.
//! - **Between servers**: the same consoles opened on a second server of the portal (one
//!   database), which relays each to the first; against the local consoles' round trip.
//! - **Watchdog**: a console drives the in-process simulated cell and goes silent; the time
//!   from its last command to the first state in which the arm holds, against the 100 ms budget.
//! - **Fan-out**: the simulated cell's operator camera (15 fps, `OPERATOR_CAMERA_HZ`) to
//!   `watchers` watchers, one of which
//!   reads only every 250 ms: frames delivered to each, with the process's CPU and its resident
//!   memory sampled every 500 ms while they watch.

mod common;

use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use portal_protocol::teleop::{self, FromConsole, OperatorCommand, State, ToConsole, WorkerReport, WorkerRequest};
use portal_protocol::worker::{self, ServerMessage, WorkerMessage};
use portal_protocol::{RobotMode, Role};
use portal_store::AuditActor;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn summary(mut v: Vec<f64>) -> (f64, f64, usize) {
    v.sort_by(f64::total_cmp);
    (percentile(&v, 0.5), percentile(&v, 0.99), v.len())
}

fn command(seq: u64, sent_ms: f64) -> String {
    FromConsole::Command(OperatorCommand { seq, sent_ms, linear: [0.0; 3], angular: [0.0; 3], gripper: 0.0, deadman: false, rtt_ms: None })
        .encode()
}

/// A worker that answers every teleop command at once with a state echoing it.
async fn echo_worker(base: String, token: String) {
    let mut req = format!("{}/api/v1/worker", base.replace("http://", "ws://")).into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    req.headers_mut().insert("sec-websocket-protocol", worker::SUBPROTOCOL.parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async_with_config(req, None, true).await.unwrap();
    let hello = WorkerMessage::Hello {
        protocol: worker::VERSION,
        robot_type: "panda-sim".into(),
        tasks: vec!["scooping".into()],
        cameras: vec!["front".into()],
        sim: true,
        agent: "bench".into(),
    };
    ws.send(Message::text(hello.encode())).await.unwrap();
    let mut tick = tokio::time::interval(Duration::from_millis(1000));
    let mut hb = 0;
    loop {
        tokio::select! {
            _ = tick.tick() => {
                hb += 1;
                if ws.send(Message::text(WorkerMessage::Heartbeat { seq: hb, busy: false }.encode())).await.is_err() { return }
            }
            msg = ws.next() => match msg {
                Some(Ok(Message::Text(t))) => {
                    if let Ok(ServerMessage::Teleop { session_id, request: WorkerRequest::Command(c) }) = ServerMessage::decode(&t) {
                        let state = State {
                            step: c.seq, ack_seq: Some(c.seq), echo_sent_ms: Some(c.sent_ms), joints: [0.0; 7], gripper: 0.0,
                            ee_position: [0.3, 0.0, 0.6], ee_orientation: [0.0, 0.0, 0.0, 1.0], holding: None, clamped: Vec::new(),
                            recording: None, detail: String::new(), view: None, assist: None,
                        };
                        let m = WorkerMessage::Teleop { session_id, report: WorkerReport::State(Box::new(state)) };
                        if ws.send(Message::text(m.encode())).await.is_err() { return }
                    }
                }
                Some(Ok(_)) => {}
                _ => return,
            }
        }
    }
}

async fn console(base: &str, token: &str, robot_id: i64, query: &str) -> Ws {
    let mut req = format!("{}/api/v1/robots/{robot_id}/teleop{query}", base.replace("http://", "ws://")).into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    req.headers_mut().insert("sec-websocket-protocol", teleop::SUBPROTOCOL.parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async_with_config(req, None, true).await.unwrap();
    let _welcome = ws.next().await;
    ws
}

/// Sends at `hz` for `secs`, measuring each command's round trip from the echo carrying its
/// `sent_ms`. `state` tells an echo from other traffic.
async fn drive(ws: Ws, hz: u32, secs: f64, epoch: Instant, portal: bool) -> Vec<f64> {
    let (mut tx, mut rx) = ws.split();
    let sender = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / hz as f64));
        let end = Instant::now() + Duration::from_secs_f64(secs);
        let mut seq = 0;
        while Instant::now() < end {
            tick.tick().await;
            seq += 1;
            let text = command(seq, epoch.elapsed().as_secs_f64() * 1e3);
            if tx.send(Message::text(text)).await.is_err() {
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
        let _ = tx.close().await;
    });
    let mut rtts = Vec::new();
    let mut last = None;
    while let Some(Ok(m)) = rx.next().await {
        let Message::Text(t) = m else { continue };
        let sent = if portal {
            match ToConsole::decode(&t) {
                Ok(ToConsole::State(s)) if s.ack_seq != last => {
                    last = s.ack_seq;
                    s.echo_sent_ms
                }
                _ => None,
            }
        } else {
            serde_json::from_str::<serde_json::Value>(&t).ok().and_then(|v| v["sent_ms"].as_f64())
        };
        if let Some(sent) = sent {
            rtts.push(epoch.elapsed().as_secs_f64() * 1e3 - sent);
        }
    }
    let _ = sender.await;
    rtts
}

/// One console per robot through the server at `base`, all driven at once: their round trips.
async fn drive_consoles(base: &str, token: &str, robots: &[i64], hz: u32, secs: f64, epoch: Instant) -> Vec<f64> {
    let mut consoles = Vec::new();
    for &id in robots {
        let ws = console(base, token, id, "").await;
        consoles.push(tokio::spawn(drive(ws, hz, secs, epoch, true)));
    }
    futures::future::join_all(consoles).await.into_iter().flat_map(|r| r.unwrap()).collect()
}

/// The baseline: a WebSocket server that sends every text message straight back.
async fn echo_server() -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        while let Ok((tcp, _)) = listener.accept().await {
            tcp.set_nodelay(true).unwrap();
            tokio::spawn(async move {
                let Ok(mut ws) = tokio_tungstenite::accept_async(tcp).await else { return };
                while let Some(Ok(m)) = ws.next().await {
                    if m.is_text() && ws.send(m).await.is_err() {
                        return;
                    }
                }
            });
        }
    });
    format!("ws://{addr}")
}

fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let ticks = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn rss_mib() -> f64 {
    common::status_mib("VmRSS")
}

#[tokio::main]
async fn main() {
    let (sessions, hz, secs): (usize, u32, f64) = (common::arg(1, 20), common::arg(2, 100), common::arg(3, 5.0));
    let watchers_n: usize = common::arg(4, 10).max(2);
    let dir = tempfile::tempdir().unwrap();
    let mut config = common::quiet_config(dir.path());
    config.sim_cells = 1;
    // One user plays every watcher here: let all of them in (and the driving console).
    config.consoles = portal::teleop::hub::ConsoleLimits { per_robot: watchers_n + 1, per_user: watchers_n + 1 };
    let database = config.storage.database.clone();
    let server = portal::start(config).await.unwrap();
    let store = server.state.store.clone();
    let base = format!("http://{}", server.addr);
    let input =
        portal::accounts::SignUp { email: "op@example.org".into(), display_name: "op".into(), password: "a long bench password".into() };
    let admin = portal::accounts::sign_up(store.as_ref(), input, Role::Admin, None).await.ok().unwrap();
    let token = portal::accounts::issue_api_token(store.as_ref(), admin.id, "bench", None).await.ok().unwrap().1;

    // Relay: one echoing worker and one console per robot.
    let mut robots = Vec::new();
    for i in 0..sessions {
        let (robot, robot_token) =
            portal::robots::register(store.as_ref(), AuditActor::CLI, &format!("echo-{i}"), "panda-sim", true, &["scooping".into()])
                .await
                .ok()
                .unwrap();
        store.set_robot_mode(AuditActor::CLI, robot.id, RobotMode::Teleop, "bench").await.unwrap();
        tokio::spawn(echo_worker(base.clone(), robot_token));
        robots.push(robot.id);
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let epoch = Instant::now();
    let direct_url = echo_server().await;
    let mut direct = Vec::new();
    for _ in 0..sessions {
        let (ws, _) = tokio_tungstenite::connect_async_with_config(direct_url.as_str(), None, true).await.unwrap();
        direct.push(tokio::spawn(drive(ws, hz, secs, epoch, false)));
    }
    let direct: Vec<f64> = futures::future::join_all(direct).await.into_iter().flat_map(|r| r.unwrap()).collect();
    let relayed = drive_consoles(&base, &token, &robots, hz, secs, epoch).await;
    let (d50, d99, dn) = summary(direct);
    let (r50, r99, rn) = summary(relayed);
    println!("relay, {sessions} sessions at {hz} Hz for {secs} s:");
    println!("  direct WebSocket echo: p50 {d50:.3} ms  p99 {d99:.3} ms  ({dn} round trips)");
    println!("  portal relay:          p50 {r50:.3} ms  p99 {r99:.3} ms  ({rn} round trips)");
    println!("  portal adds:           p50 {:.3} ms  p99 {:.3} ms", r50 - d50, r99 - d99);

    // Relayed between servers: the same consoles opened on a second server of the portal (the
    // same database), which relays each to the server holding the robots' workers.
    let dir_b = tempfile::tempdir().unwrap();
    let mut config_b = common::quiet_config(dir_b.path());
    config_b.storage.database = database;
    let server_b = portal::start(config_b).await.unwrap();
    let base_b = format!("http://{}", server_b.addr);
    // The local consoles' control locks are released as they close.
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let across = drive_consoles(&base_b, &token, &robots, hz, secs, epoch).await;
    let (x50, x99, xn) = summary(across);
    println!("  relayed by a second server: p50 {x50:.3} ms  p99 {x99:.3} ms  ({xn} round trips)");
    println!("  the second server adds:     p50 {:.3} ms  p99 {:.3} ms to a local console", x50 - r50, x99 - r99);
    server_b.shutdown().await.unwrap();

    // Watchdog and fan-out on the in-process simulated cell.
    let cell = loop {
        let robots = store.robots().await.unwrap();
        if let Some(r) = robots.into_iter().find(|r| r.name.starts_with("sim-") && r.is_connected(portal_store::now_millis(), 5000)) {
            break r;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    store.set_robot_mode(AuditActor::CLI, cell.id, RobotMode::Teleop, "bench").await.unwrap();
    let mut ws = console(&base, &token, cell.id, "").await;
    // The session is open at the cell (its scene set up) once its first state arrives.
    loop {
        if let Some(Ok(Message::Text(t))) = ws.next().await
            && matches!(ToConsole::decode(&t), Ok(ToConsole::State(_)))
        {
            break;
        }
    }
    let mut held_after = Vec::new();
    let mut seq = 0;
    for _ in 0..20 {
        // Timed from the moment the last command left, not one control period later.
        let mut last = Instant::now();
        for _ in 0..10 {
            seq += 1;
            let c = OperatorCommand {
                seq,
                sent_ms: 0.0,
                linear: [0.0, 0.02, 0.0],
                angular: [0.0; 3],
                gripper: 0.0,
                deadman: true,
                rtt_ms: None,
            };
            ws.send(Message::text(FromConsole::Command(c).encode())).await.unwrap();
            last = Instant::now();
            tokio::time::sleep(Duration::from_millis(33)).await;
        }
        loop {
            match ws.next().await {
                Some(Ok(Message::Text(t))) => {
                    if let Ok(ToConsole::State(s)) = ToConsole::decode(&t)
                        && s.holding == Some(teleop::HoldReason::Watchdog)
                    {
                        held_after.push(last.elapsed().as_secs_f64() * 1e3);
                        break;
                    }
                }
                Some(Ok(_)) => {}
                _ => panic!("the console closed"),
            }
        }
    }
    let (w50, w99, wn) = summary(held_after);
    println!(
        "watchdog: the arm holds p50 {w50:.1} ms  max-of-{wn} p99 {w99:.1} ms after the last command (budget {} ms)",
        teleop::WATCHDOG_MS
    );

    // Fan-out: the operator console stays open (so frames flow); the watchers read them.
    let (frames_tx, frames_rx) = tokio::sync::oneshot::channel::<()>();
    let keep = tokio::spawn(async move {
        let mut frames_rx = frames_rx;
        let mut seq = 1000;
        loop {
            tokio::select! {
                _ = &mut frames_rx => return,
                m = ws.next() => if m.is_none() { return },
                _ = tokio::time::sleep(Duration::from_millis(33)) => {
                    seq += 1;
                    let c = OperatorCommand { seq, sent_ms: 0.0, linear: [0.0; 3], angular: [0.0; 3], gripper: 0.0, deadman: false, rtt_ms: None };
                    if ws.send(Message::text(FromConsole::Command(c).encode())).await.is_err() { return }
                }
            }
        }
    });
    let watch_secs = secs.max(5.0);
    let (cpu0, rss0, t0) = (cpu_seconds(), rss_mib(), Instant::now());
    let sampler = tokio::spawn(async move {
        let mut samples = Vec::new();
        let end = Instant::now() + Duration::from_secs_f64(watch_secs);
        while Instant::now() < end {
            tokio::time::sleep(Duration::from_millis(500)).await;
            samples.push(rss_mib());
        }
        samples
    });
    let mut watchers = Vec::new();
    for i in 0..watchers_n {
        let mut w = console(&base, &token, cell.id, "?watch=1").await;
        let slow = i == watchers_n - 1;
        watchers.push(tokio::spawn(async move {
            let end = Instant::now() + Duration::from_secs_f64(watch_secs);
            let mut frames = 0u64;
            while Instant::now() < end {
                match tokio::time::timeout(Duration::from_millis(500), w.next()).await {
                    Ok(Some(Ok(Message::Binary(_)))) => frames += 1,
                    Ok(Some(Ok(_))) => {}
                    Ok(_) => break,
                    Err(_) => {}
                }
                if slow {
                    tokio::time::sleep(Duration::from_millis(250)).await;
                }
            }
            frames as f64 / watch_secs
        }));
    }
    let fps: Vec<f64> = futures::future::join_all(watchers).await.into_iter().map(|r| r.unwrap()).collect();
    let (cpu1, rss1, wall) = (cpu_seconds(), rss_mib(), t0.elapsed().as_secs_f64());
    let samples = sampler.await.unwrap();
    let _ = frames_tx.send(());
    let _ = keep.await;
    let (slow_fps, mut fast) = (fps[watchers_n - 1], fps[..watchers_n - 1].to_vec());
    fast.sort_by(f64::total_cmp);
    let (lo, mid, hi) = (fast[0], fast[fast.len() / 2], fast[fast.len() - 1]);
    let (rss_lo, rss_hi) = samples.iter().fold((f64::MAX, 0f64), |(a, b), v| (a.min(*v), b.max(*v)));
    println!(
        "fan-out: {watchers_n} watchers of the operator camera ({} fps) for {watch_secs} s",
        portal_worker::teleop::OPERATOR_CAMERA_HZ
    );
    println!(
        "  frames/s of the {} full-speed watchers: min {lo:.1} median {mid:.1} max {hi:.1}; slow watcher (reads every 250 ms): {slow_fps:.1}",
        watchers_n - 1
    );
    println!(
        "  process CPU {:.0}% of one core (server, simulated cell and the watchers together), RSS {rss0:.0} → {rss1:.0} MiB (while watching: {rss_lo:.0}–{rss_hi:.0} MiB)",
        (cpu1 - cpu0) / wall * 100.0
    );
    server.shutdown().await.unwrap();
}
