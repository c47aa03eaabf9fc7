//! Geometry shared by the workspace: angles, and the rotations between the blimp's body frame
//! and the room's NED frame. Pure functions, no state; the one place these are written.
//!
//! Frames (DESIGN.md, "Frames and units"):
//! - **NED** (the room): x north along the room's long axis, y east, z down; origin on the floor
//!   at the centre of the flight area.
//! - **body**: x forward, y right, z down, at the gondola. Its attitude is ZYX Euler angles: yaw
//!   about z (0 along +x, positive clockwise seen from above), then pitch (positive nose up), then
//!   roll (positive right side down).
//! - **heading**: the body frame with pitch and roll taken out, horizontal (forward, right).
//!
//! All angles are radians; a wrapped angle lies in (-pi, pi].
//!
//! - [`wrap_pi`] ([`wrap_pi_f32`] for the CNN's `f32` headings), [`bearing_rad`],
//!   [`horizontal_distance_m`]: angles and distances in NED.
//! - [`body_to_ned`], [`heading_to_ned`]: typed rotations ([`Rotation3`], [`Rotation2`]); the
//!   inverse (NED to body) is `.inverse()` or `.inverse_transform_vector(..)`.
//!
//! ```
//! use geometry::{Vector3, body_to_ned, wrap_pi};
//!
//! let r = body_to_ned(std::f64::consts::FRAC_PI_2, 0.0, 0.0); // facing east, level
//! let forward_ned = r * Vector3::x();
//! assert!((forward_ned - Vector3::y()).norm() < 1e-12);
//! assert_eq!(wrap_pi(-std::f64::consts::PI), std::f64::consts::PI);
//! ```
#![warn(missing_docs)]

use std::f64::consts::{PI, TAU};

pub use nalgebra::{Rotation2, Rotation3, Vector2, Vector3};

/// Wraps an angle to the half-open interval (-pi, pi], radians (`-pi` maps to `pi`).
///
/// This is the workspace's one `f64` wrap (see [`wrap_pi_f32`] for the CNN's `f32` headings).
pub fn wrap_pi(angle_rad: f64) -> f64 {
    let a = angle_rad.rem_euclid(TAU);
    if a > PI { a - TAU } else { a }
}

/// Wraps an `f32` angle (the CNN's headings) to (-pi, pi] as `f32` rounds pi, radians.
///
/// Known limitation (kept on purpose): this is the `f32` formula vision used before this crate,
/// `(a + pi) mod 2 pi - pi`, which moves an angle already in range by up to half the `f32`
/// spacing below 2 pi (2.4e-7 rad). Every CNN heading goes through it, so the exact
/// `wrap_pi(f64::from(a)) as f32` would change every CNN flight's last bits; switching is this
/// one body and a new flight baseline.
pub fn wrap_pi_f32(angle_rad: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let a = (angle_rad + PI).rem_euclid(TAU) - PI;
    if a <= -PI { a + TAU } else { a }
}

/// Bearing in NED from `from` to `to`, radians in (-pi, pi]: 0 along +x (north), positive
/// clockwise seen from above. Only x and y are used.
pub fn bearing_rad(from_ned_m: [f64; 3], to_ned_m: [f64; 3]) -> f64 {
    (to_ned_m[1] - from_ned_m[1]).atan2(to_ned_m[0] - from_ned_m[0])
}

/// Horizontal (x, y) distance between two NED points, metres.
pub fn horizontal_distance_m(a_ned_m: [f64; 3], b_ned_m: [f64; 3]) -> f64 {
    (b_ned_m[0] - a_ned_m[0]).hypot(b_ned_m[1] - a_ned_m[1])
}

/// The rotation from the body frame (forward, right, down) to NED for ZYX Euler angles in
/// radians: `r * v_body = v_ned`. Its columns are the body's forward, right and down axes in NED.
pub fn body_to_ned(yaw_rad: f64, pitch_rad: f64, roll_rad: f64) -> Rotation3<f64> {
    Rotation3::from_euler_angles(roll_rad, pitch_rad, yaw_rad)
}

/// The horizontal rotation from the heading frame (forward, right) to (north, east) for a yaw in
/// radians: `r * v_heading = v_ne`. The same as [`body_to_ned`] with pitch and roll zero, in 2D.
pub fn heading_to_ned(yaw_rad: f64) -> Rotation2<f64> {
    Rotation2::new(yaw_rad)
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The matrix the renderer's camera wrote by hand before this crate (rows of R).
    fn hand_written_body_to_ned(yaw: f64, pitch: f64, roll: f64) -> [[f64; 3]; 3] {
        let (sy, cy) = yaw.sin_cos();
        let (sp, cp) = pitch.sin_cos();
        let (sr, cr) = roll.sin_cos();
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    }

    fn angles(rng: &mut ChaCha8Rng) -> (f64, f64, f64) {
        (
            rng.gen_range(-PI..=PI),
            rng.gen_range(-1.5..=1.5),
            rng.gen_range(-PI..=PI),
        )
    }

    #[test]
    fn wrap_stays_in_half_open_interval() {
        assert_eq!(wrap_pi(PI), PI);
        assert_eq!(wrap_pi(-PI), PI);
        assert_eq!(wrap_pi(0.0), 0.0);
        assert_eq!(wrap_pi(1.25), 1.25);
        assert!((wrap_pi(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap_pi(-7.0 * PI) - PI).abs() < 1e-9);
        for i in -1000..1000 {
            let a = wrap_pi(f64::from(i) * 0.037);
            assert!(a > -PI && a <= PI, "{a}");
        }
    }

    #[test]
    fn wrap_f32_stays_in_half_open_interval_and_near_the_f64_wrap() {
        use std::f32::consts::PI as PI_F32;
        assert_eq!(wrap_pi_f32(PI_F32), PI_F32);
        assert_eq!(wrap_pi_f32(-PI_F32), PI_F32);
        for i in -1000..1000 {
            let a = i as f32 * 0.037;
            let w = wrap_pi_f32(a);
            assert!(w > -PI_F32 && w <= PI_F32, "{w}");
            let exact = wrap_pi(f64::from(a));
            assert!(
                wrap_pi(f64::from(w) - exact).abs() < 5e-6,
                "{a}: {w} vs {exact}"
            );
        }
    }

    #[test]
    fn bearing_follows_ned_convention() {
        let o = [0.0, 0.0, 0.0];
        assert!((bearing_rad(o, [1.0, 0.0, 0.0])).abs() < 1e-12);
        assert!((bearing_rad(o, [0.0, 1.0, 0.0]) - PI / 2.0).abs() < 1e-12);
        assert!((bearing_rad(o, [0.0, -1.0, 0.0]) + PI / 2.0).abs() < 1e-12);
        assert!((horizontal_distance_m(o, [3.0, -4.0, 9.0]) - 5.0).abs() < 1e-12);
    }

    #[test]
    fn body_to_ned_is_the_hand_written_matrix_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(18);
        for _ in 0..10_000 {
            let (yaw, pitch, roll) = angles(&mut rng);
            let r = body_to_ned(yaw, pitch, roll);
            let old = hand_written_body_to_ned(yaw, pitch, roll);
            for (i, row) in old.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    assert_eq!(
                        r[(i, j)].to_bits(),
                        v.to_bits(),
                        "({i}, {j}) at {yaw} {pitch} {roll}"
                    );
                }
            }
            // The product sums in the hand-written order too: ((r0 v0) + r1 v1) + r2 v2.
            let v = [
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-2.0..2.0),
            ];
            let p = r * Vector3::from(v);
            for (i, row) in old.iter().enumerate() {
                let dot = row[0] * v[0] + row[1] * v[1] + row[2] * v[2];
                assert_eq!(p[i].to_bits(), dot.to_bits());
            }
        }
    }

    #[test]
    fn rotations_round_trip() {
        let mut rng = ChaCha8Rng::seed_from_u64(19);
        for _ in 0..1000 {
            let (yaw, pitch, roll) = angles(&mut rng);
            let r = body_to_ned(yaw, pitch, roll);
            let v = Vector3::new(rng.gen_range(-2.0..2.0), rng.gen_range(-2.0..2.0), 0.5);
            assert!((r.inverse_transform_vector(&(r * v)) - v).norm() < 1e-12);
            assert!((r.inverse() * r).matrix().is_identity(1e-12));
            let (roll2, pitch2, yaw2) = r.euler_angles();
            assert!(
                wrap_pi(yaw2 - yaw).abs() < 1e-9
                    && (pitch2 - pitch).abs() < 1e-9
                    && wrap_pi(roll2 - roll).abs() < 1e-9,
                "{yaw} {pitch} {roll} -> {yaw2} {pitch2} {roll2}"
            );
        }
    }

    #[test]
    fn heading_is_body_to_ned_without_swing() {
        let mut rng = ChaCha8Rng::seed_from_u64(20);
        for _ in 0..1000 {
            let yaw = rng.gen_range(-PI..=PI);
            let h = heading_to_ned(yaw);
            let r = body_to_ned(yaw, 0.0, 0.0);
            for (i, j) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                assert_eq!(h[(i, j)].to_bits(), r[(i, j)].to_bits());
            }
            let forward = h * Vector2::x();
            assert_eq!(forward.x.to_bits(), yaw.cos().to_bits());
            assert_eq!(forward.y.to_bits(), yaw.sin().to_bits());
        }
        let east = heading_to_ned(PI / 2.0) * Vector2::x();
        assert!((east - Vector2::y()).norm() < 1e-12);
    }
}
