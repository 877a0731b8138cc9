//! This server's wake-ups between its parts: the scheduler waits for work (a new submission, a
//! finished trial, an idle robot), and live submission pages wait for results to change. Other
//! servers' changes reach them by polling the database; these only shorten the wait here.

use tokio::sync::{Notify, watch};

pub struct Signals {
    results: watch::Sender<u64>,
    scheduler: Notify,
}

impl Default for Signals {
    fn default() -> Self {
        Signals { results: watch::Sender::new(0), scheduler: Notify::new() }
    }
}

impl Signals {
    /// A trial started or ended here.
    pub fn results_changed(&self) {
        self.results.send_modify(|n| *n = n.wrapping_add(1));
    }

    /// How many times results changed here: a version for caches of what results show.
    pub fn results_version(&self) -> u64 {
        *self.results.borrow()
    }

    pub fn watch_results(&self) -> watch::Receiver<u64> {
        self.results.subscribe()
    }

    /// There may be work for the scheduler.
    pub fn wake_scheduler(&self) {
        self.scheduler.notify_one();
    }

    pub async fn scheduler_woken(&self) {
        self.scheduler.notified().await
    }
}
