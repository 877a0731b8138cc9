//! Wire types shared by the portal server and its clients.
//!
//! Everything that crosses a process boundary as JSON is defined here once, so the server,
//! the robot worker and the tests agree on field names by construction.

pub mod api;
pub mod cell;
pub mod role;
pub mod state;
pub mod task;
pub mod worker;

pub use cell::CellClass;
pub use role::Role;
pub use state::{SubmissionState, TrialState};
pub use task::Task;
