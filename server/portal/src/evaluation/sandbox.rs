//! An uploaded policy is untrusted code: a tiny model can ask for gigabytes or minutes of
//! CPU. Its checks therefore run where every policy runs, in its own limited child process
//! (`portal_policy::isolated`, `portal policy-runner`): the child limits its address space and
//! CPU time before it reads the package and must load the model within a wall-clock deadline;
//! the stub observations of the check are its first queries. At most `concurrent_validations`
//! checks run at once per server. Whatever the policy does, the server only sees actions or a
//! reason.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use portal_policy::Failure;
use portal_policy::Manifest;
use portal_protocol::Task;
use tokio::sync::Semaphore;

use crate::error::{AppError, AppResult};

/// What one check may use.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    pub memory_bytes: u64,
    pub cpu_secs: u64,
    /// Loading the model.
    pub wall: Duration,
    pub max_model_bytes: u64,
    pub max_inference_ms: u64,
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
        self.runner_with(cpu_secs, Duration::from_millis(self.limits.max_inference_ms.saturating_mul(4).max(1)))
    }

    fn runner_with(&self, cpu_secs: u64, query_timeout: Duration) -> portal_policy::Runner {
        let l = &self.limits;
        portal_policy::Runner {
            exe: self.exe.clone(),
            limits: portal_policy::isolated::Limits {
                memory_bytes: l.memory_bytes,
                cpu_secs: cpu_secs.max(1),
                load_timeout: l.wall,
                query_timeout,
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
        let budget_ms = self.limits.max_inference_ms;
        // A query over the budget is refused by the latency the child measures; the deadline
        // only stops one that never answers (with room for the pipe on a loaded machine).
        let runner = self.runner_with(self.limits.cpu_secs, Duration::from_millis(budget_ms.saturating_mul(2) + 1000));
        let path = path.to_owned();
        let checked = tokio::task::spawn_blocking(move || -> Result<(Manifest, f64), Failure> {
            let mut policy = runner.start(&path)?;
            let manifest = policy.manifest().clone();
            if manifest.task != task {
                return Err(Failure::Policy(format!("policy.toml is for {}, but the submission is for {task}", manifest.task)));
            }
            let v = portal_policy::model::validate(&mut policy, portal_policy::Stub::of(&manifest), budget_ms as f64)?;
            Ok((manifest, v.latency_ms_median))
        })
        .await
        .map_err(|e| AppError::Internal(e.into()))?;
        // Only what the package does refuses it; a check the host could not run is tried again.
        checked.map_err(|failure| match failure {
            Failure::Policy(why) => AppError::Invalid(format!("the package was rejected: {why}")),
            Failure::Host(why) => AppError::Unavailable(format!("the package could not be checked now ({why}); send it again")),
        })
    }
}
