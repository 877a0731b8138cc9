//! The leaderboard chart: success rate with its 95 % Wilson interval on train and on test
//! locations, one line per entry. Geometry is computed here; the SVG template only places it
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

fn x(rate: f64) -> f64 {
    PLOT_X0 + rate.clamp(0.0, 1.0) * (PLOT_X1 - PLOT_X0)
}

fn mark(s: &Stats, y: f64) -> Option<ChartMark> {
    Some(ChartMark {
        x: format!("{:.1}", x(s.success_rate?)),
        lo: format!("{:.1}", x(s.success_ci_low?)),
        hi: format!("{:.1}", x(s.success_ci_high?)),
        y: format!("{y:.1}"),
        title: format!(
            "{:.0} % ({} of {}), 95 % CI {:.0}–{:.0} %",
            s.success_rate? * 100.0,
            s.successes,
            s.trials,
            s.success_ci_low? * 100.0,
            s.success_ci_high? * 100.0
        ),
    })
}

pub fn chart(task: &str, entries: &[&Entry]) -> LeaderboardChart {
    let rows: Vec<ChartRow> = entries
        .iter()
        .take(MAX_ROWS)
        .enumerate()
        .map(|(i, e)| {
            let y = TOP + ROW_H * i as f64 + ROW_H / 2.0;
            let mut label: String = format!("{}. {}", e.row.rank, e.row.name);
            if label.chars().count() > 34 {
                label = label.chars().take(33).collect::<String>() + "…";
            }
            ChartRow {
                label,
                label_y: format!("{:.1}", y + 4.0),
                band_y: format!("{:.1}", y - ROW_H / 2.0),
                shaded: i % 2 == 1,
                train: mark(&e.row.train, y - 5.0),
                test: mark(&e.row.test, y + 5.0),
            }
        })
        .collect();
    let height = TOP + ROW_H * rows.len().max(1) as f64 + 30.0;
    let ticks = (0..=4)
        .map(|i| {
            let r = i as f64 / 4.0;
            (format!("{:.1}", x(r)), format!("{} %", i * 25))
        })
        .collect();
    LeaderboardChart {
        task: task.to_owned(),
        width: format!("{WIDTH:.0}"),
        height: format!("{height:.0}"),
        plot_x0: format!("{PLOT_X0:.1}"),
        plot_x1: format!("{PLOT_X1:.1}"),
        plot_top: format!("{:.1}", TOP),
        plot_bottom: format!("{:.1}", height - 30.0),
        axis_label_y: format!("{:.1}", height - 10.0),
        label_x: format!("{:.1}", LABEL_W),
        ticks,
        rows,
    }
}
