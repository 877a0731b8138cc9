use std::net::IpAddr;
use std::num::NonZeroU32;

use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter};

/// Limits login (and sign-up) attempts per client address and per account, so neither one
/// address guessing many passwords nor many addresses guessing one password gets far.
pub struct LoginLimiter {
    by_ip: DefaultKeyedRateLimiter<IpAddr>,
    by_account: DefaultKeyedRateLimiter<String>,
    clock: DefaultClock,
}

impl LoginLimiter {
    pub fn new(per_minute: u32) -> Self {
        let quota = Quota::per_minute(NonZeroU32::new(per_minute.max(1)).expect("nonzero"));
        Self { by_ip: RateLimiter::keyed(quota), by_account: RateLimiter::keyed(quota), clock: DefaultClock::default() }
    }

    /// `Err(seconds to wait)` when over the limit. An attempt counts against both keys.
    pub fn check(&self, ip: IpAddr, account: Option<&str>) -> Result<(), u64> {
        let wait = |n: governor::NotUntil<_>| n.wait_time_from(self.clock.now()).as_secs() + 1;
        self.by_ip.check_key(&ip).map_err(wait)?;
        if let Some(account) = account {
            self.by_account.check_key(&account.to_owned()).map_err(wait)?;
        }
        Ok(())
    }

    /// Forget keys whose limits have fully recovered (called periodically).
    pub fn prune(&self) {
        self.by_ip.retain_recent();
        self.by_account.retain_recent();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_per_ip_and_per_account() {
        let l = LoginLimiter::new(3);
        let ip: IpAddr = [127, 0, 0, 1].into();
        let other: IpAddr = [127, 0, 0, 2].into();
        for _ in 0..3 {
            l.check(ip, Some("a@x")).unwrap();
        }
        assert!(l.check(ip, Some("b@x")).unwrap_err() >= 1);
        // Another address is limited on the same account...
        assert!(l.check(other, Some("a@x")).is_err());
        // ...but not on a fresh one.
        l.check(other, Some("c@x")).unwrap();
    }
}
