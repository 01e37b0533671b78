//! The continuous stirred tank reactor of the paper, Eqs. (27)–(31).
//!
//! Physical parameters (CGS, as in the paper) are reduced once to the dimensionless groups of
//! Eqs. (30)–(31); the filter, the controller and the plant simulator all use [`Cstr`].
//! The reconstructed parameter set, where each value comes from, and the steady states:
//! docs/MODEL.md.

use nalgebra::{SMatrix, SVector, Vector2};
use serde::{Deserialize, Serialize};

use super::Model;
use super::augmented::Parametric;

/// Physical parameters of the reactor, CGS units as in the paper (units in the field names).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CstrPhysical {
    /// V/q, the residence time.
    pub residence_time_s: f64,
    /// c0, the feed concentration.
    pub feed_concentration_mol_cm3: f64,
    /// T0, the feed temperature.
    pub feed_temperature_k: f64,
    /// Tc, the coolant temperature.
    pub coolant_temperature_k: f64,
    /// K, the frequency factor of the rate constant.
    pub frequency_factor_per_s: f64,
    /// E_A (activation energy over the gas constant).
    pub activation_temperature_k: f64,
    /// J = −ΔH/(ρ Cp), the adiabatic heat group.
    pub adiabatic_heat_k_cm3_mol: f64,
    /// k = U^d A_R/(ρ Cp q), the heat-removal group at U = U^d (dimensionless).
    pub heat_removal_group: f64,
    /// U^d, the steady (design) heat-transfer coefficient.
    pub design_u_cal_cm2_s_k: f64,
    /// c^d, the desired concentration.
    pub desired_concentration_mol_cm3: f64,
    /// T^d, the desired temperature.
    pub desired_temperature_k: f64,
}

impl Default for CstrPhysical {
    /// The reconstructed set of docs/MODEL.md, "The parameter set".
    fn default() -> Self {
        CstrPhysical {
            residence_time_s: 100.0,
            feed_concentration_mol_cm3: 6.521540e-6,
            feed_temperature_k: 350.0,
            coolant_temperature_k: 350.0,
            frequency_factor_per_s: 7.86e12,
            activation_temperature_k: 14090.0,
            adiabatic_heat_k_cm3_mol: 2.612335e7,
            heat_removal_group: 0.5,
            design_u_cal_cm2_s_k: 5e-4,
            desired_concentration_mol_cm3: 1.531e-7,
            desired_temperature_k: 460.91,
        }
    }
}

impl CstrPhysical {
    /// The dimensionless groups of Eqs. (30)–(31).
    pub fn groups(&self) -> Cstr {
        Cstr {
            phi: self.desired_concentration_mol_cm3 / self.feed_concentration_mol_cm3,
            psi: self.desired_temperature_k / self.feed_temperature_k,
            theta: (self.residence_time_s * self.frequency_factor_per_s).ln(),
            e0: self.activation_temperature_k / self.feed_temperature_k,
            l: -self.adiabatic_heat_k_cm3_mol * self.feed_concentration_mol_cm3
                / self.feed_temperature_k,
            psi_c: self.coolant_temperature_k / self.feed_temperature_k,
            k: self.heat_removal_group,
            scales: Scales {
                c0: self.feed_concentration_mol_cm3,
                t0: self.feed_temperature_k,
                c_d: self.desired_concentration_mol_cm3,
                t_d: self.desired_temperature_k,
                u_d: self.design_u_cal_cm2_s_k,
                residence_time_s: self.residence_time_s,
            },
        }
    }

    /// Every field that must be finite and positive, by name, for config validation.
    pub fn positive_fields(&self) -> [(&'static str, f64); 11] {
        [
            ("residence_time_s", self.residence_time_s),
            ("feed_concentration_mol_cm3", self.feed_concentration_mol_cm3),
            ("feed_temperature_k", self.feed_temperature_k),
            ("coolant_temperature_k", self.coolant_temperature_k),
            ("frequency_factor_per_s", self.frequency_factor_per_s),
            ("activation_temperature_k", self.activation_temperature_k),
            ("adiabatic_heat_k_cm3_mol", self.adiabatic_heat_k_cm3_mol),
            ("heat_removal_group", self.heat_removal_group),
            ("design_u_cal_cm2_s_k", self.design_u_cal_cm2_s_k),
            ("desired_concentration_mol_cm3", self.desired_concentration_mol_cm3),
            ("desired_temperature_k", self.desired_temperature_k),
        ]
    }
}

/// The scales that map the dimensionless variables back to physical ones.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scales {
    /// c0, mol/cm³.
    pub c0: f64,
    /// T0, K.
    pub t0: f64,
    /// c^d, mol/cm³.
    pub c_d: f64,
    /// T^d, K.
    pub t_d: f64,
    /// U^d, cal/(cm² s K).
    pub u_d: f64,
    /// V/q, s.
    pub residence_time_s: f64,
}

/// The CSTR in dimensionless form: x1 = (c − c^d)/c0, x2 = (T − T^d)/T0, u = U/U^d, τ = q t/V.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cstr {
    /// φ = c^d/c0.
    pub phi: f64,
    /// ψ = T^d/T0.
    pub psi: f64,
    /// θ = ln(V K/q).
    pub theta: f64,
    /// E0 = E_A/T0.
    pub e0: f64,
    /// L = −J c0/T0 (negative: exothermic).
    pub l: f64,
    /// ψc = Tc/T0.
    pub psi_c: f64,
    /// k = U^d A_R/(ρ Cp q).
    pub k: f64,
    /// Physical scales.
    pub scales: Scales,
}

/// Indices of the CSTR parameters that can be estimated by state augmentation.
pub mod param {
    /// k, the heat-removal group.
    pub const K: usize = 0;
    /// θ = ln(V K/q).
    pub const THETA: usize = 1;
    /// E0 = E_A/T0.
    pub const E0: usize = 2;
    /// L, the heat-of-reaction group.
    pub const L: usize = 3;
    /// Names, in index order, as used in configs.
    pub const NAMES: [&str; 4] = ["k", "theta", "e0", "l"];
}

impl Cstr {
    /// exp(θ − E0/(x2 + ψ)): the reaction-rate factor.
    #[inline]
    fn rate(&self, x2: f64) -> f64 {
        (self.theta - self.e0 / (x2 + self.psi)).exp()
    }

    /// Dimensionless state of a physical (c, T).
    pub fn to_state(&self, c_mol_cm3: f64, t_k: f64) -> Vector2<f64> {
        let s = &self.scales;
        Vector2::new((c_mol_cm3 - s.c_d) / s.c0, (t_k - s.t_d) / s.t0)
    }

    /// Concentration (mol/cm³) of a dimensionless x1.
    pub fn concentration(&self, x1: f64) -> f64 {
        self.scales.c_d + self.scales.c0 * x1
    }

    /// Temperature (K) of a dimensionless x2.
    pub fn temperature(&self, x2: f64) -> f64 {
        self.scales.t_d + self.scales.t0 * x2
    }

    /// Dimensionless x2 of a temperature (K); also maps a measured temperature to y.
    pub fn x2_of_temperature(&self, t_k: f64) -> f64 {
        (t_k - self.scales.t_d) / self.scales.t0
    }

    /// u = U/U^d.
    pub fn u_of(&self, u_cal_cm2_s_k: f64) -> f64 {
        u_cal_cm2_s_k / self.scales.u_d
    }

    /// U = u U^d.
    pub fn u_physical(&self, u: f64) -> f64 {
        u * self.scales.u_d
    }

    /// The steady states at a constant u, sorted by temperature, each with its Jacobian.
    ///
    /// From f1 = 0, x1 + φ = 1/(1 + r); substituting in f2 = 0 leaves one equation in T, which
    /// is bracketed on a fine grid and refined by bisection.
    pub fn steady_states(&self, u: f64) -> Vec<Vector2<f64>> {
        let g = |tt: f64| {
            // tt = x2 + ψ
            let r = (self.theta - self.e0 / tt).exp();
            1.0 - tt - self.l * r / (1.0 + r) - self.k * (tt - self.psi_c) * u
        };
        let (lo, hi, n) = (0.5, 3.0, 25_000);
        let mut out = Vec::new();
        let step = (hi - lo) / n as f64;
        let mut a = lo;
        let mut ga = g(a);
        for i in 1..=n {
            let b = lo + step * i as f64;
            let gb = g(b);
            if ga == 0.0 || ga.signum() != gb.signum() {
                let (mut l, mut r, mut gl) = (a, b, ga);
                for _ in 0..100 {
                    let m = 0.5 * (l + r);
                    let gm = g(m);
                    if gm.signum() == gl.signum() {
                        l = m;
                        gl = gm;
                    } else {
                        r = m;
                    }
                }
                let tt = 0.5 * (l + r);
                let rr = (self.theta - self.e0 / tt).exp();
                out.push(Vector2::new(1.0 / (1.0 + rr) - self.phi, tt - self.psi));
            }
            a = b;
            ga = gb;
        }
        out
    }
}

impl Model<2, 1, 1> for Cstr {
    fn drift(&self, x: &SVector<f64, 2>) -> SVector<f64, 2> {
        let r = self.rate(x[1]);
        let c = x[0] + self.phi;
        Vector2::new(1.0 - x[0] - self.phi - c * r, 1.0 - x[1] - self.psi - self.l * c * r)
    }

    fn input_matrix(&self, x: &SVector<f64, 2>) -> SMatrix<f64, 2, 1> {
        Vector2::new(0.0, -self.k * (x[1] + self.psi - self.psi_c))
    }

    #[allow(non_snake_case)]
    fn jacobian(&self, x: &SVector<f64, 2>, u: &SVector<f64, 1>) -> SMatrix<f64, 2, 2> {
        let tt = x[1] + self.psi;
        let r = self.rate(x[1]);
        let c = x[0] + self.phi;
        let dr = r * self.e0 / (tt * tt); // ∂r/∂x2
        SMatrix::<f64, 2, 2>::new(
            -1.0 - r,
            -c * dr,
            -self.l * r,
            -1.0 - self.l * c * dr - self.k * u[0],
        )
    }

    fn h(&self, x: &SVector<f64, 2>) -> SVector<f64, 1> {
        SVector::<f64, 1>::new(x[1])
    }

    fn h_x(&self, _x: &SVector<f64, 2>) -> SMatrix<f64, 1, 2> {
        SMatrix::<f64, 1, 2>::new(0.0, 1.0)
    }

    fn state_from_measurement(
        &self,
        y: &SVector<f64, 1>,
        prior: &SVector<f64, 2>,
    ) -> SVector<f64, 2> {
        Vector2::new(prior[0], y[0])
    }

    fn seconds_per_time_unit(&self) -> f64 {
        self.scales.residence_time_s
    }

    /// A concentration between −c0 and 2 c0 and a temperature between 1 K and 10⁴ K: far
    /// outside what the reactor can reach (0 ≤ c ≤ c0), far inside where the Arrhenius
    /// term and its Jacobian stay finite.
    fn in_domain(&self, x: &Vector2<f64>) -> bool {
        let c = x[0] + self.phi;
        let t = (x[1] + self.psi) * self.scales.t0;
        (-1.0..=2.0).contains(&c) && (1.0..=1e4).contains(&t)
    }
}

impl Parametric<2, 1> for Cstr {
    const NAMES: &'static [&'static str] = &param::NAMES;

    fn get(&self, i: usize) -> f64 {
        match i {
            param::K => self.k,
            param::THETA => self.theta,
            param::E0 => self.e0,
            _ => self.l,
        }
    }

    fn set(&mut self, i: usize, v: f64) {
        match i {
            param::K => self.k = v,
            param::THETA => self.theta = v,
            param::E0 => self.e0 = v,
            _ => self.l = v,
        }
    }

    fn df_dparam(&self, x: &SVector<f64, 2>, u: &SVector<f64, 1>, i: usize) -> SVector<f64, 2> {
        let tt = x[1] + self.psi;
        let cr = (x[0] + self.phi) * self.rate(x[1]);
        match i {
            param::K => Vector2::new(0.0, -(tt - self.psi_c) * u[0]),
            param::THETA => Vector2::new(-cr, -self.l * cr),
            param::E0 => Vector2::new(cr / tt, self.l * cr / tt),
            _ => Vector2::new(0.0, -cr),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::model::numeric_jacobian;

    fn cstr() -> Cstr {
        CstrPhysical::default().groups()
    }

    #[test]
    fn groups_match_the_parameters_file() {
        // docs/MODEL.md, "Dimensionless groups" (tests/it/model_doc.rs checks the whole table).
        let m = cstr();
        for (got, want, tol) in [
            (m.phi, 0.023476, 1e-6),
            (m.psi, 1.316886, 1e-6),
            (m.theta, 34.297978, 1e-6),
            (m.e0, 40.257143, 1e-6),
            (m.l, -0.486756, 1e-6),
            (m.psi_c, 1.0, 0.0),
            (m.k, 0.5, 0.0),
        ] {
            assert!((got - want).abs() <= tol, "{got} vs {want}");
        }
        let x0 = m.to_state(3.531e-7, 440.91);
        assert!((x0[0] - 0.030668).abs() < 1e-6 && (x0[1] + 0.057143).abs() < 1e-6, "{x0}");
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let m = cstr();
        for (x, u) in [([0.0, 0.0], 1.0), ([0.030668, -0.057143], 3.0), ([0.5, -0.3], 0.0)] {
            let x = Vector2::new(x[0], x[1]);
            let u = SVector::<f64, 1>::new(u);
            let a = m.jacobian(&x, &u);
            let n = numeric_jacobian(&m, &x, &u);
            assert!((a - n).norm() <= 1e-6 * (1.0 + a.norm()), "{a} vs {n}");
        }
    }

    #[test]
    fn parameter_derivatives_match_finite_differences() {
        let m = cstr();
        let x = Vector2::new(0.030668, -0.057143);
        let u = SVector::<f64, 1>::new(1.7);
        for i in 0..4 {
            let h = 1e-6 * m.get(i).abs();
            let (mut mp, mut mm) = (m, m);
            mp.set(i, m.get(i) + h);
            mm.set(i, m.get(i) - h);
            let fd = (mp.f(&x, &u) - mm.f(&x, &u)) / (2.0 * h);
            let an = m.df_dparam(&x, &u, i);
            assert!((fd - an).norm() <= 1e-5 * (1.0 + an.norm()), "param {i}: {an} vs {fd}");
        }
    }

    #[test]
    fn three_steady_states_with_the_stability_of_the_parameters_file() {
        // docs/MODEL.md, "Steady states", u = 1: 350.303 K stable, 413.811 K saddle,
        // 460.910 K stable; eigenvalues (-1.003, -1.448), (-0.893, +4.986), (-31.378, -1.685).
        let m = cstr();
        let ss = m.steady_states(1.0);
        assert_eq!(ss.len(), 3, "{ss:?}");
        let u = SVector::<f64, 1>::new(1.0);
        let want = [
            (350.303, 6.50415e-6, [-1.448, -1.003]),
            (413.811, 2.85753e-6, [-0.893, 4.986]),
            (460.910, 1.53100e-7, [-31.378, -1.685]),
        ];
        for (x, (t, c, eig)) in ss.iter().zip(want) {
            assert!((m.temperature(x[1]) - t).abs() < 5e-3, "T {}", m.temperature(x[1]));
            assert!((m.concentration(x[0]) - c).abs() < 1e-3 * c, "c {}", m.concentration(x[0]));
            assert!(m.f(x, &u).norm() < 1e-9);
            let ev = m.jacobian(x, &u).complex_eigenvalues();
            let mut re = [ev[0].re, ev[1].re];
            re.sort_by(f64::total_cmp);
            assert!(ev[0].im.abs() < 1e-9);
            for (g, w) in re.iter().zip(eig) {
                assert!((g - w).abs() < 2e-3, "eigenvalue {g} vs {w}");
            }
        }
        // The desired state is the third steady state: x = 0 at u = 1.
        assert!(ss[2].norm() < 1e-4, "{}", ss[2]);
    }
}
