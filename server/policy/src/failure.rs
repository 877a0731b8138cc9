//! Why a policy gave no answer, and whose fault that is. A trial's result counts against the
//! policy only for what the policy did; when the host failed it (the runner could not start,
//! the machine ran out of processes or descriptors, or a deadline passed while the policy was
//! starved of CPU by a busy machine) the trial is the cell's fault and runs again.

use std::time::Duration;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Failure {
    /// The policy's doing: an inference error, unusable output, a limit it exhausted itself
    /// (memory, its CPU time, a deadline it spent computing).
    #[error("{0}")]
    Policy(String),
    /// The host's: nothing the policy did.
    #[error("{0}")]
    Host(String),
}

impl Failure {
    pub fn is_host(&self) -> bool {
        matches!(self, Failure::Host(_))
    }
}

impl From<String> for Failure {
    fn from(why: String) -> Self {
        Failure::Policy(why)
    }
}

/// Below this share of its deadline in CPU time, a policy that missed the deadline was
/// starved rather than slow: a model that computes for the whole deadline gets about all of
/// it on an idle core.
pub const STARVED_BELOW: f64 = 0.5;

/// Whose fault a missed deadline of `deadline` is, given the CPU time the policy's process
/// used meanwhile (`None` where it cannot be read: then the policy's).
pub fn missed_deadline(deadline: Duration, cpu_used: Option<Duration>, doing: &str) -> Failure {
    let ms = deadline.as_millis();
    match cpu_used {
        Some(used) if used.as_secs_f64() < deadline.as_secs_f64() * STARVED_BELOW => Failure::Host(format!(
            "the policy got only {} ms of CPU time in the {ms} ms it had to {doing}: the cell's host was too busy",
            used.as_millis()
        )),
        _ => Failure::Policy(format!("the policy took longer than {ms} ms to {doing}; the limit is {ms} ms")),
    }
}

/// CPU time used so far by process `pid`, all its threads (Linux: each thread's
/// `/proc/<pid>/task/<tid>/schedstat` starts with its time on a CPU in nanoseconds).
pub fn cpu_time(pid: u32) -> Option<Duration> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).ok()?;
    let mut ns = 0u64;
    for task in tasks.flatten() {
        // A thread that ended since the listing has no file left; its time is gone with it.
        let Ok(stat) = std::fs::read_to_string(task.path().join("schedstat")) else { continue };
        ns += stat.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(Duration::from_nanos(ns))
}

/// CPU time used so far by the calling thread.
pub fn thread_cpu_time() -> Option<Duration> {
    let stat = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    Some(Duration::from_nanos(stat.split_whitespace().next()?.parse().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missed_deadline_is_the_hosts_only_when_the_policy_was_starved() {
        let d = Duration::from_millis(400);
        assert!(missed_deadline(d, Some(Duration::from_millis(50)), "answer").is_host());
        assert!(!missed_deadline(d, Some(Duration::from_millis(390)), "answer").is_host());
        assert!(!missed_deadline(d, None, "answer").is_host());
        // This thread's own time, which only grows while it runs.
        let me = || thread_cpu_time().expect("linux");
        let (before, total) = (me(), cpu_time(std::process::id()).expect("linux"));
        // Spins until 20 ms of CPU time are counted: on a loaded machine that takes longer than
        // 20 ms of wall time, but a counter that did not grow would never get there.
        let spin = std::time::Instant::now();
        while me() < before + Duration::from_millis(20) && spin.elapsed() < Duration::from_secs(10) {}
        assert!(me() >= before + Duration::from_millis(20), "this thread's CPU time did not grow in {:?}", spin.elapsed());
        assert!(cpu_time(std::process::id()).unwrap() >= total.min(before));
    }
}
