//! Simulated robot cells started by `portal serve` (`--sim-cells N`): each is provisioned as a
//! robot named `sim-<task>` and runs the ordinary worker, connected over the same WebSocket
//! protocol on loopback as a remote cell would be.
//!
//! A cell's token is kept in `DATA_DIR/cells/NAME/token` (owner-only), so restarts reuse it
//! instead of issuing a new one each time. When several servers share one database, a cell
//! name whose robot is live with a token this server does not hold belongs to another server;
//! this one then provisions the next free name (`sim-pouring-2`, ...) rather than taking it over.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use portal_protocol::Task;
use portal_store::{AuditActor, now_millis};
use portal_worker::{SimRobot, WorkerConfig};
use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::app::AppState;
use crate::auth::secrets;
use crate::robots;

pub struct Cells {
    stop: watch::Sender<bool>,
    tasks: Vec<JoinHandle<()>>,
}

fn cell_name(task: Task, index: usize) -> String {
    if index == 0 { format!("sim-{task}") } else { format!("sim-{task}-{}", index + 1) }
}

fn cell_dir(app: &AppState, name: &str) -> PathBuf {
    app.config.storage.data_dir.join("cells").join(name)
}

fn write_token(dir: &Path, token: &str) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let path = dir.join("token");
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    std::io::Write::write_all(&mut options.open(path)?, token.as_bytes())
}

/// The token for cell `name`, registering or re-keying the robot when needed; `None` when the
/// name belongs to a cell of another server.
async fn provision(app: &AppState, name: &str, task: Task) -> anyhow::Result<Option<String>> {
    let dir = cell_dir(app, name);
    let saved = std::fs::read_to_string(dir.join("token")).ok().map(|t| t.trim().to_owned());
    let existing = app.store.robots().await?.into_iter().find(|r| r.name == name);
    let token = match (existing, saved) {
        (None, _) => robots::register(app.store.as_ref(), AuditActor::CLI, name, "panda-sim", true, &[task.to_string()]).await?.1,
        (Some(robot), Some(saved)) if app.store.robot_by_token(&secrets::fingerprint(&saved)).await?.is_some_and(|r| r.id == robot.id) => {
            return Ok(Some(saved));
        }
        (Some(robot), _) if robot.is_connected(now_millis(), app.robot_stale_after_ms()) => return Ok(None),
        // Ours from an earlier start whose token file is gone, or abandoned: take it.
        (Some(robot), _) => robots::rotate_token(app.store.as_ref(), AuditActor::CLI, robot.id).await?.1,
    };
    write_token(&dir, &token)?;
    Ok(Some(token))
}

/// CPU time a trial's policy may use in all, as `portal worker` allows by default.
const CELL_POLICY_CPU_SECS: u64 = 900;

/// Provisions `count` simulated cells, one per task in turn, and starts them.
pub async fn start(app: &AppState, addr: SocketAddr, count: u32) -> anyhow::Result<Cells> {
    let (stop, stopped) = watch::channel(false);
    let mut tasks = Vec::new();
    let host = if addr.ip().is_unspecified() { SocketAddr::from(([127, 0, 0, 1], addr.port())) } else { addr };
    let mut next_index = [0usize; Task::ALL.len()];
    for i in 0..count as usize {
        let slot = i % Task::ALL.len();
        let task = Task::ALL[slot];
        let (name, token) = loop {
            let name = cell_name(task, next_index[slot]);
            next_index[slot] += 1;
            if let Some(token) = provision(app, &name, task).await? {
                break (name, token);
            }
            tracing::info!(cell = %name, "cell is run by another server; trying the next name");
        };
        let config = WorkerConfig {
            server: format!("http://{host}"),
            token,
            max_backoff: Duration::from_secs(5),
            spool_dir: cell_dir(app, &name).join("spool"),
            policies: app.sandbox.runner(CELL_POLICY_CPU_SECS),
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
