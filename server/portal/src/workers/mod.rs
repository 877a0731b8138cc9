//! Robot workers connected to this server (`portal.worker.v1`, `docs/protocol.md`).
//!
//! The database holds the durable state (which connection is current, when it last spoke), so
//! every server derives a robot's status alike; [`hub`] holds this server's live sockets, and
//! [`connection`] runs each one.

pub mod connection;
pub mod hub;

pub use connection::{DRAIN_AFTER_CLOSE, WorkerLinks, serve_socket};
pub use hub::{WorkerCommand, WorkerHub, close_with};
