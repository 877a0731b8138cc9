//! Simulated robot cells started by `portal serve` (`--sim-cells N`): each is provisioned as a
//! robot named `sim-<task>` and runs the ordinary worker, connected over the same WebSocket
//! protocol on loopback as a remote cell would be.

use std::net::SocketAddr;
use std::time::Duration;

use portal_protocol::Task;
use portal_store::AuditActor;
use portal_worker::{SimRobot, WorkerConfig};
use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::app::AppState;
use crate::robots;

pub struct Cells {
    stop: watch::Sender<bool>,
    tasks: Vec<JoinHandle<()>>,
}

fn cell_name(task: Task, index: usize) -> String {
    if index == 0 { format!("sim-{task}") } else { format!("sim-{task}-{}", index + 1) }
}

/// Registers (or re-keys) `count` simulated cells, one per task in turn, and starts them.
pub async fn start(app: &AppState, addr: SocketAddr, count: u32) -> anyhow::Result<Cells> {
    let (stop, stopped) = watch::channel(false);
    let mut tasks = Vec::new();
    let host = if addr.ip().is_unspecified() { SocketAddr::from(([127, 0, 0, 1], addr.port())) } else { addr };
    let existing = app.store.robots().await?;
    for i in 0..count as usize {
        let task = Task::ALL[i % Task::ALL.len()];
        let name = cell_name(task, i / Task::ALL.len());
        // Only the token's hash is stored, so an in-process cell gets a fresh token each start.
        let token = match existing.iter().find(|r| r.name == name) {
            Some(r) => robots::rotate_token(app.store.as_ref(), AuditActor::CLI, r.id).await?.1,
            None => robots::register(app.store.as_ref(), AuditActor::CLI, &name, "panda-sim", true, &[task.to_string()]).await?.1,
        };
        let config = WorkerConfig {
            server: format!("http://{host}"),
            token,
            max_backoff: Duration::from_secs(5),
            spool_dir: app.config.storage.data_dir.join("cells").join(&name).join("spool"),
        };
        let stopped = stopped.clone();
        tasks.push(tokio::spawn(async move {
            if let Err(e) = portal_worker::run(config, SimRobot::new(task), stopped).await {
                tracing::error!(cell = %name, error = %e, "simulated cell stopped");
            }
        }));
    }
    Ok(Cells { stop, tasks })
}

impl Cells {
    /// Disconnects the cells (they close their sockets) and waits for them.
    pub async fn stop(self) {
        let _ = self.stop.send(true);
        for t in self.tasks {
            let _ = tokio::time::timeout(Duration::from_secs(5), t).await;
        }
    }
}
