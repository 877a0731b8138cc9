//! Results by trial condition (TOTO Fig. 4): the counted trials grouped by each value of
//! each condition factor, and two entries of one board compared trial by trial on the same
//! conditions with the sign test the ranking uses (`docs/leaderboard.md#breakdowns`).

use std::collections::{BTreeMap, HashMap};

use portal_protocol::api::{ComparedEntry, Comparison, FactorStats, PairedTrial};
use portal_store::{Store, Submission, TrialCondition, TrialResult, User};

use super::stats;
use crate::error::{AppError, AppResult};

/// The factors, in the order pages show them.
pub const FACTORS: [&str; 4] = ["split", "location", "target", "material"];

/// A grid position's value of each factor, in [`FACTORS`] order.
pub fn factors(c: &TrialCondition) -> [&str; 4] {
    [&c.split, &c.location, &c.target, &c.material]
}

/// The same for a trial, which carries its condition's values.
pub fn trial_factors(t: &portal_store::Trial) -> [&str; 4] {
    [&t.split, &t.location, &t.target, &t.material]
}

/// The statistics of the trials per factor value (each trial with its condition's
/// [`factors`]), factors in [`FACTORS`] order and values alphabetically.
pub fn by_condition<'a>(trials: impl IntoIterator<Item = (&'a TrialResult, [&'a str; 4])>) -> Vec<FactorStats> {
    let mut groups: BTreeMap<(usize, &str), Vec<&TrialResult>> = BTreeMap::new();
    for (t, values) in trials {
        for (f, v) in values.into_iter().enumerate() {
            groups.entry((f, v)).or_default().push(t);
        }
    }
    groups
        .into_iter()
        .map(|((f, v), trials)| FactorStats { factor: FACTORS[f].to_owned(), value: v.to_owned(), stats: stats::stats(trials) })
        .collect()
}

/// Both entries' trials position by position, and the sign test over the pairs that count.
pub fn paired_trials(a: &[TrialResult], b: &[TrialResult], grid: &HashMap<i64, TrialCondition>) -> (Vec<PairedTrial>, stats::SignTest) {
    let counted = |trials: &[TrialResult]| -> HashMap<i64, (f64, Option<bool>)> {
        trials.iter().filter(|t| stats::counts(t)).filter_map(|t| Some((t.position, (t.reward_g?, t.success)))).collect()
    };
    let (ca, cb) = (counted(a), counted(b));
    let mut positions: Vec<&TrialCondition> = grid.values().collect();
    positions.sort_by_key(|c| c.position);
    let pairs = positions
        .into_iter()
        .map(|c| {
            let (x, y) = (ca.get(&c.position), cb.get(&c.position));
            let difference = x.zip(y).map(|(x, y)| x.0 - y.0);
            PairedTrial {
                position: c.position,
                split: c.split.clone(),
                target: c.target.clone(),
                material: c.material.clone(),
                location: c.location.clone(),
                seed: c.seed,
                a_reward_g: x.map(|v| v.0),
                b_reward_g: y.map(|v| v.0),
                a_success: x.and_then(|v| v.1),
                b_success: y.and_then(|v| v.1),
                difference_g: difference,
                // The sign test's own tie rule, so the page's counts are the test's.
                better: difference.map(|d| {
                    match stats::sign_of(d) {
                        std::cmp::Ordering::Greater => "a",
                        std::cmp::Ordering::Less => "b",
                        std::cmp::Ordering::Equal => "tie",
                    }
                    .to_owned()
                }),
            }
        })
        .collect();
    (pairs, stats::paired(a, b))
}

/// Compares two entries `viewer` may both see, on one board. Entries of different boards
/// ran on different cells and are never compared.
pub async fn compare(store: &dyn Store, viewer: Option<&User>, a: i64, b: i64) -> AppResult<Comparison> {
    if a == b {
        return Err(AppError::Invalid("choose two different entries to compare".into()));
    }
    let sa = crate::visibility::submission(store, viewer, a).await?;
    let sb = crate::visibility::submission(store, viewer, b).await?;
    if (sa.task.as_str(), &sa.cell_class) != (sb.task.as_str(), &sb.cell_class) {
        return Err(AppError::NotComparable(format!(
            "entry {a} is on the {} board of {} and entry {b} on the {} board of {}: only entries of one board ran the same conditions on the same cells",
            sa.cell_class, sa.task, sb.cell_class, sb.task
        )));
    }
    // Physics of two simulators are not comparable either; a submission still running has
    // none yet and is compared as its trials come.
    if sa.cell_class.is_sim() && sa.physics.is_some() && sb.physics.is_some() && sa.physics != sb.physics {
        let p = |s: &Submission| s.physics.clone().unwrap_or_default();
        return Err(AppError::NotComparable(format!(
            "entry {a} ran under physics {} and entry {b} under {}: only entries of one physics are compared",
            p(&sa),
            p(&sb)
        )));
    }
    let (ta, tb) = (store.trials(a).await?, store.trials(b).await?);
    let grid: HashMap<i64, TrialCondition> = store.trial_grid(&sa.task).await?.into_iter().map(|c| (c.position, c)).collect();
    let (ra, rb): (Vec<TrialResult>, Vec<TrialResult>) = (ta.iter().map(|t| t.result()).collect(), tb.iter().map(|t| t.result()).collect());
    let (pairs, test) = paired_trials(&ra, &rb, &grid);
    Ok(Comparison {
        task: sa.task.clone(),
        cell_class: sa.cell_class.clone(),
        a: compared(store, &sa, &ra).await?,
        b: compared(store, &sb, &rb).await?,
        pairs,
        a_wins: test.wins,
        b_wins: test.losses,
        ties: test.ties,
        p_value: test.p_value,
        significant: test.p_value < stats::ALPHA,
    })
}

async fn compared(store: &dyn Store, s: &Submission, results: &[TrialResult]) -> AppResult<ComparedEntry> {
    let name = match s.baseline.is_none() && !s.anonymous {
        true => store.user(s.user_id).await?.map(|u| u.display_name),
        false => None,
    };
    let submitter = crate::visibility::shown_submitter(s, name);
    Ok(ComparedEntry { submission_id: s.id, name: s.name.clone(), submitter, results: stats::results(results) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use portal_protocol::TrialState;

    fn grid() -> HashMap<i64, TrialCondition> {
        (0..4)
            .map(|p| {
                let c = TrialCondition {
                    id: p,
                    task: "scooping".into(),
                    position: p,
                    split: if p < 2 { "train" } else { "test" }.into(),
                    target: "bowl".into(),
                    material: if p % 2 == 0 { "beans" } else { "rice" }.into(),
                    location: format!("spot-{}", p / 2),
                    seed: p,
                };
                (p, c)
            })
            .collect()
    }

    fn trial(position: i64, reward: f64, state: TrialState) -> TrialResult {
        TrialResult { submission_id: 1, position, split: String::new(), state, reward_g: Some(reward), success: Some(reward > 20.0) }
    }

    #[test]
    fn groups_every_factor_value_and_skips_what_does_not_count() {
        let results = [
            trial(0, 10.0, TrialState::Finished),
            trial(1, 30.0, TrialState::Finished),
            trial(2, 50.0, TrialState::Finished),
            trial(3, 99.0, TrialState::RobotFault),
        ];
        let grid = grid();
        let b = by_condition(results.iter().filter_map(|t| Some((t, factors(grid.get(&t.position)?)))));
        let find = |f: &str, v: &str| b.iter().find(|s| s.factor == f && s.value == v).unwrap().stats.clone();
        assert_eq!((find("split", "train").trials, find("split", "train").reward_mean), (2, Some(20.0)));
        assert_eq!((find("split", "test").trials, find("split", "test").reward_mean), (1, Some(50.0)));
        assert_eq!(find("material", "beans").reward_mean, Some(30.0));
        assert_eq!(find("material", "rice").trials, 1, "the robot fault does not count");
        assert_eq!(find("target", "bowl").trials, 3);
        let order: Vec<&str> = b.iter().map(|s| s.factor.as_str()).collect();
        assert_eq!(order.first(), Some(&"split"));
        assert_eq!(order.last(), Some(&"material"));
    }

    #[test]
    fn pairs_positions_and_counts_as_the_ranking_does() {
        let a = vec![trial(0, 10.0, TrialState::Finished), trial(1, 30.0, TrialState::Finished), trial(2, 50.0, TrialState::Finished)];
        let b = vec![trial(0, 12.0, TrialState::Finished), trial(1, 30.0, TrialState::Finished), trial(3, 5.0, TrialState::Finished)];
        let (pairs, test) = paired_trials(&a, &b, &grid());
        let better: Vec<Option<&str>> = pairs.iter().map(|p| p.better.as_deref()).collect();
        assert_eq!(better, [Some("b"), Some("tie"), None, None]);
        assert_eq!(pairs[0].difference_g, Some(-2.0));
        assert_eq!((test.wins, test.losses, test.ties), (0, 1, 1));
        assert_eq!(test, stats::paired(&a, &b));
    }
}
