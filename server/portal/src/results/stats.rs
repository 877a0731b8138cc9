//! The statistics the results pages show, as plain functions of per-trial numbers.

use portal_protocol::api::{Results, Stats};
use portal_store::TrialResult;

/// The 97.5 % quantile of the standard normal distribution.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Two entries differ significantly when the paired test's p-value is below this.
pub const ALPHA: f64 = 0.05;

pub fn mean(x: &[f64]) -> Option<f64> {
    (!x.is_empty()).then(|| x.iter().sum::<f64>() / x.len() as f64)
}

/// Sample standard deviation (n − 1); 0 for one value.
pub fn sample_std(x: &[f64]) -> Option<f64> {
    let m = mean(x)?;
    if x.len() < 2 {
        return Some(0.0);
    }
    Some((x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt())
}

/// The 97.5 % quantile of Student's t with `df` degrees of freedom: tabulated to 30, then
/// the Cornish–Fisher expansion around the normal (error below 1e-4 from there on).
pub fn t975(df: u32) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101,
        2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::INFINITY,
        1..=30 => TABLE[df as usize - 1],
        _ => {
            let (z, v) = (Z95, f64::from(df));
            z + (z.powi(3) + z) / (4.0 * v) + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * v * v)
        }
    }
}

/// The 95 % confidence interval of a mean from its sample (Student's t); `None` below two
/// values, where it is unbounded.
pub fn mean_interval(mean: f64, std: f64, n: u32) -> Option<(f64, f64)> {
    (n >= 2).then(|| {
        let half = t975(n - 1) * std / f64::from(n).sqrt();
        (mean - half, mean + half)
    })
}

/// The Wilson score interval for `k` successes in `n` trials at 95 %.
pub fn wilson(k: u32, n: u32) -> Option<(f64, f64)> {
    if n == 0 || k > n {
        return None;
    }
    let (n, p, z2) = (f64::from(n), f64::from(k) / f64::from(n), Z95 * Z95);
    let centre = p + z2 / (2.0 * n);
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    let denom = 1.0 + z2 / n;
    Some((((centre - half) / denom).max(0.0), ((centre + half) / denom).min(1.0)))
}

/// The trials that count: the episode ran (finished) or the policy broke (failed, reward 0).
pub fn counts(t: &TrialResult) -> bool {
    t.state.counts() && t.reward_g.is_some_and(f64::is_finite)
}

pub fn stats<'a>(trials: impl IntoIterator<Item = &'a TrialResult>) -> Stats {
    let counted: Vec<&TrialResult> = trials.into_iter().filter(|t| counts(t)).collect();
    let rewards: Vec<f64> = counted.iter().filter_map(|t| t.reward_g).collect();
    let n = counted.len() as u32;
    let successes = counted.iter().filter(|t| t.success == Some(true)).count() as u32;
    let ci = wilson(successes, n);
    let (reward_mean, reward_std) = (mean(&rewards), sample_std(&rewards));
    let reward_ci = reward_mean.zip(reward_std).and_then(|(m, s)| mean_interval(m, s, rewards.len() as u32));
    Stats {
        trials: n,
        reward_mean,
        reward_std,
        // A reward is grams on a scale: an interval's lower end stops at 0 g, as Wilson's
        // stops at 0 %.
        reward_ci_low: reward_ci.map(|c| c.0.max(0.0)),
        reward_ci_high: reward_ci.map(|c| c.1),
        successes,
        success_rate: (n > 0).then(|| f64::from(successes) / f64::from(n)),
        success_ci_low: ci.map(|c| c.0),
        success_ci_high: ci.map(|c| c.1),
    }
}

/// All, train and test aggregates of one submission's trials.
pub fn results(trials: &[TrialResult]) -> Results {
    Results {
        all: stats(trials),
        train: stats(trials.iter().filter(|t| t.split == "train")),
        test: stats(trials.iter().filter(|t| t.split == "test")),
    }
}

/// The outcome of a two-sided sign test on paired differences.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SignTest {
    /// Pairs where the first entry did better, worse, and equally well.
    pub wins: u32,
    pub losses: u32,
    pub ties: u32,
    pub p_value: f64,
}

/// A paired reward difference as the sign test counts it: rewards are grams from a scale, so
/// differences below a milligram are ties.
pub fn sign_of(d: f64) -> std::cmp::Ordering {
    if d > 1e-3 {
        std::cmp::Ordering::Greater
    } else if d < -1e-3 {
        std::cmp::Ordering::Less
    } else {
        std::cmp::Ordering::Equal
    }
}

/// The exact two-sided sign test: ties are dropped, and under the null hypothesis each
/// remaining pair is a fair coin. `p = min(1, 2 · P[X ≤ min(wins, losses)])`, X ~ Bin(n, ½).
pub fn sign_test(diffs: impl IntoIterator<Item = f64>) -> SignTest {
    let (mut wins, mut losses, mut ties) = (0u32, 0u32, 0u32);
    for d in diffs {
        match sign_of(d) {
            std::cmp::Ordering::Greater => wins += 1,
            std::cmp::Ordering::Less => losses += 1,
            std::cmp::Ordering::Equal => ties += 1,
        }
    }
    let n = wins + losses;
    let k = wins.min(losses);
    // Σ_{i≤k} C(n, i) / 2^n, accumulated term by term in log space (no overflow for big n).
    let mut log_term = -(f64::from(n)) * std::f64::consts::LN_2; // ln(C(n,0) / 2^n)
    let mut tail = 0.0;
    for i in 0..=k {
        if i > 0 {
            log_term += (f64::from(n - i + 1) / f64::from(i)).ln();
        }
        tail += log_term.exp();
    }
    SignTest { wins, losses, ties, p_value: (2.0 * tail).min(1.0) }
}

/// Pairs two entries' rewards by grid position (the trial conditions are identical) and
/// tests whether `a` and `b` differ; only positions where both have a counted trial pair.
pub fn paired(a: &[TrialResult], b: &[TrialResult]) -> SignTest {
    fn reward_at(trials: &[TrialResult]) -> impl Iterator<Item = (i64, f64)> + '_ {
        trials.iter().filter(|t| counts(t)).filter_map(|t| Some((t.position, t.reward_g?)))
    }
    let by_position = |t: &[TrialResult]| t.windows(2).all(|w| w[0].position < w[1].position);
    if !(by_position(a) && by_position(b)) {
        let rb: std::collections::BTreeMap<i64, f64> = reward_at(b).collect();
        let ra: std::collections::BTreeMap<i64, f64> = reward_at(a).collect();
        return sign_test(ra.iter().filter_map(|(pos, x)| rb.get(pos).map(|y| x - y)));
    }
    // Both in grid order (as boards keep them): pair them in one walk, nothing allocated.
    let (mut ra, mut rb) = (reward_at(a).peekable(), reward_at(b).peekable());
    sign_test(std::iter::from_fn(move || {
        loop {
            let (&(pa, x), &(pb, y)) = (ra.peek()?, rb.peek()?);
            match pa.cmp(&pb) {
                std::cmp::Ordering::Less => _ = ra.next(),
                std::cmp::Ordering::Greater => _ = rb.next(),
                std::cmp::Ordering::Equal => {
                    ra.next();
                    rb.next();
                    return Some(x - y);
                }
            }
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sample_std() {
        assert_eq!(mean(&[]), None);
        assert_eq!(sample_std(&[5.0]), Some(0.0));
        let s = sample_std(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).unwrap();
        assert!((s - 2.138_089_935).abs() < 1e-6, "{s}");
    }

    #[test]
    fn t_quantiles_and_mean_intervals() {
        // Published 97.5 % quantiles: df 35 → 2.0301, 60 → 2.0003, 120 → 1.9799.
        for (df, q) in [(1, 12.706), (10, 2.228), (35, 2.0301), (60, 2.0003), (120, 1.9799)] {
            assert!((t975(df) - q).abs() < 2e-4, "df {df}: {}", t975(df));
        }
        assert!(t975(30) > t975(31) && t975(31) > Z95);
        let (lo, hi) = mean_interval(10.0, 6.0, 36).unwrap();
        assert!((lo - (10.0 - 2.0301)).abs() < 1e-3 && (hi - (10.0 + 2.0301)).abs() < 1e-3, "{lo} {hi}");
        assert_eq!(mean_interval(10.0, 0.0, 1), None);
    }

    #[test]
    fn wilson_matches_published_values() {
        // Newcombe (1998), Table I: 81/263 → 0.2553 to 0.3662; 15/148 → 0.0624 to 0.1605.
        let (lo, hi) = wilson(81, 263).unwrap();
        assert!((lo - 0.2553).abs() < 5e-4 && (hi - 0.3662).abs() < 5e-4, "{lo} {hi}");
        let (lo, hi) = wilson(15, 148).unwrap();
        assert!((lo - 0.0624).abs() < 5e-4 && (hi - 0.1605).abs() < 5e-4, "{lo} {hi}");
        let (lo, hi) = wilson(0, 36).unwrap();
        assert_eq!(lo, 0.0);
        assert!((hi - 0.0964).abs() < 5e-4, "{hi}");
        assert_eq!(wilson(0, 0), None);
    }

    #[test]
    fn pairing_in_grid_order_and_in_any_order_agree() {
        let trial = |position: i64, reward: f64, state: portal_protocol::TrialState| TrialResult {
            submission_id: 0,
            position,
            split: "train".into(),
            state,
            reward_g: Some(reward),
            success: Some(false),
        };
        use portal_protocol::TrialState::{Finished, RobotFault};
        // Gaps on either side, a trial that does not count, ties.
        let a: Vec<TrialResult> =
            [(0, 5.0, Finished), (1, 3.0, Finished), (2, 9.0, RobotFault), (4, 2.0, Finished), (5, 7.0, Finished), (7, 1.0, Finished)]
                .into_iter()
                .map(|(p, r, s)| trial(p, r, s))
                .collect();
        let b: Vec<TrialResult> = [(1, 1.0), (2, 1.0), (3, 4.0), (4, 2.0), (5, 1.0), (6, 1.0), (7, 3.0)]
            .into_iter()
            .map(|(p, r)| trial(p, r, Finished))
            .collect();
        let walked = paired(&a, &b);
        assert_eq!((walked.wins, walked.losses, walked.ties), (2, 1, 1));
        let (mut ra, mut rb) = (a.clone(), b.clone());
        ra.reverse();
        rb.swap(0, 3);
        assert_eq!(paired(&ra, &rb), walked);
    }

    #[test]
    fn sign_test_exact_values() {
        // 9 wins of 10: P[X ≤ 1] = 11/1024, two-sided 22/1024.
        let t = sign_test([1.0; 9].into_iter().chain([-1.0]));
        assert!((t.p_value - 22.0 / 1024.0).abs() < 1e-12, "{t:?}");
        // Ties are dropped; equal wins and losses give p = 1.
        let t = sign_test([1.0, -1.0, 0.0, 0.0]);
        assert_eq!((t.wins, t.losses, t.ties, t.p_value), (1, 1, 2, 1.0));
        // No informative pairs at all.
        assert_eq!(sign_test([0.0; 5]).p_value, 1.0);
        // Large n stays finite: 600 of 1000.
        let t = sign_test((0..1000).map(|i| if i < 600 { 1.0 } else { -1.0 }));
        assert!(t.p_value > 0.0 && t.p_value < 1e-9, "{t:?}");
    }
}
