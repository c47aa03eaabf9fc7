//! Motor mixing: a wrench demand (forward force, yaw torque, vertical force) to the four gondola
//! motor commands `[left forward, right forward, vertical 1, vertical 2]`, each in [-1, 1], with
//! the saturation of each axis reported back to the PIDs.
//!
//! Priority when the horizontal motors saturate: yaw torque first (the blimp must face the
//! waypoint), forward force gets what is left.

use serde::{Deserialize, Serialize};

use crate::pid::Saturation;

/// Forces and torque demanded by the controllers, in the body frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Wrench {
    /// Forward force along the body x axis, N.
    pub forward_n: f64,
    /// Upward force, N (positive raises the blimp; NED f_z = -up_n).
    pub up_n: f64,
    /// Yaw torque, N*m, positive clockwise seen from above (positive yaw in NED).
    pub yaw_nm: f64,
}

/// Thrust of a motor as a function of its command: a piecewise-linear table of
/// `(command, thrust fraction)` points for command in [0, 1], mirrored for reverse with its own
/// maximum. Thrust fraction 1 is the motor's maximum thrust in that direction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThrustCurve {
    /// Maximum forward (positive command) thrust, N.
    pub max_forward_n: f64,
    /// Maximum reverse (negative command) thrust magnitude, N.
    pub max_reverse_n: f64,
    /// `(command, fraction)` points, command strictly increasing from 0 to 1, fraction
    /// increasing from 0 to 1. Empty means linear.
    #[serde(default)]
    pub points: Vec<(f64, f64)>,
}

impl ThrustCurve {
    /// A linear motor.
    pub fn linear(max_forward_n: f64, max_reverse_n: f64) -> Self {
        Self {
            max_forward_n,
            max_reverse_n,
            points: Vec::new(),
        }
    }

    /// Thrust in N for a command in [-1, 1] (clamped).
    pub fn thrust_n(&self, command: f64) -> f64 {
        let u = command.clamp(-1.0, 1.0);
        let frac = self.fraction(u.abs());
        if u >= 0.0 {
            frac * self.max_forward_n
        } else {
            -frac * self.max_reverse_n
        }
    }

    /// The command in [-1, 1] that gives `thrust_n` (clamped to the motor's range).
    pub fn command(&self, thrust_n: f64) -> f64 {
        let (max, sign) = if thrust_n >= 0.0 {
            (self.max_forward_n, 1.0)
        } else {
            (self.max_reverse_n, -1.0)
        };
        if max <= 0.0 {
            return 0.0;
        }
        let frac = (thrust_n.abs() / max).clamp(0.0, 1.0);
        sign * self.inverse(frac)
    }

    fn fraction(&self, u: f64) -> f64 {
        if self.points.is_empty() {
            return u;
        }
        interpolate(&self.points, u, |p| p.0, |p| p.1)
    }

    fn inverse(&self, frac: f64) -> f64 {
        if self.points.is_empty() {
            return frac;
        }
        interpolate(&self.points, frac, |p| p.1, |p| p.0)
    }
}

fn interpolate(
    points: &[(f64, f64)],
    x: f64,
    key: fn(&(f64, f64)) -> f64,
    val: fn(&(f64, f64)) -> f64,
) -> f64 {
    let mut prev = (0.0, 0.0);
    for p in points {
        let (k, v) = (key(p), val(p));
        if x <= k {
            let span = k - prev.0;
            return if span <= 0.0 {
                v
            } else {
                prev.1 + (v - prev.1) * (x - prev.0) / span
            };
        }
        prev = (k, v);
    }
    prev.1
}

/// Geometry and motors of the gondola.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MixerConfig {
    /// Lateral distance from the centre line to each forward motor, m.
    pub lever_arm_m: f64,
    /// Left forward motor.
    pub left: ThrustCurve,
    /// Right forward motor.
    pub right: ThrustCurve,
    /// Vertical motor 1 (positive command pushes up).
    pub vertical_1: ThrustCurve,
    /// Vertical motor 2 (positive command pushes up).
    pub vertical_2: ThrustCurve,
}

impl Default for MixerConfig {
    /// GT-MAB-class gondola: 0.059 N forward per horizontal motor (reverse about 60 %, an
    /// estimate), 0.045 N up / 0.018 N down per vertical motor, 0.05 m lever arm (estimate).
    fn default() -> Self {
        Self {
            lever_arm_m: 0.05,
            left: ThrustCurve::linear(0.059, 0.0354),
            right: ThrustCurve::linear(0.059, 0.0354),
            vertical_1: ThrustCurve::linear(0.045, 0.018),
            vertical_2: ThrustCurve::linear(0.045, 0.018),
        }
    }
}

/// The mixer's answer: motor commands and which axes could not be delivered.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MixerOutput {
    /// `[left forward, right forward, vertical 1, vertical 2]`, each in [-1, 1].
    pub controls: [f32; 4],
    /// The wrench actually delivered (after saturation).
    pub achieved: Wrench,
    /// Saturation of the forward axis.
    pub forward: Saturation,
    /// Saturation of the yaw axis.
    pub yaw: Saturation,
    /// Saturation of the vertical axis.
    pub up: Saturation,
}

/// Mixes a wrench into motor commands. Pure function of its inputs.
pub fn mix(config: &MixerConfig, demand: Wrench) -> MixerOutput {
    let d = config.lever_arm_m.max(1e-6);
    // Per-motor thrust bounds: [lo, hi].
    let (l_lo, l_hi) = (-config.left.max_reverse_n, config.left.max_forward_n);
    let (r_lo, r_hi) = (-config.right.max_reverse_n, config.right.max_forward_n);

    // left = f/2 + tau/(2d), right = f/2 - tau/(2d). Differential thrust delta = left - right = tau/d.
    let delta_max = l_hi - r_lo; // left at its maximum, right at its minimum
    let delta_min = l_lo - r_hi;
    let want_delta = demand.yaw_nm / d;
    let delta = want_delta.clamp(delta_min, delta_max);
    let mut yaw = Saturation {
        upper: want_delta > delta_max,
        lower: want_delta < delta_min,
    };

    // With delta fixed, sum s = left + right must satisfy l_lo <= (s+delta)/2 <= l_hi and
    // r_lo <= (s-delta)/2 <= r_hi.
    let s_lo = (2.0 * l_lo - delta).max(2.0 * r_lo + delta);
    let s_hi = (2.0 * l_hi - delta).min(2.0 * r_hi + delta);
    let want_s = demand.forward_n;
    let (s, forward) = if s_lo > s_hi {
        // Cannot happen with sane curves; deliver the torque's midpoint.
        yaw = Saturation {
            upper: true,
            lower: true,
        };
        (
            (s_lo + s_hi) / 2.0,
            Saturation {
                upper: true,
                lower: true,
            },
        )
    } else {
        (
            want_s.clamp(s_lo, s_hi),
            Saturation {
                upper: want_s > s_hi,
                lower: want_s < s_lo,
            },
        )
    };
    let left = (s + delta) / 2.0;
    let right = (s - delta) / 2.0;

    let v_hi = config.vertical_1.max_forward_n + config.vertical_2.max_forward_n;
    let v_lo = -(config.vertical_1.max_reverse_n + config.vertical_2.max_reverse_n);
    let up_n = demand.up_n.clamp(v_lo, v_hi);
    let up = Saturation {
        upper: demand.up_n > v_hi,
        lower: demand.up_n < v_lo,
    };
    // Share the vertical force in proportion to each motor's capacity in that direction.
    let (c1, c2) = if up_n >= 0.0 {
        (
            config.vertical_1.max_forward_n,
            config.vertical_2.max_forward_n,
        )
    } else {
        (
            config.vertical_1.max_reverse_n,
            config.vertical_2.max_reverse_n,
        )
    };
    let share1 = if c1 + c2 > 0.0 { c1 / (c1 + c2) } else { 0.5 };
    let v1 = up_n * share1;
    let v2 = up_n - v1;

    let controls = [
        config.left.command(left) as f32,
        config.right.command(right) as f32,
        config.vertical_1.command(v1) as f32,
        config.vertical_2.command(v2) as f32,
    ];
    MixerOutput {
        controls,
        achieved: Wrench {
            forward_n: left + right,
            up_n,
            yaw_nm: (left - right) * d,
        },
        forward,
        yaw,
        up,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn pure_forward_drives_both_motors_equally() {
        let out = mix(
            &MixerConfig::default(),
            Wrench {
                forward_n: 0.059,
                up_n: 0.0,
                yaw_nm: 0.0,
            },
        );
        assert!(
            (out.controls[0] - 0.5).abs() < 1e-6 && (out.controls[1] - 0.5).abs() < 1e-6,
            "{out:?}"
        );
        assert_eq!(out.forward, Saturation::default());
    }

    #[test]
    fn positive_yaw_torque_pushes_left_motor_harder() {
        let out = mix(
            &MixerConfig::default(),
            Wrench {
                forward_n: 0.0,
                up_n: 0.0,
                yaw_nm: 0.001,
            },
        );
        assert!(out.controls[0] > 0.0 && out.controls[1] < 0.0, "{out:?}");
        assert!(close(out.achieved.yaw_nm, 0.001));
    }

    #[test]
    fn torque_has_priority_over_forward_force() {
        let cfg = MixerConfig::default();
        let out = mix(
            &cfg,
            Wrench {
                forward_n: 0.118,
                up_n: 0.0,
                yaw_nm: 0.002,
            },
        );
        assert!(close(out.achieved.yaw_nm, 0.002), "{out:?}");
        assert!(out.achieved.forward_n < 0.118);
        assert!(out.forward.upper && !out.yaw.upper);
        for c in out.controls {
            assert!((-1.0..=1.0).contains(&c));
        }
    }

    #[test]
    fn saturation_is_reported_for_each_axis() {
        let cfg = MixerConfig::default();
        let out = mix(
            &cfg,
            Wrench {
                forward_n: -1.0,
                up_n: 1.0,
                yaw_nm: -1.0,
            },
        );
        assert!(
            out.forward.lower && out.up.upper && out.yaw.lower,
            "{out:?}"
        );
        let out = mix(
            &cfg,
            Wrench {
                forward_n: 0.0,
                up_n: -1.0,
                yaw_nm: 0.0,
            },
        );
        assert!(out.up.lower);
        assert!(close(out.achieved.up_n, -0.036));
    }

    #[test]
    fn every_demand_gives_commands_in_range() {
        let cfg = MixerConfig::default();
        for f in [-1.0, -0.05, 0.0, 0.03, 0.2] {
            for t in [-0.01, -0.001, 0.0, 0.002, 0.01] {
                for u in [-0.1, 0.0, 0.05, 0.2] {
                    let out = mix(
                        &cfg,
                        Wrench {
                            forward_n: f,
                            up_n: u,
                            yaw_nm: t,
                        },
                    );
                    for c in out.controls {
                        assert!((-1.0..=1.0).contains(&c), "{f} {t} {u}: {out:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn thrust_curve_inverts() {
        let curve = ThrustCurve {
            max_forward_n: 0.06,
            max_reverse_n: 0.03,
            points: vec![(0.2, 0.0), (0.6, 0.5), (1.0, 1.0)],
        };
        for thrust in [0.0, 0.01, 0.03, 0.05, 0.06, -0.01, -0.03] {
            let u = curve.command(thrust);
            assert!((curve.thrust_n(u) - thrust).abs() < 1e-9, "{thrust} -> {u}");
        }
        assert!(close(curve.thrust_n(0.4), 0.015));
    }
}
