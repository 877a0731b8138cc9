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

#[cfg(test)]
mod tests {
    use super::*;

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
