//! The downward single-beam time-of-flight laser (VL53L1X-like).

use geometry::{Vector3, body_to_ned};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::plant::BlimpState;

/// Random stream of the laser (the wind uses another stream of the same seed).
const LASER_STREAM: u64 = 2;

/// The NED z component of the beam, which points along the body's down axis: `cos roll *
/// cos pitch`, the factor from slant range to height (`<= 0`: tilted past the horizon).
fn beam_vertical_component(state: &BlimpState) -> f64 {
    let beam_ned = body_to_ned(state.yaw_rad, state.pitch_rad, state.roll_rad) * Vector3::z();
    beam_ned.z
}

/// Parameters of the downward laser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LaserConfig {
    /// Standard deviation of the Gaussian range noise, m. Default 0.01 (the paper: < 1 cm).
    pub noise_std_m: f64,
    /// Shortest range reported, m. Default 0.04 (VL53L1X).
    pub min_range_m: f64,
    /// Longest range reported, m. Default 4.0 (VL53L1X long mode).
    pub max_range_m: f64,
    /// Probability that a sample is lost, in [0, 1]. Default 0.01, *estimate*.
    pub dropout_probability: f64,
}

impl Default for LaserConfig {
    fn default() -> Self {
        Self {
            noise_std_m: 0.01,
            min_range_m: 0.04,
            max_range_m: 4.0,
            dropout_probability: 0.01,
        }
    }
}

/// One laser sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LaserSample {
    /// A valid range, m.
    Range(f64),
    /// Closer than the minimum range (on or just above the floor).
    TooClose,
    /// No valid return: dropout, beyond the maximum range, or tilted past the horizon.
    NoReturn,
}

/// A seeded downward laser. The beam is fixed to the gondola, so it measures the slant range
/// `height / (cos roll * cos pitch)` to the (flat) floor, plus noise.
#[derive(Clone, Debug)]
pub struct Laser {
    config: LaserConfig,
    rng: ChaCha8Rng,
}

impl Laser {
    /// A laser whose noise and dropouts are drawn from `seed`.
    pub fn new(config: LaserConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(LASER_STREAM);
        Self { config, rng }
    }

    /// One range sample for the blimp in `state`, m. `None` when the sample is dropped or the
    /// range lies outside `[min_range_m, max_range_m]` (for example on the floor).
    pub fn measure(&mut self, state: &BlimpState) -> Option<f64> {
        // Always draw both numbers so the random sequence does not depend on the outcome.
        let p = self.config.dropout_probability;
        let p = if p.is_nan() { 0.0 } else { p.clamp(0.0, 1.0) };
        let dropped = self.rng.gen_bool(p);
        let noise: f64 = StandardNormal.sample(&mut self.rng);
        let tilt = beam_vertical_component(state);
        if dropped || tilt <= 0.0 {
            return None;
        }
        let std = if self.config.noise_std_m.is_finite() {
            self.config.noise_std_m.max(0.0)
        } else {
            0.0
        };
        let range_m = state.height_m() / tilt + std * noise;
        (self.config.min_range_m..=self.config.max_range_m)
            .contains(&range_m)
            .then_some(range_m)
    }

    /// One sample, telling "too close" (below the minimum range: the gondola is on or near the
    /// floor) apart from "no return" (dropout, beyond the maximum range, extreme tilt). Draws
    /// the same random numbers as [`Laser::measure`].
    pub fn sample(&mut self, state: &BlimpState) -> LaserSample {
        let p = self.config.dropout_probability;
        let p = if p.is_nan() { 0.0 } else { p.clamp(0.0, 1.0) };
        let dropped = self.rng.gen_bool(p);
        let noise: f64 = StandardNormal.sample(&mut self.rng);
        let tilt = beam_vertical_component(state);
        if dropped || tilt <= 0.0 {
            return LaserSample::NoReturn;
        }
        let std = if self.config.noise_std_m.is_finite() {
            self.config.noise_std_m.max(0.0)
        } else {
            0.0
        };
        let range_m = state.height_m() / tilt + std * noise;
        if range_m < self.config.min_range_m {
            LaserSample::TooClose
        } else if range_m > self.config.max_range_m {
            LaserSample::NoReturn
        } else {
            LaserSample::Range(range_m)
        }
    }

    /// The laser's parameters.
    pub fn config(&self) -> &LaserConfig {
        &self.config
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(height_m: f64, roll_rad: f64, pitch_rad: f64) -> BlimpState {
        BlimpState {
            position_ned_m: [0.0, 0.0, -height_m],
            roll_rad,
            pitch_rad,
            ..BlimpState::default()
        }
    }

    fn stats(laser: &mut Laser, state: &BlimpState, n: usize) -> (f64, f64, usize) {
        let samples: Vec<f64> = (0..n).filter_map(|_| laser.measure(state)).collect();
        let mean = samples.iter().sum::<f64>() / samples.len() as f64;
        let var =
            samples.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (samples.len() - 1) as f64;
        (mean, var.sqrt(), n - samples.len())
    }

    #[test]
    fn level_range_has_the_configured_mean_and_noise() {
        let mut laser = Laser::new(LaserConfig::default(), 11);
        let (mean, std, _) = stats(&mut laser, &at(1.5, 0.0, 0.0), 20_000);
        assert!((mean - 1.5).abs() < 0.0005, "mean {mean}");
        assert!((std - 0.01).abs() < 0.0005, "std {std}");
    }

    #[test]
    fn tilt_lengthens_the_range() {
        let mut laser = Laser::new(LaserConfig::default(), 12);
        let (mean, _, _) = stats(&mut laser, &at(1.5, 0.2, -0.1), 20_000);
        let expected = 1.5 / (0.2f64.cos() * 0.1f64.cos());
        assert!(
            (mean - expected).abs() < 0.0005,
            "mean {mean}, expected {expected}"
        );
    }

    #[test]
    fn dropouts_happen_at_the_configured_rate() {
        let config = LaserConfig {
            dropout_probability: 0.2,
            ..LaserConfig::default()
        };
        let mut laser = Laser::new(config, 13);
        let (_, _, dropped) = stats(&mut laser, &at(1.0, 0.0, 0.0), 20_000);
        let rate = dropped as f64 / 20_000.0;
        assert!((rate - 0.2).abs() < 0.015, "dropout rate {rate}");
        let mut default = Laser::new(LaserConfig::default(), 13);
        let (_, _, dropped) = stats(&mut default, &at(1.0, 0.0, 0.0), 20_000);
        assert!((100..=300).contains(&dropped), "{dropped} dropouts");
    }

    #[test]
    fn out_of_range_is_none() {
        let mut laser = Laser::new(LaserConfig::default(), 14);
        assert!((0..1000).all(|_| laser.measure(&at(4.5, 0.0, 0.0)).is_none()));
        assert!((0..1000).all(|_| laser.measure(&at(0.0, 0.0, 0.0)).is_none()));
        assert!((0..1000).all(|_| laser.measure(&at(1.0, 1.7, 0.0)).is_none()));
    }

    #[test]
    fn same_seed_same_samples() {
        let mut a = Laser::new(LaserConfig::default(), 15);
        let mut b = Laser::new(LaserConfig::default(), 15);
        let s = at(2.0, 0.05, 0.0);
        for _ in 0..1000 {
            assert_eq!(
                a.measure(&s).map(f64::to_bits),
                b.measure(&s).map(f64::to_bits)
            );
        }
    }
}
