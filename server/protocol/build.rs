//! Embeds the commit the portal is built from (`PORTAL_BUILD_COMMIT` when set, as a packager
//! building outside a git checkout would, else git's `HEAD`), so every result can name the
//! build that produced it.

use std::path::{Path, PathBuf};
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).current_dir(env!("CARGO_MANIFEST_DIR")).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned()).filter(|s| !s.is_empty())
}

/// Re-run when `path` changes; only files that exist, or cargo would re-run every build.
fn watch(path: &Path) {
    if path.exists() {
        println!("cargo:rerun-if-changed={}", path.display());
    }
}

fn main() {
    println!("cargo:rerun-if-env-changed=PORTAL_BUILD_COMMIT");
    let given = std::env::var("PORTAL_BUILD_COMMIT").ok().filter(|c| !c.trim().is_empty());
    if given.is_none()
        && let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]).map(PathBuf::from)
    {
        // HEAD moves on checkout, the branch's ref (loose or packed) on commit.
        watch(&dir.join("HEAD"));
        watch(&dir.join("packed-refs"));
        if let Some(head) =
            std::fs::read_to_string(dir.join("HEAD")).ok().and_then(|h| h.strip_prefix("ref: ").map(|r| r.trim().to_owned()))
        {
            watch(&dir.join(head));
        }
    }
    let commit = given.or_else(|| git(&["rev-parse", "HEAD"])).unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=PORTAL_BUILD_COMMIT={commit}");
}
