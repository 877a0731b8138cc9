use std::net::IpAddr;
use std::num::NonZeroU32;

use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter};

/// How many addresses' worth of attempts an account takes in all before it is limited
/// everywhere (many addresses guessing one password).
pub const ACCOUNT_SPREAD: u32 = 10;

/// Limits login (and sign-up) attempts per client address, per account from one address,
/// and per account from everywhere at `ACCOUNT_SPREAD` times the rate. One address guessing
/// many passwords, or one password, is stopped at its own limit before it uses much of the
/// account's, so the owner signing in from elsewhere still gets in; only a flood from many
/// addresses at once limits the account itself.
pub struct LoginLimiter {
    by_ip: DefaultKeyedRateLimiter<IpAddr>,
    by_account_ip: DefaultKeyedRateLimiter<(String, IpAddr)>,
    by_account: DefaultKeyedRateLimiter<String>,
    clock: DefaultClock,
}

impl LoginLimiter {
    pub fn new(per_minute: u32) -> Self {
        let per_minute = per_minute.max(1);
        let quota = Quota::per_minute(NonZeroU32::new(per_minute).expect("nonzero"));
        let spread = Quota::per_minute(NonZeroU32::new(per_minute.saturating_mul(ACCOUNT_SPREAD)).expect("nonzero"));
        Self {
            by_ip: RateLimiter::keyed(quota),
            by_account_ip: RateLimiter::keyed(quota),
            by_account: RateLimiter::keyed(spread),
            clock: DefaultClock::default(),
        }
    }

    /// `Err(seconds to wait)` when over a limit. Keys are checked narrowest first and a refused
    /// attempt consumes nothing further, so a limited address cannot drain the account's share.
    pub fn check(&self, ip: IpAddr, account: Option<&str>) -> Result<(), u64> {
        let wait = |n: governor::NotUntil<_>| n.wait_time_from(self.clock.now()).as_secs() + 1;
        self.by_ip.check_key(&ip).map_err(wait)?;
        if let Some(account) = account {
            self.by_account_ip.check_key(&(account.to_owned(), ip)).map_err(wait)?;
            self.by_account.check_key(&account.to_owned()).map_err(wait)?;
        }
        Ok(())
    }

    /// Forget keys whose limits have fully recovered (called periodically).
    pub fn prune(&self) {
        self.by_ip.retain_recent();
        self.by_account_ip.retain_recent();
        self.by_account.retain_recent();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_address_cannot_lock_the_owner_out() {
        let l = LoginLimiter::new(3);
        let flood: IpAddr = [198, 51, 100, 7].into();
        let owner: IpAddr = [203, 0, 113, 9].into();
        for _ in 0..3 {
            l.check(flood, Some("a@x")).unwrap();
        }
        // The flooding address is stopped, on this account and on any other...
        for _ in 0..100 {
            assert!(l.check(flood, Some("a@x")).is_err());
        }
        assert!(l.check(flood, Some("b@x")).unwrap_err() >= 1);
        // ...while the owner, elsewhere, still signs in.
        l.check(owner, Some("a@x")).unwrap();
    }

    #[test]
    fn many_addresses_on_one_account_are_limited_together() {
        let l = LoginLimiter::new(1);
        let mut refused = 0;
        for i in 0..(ACCOUNT_SPREAD + 5) {
            let ip: IpAddr = [10, 0, 0, i as u8].into();
            if l.check(ip, Some("a@x")).is_err() {
                refused += 1;
            }
        }
        assert_eq!(refused, 5, "the account takes {ACCOUNT_SPREAD} addresses' worth, then no more");
    }
}
