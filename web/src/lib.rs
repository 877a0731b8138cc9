//! Page view models and the askama templates that render them (`web/templates`).
//!
//! View models are plain data prepared by the portal's handlers: templates never reach into
//! the database, and everything they print is escaped by askama unless marked otherwise.

pub mod datasets;
pub mod layout;
pub mod pages;

pub use layout::{Flash, FlashKind, Layout, NavItem, Viewer};

/// What a page shows where a value is missing.
pub const MISSING: &str = "—";

/// [`MISSING`], as an owned string (`value.unwrap_or_else(missing)`).
pub fn missing() -> String {
    MISSING.into()
}

/// `2026-12-14 16:13 UTC` for a Unix-millisecond timestamp.
pub fn fmt_time(ms: i64) -> String {
    chrono::DateTime::from_timestamp_millis(ms).map(|t| t.format("%Y-%m-%d %H:%M UTC").to_string()).unwrap_or_else(missing)
}

/// Milliseconds with the precision their size needs (two significant digits below 10 ms):
/// `12.3 ms`, `1.23 ms`, `0.045 ms`, `0.0090 ms`. The same rule as `static/js/submission.js`.
pub fn fmt_ms(ms: f64) -> String {
    let digits = if !ms.is_finite() || ms <= 0.0 || ms >= 10.0 {
        1
    } else if ms >= 1.0 {
        2
    } else {
        (1.0 - ms.log10().floor()).clamp(1.0, 6.0) as usize
    };
    format!("{ms:.digits$} ms")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_milliseconds_with_their_precision() {
        assert_eq!(fmt_ms(12.34), "12.3 ms");
        assert_eq!(fmt_ms(1.234), "1.23 ms");
        assert_eq!(fmt_ms(0.5), "0.50 ms");
        assert_eq!(fmt_ms(0.045), "0.045 ms");
        assert_eq!(fmt_ms(0.009), "0.0090 ms");
        assert_eq!(fmt_ms(0.0), "0.0 ms");
    }

    #[test]
    fn formats_times() {
        assert_eq!(fmt_time(0), "1970-01-01 00:00 UTC");
        assert_eq!(fmt_time(1_765_728_780_000), "2025-12-14 16:13 UTC");
    }
}
