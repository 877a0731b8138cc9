//! The real `portal` executable: admin commands without a server, and `serve` with its
//! signals.

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use portal_store::DatabaseConfig;
use reqwest::StatusCode;

use crate::harness::*;

const PORTAL: &str = env!("CARGO_BIN_EXE_portal");

pub(crate) fn storage_args(db: &DatabaseConfig, dir: &std::path::Path) -> Vec<String> {
    let mut args = vec!["--data-dir".to_string(), dir.display().to_string()];
    if let DatabaseConfig::Postgres { url } = db {
        args.extend(["--database-url".to_string(), url.clone()]);
    }
    args
}

pub(crate) fn run(args: &[String], stdin: &str) -> (bool, String, String) {
    let mut child =
        Command::new(PORTAL).args(args).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("portal runs");
    // The command may exit without reading its input (bad arguments, or it needs none).
    if let Err(e) = child.stdin.take().unwrap().write_all(stdin.as_bytes()) {
        assert_eq!(e.kind(), std::io::ErrorKind::BrokenPipe, "writing stdin: {e}");
    }
    let out = child.wait_with_output().unwrap();
    (out.status.success(), String::from_utf8(out.stdout).unwrap(), String::from_utf8(out.stderr).unwrap())
}

#[tokio::test]
async fn admin_commands_work_without_a_server_and_their_token_authenticates() {
    let dir = tempfile::tempdir().unwrap();
    let db = test_database(dir.path()).await;
    let base = storage_args(&db.config, dir.path());
    let with = |extra: &[&str]| -> Vec<String> { base.iter().cloned().chain(extra.iter().map(|s| s.to_string())).collect() };

    let (ok, out, err) =
        run(&with(&["admin", "create-user", "--email", "Chief@Example.org", "--role", "admin"]), "a long admin password\n");
    assert!(ok, "{err}");
    assert!(out.contains("chief@example.org") && out.contains("admin"), "{out}");

    let (ok, out, err) = run(&with(&["admin", "create-token", "--email", "chief@example.org"]), "");
    assert!(ok, "{err}");
    let token = out.strip_suffix('\n').expect("one line");
    assert!(!token.contains('\n') && token.starts_with("pat_"), "only the token is printed: {out:?}");

    // Errors are explained and change nothing.
    let (ok, _, err) = run(&with(&["admin", "create-user", "--email", "x@example.org"]), "");
    assert!(!ok && err.contains("standard input"), "{err}");
    let (ok, _, err) = run(&with(&["admin", "create-user", "--email", "chief@example.org"]), "another password!\n");
    assert!(!ok && err.contains("already exists"), "{err}");
    let (ok, _, err) = run(&with(&["admin", "create-user", "--email", "y@example.org", "--role", "king"]), "pw pw pw pw pw\n");
    assert!(!ok && err.contains("unknown role"), "{err}");
    let (ok, _, err) = run(&with(&["admin", "create-token", "--email", "ghost@example.org"]), "");
    assert!(!ok && err.contains("no account"), "{err}");

    let (ok, out, err) = run(&with(&["admin", "create-robot", "--name", "sim-pour-1", "--task", "pouring", "--sim"]), "");
    assert!(ok, "{err}");
    let robot_token = out.strip_suffix('\n').expect("one line");
    assert!(robot_token.starts_with("rbt_") && !robot_token.contains('\n'), "only the token: {out:?}");
    let (ok, _, err) = run(&with(&["admin", "create-robot", "--name", "sim-pour-1", "--task", "pouring"]), "");
    assert!(!ok && err.contains("already exists"), "{err}");
    let (ok, _, err) = run(&with(&["admin", "create-robot", "--name", "x", "--task", "juggling"]), "");
    assert!(!ok && err.contains("unknown task"), "{err}");

    // Robot modes from the command line.
    let (ok, out, err) = run(&with(&["admin", "set-mode", "--robot", "sim-pour-1", "--mode", "teleop"]), "");
    assert!(ok && out.contains("sim-pour-1 is in teleop mode"), "{out} {err}");
    let (ok, _, err) = run(&with(&["admin", "set-mode", "--robot", "sim-pour-1", "--mode", "flying"]), "");
    assert!(!ok && err.contains("unknown robot mode"), "{err}");
    let (ok, _, err) = run(&with(&["admin", "set-mode", "--robot", "ghost", "--mode", "teleop"]), "");
    assert!(!ok && err.contains("no robot named ghost"), "{err}");

    // A server on the same data authenticates the token.
    let mut config = portal::Config::embedded(dir.path());
    config.bind = "127.0.0.1:0".parse().unwrap();
    config.sim_cells = 0;
    config.storage.database = db.config.clone();
    let server = portal::start(config).await.unwrap();
    let res = reqwest::Client::new().get(format!("http://{}/api/v1/me", server.addr)).bearer_auth(token).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let me: serde_json::Value = res.json().await.unwrap();
    assert_eq!((me["email"].as_str(), me["role"].as_str()), (Some("chief@example.org"), Some("admin")));
    let robots: Vec<serde_json::Value> = reqwest::get(format!("http://{}/api/v1/robots", server.addr)).await.unwrap().json().await.unwrap();
    assert_eq!(robots.len(), 1);
    assert_eq!(
        (robots[0]["name"].as_str(), robots[0]["kind"].as_str(), robots[0]["mode"].as_str()),
        (Some("sim-pour-1"), Some("sim"), Some("teleop"))
    );
    let users = server.state.store.list_users().await.unwrap();
    assert_eq!(users.len(), 1, "failed commands wrote nothing");
    let audit = server.state.store.audit_log(10).await.unwrap();
    assert_eq!(audit[0].action, "robot.mode.teleop");
    assert_eq!(audit[1].action, "robot.create");
    assert_eq!(audit[2].action, "user.create");
    assert_eq!(audit[0].actor_id, None, "command-line actions are audited as such");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn serve_starts_from_environment_settings_and_stops_on_sigterm() {
    serve_and_stop_with("-TERM").await;
}

#[tokio::test]
async fn serve_stops_gracefully_on_sigint_too() {
    serve_and_stop_with("-INT").await;
}

async fn serve_and_stop_with(signal: &str) {
    let dir = tempfile::tempdir().unwrap();
    let db = test_database(dir.path()).await;
    let mut cmd = Command::new(PORTAL);
    cmd.arg("serve")
        .env("PORTAL_BIND", "127.0.0.1:0")
        .env("PORTAL_DATA_DIR", dir.path())
        .env("PORTAL_LOG_FORMAT", "json")
        .env("PORTAL_SIM_CELLS", "0")
        .env_remove("RUST_LOG")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    if let DatabaseConfig::Postgres { url } = &db.config {
        cmd.env("PORTAL_DATABASE_URL", url);
    }
    let mut child = cmd.spawn().unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let deadline = Instant::now() + Duration::from_secs(60);
    let addr = loop {
        let line = rx.recv_timeout(deadline.saturating_duration_since(Instant::now())).expect("server logs its address");
        let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_else(|_| panic!("log lines are JSON: {line}"));
        if v["message"] == "portal listening" {
            break v["addr"].as_str().unwrap().to_owned();
        }
    };
    let res = reqwest::get(format!("http://{addr}/healthz")).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    if matches!(db.config, DatabaseConfig::Sqlite { .. }) {
        assert!(dir.path().join("portal.db").exists(), "SQLite file under the data dir");
        assert!(dir.path().join("blobs").is_dir(), "blob store under the data dir");
    }

    let status = Command::new("kill").args([signal, &child.id().to_string()]).status().unwrap();
    assert!(status.success());
    let exit = child.wait().unwrap();
    assert!(exit.success(), "clean exit on {signal}: {exit:?}");
    // The reader ends at EOF, after the last line the server wrote.
    reader.join().unwrap();
    let rest: Vec<String> = rx.try_iter().collect();
    assert!(rest.iter().any(|l| l.contains("portal stopped")), "{rest:?}");
}
