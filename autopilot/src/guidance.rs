//! Horizontal path geometry: a straight [`Leg`] between two points with its cross-track error,
//! the distance still to go and the pure-pursuit course (PX4's and ArduPilot's line guidance),
//! and the distance from a point to a polyline (the cross-track figure of a flown path).
//!
//! Everything here is horizontal: the z of the points is ignored.

use crate::angle::wrap_pi;

/// Legs shorter than this have no direction, m.
const MIN_LEG_M: f64 = 1e-3;

/// A straight horizontal leg from one point to another, local NED (z is ignored).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Leg {
    /// Start of the leg (the previous waypoint), local NED, m.
    pub from_ned_m: [f64; 3],
    /// End of the leg (the waypoint flown to), local NED, m.
    pub to_ned_m: [f64; 3],
}

impl Leg {
    /// The leg from `from_ned_m` to `to_ned_m`.
    pub fn new(from_ned_m: [f64; 3], to_ned_m: [f64; 3]) -> Self {
        Self {
            from_ned_m,
            to_ned_m,
        }
    }

    /// Horizontal length, m.
    pub fn length_m(&self) -> f64 {
        (self.to_ned_m[0] - self.from_ned_m[0]).hypot(self.to_ned_m[1] - self.from_ned_m[1])
    }

    /// Unit direction `[north, east]`; `None` for a leg shorter than 1 mm.
    fn direction(&self) -> Option<[f64; 2]> {
        let len = self.length_m();
        (len >= MIN_LEG_M).then(|| {
            [
                (self.to_ned_m[0] - self.from_ned_m[0]) / len,
                (self.to_ned_m[1] - self.from_ned_m[1]) / len,
            ]
        })
    }

    /// Bearing of the leg (NED: 0 north, positive clockwise), rad; `None` for a leg shorter
    /// than 1 mm.
    pub fn bearing_rad(&self) -> Option<f64> {
        self.direction().map(|u| u[1].atan2(u[0]))
    }

    /// Signed cross-track error of `position_ned_m` from the (extended) leg line: positive
    /// right of the leg, seen from above facing along it, m. Zero for a leg shorter than 1 mm.
    pub fn cross_track_m(&self, position_ned_m: [f64; 3]) -> f64 {
        self.direction().map_or(0.0, |u| {
            let (dn, de) = (
                position_ned_m[0] - self.from_ned_m[0],
                position_ned_m[1] - self.from_ned_m[1],
            );
            u[0] * de - u[1] * dn
        })
    }

    /// Distance still to go along the leg, from the projection of `position_ned_m` to the end
    /// of the leg; negative past the end, m. For a leg shorter than 1 mm, the distance to its
    /// end.
    pub fn to_go_m(&self, position_ned_m: [f64; 3]) -> f64 {
        let (dn, de) = (
            self.to_ned_m[0] - position_ned_m[0],
            self.to_ned_m[1] - position_ned_m[1],
        );
        match self.direction() {
            Some(u) => u[0] * dn + u[1] * de,
            None => dn.hypot(de),
        }
    }

    /// Pure pursuit: the course (rad, NED) from `position_ned_m` towards the point
    /// `lookahead_m` ahead of its projection on the leg line, extended past the end so the
    /// course never swings round near the waypoint. It turns towards the line by
    /// `atan(cross_track / lookahead)`. `None` for a leg shorter than 1 mm or a look-ahead that
    /// is not a positive number.
    pub fn pursuit_course_rad(&self, position_ned_m: [f64; 3], lookahead_m: f64) -> Option<f64> {
        if !(lookahead_m > 0.0 && lookahead_m.is_finite()) {
            return None;
        }
        let bearing = self.bearing_rad()?;
        let xt = self.cross_track_m(position_ned_m);
        Some(wrap_pi(bearing + (-xt).atan2(lookahead_m)))
    }
}

/// Horizontal distance from `position_ned_m` to the polyline through `path_ned_m` (closed: the
/// last point joins the first), m; `None` for an empty path. A single point is its own path.
pub fn distance_to_path_m(
    position_ned_m: [f64; 3],
    path_ned_m: &[[f64; 3]],
    closed: bool,
) -> Option<f64> {
    let first = path_ned_m.first()?;
    let to_point = |q: &[f64; 3]| (position_ned_m[0] - q[0]).hypot(position_ned_m[1] - q[1]);
    let mut best = to_point(first);
    let joins = path_ned_m
        .windows(2)
        .map(|w| (w[0], w[1]))
        .chain(closed.then(|| (path_ned_m[path_ned_m.len() - 1], *first)));
    for (a, b) in joins {
        let leg = Leg::new(a, b);
        let along = leg.length_m() - leg.to_go_m(position_ned_m);
        let d = if along <= 0.0 {
            to_point(&a)
        } else if along >= leg.length_m() {
            to_point(&b)
        } else {
            leg.cross_track_m(position_ned_m).abs()
        };
        best = best.min(d);
    }
    Some(best)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn cross_track_is_positive_right_of_the_leg() {
        // North-going leg: east of it is right.
        let leg = Leg::new([0.0, 0.0, -1.0], [2.0, 0.0, -1.0]);
        assert!(close(leg.cross_track_m([1.0, 0.3, 0.0]), 0.3));
        assert!(close(leg.cross_track_m([1.0, -0.2, 0.0]), -0.2));
        // East-going leg: south of it is right.
        let leg = Leg::new([0.0, 0.0, 0.0], [0.0, 2.0, 0.0]);
        assert!(close(leg.cross_track_m([-0.4, 1.0, 0.0]), 0.4));
        assert!(close(
            leg.bearing_rad().expect("bearing"),
            std::f64::consts::FRAC_PI_2
        ));
    }

    #[test]
    fn to_go_is_measured_along_the_leg_and_negative_past_its_end() {
        let leg = Leg::new([0.0, 0.0, 0.0], [2.0, 0.0, 0.0]);
        assert!(close(leg.to_go_m([0.5, 0.7, 0.0]), 1.5));
        assert!(close(leg.to_go_m([2.3, -0.1, 0.0]), -0.3));
        let point = Leg::new([1.0, 1.0, 0.0], [1.0, 1.0, 0.0]);
        assert!(close(point.to_go_m([1.3, 1.4, 0.0]), 0.5));
        assert_eq!(point.bearing_rad(), None);
        assert_eq!(point.pursuit_course_rad([0.0; 3], 0.5), None);
    }

    #[test]
    fn pursuit_turns_towards_the_line_and_not_round_the_waypoint() {
        let leg = Leg::new([0.0, 0.0, 0.0], [2.0, 0.0, 0.0]);
        // On the line: along it.
        assert!(close(
            leg.pursuit_course_rad([1.0, 0.0, 0.0], 0.5).expect("c"),
            0.0
        ));
        // 0.5 m right (east) with a 0.5 m look-ahead: 45 degrees back to the left.
        let c = leg.pursuit_course_rad([1.0, 0.5, 0.0], 0.5).expect("c");
        assert!(close(c, -std::f64::consts::FRAC_PI_4), "{c}");
        // Just short of and just past the waypoint, a little off the line: still along the
        // leg, not at the waypoint (pointing at it would turn the nose through 180 degrees).
        for x in [1.99, 2.01] {
            let c = leg.pursuit_course_rad([x, 0.01, 0.0], 0.5).expect("c");
            assert!(c.abs() < 0.03, "{x}: {c}");
        }
        assert_eq!(leg.pursuit_course_rad([0.0; 3], 0.0), None);
        assert_eq!(leg.pursuit_course_rad([0.0; 3], f64::NAN), None);
    }

    #[test]
    fn distance_to_a_closed_square() {
        let sq = [
            [1.0, 1.0, -1.8],
            [1.0, -1.0, -1.8],
            [-1.0, -1.0, -1.8],
            [-1.0, 1.0, -1.8],
        ];
        let d = |x: f64, y: f64, closed: bool| {
            distance_to_path_m([x, y, 0.0], &sq, closed).expect("non-empty")
        };
        assert!(close(d(0.0, 0.0, true), 1.0));
        assert!(close(d(1.1, 0.0, true), 0.1));
        assert!(close(d(0.9, 0.5, true), 0.1));
        // Outside a corner: the distance to the corner point.
        assert!(close(d(1.3, 1.4, true), 0.5));
        // The closing edge (south-east to north-east) only counts when closed.
        assert!(close(d(0.0, 0.9, true), 0.1));
        assert!(close(d(0.0, 0.9, false), 1.0));
        assert_eq!(distance_to_path_m([0.0; 3], &[], true), None);
        assert!(close(
            distance_to_path_m([3.0, 4.0, 0.0], &[[0.0; 3]], true).expect("one point"),
            5.0
        ));
    }
}
