//! Two `portal serve` processes with their own data directories on one PostgreSQL and one
//! S3-compatible bucket, with a `portal worker` cell on each, tested as one portal: a
//! submission made through one server runs on the cells of both, its videos play through the
//! other, both serve the same leaderboard, and killing a server mid-evaluation moves its cell
//! to the other with nothing lost or doubled. Needs `PORTAL_TEST_DATABASE_URL` and
//! `PORTAL_TEST_S3_ENDPOINT` (CI's PostgreSQL pass).

use std::collections::HashSet;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use portal_protocol::api::{SubmissionCreated, SubmissionStatus};
use portal_store::DatabaseConfig;

use crate::cli::{run, storage_args};
use crate::faults::Serve;
use crate::harness::*;

struct Worker(std::process::Child);

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

async fn status(client: &reqwest::Client, server: &Serve, token: &str, id: i64) -> Option<SubmissionStatus> {
    let res = client.get(server.url(&format!("/api/v1/submissions/{id}"))).bearer_auth(token).send().await.ok()?;
    res.json().await.ok()
}

#[tokio::test]
async fn two_servers_on_one_database_and_bucket_are_one_portal() {
    let endpoint = std::env::var("PORTAL_TEST_S3_ENDPOINT").unwrap_or_default();
    let dir = tempfile::tempdir().unwrap();
    let db = test_database(dir.path()).await;
    if skip_without(matches!(db.config, DatabaseConfig::Postgres { .. }), "PORTAL_TEST_POSTGRES", "PostgreSQL (PORTAL_TEST_DATABASE_URL)")
        || skip_without(!endpoint.is_empty(), "PORTAL_TEST_S3", "an S3 server (PORTAL_TEST_S3_ENDPOINT)")
    {
        return;
    }
    let bucket = format!("portal-multinode-{}", &uuid::Uuid::new_v4().simple().to_string()[..12]);
    let created = reqwest::Client::new().put(format!("{endpoint}/{bucket}")).send().await.unwrap();
    assert!(created.status().is_success(), "creating the bucket: {}", created.status());
    let env: Vec<(&str, String)> = vec![
        ("PORTAL_S3_BUCKET", bucket.clone()),
        ("PORTAL_S3_ENDPOINT", endpoint.clone()),
        ("PORTAL_S3_REGION", "us-east-1".into()),
        ("PORTAL_S3_ALLOW_HTTP", "true".into()),
        ("PORTAL_S3_ACCESS_KEY_ID", "test".into()),
        ("PORTAL_S3_SECRET_ACCESS_KEY", "test".into()),
        ("PORTAL_WORKER_HEARTBEAT_MS", "1000".into()),
        ("PORTAL_TRIAL_LEASE_MS", "10000".into()),
    ];
    let (dir_a, dir_b) = (dir.path().join("a"), dir.path().join("b"));

    // Accounts and robots from the command line, on the shared database.
    let with = |extra: &[&str]| -> Vec<String> {
        let mut args = storage_args(&db.config, &dir_a);
        args.extend(extra.iter().map(|s| s.to_string()));
        args
    };
    let (ok, _, err) = run(&with(&["admin", "create-user", "--email", "multi@example.org"]), "a long enough password\n");
    assert!(ok, "{err}");
    let (ok, out, err) = run(&with(&["admin", "create-token", "--email", "multi@example.org"]), "");
    assert!(ok, "{err}");
    let pat = out.trim().to_owned();
    let mut robot_tokens = Vec::new();
    for name in ["cell-a", "cell-b"] {
        let (ok, out, err) = run(&with(&["admin", "create-robot", "--name", name, "--task", "pouring", "--sim"]), "");
        assert!(ok, "{err}");
        robot_tokens.push(out.trim().to_owned());
    }

    let a = Serve::start_with(&dir_a, &db.config, &env);
    let b = Serve::start_with(&dir_b, &db.config, &env);
    // Each cell prefers its own server and knows the other.
    let worker = |token: &str, first: &Serve, second: &Serve, spool: &str| {
        Worker(
            Command::new(env!("CARGO_BIN_EXE_portal"))
                .args(["worker", "--sim", "pouring", "--max-backoff-secs", "1", "--token", token])
                .args(["--server", &first.url(""), "--server", &second.url("")])
                .arg("--spool-dir")
                .arg(dir.path().join(spool))
                .env_remove("PORTAL_WORKER_TOKEN")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        )
    };
    let _cell_a = worker(&robot_tokens[0], &a, &b, "spool-a");
    let _cell_b = worker(&robot_tokens[1], &b, &a, "spool-b");

    // Submitted through A.
    let client = reqwest::Client::new();
    let form = reqwest::multipart::Form::new().text("task", "pouring").text("name", "across servers").part(
        "package",
        reqwest::multipart::Part::bytes(crate::scheduling::valid_package(portal_protocol::Task::Pouring)).file_name("p.tar.gz"),
    );
    let res = client.post(a.url("/api/v1/submissions")).bearer_auth(&pat).multipart(form).send().await.unwrap();
    assert_eq!(res.status(), 201, "{}", res.text().await.unwrap());
    let id = res.json::<SubmissionCreated>().await.unwrap().id;

    // Both servers' cells take its trials.
    let store = portal_store::open(&db.config).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let trials = store.trials(id).await.unwrap();
        let robots: HashSet<_> = trials.iter().filter(|t| t.state.as_str() == "finished").filter_map(|t| t.robot_id).collect();
        if robots.len() == 2 && trials.iter().filter(|t| t.state.as_str() == "finished").count() >= 6 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "trials did not run on both cells: {:?}",
            trials.iter().map(|t| (t.state.as_str(), t.robot_id)).collect::<Vec<_>>()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }

    // A dies mid-evaluation; its cell carries on through B.
    let cell_a = store.robots().await.unwrap().into_iter().find(|r| r.name == "cell-a").unwrap().id;
    a.kill();
    let killed_at = portal_store::now_millis();
    let deadline = Instant::now() + Duration::from_secs(180);
    let done = loop {
        if let Some(s) = status(&client, &b, &pat, id).await.filter(|s| s.state == "finished") {
            break s;
        }
        assert!(Instant::now() < deadline, "the submission did not finish on B");
        tokio::time::sleep(Duration::from_millis(250)).await;
    };
    let distinct: HashSet<_> = done.trials.iter().map(|t| t.position).collect();
    assert_eq!((done.trials.len(), distinct.len()), (36, 36));
    assert!(done.trials.iter().all(|t| t.state == "finished"), "{:?}", done.trials.iter().map(|t| &t.state).collect::<Vec<_>>());
    assert_eq!(done.results.all.trials, 36, "each trial counted once");
    // No trial ran twice: a result in flight when A died was kept by its worker and sent
    // again through B. Each trial has exactly one recording, its result's.
    let recordings =
        store.episodes(portal_store::EpisodeFilter { task: Some("pouring".into()), limit: 1000, ..Default::default() }).await.unwrap();
    let mut runs: std::collections::BTreeMap<String, usize> = Default::default();
    for e in &recordings {
        if let Some(trial) = portal::episodes::metadata(e).get(portal_recording::metadata::TRIAL_ID) {
            *runs.entry(trial.to_owned()).or_default() += 1;
        }
    }
    assert_eq!(runs.len(), 36, "{runs:?}");
    assert!(runs.values().all(|n| *n == 1), "a trial ran twice: {runs:?}");
    let trials = store.trials(id).await.unwrap();
    let ran_on: HashSet<_> = trials.iter().filter_map(|t| t.robot_id).collect();
    assert_eq!(ran_on.len(), 2);
    let moved = trials.iter().filter(|t| t.robot_id == Some(cell_a) && t.finished_at.is_some_and(|f| f > killed_at)).count();
    assert!(moved > 0, "A's cell ran nothing after A died: it did not move to B");

    // Videos (recorded through either server, kept in the bucket) play through B.
    for t in done.trials.iter().take(6) {
        let url = t.video_url.as_deref().expect("a video");
        let res = client.get(b.url(url)).bearer_auth(&pat).header("range", "bytes=0-99").send().await.unwrap();
        assert_eq!(res.status(), 206, "{url}");
        assert_eq!(res.bytes().await.unwrap().len(), 100);
    }
    assert!(
        !std::fs::read_dir(&dir_b).unwrap().flatten().any(|e| e.file_name() == "blobs" && e.path().read_dir().unwrap().next().is_some()),
        "no blob on B's disk"
    );

    // A back: both servers serve the same leaderboard.
    let a = Serve::start_with(&dir_a, &db.config, &env);
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let board = |s: &Serve| {
            let (client, url) = (client.clone(), s.url("/api/v1/leaderboard/pouring"));
            async move { client.get(url).send().await.unwrap().json::<serde_json::Value>().await.unwrap() }
        };
        let (from_a, from_b) = (board(&a).await, board(&b).await);
        if from_a == from_b && from_a.to_string().contains("across servers") {
            break;
        }
        assert!(Instant::now() < deadline, "the servers disagree:\n{from_a}\n{from_b}");
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    drop((a, b));
}
