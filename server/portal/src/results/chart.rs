//! The leaderboard chart, one line per entry, in two views: mean reward with its 95 %
//! interval (what the board ranks by, the default) and success rate with 95 % Wilson intervals
//! on train and test locations. Geometry is computed here; the SVG template only places it
//! (and escapes the labels).

use portal_protocol::api::Stats;
use portal_web::pages::{ChartMark, ChartRow, LeaderboardChart};

use super::Entry;

const TOP: f64 = 44.0;

/// Where a chart's labels and lines go: beside each other on a wide screen, the label above
/// its line on a phone (where beside it the plot would not fit, and would scroll the best
/// entries, drawn furthest right, out of sight).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    Wide,
    Compact,
}

impl Layout {
    fn width(self) -> f64 {
        match self {
            Layout::Wide => 760.0,
            Layout::Compact => 360.0,
        }
    }
    /// Where the labels end (wide) or start (compact).
    fn label_x(self) -> f64 {
        match self {
            Layout::Wide => 250.0,
            Layout::Compact => 8.0,
        }
    }
    fn plot_x0(self) -> f64 {
        match self {
            Layout::Wide => 270.0,
            Layout::Compact => 16.0,
        }
    }
    fn plot_x1(self) -> f64 {
        self.width() - 30.0
    }
    fn row_h(self) -> f64 {
        match self {
            Layout::Wide => 30.0,
            Layout::Compact => 42.0,
        }
    }
    /// The row's label baseline and its marks' centre line, below the row's top.
    fn label_and_line(self) -> (f64, f64) {
        match self {
            Layout::Wide => (19.0, 15.0),
            Layout::Compact => (14.0, 28.0),
        }
    }
}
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
    /// Where 0 and `max` are drawn.
    x0: f64,
    x1: f64,
}

impl Axis {
    fn x(&self, v: f64) -> f64 {
        self.x0 + (v / self.max).clamp(0.0, 1.0) * (self.x1 - self.x0)
    }
}

/// An axis from 0 to at least `v` with at most 5 "nice" steps (1, 2, 2.5 or 5 × 10ⁿ).
fn nice_axis(v: f64, layout: Layout) -> Axis {
    let (x0, x1) = (layout.plot_x0(), layout.plot_x1());
    if !(v.is_finite() && v > 0.0) {
        return Axis { max: 100.0, step: 25.0, x0, x1 };
    }
    let rough = v / 5.0;
    let mag = 10f64.powf(rough.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0].into_iter().map(|m| m * mag).find(|s| *s >= rough).unwrap_or(10.0 * mag);
    Axis { max: (v / step - 1e-9).ceil().max(1.0) * step, step, x0, x1 }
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

pub fn chart(task: &str, entries: &[&Entry], kind: Kind, layout: Layout) -> LeaderboardChart {
    let shown = &entries[..entries.len().min(MAX_ROWS)];
    let axis = match kind {
        Kind::Success => Axis { max: 1.0, step: 0.25, x0: layout.plot_x0(), x1: layout.plot_x1() },
        Kind::Reward => nice_axis(shown.iter().filter_map(|e| e.row.reward_ci_high.or(e.row.reward_mean)).fold(0.0, f64::max), layout),
    };
    let (row_h, (label_dy, line_dy)) = (layout.row_h(), layout.label_and_line());
    let rows: Vec<ChartRow> = shown
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let top = TOP + row_h * i as f64;
            let y = top + line_dy;
            let mut label = e.label();
            let longest = if layout == Layout::Wide { 34 } else { 48 };
            if label.chars().count() > longest {
                label = label.chars().take(longest - 1).collect::<String>() + "…";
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
            ChartRow { label, label_y: format!("{:.1}", top + label_dy), band_y: format!("{top:.1}"), shaded: i % 2 == 1, marks }
        })
        .collect();
    let height = TOP + row_h * rows.len().max(1) as f64 + 30.0;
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
        id: match layout {
            Layout::Wide => "chart",
            Layout::Compact => "chart-compact",
        },
        label_anchor: match layout {
            Layout::Wide => "end",
            Layout::Compact => "start",
        },
        row_h: format!("{row_h:.0}"),
        width: format!("{:.0}", layout.width()),
        height: format!("{height:.0}"),
        plot_x0: format!("{:.1}", layout.plot_x0()),
        plot_x1: format!("{:.1}", layout.plot_x1()),
        plot_top: format!("{:.1}", TOP),
        plot_bottom: format!("{:.1}", height - 30.0),
        axis_label_y: format!("{:.1}", height - 10.0),
        label_x: format!("{:.1}", layout.label_x()),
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
            let a = nice_axis(v, Layout::Wide);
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
