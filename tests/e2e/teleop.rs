//! Teleoperation end to end: a real server with its in-process simulated cell (the ordinary
//! worker over loopback), and real WebSocket consoles speaking `portal.teleop.v1`.

use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use portal_protocol::teleop::{self, FrameHeader, FromConsole, HoldReason, Labels, OperatorCommand, State, ToConsole, Verdict};
use portal_protocol::{RobotMode, Role};
use portal_store::{AuditActor, EpisodeFilter};
use reqwest::StatusCode;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};

use crate::harness::*;

pub type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A server whose one simulated scooping cell is connected and in teleop mode.
pub async fn teleop_server() -> (TestServer, i64) {
    teleop_server_with(|_| {}).await
}

/// [`teleop_server`] with more settings.
pub async fn teleop_server_with(tweak: impl FnOnce(&mut portal::config::Config)) -> (TestServer, i64) {
    let t = TestServer::start_with(|c| {
        c.sim_cells = 1;
        tweak(c);
    })
    .await;
    let deadline = Instant::now() + Duration::from_secs(60);
    let robot = loop {
        let robots = t.store().robots().await.unwrap();
        if let Some(r) = robots.into_iter().find(|r| r.is_connected(portal_store::now_millis(), 5000)) {
            break r;
        }
        assert!(Instant::now() < deadline, "the simulated cell never connected");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    t.store().set_robot_mode(AuditActor::CLI, robot.id, RobotMode::Teleop, "test").await.unwrap();
    (t, robot.id)
}

pub async fn connect(t: &TestServer, token: &str, robot_id: i64, query: &str) -> Result<Ws, tungstenite::Error> {
    let url = format!("{}/api/v1/robots/{robot_id}/teleop{query}", t.base.replace("http://", "ws://"));
    let mut req = url.into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    req.headers_mut().insert("sec-websocket-protocol", teleop::SUBPROTOCOL.parse().unwrap());
    tokio_tungstenite::connect_async_with_config(req, None, true).await.map(|(ws, _)| ws)
}

/// What a console has seen so far.
#[derive(Default)]
pub struct Seen {
    pub states: Vec<(Instant, State)>,
    pub frames: Vec<FrameHeader>,
    pub notices: Vec<String>,
    pub episodes: Vec<ToConsole>,
    /// `control` messages: the session driving now, who, and what happened.
    pub controls: Vec<(Option<String>, String, String)>,
    pub closed: Option<String>,
}

/// Reads the console for `d`, or until `until` says enough.
pub async fn read_for(ws: &mut Ws, seen: &mut Seen, d: Duration, until: impl Fn(&Seen) -> bool) {
    let deadline = tokio::time::Instant::now() + d;
    while !until(seen) {
        let Ok(m) = tokio::time::timeout_at(deadline, ws.next()).await else { return };
        match m {
            Some(Ok(Message::Text(t))) => match ToConsole::decode(&t).expect("the portal speaks the protocol") {
                ToConsole::State(s) => seen.states.push((Instant::now(), s)),
                ToConsole::Notice { text, .. } => seen.notices.push(text),
                e @ ToConsole::Episode { .. } => seen.episodes.push(e),
                ToConsole::Control { session_id, operator, detail } => seen.controls.push((session_id, operator, detail)),
                w @ ToConsole::Welcome { .. } => panic!("a second welcome: {w:?}"),
            },
            Some(Ok(Message::Binary(b))) => seen.frames.push(FrameHeader::decode(&b).expect("a camera frame")),
            Some(Ok(Message::Close(f))) => {
                seen.closed = Some(f.map(|f| f.reason.to_string()).unwrap_or_default());
                return;
            }
            Some(Ok(_)) => {}
            None | Some(Err(_)) => {
                seen.closed.get_or_insert_with(String::new);
                return;
            }
        }
    }
}

pub async fn welcome(ws: &mut Ws) -> ToConsole {
    match ws.next().await {
        Some(Ok(Message::Text(t))) => ToConsole::decode(&t).unwrap(),
        other => panic!("expected a welcome, got {other:?}"),
    }
}

/// What this console claims its round trip is: nothing the portal's statistics may believe.
pub const CLAIMED_RTT_MS: f32 = 4321.0;

pub fn command(seq: u64, linear: [f32; 3], deadman: bool) -> String {
    let c = OperatorCommand { seq, sent_ms: seq as f64, linear, angular: [0.0; 3], gripper: 0.0, deadman, rtt_ms: Some(CLAIMED_RTT_MS) };
    FromConsole::Command(c).encode()
}

pub fn labels() -> Labels {
    Labels { task: "scooping".into(), target: "blue-round-bowl".into(), material: "rice".into(), location: "front-left".into() }
}

/// Starts a labelled take and waits (at most 20 s) until the cell records it. Meanwhile the
/// console keeps sending idle commands (no deadman) as a browser console does, so a cell slow
/// to set the take up never sees a console gone silent. Panics with what the console heard
/// when the take never starts.
pub async fn start_take(ws: &mut Ws, seen: &mut Seen, seq: u64) -> u64 {
    start_take_with(ws, seen, seq, None).await
}

/// [`start_take`] with a policy to drive it (an assisted take).
pub async fn start_take_with(ws: &mut Ws, seen: &mut Seen, seq: u64, policy: Option<teleop::AssistChoice>) -> u64 {
    ws.send(Message::text(FromConsole::StartEpisode { labels: labels(), policy }.encode())).await.unwrap();
    let recording = |s: &Seen| s.states.iter().any(|(_, s)| s.recording.is_some());
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut seq = seq;
    while !recording(seen) && seen.closed.is_none() && Instant::now() < deadline {
        read_for(ws, seen, Duration::from_millis(100), recording).await;
        if seen.closed.is_none() && ws.send(Message::text(command(seq, [0.0; 3], false))).await.is_err() {
            seen.closed.get_or_insert_with(String::new);
        }
        seq += 1;
    }
    assert!(recording(seen), "the take never started; closed: {:?}, notices: {:?}", seen.closed, seen.notices);
    seq
}

/// Drives at `linear` for `d` at `hz`, reading states meanwhile; returns the next sequence number.
pub async fn drive(ws: &mut Ws, seen: &mut Seen, seq: u64, linear: [f32; 3], d: Duration, hz: u32) -> u64 {
    send_for(ws, seen, seq, linear, true, d, hz).await
}

/// Sends `linear` with the deadman held or not for `d` at `hz`, reading states meanwhile;
/// returns the next sequence number.
pub async fn send_for(ws: &mut Ws, seen: &mut Seen, mut seq: u64, linear: [f32; 3], deadman: bool, d: Duration, hz: u32) -> u64 {
    let end = Instant::now() + d;
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / hz as f64));
    while Instant::now() < end {
        tick.tick().await;
        if let Err(e) = ws.send(Message::text(command(seq, linear, deadman))).await {
            panic!("the console was closed while driving ({e}); closed: {:?}, notices: {:?}", seen.closed, seen.notices);
        }
        seq += 1;
        read_for(ws, seen, Duration::from_millis(1), |_| false).await;
    }
    seq
}

/// Stops and keeps the running take with `verdict`, sending idle commands as a console does
/// until the cell reports it kept (uploaded); the kept episode's id and the next sequence number.
pub async fn save_take(ws: &mut Ws, seen: &mut Seen, mut seq: u64, verdict: Verdict) -> (String, u64) {
    let before = seen.episodes.len();
    ws.send(Message::text(FromConsole::StopEpisode { verdict }.encode())).await.unwrap();
    let kept = |s: &Seen| {
        s.episodes[before..].iter().find_map(|e| match e {
            ToConsole::Episode { episode_id: Some(id), .. } => Some(id.clone()),
            _ => None,
        })
    };
    loop {
        if let Some(id) = kept(seen) {
            return (id, seq);
        }
        read_for(ws, seen, Duration::from_millis(200), |s| kept(s).is_some()).await;
        assert!(seen.closed.is_none(), "the console closed before the take was kept: {:?}", seen.notices);
        ws.send(Message::text(command(seq, [0.0; 3], false))).await.unwrap();
        seq += 1;
    }
}

fn ee(s: &State) -> [f32; 3] {
    s.ee_position
}

/// How far the flange moved between two states, on its largest axis (m).
pub fn travel(a: &State, b: &State) -> f32 {
    a.ee_position.iter().zip(b.ee_position).map(|(p, q)| (p - q).abs()).fold(0.0, f32::max)
}

#[tokio::test]
async fn a_command_moves_the_arm_its_way_the_deadman_and_the_watchdog_hold_it() {
    let (t, robot_id) = teleop_server().await;
    let operator = t.create_user("op@example.org", Role::Operator).await;
    let token = t.token_for(&operator).await;
    let mut ws = connect(&t, &token, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, limits, .. } = welcome(&mut ws).await else { panic!("not in control") };
    assert_eq!(limits, teleop::Limits::PANDA);
    let mut seen = Seen::default();
    read_for(&mut ws, &mut seen, Duration::from_secs(20), |s| !s.states.is_empty() && !s.frames.is_empty()).await;
    let start = ee(&seen.states.last().expect("states stream").1);
    let frame = seen.frames[0];
    assert!(frame.width >= 64 && frame.height >= 48, "{frame:?}");

    // Forward at 10 cm/s for a second: the flange goes forward, not sideways or down.
    let seq = drive(&mut ws, &mut seen, 1, [0.1, 0.0, 0.0], Duration::from_secs(1), 30).await;
    read_for(&mut ws, &mut seen, Duration::from_millis(150), |_| false).await;
    let moved = ee(&seen.states.last().unwrap().1);
    let dx = moved[0] - start[0];
    // (The last command holds until the watchdog, and the arm, a dynamic one, settles after.)
    assert!(dx > 0.05 && dx < 0.15, "moved {dx} m forward");
    assert!((moved[1] - start[1]).abs() < 0.01 && (moved[2] - start[2]).abs() < 0.01, "{start:?} → {moved:?}");
    assert!(seen.states.iter().any(|(_, s)| s.holding.is_none()));

    // Releasing the deadman stops it at once: the (dynamic) arm comes to rest within a few
    // millimetres, and stays there.
    ws.send(Message::text(command(seq, [0.1, 0.0, 0.0], false))).await.unwrap();
    let n = seen.states.len();
    read_for(&mut ws, &mut seen, Duration::from_secs(2), |s| s.states.len() > n + 5).await;
    let after: Vec<&State> = seen.states[n + 2..].iter().map(|(_, s)| s).collect();
    assert!(after.iter().all(|s| s.holding == Some(HoldReason::Deadman)), "{after:?}");
    let coasted = after.iter().map(|s| travel(after[0], s)).fold(0.0, f32::max);
    assert!(coasted < 0.003, "the flange went on {:.1} mm after the deadman", coasted * 1e3);

    // The watchdog: drive, then go silent; the arm is still within the budget.
    let seq = drive(&mut ws, &mut seen, seq + 1, [0.0, 0.1, 0.0], Duration::from_millis(500), 30).await;
    let last_sent = Instant::now();
    let n = seen.states.len();
    read_for(&mut ws, &mut seen, Duration::from_secs(2), |s| s.states.len() > n + 10).await;
    // Counted in the cell's control steps from the one that first saw the last command (30 Hz:
    // 33 ms each), so a loaded machine's transport delays do not enter it: ~100 ms is 3 steps,
    // one more for the step the deadline falls in.
    let first_seen =
        (n.saturating_sub(30)..seen.states.len()).find(|i| seen.states[*i].1.ack_seq == Some(seq - 1)).expect("the last command arrived");
    let held =
        (first_seen..seen.states.len()).find(|i| seen.states[*i].1.holding == Some(HoldReason::Watchdog)).expect("the watchdog held");
    let steps = seen.states[held].1.step - seen.states[first_seen].1.step;
    eprintln!(
        "teleop watchdog: the arm held {steps} control steps ({} ms here) after the last command",
        (seen.states[held].0 - last_sent).as_millis()
    );
    let budget = (teleop::WATCHDOG_MS as f64 / (1000.0 / 30.0)).ceil() as u64 + 1;
    assert!(steps <= budget, "held only {steps} control steps after the last command (at most {budget})");
    // Held, the arm settles on its last target within a fraction of a second, then rests.
    read_for(&mut ws, &mut seen, Duration::from_secs(1), |_| false).await;
    let tail: Vec<&State> = seen.states[seen.states.len() - 5..].iter().map(|(_, s)| s).collect();
    let drift: Vec<f32> = tail.iter().map(|s| travel(tail[0], s)).collect();
    assert!(
        drift.iter().all(|d| *d < 0.0005),
        "the arm still moves: {drift:?} m, {:?}",
        tail.iter().map(|s| (s.holding, s.joints)).collect::<Vec<_>>()
    );
    // Round trips are echoed for the console's latency readout.
    assert!(seen.states.iter().any(|(_, s)| s.ack_seq == Some(seq - 1) && s.echo_sent_ms == Some((seq - 1) as f64)));
    t.stop().await;
}

#[tokio::test]
async fn a_dropped_console_stops_the_arm_and_keeps_the_take_marked_interrupted() {
    let (t, robot_id) = teleop_server().await;
    let operator = t.create_user("op@example.org", Role::Operator).await;
    let token = t.token_for(&operator).await;
    let mut ws = connect(&t, &token, robot_id, "").await.unwrap();
    welcome(&mut ws).await;
    let mut seen = Seen::default();
    let seq = start_take(&mut ws, &mut seen, 1).await;
    // Another operator watches the arm move.
    let watcher = t.create_user("watcher@example.org", Role::Operator).await;
    let mut ww = connect(&t, &t.token_for(&watcher).await, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: false, .. } = welcome(&mut ww).await else { panic!("the watcher drove") };
    let mut watched = Seen::default();
    tokio::join!(
        drive(&mut ws, &mut seen, seq, [0.0, 0.0, -0.05], Duration::from_millis(1500), 30),
        read_for(&mut ww, &mut watched, Duration::from_millis(1500), |_| false)
    );
    // The operator camera: the video camera's 320 × 240 view at 15 frames a second (every
    // other control step), with where it looks for consoles that drive as it shows.
    assert!(!seen.frames.is_empty() && seen.frames.iter().all(|f| (f.width, f.height) == (320, 240)), "{:?}", seen.frames.first());
    let view = seen.states.last().and_then(|(_, s)| s.view).expect("the state says where the camera looks");
    assert!(view.away[0] < -0.9 && view.right[1] > 0.9, "the front camera faces the robot from +x: {view:?}");
    // The browser vanishes: no close frame, the TCP connection just ends.
    drop(ws);
    let dropped = Instant::now();
    read_for(&mut ww, &mut watched, Duration::from_secs(3), |_| false).await;
    let moved = |i: usize, j: usize| travel(&watched.states[i].1, &watched.states[j].1);
    let before: Vec<usize> = (0..watched.states.len()).filter(|i| watched.states[*i].0 < dropped).collect();
    assert!(before.len() > 10 && moved(before[before.len() - 10], before[before.len() - 1]) > 0.002, "the arm was not moving");
    // The session ends at once: the cell no longer steps the arm, and the stream stops.
    let last = watched.states.last().unwrap().0;
    assert!(last < dropped + Duration::from_millis(500), "states went on {:?} after the drop", last - dropped);
    drop(ww);
    let deadline = Instant::now() + Duration::from_secs(60);
    let episode = loop {
        let found = t
            .store()
            .episodes(EpisodeFilter { source: Some(portal_protocol::EpisodeSource::Teleop), limit: 10, ..Default::default() })
            .await
            .unwrap();
        if let Some(e) = found.into_iter().next() {
            break e;
        }
        assert!(Instant::now() < deadline, "the interrupted take never arrived");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let meta: serde_json::Value = serde_json::from_str(&episode.metadata).unwrap();
    assert_eq!(meta["outcome"], "interrupted");
    assert_eq!(meta["end_reason"], "the console disconnected");
    assert_eq!(episode.operator_id, Some(operator.id));
    // The take's round trips are the portal's own measurements (ping and pong to the console,
    // command to acknowledging state from the cell), not what the console claimed.
    let ms = |k: &str| meta[k].as_str().and_then(|v| v.parse::<f64>().ok());
    assert!(meta["rtt_samples"].as_str().and_then(|v| v.parse::<u64>().ok()).unwrap_or(0) > 0, "{meta}");
    assert!(ms("rtt_p99_ms").is_some_and(|p| p < 1000.0 && p != f64::from(CLAIMED_RTT_MS)), "{meta}");
    assert_eq!((episode.target.as_str(), episode.material.as_str(), episode.location.as_str()), ("blue-round-bowl", "rice", "front-left"));
    assert!(episode.steps >= 40, "{} steps", episode.steps);
    // Its quality metrics are measured on ingest, and its review state follows from them.
    let q = portal::episodes::review::quality(&episode);
    eprintln!("quality of a WebSocket take: {q:?}");
    for (name, v) in [
        ("jerk", q.jerk_rms),
        ("idle", q.idle_share),
        ("late steps", q.latency_spike_share),
        ("dropped frames", q.dropped_frame_share),
        ("rtt", q.rtt_p99_ms),
        ("resampling", q.resampling_error_max_ms),
    ] {
        assert!(v.is_some_and(f64::is_finite), "{name} not measured: {q:?}");
    }
    assert_eq!(q.rtt_p99_ms, ms("rtt_p99_ms"), "the link's p99 is the recorded one");
    assert_eq!(q.duration_ratio, None, "no earlier takes to compare with");
    let expected = portal::episodes::review::automatic(episode.source, episode.qa_status, &q);
    assert_eq!((episode.review, episode.review_detail.clone()), expected, "{q:?}");
    // The lock is free again: the next console takes control at once.
    let mut again = connect(&t, &token, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut again).await else { panic!("the lock was not released") };

    // The recording is the operator's to download, and it is real MCAP with the raw commands.
    let api = t.api(&token);
    let res = api.get(t.url(&format!("/api/v1/episodes/{}/recording", episode.id))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let bytes = res.bytes().await.unwrap();
    let topics = portal_recording::reader::Contents::read(&bytes[..]).unwrap().counts();
    assert!(topics.get("/teleop/command").copied().unwrap_or(0) >= 40, "{topics:?}");
    assert!(topics.contains_key("/camera/front/rgb") && topics.contains_key("/robot/joint_states"), "{topics:?}");
    // The take's video is the operator camera's, at its rate: one frame every other step (down
    // to every fourth where the loop ran late: a due frame is skipped, never two in a row).
    let videos = topics.get("/video/front/rgb").copied().unwrap_or(0) as i64;
    assert!(videos <= (episode.steps + 1) / 2 + 1 && videos >= episode.steps / 4 - 1, "{videos} video frames for {} steps", episode.steps);
    assert_eq!(meta["video_hz"], "15");
    let res = api.get(t.url(&format!("/api/v1/episodes/{}/video", episode.id))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    if let Some(p) = crate::video::ffprobe(&res.bytes().await.unwrap()) {
        assert_eq!((p.codec.as_str(), p.width, p.height), ("h264", 320, 240), "{p:?}");
        assert!((i64::from(p.frames) - videos).abs() <= 1, "{p:?} for {videos} recorded frames");
    }
    // Another operator cannot see it.
    let other = t.create_user("other@example.org", Role::Operator).await;
    let other_token = t.token_for(&other).await;
    let res = t.api(&other_token).get(t.url(&format!("/api/v1/episodes/{}/recording", episode.id))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::NOT_FOUND);
    t.stop().await;
}

#[tokio::test]
async fn hostile_commands_are_clamped_or_refused_without_disturbing_anyone() {
    let (t, robot_id) = teleop_server().await;
    let operator = t.create_user("op@example.org", Role::Operator).await;
    let token = t.token_for(&operator).await;
    let watcher_user = t.create_user("watch@example.org", Role::Operator).await;
    let mut ws = connect(&t, &token, robot_id, "").await.unwrap();
    welcome(&mut ws).await;
    let mut watcher = connect(&t, &t.token_for(&watcher_user).await, robot_id, "?watch=1").await.unwrap();
    let ToConsole::Welcome { control: false, .. } = welcome(&mut watcher).await else { panic!("a watcher got control") };
    let mut seen = Seen::default();
    read_for(&mut ws, &mut seen, Duration::from_secs(20), |s| !s.states.is_empty()).await;

    // Garbage of every kind is refused with a notice; the connection and the arm carry on.
    let huge = format!(r#"{{"type":"stop_episode","verdict":{{"notes":"{}"}}}}"#, "x".repeat(8000));
    for bad in
        ["not json".to_owned(), r#"{"type":"self_destruct"}"#.into(), command(1, [0.1, 0.0, 0.0], true).replace("0.1", "1e300"), huge]
    {
        ws.send(Message::text(bad)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(1100)).await;
    }
    ws.send(Message::binary(vec![0u8; 64])).await.unwrap();
    read_for(&mut ws, &mut seen, Duration::from_secs(2), |s| s.notices.len() >= 3).await;
    assert!(seen.notices.iter().any(|n| n.contains("refused")), "{:?}", seen.notices);
    let (_, s) = seen.states.last().unwrap();
    assert_ne!(s.holding, None, "garbage moved the arm");

    // Held-out labels are refused before anything is recorded.
    let held_out = Labels { location: "front-right".into(), ..labels() };
    ws.send(Message::text(FromConsole::StartEpisode { labels: held_out, policy: None }.encode())).await.unwrap();
    read_for(&mut ws, &mut seen, Duration::from_secs(2), |s| s.notices.iter().any(|n| n.contains("held out"))).await;
    assert!(seen.notices.iter().any(|n| n.contains("held out")), "{:?}", seen.notices);

    // A huge step is clamped to the per-step limit, and a 1 kHz flood is thinned to the rate
    // limit while the watcher keeps receiving and the server keeps answering.
    let mut seq = start_take(&mut ws, &mut seen, 100).await;
    let flood_from = seq;
    let before = ee(&seen.states.last().unwrap().1);
    let n = seen.states.len();
    let mut watched = Seen::default();
    let flood_start = Instant::now();
    while flood_start.elapsed() < Duration::from_secs(1) {
        for _ in 0..10 {
            ws.send(Message::text(command(seq, [1e6, 0.0, 0.0], true))).await.unwrap();
            seq += 1;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
        read_for(&mut ws, &mut seen, Duration::from_millis(1), |_| false).await;
        read_for(&mut watcher, &mut watched, Duration::from_millis(1), |_| false).await;
    }
    let flood_secs = flood_start.elapsed().as_secs_f64();
    let health = reqwest::get(t.url("/healthz")).await.unwrap();
    assert_eq!(health.status(), StatusCode::OK);
    read_for(&mut ws, &mut seen, Duration::from_millis(300), |_| false).await;
    let steps: Vec<_> = seen.states[n..].iter().map(|(_, s)| s).collect();
    assert!(steps.iter().any(|s| s.clamped.iter().any(|c| c == "speed")), "no clamping reported");
    // The filter bounds each step's target to 1 cm from where the flange is (`safety.rs`, at
    // the nominal period whatever the load); what the states show is the dynamic arm under
    // impedance control following it, which can carry a few millimetres past a target it
    // was pulled towards at full speed (seen: 14 mm in one step under a loaded test run).
    for w in steps.windows(2) {
        let d: f32 = (0..3).map(|i| (w[1].ee_position[i] - w[0].ee_position[i]).powi(2)).sum::<f32>().sqrt();
        assert!(d <= 1.5 * teleop::Limits::PANDA.max_step_m * (w[1].step - w[0].step) as f32 + 1e-3, "a step of {d} m");
    }
    let after = steps.last().unwrap().ee_position;
    assert!(after[0] > before[0], "the arm did not move under the clamped command");
    read_for(&mut watcher, &mut watched, Duration::from_millis(300), |_| false).await;
    assert!(watched.states.len() >= 15, "the watcher got {} states during the flood", watched.states.len());
    // The watcher cannot drive.
    watcher.send(Message::text(command(1, [0.1, 0.0, 0.0], true))).await.unwrap();
    read_for(&mut watcher, &mut watched, Duration::from_secs(2), |s| !s.notices.is_empty()).await;
    assert!(watched.notices.iter().any(|n| n.contains("watching")), "{:?}", watched.notices);

    // The take records what the portal dropped.
    let verdict = Verdict { success: Some(false), reward_g: None, notes: "flood test".into() };
    ws.send(Message::text(FromConsole::StopEpisode { verdict }.encode())).await.unwrap();
    read_for(&mut ws, &mut seen, Duration::from_secs(60), |s| {
        s.episodes.iter().any(|e| matches!(e, ToConsole::Episode { outcome: Some(_), .. }))
    })
    .await;
    let Some(ToConsole::Episode { episode_id: Some(id), outcome: Some(teleop::TakeOutcome::Saved), .. }) =
        seen.episodes.iter().find(|e| matches!(e, ToConsole::Episode { outcome: Some(_), .. }))
    else {
        panic!("{:?}", seen.episodes)
    };
    let e = t.store().episode(id).await.unwrap().unwrap();
    let meta: serde_json::Value = serde_json::from_str(&e.metadata).unwrap();
    let dropped: f64 = meta["commands_dropped"].as_str().unwrap().parse().unwrap();
    // Whatever rate this machine reached, everything above 100 Hz (plus a burst of 10) was dropped.
    let (sent, secs) = ((seq - flood_from) as f64, flood_secs);
    let allowed = 100.0 * (secs + 0.2) + 10.0;
    assert!(sent > 300.0, "the flood only reached {sent} commands in {secs} s");
    assert!(dropped >= sent - allowed, "{dropped} of {sent} commands in {secs:.2} s dropped; at most {allowed} may pass");
    assert_eq!(e.notes, "flood test");
    t.stop().await;
}

#[tokio::test]
async fn locks_modes_e_stop_take_over_and_who_may_open_the_console() {
    let (t, robot_id) = teleop_server().await;
    let a = t.create_user("a@example.org", Role::Operator).await;
    let b = t.create_user("b@example.org", Role::Operator).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let researcher = t.create_user("r@example.org", Role::Researcher).await;
    let (ta, tb, tadmin) = (t.token_for(&a).await, t.token_for(&b).await, t.token_for(&admin).await);

    // Researchers and anonymous users cannot open the console or its socket.
    let tr = t.token_for(&researcher).await;
    assert!(matches!(connect(&t, &tr, robot_id, "").await, Err(tungstenite::Error::Http(r)) if r.status() == 403));
    let anon = format!("{}/api/v1/robots/{robot_id}/teleop", t.base.replace("http://", "ws://"));
    let mut req = anon.into_client_request().unwrap();
    req.headers_mut().insert("sec-websocket-protocol", teleop::SUBPROTOCOL.parse().unwrap());
    assert!(matches!(tokio_tungstenite::connect_async(req).await, Err(tungstenite::Error::Http(r)) if r.status() == 401));
    let rb = t.session_for(&researcher).await;
    assert_eq!(rb.get(&format!("/robots/{robot_id}/teleop")).await.status(), StatusCode::FORBIDDEN);
    // A browser session from another site is refused (the cookie would ride along).
    let secret = t.session_secret(&a).await;
    let mut req = format!("{}/api/v1/robots/{robot_id}/teleop", t.base.replace("http://", "ws://")).into_client_request().unwrap();
    req.headers_mut().insert("cookie", format!("portal_session={secret}").parse().unwrap());
    req.headers_mut().insert("origin", "http://evil.example".parse().unwrap());
    req.headers_mut().insert("sec-websocket-protocol", teleop::SUBPROTOCOL.parse().unwrap());
    assert!(matches!(tokio_tungstenite::connect_async(req).await, Err(tungstenite::Error::Http(r)) if r.status() == 403));

    // One operator drives; the second is told who and since when, and watches.
    let mut wa = connect(&t, &ta, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut wa).await else { panic!("a should drive") };
    let mut wb = connect(&t, &tb, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: false, operator, .. } = welcome(&mut wb).await else { panic!("b must not drive") };
    assert!(operator.starts_with("a@example.org since "), "{operator}");
    let mut seen_b = Seen::default();
    read_for(&mut wb, &mut seen_b, Duration::from_secs(5), |s| !s.notices.is_empty()).await;
    assert!(seen_b.notices[0].starts_with("in use by a@example.org since "), "{:?}", seen_b.notices);

    // A robot in teleop mode is never leased a trial, and it cannot leave evaluation while one runs.
    let lease = t
        .store()
        .lease_trial(
            robot_id,
            &portal_protocol::CellClass::sim_default(),
            &[portal_protocol::Task::Scooping],
            "l",
            portal_store::LeaseTerms { now: portal_store::now_millis(), lease_ms: 1000, usage_window_ms: 1000 },
        )
        .await
        .unwrap();
    assert!(lease.is_none());

    // An admin takes over; a (still sending, as a console does) is told and loses control.
    wa.send(Message::text(command(1, [0.0; 3], false))).await.unwrap();
    let mut wadmin = connect(&t, &tadmin, robot_id, "?take_over=1").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut wadmin).await else { panic!("the admin should drive") };
    let mut seen_a = Seen::default();
    read_for(&mut wa, &mut seen_a, Duration::from_secs(5), |s| s.closed.is_some()).await;
    assert!(seen_a.notices.iter().any(|n| n.contains("taken over by admin@example.org")), "{:?}", seen_a.notices);
    // An operator's take_over is ignored: b still only watches.
    let mut wb2 = connect(&t, &tb, robot_id, "?take_over=1").await.unwrap();
    let ToConsole::Welcome { control: false, .. } = welcome(&mut wb2).await else { panic!("an operator took over") };

    // The admin's e-stop from the robot page ends the session (that a commanded arm holds at
    // once, on any server, is `stops.rs`'s to show).
    let browser = t.session_for(&admin).await;
    let res = browser.submit(&format!("/admin/robots/{robot_id}"), &format!("/admin/robots/{robot_id}/estop"), &[]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    let mut seen_admin = Seen::default();
    read_for(&mut wadmin, &mut seen_admin, Duration::from_secs(5), |s| s.closed.is_some()).await;
    assert!(seen_admin.notices.iter().any(|n| n.contains("e-stopped by admin@example.org")), "{:?}", seen_admin.notices);
    let events = t.store().robot_events(robot_id, 30).await.unwrap();
    assert!(events.iter().any(|e| e.kind == "teleop_estop"), "{events:?}");

    // Back in evaluation mode, a console only watches; an unknown mode is refused.
    let res =
        browser.submit(&format!("/admin/robots/{robot_id}"), &format!("/admin/robots/{robot_id}/mode"), &[("mode", "evaluation")]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    assert_eq!(t.store().robot(robot_id).await.unwrap().unwrap().mode, RobotMode::Evaluation);
    let mut wc = connect(&t, &ta, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: false, .. } = welcome(&mut wc).await else { panic!("drove a robot in evaluation mode") };
    let mut seen_c = Seen::default();
    read_for(&mut wc, &mut seen_c, Duration::from_secs(5), |s| !s.notices.is_empty()).await;
    assert!(seen_c.notices[0].contains("evaluation mode"), "{:?}", seen_c.notices);
    let res = browser.submit(&format!("/admin/robots/{robot_id}"), &format!("/admin/robots/{robot_id}/mode"), &[("mode", "flying")]).await;
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
    t.stop().await;
}

#[tokio::test]
async fn a_console_on_another_server_of_the_portal_is_relayed_to_the_robots_server() {
    let (a, robot_id) = teleop_server().await;
    let db = a.config.storage.database.clone();
    let b = TestServer::start_with(|c| c.storage.database = db).await;
    let operator = a.create_user("op@example.org", Role::Operator).await;
    let token = a.token_for(&operator).await;
    // The robot's worker is connected to A; the console goes to B.
    let mut ws = connect(&b, &token, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut ws).await else { panic!("not in control through B") };
    let mut seen = Seen::default();
    read_for(&mut ws, &mut seen, Duration::from_secs(20), |s| !s.states.is_empty() && !s.frames.is_empty()).await;
    let start = ee(&seen.states.last().expect("states through B").1);
    drive(&mut ws, &mut seen, 1, [0.1, 0.0, 0.0], Duration::from_millis(800), 30).await;
    read_for(&mut ws, &mut seen, Duration::from_millis(150), |_| false).await;
    let moved = ee(&seen.states.last().unwrap().1);
    assert!(moved[0] - start[0] > 0.04, "{start:?} → {moved:?}");
    // The lock is the same one: a console on A now only watches.
    let other = a.create_user("other@example.org", Role::Operator).await;
    let mut on_a = connect(&a, &a.token_for(&other).await, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: false, .. } = welcome(&mut on_a).await else { panic!("two consoles drive") };
    // Closing the relayed console releases the lock on A.
    ws.close(None).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while a.store().active_teleop_session(robot_id, portal_store::now_millis()).await.unwrap().is_some() {
        assert!(Instant::now() < deadline, "the relayed console's lock was not released");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // A browser session through B is relayed too, its origin checked by B.
    let secret = a.session_secret(&operator).await;
    let mut req = format!("{}/api/v1/robots/{robot_id}/teleop", b.base.replace("http://", "ws://")).into_client_request().unwrap();
    req.headers_mut().insert("cookie", format!("portal_session={secret}").parse().unwrap());
    req.headers_mut().insert("origin", b.base.parse().unwrap());
    req.headers_mut().insert("sec-websocket-protocol", teleop::SUBPROTOCOL.parse().unwrap());
    let (mut browser, _) = tokio_tungstenite::connect_async_with_config(req, None, true).await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut browser).await else { panic!("the browser session was not relayed") };
    b.stop().await;
    a.stop().await;
}

#[tokio::test]
async fn a_console_that_goes_silent_loses_the_lock_and_the_arm_holds() {
    let (t, robot_id) = teleop_server().await;
    let operator = t.create_user("op@example.org", Role::Operator).await;
    let token = t.token_for(&operator).await;
    let mut ws = connect(&t, &token, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut ws).await else { panic!("not in control") };
    let mut seen = Seen::default();
    drive(&mut ws, &mut seen, 1, [0.05, 0.0, 0.0], Duration::from_millis(300), 30).await;
    // The socket stays open but nothing more is sent (a frozen tab, a half-open link).
    let silent = Instant::now();
    read_for(&mut ws, &mut seen, Duration::from_secs(12), |s| s.closed.is_some()).await;
    assert!(seen.closed.is_some(), "the silent console kept the lock");
    assert!(silent.elapsed() >= Duration::from_secs(5), "ended after only {:?}", silent.elapsed());
    assert!(seen.notices.iter().any(|n| n.contains("went silent")), "{:?}", seen.notices);
    assert!(seen.states.iter().rev().take(5).all(|(_, s)| s.holding == Some(HoldReason::Watchdog)));
    assert!(t.store().active_teleop_session(robot_id, portal_store::now_millis()).await.unwrap().is_none());
    t.stop().await;
}

/// A console that closes its WebSocket, a watcher's or the driver's, gets the close answered at
/// once (an ordinary client otherwise waits out its close timeout).
#[tokio::test]
async fn a_consoles_close_is_answered_at_once() {
    let (t, robot_id) = teleop_server().await;
    let operator = t.create_user("op@example.org", Role::Operator).await;
    let watcher = t.create_user("watch@example.org", Role::Operator).await;
    let (op_token, watch_token) = (t.token_for(&operator).await, t.token_for(&watcher).await);
    let mut driving = connect(&t, &op_token, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut driving).await else { panic!("no control") };
    let mut watching = connect(&t, &watch_token, robot_id, "?watch=1").await.unwrap();
    let ToConsole::Welcome { control: false, .. } = welcome(&mut watching).await else { panic!("a watcher got control") };
    for (who, ws) in [("the watcher", &mut watching), ("the driver", &mut driving)] {
        let started = Instant::now();
        ws.send(Message::Close(None)).await.unwrap();
        // What is still on its way may come first; then the server's close frame.
        let answered = tokio::time::timeout(Duration::from_secs(3), async {
            while let Some(Ok(m)) = ws.next().await {
                if matches!(m, Message::Close(_)) {
                    return true;
                }
            }
            false
        })
        .await;
        assert_eq!(answered, Ok(true), "{who}'s close was not answered");
        assert!(started.elapsed() < Duration::from_secs(1), "{who}'s close took {:?}", started.elapsed());
    }
    t.stop().await;
}

/// A robot of a family the portal has no limits or kinematics for is not teleoperated: the
/// console is told why and closed, and nothing reaches its worker.
#[tokio::test]
async fn a_robot_family_without_limits_is_not_teleoperated() {
    let t = TestServer::start().await;
    let (robot_id, token) = t.register_robot_as("ur5-1", &["pouring"], "ur5", false).await;
    let _cell = crate::scheduling::FakeCell::connect_as(&t.base, &token, "pouring", "ur5", false).await;
    t.store().set_robot_mode(AuditActor::CLI, robot_id, RobotMode::Teleop, "test").await.unwrap();
    let operator = t.create_user("op@example.org", Role::Operator).await;
    let mut ws = connect(&t, &t.token_for(&operator).await, robot_id, "").await.unwrap();
    let mut said = Vec::new();
    let closed = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(Ok(m)) = ws.next().await {
            match m {
                Message::Text(text) => said.push(text.to_string()),
                Message::Close(_) => return true,
                _ => {}
            }
        }
        false
    })
    .await;
    assert_eq!(closed, Ok(true), "{said:?}");
    assert!(said.iter().any(|s| s.contains("no limits or kinematics for ur5 robots")), "{said:?}");
    assert!(t.store().active_teleop_session(robot_id, portal_store::now_millis()).await.unwrap().is_none());
    t.stop().await;
}

#[tokio::test]
async fn a_watcher_stops_the_arm_every_console_hears_who_drives_and_takes_are_numbered_on() {
    let (t, robot_id) = teleop_server().await;
    let a = t.create_user("a@example.org", Role::Operator).await;
    let b = t.create_user("b@example.org", Role::Operator).await;
    let (ta, tb) = (t.token_for(&a).await, t.token_for(&b).await);
    let mut wa = connect(&t, &ta, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, session_id: Some(first_session), .. } = welcome(&mut wa).await else {
        panic!("a should drive")
    };
    let mut wb = connect(&t, &tb, robot_id, "?watch=1").await.unwrap();
    let ToConsole::Welcome { control: false, .. } = welcome(&mut wb).await else { panic!("b must watch") };
    let (mut seen_a, mut seen_b) = (Seen::default(), Seen::default());

    // A watcher's command is refused, saying the Stop button still works.
    wb.send(Message::text(command(1, [0.1, 0.0, 0.0], true))).await.unwrap();
    read_for(&mut wb, &mut seen_b, Duration::from_secs(5), |s| !s.notices.is_empty()).await;
    assert!(seen_b.notices.iter().any(|n| n.contains("cannot drive") && n.contains("Stop")), "{:?}", seen_b.notices);

    // a drives forward, holding the deadman throughout; b presses Stop meanwhile. The arm holds
    // (stopped) while a still holds the deadman, and both consoles are told who stopped it.
    let stop = FromConsole::Stop {}.encode();
    let seq = drive(&mut wa, &mut seen_a, 1, [0.1, 0.0, 0.0], Duration::from_millis(1000), 30).await;
    read_for(&mut wa, &mut seen_a, Duration::from_secs(10), |s| s.states.len() > 5).await;
    assert!(travel(&seen_a.states[0].1, &seen_a.states.last().unwrap().1) > 0.01, "the arm was not moving first");
    let moving = seen_a.states.len();
    let seq = tokio::join!(drive(&mut wa, &mut seen_a, seq, [0.1, 0.0, 0.0], Duration::from_millis(2000), 30), async {
        wb.send(Message::text(stop.clone())).await.unwrap();
        read_for(&mut wb, &mut seen_b, Duration::from_secs(2), |s| s.notices.iter().any(|n| n.contains("stopped the arm"))).await;
    })
    .0;
    let first_stopped =
        moving + seen_a.states[moving..].iter().position(|(_, s)| s.holding == Some(HoldReason::Stopped)).expect("the arm never stopped");
    let held: Vec<&State> = seen_a.states[first_stopped..].iter().map(|(_, s)| s).collect();
    assert!(held.len() > 20, "{} states after the stop", held.len());
    assert!(held.iter().all(|s| s.holding == Some(HoldReason::Stopped)), "the stop did not hold while the deadman stayed held");
    assert!(travel(held[0], held[held.len() - 1]) < 0.003, "the arm moved after the watcher's stop");
    read_for(&mut wa, &mut seen_a, Duration::from_secs(2), |s| s.notices.iter().any(|n| n.contains("stopped the arm"))).await;
    for notices in [&seen_a.notices, &seen_b.notices] {
        assert!(notices.iter().any(|n| n.starts_with("b@example.org (watching) stopped the arm")), "{notices:?}");
    }
    let events = t.store().robot_events(robot_id, 30).await.unwrap();
    assert!(events.iter().any(|e| e.kind == "teleop_watcher_stop" && e.detail.contains("b@example.org")), "{events:?}");
    // Released and pressed again, the deadman re-arms the arm for its driver.
    ws_send(&mut wa, command(seq, [0.0; 3], false)).await;
    read_for(&mut wa, &mut seen_a, Duration::from_millis(200), |_| false).await;
    let before = seen_a.states.last().unwrap().1.clone();
    let seq = drive(&mut wa, &mut seen_a, seq + 1, [0.1, 0.0, 0.0], Duration::from_millis(1000), 30).await;
    assert!(travel(&before, &seen_a.states.last().unwrap().1) > 0.01, "the arm did not re-arm");

    // The gripper closes without the deadman (no motion key held), and the arm stays put
    // (measured once the dynamic arm has settled from the drive).
    ws_send(&mut wa, command(seq, [0.0; 3], false)).await;
    read_for(&mut wa, &mut seen_a, Duration::from_millis(600), |_| false).await;
    let seq = seq + 1;
    let before = seen_a.states.last().unwrap().1.clone();
    let mut tick = tokio::time::interval(Duration::from_millis(33));
    for s in 0..45 {
        tick.tick().await;
        let c =
            OperatorCommand { seq: seq + s, sent_ms: 0.0, linear: [0.0; 3], angular: [0.0; 3], gripper: 1.0, deadman: false, rtt_ms: None };
        ws_send(&mut wa, FromConsole::Command(c).encode()).await;
        read_for(&mut wa, &mut seen_a, Duration::from_millis(1), |_| false).await;
    }
    read_for(&mut wa, &mut seen_a, Duration::from_millis(300), |_| false).await;
    let after = &seen_a.states.last().unwrap().1;
    assert!(
        after.gripper >= 0.5 && before.gripper < 0.5,
        "the gripper did not close without the deadman: {} → {}",
        before.gripper,
        after.gripper
    );
    assert!(travel(&before, after) < 0.003, "the arm moved without the deadman");

    // A take, then a new session: its take is numbered on, not from 1.
    ws_send(&mut wa, FromConsole::StartEpisode { labels: labels(), policy: None }.encode()).await;
    read_for(&mut wa, &mut seen_a, Duration::from_secs(20), |s| !s.episodes.is_empty()).await;
    assert!(matches!(seen_a.episodes[0], ToConsole::Episode { take: 1, outcome: None, .. }), "{:?}", seen_a.episodes);
    ws_send(&mut wa, FromConsole::DiscardEpisode {}.encode()).await;
    read_for(&mut wa, &mut seen_a, Duration::from_secs(20), |s| s.episodes.len() >= 2).await;

    // a leaves: the watcher hears that no one drives, and why.
    let _ = wa.close(None).await;
    read_for(&mut wb, &mut seen_b, Duration::from_secs(5), |s| s.controls.iter().any(|c| c.0.is_none())).await;
    let ended = seen_b.controls.iter().find(|c| c.0.is_none()).unwrap_or_else(|| panic!("{:?}", seen_b.controls));
    assert!(ended.2.contains("the console disconnected"), "{ended:?}");
    // With no one driving, a watcher's Stop says there is nothing to stop.
    ws_send(&mut wb, stop.clone()).await;
    read_for(&mut wb, &mut seen_b, Duration::from_secs(5), |s| s.notices.iter().any(|n| n.contains("nothing to stop"))).await;
    assert!(seen_b.notices.iter().any(|n| n.contains("nothing to stop")), "{:?}", seen_b.notices);

    let mut wa2 = connect(&t, &ta, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, session_id: Some(second_session), .. } = welcome(&mut wa2).await else {
        panic!("a should drive again")
    };
    assert_ne!(first_session, second_session);
    read_for(&mut wb, &mut seen_b, Duration::from_secs(5), |s| s.controls.iter().any(|c| c.0.as_deref() == Some(second_session.as_str())))
        .await;
    assert!(
        seen_b.controls.iter().any(|c| c.0.as_deref() == Some(second_session.as_str()) && c.1 == "a@example.org"),
        "{:?}",
        seen_b.controls
    );
    let mut seen_a2 = Seen::default();
    // As the console does, it records once the arm's state flows.
    read_for(&mut wa2, &mut seen_a2, Duration::from_secs(20), |s| !s.states.is_empty()).await;
    ws_send(&mut wa2, FromConsole::StartEpisode { labels: labels(), policy: None }.encode()).await;
    read_for(&mut wa2, &mut seen_a2, Duration::from_secs(20), |s| !s.episodes.is_empty()).await;
    assert!(
        matches!(seen_a2.episodes.first(), Some(ToConsole::Episode { take: 2, outcome: None, .. })),
        "{:?} {:?}",
        seen_a2.episodes,
        seen_a2.notices
    );

    // Taken over, the driver is told directly what happened, by whom and who drives now.
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let mut wadmin = connect(&t, &t.token_for(&admin).await, robot_id, "?take_over=1").await.unwrap();
    let ToConsole::Welcome { control: true, session_id: Some(admin_session), .. } = welcome(&mut wadmin).await else {
        panic!("the admin should drive")
    };
    read_for(&mut wa2, &mut seen_a2, Duration::from_secs(5), |s| s.closed.is_some()).await;
    assert!(
        seen_a2.controls.iter().any(|c| c.0.as_deref() == Some(admin_session.as_str())
            && c.1 == "admin@example.org"
            && c.2 == "taken over by admin@example.org"),
        "{:?}",
        seen_a2.controls
    );
    // The new driver's console gets the arm's state once the replaced session has kept its
    // take and self-checked the arm (it sends commands at rest meanwhile, as a browser's does).
    let mut seen_admin = Seen::default();
    let (mut seq, deadline) = (1, Instant::now() + Duration::from_secs(60));
    while seen_admin.states.is_empty() && seen_admin.closed.is_none() && Instant::now() < deadline {
        seq = drive(&mut wadmin, &mut seen_admin, seq, [0.0; 3], Duration::from_millis(300), 10).await;
    }
    assert!(!seen_admin.states.is_empty(), "the admin's console gets no state: {:?} {:?}", seen_admin.notices, seen_admin.closed);
    let before = seen_admin.states.last().unwrap().1.clone();
    drive(&mut wadmin, &mut seen_admin, seq, [0.1, 0.0, 0.0], Duration::from_millis(1000), 30).await;
    assert!(travel(&before, &seen_admin.states.last().unwrap().1) > 0.01, "the admin could not drive after taking over");
    t.stop().await;
}

async fn ws_send(ws: &mut Ws, text: String) {
    ws.send(Message::text(text)).await.unwrap();
}

/// The states seen since index `from` (an assisted take's), with who drove each.
fn assisted_since(seen: &Seen, from: usize) -> Vec<(&State, &teleop::AssistState)> {
    seen.states[from..].iter().filter_map(|(_, s)| Some((s, s.assist.as_ref()?))).collect()
}

#[tokio::test]
async fn a_policy_drives_an_assisted_take_the_deadman_takes_over_at_once_and_every_step_says_who_drove() {
    use portal_protocol::teleop::AssistChoice;
    use portal_protocol::worker::Controller;
    let (t, robot_id) = teleop_server().await;
    let operator = t.create_user("assisted@example.org", Role::Operator).await;
    let token = t.token_for(&operator).await;
    let mut ws = connect(&t, &token, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, policies, .. } = welcome(&mut ws).await else { panic!("not driving") };
    let expert = AssistChoice::Baseline { controller: Controller::Expert };
    assert!(policies.iter().any(|p| p.choice == expert), "the simulated cell offers its expert: {policies:?}");
    let mut seen = Seen::default();

    // What may not drive a take is refused with the reason, and nothing starts.
    for (choice, said) in [
        (AssistChoice::Submission { id: 987_654 }, "submission not found"),
        (AssistChoice::Baseline { controller: Controller::Zero }, "has no built-in zero"),
    ] {
        ws.send(Message::text(FromConsole::StartEpisode { labels: labels(), policy: Some(choice) }.encode())).await.unwrap();
        read_for(&mut ws, &mut seen, Duration::from_secs(5), |s| s.notices.iter().any(|n| n.contains(said))).await;
        assert!(seen.notices.iter().any(|n| n.contains("the take was not started") && n.contains(said)), "{:?}", seen.notices);
    }
    // Someone else's submission is as unknown as a missing one, and one still running cannot drive.
    let researcher = t.create_user("researcher@example.org", Role::Researcher).await;
    let private = crate::episodes::submit_example(&t, &t.token_for(&researcher).await, "private").await;
    ws.send(Message::text(FromConsole::StartEpisode { labels: labels(), policy: Some(AssistChoice::Submission { id: private }) }.encode()))
        .await
        .unwrap();
    read_for(&mut ws, &mut seen, Duration::from_secs(5), |s| s.notices.iter().filter(|n| n.contains("submission not found")).count() > 1)
        .await;
    assert_eq!(seen.notices.iter().filter(|n| n.contains("submission not found")).count(), 2, "{:?}", seen.notices);
    assert!(seen.states.iter().all(|(_, s)| s.recording.is_none()), "a refused take started");

    // The scripted expert drives while the console sends commands without the deadman.
    let seq = start_take_with(&mut ws, &mut seen, 1, Some(expert)).await;
    let from = seen.states.len();
    let seq = send_for(&mut ws, &mut seen, seq, [0.0; 3], false, Duration::from_millis(1500), 30).await;
    let driven = assisted_since(&seen, from);
    assert!(driven.len() > 20 && driven.iter().all(|(_, a)| !a.intervention && a.policy == "builtin:expert"), "{:?}", driven.last());
    assert!(driven.iter().rev().take(10).all(|(_, a)| a.paused.is_none()), "the policy did not drive: {:?}", driven.last());
    assert!(travel(driven[0].0, driven[driven.len() - 1].0) > 0.01, "the policy did not move the arm");
    // Taking over with the deadman and no motion: the policy's commands stop at once, the arm holds.
    let from = seen.states.len();
    let seq = send_for(&mut ws, &mut seen, seq, [0.0; 3], true, Duration::from_millis(1000), 30).await;
    let taken = assisted_since(&seen, from);
    let first = taken.iter().position(|(_, a)| a.intervention).expect("the operator never drove");
    assert!(first <= 3, "the take-over came {first} states late");
    let held = &taken[first + 1..];
    assert!(held.len() > 15 && held.iter().all(|(_, a)| a.intervention), "{:?}", held.last());
    // It settles at the last target it was given (at most one step away: the arm under
    // impedance control lags its target), and nothing the policy commands moves it after.
    let (settling, settled) = (travel(held[0].0, held[8].0), travel(held[8].0, held[held.len() - 1].0));
    assert!(settling < 0.012 && settled < 0.002, "the arm moved while the operator held it: {settling} m, then {settled} m");
    // Releasing the deadman hands back: the policy drives again.
    let from = seen.states.len();
    let seq = send_for(&mut ws, &mut seen, seq, [0.0; 3], false, Duration::from_millis(1500), 30).await;
    let back = assisted_since(&seen, from);
    let again = back.iter().position(|(_, a)| !a.intervention && a.paused.is_none()).expect("the policy never drove again");
    assert!(again <= 3, "handing back came {again} states late");
    assert!(travel(back[again].0, back[back.len() - 1].0) > 0.005, "the policy did not move the arm again");
    let shown = back.last().unwrap().1.intervention_steps;

    // Saved with a success label; it is catalogued as an assisted take of this operator.
    let verdict = Verdict { success: Some(true), reward_g: None, notes: "corrected once".into() };
    let (id, seq) = save_take(&mut ws, &mut seen, seq, verdict).await;
    let e = t.store().episode(&id).await.unwrap().unwrap();
    assert_eq!((e.source, e.operator_id, e.success), (portal_protocol::EpisodeSource::Assisted, Some(operator.id), Some(true)));
    let meta: serde_json::Value = serde_json::from_str(&e.metadata).unwrap();
    assert_eq!((meta["assist_policy"].as_str(), meta["policy"].as_str()), (Some("builtin:expert"), Some("builtin:expert")), "{meta}");
    let number = |k: &str| meta[k].as_str().and_then(|v| v.parse::<u64>().ok()).unwrap_or_else(|| panic!("{k}: {meta}"));
    let (interventions, policy_steps) = (number("intervention_steps"), number("policy_steps"));
    assert!(
        interventions >= shown && (20..=40).contains(&interventions),
        "{interventions} operator steps in about a second ({shown} shown)"
    );
    assert!(policy_steps > 60, "{policy_steps} policy steps");

    // The recording says who drove each step: the operator's steps are one run, where the
    // take-over was, and the policy's action is recorded beside the operator's.
    let bytes = t.api(&token).get(t.url(&format!("/api/v1/episodes/{}/recording", e.id))).send().await.unwrap().bytes().await.unwrap();
    let mut reader = portal_recording::Reader::new(&bytes[..]);
    let mut flags = Vec::new();
    while let Some(m) = reader.next_message().unwrap() {
        if *m.topic() == portal_recording::Topic::TeleopCommand {
            let c: portal_recording::TeleopCommand = m.decode().unwrap();
            assert_eq!(c.policy.as_ref().map(Vec::len), Some(8), "the policy's action is recorded every step");
            flags.push(c.intervention);
        }
    }
    assert_eq!(flags.iter().filter(|f| **f).count() as u64, interventions);
    let runs = flags.windows(2).filter(|w| w[0] != w[1]).count();
    assert_eq!(runs, 2, "one take-over and one hand-back");
    assert_eq!(flags.len() as i64, e.steps, "one command per step");
    // The share the operator drove is measured on ingest, from the steps themselves.
    let q = portal::episodes::review::quality(&e);
    assert_eq!(q.intervention_share, Some(((interventions as f64 / flags.len() as f64) * 1000.0).round() / 1000.0), "{q:?}");
    assert_eq!(q.intervention_steps, Some(interventions), "{q:?}");
    // The Python MCAP reader sees the same steps.
    if let Some(python) = crate::datasets::python() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("take.mcap");
        std::fs::write(&path, &bytes).unwrap();
        let script = "import json, sys\nfrom mcap.reader import make_reader\n\
            flags = [json.loads(m.data)['intervention'] for _, _, m in make_reader(open(sys.argv[1], 'rb')).iter_messages(topics=['/teleop/command'])]\n\
            print(json.dumps(flags))";
        let out = std::process::Command::new(python).arg("-c").arg(script).arg(&path).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let read: Vec<bool> = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(read, flags);
    }
    // The take list shows it like any other take.
    let mine =
        t.store().episodes(EpisodeFilter { operator_id: Some(operator.id), takes_only: true, limit: 10, ..Default::default() }).await;
    assert_eq!(mine.unwrap().len(), 1);

    // An uploaded ONNX policy drives too, once its submission is finished and on a public
    // board: the cell fetches its package through the session (robot token) and runs it in its
    // limited child process, as in a trial.
    let example = reqwest::get(t.url("/api/v1/tasks/scooping/example-policy")).await.unwrap().bytes().await.unwrap();
    let form = reqwest::multipart::Form::new()
        .text("task", "scooping")
        .text("name", "example scooper")
        .part("package", reqwest::multipart::Part::bytes(example.to_vec()).file_name("p.tar"));
    let res = t.api(&t.token_for(&researcher).await).post(t.url("/api/v1/submissions")).multipart(form).send().await.unwrap();
    let created: portal_protocol::api::SubmissionCreated = res.json().await.unwrap();
    let onnx = AssistChoice::Submission { id: created.id };
    ws.send(Message::text(FromConsole::StartEpisode { labels: labels(), policy: Some(onnx.clone()) }.encode())).await.unwrap();
    read_for(&mut ws, &mut seen, Duration::from_secs(5), |s| s.notices.iter().filter(|n| n.contains("submission not found")).count() > 2)
        .await;
    assert_eq!(
        seen.notices.iter().filter(|n| n.contains("submission not found")).count(),
        3,
        "an unfinished entry is not shown: {:?}",
        seen.notices
    );
    t.execute_sql(&format!("UPDATE submissions SET state = 'finished', finished_at = 1 WHERE id = {}", created.id)).await;
    // Another robot cannot fetch the package, nor this one for another session.
    let (_, other_robot) = t.register_robot("bystander", &["scooping"]).await;
    let session = t.store().active_teleop_session(robot_id, portal_store::now_millis()).await.unwrap().unwrap().id;
    for path in [format!("/api/v1/worker/teleop/{session}/package"), "/api/v1/worker/teleop/not-a-session/package".to_owned()] {
        let res = t.api(&other_robot).get(t.url(&path)).send().await.unwrap();
        assert_eq!(res.status(), StatusCode::FORBIDDEN, "{path}");
    }
    let seq = start_take_with(&mut ws, &mut seen, seq, Some(onnx)).await;
    let from = seen.states.len();
    let seq = send_for(&mut ws, &mut seen, seq, [0.0; 3], false, Duration::from_millis(1500), 30).await;
    let driven = assisted_since(&seen, from);
    assert!(
        driven.iter().rev().take(10).all(|(_, a)| a.paused.is_none() && a.policy == format!("submission #{}", created.id)),
        "{:?}",
        driven.last()
    );
    let (id, _) = save_take(&mut ws, &mut seen, seq, Verdict { success: None, reward_g: None, notes: String::new() }).await;
    let e = t.store().episode(&id).await.unwrap().unwrap();
    let meta: serde_json::Value = serde_json::from_str(&e.metadata).unwrap();
    let sub = t.store().submission(created.id).await.unwrap().unwrap();
    assert_eq!(meta["policy"].as_str(), Some(sub.package_sha256.as_str()), "{meta}");
    assert!(meta["policy_queries"].as_str().and_then(|v| v.parse::<u64>().ok()).unwrap_or(0) > 0, "{meta}");
    assert_eq!(meta["intervention_steps"], "0");
    t.stop().await;
}

/// The refusal of a console the robot has no place for: 429 with the reason, before the
/// WebSocket opens.
async fn refused_console(t: &TestServer, token: &str, robot_id: i64) -> String {
    match connect(t, token, robot_id, "?watch=1").await {
        Err(tungstenite::Error::Http(res)) => {
            assert_eq!(res.status(), 429);
            let body: serde_json::Value = serde_json::from_slice(res.body().as_deref().unwrap_or_default()).unwrap();
            assert_eq!(body["code"], "consoles_full", "{body}");
            body["error"].as_str().unwrap_or_default().to_owned()
        }
        other => panic!("expected a refusal, got {:?}", other.map(|_| "an open console")),
    }
}

#[tokio::test]
async fn a_robot_serves_a_bounded_number_of_consoles_in_all_and_to_one_user() {
    let (t, robot_id) = teleop_server_with(|c| c.consoles = portal::teleop::hub::ConsoleLimits { per_robot: 3, per_user: 2 }).await;
    let a = t.token_for(&t.create_user("many@example.org", Role::Operator).await).await;
    let b = t.token_for(&t.create_user("other@example.org", Role::Operator).await).await;
    let c = t.token_for(&t.create_user("third@example.org", Role::Operator).await).await;
    let mut first = connect(&t, &a, robot_id, "?watch=1").await.unwrap();
    welcome(&mut first).await;
    let mut second = connect(&t, &a, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut second).await else { panic!("the driver got no control") };
    assert!(refused_console(&t, &a, robot_id).await.contains("the most one user may"));
    let mut others = connect(&t, &b, robot_id, "?watch=1").await.unwrap();
    welcome(&mut others).await;
    assert!(refused_console(&t, &c, robot_id).await.contains("3 consoles open, the most it serves"));
    // The consoles let in are not disturbed: the driver still gets the robot's state.
    let mut seen = Seen::default();
    read_for(&mut second, &mut seen, Duration::from_secs(20), |s| !s.states.is_empty()).await;
    // A console that closes gives its place back.
    first.close(None).await.unwrap();
    drop(first);
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut again = loop {
        match connect(&t, &c, robot_id, "?watch=1").await {
            Ok(ws) => break ws,
            Err(e) => assert!(Instant::now() < deadline, "the closed console's place never came back: {e}"),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    welcome(&mut again).await;
}
