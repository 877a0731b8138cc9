//! Results: per-submission aggregates, the per-task leaderboard with paired-comparison ranks,
//! its CSV export and SVG chart (`docs/leaderboard.md`).

pub mod breakdown;
pub mod chart;
pub mod csv;
pub mod leaderboard;
pub mod offline;
pub mod stats;
pub mod validation;

pub use leaderboard::{Board, Entry, Leaderboards, Ranked, Sort, View};

/// Who sees a submission's page, trial results and videos: its submitter and admins; everyone
/// for `public` ones (baselines, and finished public entries still on the board).
pub fn may_view(viewer: Option<&portal_store::User>, owner_id: i64, public: bool) -> bool {
    public || viewer.is_some_and(|u| u.id == owner_id || u.role == portal_protocol::Role::Admin)
}
