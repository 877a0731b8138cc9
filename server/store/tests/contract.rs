//! The Store contract: every domain's rules, run against SQLite and, when
//! `PORTAL_TEST_DATABASE_URL` is set, against a fresh PostgreSQL database that is dropped
//! afterwards (also when the test fails).

use std::sync::Arc;

use portal_protocol::worker::TrialCause;
use portal_protocol::{CellClass, EntryVisibility, Role, Task, TrialState};
use portal_store::*;

/// A store on a database of its own (dropped with it).
struct TestDb {
    store: Arc<dyn Store>,
    db: portal_store::testing::TestDatabase,
    _dir: tempfile::TempDir,
}

impl TestDb {
    async fn open() -> TestDb {
        let dir = tempfile::tempdir().unwrap();
        let db = portal_store::testing::TestDatabase::new(dir.path()).await;
        let store = open(&db.config).await.unwrap();
        TestDb { store, db, _dir: dir }
    }
}

impl std::ops::Deref for TestDb {
    type Target = dyn Store;
    fn deref(&self) -> &dyn Store {
        self.store.as_ref()
    }
}

fn new_user(email: &str, role: Role) -> NewUser {
    NewUser { email: email.into(), display_name: email.into(), password_hash: "$argon2id$x".into(), role }
}

async fn user(s: &TestDb, email: &str, role: Role) -> User {
    s.create_user(new_user(email, role), None).await.unwrap()
}

fn new_robot(name: &str, token_hash: &str) -> NewRobot {
    NewRobot {
        name: name.into(),
        robot_type: "panda-sim".into(),
        sim: true,
        cell_class: CellClass::sim_default(),
        tasks: vec![Task::Scooping],
        token_hash: token_hash.into(),
        token_prefix: "rbt_x".into(),
    }
}

fn new_episode(id: &str, robot_id: i64, sha256: &str) -> NewEpisode {
    NewEpisode {
        id: id.into(),
        robot_id,
        task: "scooping".into(),
        source: portal_protocol::EpisodeSource::Expert,
        actor: "scripted-expert".into(),
        target: "white-square-bowl".into(),
        material: "beans".into(),
        location: "front-left".into(),
        seed: Some(1),
        reward_g: Some(30.0),
        success: Some(true),
        duration_ms: 11_000,
        steps: 330,
        frames: 110,
        bytes: 1000,
        sha256: sha256.into(),
        blob_key: format!("episodes/{id}.mcap"),
        qa_status: portal_protocol::QaStatus::Passed,
        qa_detail: String::new(),
        metadata: "{}".into(),
        video_key: None,
        video: None,
        operator_id: None,
        notes: String::new(),
        motion_ms: 0,
        gripper_cycles: 0,
        review: portal_protocol::ReviewState::Accepted,
        review_detail: String::new(),
        quality: "{}".into(),
    }
}

/// A scooping grid of `n` positions and an open simulated board.
async fn board(s: &TestDb, n: i64) {
    let grid: Vec<NewCondition> = (0..n)
        .map(|p| NewCondition {
            position: p,
            split: if p % 2 == 0 { "train" } else { "test" }.into(),
            target: "white-square-bowl".into(),
            material: "beans".into(),
            location: "front-left".into(),
            seed: p,
        })
        .collect();
    s.ensure_trial_grid("scooping", &grid).await.unwrap();
    s.ensure_board("scooping", &CellClass::sim_default()).await.unwrap();
}

fn new_submission(user_id: i64, cell_class: CellClass) -> NewSubmission {
    NewSubmission {
        user_id,
        task: "scooping".into(),
        cell_class,
        name: "policy".into(),
        method: "BC".into(),
        representation: "pixels".into(),
        description: String::new(),
        paper_url: String::new(),
        code_url: String::new(),
        anonymous: false,
        visibility: portal_protocol::EntryVisibility::Public,
        baseline: None,
        package_key: Some("policies/x.tar".into()),
        package_sha256: "0".repeat(64),
        package_bytes: 10,
        manifest: "{}".into(),
        inference_ms: Some(1.0),
        rerun_of: None,
        max_sessions: None,
        secret: None,
        paused: None,
    }
}

/// A real robot of a class no board is open for.
async fn real_arm(s: &TestDb) -> Robot {
    let new = NewRobot { sim: false, cell_class: "panda-real".parse::<CellClass>().unwrap(), ..new_robot("arm", "tr") };
    s.create_robot(new, AuditActor::CLI).await.unwrap()
}

/// A scooping board of `positions`, one researcher's submission on it and one simulated cell.
async fn one_submission(s: &TestDb, positions: i64, email: &str) -> (User, Submission, Robot) {
    board(s, positions).await;
    let u = user(s, email, Role::Researcher).await;
    let sub = s.create_submission(new_submission(u.id, CellClass::sim_default()), None, now_millis()).await.unwrap();
    let r = s.create_robot(new_robot("cell", "t"), AuditActor::CLI).await.unwrap();
    (u, sub, r)
}

fn terms(now: i64) -> LeaseTerms {
    LeaseTerms { now, lease_ms: 10_000, usage_window_ms: 24 * 3600 * 1000 }
}

fn finished(reward: f64) -> TrialOutcome {
    TrialOutcome::Finished {
        reward_g: Some(reward),
        success: Some(reward > 20.0),
        duration_ms: 1000,
        inference_ms: None,
        episode_id: None,
        stop: None,
    }
}

// --- accounts ---

#[tokio::test]
async fn accounts_users_are_unique_by_email() {
    let s = TestDb::open().await;
    assert_eq!(s.backend(), if s.db.is_postgres() { "postgres" } else { "sqlite" });
    let a = user(&s, "a@x.org", Role::Researcher).await;
    assert_eq!(s.user(a.id).await.unwrap().unwrap(), a);
    match s.create_user(new_user("a@x.org", Role::Admin), None).await {
        Err(StoreError::Conflict(m)) => assert!(m.contains("already exists")),
        other => panic!("expected a conflict, got {other:?}"),
    }
    assert_eq!(s.list_users().await.unwrap().len(), 1);
    assert!(s.user(9999).await.unwrap().is_none());
    assert!(s.credentials_by_email("nobody@x.org").await.unwrap().is_none());
    assert_eq!(s.credentials_by_email("a@x.org").await.unwrap().unwrap().password_hash, "$argon2id$x");
}

#[tokio::test]
async fn accounts_sessions_expire_and_die_with_their_user() {
    let s = TestDb::open().await;
    let u = user(&s, "s@x.org", Role::Researcher).await;
    let now = now_millis();
    for (hash, expires) in [("live", now + 60_000), ("dead", now - 1)] {
        let session = NewSession { token_hash: hash.into(), user_id: u.id, csrf_token: "c".into(), created_at: now, expires_at: expires };
        s.create_session(session).await.unwrap();
    }
    assert!(s.session("live", now).await.unwrap().is_some());
    assert!(s.session("dead", now).await.unwrap().is_none());
    assert_eq!(s.purge_expired_sessions(now).await.unwrap(), 1);
    let admin = user(&s, "adm@x.org", Role::Admin).await;
    s.set_user_disabled(AuditActor::user(admin.id), u.id, true).await.unwrap();
    assert!(s.session("live", now).await.unwrap().is_none(), "disabling ends every session");
}

#[tokio::test]
async fn accounts_api_tokens_are_revoked_by_their_owner_only() {
    let s = TestDb::open().await;
    let (a, b) = (user(&s, "a@x.org", Role::Researcher).await, user(&s, "b@x.org", Role::Researcher).await);
    let now = now_millis();
    let t = s
        .create_api_token(NewApiToken {
            user_id: a.id,
            name: "laptop".into(),
            token_hash: "h1".into(),
            prefix: "pat_1".into(),
            created_at: now,
            expires_at: None,
        })
        .await
        .unwrap();
    assert_eq!(s.user_by_api_token("h1", now).await.unwrap().map(|u| u.id), Some(a.id));
    assert!(matches!(s.revoke_api_token(b.id, t.id, now).await, Err(StoreError::NotFound(_))), "not b's token");
    assert!(s.user_by_api_token("h1", now).await.unwrap().is_some());
    s.revoke_api_token(a.id, t.id, now).await.unwrap();
    assert!(s.user_by_api_token("h1", now).await.unwrap().is_none());
}

#[tokio::test]
async fn accounts_concurrent_demotions_keep_one_admin() {
    let s = TestDb::open().await;
    let a = user(&s, "a1@x.org", Role::Admin).await;
    let b = user(&s, "a2@x.org", Role::Admin).await;
    // Each admin demotes the other at the same moment: exactly one may succeed.
    let (r1, r2) = tokio::join!(
        s.set_user_role(AuditActor::user(a.id), b.id, Role::Researcher),
        s.set_user_role(AuditActor::user(b.id), a.id, Role::Researcher),
    );
    assert_eq!([r1.is_ok(), r2.is_ok()].iter().filter(|x| **x).count(), 1, "{r1:?} {r2:?}");
    assert!(matches!(r1.err().or(r2.err()), Some(StoreError::LastAdmin)));
    assert_eq!(s.list_users().await.unwrap().into_iter().filter(|u| u.role == Role::Admin).count(), 1);
    assert_eq!(s.audit_log(10).await.unwrap().len(), 1, "only the change that happened is audited");
}

#[tokio::test]
async fn accounts_refused_changes_write_nothing() {
    let s = TestDb::open().await;
    let a = user(&s, "solo@x.org", Role::Admin).await;
    assert!(matches!(s.set_user_role(AuditActor::user(a.id), a.id, Role::Operator).await, Err(StoreError::LastAdmin)));
    assert!(matches!(s.set_user_disabled(AuditActor::user(a.id), a.id, true).await, Err(StoreError::LastAdmin)));
    assert!(matches!(s.set_user_disabled(AuditActor::user(a.id), 12345, true).await, Err(StoreError::NotFound(_))));
    assert!(s.audit_log(10).await.unwrap().is_empty());
    assert_eq!(s.user(a.id).await.unwrap().unwrap().role, Role::Admin);
}

// --- robots ---

#[tokio::test]
async fn robots_names_are_unique_and_a_rotated_token_stops_working() {
    let s = TestDb::open().await;
    let r = s.create_robot(new_robot("cell-a", "t1"), AuditActor::CLI).await.unwrap();
    assert_eq!(r.cell_class, CellClass::sim_default());
    assert!(matches!(s.create_robot(new_robot("cell-a", "t2"), AuditActor::CLI).await, Err(StoreError::Conflict(_))));
    assert_eq!(s.robot_by_token("t1").await.unwrap().map(|r| r.id), Some(r.id));
    s.rotate_robot_token(AuditActor::CLI, r.id, "t3", "rbt_3").await.unwrap();
    assert!(s.robot_by_token("t1").await.unwrap().is_none());
    assert_eq!(s.robot_by_token("t3").await.unwrap().map(|r| r.id), Some(r.id));
    assert_eq!(s.audit_log(10).await.unwrap().len(), 2, "registration and rotation are audited");
}

#[tokio::test]
async fn robots_only_the_current_connection_heartbeats_and_a_failed_check_quarantines() {
    let s = TestDb::open().await;
    let r = s.create_robot(new_robot("cell-b", "t1"), AuditActor::CLI).await.unwrap();
    let now = now_millis();
    s.robot_connected(r.id, "c1", &["front".into()], "test", "http://a", now).await.unwrap();
    s.robot_connected(r.id, "c2", &["front".into()], "test", "http://b", now).await.unwrap();
    assert_eq!(s.robot(r.id).await.unwrap().unwrap().connected_via.as_deref(), Some("http://b"));
    assert!(!s.robot_heartbeat(r.id, "c1", false, now).await.unwrap(), "a replaced connection is told so");
    assert!(s.robot_heartbeat(r.id, "c2", true, now).await.unwrap());
    s.robot_disconnected(r.id, "c1", "stale", now).await.unwrap();
    assert_eq!(s.robot(r.id).await.unwrap().unwrap().connection_id.as_deref(), Some("c2"), "a stale goodbye changes nothing");
    let checked = s.record_self_check(r.id, false, "camera: FAILED").await.unwrap();
    assert_eq!(checked.hold(), Some(Hold::Quarantined));
    let events = s.robot_events(r.id, 10).await.unwrap();
    assert!(events.iter().any(|e| e.kind == "self_check_failed"), "{events:?}");
}

// --- episodes ---

#[tokio::test]
async fn episodes_a_repeated_upload_changes_nothing_and_another_digest_conflicts() {
    let s = TestDb::open().await;
    let r = s.create_robot(new_robot("cell-c", "t1"), AuditActor::CLI).await.unwrap();
    let (e, again) = s.insert_episode(new_episode("ep-1", r.id, "aa")).await.unwrap();
    assert!(!again);
    let (same, again) = s.insert_episode(new_episode("ep-1", r.id, "aa")).await.unwrap();
    assert!(again);
    assert_eq!(same, e);
    assert!(matches!(s.insert_episode(new_episode("ep-1", r.id, "bb")).await, Err(StoreError::Conflict(_))));
    let listed = s.episodes(EpisodeFilter { robot_id: Some(r.id), limit: 10, ..Default::default() }).await.unwrap();
    assert_eq!(listed.len(), 1);
    assert_eq!(s.robot_events(r.id, 10).await.unwrap().iter().filter(|e| e.kind == "episode_recorded").count(), 1);
}

#[tokio::test]
async fn robots_wear_sums_each_robots_recordings_and_results() {
    let s = TestDb::open().await;
    let worn = s.create_robot(new_robot("worn", "t1"), AuditActor::CLI).await.unwrap();
    let idle = s.create_robot(new_robot("idle", "t2"), AuditActor::CLI).await.unwrap();
    for (id, motion_ms, gripper_cycles) in [("w-1", 4_000, 3), ("w-2", 6_500, 0)] {
        s.insert_episode(NewEpisode { motion_ms, gripper_cycles, ..new_episode(id, worn.id, id) }).await.unwrap();
    }
    // A repeated upload counts once.
    s.insert_episode(NewEpisode { motion_ms: 4_000, gripper_cycles: 3, ..new_episode("w-1", worn.id, "w-1") }).await.unwrap();
    let wear = s.robot_wear(None).await.unwrap();
    let of = |id| wear.iter().find(|w| w.robot_id == id).cloned().unwrap();
    let named = |r: &Robot| RobotWear { robot_id: r.id, robot: r.name.clone(), cell_class: r.cell_class.to_string(), ..Default::default() };
    assert_eq!(of(worn.id), RobotWear { episodes: 2, control_steps: 660, motion_ms: 10_500, gripper_cycles: 3, ..named(&worn) });
    assert_eq!(of(idle.id), named(&idle));
    assert_eq!(s.robot_wear(Some(idle.id)).await.unwrap(), [named(&idle)], "one robot's");
}

// --- evaluation ---

#[tokio::test]
async fn evaluation_quotas_closed_boards_and_missing_grids_are_refused_and_write_nothing() {
    let s = TestDb::open().await;
    let u = user(&s, "q@x.org", Role::Researcher).await;
    let now = now_millis();
    let sim = CellClass::sim_default;
    assert!(matches!(s.create_submission(new_submission(u.id, sim()), None, now).await, Err(StoreError::BoardClosed { .. })));
    s.ensure_board("scooping", &sim()).await.unwrap();
    assert!(matches!(s.create_submission(new_submission(u.id, sim()), None, now).await, Err(StoreError::NoTrialGrid { .. })));
    board(&s, 4).await;
    let quota = Some(Quota { per_day: 2, concurrent: 1 });
    let first = s.create_submission(new_submission(u.id, sim()), quota, now).await.unwrap();
    assert_eq!(s.trials(first.id).await.unwrap().len(), 4, "one trial per grid position");
    assert!(matches!(
        s.create_submission(new_submission(u.id, sim()), quota, now).await,
        Err(StoreError::ConcurrentQuota { active: 1, limit: 1 })
    ));
    // Cancelled before any of its trials was leased, a submission gives its place back.
    s.cancel_submission(first.id, AuditActor::user(u.id)).await.unwrap();
    assert_eq!(s.submission_usage(u.id, now).await.unwrap(), QuotaUsage { today: 0, oldest_today: None, active: 0 });
    let second = s.create_submission(new_submission(u.id, sim()), quota, now).await.unwrap();
    // One whose trial was leased still counts once cancelled.
    let robot = s.create_robot(new_robot("quota-cell", "tq"), AuditActor::CLI).await.unwrap();
    let leased = s.lease_trial(robot.id, &sim(), &[Task::Scooping], "q", terms(now)).await.unwrap().expect("a trial");
    assert_eq!(leased.submission_id, second.id);
    s.cancel_submission(second.id, AuditActor::user(u.id)).await.unwrap();
    s.create_submission(new_submission(u.id, sim()), quota, now).await.unwrap();
    let after = s.submissions(Some(u.id), 10).await.unwrap();
    assert!(matches!(
        s.create_submission(new_submission(u.id, sim()), Some(Quota { per_day: 2, concurrent: 5 }), now).await,
        Err(StoreError::DailyQuota { used: 2, limit: 2 })
    ));
    assert_eq!(s.submissions(Some(u.id), 10).await.unwrap(), after, "refusals write nothing");
    // What the quota counts: today's two (the leased, cancelled one too), one of them active.
    assert_eq!(s.submission_usage(u.id, now).await.unwrap(), QuotaUsage { today: 2, oldest_today: Some(now), active: 1 });
    let tomorrow = now + 24 * 3600 * 1000 + 1;
    assert_eq!(s.submission_usage(u.id, tomorrow).await.unwrap(), QuotaUsage { today: 0, oldest_today: None, active: 1 });
    let real = "panda-real".parse::<CellClass>().unwrap();
    assert!(matches!(s.create_submission(new_submission(u.id, real), None, now).await, Err(StoreError::BoardClosed { .. })));
}

#[tokio::test]
async fn evaluation_the_same_package_is_found_on_its_own_board_for_its_owner_while_it_counts() {
    let s = TestDb::open().await;
    board(&s, 2).await;
    let sim = CellClass::sim_default;
    let (u, other) = (user(&s, "dup@x.org", Role::Researcher).await, user(&s, "other@x.org", Role::Researcher).await);
    let sha = "0".repeat(64);
    assert_eq!(s.same_package(u.id, &sha, "scooping", &sim()).await.unwrap(), None, "nothing entered yet");
    let first = s.create_submission(new_submission(u.id, sim()), None, now_millis()).await.unwrap();
    let found = s.same_package(u.id, &sha, "scooping", &sim()).await.unwrap().expect("the first entry");
    assert_eq!(found.id, first.id);
    assert_eq!(s.same_package(other.id, &sha, "scooping", &sim()).await.unwrap(), None, "another user's entry is theirs");
    assert_eq!(s.same_package(u.id, &"1".repeat(64), "scooping", &sim()).await.unwrap(), None, "another package");
    assert_eq!(s.same_package(u.id, &sha, "pouring", &sim()).await.unwrap(), None, "another task's board");
    let real = "panda-real".parse::<CellClass>().unwrap();
    assert_eq!(s.same_package(u.id, &sha, "scooping", &real).await.unwrap(), None, "another class's board");
    // The newest of two counting entries is the one named.
    let second = s.create_submission(new_submission(u.id, sim()), None, now_millis() + 1).await.unwrap();
    assert_eq!(s.same_package(u.id, &sha, "scooping", &sim()).await.unwrap().map(|f| f.id), Some(second.id));
    // A cancelled entry no longer counts.
    s.cancel_submission(second.id, AuditActor::user(u.id)).await.unwrap();
    s.cancel_submission(first.id, AuditActor::user(u.id)).await.unwrap();
    assert_eq!(s.same_package(u.id, &sha, "scooping", &sim()).await.unwrap(), None, "cancelled entries do not count");
}

#[tokio::test]
async fn evaluation_a_trial_is_leased_once_and_a_stale_lease_changes_nothing() {
    let s = TestDb::open().await;
    board(&s, 3).await;
    let u = user(&s, "l@x.org", Role::Researcher).await;
    s.create_submission(new_submission(u.id, CellClass::sim_default()), None, now_millis()).await.unwrap();
    let mut robots = Vec::new();
    for i in 0..4 {
        robots.push(s.create_robot(new_robot(&format!("cell-{i}"), &format!("t{i}")), AuditActor::CLI).await.unwrap());
    }
    let tasks = vec![Task::Scooping];
    let now = now_millis();
    // Four robots race for three trials: no trial goes to two of them. (A robot that loses a
    // race gets nothing this round; the scheduler asks again.)
    let sim = CellClass::sim_default();
    let ids: Vec<String> = robots.iter().map(|r| format!("lease-{}", r.id)).collect();
    let race = futures::future::join_all(robots.iter().zip(&ids).map(|(r, id)| s.lease_trial(r.id, &sim, &tasks, id, terms(now)))).await;
    let mut holder: Vec<Option<i64>> = race.into_iter().map(|l| l.unwrap().map(|t| t.id)).collect();
    for _ in 0..4 {
        for (i, r) in robots.iter().enumerate() {
            if holder[i].is_none() {
                holder[i] = s.lease_trial(r.id, &sim, &tasks, &ids[i], terms(now)).await.unwrap().map(|t| t.id);
            }
        }
    }
    let mut leased: Vec<i64> = holder.iter().flatten().copied().collect();
    leased.sort();
    let before = leased.len();
    leased.dedup();
    assert_eq!((before, leased.len()), (3, 3), "every trial leased, none twice: {holder:?}");
    let holding = robots[holder.iter().position(Option::is_some).unwrap()].id;
    assert!(s.lease_trial(holding, &sim, &tasks, "again", terms(now)).await.unwrap().is_none(), "one lease per robot");
    // A robot of another class gets nothing.
    let real = real_arm(&s).await;
    assert!(s.lease_trial(real.id, &real.cell_class, &tasks, "x", terms(now)).await.unwrap().is_none());
    let trial = s.trial(leased[0]).await.unwrap().unwrap();
    let lease = trial.lease_id.clone().unwrap();
    assert!(
        !s.finish_trial(trial.robot_id.unwrap(), trial.id, "not-the-lease", finished(30.0), None, 3, now).await.unwrap(),
        "a stale lease is ignored"
    );
    assert!(s.finish_trial(trial.robot_id.unwrap(), trial.id, &lease, finished(30.0), None, 3, now + 4_000).await.unwrap());
    assert!(!s.finish_trial(trial.robot_id.unwrap(), trial.id, &lease, finished(99.0), None, 3, now).await.unwrap(), "finished once");
    // The board's waits are timed by how long its trials took on their cells.
    let snapshot = s.queue(&trial.task, &sim, now, 86_400_000).await.unwrap();
    assert_eq!((snapshot.recent_trial_ms.clone(), snapshot.median_trial_ms()), (vec![4_000], Some(4_000)));
    // Another robot presenting a running trial's lease is refused.
    let other = s.trial(leased[1]).await.unwrap().unwrap();
    let intruder = robots.iter().find(|r| Some(r.id) != other.robot_id).unwrap();
    assert!(matches!(
        s.finish_trial(intruder.id, other.id, other.lease_id.as_deref().unwrap(), finished(99.0), None, 3, now).await,
        Err(StoreError::LeaseHeldByAnother { .. })
    ));
    assert_eq!(s.trial(other.id).await.unwrap().unwrap().state, portal_protocol::TrialState::Running, "nothing changed");
    assert_eq!(s.trial(trial.id).await.unwrap().unwrap().reward_g, Some(30.0));
}

#[tokio::test]
async fn evaluation_a_batch_of_leases_is_the_same_as_leasing_one_robot_at_a_time() {
    let s = TestDb::open().await;
    board(&s, 3).await;
    let (a, b) = (user(&s, "a@x.org", Role::Researcher).await, user(&s, "b@x.org", Role::Researcher).await);
    let now = now_millis();
    // User a submitted first and twice, b in between: fair share alternates the users.
    for (u, at) in [(&a, now - 3000), (&b, now - 2000), (&a, now - 1000)] {
        s.create_submission(new_submission(u.id, CellClass::sim_default()), None, at).await.unwrap();
    }
    let mut cells = Vec::new();
    for i in 0..9 {
        cells.push(s.create_robot(new_robot(&format!("cell-{i}"), &format!("t{i}")), AuditActor::CLI).await.unwrap());
    }
    // Cells that must get nothing: one in teleop mode, one quarantined, one of another class
    // (no board), and one already running a trial.
    s.set_robot_mode(AuditActor::CLI, cells[6].id, RobotMode::Teleop, "t").await.unwrap();
    s.set_robot_hold(Some(AuditActor::CLI), cells[7].id, Some(portal_protocol::Hold::Quarantined), "t").await.unwrap();
    let real = real_arm(&s).await;
    let sim = CellClass::sim_default();
    let first = s.lease_trial(cells[8].id, &sim, &[Task::Scooping], "first", terms(now)).await.unwrap().unwrap();
    // What one robot at a time would get from here: the queue's predicted order.
    let snapshot = s.queue("scooping", &sim, now, 86_400_000).await.unwrap();
    let predicted = portal_store::queue::lease_order(&snapshot.queued, &snapshot.usage);
    assert_eq!(predicted.len(), 8);
    let request = |r: &Robot, lease: &str| LeaseRequest {
        robot_id: r.id,
        cell_class: r.cell_class.clone(),
        tasks: vec![Task::Scooping],
        lease_id: lease.into(),
    };
    // Cell 0 is named twice; cells 6, 7, 8 and the real arm get nothing.
    let mut requests: Vec<LeaseRequest> = cells.iter().enumerate().map(|(i, r)| request(r, &format!("lease-{i}"))).collect();
    requests.insert(3, request(&cells[0], "again"));
    requests.push(request(&real, "real"));
    let leased = s.lease_trials(&requests, terms(now)).await.unwrap();
    let robots: Vec<i64> = leased.iter().map(|(r, _)| *r).collect();
    assert_eq!(robots, cells[..6].iter().map(|r| r.id).collect::<Vec<_>>(), "eligible cells, once each, in request order");
    let trials: Vec<i64> = leased.iter().map(|(_, t)| t.id).collect();
    assert_eq!(trials, predicted[..6], "the order one robot at a time would have had");
    assert!(!trials.contains(&first.id));
    for (i, (robot, t)) in leased.iter().enumerate() {
        assert_eq!(
            (t.robot_id, t.lease_id.clone(), t.state),
            (Some(*robot), Some(format!("lease-{i}")), portal_protocol::TrialState::Running)
        );
        assert!(s.robot(*robot).await.unwrap().unwrap().busy);
    }
    for sub in s.submissions(None, 10).await.unwrap() {
        assert_eq!(sub.state, portal_protocol::SubmissionState::Running, "every submission started");
    }
    // The two trials left go to the next batch, and its third cell gets nothing.
    let mut more = Vec::new();
    for i in 0..3 {
        let r = s.create_robot(new_robot(&format!("more-{i}"), &format!("m{i}")), AuditActor::CLI).await.unwrap();
        more.push(request(&r, &format!("more-{i}")));
    }
    let rest: Vec<i64> = s.lease_trials(&more, terms(now)).await.unwrap().iter().map(|(_, t)| t.id).collect();
    assert_eq!(rest, predicted[6..]);
}

#[tokio::test]
async fn evaluation_kept_queue_heads_lease_what_a_fresh_read_would_through_every_change() {
    let s = TestDb::open().await;
    // A second server on the same database, with heads of its own.
    let other = open(&s.db.config).await.unwrap();
    board(&s, 4).await;
    let (a, b, c) = (
        user(&s, "a@x.org", Role::Researcher).await,
        user(&s, "b@x.org", Role::Researcher).await,
        user(&s, "c@x.org", Role::Researcher).await,
    );
    let now = now_millis();
    let sim = CellClass::sim_default();
    let sub_a = s.create_submission(new_submission(a.id, sim.clone()), None, now - 5000).await.unwrap();
    let sub_b = s.create_submission(new_submission(b.id, sim.clone()), None, now - 4000).await.unwrap();
    let mut cells = 0;
    // Leases one trial with a new cell through `store` and checks it is the one a fresh read
    // of the queue predicts.
    let lease = async |store: &dyn Store, cells: &mut i32, why: &str| -> Option<portal_store::Trial> {
        let snapshot = s.queue("scooping", &sim, now, 86_400_000).await.unwrap();
        let predicted = portal_store::queue::lease_order(&snapshot.queued, &snapshot.usage).first().copied();
        *cells += 1;
        let r = s.create_robot(new_robot(&format!("cell-{cells}"), &format!("t{cells}")), AuditActor::CLI).await.unwrap();
        let req = LeaseRequest { robot_id: r.id, cell_class: sim.clone(), tasks: vec![Task::Scooping], lease_id: format!("l{cells}") };
        let got = store.lease_trials(&[req], terms(now)).await.unwrap().pop().map(|(_, t)| t);
        assert_eq!(got.as_ref().map(|t| t.id), predicted, "{why}");
        got
    };
    let first = lease(&*s, &mut cells, "the older submission of two equal users").await.unwrap();
    assert_eq!(first.submission_id, sub_a.id);
    let second = lease(&*s, &mut cells, "the user with less usage").await.unwrap();
    // The other server leases two: this one's kept heads are stale and must not lease them again.
    lease(&*other, &mut cells, "the other server, fresh").await.unwrap();
    lease(&*other, &mut cells, "the other server, kept").await.unwrap();
    lease(&*s, &mut cells, "past what the other server took").await.unwrap();
    // A lease that expires puts its trial back at the front of its submission.
    let expired = s.expire_leases(now + 60_000, 5).await.unwrap();
    assert!(!expired.is_empty());
    let again = lease(&*s, &mut cells, "an expired lease's trial, first in its submission").await.unwrap();
    assert!([first.id, second.id].contains(&again.id), "a submission's first trial runs again first");
    // A new user's submission comes first (no usage); a higher priority before everything.
    let sub_c = s.create_submission(new_submission(c.id, sim.clone()), None, now - 1000).await.unwrap();
    assert_eq!(lease(&*s, &mut cells, "a new user's submission").await.unwrap().submission_id, sub_c.id);
    s.set_submission_priority(sub_b.id, 5, AuditActor::CLI).await.unwrap();
    let raised = lease(&*s, &mut cells, "a raised priority").await.unwrap();
    assert_eq!(raised.submission_id, sub_b.id);
    // A submission paused (its served policy unreachable) is passed over, and comes back when
    // the pause clears.
    let down = TrialOutcome::PolicyUnreachable { error: "down".into(), pause_after: 1 };
    let lease_id = raised.lease_id.clone().unwrap();
    assert!(s.finish_trial(raised.robot_id.unwrap(), raised.id, &lease_id, down, None, 3, now).await.unwrap());
    assert_ne!(lease(&*s, &mut cells, "a paused submission").await.unwrap().submission_id, sub_b.id);
    assert!(s.clear_pause(sub_b.id, portal_protocol::PauseReason::PolicyUnreachable).await.unwrap());
    assert_eq!(lease(&*s, &mut cells, "the pause cleared").await.unwrap().submission_id, sub_b.id);
    // A cancelled submission is never leased again; the rest run out to nothing.
    s.cancel_submission(sub_c.id, AuditActor::CLI).await.unwrap();
    let mut seen = Vec::new();
    while let Some(t) = lease(&*s, &mut cells, "to the end").await {
        assert_ne!(t.submission_id, sub_c.id, "a cancelled submission leased");
        assert!(!seen.contains(&t.id), "trial {} leased twice", t.id);
        seen.push(t.id);
    }
}

#[tokio::test]
async fn evaluation_leases_expire_into_the_queue_then_into_robot_faults() {
    let s = TestDb::open().await;
    let (_, sub, r) = one_submission(&s, 1, "e@x.org").await;
    let tasks = vec![Task::Scooping];
    let mut now = now_millis();
    for attempt in 1..=2 {
        let t = s.lease_trial(r.id, &r.cell_class, &tasks, &format!("l{attempt}"), terms(now)).await.unwrap().expect("leased");
        assert_eq!(t.attempts, attempt);
        now += 20_000;
        assert_eq!(s.expire_leases(now, 2).await.unwrap(), vec![t.id]);
    }
    let t = &s.trials(sub.id).await.unwrap()[0];
    assert_eq!(t.state, portal_protocol::TrialState::RobotFault);
    assert_eq!(s.submission(sub.id).await.unwrap().unwrap().state, portal_protocol::SubmissionState::Failed, "every trial faulted");
}

#[tokio::test]
async fn evaluation_a_starting_server_gives_running_leases_a_full_term_and_never_shortens_one() {
    let s = TestDb::open().await;
    let (_, _, r) = one_submission(&s, 1, "g@x.org").await;
    let now = now_millis();
    let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l", terms(now)).await.unwrap().expect("leased");
    let expires = s.trial(t.id).await.unwrap().unwrap().lease_expires_at.unwrap();
    assert_eq!(s.extend_leases_to(now, 1).await.unwrap(), 0, "a longer lease stays as it is");
    assert_eq!(s.trial(t.id).await.unwrap().unwrap().lease_expires_at, Some(expires));
    let later = expires + 5_000;
    assert_eq!(s.extend_leases_to(later, 10_000).await.unwrap(), 1);
    assert_eq!(s.expire_leases(later + 9_999, 3).await.unwrap(), Vec::<i64>::new(), "the new term holds");
    assert_eq!(s.expire_leases(later + 10_001, 3).await.unwrap(), vec![t.id]);
}

#[tokio::test]
async fn evaluation_wrong_states_are_refused() {
    let s = TestDb::open().await;
    let (u, sub, _) = one_submission(&s, 1, "w@x.org").await;
    let trial = &s.trials(sub.id).await.unwrap()[0];
    assert!(matches!(s.requeue_trial(trial.id, AuditActor::CLI).await, Err(StoreError::WrongState { what: "trial", .. })));
    s.cancel_submission(sub.id, AuditActor::user(u.id)).await.unwrap();
    match s.cancel_submission(sub.id, AuditActor::user(u.id)).await {
        Err(e @ StoreError::WrongState { what: "submission", .. }) => assert!(e.to_string().contains("is cancelled")),
        other => panic!("expected a wrong-state refusal, got {other:?}"),
    }
}

#[tokio::test]
async fn evaluation_a_stopped_trial_is_never_a_success() {
    let s = TestDb::open().await;
    let (_, sub, r) = one_submission(&s, 1, "c@x.org").await;
    let now = now_millis();
    let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l", terms(now)).await.unwrap().unwrap();
    let stopped = TrialOutcome::Finished {
        reward_g: Some(35.0),
        success: Some(true),
        duration_ms: 500,
        inference_ms: Some(1.0),
        episode_id: None,
        stop: Some((TrialCause::Collision, "the tool went 12 mm into the table".into())),
    };
    assert!(s.finish_trial(r.id, t.id, "l", stopped, None, 3, now).await.unwrap());
    let t = s.trial(t.id).await.unwrap().unwrap();
    assert_eq!((t.success, t.reward_g, t.cause()), (Some(false), Some(35.0), Some(TrialCause::Collision)));
    assert_eq!(s.submission(sub.id).await.unwrap().unwrap().state, portal_protocol::SubmissionState::Finished);
}

#[tokio::test]
async fn evaluation_an_estopped_trial_is_never_counted_its_late_result_is_ignored_and_it_can_run_again() {
    let s = TestDb::open().await;
    let (_, sub, r) = one_submission(&s, 1, "stop@x.org").await;
    let now = now_millis();
    assert_eq!(s.stop_running_trial(r.id, AuditActor::CLI, "e-stopped", now).await.unwrap(), None, "nothing runs");
    let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l", terms(now)).await.unwrap().unwrap();
    let stopped = s.stop_running_trial(r.id, AuditActor::CLI, "e-stopped by an admin", now).await.unwrap().expect("the running trial");
    assert_eq!((stopped.id, stopped.state, stopped.lease_id.as_deref()), (t.id, TrialState::StoppedByAdmin, None));
    assert!(!stopped.state.counts() && !stopped.state.is_open());
    assert_eq!(s.submission(sub.id).await.unwrap().unwrap().state, portal_protocol::SubmissionState::Finished, "nothing left to run");
    // The cell's result, on its way when the stop came, changes nothing.
    assert!(!s.finish_trial(r.id, t.id, "l", finished(30.0), None, 3, now).await.unwrap());
    assert_eq!(s.trial(t.id).await.unwrap().unwrap().state, TrialState::StoppedByAdmin);
    // Re-queued, it runs again and counts.
    assert_eq!(s.requeue_trial(t.id, AuditActor::CLI).await.unwrap().state, TrialState::Queued);
    let again = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l2", terms(now)).await.unwrap().unwrap();
    assert!(s.finish_trial(r.id, again.id, "l2", finished(30.0), None, 3, now).await.unwrap());
    assert_eq!(s.trial(t.id).await.unwrap().unwrap().state, TrialState::Finished);
}

#[tokio::test]
async fn evaluation_a_result_is_stored_with_what_produced_it_and_a_rerun_replaces_it() {
    use portal_protocol::build::Build;
    use portal_protocol::provenance::{CellSoftware, TrialProvenance};
    let s = TestDb::open().await;
    let (_, sub, r) = one_submission(&s, 2, "prov@x.org").await;
    let now = now_millis();
    let record = |episode: &str, software: CellSoftware| TrialProvenance {
        episode_id: episode.into(),
        robot_id: r.id,
        robot: r.name.clone(),
        cell_class: r.cell_class.to_string(),
        software,
        worker: Build { version: "0.1.0".into(), commit: "w".repeat(40) },
        server: Build { version: "0.1.0".into(), commit: "unknown".into() },
        grid_version: 1,
        seed: 101,
        policy: "builtin:expert".into(),
        recorded_at: now,
    };
    let sim = CellSoftware::Simulator { name: "portal-sim".into(), version: "0.1.0".into(), fingerprint: "sha256:aa".into() };
    let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l", terms(now)).await.unwrap().unwrap();
    let first = record("e1", sim.clone());
    assert!(s.finish_trial(r.id, t.id, "l", finished(30.0), Some(&first), 3, now).await.unwrap());
    // A robot fault stores none, even if one is given: nothing it recorded counts.
    let faulted = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l2", terms(now)).await.unwrap().unwrap();
    let fault = TrialOutcome::RobotFault { error: "camera lost".into() };
    assert!(s.finish_trial(r.id, faulted.id, "l2", fault, Some(&first), 3, now).await.unwrap());
    let stored = s.trial_provenance(sub.id).await.unwrap();
    assert_eq!(stored.len(), 1, "{stored:?}");
    assert_eq!(stored[&t.id], first);
    // An admin re-queues the finished trial; run again on another cell's software, its new
    // record replaces the old one.
    assert_eq!(s.requeue_trial(t.id, AuditActor::CLI).await.unwrap().state, TrialState::Queued);
    let mut ran = Vec::new();
    for lease in ["l3", "l4"] {
        let leased = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], lease, terms(now)).await.unwrap().unwrap();
        let driver = record(lease, CellSoftware::Driver { name: "franka".into(), version: "2".into(), calibration: "undeclared".into() });
        assert!(s.finish_trial(r.id, leased.id, lease, finished(20.0), Some(&driver), 3, now).await.unwrap());
        ran.push((leased.id, driver));
    }
    let stored = s.trial_provenance(sub.id).await.unwrap();
    assert_eq!(stored.len(), 2);
    for (id, record) in ran {
        assert_eq!(stored[&id], record);
    }
}

// --- teleop ---

#[tokio::test]
async fn teleop_a_robot_in_teleop_mode_is_never_leased_and_a_busy_one_cannot_be_taken() {
    let s = TestDb::open().await;
    let (_, _, r) = one_submission(&s, 2, "t@x.org").await;
    let now = now_millis();
    let op = user(&s, "op@x.org", Role::Operator).await;
    // Not in teleop mode: no console may drive it.
    let refused = s.open_teleop_session("s0", r.id, op.id, false, now, 10_000).await.unwrap_err();
    assert!(matches!(refused, StoreError::WrongState { .. }), "{refused:?}");
    // A running trial keeps the robot in evaluation.
    let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l", terms(now)).await.unwrap().unwrap();
    let busy = s.set_robot_mode(AuditActor::CLI, r.id, RobotMode::Teleop, "t").await.unwrap_err();
    assert!(matches!(busy, StoreError::RobotBusy { trial_id } if trial_id == t.id), "{busy:?}");
    assert_eq!(s.robot(r.id).await.unwrap().unwrap().mode, RobotMode::Evaluation);
    assert!(s.finish_trial(r.id, t.id, "l", finished(30.0), None, 3, now).await.unwrap());
    let r = s.set_robot_mode(AuditActor::CLI, r.id, RobotMode::Teleop, "t").await.unwrap();
    assert_eq!(r.mode, RobotMode::Teleop);
    // In teleop mode the queued trial stays queued.
    assert!(s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l2", terms(now)).await.unwrap().is_none());
    // Maintenance is a mode, not a hold; quarantine stays a hold whatever the mode.
    let m = s.set_robot_mode(AuditActor::CLI, r.id, RobotMode::Maintenance, "t").await.unwrap();
    assert_eq!((m.mode, m.hold()), (RobotMode::Maintenance, None));
    let back = s.set_robot_mode(AuditActor::CLI, r.id, RobotMode::Evaluation, "t").await.unwrap();
    assert!(s.lease_trial(back.id, &back.cell_class, &[Task::Scooping], "l3", terms(now)).await.unwrap().is_some());
}

#[tokio::test]
async fn teleop_one_console_holds_the_lock_until_it_ends_expires_or_is_taken_over() {
    let s = TestDb::open().await;
    let r = s.create_robot(new_robot("cell", "t"), AuditActor::CLI).await.unwrap();
    s.set_robot_mode(AuditActor::CLI, r.id, RobotMode::Teleop, "t").await.unwrap();
    let (a, b, admin) =
        (user(&s, "a@x.org", Role::Operator).await, user(&s, "b@x.org", Role::Operator).await, user(&s, "adm@x.org", Role::Admin).await);
    let now = now_millis();
    let first = s.open_teleop_session("s1", r.id, a.id, false, now, 10_000).await.unwrap();
    assert_eq!((first.operator_email.as_str(), first.state), ("a@x.org", TeleopSessionState::Open));
    let refused = s.open_teleop_session("s2", r.id, b.id, false, now + 1, 10_000).await.unwrap_err();
    assert!(matches!(&refused, StoreError::TeleopInUse { by, since_ms } if by == "a@x.org" && *since_ms == now), "{refused:?}");
    // The same operator opening again takes their own lock (a reload).
    let again = s.open_teleop_session("s1b", r.id, a.id, false, now + 1, 10_000).await.unwrap();
    assert_eq!(s.teleop_session("s1").await.unwrap().unwrap().end_reason, "reopened by a@x.org");
    let first = again;
    // Two consoles asking at once: exactly one gets the lock.
    assert!(s.close_teleop_session(&first.id, "done", now + 2).await.unwrap());
    assert!(!s.close_teleop_session(&first.id, "done", now + 2).await.unwrap(), "closing twice");
    let c = user(&s, "c@x.org", Role::Operator).await;
    let race = futures::future::join_all(
        [("r1", a.id), ("r2", b.id), ("r3", c.id)].iter().map(|(id, u)| s.open_teleop_session(id, r.id, *u, false, now + 3, 10_000)),
    )
    .await;
    assert_eq!(race.iter().filter(|r| r.is_ok()).count(), 1, "{race:?}");
    let holder = race.iter().find_map(|r| r.as_ref().ok()).unwrap().id.clone();
    // Renewal keeps it; expiry frees it for the next console.
    assert!(s.renew_teleop_session(&holder, now + 4, 10_000).await.unwrap());
    assert!(s.active_teleop_session(r.id, now + 5).await.unwrap().is_some());
    assert!(s.active_teleop_session(r.id, now + 20_000).await.unwrap().is_none());
    let later = s.open_teleop_session("s3", r.id, a.id, false, now + 20_000, 10_000).await.unwrap();
    assert_eq!(s.teleop_session(&holder).await.unwrap().unwrap().end_reason, "the lock expired");
    assert!(!s.renew_teleop_session(&holder, now + 20_001, 10_000).await.unwrap());
    // An admin takes over; the operator's session is closed saying by whom.
    s.open_teleop_session("s4", r.id, admin.id, true, now + 20_002, 10_000).await.unwrap();
    assert_eq!(s.teleop_session(&later.id).await.unwrap().unwrap().end_reason, "taken over by adm@x.org");
    // Take numbers go on from the operator's highest on this robot, never lowered.
    assert_eq!(s.last_teleop_take(r.id, a.id).await.unwrap(), 0);
    s.note_teleop_take("s1", 3).await.unwrap();
    s.note_teleop_take(&later.id, 5).await.unwrap();
    s.note_teleop_take(&later.id, 2).await.unwrap();
    s.note_teleop_take("s4", 9).await.unwrap();
    assert_eq!(s.last_teleop_take(r.id, a.id).await.unwrap(), 5);
    assert_eq!(s.last_teleop_take(r.id, admin.id).await.unwrap(), 9);
    assert_eq!(s.last_teleop_take(r.id, b.id).await.unwrap(), 0);
    // Leaving teleop mode closes the session.
    s.set_robot_mode(AuditActor::CLI, r.id, RobotMode::Evaluation, "t").await.unwrap();
    assert_eq!(s.teleop_session("s4").await.unwrap().unwrap().state, TeleopSessionState::Closed);
}

// --- results ---

#[tokio::test]
async fn results_the_board_changes_version_when_a_submission_finishes() {
    let s = TestDb::open().await;
    let sim = CellClass::sim_default();
    let before = s.leaderboard_version("scooping", &sim, &BoardPhysics::Any).await.unwrap();
    let (_, sub, r) = one_submission(&s, 1, "v@x.org").await;
    let now = now_millis();
    let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l", terms(now)).await.unwrap().unwrap();
    s.finish_trial(r.id, t.id, "l", finished(25.0), None, 3, now + 1).await.unwrap();
    assert_ne!(s.leaderboard_version("scooping", &sim, &BoardPhysics::Any).await.unwrap(), before);
    assert_eq!(
        s.finished_submissions("scooping", &sim, &BoardPhysics::Any, None).await.unwrap().iter().map(|s| s.id).collect::<Vec<_>>(),
        [sub.id]
    );
    assert_eq!(s.trial_results("scooping", &sim, &BoardPhysics::Any, None).await.unwrap().len(), 1);
    assert!(
        s.finished_submissions("scooping", &"panda-real".parse::<CellClass>().unwrap(), &BoardPhysics::Any, None).await.unwrap().is_empty(),
        "classes never mix"
    );
    // A board's update reads only what finished since.
    let finished_at = s.submission(sub.id).await.unwrap().unwrap().finished_at.unwrap();
    assert_eq!(s.finished_submissions("scooping", &sim, &BoardPhysics::Any, Some(finished_at)).await.unwrap().len(), 1);
    assert_eq!(s.trial_results("scooping", &sim, &BoardPhysics::Any, Some(finished_at)).await.unwrap().len(), 1);
    assert!(s.finished_submissions("scooping", &sim, &BoardPhysics::Any, Some(finished_at + 1)).await.unwrap().is_empty());
    assert!(s.trial_results("scooping", &sim, &BoardPhysics::Any, Some(finished_at + 1)).await.unwrap().is_empty());
}

#[tokio::test]
async fn results_a_board_holds_one_physics_and_no_reruns_and_a_rerun_is_judged_once() {
    use portal_protocol::api::RerunVerdict;
    use portal_protocol::provenance::{CellSoftware, TrialProvenance};
    let s = TestDb::open().await;
    let sim = CellClass::sim_default();
    let (u, sub, r) = one_submission(&s, 1, "p@x.org").await;
    let now = now_millis();
    let record = |fingerprint: &str| TrialProvenance {
        episode_id: "e".into(),
        robot_id: r.id,
        robot: r.name.clone(),
        cell_class: "panda-sim".into(),
        software: CellSoftware::Simulator { name: "portal-sim".into(), version: "0.1.0".into(), fingerprint: fingerprint.into() },
        worker: portal_protocol::build::Build::this(),
        server: portal_protocol::build::Build::this(),
        grid_version: 1,
        seed: 1,
        policy: "p".into(),
        recorded_at: now,
    };
    let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l", terms(now)).await.unwrap().unwrap();
    s.finish_trial(r.id, t.id, "l", finished(25.0), Some(&record("sha256:a")), 3, now).await.unwrap();
    assert_eq!(s.submission(sub.id).await.unwrap().unwrap().physics.as_deref(), Some("sha256:a"));
    let of = |p: &str| BoardPhysics::Of(p.into());
    let ids = |subs: Vec<Submission>| subs.into_iter().map(|s| s.id).collect::<Vec<_>>();
    assert_eq!(ids(s.finished_submissions("scooping", &sim, &of("sha256:a"), None).await.unwrap()), [sub.id]);
    assert!(s.finished_submissions("scooping", &sim, &of("sha256:b"), None).await.unwrap().is_empty());
    assert!(s.finished_submissions("scooping", &sim, &BoardPhysics::Unrecorded, None).await.unwrap().is_empty());
    // A re-run under other physics: on no board, and not the board's current physics.
    let copy = NewSubmission { rerun_of: Some(sub.id), ..new_submission(u.id, sim.clone()) };
    let rerun = s.create_submission(copy, None, now).await.unwrap();
    assert_eq!((rerun.rerun_of, rerun.priority), (Some(sub.id), 1), "re-runs go first");
    let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l2", terms(now)).await.unwrap().unwrap();
    assert_eq!(t.submission_id, rerun.id);
    s.finish_trial(r.id, t.id, "l2", finished(25.0), Some(&record("sha256:b")), 3, now + 1).await.unwrap();
    assert_eq!(ids(s.finished_submissions("scooping", &sim, &BoardPhysics::Any, None).await.unwrap()), [sub.id]);
    let boards = s.physics_boards("scooping", &sim).await.unwrap();
    assert_eq!(boards.current, Some(("sha256:a".into(), "portal-sim 0.1.0".into())));
    assert_eq!(boards.boards.iter().map(|b| (b.physics.clone(), b.entries)).collect::<Vec<_>>(), [(Some("sha256:a".into()), 1)]);
    // Judged once, whoever asks.
    assert_eq!(ids(s.unjudged_reruns(10).await.unwrap()), [rerun.id]);
    assert!(s.judge_rerun(rerun.id, RerunVerdict::Incomparable, "other physics").await.unwrap());
    assert!(!s.judge_rerun(rerun.id, RerunVerdict::Mismatch, "again").await.unwrap());
    assert!(!s.judge_rerun(sub.id, RerunVerdict::Mismatch, "not a re-run").await.unwrap());
    let judged = s.submission(rerun.id).await.unwrap().unwrap();
    assert_eq!((judged.rerun_verdict(), judged.rerun_detail.as_str()), (Some(RerunVerdict::Incomparable), "other physics"));
    assert!(s.unjudged_reruns(10).await.unwrap().is_empty());
    assert_eq!(ids(s.reruns_of(sub.id).await.unwrap()), [rerun.id]);
    // A baseline is one per board, but its re-runs are copies on no board.
    let baseline = NewSubmission { baseline: Some("zero".into()), ..new_submission(u.id, sim.clone()) };
    let zero = s.create_submission(baseline.clone(), None, now).await.unwrap();
    assert!(s.create_submission(baseline.clone(), None, now).await.is_err(), "one zero baseline per board");
    for _ in 0..2 {
        s.create_submission(NewSubmission { rerun_of: Some(zero.id), ..baseline.clone() }, None, now).await.unwrap();
    }
    assert_eq!(ids(s.baselines("scooping", &sim).await.unwrap()), [zero.id]);
}

#[tokio::test]
async fn results_only_a_finished_public_entry_is_withdrawn_once_and_the_board_changes() {
    let s = TestDb::open().await;
    let sim = CellClass::sim_default();
    let (u, sub, r) = one_submission(&s, 1, "w@x.org").await;
    let actor = AuditActor::user(u.id);
    let early = s.withdraw_submission(sub.id, actor, now_millis()).await.unwrap_err();
    assert!(matches!(&early, StoreError::WrongState { state, .. } if state == "queued"), "{early:?}");
    let now = now_millis();
    let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "l", terms(now)).await.unwrap().unwrap();
    s.finish_trial(r.id, t.id, "l", finished(25.0), None, 3, now + 1).await.unwrap();
    let before = s.leaderboard_version("scooping", &sim, &BoardPhysics::Any).await.unwrap();
    let gone = s.withdraw_submission(sub.id, actor, now + 2).await.unwrap();
    assert_eq!((gone.withdrawn_at, gone.visibility), (Some(now + 2), EntryVisibility::Public));
    assert_ne!(s.leaderboard_version("scooping", &sim, &BoardPhysics::Any).await.unwrap(), before, "a withdrawal changes the board");
    let twice = s.withdraw_submission(sub.id, actor, now + 3).await.unwrap_err();
    assert!(matches!(&twice, StoreError::WrongState { state, .. } if state == "already withdrawn"), "{twice:?}");
    assert_eq!(s.submission(sub.id).await.unwrap().unwrap().withdrawn_at, Some(now + 2), "the first time stands");
    assert!(matches!(s.withdraw_submission(999_999, actor, now).await, Err(StoreError::NotFound(_))));
    // A private entry is stored as such and is never withdrawn (it is on no public board).
    let private = s
        .create_submission(NewSubmission { visibility: EntryVisibility::Private, ..new_submission(u.id, sim.clone()) }, None, now)
        .await
        .unwrap();
    assert_eq!(s.submission(private.id).await.unwrap().unwrap().visibility, EntryVisibility::Private);
    let refused = s.withdraw_submission(private.id, actor, now).await.unwrap_err();
    assert!(matches!(&refused, StoreError::WrongState { .. }), "{refused:?}");
}

#[tokio::test]
async fn results_a_validation_set_version_is_frozen_once() {
    let s = TestDb::open().await;
    assert!(s.validation_set("scooping").await.unwrap().is_none());
    let r = s.create_robot(new_robot("cell", "t"), AuditActor::CLI).await.unwrap();
    for (id, sha) in [("ep-1", "aa"), ("ep-2", "bb")] {
        s.insert_episode(new_episode(id, r.id, sha)).await.unwrap();
    }
    let set = s.freeze_validation_set("scooping", &[("ep-1".into(), "aa".into())]).await.unwrap();
    assert_eq!(set.label(), "scooping-v1");
    let next = s.freeze_validation_set("scooping", &[("ep-2".into(), "bb".into())]).await.unwrap();
    assert_eq!(next.label(), "scooping-v2");
    assert_eq!(s.validation_set("scooping").await.unwrap().unwrap().label(), "scooping-v2", "the newest is current");
}

// --- datasets ---

fn release_row(name: &str, version: &str) -> NewReleaseRow {
    NewReleaseRow {
        name: name.into(),
        version: version.into(),
        license: "CC-BY-4.0".into(),
        card: "{}".into(),
        selection: "{}".into(),
        blob_prefix: format!("datasets/{name}/{version}/x/"),
        created_by: None,
    }
}

fn release_episode(position: i64, e: &Episode, split: portal_protocol::DataSplit) -> ReleaseEpisode {
    ReleaseEpisode::frozen(position, e, split)
}

#[tokio::test]
async fn datasets_the_catalogue_filters_pages_and_shows_researchers_released_episodes_only() {
    use portal_protocol::{EpisodeSource, QaStatus};
    let s = TestDb::open().await;
    let r = s.create_robot(new_robot("cell-a", "t1"), AuditActor::CLI).await.unwrap();
    let operator = user(&s, "op@example.org", Role::Operator).await;
    let mut all = Vec::new();
    for i in 0..12 {
        let mut e = new_episode(&format!("ep-{i:02}"), r.id, &format!("{i:064}"));
        e.material = if i % 3 == 0 { "pasta".into() } else { "beans".into() };
        e.source = if i % 4 == 0 { EpisodeSource::Teleop } else { EpisodeSource::Expert };
        e.operator_id = (i % 4 == 0).then_some(operator.id);
        e.success = Some(i % 2 == 0);
        e.reward_g = Some(i as f64 * 10.0);
        e.steps = 100 + i;
        e.qa_status = if i == 5 { QaStatus::Failed } else { QaStatus::Passed };
        all.push(s.insert_episode(e).await.unwrap().0);
    }
    let f = |g: fn(&mut EpisodeFilter)| {
        let mut filter = EpisodeFilter { limit: 100, ..Default::default() };
        g(&mut filter);
        filter
    };
    let count = |filter: EpisodeFilter| {
        let s = &s;
        async move { s.episodes(filter).await.unwrap().len() }
    };
    assert_eq!(count(f(|f| f.material = Some("pasta".into()))).await, 4);
    assert_eq!(count(f(|f| f.source = Some(EpisodeSource::Teleop))).await, 3);
    assert_eq!(count(f(|f| f.success = Some(true))).await, 6);
    assert_eq!(count(f(|f| (f.reward_min, f.reward_max) = (Some(20.0), Some(50.0)))).await, 4);
    assert_eq!(count(f(|f| (f.steps_min, f.steps_max) = (Some(110), None))).await, 2);
    assert_eq!(count(f(|f| f.qa_status = Some(QaStatus::Failed))).await, 1);
    assert_eq!(count(f(|f| f.robot_name = Some("cell-a".into()))).await, 12);
    assert_eq!(count(f(|f| f.robot_name = Some("cell-b".into()))).await, 0);
    assert_eq!(count(f(|f| f.cell_class = Some("panda-sim".into()))).await, 12);
    assert_eq!(count(f(|f| (f.material, f.success) = (Some("beans".into()), Some(false)))).await, 4);

    // Keyset pages cover the list once, newest first.
    let mut seen = Vec::new();
    let mut after = None;
    loop {
        let page = s.episodes(EpisodeFilter { limit: 5, after: after.clone(), ..Default::default() }).await.unwrap();
        if page.is_empty() {
            break;
        }
        after = page.last().map(|e| (e.created_at, e.id.clone()));
        seen.extend(page.into_iter().map(|e| e.id.clone()));
    }
    let mut want: Vec<_> = all.iter().map(|e| (e.created_at, e.id.clone())).collect();
    want.sort_by(|a, b| b.cmp(a));
    assert_eq!(seen, want.into_iter().map(|w| w.1).collect::<Vec<_>>());

    // A researcher sees nothing until a release is published; an operator sees their takes.
    assert_eq!(
        count(EpisodeFilter { visibility: EpisodeVisibility::Released { operator: None }, limit: 100, ..Default::default() }).await,
        0
    );
    assert_eq!(
        count(EpisodeFilter { visibility: EpisodeVisibility::Released { operator: Some(operator.id) }, limit: 100, ..Default::default() })
            .await,
        3
    );
    let rel = s.create_release(release_row("toto", "1.0.0")).await.unwrap();
    let publication = Publication {
        episodes: vec![
            release_episode(0, &all[1], portal_protocol::DataSplit::Train),
            release_episode(1, &all[2], portal_protocol::DataSplit::Validation),
        ],
        files: vec![],
        stats: "[]".into(),
        changelog: "{}".into(),
    };
    assert_eq!(
        count(EpisodeFilter { visibility: EpisodeVisibility::Released { operator: None }, limit: 100, ..Default::default() }).await,
        0,
        "building is not released"
    );
    s.publish_release(rel.id, publication).await.unwrap();
    assert_eq!(
        count(EpisodeFilter { visibility: EpisodeVisibility::Released { operator: None }, limit: 100, ..Default::default() }).await,
        2
    );
    assert_eq!(count(EpisodeFilter { release_id: Some(rel.id), limit: 100, ..Default::default() }).await, 2);
    assert!(s.episode_released(&all[1].id).await.unwrap() && !s.episode_released(&all[3].id).await.unwrap());
}

#[tokio::test]
async fn datasets_a_release_is_published_once_and_keeps_its_episodes_when_the_catalogue_loses_one() {
    use portal_protocol::{DataSplit, ReleaseState};
    let s = TestDb::open().await;
    let r = s.create_robot(new_robot("cell", "t"), AuditActor::CLI).await.unwrap();
    let a = s.insert_episode(new_episode("ep-a", r.id, "aa")).await.unwrap().0;
    let b = s.insert_episode(new_episode("ep-b", r.id, "bb")).await.unwrap().0;
    let admin = user(&s, "builder@x.org", Role::Admin).await;
    let rel = s.create_release(NewReleaseRow { created_by: Some(admin.id), ..release_row("toto", "1.0.0") }).await.unwrap();
    assert_eq!(rel.state, ReleaseState::Building);
    let audit = &s.audit_log(1).await.unwrap()[0];
    assert_eq!((audit.action.as_str(), audit.target.as_str(), audit.actor_id), ("release.build", "release toto 1.0.0", Some(admin.id)));
    assert!(matches!(s.create_release(release_row("toto", "1.0.0")).await, Err(StoreError::ReleaseExists { .. })), "building counts");
    assert_eq!(s.audit_log(10).await.unwrap().iter().filter(|e| e.action == "release.build").count(), 1, "a refused build is not audited");
    assert!(s.release_progress(rel.id, "copying", 1, 2).await.unwrap());
    let publication = Publication {
        episodes: vec![release_episode(0, &a, DataSplit::Train), release_episode(1, &b, DataSplit::Validation)],
        files: vec![ReleaseFile { path: "mcap/ep-a.mcap".into(), bytes: 10, sha256: "aa".into(), blob_key: "k".into() }],
        stats: "[]".into(),
        changelog: "{}".into(),
    };
    let published = s.publish_release(rel.id, publication.clone()).await.unwrap();
    assert_eq!((published.state, published.episodes, published.bytes), (ReleaseState::Published, 2, 10));
    assert!(matches!(s.publish_release(rel.id, publication).await, Err(StoreError::WrongState { .. })));
    assert!(!s.release_progress(rel.id, "late", 2, 2).await.unwrap(), "a published release takes no progress");
    assert!(!s.fail_release(rel.id, "a late reaper").await.unwrap(), "a published release cannot fail");
    assert_eq!(s.release_by_id(rel.id).await.unwrap().unwrap().state, ReleaseState::Published);
    assert!(matches!(s.create_release(release_row("toto", "1.0.0")).await, Err(StoreError::ReleaseExists { .. })));
    // A release's validation split is the researchers'; the offline metric's set is frozen apart.
    assert_eq!(s.validation_set("scooping").await.unwrap(), None, "publication freezes no offline-metric set");
    s.freeze_validation_set("scooping", &[(b.id.clone(), b.sha256.clone())]).await.unwrap();

    // The catalogue may lose an episode (not one a validation set uses); the release keeps it.
    assert!(matches!(s.delete_episode(&b.id, AuditActor::CLI).await, Err(StoreError::EpisodeInUse { .. })));
    s.delete_episode(&a.id, AuditActor::CLI).await.unwrap();
    assert_eq!(s.audit_log(1).await.unwrap()[0].action, "episode.delete", "audited");
    assert!(s.episode(&a.id).await.unwrap().is_none());
    let frozen = s.release_episodes(rel.id).await.unwrap();
    assert_eq!(frozen.iter().map(|e| e.episode_id.as_str()).collect::<Vec<_>>(), ["ep-a", "ep-b"]);
    assert_eq!(s.release_files(rel.id).await.unwrap().len(), 1);

    // A failed build frees its name and version and is never listed as published.
    let broken = s.create_release(release_row("toto", "1.1.0")).await.unwrap();
    assert!(s.fail_release(broken.id, "disk full").await.unwrap());
    assert!(!s.fail_release(broken.id, "again").await.unwrap(), "failed once");
    assert_eq!(s.release_by_id(broken.id).await.unwrap().unwrap().state, ReleaseState::Failed);
    assert!(s.release("toto", "1.1.0").await.unwrap().is_none());
    assert_eq!(s.releases(false).await.unwrap().len(), 1);
    assert_eq!(s.releases(true).await.unwrap().len(), 2);
    let again = s.create_release(release_row("toto", "1.1.0")).await.unwrap();
    assert_eq!(s.stale_builds(again.heartbeat_at + 1).await.unwrap().iter().map(|r| r.id).collect::<Vec<_>>(), [again.id]);
    assert!(s.stale_builds(again.heartbeat_at).await.unwrap().is_empty());
}

#[tokio::test]
async fn canaries_one_block_per_robot_leased_to_it_only_judged_once_marking_what_ran_since_the_last_good_one() {
    use portal_protocol::api::{CanaryMethod, CanaryReason, CanaryState, Reverify};
    let s = TestDb::open().await;
    let (u, sub, r) = one_submission(&s, 4, "c@x.org").await;
    let other = s.create_robot(new_robot("other", "t2"), AuditActor::CLI).await.unwrap();
    let block = |robot: &Robot, reason| NewCanary {
        robot_id: robot.id,
        user_id: u.id,
        reason,
        task: "scooping".into(),
        cell_class: CellClass::sim_default(),
        policy: CanaryPolicy::Builtin("expert".into()),
        positions: vec![0, 2],
        name: format!("canary: {}", robot.name),
    };
    // Times in the past: a hold cleared now comes after them.
    let mut now = now_millis() - 60_000;
    let verdict = |state| CanaryVerdict {
        state,
        method: Some(CanaryMethod::Exact),
        trials: 2,
        successes: 2,
        mean_reward_g: Some(30.0),
        detail: "d".into(),
    };
    // Runs a block to its end on `robot` and judges it `state`.
    let run_block = async |reason, state, now: &mut i64| {
        let c = s.start_canary(block(&r, reason), *now).await.unwrap().expect("scheduled");
        assert!(s.start_canary(block(&r, CanaryReason::Admin), *now).await.unwrap().is_none(), "one running block per robot");
        // Another robot of the class is never leased this robot's block.
        assert!(
            s.lease_trial(other.id, &other.cell_class, &[Task::Scooping], "o", terms(*now))
                .await
                .unwrap()
                .is_none_or(|t| t.submission_id != c.submission_id)
        );
        let _ = s.set_robot_hold(None, other.id, Some(Hold::Quarantined), "keep it out of the way").await;
        for i in 0..2 {
            *now += 10;
            let lease = format!("c{}-{i}", c.id);
            let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], &lease, terms(*now)).await.unwrap().unwrap();
            assert_eq!(t.submission_id, c.submission_id, "the block goes before everything else queued for its robot");
            s.finish_trial(r.id, t.id, &lease, finished(30.0), None, 3, *now).await.unwrap();
        }
        assert_eq!(s.ended_canaries(10).await.unwrap().iter().map(|e| e.id).collect::<Vec<_>>(), [c.id]);
        *now += 10;
        assert!(s.judge_canary(c.id, &verdict(state), *now).await.unwrap().is_some());
        assert_eq!(s.judge_canary(c.id, &verdict(CanaryState::Passed), *now).await.unwrap(), None, "judged once");
        c
    };
    let first = run_block(CanaryReason::First, CanaryState::Passed, &mut now).await;
    assert_eq!(s.canaries(r.id, 10).await.unwrap()[0].state, CanaryState::Passed);
    // Two trials of the researcher's entry, then a failing block: both are marked, the robot
    // quarantined.
    let mut ran = Vec::new();
    for i in 0..2 {
        now += 10;
        let lease = format!("r{i}");
        let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], &lease, terms(now)).await.unwrap().unwrap();
        assert_eq!(t.submission_id, sub.id);
        s.finish_trial(r.id, t.id, &lease, finished(25.0), None, 3, now).await.unwrap();
        ran.push(t.id);
    }
    let inputs = s.canary_inputs(r.id).await.unwrap();
    assert_eq!((inputs.last.map(|c| c.id), inputs.trials_since), (Some(first.id), 2));
    // The failing block ends and the robot leases another trial before the verdict: that one,
    // finished after the verdict, is marked when it finishes.
    let failed = s.start_canary(block(&r, CanaryReason::Trials), now).await.unwrap().expect("scheduled");
    for i in 0..2 {
        now += 10;
        let lease = format!("c{}-{i}", failed.id);
        let t = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], &lease, terms(now)).await.unwrap().unwrap();
        s.finish_trial(r.id, t.id, &lease, finished(30.0), None, 3, now).await.unwrap();
    }
    now += 10;
    let in_flight = s.lease_trial(r.id, &r.cell_class, &[Task::Scooping], "late", terms(now)).await.unwrap().unwrap();
    assert_eq!(in_flight.submission_id, sub.id);
    now += 10;
    assert_eq!(s.judge_canary(failed.id, &verdict(CanaryState::Failed), now).await.unwrap(), Some(2));
    now += 10;
    s.finish_trial(r.id, in_flight.id, "late", finished(25.0), None, 3, now).await.unwrap();
    ran.push(in_flight.id);
    let judged = s.canaries(r.id, 1).await.unwrap().remove(0);
    assert_eq!((judged.id, judged.state, judged.marked, judged.method()), (failed.id, CanaryState::Failed, 3, Some(CanaryMethod::Exact)));
    assert_eq!(s.robot(r.id).await.unwrap().unwrap().hold(), Some(Hold::Quarantined));
    assert_eq!(s.reverify_trials(r.id).await.unwrap().iter().map(|t| t.id).collect::<Vec<_>>(), ran);
    let block_trials = s.trials(failed.submission_id).await.unwrap();
    assert!(block_trials.iter().all(|t| t.reverify().is_none()), "a block's own trials are never marked");
    // Clearing one keeps its result; re-queueing the others clears their marks.
    assert_eq!(s.clear_reverify(r.id, Some(&[ran[0]]), AuditActor::user(u.id)).await.unwrap(), 1);
    assert_eq!(s.trial(ran[0]).await.unwrap().unwrap().reverify(), Some(Reverify::Cleared));
    for &id in &ran[1..] {
        let again = s.requeue_trial(id, AuditActor::user(u.id)).await.unwrap();
        assert_eq!((again.state, again.reverify()), (TrialState::Queued, None));
    }
    assert!(s.reverify_trials(r.id).await.unwrap().is_empty());
    assert_eq!(s.clear_reverify(r.id, None, AuditActor::user(u.id)).await.unwrap(), 0);
    // Back in service: the return is what makes the next block due.
    s.set_robot_hold(Some(AuditActor::user(u.id)), r.id, None, "fixed").await.unwrap();
    let inputs = s.canary_inputs(r.id).await.unwrap();
    assert!(inputs.returned_at.is_some_and(|at| at > failed.created_at), "{inputs:?}");
    assert_eq!(s.latest_canaries().await.unwrap().iter().map(|c| c.id).collect::<Vec<_>>(), [failed.id]);
    // Blocks are on no board and no baseline.
    assert!(s.baselines("scooping", &CellClass::sim_default()).await.unwrap().is_empty());
}

#[tokio::test]
async fn episodes_an_operator_deletes_only_their_newest_take_soon_after_and_it_is_kept_aside() {
    use portal_protocol::{DataSplit, EpisodeSource};
    let s = TestDb::open().await;
    let r = s.create_robot(new_robot("cell", "t"), AuditActor::CLI).await.unwrap();
    let op = user(&s, "op@x.org", Role::Operator).await;
    let other = user(&s, "other@x.org", Role::Operator).await;
    let take = |id: &str| NewEpisode { source: EpisodeSource::Teleop, operator_id: Some(op.id), ..new_episode(id, r.id, id) };
    let a = s.insert_episode(take("take-a")).await.unwrap().0;
    let b = s.insert_episode(take("take-b")).await.unwrap().0;
    let expert = s.insert_episode(new_episode("expert", r.id, "ee")).await.unwrap().0;
    let now = portal_store::now_millis();

    // Not theirs to know of: another operator's take, or no take at all.
    for (id, who) in [(&b.id, other.id), (&expert.id, op.id), (&"nope".to_owned(), op.id)] {
        assert!(matches!(s.discard_take(id, who, 0, now).await, Err(StoreError::NotFound(_))), "{id} by {who}");
    }
    // Kept: an older take, or the newest saved before the window.
    let kept = |r: StoreResult<Episode>| match r {
        Err(StoreError::TakeKept { why }) => why,
        other => panic!("{other:?}"),
    };
    assert!(kept(s.discard_take(&a.id, op.id, 0, now).await).contains("newest"));
    assert!(kept(s.discard_take(&b.id, op.id, b.created_at + 1, now).await).contains("too long ago"));
    assert!(s.episode(&b.id).await.unwrap().is_some(), "a refusal changes nothing");

    // The newest, in time: out of the catalogue, audited, its blob key left to the caller.
    let gone = s.discard_take(&b.id, op.id, b.created_at, now).await.unwrap();
    assert_eq!(gone.blob_key, b.blob_key);
    assert!(s.episode(&b.id).await.unwrap().is_none());
    let audit = &s.audit_log(1).await.unwrap()[0];
    assert_eq!((audit.action.as_str(), audit.target.as_str(), audit.actor_id), ("episode.discard", "episode take-b", Some(op.id)));
    assert!(matches!(s.discard_take(&b.id, op.id, 0, now).await, Err(StoreError::NotFound(_))), "once");

    // The take before it is now the newest, but a release holds it.
    let rel = s.create_release(release_row("toto", "1.0.0")).await.unwrap();
    let publication =
        Publication { episodes: vec![release_episode(0, &a, DataSplit::Train)], files: vec![], stats: "[]".into(), changelog: "{}".into() };
    s.publish_release(rel.id, publication).await.unwrap();
    assert!(kept(s.discard_take(&a.id, op.id, 0, now).await).contains("release"));
    assert!(s.episode(&a.id).await.unwrap().is_some());
}

#[tokio::test]
async fn episodes_carry_a_review_state_that_filters_the_catalogue_and_changes_are_audited() {
    use portal_protocol::ReviewState;
    let s = TestDb::open().await;
    let r = s.create_robot(new_robot("cell", "t"), AuditActor::CLI).await.unwrap();
    let admin = user(&s, "admin@x.org", Role::Admin).await;
    let flagged = NewEpisode {
        review: ReviewState::NeedsReview,
        review_detail: "idle for most of the take".into(),
        quality: r#"{"idle_share":0.8}"#.into(),
        ..new_episode("flagged", r.id, "f")
    };
    let e = s.insert_episode(flagged).await.unwrap().0;
    assert_eq!((e.review, e.quality.as_str(), e.reviewed_by), (ReviewState::NeedsReview, r#"{"idle_share":0.8}"#, None));
    s.insert_episode(new_episode("fine", r.id, "g")).await.unwrap();
    let ids = |review| {
        let s = &s;
        async move {
            let f = EpisodeFilter { review, limit: 100, ..Default::default() };
            s.episodes(f).await.unwrap().into_iter().map(|e| e.id.clone()).collect::<Vec<_>>()
        }
    };
    assert_eq!(ids(Some(ReviewState::NeedsReview)).await, ["flagged"]);
    assert_eq!(ids(Some(ReviewState::Accepted)).await, ["fine"]);

    let now = portal_store::now_millis();
    let after = s.review_episode("flagged", ReviewState::Rejected, "the scoop missed the bowl", admin.id, now).await.unwrap();
    assert_eq!((after.review, after.review_detail.as_str()), (ReviewState::Rejected, "the scoop missed the bowl"));
    assert_eq!((after.reviewed_by, after.reviewed_at), (Some(admin.id), Some(now)));
    let audit = &s.audit_log(1).await.unwrap()[0];
    assert_eq!((audit.action.as_str(), audit.target.as_str(), audit.actor_id), ("episode.review", "episode flagged", Some(admin.id)));
    assert!(audit.detail.starts_with("needs review → rejected"), "{}", audit.detail);
    // The same decision again is no new event.
    s.review_episode("flagged", ReviewState::Rejected, "the scoop missed the bowl", admin.id, now + 5).await.unwrap();
    assert_eq!(s.audit_log(10).await.unwrap().iter().filter(|a| a.action == "episode.review").count(), 1);
    assert!(ids(Some(ReviewState::NeedsReview)).await.is_empty());
    assert!(matches!(s.review_episode("nope", ReviewState::Accepted, "", admin.id, now).await, Err(StoreError::NotFound(_))));
}

#[tokio::test]
async fn a_console_sessions_first_take_fixes_what_it_collects() {
    let s = TestDb::open().await;
    let r = s.create_robot(new_robot("cell", "t"), AuditActor::CLI).await.unwrap();
    s.set_robot_mode(AuditActor::CLI, r.id, portal_protocol::RobotMode::Teleop, "t").await.unwrap();
    let op = user(&s, "op@x.org", Role::Operator).await;
    let now = portal_store::now_millis();
    let session = s.open_teleop_session("s1", r.id, op.id, false, now, 10_000).await.unwrap();
    assert_eq!(session.collection, None);
    assert_eq!(s.claim_session_collection("s1", "scooping at 30 Hz").await.unwrap(), "scooping at 30 Hz");
    // Later takes find what the first one fixed, whatever they say.
    assert_eq!(s.claim_session_collection("s1", "pouring at 10 Hz").await.unwrap(), "scooping at 30 Hz");
    assert_eq!(s.teleop_session("s1").await.unwrap().unwrap().collection.as_deref(), Some("scooping at 30 Hz"));
    assert!(matches!(s.claim_session_collection("nope", "x").await, Err(StoreError::NotFound(_))));
}
