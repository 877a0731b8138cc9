//! The simulated TOTO robot cell (SPEC §3): a Panda-like arm under joint position control at
//! 30 Hz, granular material of rigid spheres (rapier3d), the scooping and pouring tasks with
//! their variation factors, an RGB-D camera rendered on the CPU, and scripted experts.

pub mod cell;
pub mod conditions;
pub mod expert;
pub mod kinematics;

pub use cell::{Action, CONTROL_HZ, Sim};
pub use conditions::{Conditions, Lighting, Location, MATERIALS, TARGETS};
