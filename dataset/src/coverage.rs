//! Where a split's poses are: ranges and how much of the room and the headings they cover.

use crate::*; // the crate's imports and shared types

/// Where a split's poses are: counts, ranges, and how much of the flight area and of the
/// headings they cover.
#[derive(Clone, Debug, PartialEq)]
pub struct Coverage {
    /// Samples (rows of `poses.csv`).
    pub count: usize,
    /// Distinct sessions.
    pub sessions: usize,
    /// `[min, max]` of x, m.
    pub x_m: [f64; 2],
    /// `[min, max]` of y, m.
    pub y_m: [f64; 2],
    /// `[min, max]` of height, m.
    pub height_m: [f64; 2],
    /// Grid cells of the flight area (`cell_m` squares) holding at least one pose.
    pub cells_covered: usize,
    /// Grid cells in the flight area.
    pub cells_total: usize,
    /// Grid cell side, m.
    pub cell_m: f64,
    /// 10-degree heading bins holding at least one pose (of 36).
    pub heading_bins_covered: usize,
    /// Poses per 10-degree heading bin, bin 0 = [-180, -170) deg.
    pub heading_histogram: [usize; 36],
    /// Poses outside the flight area.
    pub outside_area: usize,
    /// Largest |roll|, deg.
    pub max_roll_deg: f64,
    /// Largest |pitch|, deg.
    pub max_pitch_deg: f64,
}

/// Coverage of `samples` over a square flight area of side `flight_area_m` centred on the
/// origin, on a grid of `cell_m` squares.
pub fn coverage(samples: &[PoseRow], flight_area_m: f64, cell_m: f64) -> Coverage {
    let n_side = (flight_area_m / cell_m).ceil().max(1.0) as usize;
    let mut cells = vec![false; n_side * n_side];
    let mut hist = [0usize; 36];
    let mut outside = 0;
    let range = |f: &dyn Fn(&PoseRow) -> f64| {
        samples
            .iter()
            .map(f)
            .fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], v| {
                [lo.min(v), hi.max(v)]
            })
    };
    let half = flight_area_m / 2.0;
    for s in samples {
        let [x, y, _] = s.position_ned_m;
        let (i, j) = (((x + half) / cell_m).floor(), ((y + half) / cell_m).floor());
        if i >= 0.0 && j >= 0.0 && (i as usize) < n_side && (j as usize) < n_side {
            cells[i as usize * n_side + j as usize] = true;
        } else {
            outside += 1;
        }
        let deg = s.yaw_rad.to_degrees().rem_euclid(360.0);
        let deg = if deg >= 180.0 { deg - 360.0 } else { deg };
        hist[(((deg + 180.0) / 10.0) as usize).min(35)] += 1;
    }
    let sessions: BTreeSet<u32> = samples.iter().map(|s| s.session).collect();
    Coverage {
        count: samples.len(),
        sessions: sessions.len(),
        x_m: range(&|s| s.position_ned_m[0]),
        y_m: range(&|s| s.position_ned_m[1]),
        height_m: range(&|s| s.height_m()),
        cells_covered: cells.iter().filter(|c| **c).count(),
        cells_total: cells.len(),
        cell_m,
        heading_bins_covered: hist.iter().filter(|c| **c > 0).count(),
        heading_histogram: hist,
        outside_area: outside,
        max_roll_deg: samples
            .iter()
            .map(|s| s.roll_rad.abs().to_degrees())
            .fold(0.0, f64::max),
        max_pitch_deg: samples
            .iter()
            .map(|s| s.pitch_rad.abs().to_degrees())
            .fold(0.0, f64::max),
    }
}

impl fmt::Display for Coverage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.count == 0 {
            return write!(f, "0 frames");
        }
        write!(
            f,
            "{} frames, {} sessions; x {:.2}..{:.2} m, y {:.2}..{:.2} m, height {:.2}..{:.2} m; flight area cells ({:.2} m) covered {}/{} ({:.0}%), outside {}; heading bins (10 deg) covered {}/36; |roll| <= {:.1} deg, |pitch| <= {:.1} deg",
            self.count,
            self.sessions,
            self.x_m[0],
            self.x_m[1],
            self.y_m[0],
            self.y_m[1],
            self.height_m[0],
            self.height_m[1],
            self.cell_m,
            self.cells_covered,
            self.cells_total,
            100.0 * self.cells_covered as f64 / self.cells_total.max(1) as f64,
            self.outside_area,
            self.heading_bins_covered,
            self.max_roll_deg,
            self.max_pitch_deg
        )
    }
}
