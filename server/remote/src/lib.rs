//! Remote policies (`docs/remote-policies.md`): a policy its owner serves, reached over an
//! openpi-compatible WebSocket. This crate holds the wire format ([`msgpack`]), where a policy
//! may be reached ([`address`]), the client of one session ([`client`]), the mapping between a
//! cell's observation and the policy's contract ([`observation`]) and the [`Remote`] policy a
//! cell's episode loop runs like any other.

pub mod address;
pub mod client;
pub mod msgpack;
pub mod observation;
pub mod remote;

pub use client::{Error, Limits, Session};
pub use remote::Remote;
