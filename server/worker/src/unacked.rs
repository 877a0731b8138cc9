//! Trial results the portal has not acknowledged yet. A result is kept until a server says it
//! has decided on it (`result_ack`, protocol version 6), sent again first on every new
//! connection (to whichever server of the portal the worker reaches) and, while unanswered,
//! every [`RESEND_AFTER`] on the live one: a server that dies with a result in flight never
//! makes a trial run again, which on a real robot would be another, different trial. Sending
//! one twice is harmless: the portal is idempotent on trial and lease. While a result is kept
//! the cell reports itself busy, so the portal keeps renewing the trial's lease.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use portal_protocol::worker::{TrialReport, WorkerMessage};

/// An unanswered result is sent again after this long on the same connection.
pub const RESEND_AFTER: Duration = Duration::from_secs(5);
/// A result unanswered this long is given up (its lease is long gone; the portal re-ran the
/// trial or will).
pub const KEEP_FOR: Duration = Duration::from_secs(600);

struct Kept {
    report: TrialReport,
    kept_since: Instant,
    sent_at: Instant,
}

/// The results kept, by trial and lease.
#[derive(Default)]
pub struct Unacked(Mutex<BTreeMap<(i64, String), Kept>>);

impl Unacked {
    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<(i64, String), Kept>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Keeps a result and returns the message that sends it now.
    pub fn keep(&self, trial_id: i64, lease_id: String, report: TrialReport, now: Instant) -> WorkerMessage {
        self.lock().insert((trial_id, lease_id.clone()), Kept { report: report.clone(), kept_since: now, sent_at: now });
        WorkerMessage::TrialResult { trial_id, lease_id, report }
    }

    /// Forgets an acknowledged result; `false` when it was not kept (already acknowledged).
    pub fn acknowledged(&self, trial_id: i64, lease_id: &str) -> bool {
        self.lock().remove(&(trial_id, lease_id.to_owned())).is_some()
    }

    pub fn contains(&self, trial_id: i64, lease_id: &str) -> bool {
        self.lock().contains_key(&(trial_id, lease_id.to_owned()))
    }

    pub fn is_empty(&self) -> bool {
        self.lock().is_empty()
    }

    /// Every kept result, oldest trial first: what a new connection sends before anything else.
    pub fn all(&self, now: Instant) -> Vec<WorkerMessage> {
        self.take(now, |_| true)
    }

    /// The results unanswered for [`RESEND_AFTER`]; those kept past [`KEEP_FOR`] are given up.
    pub fn due(&self, now: Instant) -> Vec<WorkerMessage> {
        self.take(now, |k| now.duration_since(k.sent_at) >= RESEND_AFTER)
    }

    fn take(&self, now: Instant, pick: impl Fn(&Kept) -> bool) -> Vec<WorkerMessage> {
        let mut kept = self.lock();
        kept.retain(|(trial_id, _), k| {
            let keep = now.duration_since(k.kept_since) < KEEP_FOR;
            if !keep {
                tracing::error!(trial_id, "no server of the portal acknowledged this trial's result in 10 minutes; giving it up");
            }
            keep
        });
        let mut out = Vec::new();
        for ((trial_id, lease_id), k) in kept.iter_mut().filter(|(_, k)| pick(k)) {
            k.sent_at = now;
            out.push(WorkerMessage::TrialResult { trial_id: *trial_id, lease_id: lease_id.clone(), report: k.report.clone() });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fault(n: u32) -> TrialReport {
        TrialReport::RobotFault { error: format!("fault {n}") }
    }

    #[test]
    fn a_result_is_sent_again_until_acknowledged_then_never() {
        let (u, t0) = (Unacked::default(), Instant::now());
        let first = u.keep(2, "l-2".into(), fault(2), t0);
        assert_eq!(first, WorkerMessage::TrialResult { trial_id: 2, lease_id: "l-2".into(), report: fault(2) });
        u.keep(1, "l-1".into(), fault(1), t0 + Duration::from_secs(1));
        // Not due before its time; a new connection gets every one, oldest trial first.
        assert!(u.due(t0 + Duration::from_secs(4)).is_empty());
        let ids = |m: Vec<WorkerMessage>| {
            m.into_iter()
                .map(|m| match m {
                    WorkerMessage::TrialResult { trial_id, .. } => trial_id,
                    other => panic!("{other:?}"),
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(ids(u.due(t0 + RESEND_AFTER)), vec![2]);
        assert_eq!(ids(u.all(t0 + Duration::from_secs(6))), vec![1, 2]);
        // Sending it restarts its clock.
        assert!(u.due(t0 + Duration::from_secs(10)).is_empty());
        // Only the right lease acknowledges it, once.
        assert!(!u.acknowledged(2, "l-other"));
        assert!(u.acknowledged(2, "l-2") && !u.acknowledged(2, "l-2"));
        assert_eq!(ids(u.all(t0 + Duration::from_secs(12))), vec![1]);
        // Given up in the end, so a portal that never answers cannot make it grow for ever.
        assert!(u.all(t0 + KEEP_FOR + Duration::from_secs(1)).is_empty() && u.is_empty());
    }
}
