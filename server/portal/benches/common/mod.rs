//! What several benchmarks share.

/// A memory figure of this process from `/proc/self/status` (`VmRSS`, `VmHWM`, ...) in MiB;
/// NaN where `/proc` has none.
pub fn status_mib(field: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.strip_prefix(field).is_some_and(|rest| rest.starts_with(':')))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// The process's peak resident memory.
#[allow(dead_code)] // not every benchmark reports the peak
pub fn vm_hwm_mib() -> f64 {
    status_mib("VmHWM")
}
