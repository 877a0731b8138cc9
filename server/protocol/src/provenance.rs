//! What produced a result: the software a cell runs, as its worker declares it and its
//! recordings carry it (`docs/protocol.md`, Provenance).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The software that moves a cell: its simulator, or the driver of a real robot.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CellSoftware {
    /// A simulated cell: the simulator's name and version, and its physics fingerprint (a
    /// hash that changes with anything that changes dynamics or rendering).
    Simulator { name: String, version: String, fingerprint: String },
    /// A real cell: its driver's declared name and version, and the hash of its calibration
    /// (`undeclared` where the driver names none).
    Driver { name: String, version: String, calibration: String },
}

/// What a driver that declares nothing is recorded as.
pub const UNDECLARED: &str = "undeclared";

/// What produced a trial's result, as the portal recorded it with the result: read from the
/// recording the result was checked against, with the robot and the server that took it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrialProvenance {
    /// The recording the result was checked against.
    pub episode_id: String,
    pub robot_id: i64,
    /// The robot's name when the result was recorded.
    pub robot: String,
    pub cell_class: String,
    pub software: CellSoftware,
    /// The worker that recorded the episode.
    pub worker: crate::build::Build,
    /// The portal server that checked and recorded the result.
    pub server: crate::build::Build,
    /// The version of the task's grid of trial conditions.
    pub grid_version: u32,
    pub seed: i64,
    /// The package's SHA-256, or `builtin:<controller>`.
    pub policy: String,
    #[serde(with = "crate::time::iso")]
    #[schema(value_type = String, format = DateTime)]
    pub recorded_at: i64,
}

text_enum! {
    /// Which kind of software moves a cell.
    pub enum SoftwareKind ("cell software kind") {
        Simulator => "simulator",
        Driver => "driver",
    }
}

impl CellSoftware {
    pub fn kind(&self) -> SoftwareKind {
        match self {
            CellSoftware::Simulator { .. } => SoftwareKind::Simulator,
            CellSoftware::Driver { .. } => SoftwareKind::Driver,
        }
    }

    /// The physics fingerprint of a simulator; `None` for a real cell.
    pub fn fingerprint(&self) -> Option<&str> {
        match self {
            CellSoftware::Simulator { fingerprint, .. } => Some(fingerprint),
            CellSoftware::Driver { .. } => None,
        }
    }

    /// `portal-sim 0.1.0` or `franka-driver 2.3`.
    pub fn label(&self) -> String {
        match self {
            CellSoftware::Simulator { name, version, .. } | CellSoftware::Driver { name, version, .. } => format!("{name} {version}"),
        }
    }
}
