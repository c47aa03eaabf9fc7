//! The flight report: the paper's Table II rows (localization estimate vs truth), lap times,
//! waypoint arrival times, as Markdown and JSON, plus a top-down trajectory plot.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use autopilot::{PoseEstimate, wrap_pi};
use serde::Serialize;

/// One control period of the flight.
#[derive(Clone, Copy, Debug)]
pub struct Sample {
    /// Simulated time, s.
    pub t_s: f64,
    /// True position, NED, m.
    pub truth_ned_m: [f64; 3],
    /// True heading, rad.
    pub truth_yaw_rad: f64,
    /// The estimate the autopilot flew on.
    pub estimate: PoseEstimate,
    /// The raw localization fix, if any.
    pub fix_xy_m: Option<[f64; 2]>,
    /// Raw heading fix.
    pub fix_yaw_rad: Option<f64>,
    /// Motors live.
    pub armed: bool,
    /// Motor commands.
    pub controls: [f32; 4],
}

/// The flight record.
#[derive(Clone, Debug, Default)]
pub struct FlightLog {
    /// Every control period.
    pub samples: Vec<Sample>,
    /// (time s, seq) of every MISSION_ITEM_REACHED.
    pub reached: Vec<(f64, u16)>,
}

impl FlightLog {
    /// The samples as CSV: time, true pose, estimate, fix, motor commands.
    pub fn csv(&self) -> String {
        let mut s = String::from(
            "t_s,armed,x_m,y_m,z_m,yaw_rad,est_x_m,est_y_m,est_z_m,est_yaw_rad,est_vx_mps,est_vy_mps,est_vz_mps,fix_x_m,fix_y_m,fix_yaw_rad,left,right,vertical_1,vertical_2\n",
        );
        for p in &self.samples {
            let e = &p.estimate;
            let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.4}"));
            let _ = writeln!(
                s,
                "{:.4},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{},{},{},{:.3},{:.3},{:.3},{:.3}",
                p.t_s,
                u8::from(p.armed),
                p.truth_ned_m[0],
                p.truth_ned_m[1],
                p.truth_ned_m[2],
                p.truth_yaw_rad,
                e.position_ned_m[0],
                e.position_ned_m[1],
                e.position_ned_m[2],
                e.yaw_rad,
                e.velocity_ned_mps[0],
                e.velocity_ned_mps[1],
                e.velocity_ned_mps[2],
                opt(p.fix_xy_m.map(|f| f[0])),
                opt(p.fix_xy_m.map(|f| f[1])),
                opt(p.fix_yaw_rad),
                p.controls[0],
                p.controls[1],
                p.controls[2],
                p.controls[3]
            );
        }
        s
    }

    /// Appends a sample.
    pub fn push(&mut self, s: Sample) {
        self.samples.push(s);
    }
}

/// Mean and standard deviation of absolute errors.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Stat {
    /// Mean.
    pub mean: f64,
    /// Standard deviation.
    pub std: f64,
    /// Median.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Number of samples.
    pub n: usize,
}

impl Stat {
    /// Statistics of `values`.
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self::default();
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        let mut sorted = values.to_vec();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let pct = |p: f64| sorted[((p * (n - 1) as f64).round() as usize).min(n - 1)];
        Self {
            mean,
            std: var.sqrt(),
            median: pct(0.5),
            p95: pct(0.95),
            p99: pct(0.99),
            n,
        }
    }
}

/// Table II of the paper: errors of the localization estimate against the true pose, in
/// flight (armed and above 0.5 m).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TableII {
    /// |x error|, m.
    pub x_m: Stat,
    /// |y error|, m.
    pub y_m: Stat,
    /// Horizontal error, m.
    pub horizontal_m: Stat,
    /// |height error|, m.
    pub height_m: Stat,
    /// 3D error, m.
    pub three_d_m: Stat,
    /// |heading error|, deg.
    pub heading_deg: Stat,
}

/// The whole report.
#[derive(Clone, Debug, Serialize)]
pub struct FlightReport {
    /// Localization source ("truth", "raw", "cnn").
    pub localization: String,
    /// The localization pipeline's own figures (latency, glitched frames).
    pub localizer: crate::localization::LocalizerStats,
    /// Seed.
    pub seed: u64,
    /// Laps asked for.
    pub laps: u32,
    /// Mission completed and landed.
    pub success: bool,
    /// Why not, if not.
    pub failure: Option<String>,
    /// Simulated flight time, s.
    pub flight_time_s: f64,
    /// Wall-clock time of the run, s.
    pub wall_time_s: f64,
    /// Lap times, s.
    pub lap_times_s: Vec<f64>,
    /// Arrival time of each reached item: (seq, time s).
    pub arrivals: Vec<(u16, f64)>,
    /// Localization errors in flight.
    pub table_ii: TableII,
    /// The paper's Table II for comparison.
    pub paper_table_ii: PaperTableII,
}

/// The paper's in-flight numbers (means): 2D 17.8 cm, height 3.8 cm, 3D 19.8 cm, heading
/// 2.55 deg; lap 55 s.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct PaperTableII {
    /// cm.
    pub horizontal_cm: f64,
    /// cm.
    pub height_cm: f64,
    /// cm.
    pub three_d_cm: f64,
    /// deg.
    pub heading_deg: f64,
    /// s.
    pub lap_s: f64,
}

/// The paper's values.
pub const PAPER: PaperTableII = PaperTableII {
    horizontal_cm: 17.8,
    height_cm: 3.8,
    three_d_cm: 19.8,
    heading_deg: 2.55,
    lap_s: 55.0,
};

/// Computes Table II over the samples in flight.
pub fn table_ii(log: &FlightLog) -> TableII {
    let flying: Vec<&Sample> = log
        .samples
        .iter()
        .filter(|s| s.armed && -s.truth_ned_m[2] > 0.5)
        .collect();
    let col = |f: &dyn Fn(&Sample) -> f64| flying.iter().map(|s| f(s)).collect::<Vec<f64>>();
    let dx = |s: &Sample| s.estimate.position_ned_m[0] - s.truth_ned_m[0];
    let dy = |s: &Sample| s.estimate.position_ned_m[1] - s.truth_ned_m[1];
    let dz = |s: &Sample| s.estimate.position_ned_m[2] - s.truth_ned_m[2];
    TableII {
        x_m: Stat::of(&col(&|s| dx(s).abs())),
        y_m: Stat::of(&col(&|s| dy(s).abs())),
        horizontal_m: Stat::of(&col(&|s| dx(s).hypot(dy(s)))),
        height_m: Stat::of(&col(&|s| dz(s).abs())),
        three_d_m: Stat::of(&col(&|s| {
            (dx(s).powi(2) + dy(s).powi(2) + dz(s).powi(2)).sqrt()
        })),
        heading_deg: Stat::of(&col(&|s| {
            wrap_pi(s.estimate.yaw_rad - s.truth_yaw_rad)
                .abs()
                .to_degrees()
        })),
    }
}

/// Lap times from the arrival times at the lap's first waypoint (`lap_seqs`: the sequence
/// numbers that mark the start/end of a lap).
pub fn lap_times(log: &FlightLog, lap_seqs: &[u16]) -> Vec<f64> {
    let marks: Vec<f64> = log
        .reached
        .iter()
        .filter(|(_, s)| lap_seqs.contains(s))
        .map(|(t, _)| *t)
        .collect();
    marks.windows(2).map(|w| w[1] - w[0]).collect()
}

impl FlightReport {
    /// Markdown.
    pub fn markdown(&self) -> String {
        let t = &self.table_ii;
        let mut s = String::new();
        let _ = writeln!(s, "# blimp sim: flight report\n");
        let _ = writeln!(
            s,
            "- result: **{}**{}",
            if self.success {
                "mission complete"
            } else {
                "FAILED"
            },
            self.failure
                .as_ref()
                .map(|f| format!(" ({f})"))
                .unwrap_or_default()
        );
        let _ = writeln!(
            s,
            "- localization: `{}`, seed {}, laps {}",
            self.localization, self.seed, self.laps
        );
        let _ = writeln!(
            s,
            "- flight time {:.1} s simulated, {:.1} s wall clock",
            self.flight_time_s, self.wall_time_s
        );
        let laps: Vec<String> = self
            .lap_times_s
            .iter()
            .map(|l| format!("{l:.1} s"))
            .collect();
        let _ = writeln!(
            s,
            "- lap times: {} (paper: {:.0} s)\n",
            if laps.is_empty() {
                "-".into()
            } else {
                laps.join(", ")
            },
            self.paper_table_ii.lap_s
        );
        let _ = writeln!(s, "## Localization error in flight (Table II)\n");
        let _ = writeln!(s, "| error | mean | std | median | p95 | paper mean |");
        let _ = writeln!(s, "|---|---|---|---|---|---|");
        let cm = |st: &Stat| {
            (
                st.mean * 100.0,
                st.std * 100.0,
                st.median * 100.0,
                st.p95 * 100.0,
            )
        };
        let p = &self.paper_table_ii;
        for (name, st, paper) in [
            ("x (cm)", &t.x_m, None),
            ("y (cm)", &t.y_m, None),
            ("2D (cm)", &t.horizontal_m, Some(p.horizontal_cm)),
            ("height (cm)", &t.height_m, Some(p.height_cm)),
            ("3D (cm)", &t.three_d_m, Some(p.three_d_cm)),
        ] {
            let (m, sd, med, p95) = cm(st);
            let _ = writeln!(
                s,
                "| {name} | {m:.2} | {sd:.2} | {med:.2} | {p95:.2} | {} |",
                paper.map_or("-".into(), |v| format!("{v:.1}"))
            );
        }
        let h = &t.heading_deg;
        let _ = writeln!(
            s,
            "| heading (deg) | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
            h.mean, h.std, h.median, h.p95, p.heading_deg
        );
        let _ = writeln!(s, "\n{} samples in flight.\n", t.three_d_m.n);
        let l = &self.localizer;
        if l.frames > 0 {
            let ms = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1} ms"));
            let _ = writeln!(
                s,
                "Camera pipeline: {} frames; render + CNN took median {} (p99 {}) of wall time per frame, and each fix is used one camera period (33 ms) after its frame; {} glitched frames, {} unusable outputs.\n",
                l.frames,
                ms(l.latency_median_ms),
                ms(l.latency_p99_ms),
                l.glitched_frames,
                l.unusable_frames
            );
        }
        let _ = writeln!(s, "## Waypoint arrivals\n");
        let _ = writeln!(s, "| item | time (s) |\n|---|---|");
        for (seq, time) in &self.arrivals {
            let _ = writeln!(s, "| {seq} | {time:.1} |");
        }
        s
    }

    /// Writes `report.md`, `report.json`, `flight.csv` and the figures (`trajectory.png` top-down,
    /// `trajectory_3d.png`, `heading.png` over time) into `dir`.
    pub fn write(
        &self,
        dir: &Path,
        log: &FlightLog,
        waypoints_ned_m: &[[f64; 3]],
    ) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(dir.join("report.md"), self.markdown()).context("writing report.md")?;
        let json = serde_json::to_string_pretty(self).context("serialising report")?;
        std::fs::write(dir.join("report.json"), json).context("writing report.json")?;
        crate::plot::trajectory(&dir.join("trajectory.png"), log, waypoints_ned_m)?;
        crate::plot::trajectory_3d(&dir.join("trajectory_3d.png"), log, waypoints_ned_m)?;
        crate::plot::heading(&dir.join("heading.png"), log)?;
        std::fs::write(dir.join("flight.csv"), log.csv()).context("writing flight.csv")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_of_known_values() {
        let s = Stat::of(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.mean, 2.5);
        assert!((s.std - 1.118_033_988_7).abs() < 1e-9);
        assert_eq!(s.n, 4);
        assert_eq!(Stat::of(&[]).n, 0);
    }

    #[test]
    fn laps_from_arrivals() {
        let log = FlightLog {
            samples: vec![],
            reached: vec![(10.0, 1), (20.0, 2), (60.0, 1), (120.0, 6)],
        };
        assert_eq!(lap_times(&log, &[1, 6]), vec![50.0, 60.0]);
    }
}
