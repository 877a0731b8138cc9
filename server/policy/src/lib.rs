//! Policy packages (`docs/policy-format.md`): an ONNX model plus `policy.toml`, checked at upload
//! in the portal's stub environment and run on the worker, both with tract (pure Rust); or a
//! remote policy's `policy.toml` alone (format 2, `docs/remote-policies.md`).

pub mod failure;
pub mod isolated;
pub mod manifest;
pub mod model;
pub mod package;
pub mod remote;

pub use failure::Failure;
pub use isolated::{Act, Execution, Frame, Isolated, Observation, Query, RemoteTiming, Runner};
pub use manifest::{ActionMode, Layout, Manifest};
pub use model::{Policy, Stub, Validation};
pub use package::{Contents, Package};
pub use remote::RemoteManifest;
