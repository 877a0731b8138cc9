//! The build of this program, as results record it.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// A program's build: its crate version and the commit it was built from (`unknown` when
/// built outside a git checkout without `PORTAL_BUILD_COMMIT`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Build {
    pub version: String,
    pub commit: String,
}

/// The crate version of the portal's workspace.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
/// The commit this build was made from.
pub const COMMIT: &str = env!("PORTAL_BUILD_COMMIT");

impl Build {
    /// This program's build.
    pub fn this() -> Build {
        Build { version: VERSION.into(), commit: COMMIT.into() }
    }

    /// `0.1.0+3f2a9c1d0e4b`: the version and the commit's first 12 characters.
    pub fn short(&self) -> String {
        format!("{}+{}", self.version, self.commit.get(..12).unwrap_or(&self.commit))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_build_names_a_commit() {
        let b = Build::this();
        assert_eq!(b.version, env!("CARGO_PKG_VERSION"));
        assert!(b.commit == "unknown" || (b.commit.len() >= 40 && b.commit.chars().all(|c| c.is_ascii_hexdigit())), "{b:?}");
        assert!(b.short().starts_with(&format!("{}+", b.version)));
    }
}
