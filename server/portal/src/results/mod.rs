//! Results: per-submission aggregates, the per-task leaderboard with paired-comparison ranks,
//! its CSV export and SVG chart (`docs/leaderboard.md`).

pub mod breakdown;
pub mod chart;
pub mod csv;
pub mod leaderboard;
pub mod metric_set;
pub mod offline;
pub mod physics;
pub mod stats;
pub mod validation;

pub use leaderboard::{Board, Entry, Leaderboards, Ranked, Sort, View};
