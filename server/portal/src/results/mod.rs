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

/// Whether a submission's page, trials and videos are everyone's: baselines always; uploads
/// once finished, if public and not withdrawn.
pub fn shown_publicly(baseline: bool, visibility: portal_protocol::EntryVisibility, withdrawn_at: Option<i64>, finished: bool) -> bool {
    baseline || (finished && visibility == portal_protocol::EntryVisibility::Public && withdrawn_at.is_none())
}

/// Who sees a submission's page, trial results and videos: its submitter and admins; everyone
/// for `public` ones ([`shown_publicly`]).
pub fn may_view(viewer: Option<&portal_store::User>, owner_id: i64, public: bool) -> bool {
    public || viewer.is_some_and(|u| u.id == owner_id || u.role == portal_protocol::Role::Admin)
}
