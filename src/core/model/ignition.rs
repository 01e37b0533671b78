//! Where the reactor can no longer be re-ignited, and how long a trip's cooling takes it there.
//!
//! At a constant U the CSTR has a saddle between its cold and its hot (or design) steady
//! states; the saddle's stable manifold, the **separatrix**, splits the (c, T) plane into the
//! states that go cold and those that go hot. The least cooling in range (the lower bound of U)
//! gives the reactor its best chance to re-ignite: for T above the coolant every other U only
//! removes more heat. So a state on the cold side of the least cooling's separatrix is past the
//! point of no return: no U in range re-ignites it (checked against switching policies in the
//! tests below and in docs/MODEL.md, "Past the point of no return"). With the shipped bounds
//! (U from 0) that separatrix runs through the u = 0 saddle at 400.8 K, not through the
//! 413.8 K saddle of u = 1: between the two, how much reactant the reactor holds decides.
//!
//! [`Separatrix::new`] traces the manifold once, off the real-time thread, by integrating the
//! model backwards in time from the saddle along its stable eigenvector, and keeps it as a
//! fixed table of the boundary's concentration at evenly spaced temperatures: the core's
//! per-sample test ([`Separatrix::extinguished`]) is a lookup, no allocation.
//! [`time_to_extinction`] integrates the model forwards under a given U (the trip's) until the
//! state crosses it: the operator's time to act while tripped.

use nalgebra::{SVector, Vector1, Vector2};

use super::Model;
use super::cstr::Cstr;
use crate::core::integrate::rk4_step;

/// Points of the separatrix's table.
pub const SEPARATRIX_POINTS: usize = 256;

/// The separatrix of the least cooling (see the module docs), as a table of the boundary's
/// dimensionless concentration x1 at evenly spaced dimensionless temperatures x2: a state at
/// x2 with x1 below the boundary goes cold. `Copy`, fixed size: it travels in the core's
/// settings and a SIGHUP's reconfiguration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Separatrix {
    /// The boundary's x1 at x2 = `x2_lo + i·dx2`.
    x1: [f64; SEPARATRIX_POINTS],
    x2_lo: f64,
    dx2: f64,
    /// The saddle it runs through.
    saddle: Vector2<f64>,
    /// The U it belongs to, dimensionless.
    u: f64,
}

impl Separatrix {
    /// The separatrix of `model` at the constant dimensionless input `u` (the lower bound of
    /// U); None when there is no saddle there (one steady state only: nothing to cross), or
    /// the manifold is not a boundary over temperature this table can hold.
    pub fn new(model: &Cstr, u: f64) -> Option<Separatrix> {
        let ss = model.steady_states(u);
        let uv = Vector1::new(u);
        let saddle = *ss.iter().find(|x| {
            let ev = model.jacobian(x, &uv).complex_eigenvalues();
            ev[0].im == 0.0 && ev[0].re * ev[1].re < 0.0
        })?;
        let j = model.jacobian(&saddle, &uv);
        // The stable eigenvalue and its eigenvector of the 2×2 Jacobian.
        let (a, b, c, d) = (j[(0, 0)], j[(0, 1)], j[(1, 0)], j[(1, 1)]);
        let tr = a + d;
        let disc = (tr * tr / 4.0 - (a * d - b * c)).sqrt();
        let lambda_s = tr / 2.0 - disc;
        let v = if b.abs() > (lambda_s - d).abs() {
            Vector2::new(b, lambda_s - a)
        } else {
            Vector2::new(lambda_s - d, c)
        };
        let v = v / v.norm();
        // The physical box: 0 ≤ c ≤ c0, the coolant up to well past the hot state.
        let inside = |x: &Vector2<f64>| {
            let c = x[0] + model.phi;
            let tt = x[1] + model.psi;
            (0.0..=1.0).contains(&c) && tt > model.psi_c && tt < 2.0 * model.psi
        };
        let mut pts: Vec<(f64, f64)> = vec![(saddle[1], saddle[0])];
        for sign in [1.0, -1.0] {
            let mut x = saddle + v * (sign * 1e-7);
            // Backwards in time, along the manifold: steps of a fixed length in the plane.
            let mut back = |_t: f64, y: &SVector<f64, 2>| -model.f(y, &uv);
            for _ in 0..200_000 {
                let speed = model.f(&x, &uv).norm();
                if !speed.is_finite() || speed == 0.0 {
                    break;
                }
                let h = (2e-5 / speed).min(1.0);
                let next = rk4_step(&mut back, 0.0, &x, h);
                if !inside(&next) {
                    break;
                }
                x = next;
                pts.push((x[1], x[0]));
            }
        }
        pts.sort_by(|p, q| p.0.total_cmp(&q.0));
        // A boundary over temperature: the concentration falls as the temperature rises.
        if pts.len() < 8 || pts.windows(2).any(|w| w[1].1 > w[0].1 + 1e-9) {
            return None;
        }
        let (x2_lo, x2_hi) = (pts[0].0, pts[pts.len() - 1].0);
        let dx2 = (x2_hi - x2_lo) / (SEPARATRIX_POINTS - 1) as f64;
        let mut x1 = [0.0; SEPARATRIX_POINTS];
        let mut k = 0;
        for (i, slot) in x1.iter_mut().enumerate() {
            let t = x2_lo + dx2 * i as f64;
            while k + 2 < pts.len() && pts[k + 1].0 < t {
                k += 1;
            }
            let (p, q) = (pts[k], pts[k + 1]);
            let w = if q.0 > p.0 { ((t - p.0) / (q.0 - p.0)).clamp(0.0, 1.0) } else { 0.0 };
            *slot = p.1 + w * (q.1 - p.1);
        }
        Some(Separatrix { x1, x2_lo, dx2, saddle, u })
    }

    /// The state `x` (dimensionless) lies on the cold side: under the least cooling it goes
    /// to the cold steady state, and so under any U in range. Below the table (where the
    /// boundary leaves the physical box at c = c0) every state is; above it (where the
    /// boundary reaches c = 0) none is. A lookup: no allocation.
    pub fn extinguished(&self, x: &Vector2<f64>) -> bool {
        let (t, c) = (x[1], x[0]);
        if !(t.is_finite() && c.is_finite()) {
            return false;
        }
        let pos = (t - self.x2_lo) / self.dx2;
        if pos < 0.0 {
            return true;
        }
        if pos >= (SEPARATRIX_POINTS - 1) as f64 {
            return false;
        }
        let i = pos as usize;
        let w = pos - i as f64;
        c < self.x1[i] + w * (self.x1[i + 1] - self.x1[i])
    }

    /// The saddle it runs through (dimensionless).
    pub fn saddle(&self) -> Vector2<f64> {
        self.saddle
    }

    /// The temperatures it spans (dimensionless x2): below the first every state is past it,
    /// above the last none.
    pub fn x2_span(&self) -> (f64, f64) {
        (self.x2_lo, self.x2_lo + self.dx2 * (SEPARATRIX_POINTS - 1) as f64)
    }

    /// The U it belongs to, dimensionless.
    pub fn u(&self) -> f64 {
        self.u
    }
}

/// Plant seconds from the state `x` (dimensionless) until, held at the constant dimensionless
/// input `u`, it crosses `sep` (0: it is past it already); None: not within `horizon_s`, or
/// the model leaves its domain. RK4 steps of 0.05 s of plant time, shorter where the model is
/// stiff (a runaway burning its reactant): a 1 h horizon is about 72,000 steps, a few
/// milliseconds, for the tokio side, never the real-time thread.
pub fn time_to_extinction(
    model: &Cstr,
    sep: &Separatrix,
    x: Vector2<f64>,
    u: f64,
    horizon_s: f64,
) -> Option<f64> {
    if sep.extinguished(&x) {
        return Some(0.0);
    }
    let tau_s = model.seconds_per_time_unit();
    let uv = Vector1::new(u);
    let mut f = |_t: f64, y: &SVector<f64, 2>| model.f(y, &uv);
    let (mut y, mut t_s) = (x, 0.0);
    while t_s < horizon_s {
        // RK4 is stable for |λ| h < 2.78: a step of at most one over the Jacobian's norm.
        let stiff = model.jacobian(&y, &uv).abs().row_sum().max() / tau_s;
        let h_s = 0.05f64.min(1.0 / stiff.max(1e-9));
        y = rk4_step(&mut f, 0.0, &y, h_s / tau_s);
        t_s += h_s;
        if !(model.in_domain(&y) && y[0].is_finite() && y[1].is_finite()) {
            return None;
        }
        if sep.extinguished(&y) {
            return Some(t_s);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::model::cstr::CstrPhysical;

    fn m() -> Cstr {
        CstrPhysical::default().groups()
    }

    /// Where `x` ends after `policy` ((plant seconds, u) in turn) and then `u_last` for 1,000 s
    /// (10 residence times): hot (above 430 K) or not. RK4 steps of 0.01 s (an ignition at
    /// a high c is stiff).
    fn ends_hot(m: &Cstr, x: Vector2<f64>, policy: &[(f64, f64)], u_last: f64) -> bool {
        let mut y = x;
        let h = 0.01 / m.seconds_per_time_unit();
        for &(secs, u) in policy.iter().chain([(1000.0, u_last)].iter()) {
            let uv = Vector1::new(u);
            let mut f = |_t: f64, z: &SVector<f64, 2>| m.f(z, &uv);
            for _ in 0..(secs / 0.01).round() as u64 {
                y = rk4_step(&mut f, 0.0, &y, h);
            }
        }
        m.temperature(y[1]) > 430.0
    }

    /// The u = 0 separatrix runs through the u = 0 saddle (400.813 K, 4.57644e-6 mol/cm³,
    /// docs/MODEL.md) and spans about 397–423 K; on either side of it, away from it by
    /// 1 % of c0, the model under u = 0 goes where the table says, on a grid over 380–440 K.
    #[test]
    fn the_separatrix_splits_the_states_that_go_cold_from_those_that_go_hot() {
        let m = m();
        let s = Separatrix::new(&m, 0.0).unwrap();
        let sd = s.saddle();
        assert!((m.temperature(sd[1]) - 400.813).abs() < 5e-3, "{}", m.temperature(sd[1]));
        assert!((m.concentration(sd[0]) / 4.57644e-6 - 1.0).abs() < 1e-3);
        let (lo, hi) = s.x2_span();
        let (lo_k, hi_k) = (m.temperature(lo), m.temperature(hi));
        assert!((390.0..400.0).contains(&lo_k) && (415.0..430.0).contains(&hi_k), "{lo_k}..{hi_k}");
        let mut checked = 0;
        for ti in 0..=15 {
            let t_k = 380.0 + 4.0 * ti as f64;
            for ci in 0..=10 {
                let c = m.scales.c0 * ci as f64 / 10.0;
                let x = m.to_state(c, t_k);
                let near = [-0.01, 0.01].iter().any(|d| {
                    let y = Vector2::new(x[0] + d, x[1]);
                    s.extinguished(&y) != s.extinguished(&x)
                });
                if near {
                    continue;
                }
                checked += 1;
                assert_eq!(!s.extinguished(&x), ends_hot(&m, x, &[], 0.0), "{t_k} K, c {c:e}");
            }
        }
        assert!(checked > 120, "{checked}");
    }

    /// The claim of the alarm: from the cold side no U in range re-ignites the reactor. Every
    /// policy of cooling (u = 3 or u = 1) for a while and then none, from states just on the
    /// cold side, ends cold; from just on the hot side, u = 0 re-ignites. (Cooling first only
    /// moves the state further in: lower T, and the reactant it gains burns too slowly to
    /// bring the heat back.)
    #[test]
    fn past_the_separatrix_no_u_in_range_re_ignites_the_reactor() {
        let m = m();
        let s = Separatrix::new(&m, 0.0).unwrap();
        for t_k in [398.0, 402.0, 406.0, 410.0, 414.0, 418.0] {
            // The boundary's c at t_k, by bisection on the table.
            let (mut lo, mut hi) = (0.0, m.scales.c0);
            for _ in 0..60 {
                let c = 0.5 * (lo + hi);
                if s.extinguished(&m.to_state(c, t_k)) {
                    lo = c;
                } else {
                    hi = c;
                }
            }
            let cold = m.to_state(lo * 0.97, t_k);
            let hot = m.to_state((hi * 1.03).min(m.scales.c0), t_k);
            assert!(s.extinguished(&cold) && !s.extinguished(&hot));
            assert!(ends_hot(&m, hot, &[], 0.0), "{t_k} K just on the hot side");
            for secs in [0.1, 0.5, 2.0, 5.0, 10.0, 30.0] {
                for u in [3.0, 1.0] {
                    assert!(!ends_hot(&m, cold, &[(secs, u)], 0.0), "{t_k} K, {u} for {secs} s");
                    let pulses = [(secs, 0.0), (secs, u), (secs, 0.0), (secs, u)];
                    assert!(!ends_hot(&m, cold, &pulses, 0.0), "{t_k} K, pulses of {secs} s");
                }
            }
        }
    }

    /// From the design point held at maximum cooling (u = 3, the trip's U) the reactor is past
    /// the point of no return after about 38 s (the attack run: "about 40 s").
    #[test]
    fn the_trips_cooling_takes_the_design_point_past_it_in_about_38_s() {
        let m = m();
        let s = Separatrix::new(&m, 0.0).unwrap();
        let t = time_to_extinction(&m, &s, Vector2::zeros(), 3.0, 3600.0).unwrap();
        assert!((35.0..42.0).contains(&t), "{t} s");
        // Held at U^d it stays at the design point: never.
        assert_eq!(time_to_extinction(&m, &s, Vector2::zeros(), 1.0, 600.0), None);
        // The cold steady state is past it already.
        let cold = m.steady_states(1.0)[0];
        assert_eq!(time_to_extinction(&m, &s, cold, 3.0, 10.0), Some(0.0));
        assert!(!s.extinguished(&Vector2::new(f64::NAN, 0.0)));
    }

    #[test]
    fn no_saddle_no_separatrix() {
        // At maximum cooling the only steady state is the cold one.
        assert_eq!(Separatrix::new(&m(), 3.0), None);
    }
}
