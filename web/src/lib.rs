//! Page view models and the askama templates that render them (`web/templates`).
//!
//! View models are plain data prepared by the portal's handlers: templates never reach into
//! the database, and everything they print is escaped by askama unless marked otherwise.

pub mod layout;
pub mod pages;

pub use layout::{Flash, FlashKind, Layout, NavItem, Viewer};

/// `2026-12-14 16:13 UTC` for a Unix-millisecond timestamp.
pub fn fmt_time(ms: i64) -> String {
    chrono::DateTime::from_timestamp_millis(ms).map(|t| t.format("%Y-%m-%d %H:%M UTC").to_string()).unwrap_or_else(|| "—".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_times() {
        assert_eq!(fmt_time(0), "1970-01-01 00:00 UTC");
        assert_eq!(fmt_time(1_765_728_780_000), "2025-12-14 16:13 UTC");
    }
}
