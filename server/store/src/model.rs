//! Rows as the rest of the portal sees them. Timestamps are Unix milliseconds, UTC.

use portal_protocol::{
    CellClass, DataSplit, EntryVisibility, EpisodeSource, PauseReason, QaStatus, ReleaseState, ReviewState, Role, SubmissionState,
    TrialState,
};
use serde::Serialize;

pub fn now_millis() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct User {
    pub id: i64,
    pub email: String,
    pub display_name: String,
    #[sqlx(try_from = "String")]
    pub role: Role,
    pub disabled: bool,
    pub created_at: i64,
}

#[derive(Debug, Clone)]
pub struct NewUser {
    /// Already normalised (trimmed, lower-case) and validated by the caller.
    pub email: String,
    pub display_name: String,
    /// A PHC-format argon2id hash.
    pub password_hash: String,
    pub role: Role,
}

/// A user together with the password hash, for login only.
#[derive(Debug, Clone)]
pub struct Credentials {
    pub user: User,
    pub password_hash: String,
}

/// Who performed an audited action: a signed-in admin, or `None` for the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AuditActor(pub Option<i64>);

impl AuditActor {
    pub const CLI: AuditActor = AuditActor(None);
    pub fn user(id: i64) -> Self {
        AuditActor(Some(id))
    }
}

#[derive(Debug, Clone)]
pub struct NewSession {
    /// SHA-256 (hex) of the cookie value; the cookie itself is never stored.
    pub token_hash: String,
    pub user_id: i64,
    pub csrf_token: String,
    pub created_at: i64,
    pub expires_at: i64,
}

#[derive(Debug, Clone)]
pub struct Session {
    pub user: User,
    pub csrf_token: String,
    pub expires_at: i64,
}

#[derive(Debug, Clone)]
pub struct NewApiToken {
    pub user_id: i64,
    pub name: String,
    /// SHA-256 (hex) of the secret.
    pub token_hash: String,
    /// The first characters of the secret, shown in lists so users can tell tokens apart.
    pub prefix: String,
    pub created_at: i64,
    pub expires_at: Option<i64>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct ApiToken {
    pub id: i64,
    pub user_id: i64,
    pub name: String,
    pub prefix: String,
    pub created_at: i64,
    pub expires_at: Option<i64>,
    pub last_used_at: Option<i64>,
    pub revoked_at: Option<i64>,
}

impl ApiToken {
    pub fn is_live(&self, now: i64) -> bool {
        self.revoked_at.is_none() && self.expires_at.is_none_or(|t| t > now)
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct AuditEntry {
    pub id: i64,
    pub actor_id: Option<i64>,
    /// The actor's email at read time; `None` for command-line actions.
    pub actor_email: Option<String>,
    pub action: String,
    pub target: String,
    pub detail: String,
    pub created_at: i64,
}

pub use portal_protocol::{Hold, RobotMode, TeleopSessionState};

#[derive(Debug, Clone)]
pub struct NewRobot {
    pub name: String,
    pub robot_type: String,
    pub sim: bool,
    /// Derived from the type and `sim` ([`CellClass::of`]); a worker must announce the same.
    pub cell_class: CellClass,
    pub tasks: Vec<portal_protocol::Task>,
    /// SHA-256 (hex) of the robot token.
    pub token_hash: String,
    pub token_prefix: String,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct Robot {
    pub id: i64,
    pub name: String,
    pub robot_type: String,
    pub sim: bool,
    #[sqlx(try_from = "String")]
    pub cell_class: CellClass,
    /// Comma-separated, as stored; see [`Robot::task_list`].
    pub tasks: String,
    pub cameras: String,
    pub token_prefix: String,
    pub hold: Option<String>,
    #[sqlx(try_from = "String")]
    pub mode: RobotMode,
    pub connection_id: Option<String>,
    pub busy: bool,
    pub last_seen_at: Option<i64>,
    pub agent: String,
    pub created_at: i64,
    /// The base URL of the portal server holding the current connection (how other servers
    /// of the same database reach it to relay a console).
    pub connected_via: Option<String>,
}

impl Robot {
    /// How the audit log names a robot.
    pub fn audit_target(&self) -> String {
        format!("robot #{} {}", self.id, self.name)
    }

    /// The tasks it is registered for (stored comma-separated; names no longer known are
    /// skipped).
    pub fn task_list(&self) -> Vec<portal_protocol::Task> {
        self.tasks.split(',').filter_map(|t| t.parse().ok()).collect()
    }

    pub fn runs(&self, task: portal_protocol::Task) -> bool {
        self.task_list().contains(&task)
    }

    pub fn camera_list(&self) -> Vec<String> {
        self.cameras.split(',').filter(|t| !t.is_empty()).map(str::to_owned).collect()
    }

    pub fn hold(&self) -> Option<Hold> {
        self.hold.as_deref().and_then(|h| h.parse().ok())
    }

    /// A connection counts as live only while heartbeats keep arriving within `stale_after_ms`,
    /// so a server that died without closing its sockets does not leave robots "online".
    pub fn is_connected(&self, now: i64, stale_after_ms: i64) -> bool {
        self.connection_id.is_some() && self.last_seen_at.is_some_and(|t| now - t <= stale_after_ms)
    }

    pub fn status(&self, now: i64, stale_after_ms: i64) -> portal_protocol::api::RobotStatus {
        use portal_protocol::api::RobotStatus as S;
        if self.hold() == Some(Hold::Quarantined) {
            return S::Quarantined;
        }
        match (self.mode, self.is_connected(now, stale_after_ms), self.busy) {
            (RobotMode::Maintenance, _, _) => S::Maintenance,
            (_, false, _) => S::Offline,
            (RobotMode::Teleop, true, _) => S::Teleop,
            (RobotMode::Evaluation, true, true) => S::Busy,
            (RobotMode::Evaluation, true, false) => S::Idle,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct RobotEvent {
    pub id: i64,
    pub robot_id: i64,
    pub kind: String,
    pub detail: String,
    pub created_at: i64,
}

/// A recording to catalogue; its file is already in the blob store under `blob_key`. A
/// catalogued [`Episode`] is this plus when it was catalogued.
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct NewEpisode {
    pub id: String,
    pub robot_id: i64,
    pub task: String,
    #[sqlx(try_from = "String")]
    pub source: EpisodeSource,
    pub actor: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub seed: Option<i64>,
    pub reward_g: Option<f64>,
    pub success: Option<bool>,
    pub duration_ms: i64,
    pub steps: i64,
    pub frames: i64,
    pub bytes: i64,
    pub sha256: String,
    pub blob_key: String,
    #[sqlx(try_from = "String")]
    pub qa_status: QaStatus,
    pub qa_detail: String,
    pub metadata: String,
    /// The MP4 derived from the recording, already in the blob store, and its description
    /// (`portal_media::VideoInfo` as JSON).
    pub video_key: Option<String>,
    pub video: Option<String>,
    /// The operator who drove a teleoperated episode (from its console session).
    pub operator_id: Option<i64>,
    pub notes: String,
    /// Wear it cost the cell, counted from the recording: time in motion and gripper cycles.
    pub motion_ms: i64,
    pub gripper_cycles: i64,
    /// Whether a release may take it (set on ingest from QA and `quality`), and why.
    #[sqlx(try_from = "String")]
    pub review: ReviewState,
    pub review_detail: String,
    /// `portal_protocol::EpisodeQuality` as JSON.
    pub quality: String,
}

/// One catalogued episode recording: its fields read through to the [`NewEpisode`] it was
/// catalogued from.
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct Episode {
    #[sqlx(flatten)]
    #[serde(flatten)]
    pub recording: NewEpisode,
    pub created_at: i64,
    /// Who last changed the review state by hand, and when (`None`: as ingest set it).
    pub reviewed_by: Option<i64>,
    pub reviewed_at: Option<i64>,
}

impl std::ops::Deref for Episode {
    type Target = NewEpisode;
    fn deref(&self) -> &NewEpisode {
        &self.recording
    }
}

/// Whose view an episode list is in (SPEC §6: released data is public, the rest is not).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum EpisodeVisibility {
    /// Every episode (admins).
    #[default]
    All,
    /// Episodes of published releases, and the takes `operator` drove (`None`: a visitor or a
    /// researcher, who drove none).
    Released { operator: Option<i64> },
}

/// Which episodes to list, newest first (`created_at`, then id, both descending). Every
/// field narrows the list; `None` does not filter.
#[derive(Debug, Clone, Default)]
pub struct EpisodeFilter {
    pub task: Option<String>,
    pub cell_class: Option<String>,
    pub robot_id: Option<i64>,
    pub robot_name: Option<String>,
    pub target: Option<String>,
    pub material: Option<String>,
    pub location: Option<String>,
    /// Collection method.
    pub source: Option<EpisodeSource>,
    /// Operators' takes only (teleoperated and policy-assisted).
    pub takes_only: bool,
    pub success: Option<bool>,
    pub reward_min: Option<f64>,
    pub reward_max: Option<f64>,
    pub steps_min: Option<i64>,
    pub steps_max: Option<i64>,
    pub actor: Option<String>,
    pub qa_status: Option<QaStatus>,
    pub review: Option<ReviewState>,
    /// Catalogued at or after / before these Unix milliseconds.
    pub created_from: Option<i64>,
    pub created_before: Option<i64>,
    pub operator_id: Option<i64>,
    /// Only the takes of operators this user reviews.
    pub reviewer_id: Option<i64>,
    /// Only episodes of this (published) release.
    pub release_id: Option<i64>,
    /// Whose view the list is in.
    pub visibility: EpisodeVisibility,
    /// Keyset pagination: only episodes after this `(created_at, id)` in the list's order.
    pub after: Option<(i64, String)>,
    pub limit: i64,
}

/// One cell of a task's fixed evaluation grid.
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct TrialCondition {
    pub id: i64,
    pub task: String,
    pub position: i64,
    pub split: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub seed: i64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct NewCondition {
    pub position: i64,
    pub split: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub seed: i64,
}

#[derive(Debug, Clone)]
pub struct NewSubmission {
    pub user_id: i64,
    pub task: String,
    /// Its board must be open ([`crate::StoreError::BoardClosed`] otherwise).
    pub cell_class: CellClass,
    pub name: String,
    pub method: String,
    pub representation: String,
    pub description: String,
    pub paper_url: String,
    pub code_url: String,
    pub anonymous: bool,
    pub visibility: EntryVisibility,
    pub baseline: Option<String>,
    pub package_key: Option<String>,
    pub package_sha256: String,
    pub package_bytes: i64,
    pub manifest: String,
    pub inference_ms: Option<f64>,
    /// An exact re-run of this finished submission: on no board, compared with it.
    pub rerun_of: Option<i64>,
    /// At most this many trials at once (a remote policy's `max_sessions`).
    pub max_sessions: Option<i64>,
    /// A remote policy's API key, sealed by the portal; stored with the submission in one
    /// transaction and deleted when it ends.
    pub secret: Option<SealedSecret>,
    /// Queued but paused from the start (a policy whose agent has not connected yet).
    pub paused: Option<PauseReason>,
}

/// A secret as the store keeps it: sealed by the portal (`secrets.rs`), never in the clear.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct SealedSecret {
    /// Hex.
    pub nonce: String,
    /// Hex: the ciphertext and its tag.
    pub sealed: String,
}

/// The queue as the admin dashboard shows it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QueueOverview {
    /// Trials waiting for a cell, of active submissions.
    pub queued: i64,
    pub running: i64,
    /// When the oldest submission with a waiting trial arrived.
    pub oldest_queued_since: Option<i64>,
    /// Trials the policy failed, and robot faults, since the overview's `since`.
    pub policy_failures: i64,
    pub robot_faults: i64,
}

/// Which submissions a page of the admin queue lists.
#[derive(Debug, Clone, Default)]
pub struct SubmissionFilter {
    /// Queued, running or validating only.
    pub active: bool,
    pub task: Option<String>,
    pub user_id: Option<i64>,
    /// Ids below this one (the previous page's last).
    pub before: Option<i64>,
    pub limit: i64,
}

/// Limits on a user's submissions; `None` for admins.
#[derive(Debug, Clone, Copy)]
pub struct Quota {
    pub per_day: i64,
    pub concurrent: i64,
}

/// What counts against a [`Quota`] now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QuotaUsage {
    /// Submissions created in the last 24 hours.
    pub today: i64,
    /// The oldest of those: one more is allowed [`crate::QUOTA_WINDOW_MS`] after it.
    pub oldest_today: Option<i64>,
    /// Submissions queued or running.
    pub active: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct Submission {
    pub id: i64,
    pub user_id: i64,
    pub task: String,
    #[sqlx(try_from = "String")]
    pub cell_class: CellClass,
    pub name: String,
    pub method: String,
    pub representation: String,
    pub description: String,
    pub paper_url: String,
    pub code_url: String,
    pub anonymous: bool,
    pub baseline: Option<String>,
    #[sqlx(try_from = "String")]
    pub state: SubmissionState,
    pub priority: i64,
    pub package_key: Option<String>,
    pub package_sha256: String,
    pub package_bytes: i64,
    pub manifest: String,
    pub inference_ms: Option<f64>,
    pub error: String,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    /// Mean squared joint-action error against held-out demonstrations (rad²), and on how
    /// many demonstrations and policy queries it was measured.
    pub offline_mse: Option<f64>,
    pub offline_episodes: Option<i64>,
    pub offline_queries: Option<i64>,
    /// The validation set it was measured on, e.g. `scooping-v1`.
    pub offline_set: Option<String>,
    #[sqlx(try_from = "String")]
    pub visibility: EntryVisibility,
    /// When its owner took the public entry off the board (kept for audit).
    pub withdrawn_at: Option<i64>,
    /// The physics fingerprint its counted trials ran under, set when it finishes:
    /// [`MIXED_PHYSICS`] when they ran under several, `None` on real cells (and before results recorded it).
    pub physics: Option<String>,
    /// The submission this one re-runs exactly (`None` for every other).
    pub rerun_of: Option<i64>,
    /// A `portal_protocol::api::RerunVerdict`, once the finished re-run was compared; see
    /// [`Submission::rerun_verdict`].
    #[sqlx(rename = "rerun_verdict")]
    pub rerun_verdict_text: Option<String>,
    pub rerun_detail: String,
    /// The robot whose canary block this is (`docs/scheduling.md`, Canary runs): only it is
    /// leased the trials, and the submission is on no board.
    pub canary_robot_id: Option<i64>,
    /// The entry of an archived physics board this one evaluates again (`docs/leaderboard.md`,
    /// Boards and physics).
    pub reevaluation_of: Option<i64>,
    /// At most this many of its trials run at once (a remote policy's `max_sessions`).
    pub max_sessions: Option<i64>,
    /// A [`PauseReason`]: why none of its trials is leased until its owner resumes it (the
    /// CHECK constraint keeps the column to known reasons); see [`Submission::paused`].
    #[sqlx(rename = "paused")]
    pub paused_text: Option<String>,
    pub paused_detail: String,
    /// The relay URL of the server holding its agent's control socket (`agent = true`).
    pub agent_via: Option<String>,
}

impl Submission {
    pub fn paused(&self) -> Option<PauseReason> {
        self.paused_text.as_deref().and_then(|v| v.parse().ok())
    }

    /// What its comparison with the original showed (the CHECK constraint keeps the column
    /// to known verdicts).
    pub fn rerun_verdict(&self) -> Option<portal_protocol::api::RerunVerdict> {
        self.rerun_verdict_text.as_deref().and_then(|v| v.parse().ok())
    }

    pub fn is_active(&self) -> bool {
        self.state.is_active()
    }

    /// On the board everyone sees: public, finished and not withdrawn.
    pub fn is_public_entry(&self) -> bool {
        self.visibility == EntryVisibility::Public && self.withdrawn_at.is_none() && self.state == SubmissionState::Finished
    }
}

/// A frozen validation set of the offline metric: the task's demonstrations in order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ValidationSet {
    pub task: String,
    pub version: i64,
    pub created_at: i64,
    /// (episode id, SHA-256 of its recording).
    pub episodes: Vec<(String, String)>,
}

impl ValidationSet {
    /// How numbers measured on it are labelled, e.g. `scooping-v1`.
    pub fn label(&self) -> String {
        format!("{}-v{}", self.task, self.version)
    }
}

/// A leaderboard a task can be evaluated on: one per task and cell class.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct Board {
    pub task: String,
    #[sqlx(try_from = "String")]
    pub cell_class: CellClass,
    /// `None` when the portal opened it (the simulated boards).
    pub opened_by: Option<i64>,
    pub opened_at: i64,
}

/// A trial with its conditions.
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct Trial {
    pub id: i64,
    pub submission_id: i64,
    pub position: i64,
    #[sqlx(try_from = "String")]
    pub state: TrialState,
    pub robot_id: Option<i64>,
    pub lease_id: Option<String>,
    pub lease_expires_at: Option<i64>,
    pub attempts: i64,
    pub reward_g: Option<f64>,
    pub success: Option<bool>,
    pub duration_ms: Option<i64>,
    pub inference_ms: Option<f64>,
    pub episode_id: Option<String>,
    pub error: String,
    /// A `portal_protocol::worker::TrialCause`; see [`Trial::cause`].
    pub cause: Option<String>,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    pub split: String,
    pub task: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub seed: i64,
    /// The video of the trial's recording (`portal_media::VideoInfo` as JSON), once there is one.
    pub video: Option<String>,
    /// A `portal_protocol::api::Reverify` mark; see [`Trial::reverify`].
    #[sqlx(rename = "reverify")]
    pub reverify_text: Option<String>,
}

impl Trial {
    /// Whether its robot's next canary put the result in doubt (the CHECK constraint keeps
    /// the column to known marks).
    pub fn reverify(&self) -> Option<portal_protocol::api::Reverify> {
        self.reverify_text.as_deref().and_then(|v| v.parse().ok())
    }

    /// Why the policy's trial ended early or failed, if it did (the CHECK constraint keeps
    /// the column to known causes).
    pub fn cause(&self) -> Option<portal_protocol::worker::TrialCause> {
        self.cause.as_deref().and_then(|c| c.parse().ok())
    }

    /// What aggregates and paired comparisons need of it.
    pub fn result(&self) -> TrialResult {
        TrialResult {
            submission_id: self.submission_id,
            position: self.position,
            split: self.split.clone(),
            state: self.state,
            reward_g: self.reward_g,
            success: self.success,
        }
    }
}

/// One trial's result, for aggregates and paired comparisons.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct TrialResult {
    pub submission_id: i64,
    pub position: i64,
    pub split: String,
    #[sqlx(try_from = "String")]
    pub state: TrialState,
    pub reward_g: Option<f64>,
    pub success: Option<bool>,
}

/// How a leased trial ended, as its worker reported it.
#[derive(Debug, Clone)]
pub enum TrialOutcome {
    /// The episode ran: reward and success count for the policy. `stop` says why the cell
    /// stopped it early (success is then false).
    Finished {
        reward_g: Option<f64>,
        success: Option<bool>,
        duration_ms: i64,
        inference_ms: Option<f64>,
        episode_id: Option<String>,
        stop: Option<(portal_protocol::worker::TrialCause, String)>,
    },
    /// The policy broke (NaN actions, inference error, a physics blow-up): a failure of the
    /// policy, reward 0. `loading`: it failed before its first step, so `episode_id` may be
    /// absent (the portal checks that evidence; it is not stored).
    PolicyFailed { error: String, episode_id: Option<String>, cause: portal_protocol::worker::TrialCause, loading: bool },
    /// The cell broke: the trial is queued again, up to the attempt limit.
    RobotFault { error: String },
    /// The remote policy's server could not be reached when the trial started: the trial is
    /// queued again (the attempt not counted, the cell not blamed), and after `pause_after`
    /// such starts in a row the submission is paused `policy_unreachable` with `error`.
    PolicyUnreachable { error: String, pause_after: i64 },
}

/// A console session: while open, it holds the robot's exclusive control lock.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct TeleopSession {
    pub id: String,
    pub robot_id: i64,
    pub user_id: i64,
    /// The operator's email at read time.
    pub operator_email: String,
    #[sqlx(try_from = "String")]
    pub state: TeleopSessionState,
    pub started_at: i64,
    pub expires_at: i64,
    pub ended_at: Option<i64>,
    pub end_reason: String,
    /// What the session collects (task, cell class, cameras, rate), fixed by its first
    /// catalogued take.
    pub collection: Option<String>,
}

/// A dataset release (`releases`): the JSON columns are kept as text and read by the portal
/// through `portal_protocol::dataset` types.
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct Release {
    pub id: i64,
    pub name: String,
    pub version: String,
    #[sqlx(try_from = "String")]
    pub state: ReleaseState,
    pub license: String,
    pub card: String,
    pub selection: String,
    pub blob_prefix: String,
    pub created_by: Option<i64>,
    pub created_at: i64,
    pub heartbeat_at: i64,
    pub published_at: Option<i64>,
    pub stage: String,
    pub progress_done: i64,
    pub progress_total: i64,
    pub error: String,
    pub stats: String,
    pub changelog: Option<String>,
    pub episodes: i64,
    pub bytes: i64,
}

/// What a new release row starts with.
#[derive(Debug, Clone, PartialEq)]
pub struct NewReleaseRow {
    pub name: String,
    pub version: String,
    pub license: String,
    pub card: String,
    pub selection: String,
    pub blob_prefix: String,
    pub created_by: Option<i64>,
}

/// One episode of a release, frozen at publication.
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct ReleaseEpisode {
    pub position: i64,
    pub episode_id: String,
    #[sqlx(try_from = "String")]
    pub split: DataSplit,
    pub task: String,
    #[sqlx(try_from = "String")]
    pub source: EpisodeSource,
    pub target: String,
    pub material: String,
    pub location: String,
    pub success: Option<bool>,
    pub reward_g: Option<f64>,
    pub steps: i64,
    pub sha256: String,
}

impl ReleaseEpisode {
    /// Episode `e` frozen at `position` of a release, on `split`.
    pub fn frozen(position: i64, e: &Episode, split: DataSplit) -> Self {
        ReleaseEpisode {
            position,
            episode_id: e.id.clone(),
            split,
            task: e.task.clone(),
            source: e.source,
            target: e.target.clone(),
            material: e.material.clone(),
            location: e.location.clone(),
            success: e.success,
            reward_g: e.reward_g,
            steps: e.steps,
            sha256: e.sha256.clone(),
        }
    }
}

/// One file of a release's manifest.
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct ReleaseFile {
    pub path: String,
    pub bytes: i64,
    pub sha256: String,
    pub blob_key: String,
}

/// Everything publication writes, in one transaction.
#[derive(Debug, Clone, PartialEq)]
pub struct Publication {
    pub episodes: Vec<ReleaseEpisode>,
    pub files: Vec<ReleaseFile>,
    pub stats: String,
    pub changelog: String,
}

/// A row of `trial_provenance`, as [`portal_protocol::provenance::TrialProvenance`] is stored.
#[derive(Debug, Clone, sqlx::FromRow)]
pub(crate) struct ProvenanceRow {
    pub trial_id: i64,
    pub episode_id: String,
    pub robot_id: i64,
    pub robot_name: String,
    pub cell_class: String,
    #[sqlx(try_from = "String")]
    pub software_kind: portal_protocol::provenance::SoftwareKind,
    pub software_name: String,
    pub software_version: String,
    pub physics_fingerprint: Option<String>,
    pub calibration: Option<String>,
    pub worker_version: String,
    pub worker_commit: String,
    pub server_version: String,
    pub server_commit: String,
    pub grid_version: i64,
    pub seed: i64,
    pub policy: String,
    pub recorded_at: i64,
}

impl ProvenanceRow {
    /// The record, with its trial's id.
    pub fn into_record(self) -> (i64, portal_protocol::provenance::TrialProvenance) {
        use portal_protocol::build::Build;
        use portal_protocol::provenance::{CellSoftware, SoftwareKind, TrialProvenance};
        let (name, version) = (self.software_name, self.software_version);
        // The CHECK constraints keep the kind's own value present.
        let software = match self.software_kind {
            SoftwareKind::Simulator => CellSoftware::Simulator { name, version, fingerprint: self.physics_fingerprint.unwrap_or_default() },
            SoftwareKind::Driver => CellSoftware::Driver { name, version, calibration: self.calibration.unwrap_or_default() },
        };
        let record = TrialProvenance {
            episode_id: self.episode_id,
            robot_id: self.robot_id,
            robot: self.robot_name,
            cell_class: self.cell_class,
            software,
            worker: Build { version: self.worker_version, commit: self.worker_commit },
            server: Build { version: self.server_version, commit: self.server_commit },
            grid_version: u32::try_from(self.grid_version).unwrap_or(0),
            seed: self.seed,
            policy: self.policy,
            recorded_at: self.recorded_at,
        };
        (self.trial_id, record)
    }
}

/// What a robot has done so far (TriFinger's cluster logs count the same): trial results
/// recorded on it, the episodes it recorded, their control steps, the time its arm was in
/// motion and its gripper cycles, all summed from its recordings.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct RobotWear {
    pub robot_id: i64,
    /// The robot's name and cell class, as `/metrics` labels its values.
    pub robot: String,
    pub cell_class: String,
    pub trials: i64,
    pub episodes: i64,
    pub control_steps: i64,
    pub motion_ms: i64,
    pub gripper_cycles: i64,
}

/// Which finished entries of a board: all of them (a real cell class), those whose trials ran
/// under one physics fingerprint (or `mixed`), or those finished before physics was recorded.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize)]
pub enum BoardPhysics {
    Any,
    Unrecorded,
    Of(String),
}

impl BoardPhysics {
    /// The filter's two query parameters: a mode (0 any, 1 unrecorded, 2 one value) and the value.
    pub(crate) fn params(&self) -> (i64, Option<String>) {
        match self {
            BoardPhysics::Any => (0, None),
            BoardPhysics::Unrecorded => (1, None),
            BoardPhysics::Of(p) => (2, Some(p.clone())),
        }
    }
}

/// The physics a simulated board has seen: the one its newest trial result ran under, and
/// its finished entries by physics.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct PhysicsBoards {
    /// The physics fingerprint of the board's newest recorded trial result, with its simulator.
    pub current: Option<(String, String)>,
    /// Finished entries by physics (`None`: from before physics was recorded), newest first.
    pub boards: Vec<PhysicsBoard>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, sqlx::FromRow)]
pub struct PhysicsBoard {
    pub physics: Option<String>,
    pub entries: i64,
    /// `portal-sim 0.1.0`, from a trial recorded under it.
    pub simulator: Option<String>,
}

/// A finished submission's `physics` when its counted trials ran under several.
pub const MIXED_PHYSICS: &str = "mixed";

/// One canary block of a robot (`canaries`; `docs/scheduling.md`, Canary runs).
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct Canary {
    pub id: i64,
    pub robot_id: i64,
    pub submission_id: i64,
    #[sqlx(try_from = "String")]
    pub reason: portal_protocol::api::CanaryReason,
    pub policy: String,
    #[sqlx(try_from = "String")]
    pub state: portal_protocol::api::CanaryState,
    /// A `portal_protocol::api::CanaryMethod` once judged; see [`Canary::method`].
    #[sqlx(rename = "method")]
    pub method_text: Option<String>,
    pub trials: Option<i64>,
    pub successes: Option<i64>,
    pub mean_reward_g: Option<f64>,
    pub detail: String,
    pub marked: i64,
    pub created_at: i64,
    pub judged_at: Option<i64>,
}

impl Canary {
    pub fn method(&self) -> Option<portal_protocol::api::CanaryMethod> {
        self.method_text.as_deref().and_then(|m| m.parse().ok())
    }
}

/// A canary block to schedule: the reference policy (a built-in controller) at `positions` of
/// the task's grid, for `robot_id` only.
#[derive(Debug, Clone)]
pub struct NewCanary {
    pub robot_id: i64,
    /// Owns the block's submission (the portal's own account: no researcher's quota).
    pub user_id: i64,
    pub reason: portal_protocol::api::CanaryReason,
    pub task: String,
    pub cell_class: CellClass,
    pub policy: CanaryPolicy,
    pub positions: Vec<i64>,
    pub name: String,
}

/// The frozen reference policy a canary block runs.
#[derive(Debug, Clone, PartialEq)]
pub enum CanaryPolicy {
    /// A built-in controller, e.g. `expert`.
    Builtin(String),
    /// A policy package in the blob store.
    Package { key: String, sha256: String, bytes: i64, manifest: String },
}

impl CanaryPolicy {
    /// As recordings name a policy: `builtin:<controller>` or the package's SHA-256.
    pub fn label(&self) -> String {
        match self {
            CanaryPolicy::Builtin(c) => format!("builtin:{c}"),
            CanaryPolicy::Package { sha256, .. } => sha256.clone(),
        }
    }
}

/// How a finished canary block was judged.
#[derive(Debug, Clone, PartialEq)]
pub struct CanaryVerdict {
    pub state: portal_protocol::api::CanaryState,
    pub method: Option<portal_protocol::api::CanaryMethod>,
    pub trials: i64,
    pub successes: i64,
    pub mean_reward_g: Option<f64>,
    pub detail: String,
}

/// What decides whether a robot's next canary block is due.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CanaryInputs {
    /// Its newest block, in any state.
    pub last: Option<Canary>,
    /// Trials of other submissions it finished since its newest block was scheduled.
    pub trials_since: i64,
    /// When it last came back to evaluation (a mode change to evaluation or a cleared hold).
    pub returned_at: Option<i64>,
}
