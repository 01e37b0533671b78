//! Measurement noise of the paper's simulations, Eqs. (32)–(33), and plain Gaussian noise.
//!
//! All models act on the dimensionless temperature x2 = (T − T^d)/T0 and return the
//! dimensionless measurement y; seeded generators make runs reproducible.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Which noise corrupts the temperature measurement (config `noise`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case", deny_unknown_fields)]
pub enum NoiseModel {
    /// y = x2, exact measurements. (Variants are structs, so that an unknown field next to
    /// `"model"` is an error, not ignored.)
    None {},
    /// Error model I, Eq. (32): y = (x2 + ψ)·GAUSS(0, 0.1) + x2 (about ±50 K).
    #[serde(rename = "I")]
    ModelI {},
    /// Error model II, Eq. (33): y = x2·[0.1·GAUSS(0, σ) + 1] (about ±3 K).
    #[serde(rename = "II")]
    ModelII {
        /// σ of the GAUSS draw (the paper: 0.5), 0..=10.
        #[serde(default = "default_sigma_ii")]
        sigma: f64,
    },
    /// y = x2 + GAUSS(0, σ/T0): additive white noise of standard deviation σ kelvin.
    Gaussian {
        /// Standard deviation in K, 0..=1000.
        sigma_k: f64,
    },
}

impl Default for NoiseModel {
    fn default() -> Self {
        NoiseModel::ModelI {}
    }
}

fn default_sigma_ii() -> f64 {
    0.5
}

impl NoiseModel {
    /// Name as in summaries.
    pub fn label(&self) -> &'static str {
        match self {
            NoiseModel::None {} => "none",
            NoiseModel::ModelI {} => "I",
            NoiseModel::ModelII { .. } => "II",
            NoiseModel::Gaussian { .. } => "gaussian",
        }
    }
}

/// A seeded source of measurements.
#[derive(Debug, Clone)]
pub struct Noise {
    model: NoiseModel,
    psi: f64,
    t0_k: f64,
    rng: ChaCha8Rng,
}

impl Noise {
    /// A generator for `model`, with ψ = T^d/T0 and T0 of the reactor, seeded.
    pub fn new(model: NoiseModel, psi: f64, t0_k: f64, seed: u64) -> Self {
        Noise { model, psi, t0_k, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    fn gauss(&mut self, sigma: f64) -> f64 {
        let z: f64 = StandardNormal.sample(&mut self.rng);
        sigma * z
    }

    /// One noisy measurement of the dimensionless temperature x2.
    pub fn measure(&mut self, x2: f64) -> f64 {
        match self.model {
            NoiseModel::None {} => x2,
            NoiseModel::ModelI {} => (x2 + self.psi) * self.gauss(0.1) + x2,
            NoiseModel::ModelII { sigma } => x2 * (0.1 * self.gauss(sigma) + 1.0),
            NoiseModel::Gaussian { sigma_k } => x2 + self.gauss(sigma_k / self.t0_k),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spread(model: NoiseModel, x2: f64) -> (f64, f64) {
        let mut n = Noise::new(model, 1.316886, 350.0, 7);
        let k = 20_000;
        let ys: Vec<f64> = (0..k).map(|_| n.measure(x2)).collect();
        let mean = ys.iter().sum::<f64>() / k as f64;
        let var = ys.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / (k - 1) as f64;
        (mean, var.sqrt())
    }

    #[test]
    fn model_i_is_about_fifty_kelvin() {
        // Eq. (32): sd = 0.1·(x2 + ψ) in units of T0 = 350 K; at x2 = 0, 0.1317·350 = 46 K.
        let (mean, sd) = spread(NoiseModel::ModelI {}, 0.0);
        assert!(mean.abs() < 0.005, "{mean}");
        assert!((sd * 350.0 - 46.09).abs() < 1.5, "{}", sd * 350.0);
    }

    #[test]
    fn model_ii_is_a_few_kelvin_and_vanishes_at_the_set_point() {
        // Eq. (33): sd = 0.1·σ·|x2|; at x2 = −0.057 (T(0)), 0.05·0.057·350 = 1.0 K.
        let (mean, sd) = spread(NoiseModel::ModelII { sigma: 0.5 }, -0.057143);
        assert!((mean + 0.057143).abs() < 1e-3);
        assert!((sd * 350.0 - 1.0).abs() < 0.05, "{}", sd * 350.0);
        assert_eq!(spread(NoiseModel::ModelII { sigma: 0.5 }, 0.0).1, 0.0);
    }

    #[test]
    fn the_same_seed_gives_the_same_samples() {
        let mut a = Noise::new(NoiseModel::ModelI {}, 1.3, 350.0, 42);
        let mut b = Noise::new(NoiseModel::ModelI {}, 1.3, 350.0, 42);
        let mut c = Noise::new(NoiseModel::ModelI {}, 1.3, 350.0, 43);
        let (va, vb, vc) = (a.measure(0.0), b.measure(0.0), c.measure(0.0));
        assert_eq!(va, vb);
        assert_ne!(va, vc);
        let (mean, sd) = spread(NoiseModel::Gaussian { sigma_k: 3.5 }, 0.0);
        assert!(mean.abs() < 1e-3 && (sd * 350.0 - 3.5).abs() < 0.1);
    }
}
