//! Results: per-submission aggregates, the per-task leaderboard with paired-comparison ranks,
//! its CSV export and SVG chart (`docs/leaderboard.md`).

pub mod chart;
pub mod csv;
pub mod leaderboard;
pub mod offline;
pub mod stats;
pub mod validation;

pub use leaderboard::{Board, Entry, Leaderboards, Sort, View};

/// Who sees a submission's trial results and videos: its submitter and admins; everyone for
/// baselines.
pub fn may_view(viewer: Option<&portal_store::User>, owner_id: i64, baseline: bool) -> bool {
    baseline || viewer.is_some_and(|u| u.id == owner_id || u.role == portal_protocol::Role::Admin)
}
