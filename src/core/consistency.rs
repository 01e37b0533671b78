//! Filter-consistency monitoring: the normalised innovation squared (NIS) over a sliding
//! window against its χ² bound (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications
//! to Tracking and Navigation*, §5.4), and a two-sided CUSUM on the normalised innovation
//! for a bias (Page's test; Basseville & Nikiforov, *Detection of Abrupt Changes*, §2.2).
//!
//! For a consistent filter the normalised innovations z = r/√S, S = h_x P h_xᵀ + R, are
//! white with unit variance: Σ z² over W samples is χ²_W. An overconfident filter (P too
//! small for its real error) inflates it. A biased one (an estimate off by more than its P
//! admits — the filter of the paper once P has faded, after a stall or a drift) barely does:
//! a bias b adds only W·b²/R. It shows in the mean of z, and Page's CUSUM
//! g⁺ ← max(0, g⁺ + z − κ), g⁻ ← max(0, g⁻ − z − κ), alarm when either exceeds h, finds a
//! mean shift of 2κ in about h/κ samples while a consistent filter runs for ~e^(2κh)/(2κ²)
//! samples between false alarms — far better than the mean of a sliding window at the same
//! false-alarm rate (a 15 K bias under error model I's 46 K is a shift of 0.33σ). Only the
//! upper side of the NIS test is acted on: a filter more cautious than it needs to be (the
//! paper's M is a bandwidth choice) is not a fault.
//!
//! The window is a fixed ring allocated once; a test runs on every sample once the window is
//! full. A detection needs the bound exceeded on `persist` samples running (a sustained
//! inconsistency, not one excursion of the sliding sum), and after it the window starts
//! again, so one inconsistency is one event.

/// Which test fired.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Inconsistency {
    /// Σ z² above the χ²_W bound: the filter's P is too small for its errors.
    Overconfident,
    /// The CUSUM of z crossed its threshold: the innovations have a mean, the estimate a bias.
    Biased,
}

impl Inconsistency {
    /// Name for logs and stats.
    pub fn as_str(self) -> &'static str {
        match self {
            Inconsistency::Overconfident => "overconfident",
            Inconsistency::Biased => "biased",
        }
    }
}

/// The statistics of the last full window, for telemetry and logs (`filled` false: no window
/// has filled yet, and the means are not figures).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WindowStats {
    /// Σ z² / W (1 for a consistent filter).
    pub mean_nis: f64,
    /// Σ z / √W (N(0, 1) for a consistent filter).
    pub mean_z: f64,
    /// The larger of the two CUSUM statistics (alarm at h).
    pub cusum: f64,
    /// A window has filled since the monitor started.
    pub filled: bool,
}

/// Page's two-sided CUSUM on the normalised innovation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cusum {
    /// κ, the allowance: half the shift to detect, in units of σ.
    pub allowance: f64,
    /// h, the threshold.
    pub threshold: f64,
}

/// The sliding-window NIS test and the bias CUSUM.
#[derive(Debug)]
pub struct ConsistencyMonitor {
    ring: Box<[f64]>,
    head: usize,
    len: usize,
    sum_z: f64,
    sum_z2: f64,
    nis_bound: f64,
    /// √W, for the mean z of a full window (once, not at every sample).
    sqrt_w: f64,
    persist: u32,
    exceeded: u32,
    cusum: Cusum,
    g_hi: f64,
    g_lo: f64,
    last: WindowStats,
}

impl Clone for ConsistencyMonitor {
    fn clone(&self) -> Self {
        ConsistencyMonitor { ring: self.ring.clone(), ..*self }
    }

    /// Into a monitor of the same window without allocating (the bank's second filter is a
    /// copy of the first, `core::bank`); another window is cloned anew.
    fn clone_from(&mut self, other: &Self) {
        if self.ring.len() != other.ring.len() {
            *self = other.clone();
            return;
        }
        let mut ring = std::mem::take(&mut self.ring);
        ring.copy_from_slice(&other.ring);
        *self = ConsistencyMonitor { ring, ..*other };
    }
}

impl ConsistencyMonitor {
    /// A monitor with the NIS test over `window` samples (≥ 2) at significance `alpha`
    /// (0 < α < 0.5), firing after `persist` (≥ 1) exceedances in a row, and the bias test
    /// `cusum`.
    pub fn new(window: usize, alpha: f64, persist: u32, cusum: Cusum) -> Self {
        let w = window.max(2);
        ConsistencyMonitor {
            ring: vec![0.0; w].into_boxed_slice(),
            head: 0,
            len: 0,
            sum_z: 0.0,
            sum_z2: 0.0,
            nis_bound: chi2_quantile(1.0 - alpha, w as f64),
            sqrt_w: (w as f64).sqrt(),
            persist: persist.max(1),
            exceeded: 0,
            cusum,
            g_hi: 0.0,
            g_lo: 0.0,
            last: WindowStats::default(),
        }
    }

    /// The last full window's statistics.
    pub fn last(&self) -> WindowStats {
        self.last
    }

    /// Forget the window (after the filter was reset or inflated).
    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
        self.sum_z = 0.0;
        self.sum_z2 = 0.0;
        self.exceeded = 0;
        self.g_hi = 0.0;
        self.g_lo = 0.0;
    }

    /// Take one innovation r with its variance s (> 0). A non-finite z (s = 0, r = ∞) counts
    /// as a very large one, so a filter whose innovations overflow is flagged, not skipped.
    pub fn observe(&mut self, r: f64, s: f64) -> Option<Inconsistency> {
        self.observe_normalised(r / s.sqrt(), r)
    }

    /// As [`ConsistencyMonitor::observe`], with z = r/√s already at hand (the estimator's
    /// process-noise gate takes the same z).
    #[inline]
    pub fn observe_normalised(&mut self, mut z: f64, r: f64) -> Option<Inconsistency> {
        if !z.is_finite() {
            z = if r.is_sign_negative() { -1e6 } else { 1e6 };
        }
        let w = self.ring.len();
        if self.len == w {
            let old = self.ring[self.head];
            self.sum_z -= old;
            self.sum_z2 -= old * old;
        } else {
            self.len += 1;
        }
        // The CUSUM runs from the first sample; a huge z counts as a huge one.
        let zc = z.clamp(-1e3, 1e3);
        self.g_hi = (self.g_hi + zc - self.cusum.allowance).max(0.0);
        self.g_lo = (self.g_lo - zc - self.cusum.allowance).max(0.0);
        let cusum = self.g_hi.max(self.g_lo);
        self.last.cusum = cusum;
        if cusum > self.cusum.threshold {
            self.clear();
            return Some(Inconsistency::Biased);
        }
        self.ring[self.head] = z;
        self.sum_z += z;
        self.sum_z2 += z * z;
        self.head += 1;
        if self.head == w {
            self.head = 0;
            // Once per window: the running sums again from the ring, so the subtraction's
            // round-off never accumulates.
            self.sum_z = self.ring.iter().sum();
            self.sum_z2 = self.ring.iter().map(|z| z * z).sum();
        }
        if self.len < w {
            return None;
        }
        let wf = w as f64;
        self.last = WindowStats {
            mean_nis: self.sum_z2 / wf,
            mean_z: self.sum_z / self.sqrt_w,
            cusum,
            filled: true,
        };
        self.exceeded = if self.sum_z2 > self.nis_bound { self.exceeded + 1 } else { 0 };
        if self.exceeded < self.persist {
            return None;
        }
        self.clear();
        Some(Inconsistency::Overconfident)
    }
}

/// The standard normal quantile Φ⁻¹(p), 0 < p < 1 (P. J. Acklam's rational approximation,
/// relative error below 1.2e-9).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.38357751867269e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] =
        [7.784695709041462e-3, 3.224671290700398e-1, 2.445134137142996, 3.754408661907416];
    if !(p > 0.0 && p < 1.0) {
        return if p <= 0.0 { f64::NEG_INFINITY } else { f64::INFINITY };
    }
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// The χ² quantile with `k` degrees of freedom at probability p (Wilson–Hilferty: χ²/k is
/// close to the cube of a normal with mean 1 − 2/(9k) and variance 2/(9k); within 1 % of
/// the tables for k ≥ 10 at p ≤ 0.999, closer as k grows; the windows here are ≥ 10).
pub fn chi2_quantile(p: f64, k: f64) -> f64 {
    let z = normal_quantile(p);
    let v = 2.0 / (9.0 * k);
    k * (1.0 - v + z * v.sqrt()).powi(3)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn quantiles_match_the_tables() {
        // Φ⁻¹: Abramowitz & Stegun, Table 26.1 (1.959964 at 0.975, 3.090232 at 0.999,
        // 3.719016 at 0.9999).
        for (p, z) in [(0.975, 1.959964), (0.999, 3.090232), (0.9999, 3.719016), (0.5, 0.0)] {
            assert!((normal_quantile(p) - z).abs() < 1e-5, "Φ⁻¹({p}) = {}", normal_quantile(p));
            assert!((normal_quantile(1.0 - p) + z).abs() < 1e-5);
        }
        // χ² upper points: NIST/SEMATECH e-Handbook, Table 1.3.6.7.4 (k = 100: 135.807 at
        // 0.99, 149.449 at 0.999; k = 10: 29.588 at 0.999).
        for (p, k, x) in [(0.99, 100.0, 135.807), (0.999, 100.0, 149.449), (0.999, 10.0, 29.588)] {
            let q = chi2_quantile(p, k);
            assert!((q - x).abs() < 0.01 * x, "χ²({p}, {k}) = {q}, table {x}");
        }
    }

    fn normal_stream(seed: u64) -> impl FnMut() -> f64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        move || StandardNormal.sample(&mut rng)
    }

    const CUSUM: Cusum = Cusum { allowance: 0.15, threshold: 40.0 };

    #[test]
    fn a_consistent_filter_is_left_alone() {
        // α = 1e-5 per NIS test over W = 300 with 30 in a row, CUSUM κ = 0.15, h = 40 (the
        // shipped settings): 200 000 white innovations (40 runs of 500 s at 0.1 s) and no
        // alarm. Page's test alone runs ~2.5e6 samples between false alarms at these settings
        // (Siegmund's approximation, two-sided).
        let mut m = ConsistencyMonitor::new(300, 1e-5, 30, CUSUM);
        let mut z = normal_stream(1);
        let s: f64 = 0.0173; // (σ/T0)² of error model I at T^d
        let fired = (0..200_000).filter(|_| m.observe(z() * s.sqrt(), s).is_some()).count();
        assert_eq!(fired, 0);
    }

    #[test]
    fn the_window_is_no_figure_until_it_has_filled() {
        let mut m = ConsistencyMonitor::new(300, 1e-5, 30, CUSUM);
        let mut z = normal_stream(3);
        for _ in 0..299 {
            m.observe(z(), 1.0);
        }
        assert!(!m.last().filled, "299 of 300 samples: {:?}", m.last());
        m.observe(z(), 1.0);
        let w = m.last();
        assert!(w.filled && (w.mean_nis - 1.0).abs() < 0.3, "{w:?}");
        // A reset forgets the window, not the last full one's figures.
        m.clear();
        assert_eq!(m.last(), w);
    }

    #[test]
    fn a_bias_and_an_overconfidence_are_found() {
        let s: f64 = 0.0173;
        let mut z = normal_stream(2);
        // A 15 K bias under error model I's 46 K (0.33σ): about h/(δ − κ) ≈ 220 samples.
        let mut m = ConsistencyMonitor::new(300, 1e-5, 30, CUSUM);
        let bias = 15.0 / 350.0;
        let at = (0..1000).position(|_| m.observe(z() * s.sqrt() + bias, s).is_some());
        assert!(matches!(at, Some(k) if (100..400).contains(&k)), "{at:?}");
        // … either sign.
        let mut m = ConsistencyMonitor::new(300, 1e-5, 30, CUSUM);
        let found = (0..1000).find_map(|_| m.observe(z() * s.sqrt() - bias, s));
        assert_eq!(found, Some(Inconsistency::Biased));
        // Errors twice what P admits: Σ z² ≈ 4W, no mean (the CUSUM, a random walk of
        // twice the step, may see it first; without it, the NIS test does at W + persist).
        let mut m = ConsistencyMonitor::new(300, 1e-5, 30, CUSUM);
        assert!((0..1000).find_map(|_| m.observe(2.0 * z() * s.sqrt(), s)).is_some());
        let lax = Cusum { allowance: 0.15, threshold: 1e9 };
        let mut m = ConsistencyMonitor::new(300, 1e-5, 30, lax);
        let at = (0..1000).position(|_| m.observe(2.0 * z() * s.sqrt(), s).is_some());
        assert_eq!(at, Some(299 + 29));
        assert_eq!(m.observe(0.0, 1.0), None);
        // Non-finite: flagged, not skipped.
        let mut m = ConsistencyMonitor::new(10, 1e-4, 1, CUSUM);
        assert!((0..10).find_map(|_| m.observe(1.0, 0.0)).is_some());
        // After a detection the window and the CUSUM start over.
        assert_eq!(m.observe(0.0, 1.0), None);
        assert_eq!(m.last().cusum, 0.0);
        // With persistence, an NIS detection waits for that many exceedances in a row.
        let mut m = ConsistencyMonitor::new(10, 1e-4, 5, lax);
        let at =
            (0..20).position(|i| m.observe(if i % 2 == 0 { 1e3 } else { -1e3 }, 1.0).is_some());
        assert_eq!(at, Some(9 + 4));
    }
}
