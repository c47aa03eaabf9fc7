//! The autopilot's typed configuration: every gain and limit, with defaults that fly the
//! simulated GT-MAB well. Loaded from the `[autopilot]` section of the configuration file.

use serde::{Deserialize, Serialize};

use crate::mixer::MixerConfig;
use crate::pid::PidConfig;

/// All gains and limits of the autopilot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutopilotConfig {
    /// Distance to the target (m) -> forward force (N).
    pub distance: PidConfig,
    /// Height error (m) -> upward force (N).
    pub height: PidConfig,
    /// Heading error (rad) -> yaw torque (N*m).
    pub heading: PidConfig,
    /// Gondola geometry and motor curves.
    pub mixer: MixerConfig,
    /// Guidance settings.
    pub guidance: GuidanceConfig,
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        Self {
            distance: PidConfig {
                kp: 0.08,
                ki: 0.0,
                kd: 0.10,
                integral_limit: 0.01,
                output_limit: 0.08,
                angular: false,
            },
            height: PidConfig {
                kp: 0.25,
                ki: 0.03,
                kd: 0.25,
                integral_limit: 0.03,
                output_limit: 0.09,
                angular: false,
            },
            // The torque limit stays within what the two forward motors give as a pure couple
            // (2 x 0.0354 N reverse x 0.05 m = 0.00354 N*m): beyond it the mixer, keeping
            // the torque, adds forward thrust, and a turn on the spot would drive the blimp
            // off its point.
            heading: PidConfig {
                kp: 0.006,
                ki: 0.0,
                kd: 0.010,
                integral_limit: 0.001,
                output_limit: 0.0035,
                angular: true,
            },
            mixer: MixerConfig::default(),
            guidance: GuidanceConfig::default(),
        }
    }
}

/// Guidance: how targets become setpoints.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GuidanceConfig {
    /// Default waypoint acceptance radius, m (the paper: 0.25 m).
    pub acceptance_radius_m: f64,
    /// How mission legs are flown: along the line from the previous waypoint (default) or, as
    /// in the paper, pointing at the next waypoint.
    pub steering: Steering,
    /// Look-ahead of line following: the blimp steers at the point this far ahead of its
    /// projection on the leg, so it turns back onto the line by `atan(cross_track /
    /// lookahead)`, m.
    pub lookahead_m: f64,
    /// Line following at a corner (a leg that starts where the previous one ended): the blimp
    /// keeps to the leg it came on until it is this far short of the corner, then turns onto
    /// the next leg, m.
    pub corner_turn_m: f64,
    /// Line following: the speed cap at the corner's turn; approaching it the cap is
    /// `min(cruise, corner_speed + approach_gain * (distance to the end - corner_turn))`, m/s.
    pub corner_speed_mps: f64,
    /// Line following: gain of the cross-track integral (against a steady drift), which
    /// shifts the line steered to by `xt_integral * integral of cross-track dt`, at most 0.2
    /// m; 0 for none, 1/s.
    pub xt_integral_per_s: f64,
    /// Line following: time constant of the low-pass on the velocity the drift correction
    /// reads (a camera fix's velocity is noisy); 0 for none, s.
    pub drift_filter_s: f64,
    /// Station keeping: once this close to the point, the blimp stops turning towards it,
    /// holds its heading and corrects only along its axis (forward or reverse thrust), m.
    pub station_capture_m: f64,
    /// Station keeping: the blimp keeps its heading while it stays within this distance of the
    /// point; beyond it, it turns and flies back (a new approach), m.
    pub station_radius_m: f64,
    /// Cruise speed cap, m/s.
    pub cruise_speed_mps: f64,
    /// Approach speed per metre of distance to the target: the speed cap is
    /// `min(cruise_speed, approach_gain * distance)`, so the blimp arrives slowly enough to
    /// turn inside the acceptance radius, 1/s.
    pub approach_gain_per_s: f64,
    /// Drift compensation: the heading setpoint turns against the sideways velocity by
    /// `atan(drift_gain * v_cross / v_aim)`, dimensionless.
    pub drift_gain: f64,
    /// Largest drift correction, rad.
    pub max_drift_correction_rad: f64,
    /// Gain of the speed governor: forward force is capped at
    /// `speed_gain * (cruise_speed - forward_speed)`, N per m/s.
    pub speed_gain_n_per_mps: f64,
    /// Heading error at which forward force starts to fade out, rad.
    pub fade_start_rad: f64,
    /// Heading error at and beyond which forward force is zero, rad.
    pub fade_end_rad: f64,
    /// Height of NAV_TAKEOFF without a height, and of the built-in mission, m.
    pub takeoff_height_m: f64,
    /// Height tolerance for takeoff arrival, m.
    pub height_tolerance_m: f64,
    /// Heading tolerance for CONDITION_YAW, rad.
    pub yaw_tolerance_rad: f64,
    /// Descent rate while landing, m/s.
    pub descent_rate_mps: f64,
    /// Below this height the blimp counts as landed, m.
    pub landed_height_m: f64,
    /// A landing comes straight down below this height, with no horizontal thrust and the
    /// heading held: near the floor the camera sees mostly floor and its fixes are at their
    /// worst, so chasing them would fly the blimp off its spot; 0 for never, m.
    pub final_descent_height_m: f64,
}

impl Default for GuidanceConfig {
    fn default() -> Self {
        Self {
            acceptance_radius_m: 0.25,
            steering: Steering::LineFollowing,
            lookahead_m: 0.8,
            corner_turn_m: 0.25,
            corner_speed_mps: 0.08,
            xt_integral_per_s: 0.0,
            drift_filter_s: 0.0,
            station_capture_m: 0.08,
            station_radius_m: 0.2,
            cruise_speed_mps: 0.35,
            approach_gain_per_s: 0.5,
            drift_gain: 4.0,
            max_drift_correction_rad: 60f64.to_radians(),
            speed_gain_n_per_mps: 0.4,
            fade_start_rad: 15f64.to_radians(),
            fade_end_rad: 60f64.to_radians(),
            takeoff_height_m: 1.8,
            height_tolerance_m: 0.1,
            yaw_tolerance_rad: 5f64.to_radians(),
            descent_rate_mps: 0.2,
            landed_height_m: 0.08,
            final_descent_height_m: 0.6,
        }
    }
}

/// How mission legs are steered.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Steering {
    /// The paper's navigator: the nose points at the next waypoint (with a drift correction),
    /// so a blimp pushed off the leg flies a curve to the waypoint. Parameter value 0.
    PointAtWaypoint,
    /// Line following with a look-ahead (pure pursuit, as PX4's and ArduPilot's navigators):
    /// the blimp flies the leg from the previous waypoint to the next. Parameter value 1.
    #[default]
    LineFollowing,
}

impl Steering {
    /// The parameter value (NAV_GUIDANCE): 0 point at the waypoint, 1 line following.
    pub fn index(self) -> i32 {
        match self {
            Steering::PointAtWaypoint => 0,
            Steering::LineFollowing => 1,
        }
    }

    /// The steering for a parameter value; `None` for a value other than 0 or 1.
    pub fn from_index(index: i32) -> Option<Self> {
        match index {
            0 => Some(Steering::PointAtWaypoint),
            1 => Some(Steering::LineFollowing),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn toml_round_trip_and_unknown_fields_rejected() {
        let cfg = AutopilotConfig::default();
        let text = toml::to_string(&cfg).expect("serialise");
        let back: AutopilotConfig = toml::from_str(&text).expect("parse");
        assert_eq!(back, cfg);
        let partial: AutopilotConfig =
            toml::from_str("[guidance]\ncruise_speed_mps = 0.4\n").expect("partial");
        assert_eq!(partial.guidance.cruise_speed_mps, 0.4);
        assert_eq!(partial.height, cfg.height);
        assert!(toml::from_str::<AutopilotConfig>("[guidance]\ncruise_sped = 0.4\n").is_err());
        let paper: AutopilotConfig =
            toml::from_str("[guidance]\nsteering = \"point_at_waypoint\"\n").expect("steering");
        assert_eq!(paper.guidance.steering, Steering::PointAtWaypoint);
        assert!(toml::from_str::<AutopilotConfig>("[guidance]\nsteering = \"zigzag\"\n").is_err());
    }

    #[test]
    fn steering_parameter_values() {
        for s in [Steering::PointAtWaypoint, Steering::LineFollowing] {
            assert_eq!(Steering::from_index(s.index()), Some(s));
        }
        assert_eq!(Steering::from_index(2), None);
        assert_eq!(Steering::from_index(-1), None);
    }
}
