//! The robot-side agent. A worker drives one robot cell through the [`Robot`] trait — the
//! simulator ([`SimRobot`]) or, later, a real arm behind the driver bridge — with the same code
//! path either way (TriFinger's principle), and keeps it connected to the portal over
//! `portal.worker.v1` (`docs/protocol.md`), reconnecting with backoff.

mod link;
pub mod recording;
mod robot;

pub use link::{RunError, WorkerConfig, run};
pub use robot::{EpisodeOutcome, Robot, RobotDescription, SimRobot, VIDEO_HZ};
