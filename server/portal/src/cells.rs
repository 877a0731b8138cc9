//! Simulated robot cells started by `portal serve` (`--sim-cells N`): each is provisioned as a
//! robot named `sim-<task>-<instance>` and runs the ordinary worker, connected over the same
//! WebSocket protocol on loopback as a remote cell would be.
//!
//! Cells belong to a server instance, not to a data directory: the instance name
//! (`--instance-name`, default host name and port) is in every cell's robot name and so in its
//! token file, `DATA_DIR/cells/NAME/token` (owner-only), which restarts reuse. Any number of
//! servers can then share a database and a data directory without taking each other's cells.
//! A server refuses to start when another live one uses its instance name: on this data
//! directory (it holds `DATA_DIR/instances/NAME.lock`), or anywhere (one of its cells is
//! connected with a token this server does not hold).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use portal_protocol::Task;
use portal_store::{AuditActor, now_millis};
use portal_worker::{SimRobot, WorkerConfig};
use tokio::sync::watch;
use tokio::task::JoinHandle;

use portal_store::Store;

use crate::auth::secrets;
use crate::config::Config;
use crate::evaluation::sandbox::Sandbox;
use crate::robots;

pub struct Cells {
    stop: watch::Sender<bool>,
    tasks: Vec<JoinHandle<()>>,
    /// Held while the cells run: no other server on this data directory takes the name.
    _instance: std::fs::File,
}

/// The `index`th cell of `task` on instance `instance`.
pub fn cell_name(instance: &str, task: Task, index: usize) -> String {
    if index == 0 { format!("sim-{task}-{instance}") } else { format!("sim-{task}-{instance}-{}", index + 1) }
}

/// Takes the instance's lock on this data directory, or says who has it.
fn lock_instance(data_dir: &Path, instance: &str) -> anyhow::Result<std::fs::File> {
    let dir = data_dir.join("instances");
    std::fs::create_dir_all(&dir)?;
    let file = std::fs::File::create(dir.join(format!("{instance}.lock")))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => {
            anyhow::bail!("another portal server on this data directory runs as instance {instance}; give this one its own --instance-name")
        }
        Err(std::fs::TryLockError::Error(e)) => Err(e.into()),
    }
}

fn cell_dir(data_dir: &Path, name: &str) -> PathBuf {
    data_dir.join("cells").join(name)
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

/// The token for cell `name`, registering or re-keying the robot when needed; refused when a
/// live server elsewhere runs the cell (it uses this instance name too).
async fn provision(store: &dyn Store, config: &Config, instance: &str, name: &str, task: Task) -> anyhow::Result<String> {
    let dir = cell_dir(&config.storage.data_dir, name);
    let saved = std::fs::read_to_string(dir.join("token")).ok().map(|t| t.trim().to_owned());
    let existing = store.robots().await?.into_iter().find(|r| r.name == name);
    let token = match (existing, saved) {
        (None, _) => robots::register(store, AuditActor::CLI, name, "panda-sim", true, &[task.to_string()]).await?.1,
        (Some(robot), Some(saved)) if store.robot_by_token(&secrets::fingerprint(&saved)).await?.is_some_and(|r| r.id == robot.id) => {
            return Ok(saved);
        }
        (Some(robot), _) if robot.is_connected(now_millis(), config.robot_stale_after_ms()) => anyhow::bail!(
            "cell {name} is connected from another live server that runs as instance {instance}; give this server its own --instance-name"
        ),
        // Ours from an earlier start whose token file is gone, or abandoned: take it.
        (Some(robot), _) => robots::rotate_token(store, AuditActor::CLI, robot.id).await?.1,
    };
    write_token(&dir, &token)?;
    Ok(token)
}

/// CPU time a trial's policy may use in all, as `portal worker` allows by default.
const CELL_POLICY_CPU_SECS: u64 = 900;

/// Provisions `count` simulated cells of `instance`, one per task in turn, and starts them
/// (they connect once the server listens at `addr`).
pub async fn start(
    store: &dyn Store,
    config: &Config,
    sandbox: &Sandbox,
    instance: &str,
    addr: SocketAddr,
    count: u32,
) -> anyhow::Result<Cells> {
    let lock = lock_instance(&config.storage.data_dir, instance)?;
    let (stop, stopped) = watch::channel(false);
    let host = if addr.ip().is_unspecified() { SocketAddr::from(([127, 0, 0, 1], addr.port())) } else { addr };
    let mut cells = Vec::new();
    for i in 0..count as usize {
        let task = Task::ALL[i % Task::ALL.len()];
        let name = cell_name(instance, task, i / Task::ALL.len());
        let token = provision(store, config, instance, &name, task).await?;
        cells.push((task, name, token));
    }
    let mut tasks = Vec::new();
    for (task, name, token) in cells {
        let config = WorkerConfig {
            servers: vec![format!("http://{host}")],
            token,
            max_backoff: Duration::from_secs(5),
            spool_dir: cell_dir(&config.storage.data_dir, &name).join("spool"),
            policies: sandbox.runner(CELL_POLICY_CPU_SECS),
        };
        let stopped = stopped.clone();
        tasks.push(tokio::spawn(async move {
            if let Err(e) = portal_worker::run(config, SimRobot::new(task), stopped).await {
                tracing::error!(cell = %name, error = %e, "simulated cell stopped");
            }
        }));
    }
    Ok(Cells { stop, tasks, _instance: lock })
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_are_named_for_their_instance() {
        assert_eq!(cell_name("web-2", Task::Pouring, 0), "sim-pouring-web-2");
        assert_eq!(cell_name("web-2", Task::Pouring, 1), "sim-pouring-web-2-2");
    }
}
