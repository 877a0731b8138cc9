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
