//! The frozen ONNX reference policy: the small example model every task offers as its example
//! package, built into the binary and pinned by SHA-256. Real cells run it in their canary
//! blocks (`evaluation/canaries.rs`); the example packages are made from it.

use portal_protocol::Task;
use sha2::{Digest, Sha256};

/// The model, as shipped.
pub static MODEL: &[u8] = include_bytes!("../../../../tests/fixtures/policies/valid.onnx");
/// Its SHA-256: a test fails when the model changes without this (and the canary histories
/// built on it start over under a new policy).
pub const MODEL_SHA256: &str = "2453bf7e0309258a922075f3796addc7623a20f49fbf6f06123a2f3b6c5bb847";

/// The reference policy's package for `task`, byte for byte the same every time.
pub fn package(task: Task) -> Vec<u8> {
    portal_policy::package::write(&portal_policy::Manifest::example(task), MODEL)
}

/// The package's manifest as submissions store it.
pub fn manifest(task: Task) -> String {
    serde_json::to_string(&portal_policy::Manifest::example(task)).expect("manifests serialise")
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_model_is_the_pinned_one_and_its_packages_are_reproducible() {
        assert_eq!(sha256_hex(MODEL), MODEL_SHA256);
        for task in Task::ALL {
            assert_eq!(sha256_hex(&package(task)), sha256_hex(&package(task)));
        }
    }
}
