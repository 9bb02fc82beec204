//! Latency statistics in bounded memory: the one percentile helper.
//!
//! Owns [`Histogram`], a log-linear histogram of durations (16 sub-buckets
//! per power of two, so any percentile it reports is within 1/16 = 6.25 %
//! of the true sample, from 1 ns to about 584 years) whose size never grows
//! with the number of samples: a daemon left running for weeks keeps the
//! same few kilobytes for each of its latency figures. The exact minimum,
//! maximum, count and sum are kept beside the buckets. Never reads a clock.

use std::time::Duration;

/// Sub-buckets per power of two (a power of two itself).
const SUB: usize = 16;
const SUB_BITS: u32 = SUB.trailing_zeros();
/// Powers of two of u64 nanoseconds above the linear range.
const BUCKETS: usize = (64 - SUB_BITS as usize + 1) * SUB;

/// Durations counted by magnitude.
#[derive(Clone, Debug)]
pub struct Histogram {
    counts: Box<[u64; BUCKETS]>,
    n: u64,
    sum_ns: u128,
    min_ns: u64,
    max_ns: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            counts: Box::new([0; BUCKETS]),
            n: 0,
            sum_ns: 0,
            min_ns: u64::MAX,
            max_ns: 0,
        }
    }
}

/// The bucket of `v`: values below `SUB` have one each; above, each power
/// of two is split into `SUB` equal parts.
fn bucket_of(v: u64) -> usize {
    if v < SUB as u64 {
        return v as usize;
    }
    let msb = 63 - v.leading_zeros();
    let shift = msb - SUB_BITS;
    let sub = ((v >> shift) as usize) & (SUB - 1);
    ((shift as usize + 1) << SUB_BITS) | sub
}

/// The largest value in bucket `b` (what a percentile in it reports, so a
/// reported p99 is never below the true one by more than the bucket).
fn bucket_top(b: usize) -> u64 {
    if b < SUB {
        return b as u64;
    }
    let shift = (b >> SUB_BITS) as u32 - 1;
    let sub = (b & (SUB - 1)) as u64;
    let low = (SUB as u64 | sub) << shift;
    low + ((1u64 << shift) - 1)
}

impl Histogram {
    pub fn new() -> Histogram {
        Histogram::default()
    }

    /// Counts one duration.
    pub fn record(&mut self, d: Duration) {
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        self.counts[bucket_of(ns)] += 1;
        self.n += 1;
        self.sum_ns += u128::from(ns);
        self.min_ns = self.min_ns.min(ns);
        self.max_ns = self.max_ns.max(ns);
    }

    /// Samples counted.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// The longest sample (zero when empty).
    pub fn max(&self) -> Duration {
        Duration::from_nanos(self.max_ns)
    }

    /// The mean (zero when empty).
    pub fn mean(&self) -> Duration {
        if self.n == 0 {
            return Duration::ZERO;
        }
        Duration::from_nanos(u64::try_from(self.sum_ns / u128::from(self.n)).unwrap_or(u64::MAX))
    }

    /// The nearest-rank percentile `p` (0..=100), to the top of its bucket
    /// and never above the largest sample; zero when empty.
    pub fn percentile(&self, p: f64) -> Duration {
        if self.n == 0 {
            return Duration::ZERO;
        }
        let rank = ((p.clamp(0.0, 100.0) / 100.0) * self.n as f64)
            .ceil()
            .max(1.0) as u64;
        let mut seen = 0;
        for (b, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                let v = bucket_top(b).clamp(self.min_ns, self.max_ns);
                return Duration::from_nanos(v);
            }
        }
        Duration::from_nanos(self.max_ns)
    }

    /// Adds another histogram's samples.
    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(other.counts.iter()) {
            *a += b;
        }
        self.n += other.n;
        self.sum_ns += other.sum_ns;
        self.min_ns = self.min_ns.min(other.min_ns);
        self.max_ns = self.max_ns.max(other.max_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_contiguous_and_ordered() {
        let mut last = 0;
        for v in (0..5000u64).chain([u64::MAX / 3, u64::MAX - 1, u64::MAX]) {
            let b = bucket_of(v);
            assert!(b < BUCKETS, "{v}");
            assert!(b >= last || v > 5000, "{v}");
            last = b;
            assert!(bucket_top(b) >= v, "{v} above the top of its bucket");
            if b > 0 {
                assert!(bucket_top(b - 1) < v, "{v} belongs to an earlier bucket");
            }
        }
    }

    #[test]
    fn percentiles_are_within_a_sixteenth_of_the_exact_ones() {
        let mut h = Histogram::new();
        let mut exact: Vec<u64> = (1..=10_000u64).map(|k| k * k * 37 % 1_000_003).collect();
        for &v in &exact {
            h.record(Duration::from_nanos(v));
        }
        exact.sort_unstable();
        for p in [1.0, 50.0, 90.0, 99.0, 99.9, 100.0] {
            let rank = ((p / 100.0) * exact.len() as f64).ceil() as usize;
            let want = exact[rank - 1] as f64;
            let got = h.percentile(p).as_nanos() as f64;
            assert!(
                got >= want && got <= want * (1.0 + 1.0 / 16.0) + 1.0,
                "p{p}: {got} vs {want}"
            );
        }
        assert_eq!(h.max(), Duration::from_nanos(*exact.last().expect("max")));
        assert_eq!(h.count(), 10_000);
    }

    #[test]
    fn an_empty_histogram_says_zero_and_merging_adds() {
        let mut a = Histogram::new();
        assert_eq!(a.percentile(99.0), Duration::ZERO);
        assert_eq!(a.mean(), Duration::ZERO);
        let mut b = Histogram::new();
        b.record(Duration::from_millis(3));
        a.record(Duration::from_millis(1));
        a.merge(&b);
        assert_eq!(a.count(), 2);
        assert_eq!(a.max(), Duration::from_millis(3));
        assert_eq!(a.mean(), Duration::from_millis(2));
    }
}
