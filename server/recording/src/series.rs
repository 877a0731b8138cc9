//! Time series read out of a recording: `(log time in ns, value)` pairs in time order, and the
//! one rule for aligning them: a step sees the newest sample at or before its time.

/// The newest sample at or before `t`.
pub fn newest<T>(series: &[(u64, T)], t: u64) -> Option<&T> {
    let i = series.partition_point(|(ts, _)| *ts <= t);
    (i > 0).then(|| &series[i - 1].1)
}

/// The index of the newest sample at or before `t`; the first sample for a `t` before it.
pub fn newest_index<T>(series: &[(u64, T)], t: u64) -> usize {
    series.partition_point(|(ts, _)| *ts <= t).saturating_sub(1)
}

/// Recorded step times placed on a fixed-rate grid, as a dataset export needs them.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// Per grid row `k` (at `first + k / hz`): the index of the step nearest it in time (the
    /// earlier one on a tie). A loop that ran slow repeats steps; one that caught up skips some.
    pub picks: Vec<usize>,
    /// How far the picked steps were from their grid times: the largest and the mean (ns).
    pub max_error_ns: u64,
    pub mean_error_ns: u64,
}

/// Places the sorted step `times` (ns) on a grid at `hz` from the first step to the last:
/// `round(span × hz) + 1` rows, so a loop that kept its rate gets one row per step and no
/// error. `None` without steps, for a rate that is not positive and finite, or when the grid
/// would need more than `max_rows` rows (a recording whose times span far more than its steps
/// could fill).
pub fn grid(times: &[u64], hz: f64, max_rows: usize) -> Option<Grid> {
    let (&first, &last) = (times.first()?, times.last()?);
    if !(hz.is_finite() && hz > 0.0) {
        return None;
    }
    let period = 1e9 / hz;
    let rows = ((last.saturating_sub(first)) as f64 / period).round();
    if rows >= max_rows as f64 {
        return None;
    }
    let rows = rows as usize + 1;
    let mut picks = Vec::with_capacity(rows);
    let (mut j, mut max, mut sum) = (0usize, 0u64, 0u128);
    for k in 0..rows {
        let at = first + (k as f64 * period).round() as u64;
        // Times are sorted: the nearest step only moves forward with the grid.
        while j + 1 < times.len() && times[j + 1].abs_diff(at) < times[j].abs_diff(at) {
            j += 1;
        }
        let error = times[j].abs_diff(at);
        max = max.max(error);
        sum += u128::from(error);
        picks.push(j);
    }
    Some(Grid { picks, max_error_ns: max, mean_error_ns: (sum / rows as u128) as u64 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_loop_that_kept_its_rate_is_its_own_grid() {
        // 30 Hz in whole nanoseconds (33,333,333 ns a step) with a little jitter.
        let times: Vec<u64> = (0..300u64).map(|k| 5_000 + k * 33_333_333 + (k % 3) * 1_000_000).collect();
        let g = grid(&times, 30.0, 10_000).unwrap();
        assert_eq!(g.picks, (0..300).collect::<Vec<_>>());
        assert_eq!((g.max_error_ns, g.mean_error_ns), (1_999_999, 999_983));
    }

    #[test]
    fn a_slowed_loop_repeats_steps_and_says_how_far_they_were() {
        // Ten steps at 10 Hz, then a stall: the next step comes 400 ms late, then 10 Hz again.
        let mut times: Vec<u64> = (0..10u64).map(|k| k * 100_000_000).collect();
        times.extend((0..5u64).map(|k| 1_300_000_000 + k * 100_000_000));
        let g = grid(&times, 10.0, 10_000).unwrap();
        // 0 … 1.7 s at 10 Hz: 18 rows; rows 10–12 (1.0, 1.1, 1.2 s) fall in the stall.
        assert_eq!(g.picks, vec![0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 10, 10, 11, 12, 13, 14]);
        assert_eq!(g.max_error_ns, 200_000_000);
        // Errors: 100 and 200 ms (rows 10, 11; a tie keeps the earlier step), 100 ms (row 12).
        assert_eq!(g.mean_error_ns, (100_000_000 + 200_000_000 + 100_000_000) / 18);
    }

    #[test]
    fn grids_that_cannot_be_drawn_are_refused() {
        assert_eq!(grid(&[], 30.0, 100), None);
        assert_eq!(grid(&[0, 1], 0.0, 100), None);
        assert_eq!(grid(&[0, 1], f64::NAN, 100), None);
        assert_eq!(grid(&[0, 3_600_000_000_000], 30.0, 1_000), None, "an hour's gap between two steps");
        assert_eq!(grid(&[7], 30.0, 1).unwrap(), Grid { picks: vec![0], max_error_ns: 0, mean_error_ns: 0 });
    }

    #[test]
    fn a_step_sees_the_newest_sample_at_or_before_it() {
        let s = [(10, 'a'), (20, 'b'), (20, 'c'), (30, 'd')];
        assert_eq!(newest(&s, 5), None);
        assert_eq!(newest(&s, 10), Some(&'a'));
        assert_eq!(newest(&s, 25), Some(&'c'));
        assert_eq!(newest(&s, 99), Some(&'d'));
        assert_eq!((newest_index(&s, 5), newest_index(&s, 20), newest_index(&s, 31)), (0, 2, 3));
        assert_eq!(newest::<u8>(&[], 1), None);
    }
}
