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
    if let Err(e) = limit_self(limits.memory_bytes, limits.cpu_secs) {
        eprintln!("error: {e}");
        return std::process::ExitCode::FAILURE;
    }
    let verdict = check_here(path, task, limits.max_model_bytes, limits.max_inference_ms);
    println!("{}", serde_json::to_string(&verdict).expect("verdicts serialise"));
    std::process::ExitCode::SUCCESS
}

/// `portal policy-runner`: limits itself, then serves queries on its standard input and
/// output (`portal_policy::isolated`).
pub fn runner_main(path: &Path, memory_bytes: u64, cpu_secs: u64, max_model_bytes: u64) -> std::process::ExitCode {
    if let Err(e) = limit_self(memory_bytes, cpu_secs) {
        eprintln!("error: {e}");
        return std::process::ExitCode::FAILURE;
    }
    let (mut input, mut output) = (std::io::stdin().lock(), std::io::stdout().lock());
    match portal_policy::isolated::serve(path, max_model_bytes, &mut input, &mut output) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Caps this process's address space and CPU time (hard limits: the policy cannot raise them).
fn limit_self(memory_bytes: u64, cpu_secs: u64) -> Result<(), String> {
    for (resource, value) in [(rlimit::Resource::AS, memory_bytes), (rlimit::Resource::CPU, cpu_secs)] {
        rlimit::setrlimit(resource, value, value).map_err(|e| format!("setting {resource:?}: {e}"))?;
    }
    Ok(())
}

/// Runs the checks of one package in a limited child process.
pub struct Sandbox {
    exe: PathBuf,
    limits: Limits,
    slots: Arc<Semaphore>,
    /// Offline measurements run one at a time: they wait for their turn instead of refusing.
    measuring: Semaphore,
}

impl Sandbox {
    pub fn new(exe: PathBuf, limits: Limits, concurrent: usize) -> Self {
        Self { exe, limits, slots: Arc::new(Semaphore::new(concurrent.max(1))), measuring: Semaphore::new(1) }
    }

    /// How a policy that passed its check runs for real (the offline metric, this server's
    /// simulated cells): under a check's memory limit, with `cpu_secs` over its whole life and
    /// four times the inference limit per query (headroom for a loaded machine).
    pub fn runner(&self, cpu_secs: u64) -> portal_policy::Runner {
        let l = &self.limits;
        portal_policy::Runner {
            exe: self.exe.clone(),
            limits: portal_policy::isolated::Limits {
                memory_bytes: l.memory_bytes,
                cpu_secs: cpu_secs.max(1),
                load_timeout: l.wall,
                query_timeout: Duration::from_millis(l.max_inference_ms.saturating_mul(4).max(1)),
                max_model_bytes: l.max_model_bytes,
            },
        }
    }

    /// The turn of one offline measurement.
    pub async fn measuring(&self) -> tokio::sync::SemaphorePermit<'_> {
        self.measuring.acquire().await.expect("never closed")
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
        tracing::warn!(%stderr, ?status, "the package checker gave no verdict");
        Err(refused(portal_policy::isolated::why_died(&status, &stderr, l.memory_bytes, l.cpu_secs)))
    }
}

fn refused(why: String) -> AppError {
    AppError::Invalid(format!("the package was rejected: {why}"))
}
