//! Policy packages (`docs/policy-format.md`): an ONNX model plus `policy.toml`, checked at upload
//! in the portal's stub environment and run on the worker, both with tract (pure Rust).

pub mod failure;
pub mod isolated;
pub mod manifest;
pub mod model;
pub mod package;

pub use failure::Failure;
pub use isolated::{Act, Isolated, Query, Runner};
pub use manifest::{ActionMode, Layout, Manifest};
pub use model::{Policy, Validation};
pub use package::Package;
