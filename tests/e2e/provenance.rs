//! What produced a result, as its recording says: the cell's class, the simulator and its
//! physics fingerprint, the worker's build, the grid and the policy's bytes, read back with
//! the Python MCAP reader (a tool this project did not write); and the same record in the
//! database and the API, with the robot and the server's build.

use std::time::{Duration, Instant};

use portal_protocol::Role;
use portal_protocol::state::TrialState;

use crate::episodes::submit_example;
use crate::harness::*;

/// Prints a recording's `episode` metadata record as JSON.
const METADATA: &str = r#"
import json, sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    records = [m for m in make_reader(f).iter_metadata() if m.name == "episode"]
print(json.dumps(records[0].metadata))
"#;

/// Counts, independently of the portal, what a recording cost its cell: joint states, the
/// time between consecutive ones where a joint moved over 1e-3 rad (gaps over 1 s excluded),
/// and gripper closes (above 0.6 after being below 0.4).
const WEAR: &str = r#"
import json, sys
from mcap.reader import make_reader
steps, motion_ns, cycles, last, was_open = 0, 0, 0, None, False
with open(sys.argv[1], "rb") as f:
    for schema, channel, message in make_reader(f).iter_messages(topics=[sys.argv[2]]):
        s = json.loads(message.data)
        q = s["position"]
        steps += 1
        if last is not None:
            dt = message.log_time - last[0]
            if dt <= 1_000_000_000 and any(abs(a - b) > 1e-3 for a, b in zip(q, last[1])):
                motion_ns += dt
        last = (message.log_time, q)
        g = s.get("gripper") or 0.0
        if g < 0.4:
            was_open = True
        elif g > 0.6 and was_open:
            was_open, cycles = False, cycles + 1
print(json.dumps({"steps": steps, "motion_ms": motion_ns // 1_000_000, "gripper_cycles": cycles}))
"#;

#[tokio::test]
async fn a_trials_provenance_is_the_same_in_its_recording_the_database_and_the_api() {
    let t = TestServer::start_with(|c| c.sim_cells = 2).await;
    let researcher = t.create_user("r@example.org", Role::Researcher).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let sub = submit_example(&t, &t.token_for(&researcher).await, "provenance").await;
    let deadline = Instant::now() + Duration::from_secs(120);
    let trial = loop {
        if let Some(tr) = t.store().trials(sub).await.unwrap().into_iter().find(|tr| tr.state == TrialState::Finished) {
            break tr;
        }
        assert!(Instant::now() < deadline, "no trial finished");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let _ = t.api(&t.token_for(&researcher).await).post(t.url(&format!("/api/v1/submissions/{sub}/cancel"))).send().await;
    let episode = trial.episode_id.clone().expect("a finished trial has its recording");
    let res = t.api(&t.token_for(&admin).await).get(t.url(&format!("/api/v1/episodes/{episode}/recording"))).send().await.unwrap();
    assert_eq!(res.status(), reqwest::StatusCode::OK);
    let bytes = res.bytes().await.unwrap();

    let build = portal_protocol::build::Build::this();
    let package = t.store().submission(sub).await.unwrap().unwrap().package_sha256;
    // The database's record, written with the result ...
    let record = t.store().trial_provenance(sub).await.unwrap().remove(&trial.id).expect("a finished trial's provenance");
    let robot = t.store().robots().await.unwrap().into_iter().find(|r| Some(r.id) == trial.robot_id).unwrap();
    let software = portal_protocol::provenance::CellSoftware::Simulator {
        name: "portal-sim".into(),
        version: portal_sim::fingerprint::VERSION.into(),
        fingerprint: portal_sim::fingerprint::physics().into(),
    };
    assert_eq!(
        (&record.episode_id, record.robot_id, &record.robot, record.cell_class.as_str(), &record.software),
        (&episode, robot.id, &robot.name, "panda-sim", &software)
    );
    assert_eq!((&record.worker, &record.server, record.grid_version, record.seed), (&build, &build, 1, trial.seed));
    assert_eq!(record.policy, package);
    // ... is what the API says of the trial ...
    let res = t.api(&t.token_for(&researcher).await).get(t.url(&format!("/api/v1/submissions/{sub}"))).send().await.unwrap();
    let status: portal_protocol::api::SubmissionStatus = res.json().await.unwrap();
    let api = status.trials.into_iter().find(|tr| tr.id == trial.id).unwrap().provenance;
    assert_eq!(api.as_ref(), Some(&record), "the API's record");
    // ... and what the submission's page shows.
    let (code, page) = t.session_for(&researcher).await.get_text(&format!("/submissions/{sub}")).await;
    assert_eq!(code, reqwest::StatusCode::OK);
    let table = &page[page.find(r#"id="provenance""#).expect("the provenance table")..];
    for shown in
        [&record.robot, &format!("simulator portal-sim {}", portal_sim::fingerprint::VERSION), &record.worker.short(), &record.policy]
    {
        assert!(table.contains(shown.as_str()), "{shown} on the page");
    }
    assert!(table.contains(portal_sim::fingerprint::physics()), "the fingerprint on the page");
    // ... and what the recording says (the server's build excepted: the server is not the recorder).
    let expected = [
        ("cell_class", record.cell_class.clone()),
        ("simulator", "portal-sim".to_owned()),
        ("simulator_version", portal_sim::fingerprint::VERSION.to_owned()),
        ("physics_fingerprint", portal_sim::fingerprint::physics().to_owned()),
        ("worker_version", record.worker.version.clone()),
        ("worker_commit", record.worker.commit.clone()),
        ("grid_version", record.grid_version.to_string()),
        ("policy", record.policy.clone()),
        ("seed", record.seed.to_string()),
        ("trial_id", trial.id.to_string()),
        ("robot", record.robot.clone()),
    ];
    // The portal's own reader and the catalogue say the same ...
    let stored = t.store().episode(&episode).await.unwrap().unwrap();
    let ours: serde_json::Value = serde_json::from_str(&stored.metadata).unwrap();
    for (k, v) in &expected {
        assert_eq!(ours[*k].as_str(), Some(v.as_str()), "{k} in the catalogue: {ours}");
    }
    assert!(package.len() == 64 && portal_sim::fingerprint::physics().starts_with("sha256:"), "{package}");
    // ... as the Python MCAP reader does.
    let Some(python) = python_with("mcap", "PORTAL_TEST_PYARROW", "pip install mcap") else { return };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("trial.mcap");
    std::fs::write(&path, &bytes).unwrap();
    let out = std::process::Command::new(&python).arg("-c").arg(METADATA).arg(&path).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (k, v) in &expected {
        assert_eq!(theirs[*k].as_str(), Some(v.as_str()), "{k} as the mcap reader reads it: {theirs}");
    }

    // The wear the portal counted on ingest is what the recording shows ...
    let topic = portal_recording::Topic::JointStates.to_string();
    let out = std::process::Command::new(&python).arg("-c").arg(WEAR).arg(&path).arg(&topic).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let counted: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (counted["steps"].as_i64(), counted["motion_ms"].as_i64(), counted["gripper_cycles"].as_i64()),
        (Some(stored.steps), Some(stored.motion_ms), Some(stored.gripper_cycles)),
        "the mcap reader's count"
    );
    assert!(stored.motion_ms > 0, "the expert moved the arm");
    // ... and the robot's totals, on its page and in /metrics, include it.
    let wear = t.store().robot_wear(Some(robot.id)).await.unwrap().pop().unwrap();
    assert!(wear.trials >= 1 && wear.control_steps >= stored.steps && wear.motion_ms >= stored.motion_ms, "{wear:?}");
    let (code, page) = t.session_for(&admin).await.get_text(&format!("/admin/robots/{}", robot.id)).await;
    assert_eq!(code, reqwest::StatusCode::OK);
    let shown = &page[page.find(r#"id="robot-wear""#).expect("the wear list")..];
    assert!(shown.contains(&format!("<dd data-wear=\"0\">{}</dd>", wear.trials)), "{shown:.400}");
    assert!(shown.contains(&format!("<dd data-wear=\"2\">{}</dd>", wear.control_steps)), "{shown:.400}");
    let metrics = reqwest::get(t.url("/metrics")).await.unwrap().text().await.unwrap();
    let series = format!(r#"portal_robot_trials{{robot="{}",cell_class="panda-sim"}} "#, robot.name);
    let line = metrics.lines().find(|l| l.starts_with(&series)).unwrap_or_else(|| panic!("{series} in {metrics}"));
    assert!(line[series.len()..].parse::<i64>().unwrap() >= 1, "{line}");
    assert!(metrics.contains(&format!(r#"portal_robot_motion_seconds{{robot="{}",cell_class="panda-sim"}}"#, robot.name)));
    t.stop().await;
}

/// Runs every trial `cell` is leased until `n` are done, each with a reward by position.
/// Runs every trial the cell is offered until none comes for a while; how many.
async fn drain(cell: &mut crate::scheduling::FakeCell) -> usize {
    let mut n = 0;
    while let Some(leased) = cell.next_trial(Duration::from_secs(3)).await {
        cell.finish(&leased, 10.0 + (leased.conditions.seed % 7) as f32).await;
        n += 1;
    }
    n
}

async fn run_trials(cell: &mut crate::scheduling::FakeCell, n: usize) {
    for _ in 0..n {
        let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
        let reward = 10.0 + (leased.conditions.seed % 7) as f32;
        cell.finish(&leased, reward).await;
    }
}

async fn leaderboard(t: &TestServer, query: &str) -> portal_protocol::api::Leaderboard {
    let res = reqwest::get(t.url(&format!("/api/v1/leaderboard/scooping{query}"))).await.unwrap();
    assert_eq!(res.status(), reqwest::StatusCode::OK, "{query}");
    res.json().await.unwrap()
}

#[tokio::test]
async fn new_physics_starts_a_new_board_and_the_old_one_is_archived_unchanged() {
    use crate::scheduling::{FakeCell, quick, status, submit};
    use portal_protocol::provenance::CellSoftware;
    let t = TestServer::start_with(quick).await;
    let user = t.create_user("physics@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let physics = |c: char| format!("sha256:{}", c.to_string().repeat(64));
    let sim =
        |c: char| CellSoftware::Simulator { name: "fake-sim".into(), version: format!("0.{}", c as u8 - b'a'), fingerprint: physics(c) };
    let (_, a_token) = t.register_robot("cell-a", &["scooping"]).await;
    let (_, b_token) = t.register_robot("cell-b", &["scooping"]).await;

    // Two entries under physics A.
    let (first, second) = (submit(&t, &token, "first").await, submit(&t, &token, "second").await);
    let mut a = FakeCell::connect(&t.base, &a_token, "scooping").await;
    a.software = sim('a');
    run_trials(&mut a, 72).await;
    drop(a);
    let deadline = Instant::now() + Duration::from_secs(10);
    let before = loop {
        let board = leaderboard(&t, "").await;
        if board.rows.len() == 2 {
            break board;
        }
        assert!(Instant::now() < deadline, "both entries on the board: {board:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let shown = before.physics.clone().expect("a simulated board names its physics");
    assert_eq!((shown.fingerprint, shown.simulator.as_deref(), shown.current), (Some(physics('a')), Some("fake-sim 0.0"), true));
    assert_eq!(t.store().submission(first).await.unwrap().unwrap().physics, Some(physics('a')));

    // A cell with other physics records its first result: the board is now B's and empty.
    let third = submit(&t, &token, "third").await;
    let mut b = FakeCell::connect(&t.base, &b_token, "scooping").await;
    b.software = sim('b');
    run_trials(&mut b, 1).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    let empty = loop {
        let board = leaderboard(&t, "").await;
        if board.physics.as_ref().and_then(|p| p.fingerprint.clone()) == Some(physics('b')) {
            break board;
        }
        assert!(Instant::now() < deadline, "the board follows the newest result's physics: {board:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert!(empty.rows.is_empty(), "a new physics starts an empty board: {:?}", empty.rows);
    let listed: Vec<(Option<String>, i64, bool)> =
        empty.physics_boards.iter().map(|p| (p.fingerprint.clone(), p.entries, p.current)).collect();
    assert_eq!(listed, [(Some(physics('b')), 0, true), (Some(physics('a')), 2, false)]);
    // The archived board is what it was, at its own link.
    let archived_url = empty.physics_boards[1].leaderboard_url.clone();
    assert_eq!(archived_url, format!("/api/v1/leaderboard/scooping?physics={}", physics('a')));
    let archived: portal_protocol::api::Leaderboard = reqwest::get(t.url(&archived_url)).await.unwrap().json().await.unwrap();
    assert_eq!(archived.rows, before.rows, "archived unchanged");
    assert!(!archived.physics.unwrap().current);
    let page = reqwest::get(t.url(&format!("/leaderboard/scooping?physics={}", physics('a')))).await.unwrap().text().await.unwrap();
    assert!(page.contains("Archived board.") && page.contains("fake-sim 0.0"), "the page says so");
    let page = reqwest::get(t.url("/leaderboard/scooping")).await.unwrap().text().await.unwrap();
    assert!(page.contains(&format!("Simulator: fake-sim 0.1 · physics {}", physics('b'))), "the live page names its simulator");
    assert_eq!(reqwest::get(t.url("/api/v1/leaderboard/scooping?physics=sha256:nope")).await.unwrap().status(), 404);

    // The third finishes under B: alone on B's board; A's unchanged; the two are not compared.
    run_trials(&mut b, 35).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    while status(&t, &token, third).await.state != "finished" {
        assert!(Instant::now() < deadline, "the third entry finishes");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Boards are re-checked at most once a second.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let after = leaderboard(&t, "").await;
        if !after.rows.is_empty() {
            assert_eq!(after.rows.iter().map(|r| r.submission_id).collect::<Vec<_>>(), [third]);
            break;
        }
        assert!(Instant::now() < deadline, "the third entry on B's board");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(t.store().submission(third).await.unwrap().unwrap().physics, Some(physics('b')));
    let archived: portal_protocol::api::Leaderboard = reqwest::get(t.url(&archived_url)).await.unwrap().json().await.unwrap();
    assert_eq!(archived.rows, before.rows, "still unchanged");
    let res = reqwest::get(t.url(&format!("/api/v1/compare?a={first}&b={third}"))).await.unwrap();
    let (code, kind, message) = json_error(res).await;
    assert_eq!(
        (code, kind.as_str()),
        (reqwest::StatusCode::UNPROCESSABLE_ENTITY, "not_comparable"),
        "entries of two physics are not compared"
    );
    assert!(message.contains(&format!("under physics {}", physics('a'))), "{message}");
    let res = reqwest::get(t.url(&format!("/api/v1/compare?a={first}&b={second}"))).await.unwrap();
    assert_eq!(res.status(), reqwest::StatusCode::OK, "entries of one physics are");

    // An admin re-evaluates an archived entry: a new entry of its owner, on B's board; the
    // original stays on A's, unchanged.
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let admin_token = t.token_for(&admin).await;
    let reevaluate = |id: i64, token: String| {
        let t = &t;
        async move { t.api(&token).post(t.url(&format!("/api/v1/submissions/{id}/reevaluate"))).send().await.unwrap() }
    };
    let (_, page) = t.session_for(&admin).await.get_text(&format!("/submissions/{first}")).await;
    assert!(page.contains("id=\"reevaluate-form\""), "an archived entry offers re-evaluation to admins");
    let (_, page) = t.session_for(&admin).await.get_text(&format!("/submissions/{third}")).await;
    assert!(!page.contains("id=\"reevaluate-form\""), "an entry of the current physics does not");
    assert_eq!(reevaluate(first, token.clone()).await.status(), reqwest::StatusCode::FORBIDDEN, "admins only");
    assert_eq!(reevaluate(third, admin_token.clone()).await.status(), reqwest::StatusCode::CONFLICT, "on the live board already");
    let res = reevaluate(first, admin_token.clone()).await;
    assert_eq!(res.status(), reqwest::StatusCode::CREATED);
    let copy = res.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id;
    assert_eq!(reevaluate(first, admin_token.clone()).await.status(), reqwest::StatusCode::CONFLICT, "once");
    let copied = t.store().submission(copy).await.unwrap().unwrap();
    assert_eq!((copied.user_id, copied.name.as_str(), copied.reevaluation_of), (user.id, "first", Some(first)), "the owner's entry");
    run_trials(&mut b, 36).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let rows: Vec<i64> = leaderboard(&t, "").await.rows.iter().map(|r| r.submission_id).collect();
        if rows.len() == 2 {
            assert_eq!(rows.iter().copied().collect::<std::collections::BTreeSet<_>>(), [third, copy].into());
            break;
        }
        assert!(Instant::now() < deadline, "the re-evaluation on B's board: {rows:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let archived: portal_protocol::api::Leaderboard = reqwest::get(t.url(&archived_url)).await.unwrap().json().await.unwrap();
    assert_eq!(archived.rows, before.rows, "the archived board keeps the original");
    let s = status(&t, &token, first).await;
    assert_eq!(s.reevaluated_as, Some(copy));
    assert_eq!(status(&t, &token, copy).await.reevaluation_of, Some(first));
    t.stop().await;
}

#[tokio::test]
async fn a_server_with_new_physics_re_evaluates_its_boards_baselines_once() {
    use crate::scheduling::{FakeCell, quick};
    use portal_protocol::provenance::CellSoftware;
    let t = TestServer::start_with(quick).await;
    let (store, signals) = (t.store(), portal::signals::Signals::default());
    let sim = portal_protocol::CellClass::sim_default();
    let ensure = || portal::evaluation::baselines::ensure_on(store, &signals, portal_protocol::Task::Scooping, &sim);
    assert_eq!(ensure().await.unwrap(), 3, "the expert, zero and random baselines");
    let (_, token) = t.register_robot("old-physics", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &token, "scooping").await;
    cell.software =
        CellSoftware::Simulator { name: "portal-sim".into(), version: "0.0.9".into(), fingerprint: format!("sha256:{}", "0".repeat(64)) };
    assert_eq!(drain(&mut cell).await, 108);
    let deadline = Instant::now() + Duration::from_secs(10);
    while store.baselines("scooping", &sim).await.unwrap().iter().any(|b| b.state != portal_protocol::SubmissionState::Finished) {
        assert!(Instant::now() < deadline, "the baselines finish: {:?}", store.baselines("scooping", &sim).await.unwrap());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // This server's simulator has other physics: each baseline is re-evaluated, once.
    assert_eq!(ensure().await.unwrap(), 3);
    assert_eq!(ensure().await.unwrap(), 0, "once, even before the copies finish");
    let baselines = store.baselines("scooping", &sim).await.unwrap();
    let copies: Vec<_> = baselines.iter().filter(|b| b.reevaluation_of.is_some()).collect();
    assert_eq!(copies.len(), 3);
    for c in &copies {
        let original = baselines.iter().find(|b| Some(b.id) == c.reevaluation_of).unwrap();
        assert_eq!((&c.baseline, c.visibility), (&original.baseline, original.visibility));
    }
    // Run under this server's physics, they are current: nothing more to re-evaluate.
    cell.software = CellSoftware::Simulator {
        name: "portal-sim".into(),
        version: portal_sim::fingerprint::VERSION.into(),
        fingerprint: portal_sim::fingerprint::physics().into(),
    };
    assert_eq!(drain(&mut cell).await, 108);
    let deadline = Instant::now() + Duration::from_secs(10);
    while store.baselines("scooping", &sim).await.unwrap().iter().any(|b| b.state != portal_protocol::SubmissionState::Finished) {
        assert!(Instant::now() < deadline, "the copies finish");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(ensure().await.unwrap(), 0);
    let board = leaderboard(&t, "").await;
    assert_eq!(board.rows.len(), 3, "the new physics board has its baselines");
    assert!(board.rows.iter().all(|r| copies.iter().any(|c| c.id == r.submission_id)));
    t.stop().await;
}

#[tokio::test]
async fn an_exact_rerun_reproduces_or_names_the_trials_cells_and_provenance_that_differ() {
    use crate::scheduling::{FakeCell, quick, status, submit};
    // The lab's webhook, and a second server on the same database: both compare re-runs.
    let (hook_url, mut alerts) = webhook().await;
    let with_hook = |c: &mut portal::Config| {
        quick(c);
        c.alert_webhook_url = Some(hook_url.clone());
    };
    let t = TestServer::start_with(with_hook).await;
    let db = t.config.storage.database.clone();
    let other = TestServer::start_with(|c| {
        with_hook(c);
        c.storage.database = db;
    })
    .await;
    let user = t.create_user("rerun@example.org", Role::Researcher).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let (token, admin_token) = (t.token_for(&user).await, t.token_for(&admin).await);
    let (a_id, a_token) = t.register_robot("cell-a", &["scooping"]).await;
    let (b_id, b_token) = t.register_robot("cell-b", &["scooping"]).await;
    let reward = |seed: u64| 10.0 + (seed % 7) as f32 + 0.123;
    let original = submit(&t, &token, "original").await;
    let rerun = |id: i64| {
        let (t, admin_token) = (&t, admin_token.clone());
        async move { t.api(&admin_token).post(t.url(&format!("/api/v1/submissions/{id}/rerun"))).send().await.unwrap() }
    };
    assert_eq!(rerun(original).await.status(), reqwest::StatusCode::CONFLICT, "an unfinished submission is not re-run");
    let mut a = FakeCell::connect(&t.base, &a_token, "scooping").await;
    for _ in 0..36 {
        let leased = a.next_trial(Duration::from_secs(10)).await.expect("a trial");
        a.finish(&leased, reward(leased.conditions.seed)).await;
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    while status(&t, &token, original).await.state != "finished" {
        assert!(Instant::now() < deadline, "the original finishes");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Only admins re-run.
    let res = t.api(&token).post(t.url(&format!("/api/v1/submissions/{original}/rerun"))).send().await.unwrap();
    assert_eq!(res.status(), reqwest::StatusCode::FORBIDDEN);

    let verdict = |id: i64| {
        let (t, admin_token) = (&t, admin_token.clone());
        async move {
            let deadline = Instant::now() + Duration::from_secs(20);
            loop {
                let s = status(t, &admin_token, id).await;
                if let Some(v) = s.rerun_verdict {
                    return (v, s.rerun_detail.unwrap_or_default());
                }
                assert!(Instant::now() < deadline, "re-run {id} was never compared ({})", s.state);
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        }
    };
    // The same cell gives the same results: reproduced.
    let res = rerun(original).await;
    assert_eq!(res.status(), reqwest::StatusCode::CREATED);
    let same = res.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id;
    let audited = t.store().audit_log(20).await.unwrap().into_iter().filter(|e| e.action == "submission.rerun").collect::<Vec<_>>();
    assert!(audited.len() == 1 && audited[0].detail == format!("as #{same}"), "only the accepted re-run is audited: {audited:?}");
    for _ in 0..36 {
        let leased = a.next_trial(Duration::from_secs(10)).await.expect("a re-run trial");
        assert_eq!(leased.submission_id, same);
        a.finish(&leased, reward(leased.conditions.seed)).await;
    }
    let (v, detail) = verdict(same).await;
    assert_eq!((v, detail.as_str()), (portal_protocol::api::RerunVerdict::Reproduced, "all 36 trials compared reproduced bit for bit"));
    assert_eq!(rerun(same).await.status(), reqwest::StatusCode::CONFLICT, "a re-run is not re-run");

    // Another cell declaring the same physics that measures one trial differently: caught.
    drop(a);
    let res = rerun(original).await;
    let drifted = res.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id;
    let mut b = FakeCell::connect(&t.base, &b_token, "scooping").await;
    let mut odd = None;
    for i in 0..36 {
        let leased = b.next_trial(Duration::from_secs(10)).await.expect("a re-run trial");
        let mut r = reward(leased.conditions.seed);
        if i == 7 {
            r += 0.5;
            odd = Some(t.store().trial(leased.trial_id).await.unwrap().unwrap().position);
        }
        b.finish(&leased, r).await;
    }
    let (v, detail) = verdict(drifted).await;
    assert_eq!(v, portal_protocol::api::RerunVerdict::Mismatch, "{detail}");
    let odd = odd.unwrap();
    assert!(detail.starts_with(&format!("1 of 36 trials compared differ: trial {} (seed ", odd + 1)), "{detail}");
    assert!(detail.contains("robot cell-a (fake-sim 0.0.1, physics sha256:ffff") && detail.contains("robot cell-b (fake-sim"), "{detail}");
    // Both servers compare re-runs; one of them judged it, once: one alert, one entry per cell.
    let alert = tokio::time::timeout(Duration::from_secs(10), alerts.recv()).await.expect("a webhook alert").unwrap();
    let alert: serde_json::Value = serde_json::from_str(&alert).unwrap();
    assert_eq!(
        (alert["event"].as_str(), alert["rerun"]["id"].as_i64(), alert["original"]["id"].as_i64()),
        (Some("rerun.mismatch"), Some(drifted), Some(original))
    );
    assert!(alert["reason"].as_str().unwrap().contains("robot cell-b"), "{alert}");
    tokio::time::sleep(Duration::from_secs(5)).await;
    assert!(alerts.try_recv().is_err(), "alerted once, not once per server");
    for robot in [a_id, b_id] {
        let events = t.store().robot_events(robot, 50).await.unwrap();
        let entries = events.iter().filter(|e| e.kind == "rerun_mismatch" && e.detail.contains(&format!("Re-run #{drifted}"))).count();
        assert_eq!(entries, 1, "{events:?}");
    }
    assert!(t.store().unjudged_reruns(10).await.unwrap().is_empty());
    other.stop().await;
    // Re-runs are on no board, and the page says what it is.
    let board = leaderboard(&t, "").await;
    assert_eq!(board.rows.iter().map(|r| r.submission_id).collect::<Vec<_>>(), [original]);
    let (_, page) = t.session_for(&admin).await.get_text(&format!("/submissions/{drifted}")).await;
    assert!(page.contains(&format!("submission #{original}")) && page.contains("rerun-mismatch"), "the re-run's page");
    let (_, page) = t.session_for(&admin).await.get_text(&format!("/submissions/{original}")).await;
    assert!(page.contains("id=\"rerun-form\""), "admins may re-run a finished simulated entry from its page");
    assert!(
        page.contains(&format!("<a href=\"/submissions/{drifted}\">#{drifted}</a> <span class=\"status rerun-mismatch\">")),
        "and see its re-runs"
    );
    let listed: Vec<(i64, Option<portal_protocol::api::RerunVerdict>)> =
        status(&t, &admin_token, original).await.reruns.into_iter().map(|r| (r.id, r.verdict)).collect();
    use portal_protocol::api::RerunVerdict::{Mismatch, Reproduced};
    assert_eq!(listed, [(drifted, Some(Mismatch)), (same, Some(Reproduced))]);
    assert!(status(&t, &token, original).await.reruns.is_empty(), "the owner does not see the admins' re-runs");
    t.stop().await;
}
