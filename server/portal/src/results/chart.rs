//! The leaderboard chart, one line per entry, in two views: mean reward with its 95 %
//! interval (what the board ranks by, the default) and success rate with 95 % Wilson intervals
//! on train and test locations. Geometry is computed here; the SVG template only places it
//! (and escapes the labels).

use portal_protocol::api::Stats;
use portal_web::pages::{ChartMark, ChartRow, LeaderboardChart};

use super::Entry;

const WIDTH: f64 = 760.0;
const LABEL_W: f64 = 250.0;
const PLOT_X0: f64 = LABEL_W + 20.0;
const PLOT_X1: f64 = WIDTH - 30.0;
const ROW_H: f64 = 30.0;
const TOP: f64 = 44.0;
/// More lines than this make the chart unreadable; the table has the rest.
pub const MAX_ROWS: usize = 25;

/// Which quantity the chart plots (`?chart=`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// Mean reward of all counted trials with its 95 % t interval: the ranking's quantity.
    #[default]
    Reward,
    /// Success rate on train and on test locations with 95 % Wilson intervals.
    Success,
}

impl Kind {
    pub fn as_str(self) -> &'static str {
        match self {
            Kind::Reward => "reward",
            Kind::Success => "success",
        }
    }
}

/// A linear axis from 0 to `max`, with a grid line every `step`.
struct Axis {
    max: f64,
    step: f64,
}

impl Axis {
    fn x(&self, v: f64) -> f64 {
        PLOT_X0 + (v / self.max).clamp(0.0, 1.0) * (PLOT_X1 - PLOT_X0)
    }
}

/// An axis from 0 to at least `v` with at most 5 "nice" steps (1, 2, 2.5 or 5 × 10ⁿ).
fn nice_axis(v: f64) -> Axis {
    if !(v.is_finite() && v > 0.0) {
        return Axis { max: 100.0, step: 25.0 };
    }
    let rough = v / 5.0;
    let mag = 10f64.powf(rough.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0].into_iter().map(|m| m * mag).find(|s| *s >= rough).unwrap_or(10.0 * mag);
    Axis { max: (v / step - 1e-9).ceil().max(1.0) * step, step }
}

fn success_mark(s: &Stats, axis: &Axis, y: f64, class: &'static str) -> Option<ChartMark> {
    Some(ChartMark {
        class,
        x: format!("{:.1}", axis.x(s.success_rate?)),
        lo: format!("{:.1}", axis.x(s.success_ci_low?)),
        hi: format!("{:.1}", axis.x(s.success_ci_high?)),
        y: format!("{y:.1}"),
        title: format!(
            "{}: {:.0} % ({} of {}), 95 % CI {:.0}–{:.0} %",
            if class == "mark-train" { "train" } else { "test" },
            s.success_rate? * 100.0,
            s.successes,
            s.trials,
            s.success_ci_low? * 100.0,
            s.success_ci_high? * 100.0
        ),
    })
}

fn reward_mark(e: &Entry, axis: &Axis, y: f64) -> Option<ChartMark> {
    let r = &e.row;
    let mean = r.reward_mean?;
    let (lo, hi) = (r.reward_ci_low.unwrap_or(mean), r.reward_ci_high.unwrap_or(mean));
    Some(ChartMark {
        class: "mark-reward",
        x: format!("{:.1}", axis.x(mean)),
        lo: format!("{:.1}", axis.x(lo.max(0.0))),
        hi: format!("{:.1}", axis.x(hi)),
        y: format!("{y:.1}"),
        title: format!("mean reward {mean:.1} g over {} trials, 95 % CI {lo:.1}–{hi:.1} g", r.trials),
    })
}

pub fn chart(task: &str, entries: &[&Entry], kind: Kind) -> LeaderboardChart {
    let shown = &entries[..entries.len().min(MAX_ROWS)];
    let axis = match kind {
        Kind::Success => Axis { max: 1.0, step: 0.25 },
        Kind::Reward => nice_axis(shown.iter().filter_map(|e| e.row.reward_ci_high.or(e.row.reward_mean)).fold(0.0, f64::max)),
    };
    let rows: Vec<ChartRow> = shown
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let y = TOP + ROW_H * i as f64 + ROW_H / 2.0;
            let mut label = e.label();
            if label.chars().count() > 34 {
                label = label.chars().take(33).collect::<String>() + "…";
            }
            let marks = match kind {
                Kind::Reward => reward_mark(e, &axis, y).into_iter().collect(),
                Kind::Success => {
                    [success_mark(&e.row.train, &axis, y - 5.0, "mark-train"), success_mark(&e.row.test, &axis, y + 5.0, "mark-test")]
                        .into_iter()
                        .flatten()
                        .collect()
                }
            };
            ChartRow { label, label_y: format!("{:.1}", y + 4.0), band_y: format!("{:.1}", y - ROW_H / 2.0), shaded: i % 2 == 1, marks }
        })
        .collect();
    let height = TOP + ROW_H * rows.len().max(1) as f64 + 30.0;
    // An empty chart has no grid: its message stands alone instead of across the lines.
    let ticks = if rows.is_empty() {
        Vec::new()
    } else {
        let steps = (axis.max / axis.step).round() as usize;
        (0..=steps)
            .map(|i| {
                let v = axis.step * i as f64;
                let label = match kind {
                    Kind::Success => format!("{:.0} %", v * 100.0),
                    Kind::Reward if i == steps => format!("{v} g"),
                    Kind::Reward => format!("{v}"),
                };
                (format!("{:.1}", axis.x(v)), label)
            })
            .collect()
    };
    LeaderboardChart {
        task: task.to_owned(),
        kind: kind.as_str(),
        title: match kind {
            Kind::Reward => format!("Mean reward (grams) with 95 % confidence intervals, {task}"),
            Kind::Success => format!("Success rate with 95 % Wilson intervals on train and test locations, {task}"),
        },
        width: format!("{WIDTH:.0}"),
        height: format!("{height:.0}"),
        plot_x0: format!("{PLOT_X0:.1}"),
        plot_x1: format!("{PLOT_X1:.1}"),
        plot_top: format!("{:.1}", TOP),
        plot_bottom: format!("{:.1}", height - 30.0),
        axis_label_y: format!("{:.1}", height - 10.0),
        label_x: format!("{:.1}", LABEL_W),
        empty_y: format!("{:.1}", TOP + 4.0),
        ticks,
        rows,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_bounds() {
        let bounds = |v: f64| {
            let a = nice_axis(v);
            (a.max, a.step)
        };
        assert_eq!(bounds(37.0), (40.0, 10.0));
        assert_eq!(bounds(41.0), (50.0, 10.0));
        assert_eq!(bounds(50.0), (50.0, 10.0));
        assert_eq!(bounds(180.0), (200.0, 50.0));
        assert_eq!(bounds(0.0), (100.0, 25.0));
        let (max, step) = bounds(0.7);
        assert!((max - 0.8).abs() < 1e-9 && (step - 0.2).abs() < 1e-9, "{max} {step}");
    }
}
