//! Who is calling, and what they may do.
//!
//! - [`secrets`]: random tokens and their SHA-256 fingerprints (only fingerprints are stored);
//! - [`password`]: argon2id hashing, off the async runtime;
//! - [`ratelimit`]: login attempt limits;
//! - [`access`]: the per-route role requirement, enforced by middleware from the route table.

pub mod access;
pub mod client;
pub mod password;
pub mod ratelimit;
pub mod secrets;

pub use access::{Access, CurrentUser};
