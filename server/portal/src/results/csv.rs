//! The leaderboard as CSV (RFC 4180), with spreadsheet formula injection defused: a text cell
//! that starts with `=`, `+`, `-`, `@`, tab or carriage return gets a leading apostrophe.

use portal_protocol::api::{LeaderboardRow, Stats};

const STAT_COLUMNS: [&str; 9] = [
    "trials",
    "reward_mean",
    "reward_std",
    "reward_ci_low",
    "reward_ci_high",
    "success_rate",
    "success_ci_low",
    "success_ci_high",
    "successes",
];

pub fn header() -> String {
    let mut cols: Vec<String> = [
        "rank",
        "paired_p",
        "submission_id",
        "name",
        "method",
        "representation",
        "submitter",
        "baseline",
        "baseline_policy",
        "finished_at",
        "offline_mse",
        "offline_metric_set",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for prefix in ["", "train_", "test_"] {
        cols.extend(STAT_COLUMNS.iter().map(|c| format!("{prefix}{c}")));
    }
    cols.join(",") + "\r\n"
}

fn text(s: &str) -> String {
    let s = if s.starts_with(['=', '+', '-', '@', '\t', '\r']) { format!("'{s}") } else { s.to_owned() };
    if s.contains([',', '"', '\n', '\r']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s }
}

fn num(v: Option<f64>) -> String {
    v.map(|x| format!("{x}")).unwrap_or_default()
}

fn stats(s: &Stats) -> [String; 9] {
    [
        s.trials.to_string(),
        num(s.reward_mean),
        num(s.reward_std),
        num(s.reward_ci_low),
        num(s.reward_ci_high),
        num(s.success_rate),
        num(s.success_ci_low),
        num(s.success_ci_high),
        s.successes.to_string(),
    ]
}

pub fn row(r: &LeaderboardRow) -> String {
    let all = Stats {
        trials: r.trials,
        reward_mean: r.reward_mean,
        reward_std: r.reward_std,
        reward_ci_low: r.reward_ci_low,
        reward_ci_high: r.reward_ci_high,
        successes: r.train.successes + r.test.successes,
        success_rate: r.success_rate,
        success_ci_low: r.success_ci_low,
        success_ci_high: r.success_ci_high,
    };
    let mut cells = vec![
        r.rank.to_string(),
        num(r.paired_p),
        r.submission_id.to_string(),
        text(&r.name),
        text(&r.method),
        text(&r.representation),
        text(r.submitter.as_deref().unwrap_or("")),
        r.baseline.to_string(),
        text(r.baseline_policy.as_deref().unwrap_or("")),
        // UTC, ISO 8601, as JSON elsewhere gives times and spreadsheets read them.
        portal_protocol::time::format(r.finished_at),
        num(r.offline_mse),
        text(r.offline_metric_set.as_deref().unwrap_or("")),
    ];
    for s in [&all, &r.train, &r.test] {
        cells.extend(stats(s));
    }
    cells.join(",") + "\r\n"
}

#[cfg(test)]
mod tests {
    #[test]
    fn hostile_text_is_quoted_and_defused() {
        assert_eq!(super::text("plain"), "plain");
        assert_eq!(super::text("a,b"), "\"a,b\"");
        assert_eq!(super::text("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(super::text("=HYPERLINK(\"x\")"), "\"'=HYPERLINK(\"\"x\"\")\"");
        assert_eq!(super::text("-1+1"), "'-1+1");
        assert_eq!(super::text("two\nlines"), "\"two\nlines\"");
    }
}
