//! One worker connection (`portal.worker.v1`): hello → welcome → heartbeats and reports until
//! the socket ends. [`serve_socket`] runs the handshake and the loop; [`Connection`] holds the
//! loop's state with one method per event (a message from the worker, a command from this
//! server), so each answer reads on its own.

use std::time::Duration;

use axum::extract::ws::{Message, WebSocket};
use portal_protocol::text::printable;
use portal_protocol::worker::{self, ServerMessage, WorkerMessage, close};
use portal_store::{Robot, Store, now_millis};
use tokio::sync::{mpsc, watch};

use super::hub::{WorkerCommand, WorkerHub, close_with};
use crate::alerts::Alerts;
use crate::evaluation::reports::Reports;
use crate::signals::Signals;
use crate::teleop::Teleop;

/// How long a worker has to say hello after the upgrade.
const HELLO_TIMEOUT: Duration = Duration::from_secs(10);
const MAX_CAMERAS: usize = 8;

/// How long results are still recorded after a going-away close ([`Connection::drain_results`]):
/// a hundred busy workers on a loaded machine needed more than 2 s.
pub const DRAIN_AFTER_CLOSE: Duration = Duration::from_secs(5);

/// What a worker connection uses of this server.
#[derive(Clone)]
pub struct WorkerLinks {
    pub store: std::sync::Arc<dyn Store>,
    pub hub: std::sync::Arc<WorkerHub>,
    pub teleop: Teleop,
    pub reports: Reports,
    pub signals: std::sync::Arc<Signals>,
    pub alerts: Alerts,
    /// How other servers reach this one (`robots.connected_via`).
    pub relay_url: String,
    /// `--remote-failed-starts`: unreachable starts in a row that pause a remote policy.
    pub remote_failed_starts: i64,
    pub heartbeat_ms: u64,
    pub trial_lease_ms: i64,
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
    Ok((cameras, printable(&agent, 100)))
}

/// Reads the hello, registers the connection, runs it, and records how it ended.
pub async fn serve_socket(links: WorkerLinks, robot: Robot, mut socket: WebSocket) {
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

    if links.hub.is_closing() {
        close_with(&mut socket, close::GOING_AWAY, "server shutting down").await;
        return;
    }
    let connection_id = uuid::Uuid::new_v4().to_string();
    if let Err(e) = links.store.robot_connected(robot.id, &connection_id, &cameras, &agent, &links.relay_url, now_millis()).await {
        tracing::error!(robot_id = robot.id, error = %e, "recording a worker connection failed");
        close_with(&mut socket, 1011, "server error; retry later").await;
        return;
    }
    let (commands, teleop_commands) = links.hub.register(robot.id, &connection_id);
    tracing::info!(robot_id = robot.id, robot = %robot.name, %agent, "worker connected");
    let welcome = ServerMessage::Welcome { robot_id: robot.id, name: robot.name.clone(), heartbeat_interval_ms: links.heartbeat_ms };
    let mut connection = Connection { links, robot, connection_id, socket, commands, teleop_commands, heartbeat: None, next_busy: None };
    let reason = if connection.send(&welcome).await { connection.run().await } else { "connection lost before welcome".to_owned() };
    connection.end(&reason).await;
}

/// A registered connection and the loop's state.
struct Connection {
    links: WorkerLinks,
    robot: Robot,
    connection_id: String,
    socket: WebSocket,
    commands: mpsc::Receiver<WorkerCommand>,
    teleop_commands: watch::Receiver<Option<ServerMessage>>,
    /// The heartbeat being recorded: a database write, run beside the loop so the teleop
    /// states behind it in the socket never wait for it.
    heartbeat: Option<tokio::task::JoinHandle<Heartbeat>>,
    /// The busy flag of a heartbeat that arrived meanwhile (only the newest one matters; they
    /// are recorded in order, one at a time).
    next_busy: Option<bool>,
}

/// What recording a heartbeat found.
enum Heartbeat {
    Recorded,
    /// The robot's row names another connection: this one ends with this close code and reason.
    Superseded(u16, &'static str),
}

/// What an event leaves the loop to do.
enum Next {
    Continue,
    /// The connection ends, for this reason.
    End(String),
}

impl Connection {
    async fn send(&mut self, msg: &ServerMessage) -> bool {
        self.socket.send(Message::Text(msg.encode().into())).await.is_ok()
    }

    /// The message loop; returns why the connection ended.
    async fn run(&mut self) -> String {
        let deadline = Duration::from_millis(self.links.heartbeat_ms * 3);
        loop {
            let next = tokio::select! {
                incoming = tokio::time::timeout(deadline, self.socket.recv()) => match incoming {
                    Err(_) => {
                        close_with(&mut self.socket, close::HEARTBEAT_TIMEOUT, "no heartbeat in time").await;
                        Next::End("heartbeat timeout".into())
                    }
                    Ok(None) => Next::End("connection lost".into()),
                    Ok(Some(Err(e))) => Next::End(format!("connection error: {e}")),
                    Ok(Some(Ok(m))) => self.on_frame(m).await,
                },
                Ok(()) = self.teleop_commands.changed() => {
                    let command = self.teleop_commands.borrow_and_update().clone();
                    match command {
                        Some(m) if !self.send(&m).await => Next::End("connection lost".into()),
                        _ => Next::Continue,
                    }
                }
                command = self.commands.recv() => self.on_command(command).await,
                done = async { self.heartbeat.as_mut().expect("guarded by is_some").await }, if self.heartbeat.is_some() => {
                    self.heartbeat = None;
                    self.on_heartbeat_recorded(done).await
                }
            };
            if let Next::End(why) = next {
                return why;
            }
        }
    }

    /// A frame from the worker.
    async fn on_frame(&mut self, msg: Message) -> Next {
        let text = match msg {
            Message::Text(t) => t,
            Message::Ping(_) | Message::Pong(_) => return Next::Continue,
            Message::Close(_) => return Next::End("worker closed the connection".into()),
            Message::Binary(frame) => return self.on_camera_frame(frame).await,
        };
        match WorkerMessage::decode(&text) {
            Ok(msg) => self.on_message(msg).await,
            Err(e) => {
                let why = e.to_string();
                tracing::warn!(robot_id = self.robot.id, %why, "undecodable worker message");
                close_with(&mut self.socket, close::BAD_MESSAGE, &why).await;
                Next::End("protocol violation (undecodable message)".into())
            }
        }
    }

    async fn on_camera_frame(&mut self, frame: bytes::Bytes) -> Next {
        match self.links.teleop.relay_frame(self.robot.id, frame) {
            Ok(()) => Next::Continue,
            Err(why) => {
                tracing::warn!(robot_id = self.robot.id, why, "protocol violation");
                close_with(&mut self.socket, close::BAD_MESSAGE, &why).await;
                Next::End("protocol violation (binary frame)".into())
            }
        }
    }

    async fn on_message(&mut self, msg: WorkerMessage) -> Next {
        let robot_id = self.robot.id;
        match msg {
            WorkerMessage::Heartbeat { busy, .. } => self.on_heartbeat(busy),
            WorkerMessage::SelfCheck { passed, checks, .. } => {
                let detail = checks
                    .iter()
                    .take(32)
                    .map(|c| {
                        let detail = if c.detail.is_empty() { String::new() } else { format!(" ({})", c.detail) };
                        format!("{}: {}{detail}", c.name, if c.passed { "ok" } else { "FAILED" })
                    })
                    .collect::<Vec<_>>()
                    .join("; ");
                let detail: String = detail.chars().take(2000).collect();
                match self.links.store.record_self_check(robot_id, passed, &detail).await {
                    Ok(r) if !passed => {
                        tracing::warn!(robot_id, %detail, "self-check failed; robot quarantined");
                        self.links.alerts.robot_quarantined(&r, &format!("self-check failed: {detail}"));
                    }
                    Ok(_) => tracing::info!(robot_id, "self-check passed"),
                    Err(e) => tracing::error!(robot_id, error = %e, "recording a self-check failed"),
                }
            }
            WorkerMessage::EpisodeRecorded { episode_id, reward_g, success, .. } => {
                tracing::info!(robot_id, episode = %episode_id, reward_g, success, "episode recorded");
            }
            WorkerMessage::EpisodeFailed { error, .. } => {
                let error = printable(&error, 500);
                tracing::warn!(robot_id, %error, "episode failed");
                if let Err(e) = self.links.store.record_robot_event(robot_id, "episode_failed", &error).await {
                    tracing::error!(robot_id, error = %e, "recording an episode failure failed");
                }
            }
            WorkerMessage::TrialResult { trial_id, lease_id, report } => self.on_trial_result(trial_id, &lease_id, report).await,
            WorkerMessage::Teleop { session_id, report } => self.links.teleop.relay_report(robot_id, &session_id, report).await,
            WorkerMessage::Hello { .. } => {
                close_with(&mut self.socket, close::BAD_MESSAGE, "hello was already sent").await;
                return Next::End("protocol violation (second hello)".into());
            }
        }
        Next::Continue
    }

    /// Records a heartbeat beside the loop, after the one being recorded, if any.
    fn on_heartbeat(&mut self, busy: bool) {
        if self.heartbeat.is_some() {
            self.next_busy = Some(busy);
            return;
        }
        let (store, signals, robot_id) = (self.links.store.clone(), self.links.signals.clone(), self.robot.id);
        let (connection_id, lease_ms) = (self.connection_id.clone(), self.links.trial_lease_ms);
        self.heartbeat = Some(tokio::spawn(async move {
            match store.robot_heartbeat(robot_id, &connection_id, busy, now_millis()).await {
                Ok(true) if busy => {
                    if let Err(e) = store.renew_leases(robot_id, now_millis(), lease_ms).await {
                        tracing::warn!(robot_id, error = %e, "renewing trial leases failed");
                    }
                }
                Ok(true) => signals.wake_scheduler(),
                Ok(false) => {
                    // The row no longer names this connection: replaced elsewhere or token rotated.
                    let revoked = store.robot(robot_id).await.ok().flatten().is_none_or(|r| r.connection_id.is_none());
                    return if revoked {
                        Heartbeat::Superseded(close::REVOKED, "the robot token was revoked")
                    } else {
                        Heartbeat::Superseded(close::REPLACED, "a newer connection for this robot took over")
                    };
                }
                Err(e) => tracing::warn!(robot_id, error = %e, "recording a heartbeat failed"),
            }
            Heartbeat::Recorded
        }));
    }

    async fn on_heartbeat_recorded(&mut self, done: Result<Heartbeat, tokio::task::JoinError>) -> Next {
        match done {
            Ok(Heartbeat::Superseded(code, why)) => {
                close_with(&mut self.socket, code, why).await;
                return Next::End(why.into());
            }
            Ok(Heartbeat::Recorded) => {}
            Err(e) => tracing::warn!(robot_id = self.robot.id, error = %e, "recording a heartbeat failed"),
        }
        if let Some(busy) = self.next_busy.take() {
            self.on_heartbeat(busy);
        }
        Next::Continue
    }

    async fn on_trial_result(&mut self, trial_id: i64, lease_id: &str, report: worker::TrialReport) {
        let outcome = crate::evaluation::trial_outcome(report, self.links.remote_failed_starts);
        // The worker keeps the result until told it is decided, through whichever connection
        // of the robot's is here by then (a lost acknowledgement only means it is sent again).
        let (hub, robot_id, ack) =
            (self.links.hub.clone(), self.robot.id, ServerMessage::ResultAck { trial_id, lease_id: lease_id.to_owned() });
        let acknowledge = move || {
            hub.send(robot_id, WorkerCommand::Send(ack));
        };
        self.links.reports.accept(&self.robot, trial_id, lease_id, outcome, acknowledge).await;
        self.links.signals.results_changed();
        self.links.signals.wake_scheduler();
    }

    /// A command from this server for the worker.
    async fn on_command(&mut self, command: Option<WorkerCommand>) -> Next {
        match command {
            Some(WorkerCommand::Send(m)) => {
                if self.send(&m).await {
                    Next::Continue
                } else {
                    Next::End("connection lost".into())
                }
            }
            Some(WorkerCommand::Close(code, why)) => {
                close_with(&mut self.socket, code, &why).await;
                if code == close::GOING_AWAY {
                    self.drain_results().await;
                }
                Next::End(why)
            }
            None => Next::End("server dropped the connection".into()),
        }
    }

    /// After a shutdown's close frame: a result the worker sent before it read the frame is
    /// already on its way and would be lost with the connection (the worker believes it sent),
    /// so results are still recorded until the worker answers the close, for
    /// [`DRAIN_AFTER_CLOSE`] at most. Anything the worker had not sent yet stays in its outbox
    /// for the next server.
    async fn drain_results(&mut self) {
        let until = tokio::time::Instant::now() + DRAIN_AFTER_CLOSE;
        while let Ok(Some(Ok(msg))) = tokio::time::timeout_at(until, self.socket.recv()).await {
            let Message::Text(text) = msg else {
                if matches!(msg, Message::Close(_)) {
                    return;
                }
                continue;
            };
            if let Ok(WorkerMessage::TrialResult { trial_id, lease_id, report }) = WorkerMessage::decode(&text) {
                tracing::info!(robot_id = self.robot.id, trial_id, "a result that crossed the shutdown is recorded");
                self.on_trial_result(trial_id, &lease_id, report).await;
            }
        }
    }

    /// Records how the connection ended; the hub forgets it last.
    async fn end(mut self, reason: &str) {
        let robot_id = self.robot.id;
        // Nothing more reaches this connection: a trial sent now fails to send and stays queued.
        self.commands.close();
        self.links.teleop.worker_disconnected(robot_id);
        if let Err(e) = self.links.store.robot_disconnected(robot_id, &self.connection_id, reason, now_millis()).await {
            tracing::error!(robot_id, error = %e, "recording a worker disconnect failed");
        }
        // Last: a shutting-down server waits for this before it closes the database.
        self.links.hub.unregister(robot_id, &self.connection_id);
        tracing::info!(robot_id, robot = %self.robot.name, %reason, "worker disconnected");
    }
}
