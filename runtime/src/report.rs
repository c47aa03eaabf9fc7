//! The flight report: the paper's Table II rows (localization estimate vs truth, from the
//! [`crate::flight_log`]), lap times, waypoint arrival times and the cross-track figure, as
//! Markdown and JSON, plus the trajectory and heading plots.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use serde::Serialize;

use crate::flight_log::{FlightLog, Stat, TableII};

/// The whole report.
#[derive(Clone, Debug, Serialize)]
pub struct FlightReport {
    /// Localization source ("truth", "raw", "cnn").
    pub localization: String,
    /// The model file the CNN ran (`None` with `truth`).
    pub model: Option<String>,
    /// The room the simulated camera saw (its name in the room file).
    pub room: String,
    /// The localization pipeline's own figures (latency, glitched frames).
    pub localizer: crate::localization::LocalizerStats,
    /// Seed of every random generator of the flight (the same seed flies the same flight).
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
    /// How far the true path strayed from the square's edges (the built-in mission only).
    pub cross_track: Option<CrossTrack>,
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

/// How far the flown path strayed from the mission's legs: the true position's horizontal
/// distance from the nearest edge of the polygon through the waypoints, over the samples
/// between the arrival at the first corner and the arrival at the last (so takeoff and
/// landing do not count). Computed over the log's plot samples: every control period while
/// fewer than [`crate::flight_log::PLOT_SAMPLES`] were recorded (about 11 minutes of flight),
/// evenly thinned beyond.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct CrossTrack {
    /// Mean distance, m.
    pub mean_m: f64,
    /// 95th percentile, m.
    pub p95_m: f64,
    /// Largest distance, m.
    pub max_m: f64,
    /// Number of control steps the figures are taken over.
    pub n: usize,
}

/// The cross-track figure of `log` against the closed polygon through `waypoints_ned_m`, over
/// the samples with `from_s <= t_s <= to_s`; `None` without waypoints or samples there.
pub fn cross_track(
    log: &FlightLog,
    waypoints_ned_m: &[[f64; 3]],
    from_s: f64,
    to_s: f64,
) -> Option<CrossTrack> {
    let mut d: Vec<f64> = log
        .samples
        .iter()
        .filter(|s| (from_s..=to_s).contains(&s.t_s))
        .filter_map(|s| autopilot::distance_to_path_m(s.truth_ned_m, waypoints_ned_m, true))
        .collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    let n = d.len();
    Some(CrossTrack {
        mean_m: d.iter().sum::<f64>() / n as f64,
        p95_m: d[((0.95 * (n - 1) as f64).round() as usize).min(n - 1)],
        max_m: d[n - 1],
        n,
    })
}

/// Lap times from the arrival times at the lap's first waypoint (`lap_seqs`: the sequence
/// numbers that mark the start/end of a lap).
pub fn lap_times(log: &FlightLog, lap_seqs: &[u16]) -> Vec<f64> {
    log.arrivals_at(lap_seqs)
        .windows(2)
        .map(|w| w[1] - w[0])
        .collect()
}

impl FlightReport {
    /// The report as Markdown (`report.md`: Table II, cross-track, the flight's settings).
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
            "- localization: `{}`{}, room: {}, seed {}, laps {}",
            self.localization,
            self.model
                .as_ref()
                .map(|m| format!(" (model {m})"))
                .unwrap_or_default(),
            self.room,
            self.seed,
            self.laps
        );
        let _ = writeln!(
            s,
            "- flight time {:.1} s simulated, {:.1} s wall clock ({:.2}x; every control step waits for its camera fix, so a slow machine slows the simulation, never the camera)",
            self.flight_time_s,
            self.wall_time_s,
            self.flight_time_s / self.wall_time_s.max(1e-9)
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
        if let Some(x) = &self.cross_track {
            let _ = writeln!(
                s,
                "Path: the true position strays from the square's edges by {:.1} cm on average (p95 {:.1} cm, max {:.1} cm) between the first and the last corner.\n",
                x.mean_m * 100.0,
                x.p95_m * 100.0,
                x.max_m * 100.0
            );
        }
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

    /// Writes `report.md`, `report.json`, `flight.csv` (unless the log streamed it there; call
    /// [`FlightLog::finish`] first) and the figures (`trajectory.png` top-down,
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
        if !log.streams_csv() {
            std::fs::write(dir.join("flight.csv"), log.csv()).context("writing flight.csv")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn laps_from_arrivals() {
        let mut log = FlightLog::default();
        log.reached = vec![(10.0, 1), (20.0, 2), (60.0, 1), (120.0, 6)];
        assert_eq!(lap_times(&log, &[1, 6]), vec![50.0, 60.0]);
    }
}
