//! Live connections of robot workers (`portal.worker.v1`).
//!
//! Each connection runs [`serve_socket`]: hello → welcome → heartbeats and reports until the
//! socket ends. The database holds the durable state (which connection is current, when it
//! last spoke); the [`WorkerHub`] holds this server's live sockets so a newer connection can
//! replace an older one and admins can send commands to a connected worker.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use portal_protocol::worker::{self, ServerMessage, WorkerMessage, close};
use portal_store::{Robot, now_millis};
use tokio::sync::{mpsc, watch};

use crate::app::AppState;

/// How long a worker has to say hello after the upgrade.
const HELLO_TIMEOUT: Duration = Duration::from_secs(10);
const MAX_CAMERAS: usize = 8;

#[derive(Debug)]
pub enum Command {
    Send(ServerMessage),
    Close(u16, String),
}

struct Link {
    connection_id: String,
    tx: mpsc::Sender<Command>,
    /// The newest teleop command (a slot, not a queue: the worker wants only the latest).
    teleop: watch::Sender<Option<ServerMessage>>,
}

#[derive(Default)]
pub struct WorkerHub {
    links: Mutex<HashMap<i64, Link>>,
    /// Set at shutdown: connections that arrive after it are sent away.
    closing: std::sync::atomic::AtomicBool,
}

impl WorkerHub {
    /// Makes `connection_id` the robot's live link on this server, closing an older one.
    fn register(&self, robot_id: i64, connection_id: &str) -> (mpsc::Receiver<Command>, watch::Receiver<Option<ServerMessage>>) {
        let (tx, rx) = mpsc::channel(16);
        let (teleop, teleop_rx) = watch::channel(None);
        let old = self.links.lock().expect("hub lock").insert(robot_id, Link { connection_id: connection_id.into(), tx, teleop });
        if let Some(old) = old {
            let _ = old.tx.try_send(Command::Close(close::REPLACED, "a newer connection for this robot took over".into()));
        }
        (rx, teleop_rx)
    }

    fn unregister(&self, robot_id: i64, connection_id: &str) {
        let mut links = self.links.lock().expect("hub lock");
        if links.get(&robot_id).is_some_and(|l| l.connection_id == connection_id) {
            links.remove(&robot_id);
        }
    }

    /// Delivers a command to the robot's worker if it is connected to this server.
    pub fn send(&self, robot_id: i64, command: Command) -> bool {
        let links = self.links.lock().expect("hub lock");
        links.get(&robot_id).is_some_and(|l| l.tx.try_send(command).is_ok())
    }

    /// Replaces the robot's pending teleop command with `command`; `false` when the robot's
    /// worker is not connected here.
    pub fn send_teleop_command(&self, robot_id: i64, command: ServerMessage) -> bool {
        let links = self.links.lock().expect("hub lock");
        links.get(&robot_id).is_some_and(|l| {
            l.teleop.send_replace(Some(command));
            true
        })
    }

    pub fn is_connected_here(&self, robot_id: i64) -> bool {
        self.links.lock().expect("hub lock").contains_key(&robot_id)
    }

    pub fn connected_here(&self) -> usize {
        self.links.lock().expect("hub lock").len()
    }

    /// Asks every worker to go away (server shutdown) and sends away any that connect after;
    /// they reconnect to another server, or to this one once it is back.
    pub fn close_all(&self, reason: &str) {
        self.closing.store(true, std::sync::atomic::Ordering::SeqCst);
        for link in self.links.lock().expect("hub lock").values() {
            let _ = link.tx.try_send(Command::Close(close::GOING_AWAY, reason.into()));
        }
    }
}

async fn send(socket: &mut WebSocket, msg: &ServerMessage) -> bool {
    socket.send(Message::Text(msg.encode().into())).await.is_ok()
}

/// Closes with `code` and `reason` (cut to the 123 bytes a close frame allows).
pub(crate) async fn close_with(socket: &mut WebSocket, code: u16, reason: &str) {
    // Close reasons are limited to 123 bytes by the WebSocket protocol.
    let mut reason = reason.to_owned();
    while reason.len() > 123 {
        reason.pop();
    }
    let _ = socket.send(Message::Close(Some(CloseFrame { code, reason: reason.into() }))).await;
}

/// Checks a hello against the registry: protocol version, tasks, cameras.
fn check_hello(robot: &Robot, msg: WorkerMessage) -> Result<(Vec<String>, String), (u16, String)> {
    let WorkerMessage::Hello { protocol, robot_type, sim, tasks, cameras, agent } = msg else {
        return Err((close::BAD_MESSAGE, "the first message must be hello".into()));
    };
    if protocol != worker::VERSION {
        return Err((
            close::UNSUPPORTED_VERSION,
            format!("this server speaks protocol {}; the worker announced {protocol}", worker::VERSION),
        ));
    }
    // A simulated worker holding a real robot's token (or the other way round) would put its
    // results on the wrong board.
    match portal_protocol::CellClass::of(&robot_type, sim) {
        Ok(c) if c == robot.cell_class => {}
        _ => {
            let what = if sim { "simulated" } else { "real" };
            return Err((
                close::BAD_MESSAGE,
                format!("robot is registered as a {} cell; the worker is a {what} {robot_type:.40} cell", robot.cell_class),
            ));
        }
    }
    let registered = robot.task_list();
    if let Some(t) = tasks.iter().find(|t| !t.parse().is_ok_and(|t| registered.contains(&t))) {
        return Err((close::BAD_MESSAGE, format!("robot is not registered for task {t:.40}")));
    }
    let bad_name = |c: &String| c.is_empty() || c.len() > 32 || !c.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_".contains(ch));
    if cameras.len() > MAX_CAMERAS || cameras.iter().any(bad_name) {
        return Err((close::BAD_MESSAGE, format!("at most {MAX_CAMERAS} cameras named with letters, digits, - and _")));
    }
    let agent: String = agent.chars().filter(|c| !c.is_control()).take(100).collect();
    Ok((cameras, agent))
}

pub async fn serve_socket(app: AppState, robot: Robot, mut socket: WebSocket) {
    let first = tokio::time::timeout(HELLO_TIMEOUT, socket.recv()).await;
    let hello = match first {
        Ok(Some(Ok(Message::Text(text)))) => {
            WorkerMessage::decode(&text).map_err(|e| (close::BAD_MESSAGE, e.to_string())).and_then(|m| check_hello(&robot, m))
        }
        Ok(Some(Ok(_))) => Err((close::BAD_MESSAGE, "the first message must be a hello text frame".into())),
        Ok(_) => return,
        Err(_) => Err((close::BAD_MESSAGE, "no hello within 10 s".into())),
    };
    let (cameras, agent) = match hello {
        Ok(h) => h,
        Err((code, reason)) => {
            tracing::warn!(robot_id = robot.id, code, %reason, "worker refused");
            close_with(&mut socket, code, &reason).await;
            return;
        }
    };

    if app.workers.closing.load(std::sync::atomic::Ordering::SeqCst) {
        close_with(&mut socket, close::GOING_AWAY, "server shutting down").await;
        return;
    }
    let connection_id = uuid::Uuid::new_v4().to_string();
    if let Err(e) = app.store.robot_connected(robot.id, &connection_id, &cameras, &agent, &app.relay_url(), now_millis()).await {
        tracing::error!(robot_id = robot.id, error = %e, "recording a worker connection failed");
        close_with(&mut socket, 1011, "server error; retry later").await;
        return;
    }
    let (mut commands, mut teleop_commands) = app.workers.register(robot.id, &connection_id);
    tracing::info!(robot_id = robot.id, robot = %robot.name, %agent, "worker connected");
    let interval = app.config.worker_heartbeat_ms;
    let welcome = ServerMessage::Welcome { robot_id: robot.id, name: robot.name.clone(), heartbeat_interval_ms: interval };
    let reason = if send(&mut socket, &welcome).await {
        run(&app, &robot, &connection_id, &mut socket, &mut commands, &mut teleop_commands, interval).await
    } else {
        "connection lost before welcome".to_owned()
    };
    // Nothing more reaches this connection: a trial sent now fails to send and stays queued.
    commands.close();
    if let Some(feed) = app.teleop.existing(robot.id) {
        feed.kick(None, "the robot's worker disconnected");
    }
    if let Err(e) = app.store.robot_disconnected(robot.id, &connection_id, &reason, now_millis()).await {
        tracing::error!(robot_id = robot.id, error = %e, "recording a worker disconnect failed");
    }
    // Last: a shutting-down server waits for this before it closes the database.
    app.workers.unregister(robot.id, &connection_id);
    tracing::info!(robot_id = robot.id, robot = %robot.name, %reason, "worker disconnected");
}

async fn trial_result(app: &AppState, robot: &Robot, trial_id: i64, lease_id: &str, report: portal_protocol::worker::TrialReport) {
    let outcome = crate::evaluation::trial_outcome(report);
    crate::evaluation::reports::accept(app, robot, trial_id, lease_id, outcome).await;
    app.notify_results();
    app.scheduler_wake.notify_one();
}

/// How long results are still recorded after a going-away close ([`drain_results`]): a
/// hundred busy workers on a loaded machine needed more than 2 s.
pub const DRAIN_AFTER_CLOSE: Duration = Duration::from_secs(5);

/// After a shutdown's close frame: a result the worker sent before it read the frame is
/// already on its way and would be lost with the connection (the worker believes it sent),
/// so results are still recorded until the worker answers the close, for
/// [`DRAIN_AFTER_CLOSE`] at most. Anything the worker had not sent yet stays in its outbox
/// for the next server.
async fn drain_results(app: &AppState, robot: &Robot, socket: &mut WebSocket) {
    let until = tokio::time::Instant::now() + DRAIN_AFTER_CLOSE;
    while let Ok(Some(Ok(msg))) = tokio::time::timeout_at(until, socket.recv()).await {
        let Message::Text(text) = msg else {
            if matches!(msg, Message::Close(_)) {
                return;
            }
            continue;
        };
        if let Ok(WorkerMessage::TrialResult { trial_id, lease_id, report }) = WorkerMessage::decode(&text) {
            tracing::info!(robot_id = robot.id, trial_id, "a result that crossed the shutdown is recorded");
            trial_result(app, robot, trial_id, &lease_id, report).await;
        }
    }
}

/// The message loop; returns why the connection ended.
async fn run(
    app: &AppState,
    robot: &Robot,
    connection_id: &str,
    socket: &mut WebSocket,
    commands: &mut mpsc::Receiver<Command>,
    teleop_commands: &mut watch::Receiver<Option<ServerMessage>>,
    interval_ms: u64,
) -> String {
    let deadline = Duration::from_millis(interval_ms * 3);
    loop {
        tokio::select! {
            incoming = tokio::time::timeout(deadline, socket.recv()) => {
                let msg = match incoming {
                    Err(_) => {
                        close_with(socket, close::HEARTBEAT_TIMEOUT, "no heartbeat in time").await;
                        return "heartbeat timeout".into();
                    }
                    Ok(None) => return "connection lost".into(),
                    Ok(Some(Err(e))) => return format!("connection error: {e}"),
                    Ok(Some(Ok(m))) => m,
                };
                let text = match msg {
                    Message::Text(t) => t,
                    Message::Ping(_) | Message::Pong(_) => continue,
                    Message::Close(_) => return "worker closed the connection".into(),
                    Message::Binary(frame) => {
                        match crate::teleop::relay_frame(app, robot.id, frame) {
                            Ok(()) => continue,
                            Err(why) => {
                                tracing::warn!(robot_id = robot.id, why, "protocol violation");
                                close_with(socket, close::BAD_MESSAGE, &why).await;
                                return "protocol violation (binary frame)".into();
                            }
                        }
                    }
                };
                match WorkerMessage::decode(&text) {
                    Ok(WorkerMessage::Heartbeat { busy, .. }) => {
                        match app.store.robot_heartbeat(robot.id, connection_id, busy, now_millis()).await {
                            Ok(true) if busy => {
                                if let Err(e) = app.store.renew_leases(robot.id, now_millis(), app.config.trial_lease_ms as i64).await {
                                    tracing::warn!(robot_id = robot.id, error = %e, "renewing trial leases failed");
                                }
                            }
                            Ok(true) => app.scheduler_wake.notify_one(),
                            Ok(false) => {
                                // The row no longer names this connection: replaced elsewhere or token rotated.
                                let revoked = app.store.robot(robot.id).await.ok().flatten().is_none_or(|r| r.connection_id.is_none());
                                let (code, why) = if revoked {
                                    (close::REVOKED, "the robot token was revoked")
                                } else {
                                    (close::REPLACED, "a newer connection for this robot took over")
                                };
                                close_with(socket, code, why).await;
                                return why.into();
                            }
                            Err(e) => tracing::warn!(robot_id = robot.id, error = %e, "recording a heartbeat failed"),
                        }
                    }
                    Ok(WorkerMessage::SelfCheck { passed, checks, .. }) => {
                        let detail = checks
                            .iter()
                            .take(32)
                            .map(|c| format!("{}: {}{}", c.name, if c.passed { "ok" } else { "FAILED" }, if c.detail.is_empty() { String::new() } else { format!(" ({})", c.detail) }))
                            .collect::<Vec<_>>()
                            .join("; ");
                        let detail: String = detail.chars().take(2000).collect();
                        match app.store.record_self_check(robot.id, passed, &detail).await {
                            Ok(r) if !passed => {
                                tracing::warn!(robot_id = robot.id, %detail, "self-check failed; robot quarantined");
                                app.alerts.robot_quarantined(&r, &format!("self-check failed: {detail}"));
                            }
                            Ok(_) => tracing::info!(robot_id = robot.id, "self-check passed"),
                            Err(e) => tracing::error!(robot_id = robot.id, error = %e, "recording a self-check failed"),
                        }
                    }
                    Ok(WorkerMessage::EpisodeRecorded { episode_id, reward_g, success, .. }) => {
                        tracing::info!(robot_id = robot.id, episode = %episode_id, reward_g, success, "episode recorded");
                    }
                    Ok(WorkerMessage::EpisodeFailed { error, .. }) => {
                        let error: String = error.chars().filter(|c| !c.is_control()).take(500).collect();
                        tracing::warn!(robot_id = robot.id, %error, "episode failed");
                        if let Err(e) = app.store.record_robot_event(robot.id, "episode_failed", &error).await {
                            tracing::error!(robot_id = robot.id, error = %e, "recording an episode failure failed");
                        }
                    }
                    Ok(WorkerMessage::TrialResult { trial_id, lease_id, report }) => trial_result(app, robot, trial_id, &lease_id, report).await,
                    Ok(WorkerMessage::Teleop { session_id, report }) => crate::teleop::relay_report(app, robot.id, &session_id, report).await,
                    Ok(WorkerMessage::Hello { .. }) => {
                        close_with(socket, close::BAD_MESSAGE, "hello was already sent").await;
                        return "protocol violation (second hello)".into();
                    }
                    Err(e) => {
                        let why = e.to_string();
                        tracing::warn!(robot_id = robot.id, %why, "undecodable worker message");
                        close_with(socket, close::BAD_MESSAGE, &why).await;
                        return "protocol violation (undecodable message)".into();
                    }
                }
            }
            Ok(()) = teleop_commands.changed() => {
                let command = teleop_commands.borrow_and_update().clone();
                if let Some(m) = command && !send(socket, &m).await {
                    return "connection lost".into();
                }
            }
            command = commands.recv() => match command {
                Some(Command::Send(m)) => {
                    if !send(socket, &m).await {
                        return "connection lost".into();
                    }
                }
                Some(Command::Close(code, why)) => {
                    close_with(socket, code, &why).await;
                    if code == close::GOING_AWAY {
                        drain_results(app, robot, socket).await;
                    }
                    return why;
                }
                None => return "server dropped the connection".into(),
            },
        }
    }
}
