//! The robot-side agent. A worker drives one robot cell through the [`Robot`] trait — the
//! simulator ([`SimRobot`]) or a real arm behind the driver bridge ([`bridge`]) — with the same code
//! path either way (TriFinger's principle), and keeps it connected to the portal over
//! `portal.worker.v1` (`docs/protocol.md`), reconnecting with backoff.

pub mod bridge;
pub mod episode;
mod link;
mod robot;
pub mod teleop;
mod unacked;
pub mod upload;

pub use episode::{EpisodeOutcome, Provenance, VIDEO_HZ};
pub use link::{RunError, WorkerConfig, run};
pub use robot::{Action, Measured, Observation, Robot, RobotDescription, RobotError, SimFault, SimRobot, sim_conditions};
