//! The release's `README.md`: its dataset card (the seven datasheet sections), statistics,
//! changelog, layout and how to load it, for readers who only have the files.

use std::fmt::Write;

use portal_protocol::dataset::{Changelog, TaskStats};
use portal_store::Release;

use super::Plan;
use portal_web::missing;

/// `50 %`, or a dash when there is nothing to rate.
pub fn pct(x: Option<f64>) -> String {
    x.map(|v| format!("{:.0} %", v * 100.0)).unwrap_or_else(missing)
}

/// `a: 3, b: 1`, for a breakdown column.
pub fn breakdown(m: &std::collections::BTreeMap<String, u64>) -> String {
    m.iter().map(|(k, v)| format!("{k}: {v}")).collect::<Vec<_>>().join(", ")
}

/// "3 takes by 2 operators (1 policy-assisted, 34 steps corrected)", or a dash.
pub fn takes(s: &TaskStats) -> String {
    let plural = |n: u64| if n == 1 { "" } else { "s" };
    match (s.takes, s.operators) {
        (0, _) => missing(),
        (t, o) if s.assisted_takes == 0 => format!("{t} take{} by {o} operator{}", plural(t), plural(o)),
        (t, o) => format!(
            "{t} take{} by {o} operator{} ({} policy-assisted, {} step{} corrected)",
            plural(t),
            plural(o),
            s.assisted_takes,
            s.interventions,
            plural(s.interventions)
        ),
    }
}

/// What review kept out of the selection, e.g. `rejected: 1, needs_review: 2`, or `none`.
pub fn left_out(s: &TaskStats) -> String {
    if s.left_out_by_review.is_empty() { "none".into() } else { breakdown(&s.left_out_by_review) }
}

pub fn readme(release: &Release, stats: &[TaskStats], changelog: &Changelog, plan: &Plan) -> String {
    let card = super::card_of(release);
    let mut out = String::new();
    let w = &mut out;
    let _ = writeln!(w, "# {} {}\n", release.name, release.version);
    let _ = writeln!(
        w,
        "Licence: `{}`. Published by the Robot Benchmark Portal. Files and their SHA-256 are listed in `SHA256SUMS`.\n",
        release.license
    );
    for (title, text) in card.sections() {
        let _ = writeln!(w, "## {title}\n\n{}\n", text.trim());
    }
    let _ = writeln!(w, "## Statistics\n");
    let _ = writeln!(
        w,
        "| task | episodes | train | validation | mean length | success | mean reward | collection | operators' takes | left out by review | materials | locations |"
    );
    let _ = writeln!(w, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for s in stats {
        let _ = writeln!(
            w,
            "| {} | {} | {} | {} | {:.1} s ({:.0} steps) | {} | {} | {} | {} | {} | {} | {} |",
            s.task,
            s.episodes,
            s.train,
            s.validation,
            s.mean_length_s,
            s.mean_length_steps,
            pct(s.success_rate),
            s.mean_reward_g.map(|g| format!("{g:.1} g")).unwrap_or_else(missing),
            breakdown(&s.by_source),
            takes(s),
            left_out(s),
            breakdown(&s.by_material),
            breakdown(&s.by_location),
        );
    }
    let _ = writeln!(w, "\n## Changelog\n");
    match &changelog.previous {
        Some(p) => {
            let _ = writeln!(w, "Against {p}: {} episodes added, {} removed.\n", changelog.added.len(), changelog.removed.len());
        }
        None => {
            let _ = writeln!(w, "First version: {} episodes.\n", changelog.added.len());
        }
    }
    let _ = writeln!(
        w,
        "## Layout\n\n\
         - `mcap/<episode>.mcap`: the master recordings (joint states, commands, camera images, reward), readable with any MCAP reader.\n\
         - `lerobot/`: the same episodes in the LeRobot v3 layout at {fps} frames per second (cameras: {cams}); \
         `meta/episodes` carries each episode's split, conditions, collection method, review state and quality metrics as `portal/*` columns, and `meta/info.json` the split ranges. \
         Each row's `next.reward` is the reward (grams in the target) so far after its step, `next.done` marks the last row and \
         `next.success` is true on the last row of a successful episode.\n\n\
         ## What the data holds\n\n\
         Every episode passed the portal's quality checks and was accepted in review; the card's statistics say how many \
         the selection matched that review left out. \
         The scripted expert holds still for a moment at the start and the end of each demonstration (tools such as \
         lerobot-doctor report these steps as frozen actions), and in these tasks the gripper never moves: `meta/stats.json` \
         gives a dimension that never varies (its min equals its max) a std of {constant_std}, so normalising by it is defined.\n\n\
         ## Splits\n\n\
         An episode already in an earlier version keeps its split; any other is in validation when the first 8 bytes of \
         SHA-256(\"{name}/<task>/<source>/<target>/<material>/<location>/<seed>\") (its episode id in place of the scene for \
         an episode without a seed), as a big-endian number modulo 10 000, are below {pct} × 100; every task with two or \
         more episodes has at least one of each. The same recordings split the same way on every install, and two takes of \
         one scene are on the same side. The validation split is for your own validation: the portal's offline metric \
         is measured on a private set it records at the same training conditions, which no release holds.\n\n\
         ## Loading\n\n\
         ```python\n\
         import pyarrow.parquet as pq\n\
         frames = pq.read_table(\"lerobot/data/chunk-000/file-000.parquet\").to_pandas()\n\
         episodes = pq.read_table(\"lerobot/meta/episodes/chunk-000/file-000.parquet\").to_pandas()\n\
         train = episodes[episodes[\"portal/split\"] == \"train\"][\"episode_index\"]\n\
         ```\n\n\
         With LeRobot: `LeRobotDataset(\"{name}\", root=\"lerobot\")`.",
        fps = plan.fps,
        cams = plan.cameras.join(", "),
        constant_std = portal_export::CONSTANT_STD,
        name = release.name,
        pct = serde_json::from_str::<portal_protocol::dataset::Selection>(&release.selection)
            .map(|s| s.validation_percent)
            .unwrap_or(super::DEFAULT_VALIDATION_PERCENT),
    );
    out
}
