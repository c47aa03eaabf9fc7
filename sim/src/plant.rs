//! The blimp plant: rigid-body dynamics in x, y, z and yaw plus the pitch/roll swing of the
//! gondola pendulum, four lagged, thrust-limited motors, floor and ceiling contact, and a seeded
//! air-current disturbance.

use std::time::Duration;

use geometry::{Vector2, heading_to_ned, wrap_pi};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Fixed integration step of the plant (2 ms). [`Plant::step`] and the gondola sub-step at this
/// step and carry the remainder, so any sequence of `dt` that sums to the same total gives the
/// same, bit-identical state.
pub const PHYSICS_STEP: Duration = Duration::from_millis(2);

/// Standard gravity, m/s^2.
pub(crate) const GRAVITY_MPS2: f64 = 9.80665;

/// Random stream of the air-current generator (the laser uses its own stream of the same seed).
const WIND_STREAM: u64 = 1;

/// Physical parameters of the blimp. Defaults are GT-MAB-class figures from
/// `shared/reference/cnn-and-dynamics.md` section 5; values marked *estimate* are not from an
/// identification and were chosen so the plant behaves plausibly (cruise 0.1-0.5 m/s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    /// Rigid-body mass including helium, kg. Default 0.1249 (identified, GT-MAB).
    pub mass_kg: f64,
    /// Added mass along x and y, kg. Default 0.0466 (identified).
    pub added_mass_xy_kg: f64,
    /// Added mass along z, kg. Default 0.0545 (identified).
    pub added_mass_z_kg: f64,
    /// Linear damping along x and y, N*s/m. Default 0.0125 (identified).
    pub linear_damping_xy_nspm: f64,
    /// Linear damping along z, N*s/m. Default 0.048 (identified).
    pub linear_damping_z_nspm: f64,
    /// Quadratic drag along x and y, N*s^2/m^2. Default 0.22, *estimate*: both forward motors at
    /// full thrust (0.118 N) then reach a terminal speed of about 0.70 m/s.
    pub quadratic_drag_xy_ns2pm2: f64,
    /// Quadratic drag along z, N*s^2/m^2. Default 0.30, *estimate* (the envelope is wider than it
    /// is tall); full up thrust climbs at about 0.45 m/s.
    pub quadratic_drag_z_ns2pm2: f64,
    /// Yaw inertia including added inertia, kg*m^2. Default 0.009, *estimate*.
    pub yaw_inertia_kgm2: f64,
    /// Linear yaw damping, N*m*s/rad. Default 0.00098 (identified rotational damping).
    pub yaw_linear_damping_nmsprad: f64,
    /// Quadratic yaw damping, N*m*s^2/rad^2. Default 0.0015, *estimate*: one horizontal motor at
    /// full thrust gives about 1.1 rad/s, full differential thrust about 1.5 rad/s.
    pub yaw_quadratic_damping_nms2prad2: f64,
    /// Net weight minus buoyancy, N; positive means slightly heavy (sinks). Default 0.003,
    /// *estimate*: sinks at about 5 cm/s when unpowered.
    pub net_weight_n: f64,
    /// First-order time constant of each motor's thrust, s. Default 0.1, *estimate*.
    pub motor_time_constant_s: f64,
    /// Maximum forward thrust of each horizontal motor, N. Default 0.059 (OpenBlimp table).
    pub forward_thrust_max_n: f64,
    /// Reverse thrust of a horizontal motor as a fraction of its forward maximum. Default 0.6,
    /// *estimate*.
    pub reverse_thrust_ratio: f64,
    /// Maximum upward thrust of each vertical motor, N. Default 0.045 (OpenBlimp table).
    pub vertical_up_thrust_max_n: f64,
    /// Maximum downward thrust of each vertical motor, N. Default 0.018 (OpenBlimp table).
    pub vertical_down_thrust_max_n: f64,
    /// Thrust curve shared by all motors: `(command, thrust fraction)` points for command in
    /// [0, 1], command strictly increasing, mirrored for reverse. Empty (default) means linear.
    /// Same format as the autopilot mixer's `ThrustCurve::points`.
    pub thrust_curve: Vec<(f64, f64)>,
    /// Lateral distance of each horizontal motor from the centre line, m. Default 0.053,
    /// *estimate* (OpenBlimp's lever arm; GT-MAB's gondola is of the same size).
    pub motor_lever_arm_m: f64,
    /// Centre of gravity below the centre of buoyancy, m. Default 0.09705 (identified).
    pub cg_below_cb_m: f64,
    /// Thrust line below the centre of buoyancy, m. Default 0.26 (GT-MAB-class simulations).
    pub thrust_line_below_cb_m: f64,
    /// Pitch/roll inertia about the centre of buoyancy, kg*m^2. Default 0.007, *estimate*
    /// (0.005821 about the CG plus m*r_z^2).
    pub swing_inertia_kgm2: f64,
    /// Linear pitch/roll damping, N*m*s/rad. Default 0.004, *estimate* (swing decays with a
    /// time constant of about 3.5 s).
    pub swing_damping_nmsprad: f64,
    /// Coulomb friction coefficient of the gondola on the floor. Default 0.5, *estimate*.
    pub floor_friction_coefficient: f64,
    /// Highest reachable height of the reference point (the gondola), m: the envelope touches the
    /// ceiling there. Default 3.0.
    pub ceiling_height_m: f64,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            mass_kg: 0.1249,
            added_mass_xy_kg: 0.0466,
            added_mass_z_kg: 0.0545,
            linear_damping_xy_nspm: 0.0125,
            linear_damping_z_nspm: 0.048,
            quadratic_drag_xy_ns2pm2: 0.22,
            quadratic_drag_z_ns2pm2: 0.30,
            yaw_inertia_kgm2: 0.009,
            yaw_linear_damping_nmsprad: 0.00098,
            yaw_quadratic_damping_nms2prad2: 0.0015,
            net_weight_n: 0.003,
            motor_time_constant_s: 0.1,
            forward_thrust_max_n: 0.059,
            reverse_thrust_ratio: 0.6,
            vertical_up_thrust_max_n: 0.045,
            vertical_down_thrust_max_n: 0.018,
            thrust_curve: Vec::new(),
            motor_lever_arm_m: 0.053,
            cg_below_cb_m: 0.09705,
            thrust_line_below_cb_m: 0.26,
            swing_inertia_kgm2: 0.007,
            swing_damping_nmsprad: 0.004,
            floor_friction_coefficient: 0.5,
            ceiling_height_m: 3.0,
        }
    }
}

impl PlantConfig {
    /// Thrust in N of motor `index` (0, 1 horizontal; 2, 3 vertical) for a command in [-1, 1]
    /// (clamped; NaN gives 0). Positive is forward for horizontal motors and up for vertical ones.
    pub fn thrust_for_command_n(&self, index: usize, command: f64) -> f64 {
        let u = if command.is_nan() {
            0.0
        } else {
            command.clamp(-1.0, 1.0)
        };
        let frac = curve_fraction(&self.thrust_curve, u.abs());
        let (forward_max, reverse_max) = self.thrust_limits_n(index);
        if u >= 0.0 {
            frac * forward_max
        } else {
            -frac * reverse_max
        }
    }

    /// `(positive, negative)` thrust magnitudes at full command of motor `index`, N.
    pub(crate) fn thrust_limits_n(&self, index: usize) -> (f64, f64) {
        if index < 2 {
            (
                self.forward_thrust_max_n,
                self.forward_thrust_max_n * self.reverse_thrust_ratio,
            )
        } else {
            (
                self.vertical_up_thrust_max_n,
                self.vertical_down_thrust_max_n,
            )
        }
    }
}

fn curve_fraction(points: &[(f64, f64)], u: f64) -> f64 {
    if points.is_empty() {
        return u;
    }
    let mut prev = (0.0, 0.0);
    for &(c, f) in points {
        if u <= c {
            let span = c - prev.0;
            return if span <= 0.0 {
                f
            } else {
                prev.1 + (f - prev.1) * (u - prev.0) / span
            };
        }
        prev = (c, f);
    }
    prev.1
}

/// Seeded air-current disturbance: independent Ornstein-Uhlenbeck processes on the horizontal
/// forces, the vertical force and the yaw torque.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindConfig {
    /// Whether the disturbance acts at all. Default true.
    pub enabled: bool,
    /// Stationary standard deviation of the force along x and along y, N. Default 0.0015,
    /// *estimate* (the drag of a 5-7 cm/s air current).
    pub force_std_xy_n: f64,
    /// Stationary standard deviation of the vertical force, N. Default 0.0005, *estimate*.
    pub force_std_z_n: f64,
    /// Stationary standard deviation of the yaw torque, N*m. Default 0.00005, *estimate*.
    pub torque_std_yaw_nm: f64,
    /// Correlation time of all components, s. Default 5.0, *estimate*.
    pub correlation_time_s: f64,
    /// A steady horizontal force on top of the gusts (a draught from a door or a fan),
    /// `[north, east]`, N. Default `[0, 0]`. Acts while `enabled`.
    pub steady_force_ne_n: [f64; 2],
}

impl Default for WindConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            force_std_xy_n: 0.0015,
            force_std_z_n: 0.0005,
            torque_std_yaw_nm: 0.00005,
            correlation_time_s: 5.0,
            steady_force_ne_n: [0.0, 0.0],
        }
    }
}

/// The true state of the blimp, in the local NED frame of the room (origin on the floor at the
/// centre of the flight area, z down). Position is that of the gondola (where the laser sits).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BlimpState {
    /// Position, NED, m. Height is `-position_ned_m[2]`.
    pub position_ned_m: [f64; 3],
    /// Velocity, NED, m/s.
    pub velocity_ned_mps: [f64; 3],
    /// Heading, rad, 0 along +x, positive clockwise seen from above, wrapped to (-pi, pi].
    pub yaw_rad: f64,
    /// Yaw rate, rad/s (time derivative of `yaw_rad`).
    pub yaw_rate_radps: f64,
    /// Roll of the gondola swing, rad, positive right side down.
    pub roll_rad: f64,
    /// Pitch of the gondola swing, rad, positive nose up.
    pub pitch_rad: f64,
    /// Roll rate, rad/s (time derivative of `roll_rad`).
    pub roll_rate_radps: f64,
    /// Pitch rate, rad/s (time derivative of `pitch_rad`).
    pub pitch_rate_radps: f64,
}

impl BlimpState {
    /// Height above the floor, m (`-z`).
    pub fn height_m(&self) -> f64 {
        -self.position_ned_m[2]
    }

    /// At rest on the floor at `(x_m, y_m)` facing `yaw_rad` (wrapped to (-pi, pi]).
    pub fn on_floor(x_m: f64, y_m: f64, yaw_rad: f64) -> Self {
        Self {
            position_ned_m: [x_m, y_m, 0.0],
            yaw_rad: wrap_pi(yaw_rad),
            ..Self::default()
        }
    }
}

/// The simulated blimp: integrates [`BlimpState`] at the fixed [`PHYSICS_STEP`].
///
/// Model (all in the room's NED frame):
/// - horizontal: `(m + m_A) v' = R(yaw) [T_l + T_r, 0] + w_xy - (D + c |v|) v` (the envelope is
///   axisymmetric, so drag and added mass are the same in every horizontal direction);
/// - vertical: `(m + m_Az) w' = -(T_v1 + T_v2) + net_weight + w_z - (D_z + c_z |w|) w`;
/// - yaw: `I r' = d (T_l - T_r) + w_yaw - (D_r + c_r |r|) r` (left motor forward yaws clockwise);
/// - swing: pitch and roll pendulums about the centre of buoyancy, driven by the thrust couple
///   (thrust line below the CB) and by the inertial reaction of the CG to horizontal
///   acceleration, restored by `m g r_z sin`, linearly damped;
/// - motors: first-order lag towards the commanded thrust;
/// - contact: the floor (height 0) stops downward motion and adds Coulomb friction while the
///   blimp presses on it; the ceiling stops upward motion.
///
/// The damping terms are integrated linearly implicitly and positions semi-implicitly, so the
/// scheme is stable and dissipative at the fixed step.
///
/// Known limitations (intentional): thrust is rotated by yaw only (not by the swing); the swing
/// does not feed back into translation; no Coriolis terms (they vanish for equal horizontal
/// added masses rotating about z).
#[derive(Clone, Debug)]
pub struct Plant {
    config: PlantConfig,
    wind_config: WindConfig,
    rng: ChaCha8Rng,
    state: BlimpState,
    thrust_n: [f64; 4],
    /// Disturbance `[f_x, f_y, f_z, tau_yaw]`, N and N*m.
    wind: [f64; 4],
    acceleration_ned_mps2: [f64; 3],
    time: Duration,
    remainder: Duration,
}

impl Plant {
    /// A plant at `initial` with motors off; `seed` seeds the air-current disturbance.
    pub fn new(config: PlantConfig, wind: WindConfig, seed: u64, initial: BlimpState) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(WIND_STREAM);
        let mut state = initial;
        state.yaw_rad = wrap_pi(state.yaw_rad);
        Self {
            config,
            wind_config: wind,
            rng,
            state,
            thrust_n: [0.0; 4],
            wind: [0.0; 4],
            acceleration_ned_mps2: [0.0; 3],
            time: Duration::ZERO,
            remainder: Duration::ZERO,
        }
    }

    /// Advances by `dt` with `controls = [left forward, right forward, vertical 1, vertical 2]`,
    /// each in [-1, 1] (clamped; NaN counts as 0), held for the whole interval. Integrates whole
    /// [`PHYSICS_STEP`]s and carries the rest of `dt` to the next call.
    pub fn step(&mut self, controls: [f32; 4], dt: Duration) {
        let mut left = self.remainder + dt;
        while left >= PHYSICS_STEP {
            self.substep(controls);
            left -= PHYSICS_STEP;
        }
        self.remainder = left;
    }

    /// The current true state.
    pub fn state(&self) -> &BlimpState {
        &self.state
    }

    /// Simulated time of [`Plant::state`]: whole physics steps integrated so far (up to one
    /// [`PHYSICS_STEP`] behind the sum of the `dt` given, the rest is carried).
    pub fn time(&self) -> Duration {
        self.time
    }

    /// Present thrust of each motor after the lag, N: `[left, right]` positive forward,
    /// `[vertical 1, vertical 2]` positive up.
    pub fn motor_thrust_n(&self) -> [f64; 4] {
        self.thrust_n
    }

    /// Acceleration over the last physics step, NED, m/s^2 (what an accelerometer sees, plus
    /// gravity).
    pub fn acceleration_ned_mps2(&self) -> [f64; 3] {
        self.acceleration_ned_mps2
    }

    /// The plant's parameters.
    pub fn config(&self) -> &PlantConfig {
        &self.config
    }

    fn substep(&mut self, controls: [f32; 4]) {
        let h = PHYSICS_STEP.as_secs_f64();
        let c = &self.config;

        // Motors: first-order lag towards the commanded thrust.
        let alpha = if c.motor_time_constant_s > 0.0 {
            1.0 - (-h / c.motor_time_constant_s).exp()
        } else {
            1.0
        };
        for (i, thrust) in self.thrust_n.iter_mut().enumerate() {
            let target = c.thrust_for_command_n(i, f64::from(controls[i]));
            *thrust += (target - *thrust) * alpha;
        }
        let [t_left, t_right, t_v1, t_v2] = self.thrust_n;

        self.update_wind(h);
        let steady = if self.wind_config.enabled {
            self.wind_config.steady_force_ne_n
        } else {
            [0.0, 0.0]
        };
        let c = &self.config;
        let s = &mut self.state;

        // Translation.
        let m_xy = c.mass_kg + c.added_mass_xy_kg;
        let m_z = c.mass_kg + c.added_mass_z_kg;
        let forward_n = t_left + t_right;
        // Heading frame (forward, right) -> (north, east) at the start of the step.
        let heading = heading_to_ned(s.yaw_rad);
        let forward_ne = heading * Vector2::x();
        let f_ext = [
            forward_n * forward_ne.x + self.wind[0] + steady[0],
            forward_n * forward_ne.y + self.wind[1] + steady[1],
            -(t_v1 + t_v2) + c.net_weight_n + self.wind[2],
        ];
        let v_old = s.velocity_ned_mps;
        let speed_xy = v_old[0].hypot(v_old[1]);
        let damp_xy = c.linear_damping_xy_nspm + c.quadratic_drag_xy_ns2pm2 * speed_xy;
        let damp_z = c.linear_damping_z_nspm + c.quadratic_drag_z_ns2pm2 * v_old[2].abs();
        let mut v = [
            (v_old[0] + h * f_ext[0] / m_xy) / (1.0 + h * damp_xy / m_xy),
            (v_old[1] + h * f_ext[1] / m_xy) / (1.0 + h * damp_xy / m_xy),
            (v_old[2] + h * f_ext[2] / m_z) / (1.0 + h * damp_z / m_z),
        ];

        // Yaw.
        let yaw_torque = c.motor_lever_arm_m * (t_left - t_right) + self.wind[3];
        let r_old = s.yaw_rate_radps;
        let damp_r = c.yaw_linear_damping_nmsprad + c.yaw_quadratic_damping_nms2prad2 * r_old.abs();
        let mut r =
            (r_old + h * yaw_torque / c.yaw_inertia_kgm2) / (1.0 + h * damp_r / c.yaw_inertia_kgm2);

        // Floor friction while pressing on the floor.
        let pressing = s.position_ned_m[2] >= 0.0 && f_ext[2] > 0.0;
        if pressing {
            let friction_n = c.floor_friction_coefficient * f_ext[2];
            let speed = v[0].hypot(v[1]);
            if speed > 0.0 {
                let dv = (friction_n * h / m_xy).min(speed);
                v[0] -= v[0] / speed * dv;
                v[1] -= v[1] / speed * dv;
            }
            let dr = (friction_n * c.motor_lever_arm_m * h / c.yaw_inertia_kgm2).min(r.abs());
            r -= r.signum() * dr;
        }

        // Positions and contact.
        for (p, vel) in s.position_ned_m.iter_mut().zip(v) {
            *p += vel * h;
        }
        let mut on_floor = false;
        if s.position_ned_m[2] >= 0.0 {
            s.position_ned_m[2] = 0.0;
            v[2] = v[2].min(0.0);
            on_floor = true;
        }
        if s.position_ned_m[2] <= -c.ceiling_height_m {
            s.position_ned_m[2] = -c.ceiling_height_m;
            v[2] = v[2].max(0.0);
        }
        let accel = [
            (v[0] - v_old[0]) / h,
            (v[1] - v_old[1]) / h,
            (v[2] - v_old[2]) / h,
        ];
        s.velocity_ned_mps = v;
        s.yaw_rate_radps = r;
        s.yaw_rad = wrap_pi(s.yaw_rad + r * h);

        // Swing: pendulums about the CB.
        if on_floor {
            // The gondola sits on the floor and cannot swing.
            s.roll_rad = 0.0;
            s.pitch_rad = 0.0;
            s.roll_rate_radps = 0.0;
            s.pitch_rate_radps = 0.0;
        } else {
            let accel_heading = heading.inverse_transform_vector(&Vector2::new(accel[0], accel[1]));
            let (accel_forward, accel_right) = (accel_heading.x, accel_heading.y);
            let m_rz = c.mass_kg * c.cg_below_cb_m;
            let restoring = m_rz * GRAVITY_MPS2;
            let pitch_torque = c.thrust_line_below_cb_m * forward_n
                - m_rz * accel_forward
                - restoring * s.pitch_rad.sin();
            let roll_torque = m_rz * accel_right - restoring * s.roll_rad.sin();
            let i_s = c.swing_inertia_kgm2;
            let damp_s = 1.0 + h * c.swing_damping_nmsprad / i_s;
            s.pitch_rate_radps = (s.pitch_rate_radps + h * pitch_torque / i_s) / damp_s;
            s.roll_rate_radps = (s.roll_rate_radps + h * roll_torque / i_s) / damp_s;
            s.pitch_rad += s.pitch_rate_radps * h;
            s.roll_rad += s.roll_rate_radps * h;
        }

        self.acceleration_ned_mps2 = accel;
        self.time += PHYSICS_STEP;
    }

    fn update_wind(&mut self, h: f64) {
        let w = &self.wind_config;
        if !w.enabled {
            self.wind = [0.0; 4];
            return;
        }
        let decay = if w.correlation_time_s > 0.0 {
            (-h / w.correlation_time_s).exp()
        } else {
            0.0
        };
        let gain = (1.0 - decay * decay).sqrt();
        let stds = [
            w.force_std_xy_n,
            w.force_std_xy_n,
            w.force_std_z_n,
            w.torque_std_yaw_nm,
        ];
        for (value, std) in self.wind.iter_mut().zip(stds) {
            let n: f64 = StandardNormal.sample(&mut self.rng);
            *value = *value * decay + std * gain * n;
        }
    }
}

#[cfg(test)]
mod tests {
    use std::f64::consts::PI;

    use super::*;

    fn calm() -> WindConfig {
        WindConfig {
            enabled: false,
            ..WindConfig::default()
        }
    }

    fn neutral() -> PlantConfig {
        PlantConfig {
            net_weight_n: 0.0,
            ..PlantConfig::default()
        }
    }

    fn airborne(height_m: f64, yaw_rad: f64) -> BlimpState {
        BlimpState {
            position_ned_m: [0.0, 0.0, -height_m],
            yaw_rad,
            ..BlimpState::default()
        }
    }

    fn run(plant: &mut Plant, controls: [f32; 4], seconds: f64) {
        plant.step(controls, Duration::from_secs_f64(seconds));
    }

    fn horizontal_speed(s: &BlimpState) -> f64 {
        s.velocity_ned_mps[0].hypot(s.velocity_ned_mps[1])
    }

    #[test]
    fn full_forward_thrust_reaches_terminal_speed_along_heading() {
        // GIVEN a neutral blimp in still air facing +x, and one facing +y (yaw +90 deg)
        for (yaw, axis) in [(0.0, 0), (PI / 2.0, 1)] {
            let mut plant = Plant::new(neutral(), calm(), 1, airborne(1.5, yaw));
            // WHEN both forward motors run at full thrust for 30 s
            run(&mut plant, [1.0, 1.0, 0.0, 0.0], 30.0);
            // THEN it moves along its heading at 0.6-0.8 m/s, and has stopped accelerating
            let s = *plant.state();
            let v = horizontal_speed(&s);
            assert!((0.6..=0.8).contains(&v), "terminal speed {v}");
            assert!(s.velocity_ned_mps[axis] > 0.99 * v, "{s:?}");
            run(&mut plant, [1.0, 1.0, 0.0, 0.0], 5.0);
            assert!((horizontal_speed(plant.state()) - v).abs() < 1e-3);
            // and the forward thrust below the CB pitches the nose up (swing)
            assert!(plant.state().pitch_rad > 0.05, "{:?}", plant.state());
        }
    }

    #[test]
    fn coasting_loses_energy_monotonically() {
        let mut plant = Plant::new(
            neutral(),
            calm(),
            1,
            BlimpState {
                velocity_ned_mps: [0.5, -0.3, 0.2],
                yaw_rate_radps: 1.0,
                ..airborne(1.5, 0.3)
            },
        );
        let c = neutral();
        let energy = |s: &BlimpState| {
            let v = s.velocity_ned_mps;
            0.5 * (c.mass_kg + c.added_mass_xy_kg) * (v[0] * v[0] + v[1] * v[1])
                + 0.5 * (c.mass_kg + c.added_mass_z_kg) * v[2] * v[2]
                + 0.5 * c.yaw_inertia_kgm2 * s.yaw_rate_radps * s.yaw_rate_radps
        };
        let mut previous = energy(plant.state());
        let start = previous;
        for _ in 0..5000 {
            plant.step([0.0; 4], PHYSICS_STEP);
            let e = energy(plant.state());
            assert!(e <= previous, "energy rose from {previous} to {e}");
            previous = e;
        }
        assert!(previous < 0.01 * start);
    }

    #[test]
    fn left_motor_yaws_clockwise() {
        let mut plant = Plant::new(neutral(), calm(), 1, airborne(1.5, 0.0));
        run(&mut plant, [1.0, 0.0, 0.0, 0.0], 1.0);
        assert!(plant.state().yaw_rate_radps > 0.1, "{:?}", plant.state());
        let mut plant = Plant::new(neutral(), calm(), 1, airborne(1.5, 0.0));
        run(&mut plant, [0.0, 1.0, 0.0, 0.0], 1.0);
        assert!(plant.state().yaw_rate_radps < -0.1, "{:?}", plant.state());
    }

    #[test]
    fn full_differential_thrust_turns_at_one_to_two_radps() {
        for controls in [[1.0, 0.0, 0.0, 0.0], [1.0, -1.0, 0.0, 0.0]] {
            let mut plant = Plant::new(neutral(), calm(), 1, airborne(1.5, 0.0));
            run(&mut plant, controls, 20.0);
            let r = plant.state().yaw_rate_radps;
            assert!((1.0..=2.0).contains(&r), "{controls:?}: {r} rad/s");
            let yaw = plant.state().yaw_rad;
            assert!(yaw > -PI && yaw <= PI);
        }
    }

    #[test]
    fn unpowered_blimp_sinks_slowly_and_rests_on_the_floor() {
        let mut plant = Plant::new(PlantConfig::default(), calm(), 1, airborne(1.5, 0.0));
        run(&mut plant, [0.0; 4], 10.0);
        let s = *plant.state();
        assert!(s.height_m() < 1.5 && s.height_m() > 0.5, "{s:?}");
        assert!(s.velocity_ned_mps[2] > 0.0 && s.velocity_ned_mps[2] < 0.1);
        run(&mut plant, [0.0; 4], 60.0);
        let s = *plant.state();
        assert_eq!(s.height_m(), 0.0);
        assert_eq!(s.velocity_ned_mps, [0.0; 3]);
        // Friction holds it there.
        let before = s.position_ned_m;
        run(&mut plant, [0.0; 4], 5.0);
        assert_eq!(plant.state().position_ned_m, before);
    }

    #[test]
    fn vertical_full_up_climbs_to_the_ceiling() {
        let mut plant = Plant::new(
            PlantConfig::default(),
            calm(),
            1,
            BlimpState::on_floor(0.0, 0.0, 0.0),
        );
        run(&mut plant, [0.0, 0.0, 1.0, 1.0], 4.0);
        let s = *plant.state();
        assert!(s.height_m() > 1.0, "{s:?}");
        assert!((0.3..0.6).contains(&-s.velocity_ned_mps[2]), "{s:?}");
        run(&mut plant, [0.0, 0.0, 1.0, 1.0], 10.0);
        assert_eq!(plant.state().height_m(), 3.0);
        assert_eq!(plant.state().velocity_ned_mps[2], 0.0);
    }

    #[test]
    fn motor_lag_is_first_order() {
        let mut plant = Plant::new(neutral(), calm(), 1, airborne(1.5, 0.0));
        run(&mut plant, [1.0, -1.0, 1.0, -1.0], 0.1);
        let t = plant.motor_thrust_n();
        let frac = 1.0 - (-1.0f64).exp();
        assert!((t[0] - 0.059 * frac).abs() < 1e-9, "{t:?}");
        assert!((t[1] + 0.059 * 0.6 * frac).abs() < 1e-9, "{t:?}");
        assert!((t[2] - 0.045 * frac).abs() < 1e-9, "{t:?}");
        assert!((t[3] + 0.018 * frac).abs() < 1e-9, "{t:?}");
    }

    #[test]
    fn commands_are_clamped_and_nan_is_zero() {
        let mut a = Plant::new(neutral(), calm(), 1, airborne(1.5, 0.0));
        let mut b = a.clone();
        a.step([5.0, f32::NAN, -7.0, f32::NAN], Duration::from_secs(1));
        b.step([1.0, 0.0, -1.0, 0.0], Duration::from_secs(1));
        assert_eq!(a.state(), b.state());
        assert_eq!(a.motor_thrust_n(), b.motor_thrust_n());
    }

    fn bits(s: &BlimpState) -> Vec<u64> {
        let mut v: Vec<f64> = Vec::new();
        v.extend(s.position_ned_m);
        v.extend(s.velocity_ned_mps);
        v.extend([
            s.yaw_rad,
            s.yaw_rate_radps,
            s.roll_rad,
            s.pitch_rad,
            s.roll_rate_radps,
            s.pitch_rate_radps,
        ]);
        v.into_iter().map(f64::to_bits).collect()
    }

    fn wiggle(plant: &mut Plant) {
        for k in 0..300 {
            let u = ((k % 7) as f32 - 3.0) / 3.0;
            plant.step([u, -u * 0.5, 0.6, 0.6], Duration::from_millis(33));
        }
    }

    #[test]
    fn same_seed_same_bits_different_seed_differs() {
        let start = airborne(1.0, 0.2);
        let mut a = Plant::new(PlantConfig::default(), WindConfig::default(), 7, start);
        let mut b = Plant::new(PlantConfig::default(), WindConfig::default(), 7, start);
        let mut c = Plant::new(PlantConfig::default(), WindConfig::default(), 8, start);
        wiggle(&mut a);
        wiggle(&mut b);
        wiggle(&mut c);
        assert_eq!(bits(a.state()), bits(b.state()));
        assert_ne!(bits(a.state()), bits(c.state()));
    }

    #[test]
    fn wind_pushes_a_hovering_blimp_around() {
        let mut plant = Plant::new(neutral(), WindConfig::default(), 3, airborne(1.5, 0.0));
        run(&mut plant, [0.0; 4], 30.0);
        let s = plant.state();
        let drift = s.position_ned_m[0].hypot(s.position_ned_m[1]);
        assert!(drift > 0.01 && drift < 3.0, "drift {drift} m");
    }

    #[test]
    fn sub_stepping_is_exact() {
        let start = airborne(1.0, 0.0);
        let mut a = Plant::new(PlantConfig::default(), WindConfig::default(), 5, start);
        let mut b = a.clone();
        let mut c = a.clone();
        let controls = [0.8, 0.3, 0.5, 0.5];
        a.step(controls, Duration::from_millis(30));
        for _ in 0..15 {
            b.step(controls, Duration::from_millis(2));
        }
        for _ in 0..10 {
            c.step(controls, Duration::from_millis(3));
        }
        assert_eq!(bits(a.state()), bits(b.state()));
        assert_eq!(bits(a.state()), bits(c.state()));
        assert_eq!(a.time(), Duration::from_millis(30));
        assert_eq!(c.time(), Duration::from_millis(30));
        // A remainder is carried, not lost.
        let mut d = Plant::new(PlantConfig::default(), calm(), 5, start);
        d.step(controls, Duration::from_millis(3));
        assert_eq!(d.time(), Duration::from_millis(2));
        d.step(controls, Duration::from_millis(1));
        assert_eq!(d.time(), Duration::from_millis(4));
    }

    #[test]
    fn yaw_wraps_into_half_open_interval() {
        assert_eq!(BlimpState::on_floor(1.0, 2.0, -PI).yaw_rad, PI);
    }

    #[test]
    fn thrust_curve_interpolates() {
        let c = PlantConfig {
            thrust_curve: vec![(0.5, 0.25), (1.0, 1.0)],
            ..PlantConfig::default()
        };
        assert!((c.thrust_for_command_n(0, 0.5) - 0.059 * 0.25).abs() < 1e-12);
        assert!((c.thrust_for_command_n(0, 0.75) - 0.059 * 0.625).abs() < 1e-12);
        assert!((c.thrust_for_command_n(2, -1.0) + 0.018).abs() < 1e-12);
        assert_eq!(c.thrust_for_command_n(3, f64::NAN), 0.0);
    }

    mod properties {
        use super::*;
        use proptest::prelude::*;

        fn control() -> impl Strategy<Value = f32> {
            prop_oneof![
                -2.0f32..2.0,
                Just(f32::NAN),
                Just(f32::INFINITY),
                Just(f32::NEG_INFINITY)
            ]
        }

        proptest! {
            #![proptest_config(ProptestConfig::with_cases(64))]

            #[test]
            fn state_stays_finite_and_inside_the_room(
                steps in prop::collection::vec(
                    (prop::array::uniform4(control()), 0u64..200), 1..40),
                seed in any::<u64>(),
            ) {
                let mut plant = Plant::new(
                    PlantConfig::default(), WindConfig::default(), seed, airborne(1.0, 0.0));
                for (controls, ms) in steps {
                    plant.step(controls, Duration::from_millis(ms));
                    let s = plant.state();
                    prop_assert!(bits(s).iter().all(|b| f64::from_bits(*b).is_finite()));
                    prop_assert!((0.0..=3.0).contains(&s.height_m()));
                    prop_assert!(s.yaw_rad > -PI && s.yaw_rad <= PI);
                    prop_assert!(s.roll_rad.abs() < 1.0 && s.pitch_rad.abs() < 1.0);
                }
            }

            #[test]
            fn any_partition_of_time_gives_the_same_bits(
                cuts in prop::collection::vec(0u64..50_000, 0..20),
                seed in any::<u64>(),
            ) {
                let total_us = 500_000u64;
                let mut points: Vec<u64> = cuts.into_iter().map(|c| c % total_us).collect();
                points.push(total_us);
                points.sort_unstable();
                let start = airborne(1.0, 0.5);
                let controls = [0.7, -0.2, 0.4, 0.1];
                let mut whole = Plant::new(PlantConfig::default(), WindConfig::default(), seed, start);
                let mut parts = whole.clone();
                whole.step(controls, Duration::from_micros(total_us));
                let mut at = 0;
                for p in points {
                    parts.step(controls, Duration::from_micros(p - at));
                    at = p;
                }
                prop_assert_eq!(bits(whole.state()), bits(parts.state()));
                prop_assert_eq!(whole.time(), parts.time());
            }
        }
    }
}
