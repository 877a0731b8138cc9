//! Canary runs: a simulated cell that drifts (its friction scaled, with the same declared
//! physics) fails its next canary block, is quarantined with one alert, and exactly the trials
//! it ran since its last good block are marked for re-verification; clearing and re-queueing
//! them works, and the cell back in service passes again. Two servers share the database:
//! blocks are scheduled and judged once.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use portal_protocol::Role;
use portal_protocol::api::{CanaryInfo, CanaryMethod, CanaryReason, CanaryState, Reverify, ReverifyReport};
use portal_protocol::state::TrialState;
use portal_store::{AuditActor, Canary, NewSubmission};
use reqwest::StatusCode;

use crate::harness::*;

/// Runs a simulated pouring cell in this process over the real worker protocol; sending
/// `true` stops it.
fn cell(t: &TestServer, token: &str, spool: &str, fault: Option<portal_worker::SimFault>) -> tokio::sync::watch::Sender<bool> {
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let config = portal_worker::WorkerConfig {
        servers: vec![t.base.clone()],
        token: token.to_owned(),
        max_backoff: Duration::from_millis(500),
        spool_dir: t.config.storage.data_dir.join(spool),
        policies: t.policy_runner(),
    };
    let robot = match fault {
        Some(f) => portal_worker::SimRobot::with_fault(portal_protocol::Task::Pouring, f),
        None => portal_worker::SimRobot::new(portal_protocol::Task::Pouring),
    };
    tokio::spawn(portal_worker::run(config, robot, stopped));
    stop
}

/// Waits until the robot has `n` canary blocks and the `n`th (oldest first) is judged.
async fn judged(t: &TestServer, robot: i64, n: usize) -> Canary {
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let mut blocks = t.store().canaries(robot, 50).await.unwrap();
        blocks.reverse();
        if let Some(c) = blocks.get(n - 1).filter(|c| c.state != CanaryState::Running) {
            return c.clone();
        }
        assert!(Instant::now() < deadline, "canary block {n} was never judged: {blocks:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Submission `sub`'s trials once none of them runs on `robot` (a quarantined cell finishes
/// the trial it holds, and leases no other).
async fn idle(t: &TestServer, sub: i64, robot: i64) -> Vec<portal_store::Trial> {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let trials = t.store().trials(sub).await.unwrap();
        if !trials.iter().any(|tr| tr.robot_id == Some(robot) && tr.state == TrialState::Running) {
            return trials;
        }
        assert!(Instant::now() < deadline, "the quarantined cell never finished its trial");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The last trial of a block to finish.
async fn ended_at(t: &TestServer, block: &Canary) -> i64 {
    t.store().trials(block.submission_id).await.unwrap().iter().filter_map(|tr| tr.finished_at).max().expect("a judged block ran")
}

#[tokio::test]
async fn a_drifted_cell_fails_its_canary_is_quarantined_and_exactly_its_trials_since_the_last_good_block_are_marked() {
    let (hook_url, mut alerts) = webhook().await;
    let canaries = |c: &mut portal::Config| {
        crate::scheduling::quick(c);
        (c.canary_trials, c.canary_every_trials, c.canary_every_hours) = (1, 3, 0);
        c.alert_webhook_url = Some(hook_url.clone());
    };
    let t = TestServer::start_with(canaries).await;
    let db = t.config.storage.database.clone();
    let other = TestServer::start_with(|c| {
        canaries(c);
        c.storage.database = db;
    })
    .await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let admin_token = t.token_for(&admin).await;
    let researcher = t.create_user("r@example.org", Role::Researcher).await;
    let (robot, token) = t.register_robot("drifty", &["pouring"]).await;

    // A new cell runs a first block before anything else: the scripted expert, judged against
    // this server's own simulator.
    let healthy = cell(&t, &token, "healthy-1", None);
    let first = judged(&t, robot, 1).await;
    assert_eq!(
        (first.reason, first.state, first.method()),
        (CanaryReason::First, CanaryState::Passed, Some(CanaryMethod::Exact)),
        "{first:?}"
    );
    assert_eq!((first.trials, first.successes.is_some()), (Some(1), true));
    assert_eq!(first.detail, "its one trial gave this server's simulator's rewards bit for bit");
    assert_eq!(first.policy, "builtin:expert");

    // A researcher's entry runs; after 3 of its trials the next block is due, and passes.
    let new = NewSubmission { name: "held pose".into(), method: "zero".into(), ..baseline_submission(researcher.id, "zero") };
    let sub = t.store().create_submission(new, None, portal_store::now_millis()).await.unwrap().id;
    let second = judged(&t, robot, 2).await;
    assert_eq!((second.reason, second.state), (CanaryReason::Trials, CanaryState::Passed), "{second:?}");
    let good_until = ended_at(&t, &second).await;

    // The cell drifts: the same software, the same declared physics, less friction.
    let _ = healthy.send(true);
    let drifted = cell(&t, &token, "drifted", Some(portal_worker::SimFault::Friction(0.5)));
    let third = judged(&t, robot, 3).await;
    assert_eq!(
        (third.reason, third.state, third.method()),
        (CanaryReason::Trials, CanaryState::Failed, Some(CanaryMethod::Exact)),
        "{third:?}"
    );
    assert!(third.detail.contains("differ from this server's simulator: trial "), "{}", third.detail);
    let r = t.store().robot(robot).await.unwrap().unwrap();
    assert_eq!(r.hold(), Some(portal_store::Hold::Quarantined));

    // Exactly the trials it finished since its last good block ended are marked; none before.
    // A trial it leased before the verdict and finishes after it is marked when it finishes.
    let trials = idle(&t, sub, robot).await;
    let ran_here = |tr: &&portal_store::Trial| tr.robot_id == Some(robot) && tr.state.counts();
    let expected: BTreeSet<i64> = trials.iter().filter(ran_here).filter(|tr| tr.finished_at > Some(good_until)).map(|tr| tr.id).collect();
    let before: Vec<&portal_store::Trial> = trials.iter().filter(ran_here).filter(|tr| tr.finished_at <= Some(good_until)).collect();
    assert!(!expected.is_empty() && before.len() >= 3, "{} marked, {} before", expected.len(), before.len());
    let marked: BTreeSet<i64> = trials.iter().filter(|tr| tr.reverify() == Some(Reverify::Needed)).map(|tr| tr.id).collect();
    assert_eq!(marked, expected);
    let late = trials.iter().filter(|tr| expected.contains(&tr.id) && tr.finished_at >= third.judged_at).count();
    let third = t.store().canaries(robot, 50).await.unwrap().into_iter().find(|c| c.id == third.id).unwrap();
    assert_eq!(third.marked as usize, expected.len());

    // One alert, though both servers judge blocks; the robot's history says what happened.
    let alert = tokio::time::timeout(Duration::from_secs(10), alerts.recv()).await.expect("a webhook alert").unwrap();
    let alert: serde_json::Value = serde_json::from_str(&alert).unwrap();
    assert_eq!((alert["event"].as_str(), alert["robot"]["id"].as_i64()), (Some("canary.failed"), Some(robot)));
    // The alert counts what the verdict marked, before any trial that was still running ended.
    let text = alert["text"].as_str().unwrap();
    let said: usize = text
        .split(" trials it ran since its last good block")
        .next()
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .expect(text);
    assert!(
        said <= expected.len() && said + late >= expected.len(),
        "{said} of {} ({late} finished after the verdict): {alert}",
        expected.len()
    );
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert!(alerts.try_recv().is_err(), "alerted once, not once per server");
    let events = t.store().robot_events(robot, 200).await.unwrap();
    assert_eq!(events.iter().filter(|e| e.kind == "canary_failed").count(), 1, "{events:?}");
    assert_eq!(events.iter().filter(|e| e.kind == "canary_passed").count(), 2);

    // The API, the submission page, the robot's page and the dashboard show it.
    let api = t.api(&admin_token);
    let listed: Vec<CanaryInfo> =
        api.get(t.url(&format!("/api/v1/admin/robots/{robot}/canaries"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(listed.iter().map(|c| c.state).collect::<Vec<_>>(), [CanaryState::Failed, CanaryState::Passed, CanaryState::Passed]);
    let status = crate::scheduling::status(&t, &t.token_for(&researcher).await, sub).await;
    let flagged: BTreeSet<i64> = status.trials.iter().filter(|tr| tr.reverify == Some(Reverify::Needed)).map(|tr| tr.id).collect();
    assert_eq!(flagged, expected, "the owner sees which of their results are in doubt");
    let browser = t.session_for(&researcher).await;
    let (_, page) = browser.get_text(&format!("/submissions/{sub}")).await;
    assert!(page.contains(&format!("{} of these trials need re-verification", expected.len())), "the submission page says so");
    assert_eq!(page.matches("status reverify-needed").count(), expected.len());
    let session = t.session_for(&admin).await;
    let (_, page) = session.get_text(&format!("/admin/robots/{robot}")).await;
    assert!(page.contains("id=\"canary-chart\"") && page.matches("class=\"canary-failed\"").count() == 1, "the robot's chart");
    assert!(page.contains(&format!("data-canary-id=\"{}\" data-state=\"failed\"", third.id)), "its history");
    assert_eq!(page.matches("<tr data-trial-id=").count(), expected.len(), "its marked trials");
    let (_, dashboard) = session.get_text("/admin").await;
    assert!(dashboard.contains(&format!("data-robot-id=\"{robot}\" data-standing=\"failing\"")), "the dashboard lists the failing cell");
    // Canary blocks are on no board and in nobody's list but the admins'.
    let (_, board) = browser.get_text("/leaderboard/pouring").await;
    assert!(!board.contains("canary:"), "no canary block on the board");
    let (status_code, _) = browser.get_text(&format!("/submissions/{}", third.submission_id)).await;
    assert_eq!(status_code, StatusCode::NOT_FOUND, "a block is private");

    // An admin keeps one result and re-queues the rest; both are audited.
    let keep = *expected.iter().next().unwrap();
    let reverify = |body: serde_json::Value| {
        let api = api.clone();
        let url = t.url(&format!("/api/v1/admin/robots/{robot}/reverify"));
        async move { api.post(url).json(&body).send().await.unwrap() }
    };
    let res = reverify(serde_json::json!({"action": "clear", "trials": [keep]})).await;
    let done: ReverifyReport = res.json().await.unwrap();
    assert_eq!((done.trials, done.still_marked), (1, expected.len() as i64 - 1));
    assert_eq!(reverify(serde_json::json!({"action": "sideways"})).await.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(reverify(serde_json::json!({"action": "clear", "extra": 1})).await.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let researcher_api = t.api(&t.token_for(&researcher).await);
    let res = researcher_api
        .post(t.url(&format!("/api/v1/admin/robots/{robot}/reverify")))
        .json(&serde_json::json!({"action": "clear"}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::FORBIDDEN);
    let done: ReverifyReport = reverify(serde_json::json!({"action": "requeue"})).await.json().await.unwrap();
    assert_eq!((done.trials, done.still_marked), (expected.len() as i64 - 1, 0));
    for tr in t.store().trials(sub).await.unwrap() {
        if tr.id == keep {
            assert_eq!((tr.state, tr.reverify()), (TrialState::Finished, Some(Reverify::Cleared)));
        } else if expected.contains(&tr.id) {
            assert_eq!((tr.state, tr.reverify()), (TrialState::Queued, None), "trial {}", tr.id);
        }
    }

    // Fixed, and back in service: the next block is due at once and passes; while it runs,
    // neither server starts another.
    let _ = drifted.send(true);
    let _healthy = cell(&t, &token, "healthy-2", None);
    t.store().set_robot_hold(Some(AuditActor::user(admin.id)), robot, None, "camera and gripper serviced").await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while t.store().canaries(robot, 1).await.unwrap().first().map(|c| c.id) == Some(third.id) {
        assert!(Instant::now() < deadline, "no block after the cell came back");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let res = other.api(&admin_token).post(other.url(&format!("/api/v1/admin/robots/{robot}/canaries"))).send().await.unwrap();
    // The block's one expert trial takes seconds and verdicts come every 2 s: it is running.
    assert_eq!(res.status(), StatusCode::CONFLICT, "one block at a time, whichever server asks");
    let fourth = judged(&t, robot, 4).await;
    assert_eq!((fourth.reason, fourth.state), (CanaryReason::Returned, CanaryState::Passed), "{fourth:?}");
    let mut reasons: Vec<CanaryReason> = t.store().canaries(robot, 50).await.unwrap().iter().map(|c| c.reason).collect();
    reasons.reverse();
    use CanaryReason::{First, Returned, Trials};
    assert_eq!(reasons[..4], [First, Trials, Trials, Returned], "each scheduled once, not once per server");
    other.stop().await;
    t.stop().await;
}

/// Waits until the robot's newest block is `id` and judged.
async fn verdict_of(t: &TestServer, robot: i64, id: i64) -> Canary {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let c = t.store().canaries(robot, 1).await.unwrap().remove(0);
        if c.id == id && c.state != CanaryState::Running {
            return c;
        }
        assert!(Instant::now() < deadline, "block {id} was never judged: {c:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn a_real_cell_runs_the_onnx_reference_and_is_judged_against_its_own_history() {
    // Default heartbeats: the fake cell is silent while the test waits for verdicts.
    let t = TestServer::start_with(|c| (c.canary_trials, c.canary_every_trials, c.canary_every_hours) = (2, 0, 0)).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let researcher = t.create_user("r@example.org", Role::Researcher).await;
    let api = t.api(&t.token_for(&admin).await);
    let (robot, token) = t.register_robot_as("real-1", &["pouring"], "panda", false).await;
    let mut cell = crate::scheduling::FakeCell::connect_as(&t.base, &token, "pouring", "panda", false).await;
    let reference = portal::evaluation::canaries::Reference::Onnx.label(portal_protocol::Task::Pouring);
    // Runs the robot's next block, each trial with `reward`; the block.
    async fn run(t: &TestServer, cell: &mut crate::scheduling::FakeCell, token: &str, reference: &str, reward: f32) -> i64 {
        let mut block = None;
        for _ in 0..2 {
            let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a canary trial");
            assert_eq!(leased.policy, reference, "the pinned ONNX reference policy");
            // The cell downloads it as any package, and gets the pinned bytes.
            let res = t.api(token).get(t.url(&format!("/api/v1/worker/trials/{}/package", leased.trial_id))).send().await.unwrap();
            assert_eq!(res.status(), StatusCode::OK);
            assert_eq!(portal::evaluation::reference::sha256_hex(&res.bytes().await.unwrap()), reference);
            block = Some(leased.submission_id);
            cell.finish(&leased, reward).await;
        }
        block.unwrap()
    }
    let request = |api: reqwest::Client| {
        let url = t.url(&format!("/api/v1/admin/robots/{robot}/canaries"));
        async move { api.post(url).send().await.unwrap() }
    };
    // Its first block starts its history; the next two add to it; then each is tested.
    for (n, reward) in [30.0, 31.0, 29.0, 30.5].into_iter().enumerate() {
        if n > 0 {
            let res = request(api.clone()).await;
            assert_eq!(res.status(), StatusCode::CREATED);
        }
        let sub = run(&t, &mut cell, &token, &reference, reward).await;
        let id = t.store().canaries(robot, 1).await.unwrap()[0].id;
        let c = verdict_of(&t, robot, id).await;
        assert_eq!((c.submission_id, c.state, c.method()), (sub, CanaryState::Passed, Some(CanaryMethod::History)), "{c:?}");
        if n < 3 {
            assert!(c.detail.starts_with(&format!("building the cell's history: {n} of 3")), "{}", c.detail);
        } else {
            assert!(c.detail.contains("within the cell's history of 3 blocks"), "{}", c.detail);
        }
    }
    // The cell's scale reads low: a fifth block fails on reward and success alike.
    assert_eq!(request(api.clone()).await.status(), StatusCode::CREATED);
    run(&t, &mut cell, &token, &reference, 5.0).await;
    let id = t.store().canaries(robot, 1).await.unwrap()[0].id;
    let c = verdict_of(&t, robot, id).await;
    assert_eq!((c.reason, c.state), (CanaryReason::Admin, CanaryState::Failed), "{c:?}");
    assert!(c.detail.contains("0 of 2 succeeded") && c.detail.contains("mean reward 5.00 g"), "{}", c.detail);
    assert_eq!(t.store().robot(robot).await.unwrap().unwrap().hold(), Some(portal_store::Hold::Quarantined));

    // Only admins start blocks; an unknown robot is not found.
    let res = t.api(&t.token_for(&researcher).await).post(t.url(&format!("/api/v1/admin/robots/{robot}/canaries"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::FORBIDDEN);
    assert_eq!(api.post(t.url("/api/v1/admin/robots/999999/canaries")).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    t.stop().await;
}

#[tokio::test]
async fn a_block_is_leased_to_its_robot_only_and_one_runs_at_a_time() {
    let t = TestServer::start_with(|c| c.canary_trials = 2).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let (sim, _) = t.register_robot("sim-1", &["pouring"]).await;
    let api = t.api(&t.token_for(&admin).await);
    // A block on demand, for a cell that is not even connected; a second one waits.
    let res = api.post(t.url(&format!("/api/v1/admin/robots/{sim}/canaries"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::CREATED);
    let block: CanaryInfo = res.json().await.unwrap();
    assert_eq!((block.reason, block.state, block.policy.as_str()), (CanaryReason::Admin, CanaryState::Running, "builtin:expert"));
    let trials = t.store().trials(block.submission_id).await.unwrap();
    assert_eq!(trials.len(), 2);
    assert!(trials.iter().all(|tr| tr.split == "train"), "canaries run at training conditions only");
    let res = api.post(t.url(&format!("/api/v1/admin/robots/{sim}/canaries"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::CONFLICT);
    let audited: Vec<_> = t.store().audit_log(20).await.unwrap().into_iter().filter(|e| e.action == "robot.canary").collect();
    assert!(
        audited.len() == 1 && audited[0].detail == format!("block #{}", block.id),
        "the block is audited, the refusal not: {audited:?}"
    );
    // Its trials are leased to its robot only: another cell of the class gets its own first
    // block, never this one's.
    let (other_id, other_token) = t.register_robot("sim-2", &["pouring"]).await;
    let mut other = crate::scheduling::FakeCell::connect(&t.base, &other_token, "pouring").await;
    let mut offered = BTreeSet::new();
    while let Some(leased) = other.next_trial(Duration::from_secs(4)).await {
        offered.insert(leased.submission_id);
        other.finish(&leased, 1.0).await;
    }
    let own: Vec<Canary> = t.store().canaries(other_id, 10).await.unwrap();
    assert_eq!(own.iter().map(|c| c.reason).collect::<Vec<_>>(), [CanaryReason::First]);
    assert_eq!(offered, BTreeSet::from([own[0].submission_id]), "only its own block");
    // A fake cell's simulator is not this server's: it is judged against its own history.
    let deadline = Instant::now() + Duration::from_secs(20);
    let judged = loop {
        let c = t.store().canaries(other_id, 1).await.unwrap().remove(0);
        if c.state != CanaryState::Running {
            break c;
        }
        assert!(Instant::now() < deadline, "the fake cell's block was never judged");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!((judged.state, judged.method()), (CanaryState::Passed, Some(CanaryMethod::History)), "{judged:?}");
    assert!(judged.detail.starts_with("building the cell's history: 0 of 3"), "{}", judged.detail);
    assert_eq!(t.store().trials(block.submission_id).await.unwrap().iter().filter(|tr| tr.state == TrialState::Queued).count(), 2);
    t.stop().await;
}
