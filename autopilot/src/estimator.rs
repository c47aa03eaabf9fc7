//! Pose estimator: a Kalman filter per axis (x, y, z, yaw) that fuses localization fixes (x,
//! y, heading), laser heights and the gyro's yaw rate, with innovation gating so that one
//! absurd fix (a glitched camera frame) does not yank the estimate. Heading innovations are
//! wrapped to (-pi, pi]. Velocities come from the filter.
//!
//! The horizontal motion model is driven by the forward thrust the motors were commanded
//! ([`Estimator::set_forward_thrust`]) through the blimp's mass and drag ([`ThrustModel`]):
//! between fixes the velocity follows what the thrust does, and the fixes only correct it,
//! so the velocity the guidance steers by is not the derivative of noisy camera fixes. What
//! the model does not know (air currents, a wrong mass) is the process noise.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::angle::wrap_pi;
use crate::controller::PoseEstimate;

/// Time constant of the low-pass on the rates of the raw (unfiltered) mode, s.
pub const RAW_RATE_TIME_CONSTANT_S: f64 = 0.3;

/// Filter tuning.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// White-noise acceleration of the horizontal motion model, m/s^2 (1 sigma).
    pub accel_std_mps2: f64,
    /// White-noise acceleration of the vertical motion model, m/s^2.
    pub vertical_accel_std_mps2: f64,
    /// White-noise angular acceleration of the heading model, rad/s^2.
    pub yaw_accel_std_radps2: f64,
    /// Standard deviation of a horizontal position fix, m.
    pub position_std_m: f64,
    /// Standard deviation of a heading fix, rad.
    pub yaw_std_rad: f64,
    /// Standard deviation of a height measurement, m.
    pub height_std_m: f64,
    /// Innovations beyond this many standard deviations are rejected.
    pub gate_sigma: f64,
    /// After this many consecutive rejections on one axis the filter re-initialises on the
    /// measurement (the estimate, not the measurement, was wrong).
    pub max_consecutive_rejections: u32,
    /// Standard deviation of a gyro yaw-rate measurement, rad/s.
    pub gyro_yaw_rate_std_radps: f64,
    /// The thrust-driven horizontal motion model.
    pub thrust_model: ThrustModel,
}

/// How the forward thrust moves the blimp horizontally: `m dv/dt = T heading - (c + k |v|) v`
/// (the force along the nose, linear and quadratic drag on the horizontal velocity), the
/// thrust following its command with a first-order lag. Defaults: GT-MAB's identified mass,
/// added mass and damping (the simulator's plant uses the same figures; a lab with another
/// envelope sets its own).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ThrustModel {
    /// Use the model; off, the horizontal motion model is constant velocity (white-noise
    /// acceleration, `accel_std_mps2`).
    pub enabled: bool,
    /// Mass including helium and the horizontal added mass, kg (> 0). Default 0.1715.
    pub mass_kg: f64,
    /// Linear horizontal damping, N*s/m (>= 0). Default 0.0125.
    pub linear_damping_nspm: f64,
    /// Quadratic horizontal drag, N*s^2/m^2 (>= 0). Default 0.22.
    pub quadratic_drag_ns2pm2: f64,
    /// Time constant of the motors' thrust, s (>= 0; 0: the thrust is the command at once).
    /// Default 0.1.
    pub motor_time_constant_s: f64,
    /// White-noise acceleration of what the model does not explain (air currents, model
    /// error), m/s^2 (1 sigma); replaces `accel_std_mps2` while the model runs. Default 0.05.
    pub accel_std_mps2: f64,
}

impl Default for ThrustModel {
    fn default() -> Self {
        Self {
            enabled: true,
            mass_kg: 0.1249 + 0.0466,
            linear_damping_nspm: 0.0125,
            quadratic_drag_ns2pm2: 0.22,
            motor_time_constant_s: 0.1,
            accel_std_mps2: 0.05,
        }
    }
}

/// The thrust model integrates in steps of at most this, s.
const MODEL_STEP_S: f64 = 0.02;

/// A gyro yaw rate beyond this is not a measurement, rad/s.
const MAX_YAW_RATE_RADPS: f64 = 20.0;

/// The forward thrust driving the motion model: as commanded and as the motors deliver it
/// (lagged), N.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Thrust {
    commanded_n: f64,
    delivered_n: f64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            accel_std_mps2: 0.3,
            vertical_accel_std_mps2: 0.3,
            yaw_accel_std_radps2: 1.0,
            position_std_m: 0.05,
            yaw_std_rad: 0.03,
            height_std_m: 0.01,
            gate_sigma: 4.0,
            max_consecutive_rejections: 15,
            gyro_yaw_rate_std_radps: 0.02,
            thrust_model: ThrustModel::default(),
        }
    }
}

/// One measurement set at time `time` (any field may be missing).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Measurement {
    /// Horizontal position, local NED (x north, y east), m.
    pub xy_m: Option<[f64; 2]>,
    /// Heading, rad.
    pub yaw_rad: Option<f64>,
    /// Height above the floor, m.
    pub height_m: Option<f64>,
    /// Yaw rate from the gyro, rad/s (positive clockwise seen from above).
    pub yaw_rate_radps: Option<f64>,
}

#[derive(Clone, Copy, Debug)]
struct Axis {
    x: [f64; 2],
    p: [[f64; 2]; 2],
    initialised: bool,
    rejections: u32,
    angular: bool,
}

impl Axis {
    fn new(angular: bool) -> Self {
        Self {
            x: [0.0; 2],
            p: [[1.0, 0.0], [0.0, 1.0]],
            initialised: false,
            rejections: 0,
            angular,
        }
    }

    /// Moves the state `dt` on under a known acceleration `accel` (0: constant velocity),
    /// with white-noise acceleration `accel_std` on top.
    fn predict(&mut self, dt: f64, accel_std: f64, accel: f64) {
        if !self.initialised || dt <= 0.0 {
            return;
        }
        if accel == 0.0 {
            self.x[0] += self.x[1] * dt;
        } else {
            self.x[0] += self.x[1] * dt + 0.5 * accel * dt * dt;
            self.x[1] += accel * dt;
        }
        if self.angular {
            self.x[0] = wrap_pi(self.x[0]);
        }
        let q = accel_std * accel_std;
        let [[p00, p01], [p10, p11]] = self.p;
        // F P F^T + Q with F = [[1, dt], [0, 1]] and Q for white-noise acceleration.
        let n00 = p00 + dt * (p10 + p01) + dt * dt * p11 + q * dt.powi(4) / 4.0;
        let n01 = p01 + dt * p11 + q * dt.powi(3) / 2.0;
        let n11 = p11 + q * dt * dt;
        self.p = [[n00, n01], [n01, n11]];
    }

    /// Returns false if the measurement was gated out.
    fn update(&mut self, z: f64, std: f64, gate_sigma: f64, max_rejections: u32) -> bool {
        if !z.is_finite() {
            return false;
        }
        if !self.initialised {
            self.x = [z, 0.0];
            self.p = [[std * std, 0.0], [0.0, 0.25]];
            self.initialised = true;
            return true;
        }
        let r = std * std;
        let mut innov = z - self.x[0];
        if self.angular {
            innov = wrap_pi(innov);
        }
        let s = self.p[0][0] + r;
        if innov * innov > gate_sigma * gate_sigma * s {
            self.rejections += 1;
            if self.rejections >= max_rejections {
                self.rejections = 0;
                self.x = [z, 0.0];
                self.p = [[r, 0.0], [0.0, 0.25]];
                return true;
            }
            return false;
        }
        self.rejections = 0;
        let k0 = self.p[0][0] / s;
        let k1 = self.p[1][0] / s;
        self.x[0] += k0 * innov;
        self.x[1] += k1 * innov;
        if self.angular {
            self.x[0] = wrap_pi(self.x[0]);
        }
        let [[p00, p01], [p10, p11]] = self.p;
        self.p = [
            [(1.0 - k0) * p00, (1.0 - k0) * p01],
            [p10 - k1 * p00, p11 - k1 * p01],
        ];
        true
    }

    /// Fuses a measurement of the rate (the second state); not gated (a gyro does not glitch
    /// the way a camera does; non-finite or absurd rates are refused by the caller).
    fn update_rate(&mut self, z: f64, std: f64) {
        if !self.initialised {
            return;
        }
        let s = self.p[1][1] + std * std;
        let innov = z - self.x[1];
        let k0 = self.p[0][1] / s;
        let k1 = self.p[1][1] / s;
        self.x[0] += k0 * innov;
        self.x[1] += k1 * innov;
        if self.angular {
            self.x[0] = wrap_pi(self.x[0]);
        }
        let [[p00, p01], [p10, p11]] = self.p;
        self.p = [
            [p00 - k0 * p10, p01 - k0 * p11],
            [p10 - k1 * p10, p11 - k1 * p11],
        ];
    }
}

/// Counters for telemetry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EstimatorStats {
    /// Measurements accepted.
    pub accepted: u64,
    /// Measurements rejected by the gate.
    pub rejected: u64,
}

/// The pose filter. Feed [`Estimator::update`] with each fix; read [`Estimator::estimate`]
/// at any time (it predicts forward to the time asked).
#[derive(Clone, Debug)]
pub struct Estimator {
    config: EstimatorConfig,
    axes: [Axis; 4],
    time: Option<Duration>,
    stats: EstimatorStats,
    raw: bool,
    last_seen: [Option<Duration>; 4],
    thrust: Option<Thrust>,
}

impl Estimator {
    /// An empty filter: the first fix of each axis initialises it.
    pub fn new(config: EstimatorConfig) -> Self {
        Self {
            config,
            axes: [
                Axis::new(false),
                Axis::new(false),
                Axis::new(false),
                Axis::new(true),
            ],
            time: None,
            stats: EstimatorStats::default(),
            raw: false,
            last_seen: [None; 4],
            thrust: None,
        }
    }

    /// The paper's unfiltered behaviour, for comparison: every measurement is taken as it is
    /// (no motion model, no gating); velocities are finite differences of consecutive
    /// measurements.
    pub fn raw() -> Self {
        Self {
            raw: true,
            ..Self::new(EstimatorConfig::default())
        }
    }

    /// This is the unfiltered pass-through.
    pub fn is_raw(&self) -> bool {
        self.raw
    }

    fn update_raw(&mut self, now: Duration, fix: Measurement) -> [bool; 3] {
        let parts = [
            (0usize, fix.xy_m.map(|p| p[0])),
            (1, fix.xy_m.map(|p| p[1])),
            (2, fix.height_m.map(|h| -h)),
            (3, fix.yaw_rad),
        ];
        for (i, z) in parts {
            let Some(z) = z.filter(|z| z.is_finite()) else {
                continue;
            };
            let axis = &mut self.axes[i];
            let dt = self.last_seen[i].map_or(0.0, |t| now.saturating_sub(t).as_secs_f64());
            if axis.initialised && dt > 0.0 {
                let dz = if axis.angular {
                    wrap_pi(z - axis.x[0])
                } else {
                    z - axis.x[0]
                };
                // The rate is the difference of consecutive measurements through a first-order
                // low-pass (RAW_RATE_TIME_CONSTANT_S): the PIDs' derivative terms and the speed
                // governor need a rate, and a bare difference of 10 cm noise over 33 ms is metres
                // per second. The pose itself stays the raw measurement.
                let alpha = dt / (RAW_RATE_TIME_CONSTANT_S + dt);
                axis.x[1] += alpha * (dz / dt - axis.x[1]);
            }
            axis.x[0] = z;
            axis.initialised = true;
            self.last_seen[i] = Some(now);
            self.stats.accepted += 1;
        }
        self.time = Some(now);
        [
            fix.xy_m.is_some(),
            fix.yaw_rad.is_some(),
            fix.height_m.is_some(),
        ]
    }

    /// Every axis has had at least one measurement.
    pub fn initialised(&self) -> bool {
        self.axes.iter().all(|a| a.initialised)
    }

    /// Accepted/rejected counters.
    pub fn stats(&self) -> EstimatorStats {
        self.stats
    }

    /// The forward thrust the motors were just commanded, N (positive pushes the nose
    /// ahead): it drives the horizontal motion model from `now` on (see [`ThrustModel`]).
    /// A non-finite value counts as no thrust. Ignored by the raw mode.
    pub fn set_forward_thrust(&mut self, now: Duration, forward_n: f64) {
        if self.raw {
            return;
        }
        // The thrust commanded so far acted up to now.
        self.predict_to(now);
        let commanded_n = if forward_n.is_finite() {
            forward_n
        } else {
            0.0
        };
        let delivered_n = self.thrust.map_or(0.0, |t| t.delivered_n);
        self.thrust = Some(Thrust {
            commanded_n,
            delivered_n,
        });
    }

    fn predict_to(&mut self, now: Duration) {
        let dt = self
            .time
            .map_or(0.0, |t| now.saturating_sub(t).as_secs_f64());
        let c = self.config;
        let model = c.thrust_model;
        let driven = model.enabled
            && model.mass_kg > 0.0
            && self.axes[0].initialised
            && self.axes[1].initialised
            && self.axes[3].initialised;
        match self.thrust.as_mut().filter(|_| driven && dt > 0.0) {
            Some(thrust) => {
                let steps = (dt / MODEL_STEP_S).ceil().max(1.0);
                let h = dt / steps;
                let lag = if model.motor_time_constant_s > 0.0 {
                    1.0 - (-h / model.motor_time_constant_s).exp()
                } else {
                    1.0
                };
                let (sin, cos) = self.axes[3].x[0].sin_cos();
                for _ in 0..steps as u32 {
                    thrust.delivered_n += lag * (thrust.commanded_n - thrust.delivered_n);
                    let v = [self.axes[0].x[1], self.axes[1].x[1]];
                    let damping = model.linear_damping_nspm.max(0.0)
                        + model.quadratic_drag_ns2pm2.max(0.0) * v[0].hypot(v[1]);
                    let f = thrust.delivered_n;
                    let a = [
                        (f * cos - damping * v[0]) / model.mass_kg,
                        (f * sin - damping * v[1]) / model.mass_kg,
                    ];
                    for (axis, a) in self.axes[..2].iter_mut().zip(a) {
                        axis.predict(h, model.accel_std_mps2, a);
                    }
                }
            }
            None => {
                for axis in &mut self.axes[..2] {
                    axis.predict(dt, c.accel_std_mps2, 0.0);
                }
            }
        }
        self.axes[2].predict(dt, c.vertical_accel_std_mps2, 0.0);
        self.axes[3].predict(dt, c.yaw_accel_std_radps2, 0.0);
        if self.time.is_none_or(|t| now > t) {
            self.time = Some(now);
        }
    }

    /// Fuses one measurement set taken at `now`. Returns which parts were accepted, in the
    /// order (xy, yaw, height); a missing part counts as not accepted.
    pub fn update(&mut self, now: Duration, fix: Measurement) -> [bool; 3] {
        if self.raw {
            return self.update_raw(now, fix);
        }
        self.predict_to(now);
        let c = self.config;
        let mut accepted = [false; 3];
        if let Some([x, y]) = fix.xy_m {
            // Gate x and y together: a glitch moves both.
            let (ax, ay) = (self.axes[0], self.axes[1]);
            let ok_x = self.axes[0].update(
                x,
                c.position_std_m,
                c.gate_sigma,
                c.max_consecutive_rejections,
            );
            let ok_y = self.axes[1].update(
                y,
                c.position_std_m,
                c.gate_sigma,
                c.max_consecutive_rejections,
            );
            if ok_x != ok_y {
                // One passed, one failed: treat the fix as rejected as a whole.
                let (rx, ry) = (self.axes[0].rejections, self.axes[1].rejections);
                self.axes[0] = ax;
                self.axes[1] = ay;
                self.axes[0].rejections = rx.max(ry).max(ax.rejections + 1);
                self.axes[1].rejections = self.axes[0].rejections;
            }
            accepted[0] = ok_x && ok_y;
        }
        if let Some(yaw) = fix.yaw_rad {
            accepted[1] = self.axes[3].update(
                yaw,
                c.yaw_std_rad,
                c.gate_sigma,
                c.max_consecutive_rejections,
            );
        }
        if let Some(r) = fix
            .yaw_rate_radps
            .filter(|r| r.is_finite() && r.abs() <= MAX_YAW_RATE_RADPS)
        {
            self.axes[3].update_rate(r, c.gyro_yaw_rate_std_radps);
        }
        if let Some(h) = fix.height_m {
            accepted[2] = self.axes[2].update(
                -h,
                c.height_std_m,
                c.gate_sigma,
                c.max_consecutive_rejections,
            );
        }
        for (part, ok) in [
            fix.xy_m.is_some(),
            fix.yaw_rad.is_some(),
            fix.height_m.is_some(),
        ]
        .into_iter()
        .zip(accepted)
        {
            if part {
                if ok {
                    self.stats.accepted += 1;
                } else {
                    self.stats.rejected += 1;
                }
            }
        }
        accepted
    }

    /// The estimate predicted to `now` (no state change).
    pub fn estimate(&self, now: Duration) -> PoseEstimate {
        let dt = if self.raw {
            0.0
        } else {
            self.time
                .map_or(0.0, |t| now.saturating_sub(t).as_secs_f64())
        };
        let a = &self.axes;
        PoseEstimate {
            position_ned_m: [
                a[0].x[0] + a[0].x[1] * dt,
                a[1].x[0] + a[1].x[1] * dt,
                a[2].x[0] + a[2].x[1] * dt,
            ],
            velocity_ned_mps: [a[0].x[1], a[1].x[1], a[2].x[1]],
            yaw_rad: wrap_pi(a[3].x[0] + a[3].x[1] * dt),
            yaw_rate_radps: a[3].x[1],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn t(ms: u64) -> Duration {
        Duration::from_millis(ms)
    }

    #[test]
    fn converges_on_constant_velocity_and_estimates_it() {
        let mut est = Estimator::new(EstimatorConfig::default());
        for i in 0..300u64 {
            let time = i as f64 / 30.0;
            let x = 0.2 * time;
            est.update(
                t(i * 1000 / 30),
                Measurement {
                    xy_m: Some([x, -0.1 * time]),
                    yaw_rad: Some(0.5),
                    height_m: Some(1.8),
                    ..Measurement::default()
                },
            );
        }
        let e = est.estimate(t(299 * 1000 / 30));
        assert!((e.velocity_ned_mps[0] - 0.2).abs() < 0.02, "{e:?}");
        assert!((e.velocity_ned_mps[1] + 0.1).abs() < 0.02, "{e:?}");
        assert!((e.height_m() - 1.8).abs() < 0.01);
    }

    #[test]
    fn gating_rejects_an_injected_outlier() {
        let mut est = Estimator::new(EstimatorConfig::default());
        for i in 0..60u64 {
            est.update(
                t(i * 33),
                Measurement {
                    xy_m: Some([1.0, 1.0]),
                    yaw_rad: Some(0.0),
                    height_m: Some(1.5),
                    ..Measurement::default()
                },
            );
        }
        let accepted = est.update(
            t(60 * 33),
            Measurement {
                xy_m: Some([3.0, -2.0]),
                yaw_rad: Some(2.0),
                height_m: Some(1.5),
                ..Measurement::default()
            },
        );
        assert_eq!(accepted, [false, false, true]);
        let e = est.estimate(t(60 * 33));
        assert!(
            (e.position_ned_m[0] - 1.0).abs() < 0.01 && (e.yaw_rad).abs() < 0.01,
            "{e:?}"
        );
        assert_eq!(est.stats().rejected, 2);
    }

    #[test]
    fn heading_wraps_around_pi() {
        let mut est = Estimator::new(EstimatorConfig::default());
        // Heading turning through +pi at 0.5 rad/s.
        for i in 0..200u64 {
            let yaw = wrap_pi(2.5 + 0.5 * i as f64 / 30.0);
            let acc = est.update(
                t(i * 1000 / 30),
                Measurement {
                    yaw_rad: Some(yaw),
                    ..Measurement::default()
                },
            );
            assert!(acc[1], "step {i}: yaw {yaw} rejected");
        }
        let e = est.estimate(t(199 * 1000 / 30));
        let truth = wrap_pi(2.5 + 0.5 * 199.0 / 30.0);
        assert!(
            wrap_pi(e.yaw_rad - truth).abs() < 0.02,
            "{} vs {truth}",
            e.yaw_rad
        );
        assert!((e.yaw_rate_radps - 0.5).abs() < 0.05);
        assert!(e.yaw_rad > -PI && e.yaw_rad <= PI);
    }

    #[test]
    fn raw_mode_passes_everything_through() {
        let mut est = Estimator::raw();
        est.update(
            t(0),
            Measurement {
                xy_m: Some([1.0, 1.0]),
                yaw_rad: Some(3.1),
                height_m: Some(1.5),
                ..Measurement::default()
            },
        );
        let acc = est.update(
            t(100),
            Measurement {
                xy_m: Some([3.0, -2.0]),
                yaw_rad: Some(-3.1),
                height_m: Some(1.5),
                ..Measurement::default()
            },
        );
        assert_eq!(acc, [true, true, true]);
        let e = est.estimate(t(150));
        assert_eq!(e.position_ned_m[0], 3.0, "no gating, no prediction");
        // Rates: the difference quotient (20 m/s) through the low-pass, alpha = 0.1 / 0.4.
        assert!((e.velocity_ned_mps[0] - 20.0 * 0.25).abs() < 1e-9);
        // Heading difference wraps: 3.1 -> -3.1 is +0.083 rad in 0.1 s.
        let wrapped = (2.0 * std::f64::consts::PI - 6.2) / 0.1;
        assert!((e.yaw_rate_radps - 0.25 * wrapped).abs() < 1e-6);
    }

    #[test]
    fn persistent_disagreement_reinitialises() {
        let mut est = Estimator::new(EstimatorConfig::default());
        for i in 0..30u64 {
            est.update(
                t(i * 33),
                Measurement {
                    xy_m: Some([0.0, 0.0]),
                    ..Measurement::default()
                },
            );
        }
        // The blimp was really moved (e.g. by hand): the new position keeps coming.
        let mut last = [false; 3];
        for i in 30..60u64 {
            last = est.update(
                t(i * 33),
                Measurement {
                    xy_m: Some([2.0, 0.0]),
                    ..Measurement::default()
                },
            );
        }
        assert!(last[0]);
        assert!((est.estimate(t(59 * 33)).position_ned_m[0] - 2.0).abs() < 0.1);
    }

    /// Seeded noise for the tests: approximately normal (the sum of 12 uniforms), 1 sigma.
    struct Noise(u64);

    impl Noise {
        fn next(&mut self) -> f64 {
            let mut sum = 0.0;
            for _ in 0..12 {
                self.0 = self
                    .0
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                sum += (self.0 >> 11) as f64 / (1u64 << 53) as f64;
            }
            sum - 6.0
        }
    }

    /// Flies a point mass (forward thrust switching between 0.08 N, reverse and nothing,
    /// heading turning) whose physics the model gets wrong: 10 % heavier, 20 % less drag and
    /// a steady 1.5 mN draught it does not know; fixes with 5 cm and 1.5 degree noise at 30 Hz
    /// and a gyro. Returns the rms velocity error and rms yaw-rate error of the estimate.
    fn fly(config: EstimatorConfig, gyro: bool) -> (f64, f64) {
        let model = ThrustModel::default();
        let mut est = Estimator::new(config);
        let mut noise = Noise(7);
        let (mut p, mut v, mut yaw) = ([0.0f64; 2], [0.0f64; 2], 0.0f64);
        let mut delivered = 0.0;
        let (mut sq_v, mut sq_r, mut n) = (0.0, 0.0, 0.0);
        let dt = 1.0 / 30.0;
        for i in 0..900u64 {
            let time = i as f64 * dt;
            let thrust = match (time / 5.0) as u32 % 3 {
                0 => 0.08,
                1 => -0.04,
                _ => 0.0,
            };
            let rate = 0.4 * (time / 3.0).sin();
            est.set_forward_thrust(t(i * 1000 / 30), thrust);
            // The truth over the next period, in fine steps.
            for _ in 0..10 {
                let h = dt / 10.0;
                delivered +=
                    (1.0 - (-h / model.motor_time_constant_s).exp()) * (thrust - delivered);
                let damping = 0.8
                    * (model.linear_damping_nspm + model.quadratic_drag_ns2pm2 * v[0].hypot(v[1]));
                let mass_kg = 1.1 * model.mass_kg;
                let a = [
                    (delivered * yaw.cos() - damping * v[0]) / mass_kg,
                    (delivered * yaw.sin() - damping * v[1] + 0.0015) / mass_kg,
                ];
                for k in 0..2 {
                    p[k] += v[k] * h + 0.5 * a[k] * h * h;
                    v[k] += a[k] * h;
                }
                yaw = wrap_pi(yaw + rate * h);
            }
            let now = t((i + 1) * 1000 / 30);
            est.update(
                now,
                Measurement {
                    xy_m: Some([p[0] + 0.05 * noise.next(), p[1] + 0.05 * noise.next()]),
                    yaw_rad: Some(wrap_pi(yaw + 0.026 * noise.next())),
                    height_m: Some(1.5),
                    yaw_rate_radps: gyro.then_some(rate),
                },
            );
            if i >= 60 {
                let e = est.estimate(now);
                sq_v +=
                    (e.velocity_ned_mps[0] - v[0]).powi(2) + (e.velocity_ned_mps[1] - v[1]).powi(2);
                sq_r += (e.yaw_rate_radps - rate).powi(2);
                n += 1.0;
            }
        }
        ((sq_v / n).sqrt(), (sq_r / n).sqrt())
    }

    #[test]
    fn the_thrust_model_and_the_gyro_steady_the_rates() {
        // GIVEN fixes as noisy as the CNN's, WHEN the blimp thrusts, brakes and turns, THEN
        // with the commanded thrust as the model's input the velocity error is less than half
        // of the constant-velocity filter's, and with the gyro the yaw-rate error a fifth.
        let mut constant_velocity = EstimatorConfig::default();
        constant_velocity.thrust_model.enabled = false;
        let (v_cv, r_cv) = fly(constant_velocity, false);
        let (v_model, r_gyro) = fly(EstimatorConfig::default(), true);
        eprintln!(
            "velocity rms {v_model:.4} vs {v_cv:.4} m/s, yaw rate rms {r_gyro:.4} vs {r_cv:.4} rad/s"
        );
        assert!(
            v_model < 0.5 * v_cv,
            "velocity rms {v_model:.4} vs {v_cv:.4} m/s"
        );
        assert!(
            r_gyro < 0.2 * r_cv,
            "yaw rate rms {r_gyro:.4} vs {r_cv:.4} rad/s"
        );
        // And the model's velocity is good in absolute terms: a few cm/s.
        assert!(v_model < 0.04, "{v_model}");
    }

    #[test]
    fn bad_thrust_and_gyro_values_do_not_poison_the_estimate() {
        let mut est = Estimator::new(EstimatorConfig::default());
        for i in 0..30u64 {
            est.set_forward_thrust(t(i * 33), if i % 2 == 0 { f64::NAN } else { f64::INFINITY });
            est.update(
                t(i * 33 + 1),
                Measurement {
                    xy_m: Some([1.0, 2.0]),
                    yaw_rad: Some(0.3),
                    height_m: Some(1.5),
                    yaw_rate_radps: Some(if i % 2 == 0 { f64::NAN } else { 1e9 }),
                },
            );
        }
        let e = est.estimate(t(30 * 33));
        assert!(
            e.position_ned_m
                .iter()
                .chain(&e.velocity_ned_mps)
                .all(|x| x.is_finite()),
            "{e:?}"
        );
        assert!(
            (e.position_ned_m[0] - 1.0).abs() < 0.05 && (e.yaw_rad - 0.3).abs() < 0.02,
            "{e:?}"
        );
    }
}
