//! JSON bodies of the `/api/v1` HTTP API.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::{CellClass, Role};

/// Every error under `/api` has this shape.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    /// Human-readable explanation of what went wrong and, where possible, how to fix it.
    pub error: String,
    /// Stable machine-readable code, e.g. `not_found`, `unauthorized`, `invalid_input`.
    pub code: String,
}

/// The authenticated caller, as returned by `GET /api/v1/me`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Me {
    pub id: i64,
    pub email: String,
    pub display_name: String,
    pub role: Role,
    /// The caller's submission limits and what is left of them; `null` for admins, who are
    /// exempt.
    pub quota: Option<QuotaStatus>,
}

/// Submission limits (`docs/scheduling.md#limits`) and their use now.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct QuotaStatus {
    /// Submissions allowed in any 24 hours.
    pub per_day: i64,
    /// Of those, made in the last 24 hours.
    pub used_today: i64,
    pub remaining_today: i64,
    /// Submissions allowed queued or running at once.
    pub concurrent: i64,
    /// Of those, queued or running now.
    pub active: i64,
    /// When one more becomes possible, if none is left today: UTC, ISO 8601.
    pub next_at: Option<String>,
}

/// Liveness and readiness probes.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Health {
    pub status: String,
}

/// `PATCH /api/v1/me`: fields to change; absent fields stay as they are.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct UpdateMe {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub display_name: Option<String>,
}

/// How the caller is told that their work is done (`docs/notifications.md`): what
/// `GET /api/v1/me/notifications` answers.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Notifications {
    /// An e-mail to the account's address.
    pub email: bool,
    /// A JSON POST to this `http(s)://` URL; empty for none.
    pub webhook_url: String,
    /// Whether this portal sends e-mail at all (it has an SMTP server configured).
    pub email_available: bool,
}

/// `PUT /api/v1/me/notifications`: the whole choice.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SetNotifications {
    #[serde(default)]
    pub email: bool,
    #[serde(default)]
    pub webhook_url: String,
}

/// An API token as listed (never its secret).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct TokenInfo {
    pub id: i64,
    pub name: String,
    /// The first characters of the secret, to tell tokens apart.
    pub prefix: String,
    /// UTC, ISO 8601 (as every time in this API).
    #[serde(with = "crate::time::iso")]
    #[schema(value_type = String, format = DateTime)]
    pub created_at: i64,
    #[serde(with = "crate::time::iso_opt")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub expires_at: Option<i64>,
    #[serde(with = "crate::time::iso_opt")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub last_used_at: Option<i64>,
    #[serde(with = "crate::time::iso_opt")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub revoked_at: Option<i64>,
    /// `active`, `revoked` or `expired`.
    pub status: String,
}

/// `POST /api/v1/tokens`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewToken {
    pub name: String,
    /// Days until the token stops working; absent for no expiry.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expires_days: Option<u32>,
}

/// Answer to `POST /api/v1/tokens`: the only time `secret` is ever returned.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct CreatedToken {
    pub token: TokenInfo,
    pub secret: String,
}

/// A user as admins see them.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct AdminUser {
    pub id: i64,
    pub email: String,
    pub display_name: String,
    pub role: Role,
    pub disabled: bool,
    /// UTC, ISO 8601 (as every time in this API).
    #[serde(with = "crate::time::iso")]
    #[schema(value_type = String, format = DateTime)]
    pub created_at: i64,
}

/// `PATCH /api/v1/admin/users/{id}`.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct UpdateUser {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub role: Option<Role>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disabled: Option<bool>,
}

/// What a robot cell is doing, as derived from its connection, heartbeats and holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum RobotStatus {
    /// No live connection (never connected, disconnected, or heartbeats stopped).
    Offline,
    /// Connected and ready for work.
    Idle,
    /// Connected and running a job.
    Busy,
    /// Taken out of service by a failed self-check or an admin; needs an admin to clear.
    Quarantined,
    /// Taken out of service by an admin for maintenance.
    Maintenance,
    /// In teleop mode: operators drive it; the scheduler leaves it alone.
    Teleop,
}

impl RobotStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            RobotStatus::Offline => "offline",
            RobotStatus::Idle => "idle",
            RobotStatus::Busy => "busy",
            RobotStatus::Quarantined => "quarantined",
            RobotStatus::Maintenance => "maintenance",
            RobotStatus::Teleop => "teleop",
        }
    }
}

/// A robot cell as the public sees it (`GET /api/v1/robots`).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct RobotInfo {
    pub id: i64,
    pub name: String,
    pub robot_type: String,
    /// Tasks the cell is registered for.
    pub tasks: Vec<String>,
    /// `sim` or `real`.
    pub kind: String,
    /// Robot type and sim/real, e.g. `panda-sim`: the board its trials are ranked on.
    pub cell_class: CellClass,
    pub status: RobotStatus,
    pub mode: crate::RobotMode,
    /// When the cell last sent anything (UTC, ISO 8601).
    #[serde(with = "crate::time::iso_opt")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub last_seen_at: Option<i64>,
}

/// The server's answer to an episode upload: the recording is stored and catalogued.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EpisodeReceipt {
    pub id: String,
    pub sha256: String,
    pub bytes: u64,
    /// True when this upload repeated one the server already had (a retry).
    pub duplicate: bool,
}

/// One catalogued episode recording (`GET /api/v1/episodes`, admins only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EpisodeInfo {
    pub id: String,
    pub robot_id: i64,
    pub task: String,
    /// Collection method.
    pub source: crate::EpisodeSource,
    /// The policy or operator that acted.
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
    /// `passed` or `failed`, from the checks run on ingest; `qa_detail` says what failed.
    pub qa_status: crate::QaStatus,
    pub qa_detail: String,
    /// Whether a release may take it, and why (`review_detail`).
    pub review: crate::ReviewState,
    pub review_detail: String,
    pub quality: crate::EpisodeQuality,
    /// Where admins download the MCAP file.
    pub recording_url: String,
    /// UTC, ISO 8601 (as every time in this API).
    #[serde(with = "crate::time::iso")]
    #[schema(value_type = String, format = DateTime)]
    pub created_at: i64,
}

/// A submission and its trials (`GET /api/v1/submissions/{id}`, owner and admins).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SubmissionStatus {
    pub id: i64,
    pub task: String,
    /// Grams in the target above which a trial counts as a success (the task's threshold).
    #[serde(default)]
    pub success_threshold_g: f32,
    pub name: String,
    pub method: String,
    pub representation: String,
    pub anonymous: bool,
    /// `public` (everyone sees it once finished) or `private` (owner and admins).
    pub visibility: crate::EntryVisibility,
    /// When the owner withdrew it from the board.
    #[serde(with = "crate::time::iso_opt")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub withdrawn_at: Option<i64>,
    /// The cell class every trial runs on and whose board the submission is ranked on.
    pub cell_class: CellClass,
    /// `validating`, `rejected`, `queued`, `running`, `finished`, `cancelled` or `failed`.
    pub state: String,
    /// Trials of other submissions queued ahead of this one's next trial (an estimate).
    pub queue_position: Option<i64>,
    /// When this submission's next trial is expected to start (an estimate from the board's
    /// recent time per trial on the cells that can run it now); absent when none can.
    #[serde(with = "crate::time::iso_opt")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub estimated_start: Option<i64>,
    /// Why there is no start estimate for a queued submission (no cell can run it now).
    #[serde(default)]
    pub queue_note: Option<String>,
    /// Median inference latency measured at validation (a remote policy's round trip).
    pub inference_ms: Option<f64>,
    /// `onnx`, `remote` (a policy its owner serves, `docs/remote-policies.md`) or `builtin`.
    #[serde(default)]
    pub policy_kind: String,
    /// Why none of its trials start until its owner resumes it (`policy_unreachable`), and
    /// the detail.
    #[serde(default)]
    #[schema(value_type = Option<String>)]
    pub paused: Option<crate::PauseReason>,
    #[serde(default)]
    pub paused_detail: Option<String>,
    #[serde(with = "crate::time::iso")]
    #[schema(value_type = String, format = DateTime)]
    pub created_at: i64,
    #[serde(with = "crate::time::iso_opt")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub started_at: Option<i64>,
    #[serde(with = "crate::time::iso_opt")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub finished_at: Option<i64>,
    /// Aggregates over the trials that count so far (finished, or failed by the policy).
    pub results: Results,
    /// The same by each value of each condition factor: split, location, target, material.
    pub breakdown: Vec<FactorStats>,
    /// The offline sanity metric (TOTO §6.4), once measured; `null` while there is no
    /// validation set for the task or for built-in policies.
    pub offline: Option<OfflineMetric>,
    /// For an exact re-run (admins): the submission it re-runs, and once it finished and was
    /// compared, what it showed and the trials that differed.
    #[serde(default)]
    pub rerun_of: Option<i64>,
    #[serde(default)]
    pub rerun_verdict: Option<RerunVerdict>,
    #[serde(default)]
    pub rerun_detail: Option<String>,
    /// The entry of an archived physics board this one evaluates again, and the entry that
    /// re-evaluates this one (`docs/leaderboard.md`, Boards and physics).
    #[serde(default)]
    pub reevaluation_of: Option<i64>,
    #[serde(default)]
    pub reevaluated_as: Option<i64>,
    /// Its exact re-runs, newest first, with their verdicts once compared (admins only).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub reruns: Vec<RerunSummary>,
    pub trials: Vec<TrialStatus>,
}

/// Aggregate statistics of a set of trials. Trials that count: finished ones and those the
/// policy failed (reward 0); robot faults and cancelled trials never count.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Stats {
    pub trials: u32,
    /// Mean reward in grams.
    pub reward_mean: Option<f64>,
    /// Sample standard deviation (n − 1) of the reward in grams; 0 for a single trial.
    pub reward_std: Option<f64>,
    /// 95 % confidence interval of the mean reward (Student's t); `null` below 2 trials.
    pub reward_ci_low: Option<f64>,
    pub reward_ci_high: Option<f64>,
    pub successes: u32,
    pub success_rate: Option<f64>,
    /// Wilson score interval, 95 %.
    pub success_ci_low: Option<f64>,
    pub success_ci_high: Option<f64>,
}

/// All trials, and the train (seen) and test (unseen) locations separately (TOTO Fig. 4).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Results {
    pub all: Stats,
    pub train: Stats,
    pub test: Stats,
}

/// The statistics of the trials that share one value of one condition factor (TOTO Fig. 4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FactorStats {
    /// `split`, `location`, `target` or `material`.
    pub factor: String,
    /// e.g. `test`, `bin-left`, `cup`, `beans`.
    pub value: String,
    pub stats: Stats,
}

/// Two entries of one board side by side (`GET /api/v1/compare?a=&b=`): their trials on the
/// same conditions and the paired sign test the ranking uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Comparison {
    pub task: String,
    pub cell_class: CellClass,
    pub a: ComparedEntry,
    pub b: ComparedEntry,
    /// One per grid position, in grid order.
    pub pairs: Vec<PairedTrial>,
    /// Positions where A's reward was higher, lower, and the same (within 1 mg); only
    /// positions where both have a counted trial take part.
    pub a_wins: u32,
    pub b_wins: u32,
    pub ties: u32,
    /// Exact two-sided sign-test p-value.
    pub p_value: f64,
    /// p < 0.05: the rewards differ beyond what chance explains.
    pub significant: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ComparedEntry {
    pub submission_id: i64,
    pub name: String,
    /// `null` for anonymous entries.
    pub submitter: Option<String>,
    pub results: Results,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PairedTrial {
    pub position: i64,
    pub split: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub seed: i64,
    /// Counted rewards (`null`: not counted, e.g. a robot fault or still to run).
    pub a_reward_g: Option<f64>,
    pub b_reward_g: Option<f64>,
    pub a_success: Option<bool>,
    pub b_success: Option<bool>,
    /// A − B, when both count.
    pub difference_g: Option<f64>,
    /// `a`, `b` or `tie`, when both count.
    pub better: Option<String>,
}

/// The policy's joint-action error against held-out expert demonstrations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct OfflineMetric {
    /// Mean squared error of the predicted joint targets, rad².
    pub mse: f64,
    /// The frozen validation set it was measured on, e.g. `scooping-v1`.
    pub offline_metric_set: String,
    pub episodes: i64,
    pub queries: i64,
}

/// One leaderboard entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LeaderboardRow {
    /// 1 + the number of entries ranked above this one's group; entries in one group are
    /// statistically indistinguishable from the group's first entry (`docs/leaderboard.md`).
    pub rank: u32,
    /// Two-sided sign-test p-value of the paired comparison with the first entry of this
    /// rank group; `null` for that entry itself.
    pub paired_p: Option<f64>,
    pub submission_id: i64,
    /// The cell class the entry was evaluated on (the board's).
    pub cell_class: CellClass,
    pub name: String,
    pub method: String,
    pub representation: String,
    /// The submitter's display name; `null` for anonymous entries.
    pub submitter: Option<String>,
    pub baseline: bool,
    /// `expert`, `zero` or `random` for baselines.
    pub baseline_policy: Option<String>,
    pub paper_url: String,
    pub code_url: String,
    pub trials: u32,
    pub reward_mean: Option<f64>,
    pub reward_std: Option<f64>,
    /// 95 % confidence interval of the mean reward (Student's t).
    pub reward_ci_low: Option<f64>,
    pub reward_ci_high: Option<f64>,
    pub success_rate: Option<f64>,
    pub success_ci_low: Option<f64>,
    pub success_ci_high: Option<f64>,
    pub train: Stats,
    pub test: Stats,
    /// The offline action error (rad², TOTO §6.4), when measured on the task's current
    /// validation set.
    pub offline_mse: Option<f64>,
    /// That validation set, e.g. `scooping-v1`; `null` with `offline_mse`.
    pub offline_metric_set: Option<String>,
    /// When the evaluation finished.
    #[serde(with = "crate::time::iso")]
    #[schema(value_type = String, format = DateTime)]
    pub finished_at: i64,
    /// `private` entries are on the boards of their owner and admins only.
    pub visibility: crate::EntryVisibility,
    /// When the owner withdrew the entry (admins only see withdrawn entries, unranked).
    #[serde(with = "crate::time::iso_opt")]
    #[schema(value_type = Option<String>, format = DateTime)]
    pub withdrawn_at: Option<i64>,
}

/// A board submissions can be evaluated on (`GET /api/v1/boards`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BoardInfo {
    pub task: String,
    pub cell_class: CellClass,
    /// Where its leaderboard is (JSON).
    pub leaderboard_url: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Leaderboard {
    pub task: String,
    /// Boards are per task and cell class; entries of different classes are never mixed.
    pub cell_class: CellClass,
    /// Every cell class with a board for this task (for `?cell_class=`).
    pub cell_classes: Vec<CellClass>,
    /// `all` (every finished submission) or `best` (each submitter's best entry).
    pub view: String,
    /// How rows are ordered (ranks never change with it).
    pub sort: String,
    /// True when the ranking includes private entries only this caller sees.
    pub personal: bool,
    pub rows: Vec<LeaderboardRow>,
    /// Entries their owners withdrew (admins only; rank 0, not ranked).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub withdrawn: Vec<LeaderboardRow>,
    /// On a simulated class, the physics whose entries these are (the board's current one
    /// unless `?physics=` asked for an archived one); `null` on a real class.
    #[serde(default)]
    pub physics: Option<PhysicsInfo>,
    /// Every physics of a simulated board with finished entries, and the current one, newest
    /// first; each links its own board.
    #[serde(default)]
    pub physics_boards: Vec<PhysicsInfo>,
}

/// An exact re-run of a submission, as its original lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RerunSummary {
    pub id: i64,
    pub state: String,
    pub verdict: Option<RerunVerdict>,
}

/// One physics of a simulated board (`docs/leaderboard.md`, Boards and physics).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PhysicsInfo {
    /// `sha256:…`; `mixed` for entries whose trials ran under several; `null` for entries
    /// finished before physics was recorded.
    pub fingerprint: Option<String>,
    /// The simulator that has it, e.g. `portal-sim 0.1.0`.
    pub simulator: Option<String>,
    /// The physics the board's newest result ran under: its board is the live one, the
    /// others are archived.
    pub current: bool,
    /// Finished entries of this physics.
    pub entries: i64,
    pub leaderboard_url: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrialStatus {
    pub id: i64,
    pub position: i64,
    /// `queued`, `running`, `finished`, `failed` (the policy broke), `robot_fault` (never
    /// counted against the policy) or `cancelled`.
    pub state: String,
    /// `train` (a location seen in training data) or `test` (an unseen one).
    pub split: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub seed: i64,
    pub reward_g: Option<f64>,
    pub success: Option<bool>,
    pub duration_ms: Option<i64>,
    pub inference_ms: Option<f64>,
    pub attempts: i64,
    /// Why the policy's trial ended early or failed: `collision`, `protective_stop`,
    /// `policy_error` or `unstable_physics`; `null` for a trial that ran to its end (and for
    /// robot faults, which never count against the policy).
    pub cause: Option<crate::worker::TrialCause>,
    /// What the cell reported about it, e.g. "collision: the tool hit the table with 52 N (3 mm deep) at 3.1 s".
    pub cause_detail: Option<String>,
    /// The evaluation video (MP4, H.264), once the trial's recording is in; plays in a
    /// `<video>` element and supports range requests for seeking.
    pub video_url: Option<String>,
    pub video: Option<VideoInfo>,
    /// What produced the result (`docs/leaderboard.md`, Provenance): the robot and its cell
    /// class, its simulator (with the physics fingerprint) or driver, the worker's and the
    /// server's builds, the grid version, the seed and the policy; read from the trial's
    /// recording when the result was recorded. `null` until then, and for a policy that failed
    /// to load (nothing ran).
    #[serde(default)]
    pub provenance: Option<crate::provenance::TrialProvenance>,
    /// `needed` when the robot that ran it failed its next canary block (`docs/scheduling.md`,
    /// Canary runs): the result stands until an admin re-queues it or clears the mark
    /// (`cleared`); `null` otherwise.
    #[serde(default)]
    pub reverify: Option<Reverify>,
}

/// What a video is, as stated next to the player.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct VideoInfo {
    /// `h264` (in an MP4 container).
    pub codec: String,
    pub camera: String,
    pub width: u32,
    pub height: u32,
    /// Frames per second actually achieved; frame times follow the recording's timestamps.
    pub fps: f32,
    pub frames: u32,
    pub duration_s: f32,
}

/// The answer to a dry run (`POST /api/v1/submissions/validate`): the package passed every
/// check a submission gets; nothing was stored and no quota was used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PackageCheck {
    pub valid: bool,
    pub task: String,
    pub cell_class: String,
    /// Median latency of 7 runs on stub observations.
    pub inference_ms: f64,
    pub package_sha256: String,
    pub package_bytes: u64,
    /// The parsed `policy.toml`.
    #[schema(value_type = Object)]
    pub manifest: serde_json::Value,
}

/// The answer to a submission upload.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SubmissionCreated {
    pub id: i64,
    pub state: String,
    pub url: String,
    pub inference_ms: Option<f64>,
}

text_enum! {
    /// What becomes of the evaluation trial an admin's e-stop ended: it is never scored either way.
    pub enum AfterStop ("what becomes of the stopped trial") {
        /// Back in the queue at once, for any healthy cell.
        Requeue => "requeue",
        /// Left `stopped_by_admin`: its submission finishes without it.
        Drop => "drop",
    }
}

text_enum! {
    /// How an admin's stop or mode change reached the robot.
    pub enum Delivery ("delivery") {
        /// Its worker is connected to the server that was asked.
        Here => "here",
        /// Carried out by the server its worker is connected to, at once.
        Relayed => "relayed",
        /// Its worker seemed connected, but no server of the portal could reach it: done in the
        /// database, and the robot quarantined until an admin clears it.
        Undeliverable => "undeliverable",
        /// No worker is connected: done in the database, with nothing to tell.
        Offline => "offline",
    }
}

/// `POST /api/v1/robots/{id}/estop`.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EStopRequest {
    /// What becomes of an evaluation trial the stop ends [default: requeue].
    #[serde(default)]
    pub trial: Option<AfterStop>,
}

/// What an admin's e-stop did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EStopReport {
    pub robot_id: i64,
    /// A console session was driving the robot and has ended (its take kept as interrupted).
    pub console_stopped: bool,
    /// The console's arm was seen holding before the session ended.
    pub hold_confirmed: bool,
    /// The evaluation trial the stop ended, and what became of it.
    pub trial_id: Option<i64>,
    pub trial: Option<AfterStop>,
    pub delivery: Delivery,
    /// The same in words, for the admin.
    pub message: String,
}

/// `POST /api/v1/robots/{id}/mode`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ModeRequest {
    pub mode: crate::RobotMode,
}

/// What an admin's mode change did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ModeReport {
    pub robot_id: i64,
    pub mode: crate::RobotMode,
    /// A console driving the robot was ended because the robot left teleop mode.
    pub console_stopped: bool,
    pub delivery: Delivery,
    pub message: String,
}

text_enum! {
    /// What an exact re-run of a finished submission showed (`docs/leaderboard.md`, Exact re-runs).
    pub enum RerunVerdict ("re-run verdict") {
        /// Every trial that ran under the same physics as the original's gave the same reward
        /// and success, bit for bit.
        Reproduced => "reproduced",
        /// At least one such trial did not: a reproducibility alert was raised.
        Mismatch => "mismatch",
        /// No trial ran under the original's physics: nothing could be compared.
        Incomparable => "incomparable",
    }
}

text_enum! {
    /// Whether a trial's result is trusted after its robot's canary (`trials.reverify`).
    pub enum Reverify ("re-verification mark") {
        /// The robot failed its next canary block after this trial: re-queue it or clear it.
        Needed => "needed",
        /// An admin looked at it and kept the result.
        Cleared => "cleared",
    }
}

text_enum! {
    /// Where a canary block stands (`canaries.state`).
    pub enum CanaryState ("canary state") {
        /// Its trials are queued or running on its robot.
        Running => "running",
        /// It gave what the robot's reference says.
        Passed => "passed",
        /// It did not: the robot was quarantined and its trials since the last good block marked.
        Failed => "failed",
        /// Cancelled by an admin or ended without a counted trial; judges nothing.
        Cancelled => "cancelled",
    }
}

text_enum! {
    /// Why a canary block was scheduled (`canaries.reason`).
    pub enum CanaryReason ("canary reason") {
        /// The robot had never run one.
        First => "first",
        /// The robot ran the configured number of trials since its last block.
        Trials => "trials",
        /// The configured hours passed since its last block.
        Hours => "hours",
        /// The robot came back to evaluation (from teleop or maintenance, or a cleared hold).
        Returned => "returned",
        /// An admin asked for one.
        Admin => "admin",
    }
}

text_enum! {
    /// How a canary block was judged.
    pub enum CanaryMethod ("canary method") {
        /// A simulated cell under this server's physics: every reward and success must equal
        /// what this server's own simulator gives for the block, bit for bit.
        Exact => "exact",
        /// A real cell (or a simulator this server cannot reproduce): a one-sided sequential
        /// test against the robot's own passed blocks.
        History => "history",
    }
}

/// One canary block of a robot (`GET /api/v1/admin/robots/{id}/canaries`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CanaryInfo {
    pub id: i64,
    pub robot_id: i64,
    /// The block's submission (private, on no board).
    pub submission_id: i64,
    pub reason: CanaryReason,
    /// The frozen reference policy, e.g. `builtin:expert`.
    pub policy: String,
    pub state: CanaryState,
    pub method: Option<CanaryMethod>,
    pub trials: Option<i64>,
    pub successes: Option<i64>,
    pub mean_reward_g: Option<f64>,
    pub detail: String,
    /// Trials marked for re-verification when it failed.
    pub marked: i64,
    pub created_at: i64,
    pub judged_at: Option<i64>,
}

text_enum! {
    /// What an admin does with trials marked for re-verification.
    pub enum ReverifyAction ("re-verification action") {
        /// Runs them again (on a healthy cell); the mark goes with the old result.
        Requeue => "requeue",
        /// Keeps their results.
        Clear => "clear",
    }
}

/// `POST /api/v1/admin/robots/{id}/reverify`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReverifyRequest {
    pub action: ReverifyAction,
    /// Only these of the robot's marked trials; all of them when absent.
    #[serde(default)]
    pub trials: Option<Vec<i64>>,
}

/// What a re-verification action did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ReverifyReport {
    pub action: ReverifyAction,
    /// Trials re-queued or cleared.
    pub trials: i64,
    /// Trials of the robot still marked.
    pub still_marked: i64,
}
