//! Credentials and the limits on using them.
//!
//! - [`secrets`]: random tokens and their SHA-256 fingerprints (only fingerprints are stored);
//! - [`password`]: argon2id hashing, off the async runtime;
//! - [`ratelimit`]: login attempt limits;
//! - [`client`]: the client address behind trusted proxies.
//!
//! Who may call which route is declared with the route (`routes::access`).

pub mod client;
pub mod password;
pub mod ratelimit;
pub mod secrets;
