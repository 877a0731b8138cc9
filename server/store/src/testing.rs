//! Test databases, for this crate's contract suite and the portal's end-to-end tests alike
//! (feature `testing`).

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use sqlx::Connection;

use crate::DatabaseConfig;

/// The database a test runs against: a fresh PostgreSQL database when
/// `PORTAL_TEST_DATABASE_URL` is set (dropped when this is dropped, pass or fail), otherwise a
/// SQLite file in the test's directory.
pub struct TestDatabase {
    pub config: DatabaseConfig,
    /// (server URL, database name) to drop.
    created: Option<(String, String)>,
}

impl TestDatabase {
    pub async fn new(dir: &Path) -> TestDatabase {
        match std::env::var("PORTAL_TEST_DATABASE_URL") {
            Ok(base) if !base.is_empty() => {
                static N: AtomicU64 = AtomicU64::new(0);
                let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
                let name = format!("portal_test_{}_{}_{nanos}", std::process::id(), N.fetch_add(1, Ordering::Relaxed));
                admin_sql(&base, &format!("CREATE DATABASE \"{name}\"")).await;
                let mut url = url::Url::parse(&base).expect("PORTAL_TEST_DATABASE_URL is a URL");
                url.set_path(&format!("/{name}"));
                TestDatabase { config: DatabaseConfig::Postgres { url: url.to_string() }, created: Some((base, name)) }
            }
            _ => TestDatabase { config: DatabaseConfig::Sqlite { path: dir.join("portal.db") }, created: None },
        }
    }

    pub fn is_postgres(&self) -> bool {
        self.created.is_some()
    }
}

async fn admin_sql(base: &str, text: &str) {
    let mut conn = sqlx::PgConnection::connect(base).await.expect("connecting to PORTAL_TEST_DATABASE_URL");
    sqlx::query(sqlx::AssertSqlSafe(text.to_owned())).execute(&mut conn).await.unwrap_or_else(|e| panic!("{text}: {e}"));
}

impl Drop for TestDatabase {
    fn drop(&mut self) {
        if let Some((base, name)) = self.created.take() {
            // Drop cannot await: a thread with a runtime of its own. FORCE ends the connections
            // a server that was not stopped still holds.
            let _ = std::thread::spawn(move || {
                let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("a runtime");
                rt.block_on(admin_sql(&base, &format!("DROP DATABASE IF EXISTS \"{name}\" WITH (FORCE)")));
            })
            .join();
        }
    }
}

/// A queued submission of the default simulated class for `task`, as unit tests of rules
/// over rows need one.
pub fn submission(id: i64, task: &str) -> crate::Submission {
    crate::Submission {
        id,
        user_id: 1,
        task: task.into(),
        cell_class: portal_protocol::CellClass::sim_default(),
        name: format!("submission {id}"),
        method: String::new(),
        representation: String::new(),
        description: String::new(),
        paper_url: String::new(),
        code_url: String::new(),
        anonymous: false,
        baseline: None,
        state: portal_protocol::SubmissionState::Queued,
        priority: 0,
        package_key: None,
        package_sha256: String::new(),
        package_bytes: 0,
        manifest: "{}".into(),
        inference_ms: None,
        error: String::new(),
        created_at: 0,
        started_at: None,
        finished_at: None,
        offline_mse: None,
        offline_episodes: None,
        offline_queries: None,
        offline_set: None,
        visibility: portal_protocol::EntryVisibility::Public,
        withdrawn_at: None,
        physics: None,
        rerun_of: None,
        rerun_verdict_text: None,
        rerun_detail: String::new(),
        canary_robot_id: None,
        reevaluation_of: None,
        max_sessions: None,
        paused_text: None,
        paused_detail: String::new(),
        agent_via: None,
    }
}

/// An idle simulated robot for `task` in evaluation mode, connected and seen at `now`.
pub fn robot(id: i64, task: &str, now: i64) -> crate::Robot {
    crate::Robot {
        id,
        name: format!("cell-{id}"),
        robot_type: "panda".into(),
        sim: true,
        cell_class: portal_protocol::CellClass::sim_default(),
        tasks: task.into(),
        cameras: "front".into(),
        token_prefix: String::new(),
        hold: None,
        mode: portal_protocol::RobotMode::Evaluation,
        connection_id: Some(format!("connection-{id}")),
        busy: false,
        last_seen_at: Some(now),
        agent: String::new(),
        created_at: 0,
        connected_via: None,
    }
}

/// A catalogued, QA-passed expert demonstration `id` of `task` at training conditions.
pub fn episode(id: &str, task: &str) -> crate::Episode {
    crate::Episode {
        recording: crate::NewEpisode {
            id: id.into(),
            robot_id: 1,
            task: task.into(),
            source: portal_protocol::EpisodeSource::Expert,
            actor: "scripted-expert".into(),
            target: String::new(),
            material: String::new(),
            location: String::new(),
            seed: None,
            reward_g: None,
            success: None,
            duration_ms: 0,
            steps: 0,
            frames: 0,
            bytes: 0,
            sha256: format!("sha-of-{id}"),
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
        },
        created_at: 0,
        reviewed_by: None,
        reviewed_at: None,
    }
}

/// A queued trial `id` of submission `submission_id` at grid `position` (seed 100 + position).
pub fn trial(id: i64, submission_id: i64, position: i64) -> crate::Trial {
    crate::Trial {
        id,
        submission_id,
        position,
        state: portal_protocol::TrialState::Queued,
        robot_id: None,
        lease_id: None,
        lease_expires_at: None,
        attempts: 0,
        reward_g: None,
        success: None,
        duration_ms: None,
        inference_ms: None,
        episode_id: None,
        error: String::new(),
        cause: None,
        started_at: None,
        finished_at: None,
        split: "train".into(),
        task: "scooping".into(),
        target: "white-square-bowl".into(),
        material: "beans".into(),
        location: "front-left".into(),
        seed: 100 + position,
        video: None,
        reverify_text: None,
    }
}
