//! Latency figures shared by both daemons: one histogram set-up, so that the controller's
//! wakeup and execution times and the plant's round trip are recorded alike and their
//! percentiles compare.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// Percentiles of a latency, µs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest.
    pub max: f64,
    /// Mean.
    pub mean: f64,
    /// Values recorded.
    pub count: u64,
}

/// Percentiles of a histogram of ns values, in µs.
pub fn percentiles(h: &Histogram<u64>) -> Percentiles {
    let us = |ns: u64| ns as f64 / 1000.0;
    if h.is_empty() {
        return Percentiles::default();
    }
    Percentiles {
        p50: us(h.value_at_quantile(0.5)),
        p99: us(h.value_at_quantile(0.99)),
        p999: us(h.value_at_quantile(0.999)),
        max: us(h.max()),
        mean: h.mean() / 1000.0,
        count: h.len(),
    }
}

/// A histogram of latencies in ns, as both daemons keep them: 1 ns to 1 h at 3 significant
/// digits (values beyond are clamped by `saturating_record`), so their percentiles compare.
pub fn latency_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 3_600_000_000_000, 3).expect("static histogram bounds")
}

/// The upper bounds of [`Buckets`], ns: around a 1 ms period, finer below it (a wakeup's
/// latency is tens of µs on a quiet host) and coarse up to a stall of a second.
pub const BUCKET_BOUNDS_NS: [u64; 15] = [
    5_000,
    10_000,
    20_000,
    50_000,
    100_000,
    200_000,
    500_000,
    1_000_000,
    2_000_000,
    5_000_000,
    10_000_000,
    50_000_000,
    100_000_000,
    500_000_000,
    1_000_000_000,
];

/// A cumulative latency histogram on fixed bounds ([`BUCKET_BOUNDS_NS`]), as a Prometheus
/// histogram exports it. `Copy` and fixed-size: published whole through a `watch` channel.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Buckets {
    /// Values ≤ each bound (not cumulative: `counts[i]` is the values in (bound i-1, bound i]);
    /// the last one is beyond the largest bound.
    pub counts: [u64; BUCKET_BOUNDS_NS.len() + 1],
    /// Sum of the values, ns.
    pub sum_ns: u64,
    /// Values recorded.
    pub count: u64,
}

impl Buckets {
    /// Record `ns`.
    pub fn record(&mut self, ns: u64) {
        let i = BUCKET_BOUNDS_NS.partition_point(|&b| b < ns);
        self.counts[i] += 1;
        self.sum_ns = self.sum_ns.saturating_add(ns);
        self.count += 1;
    }

    /// (upper bound s, values ≤ it) for each bound, cumulative, as Prometheus's `le` buckets
    /// (the `+Inf` one is [`Buckets::count`]).
    pub fn cumulative(&self) -> impl Iterator<Item = (f64, u64)> + '_ {
        BUCKET_BOUNDS_NS.iter().zip(self.counts.iter()).scan(0u64, |acc, (&b, &n)| {
            *acc += n;
            Some((b as f64 * 1e-9, *acc))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_put_a_value_on_its_bound_in_that_bucket_and_add_up() {
        let mut b = Buckets::default();
        for ns in [1, 5_000, 5_001, 1_000_000, 2_000_000_000] {
            b.record(ns);
        }
        let c: Vec<(f64, u64)> = b.cumulative().collect();
        assert_eq!(c[0], (5e-6, 2), "1 ns and 5 µs are ≤ 5 µs");
        assert_eq!(c[1].1, 3);
        assert_eq!(c[7], (1e-3, 4));
        assert_eq!(c.last().unwrap().1, 4, "2 s is only in +Inf");
        assert_eq!(b.count, 5);
        assert_eq!(b.sum_ns, 1 + 5_000 + 5_001 + 1_000_000 + 2_000_000_000);
    }
}
