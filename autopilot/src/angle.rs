//! Angle helpers. All angles are radians.

use std::f64::consts::{PI, TAU};

/// Wraps an angle to (-pi, pi].
pub fn wrap_pi(angle_rad: f64) -> f64 {
    let mut a = angle_rad.rem_euclid(TAU);
    if a > PI {
        a -= TAU;
    }
    a
}

/// Bearing in NED from `from` to `to` (0 along +x/north, positive clockwise seen from above).
pub fn bearing_rad(from_ned_m: [f64; 3], to_ned_m: [f64; 3]) -> f64 {
    (to_ned_m[1] - from_ned_m[1]).atan2(to_ned_m[0] - from_ned_m[0])
}

/// Horizontal distance between two NED points, metres.
pub fn horizontal_distance_m(a_ned_m: [f64; 3], b_ned_m: [f64; 3]) -> f64 {
    (b_ned_m[0] - a_ned_m[0]).hypot(b_ned_m[1] - a_ned_m[1])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_stays_in_half_open_interval() {
        assert_eq!(wrap_pi(PI), PI);
        assert_eq!(wrap_pi(-PI), PI);
        assert!((wrap_pi(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap_pi(-7.0 * PI) - PI).abs() < 1e-9);
        for i in -100..100 {
            let a = wrap_pi(i as f64 * 0.37);
            assert!(a > -PI && a <= PI, "{a}");
        }
    }

    #[test]
    fn bearing_follows_ned_convention() {
        let o = [0.0, 0.0, 0.0];
        assert!((bearing_rad(o, [1.0, 0.0, 0.0])).abs() < 1e-12);
        assert!((bearing_rad(o, [0.0, 1.0, 0.0]) - PI / 2.0).abs() < 1e-12);
        assert!((bearing_rad(o, [0.0, -1.0, 0.0]) + PI / 2.0).abs() < 1e-12);
    }
}
