//! A PID controller: derivative on measurement, conditional anti-windup driven by
//! downstream saturation, output limits, reset.

use serde::{Deserialize, Serialize};

use crate::angle::wrap_pi;

/// Gains and limits of one PID loop. Units depend on the loop: the output unit per error unit
/// (for example N per metre for the distance loop).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidConfig {
    /// Proportional gain (output per error unit).
    pub kp: f64,
    /// Integral gain (output per error unit per second).
    pub ki: f64,
    /// Derivative gain (output per error unit per second of rate), applied to the measurement.
    pub kd: f64,
    /// Bound on the magnitude of the integral term's contribution to the output.
    pub integral_limit: f64,
    /// Bound on the magnitude of the output.
    pub output_limit: f64,
    /// The measured quantity is an angle: errors and rates are wrapped to (-pi, pi].
    #[serde(default)]
    pub angular: bool,
}

/// Which way the actuator behind this loop saturated on the previous step. The integrator may
/// only move away from a saturated side (it may shrink, never grow further into the limit).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Saturation {
    /// The output could not be raised any further.
    pub upper: bool,
    /// The output could not be lowered any further.
    pub lower: bool,
}

/// One update's terms, for telemetry and tuning.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PidOutput {
    /// Proportional term.
    pub p: f64,
    /// Integral term.
    pub i: f64,
    /// Derivative term (on measurement).
    pub d: f64,
    /// `p + i + d`, clamped to `output_limit`.
    pub output: f64,
}

/// A PID loop's state. Construct with [`Pid::new`], call [`Pid::update`] once per control step.
#[derive(Clone, Debug)]
pub struct Pid {
    config: PidConfig,
    integral: f64,
    last_measurement: Option<f64>,
}

impl Pid {
    /// A loop with zero integral and no derivative history.
    pub fn new(config: PidConfig) -> Self {
        Self {
            config,
            integral: 0.0,
            last_measurement: None,
        }
    }

    /// The gains in use.
    pub fn config(&self) -> &PidConfig {
        &self.config
    }

    /// Replaces the gains, keeping the state (the integral is re-clamped to the new limit).
    pub fn set_config(&mut self, config: PidConfig) {
        self.config = config;
        self.integral = clamp_sym(self.integral, self.config.integral_limit);
    }

    /// Forgets the integral and the derivative history (on mode changes).
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.last_measurement = None;
    }

    /// One step. `dt_s` is the time since the previous call in seconds; a non-positive or
    /// non-finite `dt_s` gives a proportional-only output and changes no state. The derivative
    /// is the finite difference of the measurement.
    pub fn update(
        &mut self,
        setpoint: f64,
        measurement: f64,
        dt_s: f64,
        saturation: Saturation,
    ) -> PidOutput {
        self.update_inner(setpoint, measurement, None, dt_s, saturation)
    }

    /// As [`Pid::update`], with the measurement's rate supplied (from a filter or a gyro) for
    /// the derivative term instead of differencing a noisy measurement.
    pub fn update_with_rate(
        &mut self,
        setpoint: f64,
        measurement: f64,
        measurement_rate: f64,
        dt_s: f64,
        saturation: Saturation,
    ) -> PidOutput {
        self.update_inner(
            setpoint,
            measurement,
            Some(measurement_rate),
            dt_s,
            saturation,
        )
    }

    fn update_inner(
        &mut self,
        setpoint: f64,
        measurement: f64,
        measured_rate: Option<f64>,
        dt_s: f64,
        saturation: Saturation,
    ) -> PidOutput {
        let c = self.config;
        let error = if c.angular {
            wrap_pi(setpoint - measurement)
        } else {
            setpoint - measurement
        };
        let p = c.kp * error;
        if !(dt_s > 0.0 && dt_s.is_finite() && error.is_finite()) {
            let output = clamp_sym(p + self.integral, c.output_limit);
            return PidOutput {
                p,
                i: self.integral,
                d: 0.0,
                output,
            };
        }
        let rate = match (measured_rate, self.last_measurement) {
            (Some(r), _) if r.is_finite() => r,
            (_, Some(last)) if c.angular => wrap_pi(measurement - last) / dt_s,
            (_, Some(last)) => (measurement - last) / dt_s,
            _ => 0.0,
        };
        self.last_measurement = Some(measurement);
        let d = -c.kd * rate;

        let step = c.ki * error * dt_s;
        let blocked = (step > 0.0 && saturation.upper) || (step < 0.0 && saturation.lower);
        if !blocked {
            self.integral = clamp_sym(self.integral + step, c.integral_limit);
        }
        let i = self.integral;
        let output = clamp_sym(p + i + d, c.output_limit);
        PidOutput { p, i, d, output }
    }
}

fn clamp_sym(value: f64, limit: f64) -> f64 {
    let limit = limit.abs();
    value.clamp(-limit, limit)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> PidConfig {
        PidConfig {
            kp: 2.0,
            ki: 1.0,
            kd: 0.5,
            integral_limit: 1.0,
            output_limit: 3.0,
            angular: false,
        }
    }

    #[test]
    fn proportional_term_and_output_limit() {
        let mut pid = Pid::new(PidConfig {
            ki: 0.0,
            kd: 0.0,
            ..cfg()
        });
        assert_eq!(pid.update(1.0, 0.0, 0.1, Saturation::default()).output, 2.0);
        assert_eq!(
            pid.update(10.0, 0.0, 0.1, Saturation::default()).output,
            3.0
        );
        assert_eq!(
            pid.update(-10.0, 0.0, 0.1, Saturation::default()).output,
            -3.0
        );
    }

    #[test]
    fn derivative_acts_on_measurement_not_setpoint() {
        let mut pid = Pid::new(PidConfig {
            kp: 0.0,
            ki: 0.0,
            ..cfg()
        });
        pid.update(0.0, 0.0, 0.1, Saturation::default());
        // A setpoint step gives no derivative kick.
        assert_eq!(pid.update(5.0, 0.0, 0.1, Saturation::default()).d, 0.0);
        // A measurement rising at 1 unit/s gives -kd * 1.
        let out = pid.update(5.0, 0.1, 0.1, Saturation::default());
        assert!((out.d + 0.5).abs() < 1e-9, "{out:?}");
    }

    #[test]
    fn integral_is_limited_and_frozen_into_saturation() {
        let mut pid = Pid::new(PidConfig {
            kp: 0.0,
            kd: 0.0,
            ..cfg()
        });
        for _ in 0..100 {
            pid.update(1.0, 0.0, 0.1, Saturation::default());
        }
        assert_eq!(pid.update(1.0, 0.0, 0.1, Saturation::default()).i, 1.0);
        pid.reset();
        let up = Saturation {
            upper: true,
            lower: false,
        };
        for _ in 0..10 {
            assert_eq!(
                pid.update(1.0, 0.0, 0.1, up).i,
                0.0,
                "must not wind up into the limit"
            );
        }
        // It may still unwind away from the saturated side.
        assert!(pid.update(-1.0, 0.0, 0.1, up).i < 0.0);
    }

    #[test]
    fn angular_error_takes_the_short_way_round() {
        let mut pid = Pid::new(PidConfig {
            ki: 0.0,
            kd: 0.0,
            angular: true,
            ..cfg()
        });
        let out = pid.update(3.1, -3.1, 0.1, Saturation::default());
        // 3.1 - (-3.1) = 6.2 wraps to about -0.083: turn the other way.
        assert!(out.p < 0.0 && out.p > -0.2, "{out:?}");
    }

    #[test]
    fn supplied_rate_replaces_the_finite_difference() {
        let mut pid = Pid::new(PidConfig {
            kp: 0.0,
            ki: 0.0,
            ..cfg()
        });
        pid.update(0.0, 0.0, 0.1, Saturation::default());
        // The measurement jumped (noise), but the filter says it is still: no kick.
        let out = pid.update_with_rate(0.0, 0.3, 0.0, 0.1, Saturation::default());
        assert_eq!(out.d, 0.0);
        let out = pid.update_with_rate(0.0, 0.3, 2.0, 0.1, Saturation::default());
        assert!((out.d + 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_dt_changes_no_state() {
        let mut pid = Pid::new(cfg());
        let out = pid.update(1.0, 0.0, 0.0, Saturation::default());
        assert_eq!(out.i, 0.0);
        let out = pid.update(1.0, 0.0, f64::NAN, Saturation::default());
        assert_eq!(out.i, 0.0);
    }

    #[test]
    fn closes_a_loop_on_a_double_integrator() {
        // GIVEN a unit mass with light damping, WHEN the PID drives it to 1,
        // THEN it settles there without steady-state error.
        let mut pid = Pid::new(PidConfig {
            kp: 4.0,
            ki: 0.5,
            kd: 3.0,
            integral_limit: 2.0,
            output_limit: 10.0,
            angular: false,
        });
        let (mut x, mut v) = (0.0_f64, 0.0_f64);
        let dt = 0.01;
        for _ in 0..3000 {
            let u = pid.update(1.0, x, dt, Saturation::default()).output;
            v += (u - 0.1 * v + 0.2) * dt; // constant disturbance 0.2 needs the integral
            x += v * dt;
        }
        assert!((x - 1.0).abs() < 0.01, "x = {x}");
    }
}
