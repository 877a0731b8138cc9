//! JSON bodies of the `/api/v1` HTTP API.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::Role;

/// Every error under `/api` has this shape.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    /// Human-readable explanation of what went wrong and, where possible, how to fix it.
    pub error: String,
    /// Stable machine-readable code, e.g. `not_found`, `unauthorized`, `invalid_input`.
    pub code: String,
}

/// The authenticated caller, as returned by `GET /api/v1/me`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Me {
    pub id: i64,
    pub email: String,
    pub display_name: String,
    pub role: Role,
}

/// Liveness and readiness probes.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Health {
    pub status: String,
}
