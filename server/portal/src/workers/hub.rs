//! This server's live worker connections, by robot: a newer connection replaces an older one,
//! and the rest of the server reaches a connected worker through [`WorkerHub::send`] (trials,
//! self-checks, teleop requests) without touching its socket.

use std::collections::HashMap;
use std::sync::Mutex;

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use portal_protocol::worker::{ServerMessage, close};
use tokio::sync::{mpsc, watch};

/// What this server asks of a worker connected here.
#[derive(Debug)]
// Almost every command is a `Send`: boxing it would allocate for each message to no gain.
#[allow(clippy::large_enum_variant)]
pub enum WorkerCommand {
    Send(ServerMessage),
    Close(u16, String),
}

struct WorkerLink {
    connection_id: String,
    tx: mpsc::Sender<WorkerCommand>,
    /// The newest teleop command (a slot, not a queue: the worker wants only the latest).
    teleop: watch::Sender<Option<ServerMessage>>,
}

#[derive(Default)]
pub struct WorkerHub {
    links: Mutex<HashMap<i64, WorkerLink>>,
    /// Set at shutdown: connections that arrive after it are sent away.
    closing: std::sync::atomic::AtomicBool,
}

impl WorkerHub {
    /// Makes `connection_id` the robot's live link on this server, closing an older one.
    pub(super) fn register(
        &self,
        robot_id: i64,
        connection_id: &str,
    ) -> (mpsc::Receiver<WorkerCommand>, watch::Receiver<Option<ServerMessage>>) {
        let (tx, rx) = mpsc::channel(16);
        let (teleop, teleop_rx) = watch::channel(None);
        let old = self.links.lock().expect("hub lock").insert(robot_id, WorkerLink { connection_id: connection_id.into(), tx, teleop });
        if let Some(old) = old {
            let _ = old.tx.try_send(WorkerCommand::Close(close::REPLACED, "a newer connection for this robot took over".into()));
        }
        (rx, teleop_rx)
    }

    pub(super) fn unregister(&self, robot_id: i64, connection_id: &str) {
        let mut links = self.links.lock().expect("hub lock");
        if links.get(&robot_id).is_some_and(|l| l.connection_id == connection_id) {
            links.remove(&robot_id);
        }
    }

    /// Delivers a command to the robot's worker if it is connected to this server.
    pub fn send(&self, robot_id: i64, command: WorkerCommand) -> bool {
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
            let _ = link.tx.try_send(WorkerCommand::Close(close::GOING_AWAY, reason.into()));
        }
    }
}

impl WorkerHub {
    pub(super) fn is_closing(&self) -> bool {
        self.closing.load(std::sync::atomic::Ordering::SeqCst)
    }
}

/// Closes with `code` and `reason` (cut to the 123 bytes a close frame allows).
pub async fn close_with(socket: &mut WebSocket, code: u16, reason: &str) {
    // Close reasons are limited to 123 bytes by the WebSocket protocol.
    let mut reason = reason.to_owned();
    while reason.len() > 123 {
        reason.pop();
    }
    let _ = socket.send(Message::Close(Some(CloseFrame { code, reason: reason.into() }))).await;
}
