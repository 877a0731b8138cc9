//! Measuring the offline metric (TOTO §6.4) on each task's current private set
//! (`metric_set.rs`: a frozen, versioned list of demonstrations with the SHA-256 of every
//! recording): this loop measures every submission not yet measured on its task's current
//! version, and boards show only values measured on it.

use std::time::Duration;

use portal_protocol::Task;

use super::offline::Offline;

const ROUND: Duration = Duration::from_secs(5);
/// Submissions re-measured per round, so one round never runs for long.
const MEASURE_PER_ROUND: i64 = 20;

/// Measures, round after round, what is not yet measured on its task's current set.
pub async fn run(offline: Offline) {
    loop {
        for task in Task::ALL {
            if let Err(e) = step(&offline, task).await {
                tracing::warn!(%task, error = %e, "measuring the offline metric failed");
            }
        }
        tokio::time::sleep(ROUND).await;
    }
}

async fn step(offline: &Offline, task: Task) -> anyhow::Result<()> {
    let store = offline.store.as_ref();
    let Some(set) = store.validation_set(task.as_str()).await? else { return Ok(()) };
    for sub in store.submissions_to_measure(task.as_str(), &set.label(), MEASURE_PER_ROUND).await? {
        // Never measured: it would send the private set's observations to the policy's owner.
        if crate::evaluation::remote::manifest_of(&sub).is_some() {
            store.set_offline_metric(sub.id, &set.label(), None, 0, 0).await?;
            continue;
        }
        match offline.measure(&sub).await {
            Ok(Some(mse)) => tracing::info!(submission = sub.id, set = %set.label(), mse, "offline action error measured"),
            // Unmeasurable (a broken package): marked so it is not tried every round.
            Ok(None) => store.set_offline_metric(sub.id, &set.label(), None, 0, 0).await?,
            Err(e) => tracing::warn!(submission = sub.id, error = %e, "measuring the offline metric failed"),
        }
    }
    Ok(())
}
