//! Column lists and shared SELECTs, written once per row type: every query returning a row
//! type names its columns through these, so adding a column is one edit.

/// The columns of [`crate::User`].
macro_rules! user_columns {
    () => {
        "id, email, display_name, role, disabled, created_at"
    };
}
pub(crate) use user_columns;

/// The columns of [`crate::User`] from a join where `users` is aliased `u`.
macro_rules! user_columns_of_u {
    () => {
        "u.id, u.email, u.display_name, u.role, u.disabled, u.created_at"
    };
}
pub(crate) use user_columns_of_u;

/// The columns of [`crate::ApiToken`].
macro_rules! api_token_columns {
    () => {
        "id, user_id, name, prefix, created_at, expires_at, last_used_at, revoked_at"
    };
}
pub(crate) use api_token_columns;

/// The columns of [`crate::Robot`].
macro_rules! robot_columns {
    () => {
        "id, name, robot_type, sim, cell_class, tasks, cameras, token_prefix, hold, mode, connection_id, busy, last_seen_at, agent, created_at, connected_via"
    };
}
pub(crate) use robot_columns;

/// The columns of [`crate::Episode`].
macro_rules! episode_columns {
    () => {
        "id, robot_id, task, source, actor, target, material, location, seed, reward_g, success, \
         duration_ms, steps, frames, bytes, sha256, blob_key, qa_status, qa_detail, metadata, created_at, video_key, video, operator_id, notes, \
         motion_ms, gripper_cycles, review, review_detail, quality, reviewed_by, reviewed_at"
    };
}
pub(crate) use episode_columns;

/// The columns of [`crate::Submission`].
macro_rules! submission_columns {
    () => {
        "id, user_id, task, cell_class, name, method, representation, description, paper_url, code_url, anonymous, baseline, \
         state, priority, package_key, package_sha256, package_bytes, manifest, inference_ms, error, created_at, \
         started_at, finished_at, offline_mse, offline_episodes, offline_queries, offline_set, visibility, withdrawn_at, physics, \
         rerun_of, rerun_verdict, rerun_detail, canary_robot_id, reevaluation_of, max_sessions, paused, paused_detail, agent_via"
    };
}
pub(crate) use submission_columns;

/// The columns of [`crate::model::ProvenanceRow`].
macro_rules! provenance_columns {
    () => {
        "trial_id, episode_id, robot_id, robot_name, cell_class, software_kind, software_name, software_version, \
         physics_fingerprint, calibration, worker_version, worker_commit, server_version, server_commit, grid_version, seed, \
         policy, recorded_at"
    };
}
pub(crate) use provenance_columns;

/// The columns of [`crate::Board`].
macro_rules! board_columns {
    () => {
        "task, cell_class, opened_by, opened_at"
    };
}
pub(crate) use board_columns;

/// The columns of a [`crate::QueuedTrial`] (`t` a trial, `s` its submission).
macro_rules! queued_columns {
    () => {
        "t.id AS trial_id, t.submission_id, t.position, s.user_id, s.priority, s.created_at, s.canary_robot_id AS target_robot, \
         s.max_sessions"
    };
}
pub(crate) use queued_columns;

/// Submission `s` is active and not paused: its queued trials may be leased.
macro_rules! submission_active {
    () => {
        "s.state IN ('queued', 'running') AND s.paused IS NULL"
    };
}
pub(crate) use submission_active;

/// Submission `s` is active (and not paused) on one board: `$1` the cell class, `$2` the robot's tasks as
/// `,a,b,`.
macro_rules! active_on_board {
    () => {
        concat!(crate::columns::submission_active!(), " AND s.cell_class = $1 AND $2 LIKE ('%,' || s.task || ',%')")
    };
}
pub(crate) use active_on_board;

/// Queued trials of active submissions on one board ([`active_on_board`]'s parameters);
/// append `AND …` or `ORDER BY …`.
macro_rules! queued_select {
    () => {
        concat!(
            "SELECT ",
            crate::columns::queued_columns!(),
            " FROM trials t JOIN submissions s ON s.id = t.submission_id WHERE t.state = 'queued' AND ",
            crate::columns::active_on_board!(),
            " "
        )
    };
}
pub(crate) use queued_select;

/// A trial joined with its conditions; `FROM trials t JOIN trial_conditions c`.
macro_rules! trial_select {
    () => {
        "SELECT t.id, t.submission_id, t.position, t.state, t.robot_id, t.lease_id, t.lease_expires_at, t.attempts, \
         t.reward_g, t.success, t.duration_ms, t.inference_ms, t.episode_id, t.error, t.cause, t.started_at, t.finished_at, \
         c.split, c.task, c.target, c.material, c.location, c.seed, e.video, t.reverify \
         FROM trials t JOIN trial_conditions c ON c.id = t.condition_id LEFT JOIN episodes e ON e.id = t.episode_id "
    };
}
pub(crate) use trial_select;

/// A [`crate::TeleopSession`] joined with its operator (`s`, `u`).
macro_rules! teleop_session_select {
    () => {
        "SELECT s.id, s.robot_id, s.user_id, u.email AS operator_email, s.state, s.started_at, s.expires_at, s.ended_at, s.end_reason, \
         s.collection \
         FROM teleop_sessions s JOIN users u ON u.id = s.user_id "
    };
}
pub(crate) use teleop_session_select;
