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

use crate::app::AppState;
use crate::auth::secrets;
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

/// At most this long: the name goes into robot names (64 characters at most).
const MAX_INSTANCE_NAME: usize = 40;

/// An instance name is lower-case letters, digits and `-`.
pub fn check_instance_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && name.len() <= MAX_INSTANCE_NAME
        && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
        && !name.starts_with('-');
    if ok { Ok(()) } else { Err(format!("an instance name is 1 to {MAX_INSTANCE_NAME} lower-case letters, digits and -, e.g. web-2")) }
}

/// This server's instance name: the configured one, or the host name and the port it listens
/// on (`gpu-node-3-8080`), which no other live server can share.
pub fn instance_name(configured: Option<&str>, addr: SocketAddr) -> String {
    if let Some(name) = configured {
        return name.to_owned();
    }
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").ok().or_else(|| std::env::var("HOSTNAME").ok()).unwrap_or_default();
    let mut host: String = host.trim().to_ascii_lowercase().chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).collect();
    host = host.trim_matches('-').chars().take(MAX_INSTANCE_NAME - 6).collect();
    if host.is_empty() {
        host = "portal".into();
    }
    format!("{host}-{}", addr.port())
}

/// Takes the instance's lock on this data directory, or says who has it.
fn lock_instance(app: &AppState, instance: &str) -> anyhow::Result<std::fs::File> {
    let dir = app.config.storage.data_dir.join("instances");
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

/// The token for cell `name`, registering or re-keying the robot when needed; refused when a
/// live server elsewhere runs the cell (it uses this instance name too).
async fn provision(app: &AppState, instance: &str, name: &str, task: Task) -> anyhow::Result<String> {
    let dir = cell_dir(app, name);
    let saved = std::fs::read_to_string(dir.join("token")).ok().map(|t| t.trim().to_owned());
    let existing = app.store.robots().await?.into_iter().find(|r| r.name == name);
    let token = match (existing, saved) {
        (None, _) => robots::register(app.store.as_ref(), AuditActor::CLI, name, "panda-sim", true, &[task.to_string()]).await?.1,
        (Some(robot), Some(saved)) if app.store.robot_by_token(&secrets::fingerprint(&saved)).await?.is_some_and(|r| r.id == robot.id) => {
            return Ok(saved);
        }
        (Some(robot), _) if robot.is_connected(now_millis(), app.robot_stale_after_ms()) => anyhow::bail!(
            "cell {name} is connected from another live server that runs as instance {instance}; give this server its own --instance-name"
        ),
        // Ours from an earlier start whose token file is gone, or abandoned: take it.
        (Some(robot), _) => robots::rotate_token(app.store.as_ref(), AuditActor::CLI, robot.id).await?.1,
    };
    write_token(&dir, &token)?;
    Ok(token)
}

/// CPU time a trial's policy may use in all, as `portal worker` allows by default.
const CELL_POLICY_CPU_SECS: u64 = 900;

/// Provisions `count` simulated cells of `instance`, one per task in turn, and starts them
/// (they connect once the server listens at `addr`).
pub async fn start(app: &AppState, instance: &str, addr: SocketAddr, count: u32) -> anyhow::Result<Cells> {
    let lock = lock_instance(app, instance)?;
    let (stop, stopped) = watch::channel(false);
    let host = if addr.ip().is_unspecified() { SocketAddr::from(([127, 0, 0, 1], addr.port())) } else { addr };
    let mut cells = Vec::new();
    for i in 0..count as usize {
        let task = Task::ALL[i % Task::ALL.len()];
        let name = cell_name(instance, task, i / Task::ALL.len());
        let token = provision(app, instance, &name, task).await?;
        cells.push((task, name, token));
    }
    let mut tasks = Vec::new();
    for (task, name, token) in cells {
        let config = WorkerConfig {
            servers: vec![format!("http://{host}")],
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
    fn instance_names_are_checked_and_default_to_host_and_port() {
        assert!(check_instance_name("web-2").is_ok());
        for bad in ["", "Web", "a b", "-x", "ü", &"x".repeat(41)] {
            assert!(check_instance_name(bad).is_err(), "{bad:?}");
        }
        let addr: SocketAddr = "127.0.0.1:8123".parse().unwrap();
        assert_eq!(instance_name(Some("web-2"), addr), "web-2");
        let default = instance_name(None, addr);
        assert!(default.ends_with("-8123") && check_instance_name(&default).is_ok(), "{default}");
        assert_eq!(cell_name("web-2", Task::Pouring, 0), "sim-pouring-web-2");
        assert_eq!(cell_name("web-2", Task::Pouring, 1), "sim-pouring-web-2-2");
    }
}
