//! Policy uploads cost the server disk and CPU whether they are accepted or not (a rejected
//! one is still received, spooled and checked), and sign-up is open. So every upload, a dry
//! run included, counts against a per-user rate, and a server receives at most
//! `concurrent_uploads` at once: with each at most `max_package_bytes`, their temporary files
//! never take more than the product of the two.

use std::num::NonZeroU32;
use std::sync::Arc;

use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::{AppError, AppResult};

/// How long a client refused for want of a slot is told to wait.
const BUSY_RETRY_SECS: u64 = 5;

pub struct UploadGate {
    per_user: DefaultKeyedRateLimiter<i64>,
    slots: Arc<Semaphore>,
    clock: DefaultClock,
}

/// Held while an upload is received, checked and stored.
pub struct UploadSlot(#[allow(dead_code)] OwnedSemaphorePermit);

impl UploadGate {
    pub fn new(per_hour: u32, concurrent: usize) -> Self {
        let quota = Quota::per_hour(NonZeroU32::new(per_hour.max(1)).expect("nonzero"));
        Self { per_user: RateLimiter::keyed(quota), slots: Arc::new(Semaphore::new(concurrent.max(1))), clock: DefaultClock::default() }
    }

    /// A slot for one upload by `user_id`, or the refusal: over the user's rate
    /// ([`AppError::RateLimited`]) or no slot free ([`AppError::UploadsBusy`]).
    /// A refusal for want of a slot does not count against the user's rate.
    pub fn admit(&self, user_id: i64) -> AppResult<UploadSlot> {
        let permit = self.slots.clone().try_acquire_owned().map_err(|_| AppError::UploadsBusy { retry_after_secs: BUSY_RETRY_SECS })?;
        self.per_user
            .check_key(&user_id)
            .map_err(|n| AppError::RateLimited { retry_after_secs: n.wait_time_from(self.clock.now()).as_secs() + 1 })?;
        Ok(UploadSlot(permit))
    }

    /// Forget users whose rate has fully recovered (called periodically).
    pub fn prune(&self) {
        self.per_user.retain_recent();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_user_over_the_rate_and_a_full_server_are_refused() {
        let gate = UploadGate::new(2, 3);
        let a = gate.admit(1).unwrap();
        let _b = gate.admit(1).unwrap();
        assert!(matches!(gate.admit(1), Err(AppError::RateLimited { retry_after_secs }) if retry_after_secs >= 1));
        // The refused one gave its slot back; another user takes it, and then none is left.
        let _c = gate.admit(2).unwrap();
        assert!(matches!(gate.admit(3), Err(AppError::UploadsBusy { .. })));
        drop(a);
        assert!(gate.admit(3).is_ok(), "a refusal for want of a slot did not use the rate");
    }
}
