//! An uploaded policy is untrusted code: a tiny model can ask for gigabytes or minutes of
//! CPU. Its checks therefore run in a child process (`portal check-package`, this binary)
//! that sets its own address-space and CPU-time limits before it reads the package, under a
//! wall-clock deadline the parent enforces, and at most `concurrent_validations` at once per
//! server. Whatever the policy does, the server only ever sees a verdict line.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Arc;
use std::time::Duration;

use portal_policy::{Manifest, Policy, package};
use portal_protocol::Task;
use serde::{Deserialize, Serialize};
use tokio::io::AsyncReadExt;
use tokio::sync::Semaphore;

use crate::error::{AppError, AppResult};

/// What one check may use.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    pub memory_bytes: u64,
    pub cpu_secs: u64,
    pub wall: Duration,
    pub max_model_bytes: u64,
    pub max_inference_ms: u64,
}

/// The child's answer, one JSON line on its standard output.
#[derive(Debug, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Valid { manifest: Manifest, latency_ms: f64 },
    Rejected { why: String },
}

/// The checks themselves, in the calling process (the child runs this).
pub fn check_here(path: &Path, task: Task, max_model_bytes: u64, max_inference_ms: u64) -> Verdict {
    let run = || -> Result<(Manifest, f64), String> {
        let file = std::fs::File::open(path).map_err(|e| format!("reading the package: {e}"))?;
        let pkg = package::read(file, max_model_bytes)?;
        if pkg.manifest.task != task {
            return Err(format!("policy.toml is for {}, but the submission is for {task}", pkg.manifest.task));
        }
        let policy = Policy::load(&pkg.manifest, &pkg.model)?;
        let v = policy.validate_within(max_inference_ms as f64)?;
        if v.latency_ms_median > max_inference_ms as f64 {
            return Err(format!(
                "inference takes {:.0} ms (median of 7 runs on stub observations); the limit is {max_inference_ms} ms",
                v.latency_ms_median
            ));
        }
        Ok((pkg.manifest, v.latency_ms_median))
    };
    match run() {
        Ok((manifest, latency_ms)) => Verdict::Valid { manifest, latency_ms },
        Err(why) => Verdict::Rejected { why },
    }
}

/// `portal check-package`: limits itself, checks, prints the verdict.
pub fn child_main(path: &Path, task: Task, limits: &Limits) -> std::process::ExitCode {
    for (resource, value) in [(rlimit::Resource::AS, limits.memory_bytes), (rlimit::Resource::CPU, limits.cpu_secs)] {
        if let Err(e) = rlimit::setrlimit(resource, value, value) {
            eprintln!("error: setting {resource:?}: {e}");
            return std::process::ExitCode::FAILURE;
        }
    }
    let verdict = check_here(path, task, limits.max_model_bytes, limits.max_inference_ms);
    println!("{}", serde_json::to_string(&verdict).expect("verdicts serialise"));
    std::process::ExitCode::SUCCESS
}

/// Runs the checks of one package in a limited child process.
pub struct Sandbox {
    exe: PathBuf,
    limits: Limits,
    slots: Arc<Semaphore>,
}

impl Sandbox {
    pub fn new(exe: PathBuf, limits: Limits, concurrent: usize) -> Self {
        Self { exe, limits, slots: Arc::new(Semaphore::new(concurrent.max(1))) }
    }

    /// The manifest and median latency, or why the package is refused. All slots busy is
    /// [`AppError::ValidationsBusy`].
    pub async fn check(&self, path: &Path, task: Task) -> AppResult<(Manifest, f64)> {
        let _slot = self.slots.clone().try_acquire_owned().map_err(|_| AppError::ValidationsBusy { retry_after_secs: 10 })?;
        let l = &self.limits;
        let mut child = tokio::process::Command::new(&self.exe)
            .arg("check-package")
            .arg("--task")
            .arg(task.as_str())
            .args(["--memory-bytes", &l.memory_bytes.to_string(), "--cpu-secs", &l.cpu_secs.to_string()])
            .args(["--max-model-bytes", &l.max_model_bytes.to_string(), "--max-inference-ms", &l.max_inference_ms.to_string()])
            .arg(path)
            .env_clear()
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .kill_on_drop(true)
            .spawn()
            .map_err(|e| AppError::Internal(anyhow::anyhow!("starting the package checker {}: {e}", self.exe.display())))?;
        let (mut out, mut err) = (child.stdout.take().expect("piped"), child.stderr.take().expect("piped"));
        let read = async {
            let (mut stdout, mut stderr) = (Vec::new(), Vec::new());
            // Both at once (a child blocked on a full pipe never exits); bounded: a verdict is
            // one line, the rest is only for the log.
            let (mut out, mut err) = ((&mut out).take(1 << 20), (&mut err).take(64 << 10));
            let _ = tokio::join!(out.read_to_end(&mut stdout), err.read_to_end(&mut stderr));
            let status = child.wait().await;
            (status, stdout, stderr)
        };
        let (status, stdout, stderr) = match tokio::time::timeout(l.wall, read).await {
            Ok(done) => done,
            Err(_) => {
                return Err(refused(format!("checking it took longer than {} s; the limit is {} s", l.wall.as_secs(), l.wall.as_secs())));
            }
        };
        let status = status.map_err(|e| AppError::Internal(e.into()))?;
        let stderr = String::from_utf8_lossy(&stderr);
        if let Some(line) = std::str::from_utf8(&stdout).ok().and_then(|s| s.lines().last()) {
            match serde_json::from_str::<Verdict>(line) {
                Ok(Verdict::Valid { manifest, latency_ms }) => return Ok((manifest, latency_ms)),
                Ok(Verdict::Rejected { why }) => return Err(refused(why)),
                Err(_) => {}
            }
        }
        Err(refused(over_budget(&status, &stderr, l)))
    }
}

fn refused(why: String) -> AppError {
    AppError::Invalid(format!("the package was rejected: {why}"))
}

/// Why a child died without a verdict: the policy went over a limit (or crashed the runtime).
fn over_budget(status: &std::process::ExitStatus, stderr: &str, l: &Limits) -> String {
    use std::os::unix::process::ExitStatusExt;
    let mib = l.memory_bytes >> 20;
    // Rust reports a refused allocation as "memory allocation of N bytes failed" (abort) or,
    // from tract's own buffers, a panic "failed to allocate".
    let memory = ["memory allocation", "failed to allocate", "out of memory", "capacity overflow"];
    if memory.iter().any(|m| stderr.contains(m)) {
        return format!("the model needs more than the {mib} MiB of memory a check may use");
    }
    match status.signal() {
        // SIGXCPU at the soft limit, SIGKILL at the hard one.
        Some(24) | Some(9) => format!("the model used more than the {} s of CPU time a check may use", l.cpu_secs),
        Some(6) => format!("checking the model failed (it may need more than the {mib} MiB of memory a check may use)"),
        Some(sig) => format!("checking the model crashed (signal {sig})"),
        None => {
            // A panic's message is the line after "panicked at"; otherwise the last line.
            let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
            let at = lines.iter().position(|l| l.contains("panicked at")).map(|i| i + 1);
            let last = at.and_then(|i| lines.get(i)).or(lines.last()).copied().unwrap_or("no output");
            tracing::warn!(%stderr, "the package checker failed");
            format!("checking the model failed: {:.300}", last)
        }
    }
}
