//! The Python starter kit (`clients/python`) walks the researcher's loop against the real
//! `portal serve` executable: its pytest suite starts the server itself (simulated cells, a
//! small starter release) on this run's database and downloads, trains, validates, submits
//! and watches. Needs a Python with the kit and its `test` extra installed
//! (`PORTAL_TEST_KIT_PYTHON`, else `PORTAL_TEST_PYTHON`); CI installs it into a venv of its
//! own from a running portal's download URL, as `docs/get-started.md` tells a researcher, and
//! sets `PORTAL_TEST_KIT=required`; elsewhere it is skipped with a note when missing. With
//! `PORTAL_TEST_S3_ENDPOINT` (an S3-compatible server on loopback, e.g. moto) the portal keeps
//! all its blobs in a fresh bucket there and the suite checks that they are. With the openpi
//! policy server's Python (`PORTAL_TEST_OPENPI_PYTHON`) the suite serves the model it trained
//! over openpi's wire and checks that it scores exactly as its ONNX export did.

use std::path::PathBuf;
use std::process::Stdio;
use std::time::Duration;

use portal_store::DatabaseConfig;

use crate::harness::*;

#[tokio::test]
async fn the_python_starter_kit_downloads_trains_validates_submits_and_watches() {
    let kit = std::env::var("PORTAL_TEST_KIT_PYTHON").ok().filter(|p| !p.is_empty());
    let install = "pip install 'portal-client[test] @ http://127.0.0.1:8080/downloads/portal_client.tar.gz'";
    let Some(python) = python_in(kit, "portal_client, pytest", "PORTAL_TEST_KIT", install) else { return };
    same_kit_as_this_checkout(&python);
    let dir = tempfile::tempdir().unwrap();
    let db = test_database(dir.path()).await;
    let tests = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../clients/python/tests");
    let mut cmd = tokio::process::Command::new(python);
    cmd.args(["-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "--basetemp"])
        .arg(dir.path().join("pytest"))
        .arg(&tests)
        .env("PORTAL_BIN", env!("CARGO_BIN_EXE_portal"))
        .env_remove("PORTAL_TEST_URL")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true);
    if let DatabaseConfig::Postgres { url } = &db.config {
        cmd.env("PORTAL_KIT_DATABASE_URL", url);
    }
    let mut deselect = Vec::new();
    // With an S3-compatible server (CI's PostgreSQL pass), the portal keeps every blob there.
    match std::env::var("PORTAL_TEST_S3_ENDPOINT") {
        Ok(endpoint) if !endpoint.is_empty() => {
            cmd.env("PORTAL_KIT_S3_ENDPOINT", endpoint);
        }
        _ => {
            assert!(skip_without(false, "PORTAL_TEST_S3", "an S3 server (PORTAL_TEST_S3_ENDPOINT) for the kit's S3 case"));
            deselect.push("not s3");
        }
    }
    // The trained model served by an openpi server gets the ONNX package's rewards.
    match crate::remote::openpi_python() {
        Some(openpi) => {
            cmd.env("PORTAL_KIT_OPENPI_PYTHON", openpi);
        }
        None => deselect.push("not openpi"),
    }
    if !deselect.is_empty() {
        cmd.args(["-k", &deselect.join(" and ")]);
    }
    let out = tokio::time::timeout(Duration::from_secs(1200), cmd.output()).await.expect("the kit's tests end within 20 minutes").unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "pytest failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains(" passed") && !stdout.contains("skipped"), "{stdout}");
}

/// The Python's kit must be this checkout's: a kit left over from an older portal (pip's
/// wheel cache once handed one out) fails here with the file that differs, not deep in pytest.
fn same_kit_as_this_checkout(python: &std::path::Path) {
    let out = std::process::Command::new(python)
        .args(["-c", "import os, portal_client; print(os.path.dirname(portal_client.__file__))"])
        .output()
        .unwrap();
    let installed = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    let src = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../clients/python/src/portal_client");
    for entry in std::fs::read_dir(&src).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "py") {
            let name = path.file_name().unwrap();
            let theirs = std::fs::read(installed.join(name)).ok();
            assert!(
                theirs.as_deref() == Some(&std::fs::read(&path).unwrap()[..]),
                "{} has a different starter kit from this checkout's ({} {}); reinstall it from the portal's /downloads/portal_client.tar.gz",
                python.display(),
                installed.join(name).display(),
                if theirs.is_some() { "differs" } else { "is missing" }
            );
        }
    }
}
