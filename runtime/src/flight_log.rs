//! The flight log: one [`FlightSample`] per control period, streamed to `flight.csv` as it is
//! recorded, with a thinned trajectory for the plots and the exact Table II statistics of the
//! samples in flight ([`table_ii`]), in bounded memory however long the flight.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use autopilot::{PoseEstimate, wrap_pi};
use serde::Serialize;

/// One control period of the flight.
#[derive(Clone, Copy, Debug)]
pub struct FlightSample {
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

/// Samples kept in memory for the plots: every one up to this many, then every second, fourth,
/// ... sample of the whole flight (about 3.5 MB at most).
pub const PLOT_SAMPLES: usize = 20_000;

/// Values of an error column kept in memory before they go to the column's spill file.
const COLUMN_CHUNK: usize = 8192;

/// The header of `flight.csv`.
const CSV_HEADER: &str = "t_s,armed,x_m,y_m,z_m,yaw_rad,est_x_m,est_y_m,est_z_m,est_yaw_rad,est_vx_mps,est_vy_mps,est_vz_mps,fix_x_m,fix_y_m,fix_yaw_rad,left,right,vertical_1,vertical_2\n";

/// What a [`FlightLog`] keeps besides the CSV.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Keep {
    /// Everything a report needs: the Table II errors (exact, spilled to a temporary file) and
    /// a thinned trajectory for the plots ([`PLOT_SAMPLES`]).
    Report,
    /// Nothing (a serve, which writes no report): memory stays flat.
    Nothing,
}

/// The flight record. Every sample goes to the CSV file as it is recorded (bounded buffered
/// writes: 64 KiB at a time); in memory stay a thinned trajectory for the plots and the
/// Table II errors, whose values go to an unnamed temporary file 64 KiB at a time so the
/// statistics stay exact however long the flight. Memory stays bounded.
#[derive(Debug)]
pub struct FlightLog {
    /// The samples kept for the plots: all of them up to [`PLOT_SAMPLES`], then evenly thinned
    /// over the whole flight.
    pub samples: Vec<FlightSample>,
    /// (time s, seq) of every MISSION_ITEM_REACHED.
    pub reached: Vec<(f64, u16)>,
    keep: Keep,
    /// Keep one sample in `stride` for the plots.
    stride: u64,
    recorded: u64,
    csv: Option<CsvFile>,
    /// Errors of the samples in flight, in the order of [`TableII`]'s fields.
    errors: Option<[Column; 6]>,
}

#[derive(Debug)]
struct CsvFile {
    path: std::path::PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    /// The first write error; later rows are not attempted.
    failed: Option<std::io::Error>,
}

impl Default for FlightLog {
    /// A log kept for a report, with no CSV file.
    fn default() -> Self {
        Self::empty(Keep::Report)
    }
}

impl FlightLog {
    /// Times (s) of the MISSION_ITEM_REACHED of the items `seqs`, in order of arrival.
    pub fn arrivals_at(&self, seqs: &[u16]) -> Vec<f64> {
        self.reached
            .iter()
            .filter(|(_, s)| seqs.contains(s))
            .map(|(t, _)| *t)
            .collect()
    }

    fn empty(keep: Keep) -> Self {
        Self {
            samples: Vec::new(),
            reached: Vec::new(),
            keep,
            stride: 1,
            recorded: 0,
            csv: None,
            errors: (keep == Keep::Report).then(Default::default),
        }
    }

    /// A log that streams every sample to the CSV file at `csv` (created or truncated), or to
    /// none.
    pub fn new(csv: Option<&Path>, keep: Keep) -> anyhow::Result<Self> {
        let mut log = Self::empty(keep);
        if let Some(path) = csv {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            let file = std::fs::File::create(path)
                .with_context(|| format!("creating {}", path.display()))?;
            let mut out = std::io::BufWriter::with_capacity(64 * 1024, file);
            use std::io::Write as _;
            out.write_all(CSV_HEADER.as_bytes())
                .with_context(|| format!("writing {}", path.display()))?;
            log.csv = Some(CsvFile {
                path: path.to_path_buf(),
                out,
                failed: None,
            });
        }
        Ok(log)
    }

    /// The samples kept in memory as CSV (all of them while fewer than [`PLOT_SAMPLES`] were
    /// recorded).
    pub fn csv(&self) -> String {
        let mut s = String::from(CSV_HEADER);
        for p in &self.samples {
            csv_row(&mut s, p);
        }
        s
    }

    /// Records a sample: to the CSV file, the error columns, and the plot samples.
    pub fn push(&mut self, s: FlightSample) {
        if let Some(csv) = &mut self.csv
            && csv.failed.is_none()
        {
            use std::io::Write as _;
            let mut row = String::with_capacity(200);
            csv_row(&mut row, &s);
            if let Err(e) = csv.out.write_all(row.as_bytes()) {
                tracing::error!("writing {}: {e}; the CSV stops here", csv.path.display());
                csv.failed = Some(e);
            }
        }
        if let Some(columns) = &mut self.errors
            && in_flight(&s)
        {
            for (column, value) in columns.iter_mut().zip(errors_of(&s)) {
                column.push(value);
            }
        }
        if self.keep == Keep::Report {
            if self.recorded.is_multiple_of(self.stride) {
                self.samples.push(s);
            }
            if self.samples.len() >= PLOT_SAMPLES {
                let mut i = 0;
                self.samples.retain(|_| {
                    i += 1;
                    i % 2 == 1
                });
                self.stride *= 2;
            }
        }
        self.recorded += 1;
    }

    /// Samples recorded (not only those kept in memory).
    pub fn recorded(&self) -> u64 {
        self.recorded
    }

    /// Writes what the CSV file still buffers; an earlier write error is returned here.
    pub fn finish(&mut self) -> anyhow::Result<()> {
        let Some(csv) = &mut self.csv else {
            return Ok(());
        };
        if let Some(e) = csv.failed.take() {
            return Err(e).with_context(|| format!("writing {}", csv.path.display()));
        }
        use std::io::Write as _;
        csv.out
            .flush()
            .with_context(|| format!("writing {}", csv.path.display()))
    }

    /// Whether samples stream to a CSV file.
    pub fn streams_csv(&self) -> bool {
        self.csv.is_some()
    }
}

fn csv_row(s: &mut String, p: &FlightSample) {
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

/// Table II counts a sample armed and above 0.5 m.
fn in_flight(s: &FlightSample) -> bool {
    s.armed && -s.truth_ned_m[2] > 0.5
}

/// |x|, |y|, horizontal, |height|, 3D (m) and |heading| (deg) errors of one sample.
fn errors_of(s: &FlightSample) -> [f64; 6] {
    let dx = s.estimate.position_ned_m[0] - s.truth_ned_m[0];
    let dy = s.estimate.position_ned_m[1] - s.truth_ned_m[1];
    let dz = s.estimate.position_ned_m[2] - s.truth_ned_m[2];
    [
        dx.abs(),
        dy.abs(),
        dx.hypot(dy),
        dz.abs(),
        (dx.powi(2) + dy.powi(2) + dz.powi(2)).sqrt(),
        wrap_pi(s.estimate.yaw_rad - s.truth_yaw_rad)
            .abs()
            .to_degrees(),
    ]
}

/// A column of values whose exact statistics are wanted at the end: the newest
/// `COLUMN_CHUNK` in memory, older ones in an unnamed temporary file (deleted with it).
#[derive(Debug, Default)]
pub struct Column {
    chunk: Vec<f64>,
    spill: Option<std::fs::File>,
    spilled: usize,
    /// Set if the spill file failed: values from then on stay in memory.
    spill_failed: bool,
}

impl Column {
    /// Appends a value.
    pub fn push(&mut self, v: f64) {
        self.chunk.push(v);
        if self.chunk.len() >= COLUMN_CHUNK && !self.spill_failed {
            self.spill_chunk();
        }
    }

    fn spill_chunk(&mut self) {
        use std::io::Write as _;
        if self.spill.is_none() {
            match tempfile::tempfile() {
                Ok(f) => self.spill = Some(f),
                Err(e) => {
                    tracing::warn!("flight log: no temporary file ({e}); keeping errors in memory");
                    self.spill_failed = true;
                    return;
                }
            }
        }
        let bytes: Vec<u8> = self.chunk.iter().flat_map(|v| v.to_le_bytes()).collect();
        let written = self.spill.as_mut().map(|f| f.write_all(&bytes));
        match written {
            Some(Ok(())) => {
                self.spilled += self.chunk.len();
                self.chunk.clear();
            }
            Some(Err(e)) => {
                tracing::warn!("flight log: temporary file failed ({e}); keeping errors in memory");
                self.spill_failed = true;
            }
            None => {}
        }
    }

    /// Every value, oldest first.
    pub fn values(&self) -> anyhow::Result<Vec<f64>> {
        let mut out = Vec::with_capacity(self.spilled + self.chunk.len());
        if let Some(f) = &self.spill {
            use std::os::unix::fs::FileExt as _;
            let mut bytes = vec![0u8; self.spilled * 8];
            f.read_exact_at(&mut bytes, 0)
                .context("reading the flight log's temporary file")?;
            out.extend(
                bytes
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])),
            );
        }
        out.extend_from_slice(&self.chunk);
        Ok(out)
    }

    /// The statistics of every value (none if the spill file cannot be read back).
    pub fn stat(&self) -> Stat {
        match self.values() {
            Ok(v) => Stat::of(&v),
            Err(e) => {
                tracing::error!("{e:#}");
                Stat::default()
            }
        }
    }
}

/// Mean and standard deviation of absolute errors.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Stat {
    /// Arithmetic mean, in the unit of the figure it describes.
    pub mean: f64,
    /// Standard deviation.
    pub std: f64,
    /// Median (50th percentile).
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

/// Computes Table II over the samples in flight (armed, above 0.5 m), exactly, from every
/// sample recorded; a log kept with [`Keep::Nothing`] gives an empty table.
pub fn table_ii(log: &FlightLog) -> TableII {
    let Some([x, y, h, z, d3, hdg]) = &log.errors else {
        return TableII::default();
    };
    TableII {
        x_m: x.stat(),
        y_m: y.stat(),
        horizontal_m: h.stat(),
        height_m: z.stat(),
        three_d_m: d3.stat(),
        heading_deg: hdg.stat(),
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

    fn sample(i: u64) -> FlightSample {
        let t = i as f64 / 30.0;
        // Deterministic, irregular errors.
        let wobble = |k: f64| ((t * k).sin() * 1e3).fract() * 0.1;
        FlightSample {
            t_s: t,
            truth_ned_m: [t.cos(), t.sin(), -1.0 - 0.5 * (t * 0.1).sin()],
            truth_yaw_rad: (t * 0.3).sin() * 3.0,
            estimate: PoseEstimate {
                position_ned_m: [
                    t.cos() + wobble(1.0),
                    t.sin() - wobble(2.0),
                    -1.0 - 0.5 * (t * 0.1).sin() + wobble(3.0),
                ],
                yaw_rad: (t * 0.3).sin() * 3.0 + wobble(4.0),
                ..PoseEstimate::default()
            },
            fix_xy_m: i.is_multiple_of(3).then_some([t.cos(), t.sin()]),
            fix_yaw_rad: None,
            armed: !i.is_multiple_of(50),
            controls: [0.1, -0.1, 0.2, 0.2],
        }
    }

    /// Table II as it was computed before the log was streamed: over every sample in memory.
    fn table_ii_of_all(samples: &[FlightSample]) -> TableII {
        let flying: Vec<[f64; 6]> = samples
            .iter()
            .filter(|s| in_flight(s))
            .map(errors_of)
            .collect();
        let col = |k: usize| Stat::of(&flying.iter().map(|e| e[k]).collect::<Vec<_>>());
        TableII {
            x_m: col(0),
            y_m: col(1),
            horizontal_m: col(2),
            height_m: col(3),
            three_d_m: col(4),
            heading_deg: col(5),
        }
    }

    #[test]
    fn a_long_log_streams_to_csv_keeps_bounded_samples_and_exact_statistics() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("flight.csv");
        let mut log = FlightLog::new(Some(&path), Keep::Report).expect("log");
        let n = 3 * PLOT_SAMPLES as u64 + 17;
        let all: Vec<FlightSample> = (0..n).map(sample).collect();
        for s in &all {
            log.push(*s);
            assert!(log.samples.len() < PLOT_SAMPLES);
        }
        log.finish().expect("finish");
        assert_eq!(log.recorded(), n);
        assert!(
            log.samples.len() >= PLOT_SAMPLES / 2,
            "{}",
            log.samples.len()
        );
        // The kept samples span the whole flight, evenly.
        let last = log.samples.last().expect("kept").t_s;
        assert!(last > all[all.len() - 5].t_s - 1.0, "{last}");
        assert_eq!(table_ii(&log), table_ii_of_all(&all), "bit for bit");
        let text = std::fs::read_to_string(&path).expect("csv");
        let mut want = String::from(CSV_HEADER);
        for s in &all {
            csv_row(&mut want, s);
        }
        assert_eq!(text, want, "every sample, in the CSV format as before");
    }

    #[test]
    fn a_column_reads_back_every_value_across_its_spill_file() {
        let mut c = Column::default();
        let values: Vec<f64> = (0..(2 * COLUMN_CHUNK + 5))
            .map(|i| (i as f64 * 0.37).sin())
            .collect();
        for v in &values {
            c.push(*v);
        }
        assert!(c.spill.is_some() && c.chunk.len() < COLUMN_CHUNK);
        assert_eq!(c.values().expect("values"), values);
        assert_eq!(c.stat(), Stat::of(&values));
    }

    #[test]
    fn a_serve_log_keeps_nothing_in_memory() {
        let mut log = FlightLog::new(None, Keep::Nothing).expect("log");
        for i in 0..10_000 {
            log.push(sample(i));
        }
        assert!(log.samples.is_empty());
        assert_eq!(table_ii(&log), TableII::default());
        assert_eq!(log.recorded(), 10_000);
    }
}
