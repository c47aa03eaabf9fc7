//! Localization sources: what turns the world into (x, y, heading) fixes. `cnn` and `raw` run
//! the CNN on camera frames (`crate::cnn`); `truth` (the simulator's true pose plus realistic
//! noise and occasional outliers) stands in for a perfect camera.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use autopilot::wrap_pi;

/// One localization fix: horizontal position and heading in the room frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LocalizationFix {
    /// x (north), m.
    pub x_m: f64,
    /// y (east), m.
    pub y_m: f64,
    /// Heading, rad in (-pi, pi].
    pub yaw_rad: f64,
}

/// A source of localization fixes.
pub trait Localizer {
    /// Short name for reports ("truth", "cnn").
    fn name(&self) -> &'static str;
    /// A fix for the current frame, `None` if there is none (no frame, rejected frame). `truth`
    /// is the simulator's true pose where the source needs it (the rendered camera is a
    /// function of it); real sources ignore it.
    fn locate(&mut self, truth: &sim::BlimpState) -> Option<LocalizationFix>;
    /// Pipeline statistics for the report (latency, glitched and unusable frames).
    fn stats(&self) -> LocalizerStats {
        LocalizerStats::default()
    }
    /// Frame-to-fix latency of the newest fix, ms (`None` for sources without frames).
    fn last_latency_ms(&self) -> Option<f64> {
        None
    }
}

/// What a localization source reports about itself.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct LocalizerStats {
    /// Frames processed.
    pub frames: u64,
    /// Frame-to-fix latency, median, ms.
    pub latency_median_ms: Option<f64>,
    /// Frame-to-fix latency, 99th percentile, ms.
    pub latency_p99_ms: Option<f64>,
    /// Glitched camera frames.
    pub glitched_frames: u64,
    /// Frames whose network output was unusable (no fix).
    pub unusable_frames: u64,
}

/// Which localization flies the blimp.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LocalizationMode {
    /// The simulator's true pose plus realistic noise, through the Kalman filter.
    Truth,
    /// The CNN on rendered frames, unfiltered (the paper's behaviour).
    Raw,
    /// The CNN on rendered frames, through the Kalman filter with outlier gating.
    Cnn,
}

impl LocalizationMode {
    /// Its name in reports.
    pub fn name(self) -> &'static str {
        match self {
            LocalizationMode::Truth => "truth",
            LocalizationMode::Raw => "raw",
            LocalizationMode::Cnn => "cnn",
        }
    }
}

/// Noise of the `truth` source, chosen to resemble the paper's CNN (Table I: about 4.5 cm per
/// axis, 1.5 deg heading) including rare gross errors from camera glitches.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TruthNoise {
    /// Gaussian noise per horizontal axis, m (1 sigma).
    pub position_std_m: f64,
    /// Gaussian heading noise, rad.
    pub yaw_std_rad: f64,
    /// Probability of a gross outlier per fix (a glitched frame).
    pub outlier_probability: f64,
    /// Size of an outlier, m (uniform in [-size, size] per axis) and the same in radians for
    /// heading.
    pub outlier_size_m: f64,
}

impl Default for TruthNoise {
    fn default() -> Self {
        Self {
            position_std_m: 0.04,
            yaw_std_rad: 1.5f64.to_radians(),
            outlier_probability: 0.01,
            outlier_size_m: 1.0,
        }
    }
}

/// The simulator's true pose plus noise. Seeded.
pub struct TruthLocalizer {
    noise: TruthNoise,
    rng: ChaCha8Rng,
}

impl TruthLocalizer {
    /// A truth source with the given noise and seed.
    pub fn new(noise: TruthNoise, seed: u64) -> Self {
        Self {
            noise,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7275_7468),
        }
    }
}

impl Localizer for TruthLocalizer {
    fn name(&self) -> &'static str {
        "truth"
    }

    fn locate(&mut self, truth: &sim::BlimpState) -> Option<LocalizationFix> {
        let n = self.noise;
        let gauss = |rng: &mut ChaCha8Rng, std: f64| {
            Normal::new(0.0, std.max(0.0)).map_or(0.0, |d| d.sample(rng))
        };
        let mut fix = LocalizationFix {
            x_m: truth.position_ned_m[0] + gauss(&mut self.rng, n.position_std_m),
            y_m: truth.position_ned_m[1] + gauss(&mut self.rng, n.position_std_m),
            yaw_rad: wrap_pi(truth.yaw_rad + gauss(&mut self.rng, n.yaw_std_rad)),
        };
        if self.rng.gen_bool(n.outlier_probability.clamp(0.0, 1.0)) {
            let s = n.outlier_size_m.abs().max(1e-9);
            fix.x_m += self.rng.gen_range(-s..=s);
            fix.y_m += self.rng.gen_range(-s..=s);
            fix.yaw_rad = wrap_pi(fix.yaw_rad + self.rng.gen_range(-s..=s));
        }
        Some(fix)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_noise_has_the_configured_spread_and_is_seeded() {
        let state = sim::BlimpState {
            position_ned_m: [1.0, -0.5, -1.8],
            yaw_rad: 3.1,
            ..Default::default()
        };
        let noise = TruthNoise {
            outlier_probability: 0.0,
            ..TruthNoise::default()
        };
        let mut a = TruthLocalizer::new(noise, 7);
        let mut b = TruthLocalizer::new(noise, 7);
        let n = 4000;
        let mut sq = 0.0;
        for _ in 0..n {
            let fa = a.locate(&state).expect("fix");
            assert_eq!(Some(fa), b.locate(&state));
            sq += (fa.x_m - 1.0).powi(2);
            assert!(fa.yaw_rad > -std::f64::consts::PI && fa.yaw_rad <= std::f64::consts::PI);
        }
        let std = (sq / n as f64).sqrt();
        assert!((std - 0.04).abs() < 0.004, "std {std}");
    }
}
