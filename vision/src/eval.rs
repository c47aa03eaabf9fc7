//! Evaluation: Table I of the paper (mean and std of x, y, 2-D position and heading error), plus
//! median, 95th percentile, per-session breakdown and throughput; Markdown + JSON reports and
//! figures.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::data::Samples;
use crate::error::{Result, VisionError};

use crate::models::{LocNet, outputs_to_poses};
use crate::plot;

pub use crate::results::Prediction;

/// Summary statistics of a set of absolute errors.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ErrorStats {
    /// Arithmetic mean, in the unit of the figure (cm or degrees).
    pub mean: f32,
    /// Standard deviation (population, as numpy's default).
    pub std: f32,
    /// Median (50th percentile).
    pub median: f32,
    /// 95th percentile (linear interpolation, as numpy's default).
    pub p95: f32,
    /// Largest value.
    pub max: f32,
}

impl ErrorStats {
    /// Statistics of `values` (all zero when empty).
    pub fn of(values: &[f32]) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        let n = values.len() as f64;
        let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = values
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        let mut s = values.to_vec();
        s.sort_by(f32::total_cmp);
        let pct = |q: f64| {
            let pos = q * (s.len() - 1) as f64;
            let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
            let f = pos - lo as f64;
            (s[lo] as f64 * (1.0 - f) + s[hi] as f64 * f) as f32
        };
        Self {
            mean: mean as f32,
            std: var.sqrt() as f32,
            median: pct(0.5),
            p95: pct(0.95),
            max: s[s.len() - 1],
        }
    }

    fn scaled(self, k: f32) -> Self {
        Self {
            mean: self.mean * k,
            std: self.std * k,
            median: self.median * k,
            p95: self.p95 * k,
            max: self.max * k,
        }
    }
}

/// Errors of one recording session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionReport {
    /// Session name.
    pub session: String,
    /// Images of this session evaluated.
    pub n: usize,
    /// 2-D position error, centimetres.
    pub pos_cm: ErrorStats,
    /// Heading error, degrees.
    pub heading_deg: ErrorStats,
}

/// The evaluation of a model on a test set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Architecture name.
    pub architecture: String,
    /// Samples evaluated.
    pub n: usize,
    /// |x error|, centimetres.
    pub x_cm: ErrorStats,
    /// |y error|, centimetres.
    pub y_cm: ErrorStats,
    /// 2-D position error, centimetres.
    pub pos_cm: ErrorStats,
    /// Heading error, degrees.
    pub heading_deg: ErrorStats,
    /// Per-session breakdown, sorted by session name.
    pub sessions: Vec<SessionReport>,
    /// Named subsets of the test set (for example the frames a glitch detector flags), added
    /// with [`EvalReport::add_subset`]; `session` holds the subset's name.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub subsets: Vec<SessionReport>,
    /// Batch size used.
    pub batch_size: usize,
    /// Network throughput (forward passes only), images/s.
    pub model_images_per_s: f32,
    /// End-to-end throughput (loading, preprocessing, forward), images/s.
    pub pipeline_images_per_s: f32,
    /// Every prediction (not in the JSON report; see `predictions.csv`).
    #[serde(skip)]
    pub predictions: Vec<Prediction>,
}

/// Runs `net` over every sample, in batches.
/// The training loss of predictions: the L1 distance of `(x, y, cos psi, sin psi)` to the
/// truth, mean over the four outputs and the samples (what training validates by).
pub(crate) fn mean_l1(preds: &[Prediction]) -> f32 {
    preds
        .iter()
        .map(|p| {
            let t = p.truth.to_target();
            (0..4).map(|i| (p.raw[i] - t[i]).abs()).sum::<f32>() / 4.0
        })
        .sum::<f32>()
        / preds.len().max(1) as f32
}

/// The validation loss [`crate::train`] picks its best epoch by, of `net` on `samples`
/// (batches of `batch`).
pub fn validation_loss(net: &LocNet, samples: &dyn Samples, batch: usize) -> Result<f32> {
    Ok(mean_l1(&predict_all(net, samples, batch, false)?))
}

pub(crate) fn predict_all(
    net: &LocNet,
    samples: &dyn Samples,
    batch: usize,
    progress: bool,
) -> Result<Vec<Prediction>> {
    Ok(predict_timed(net, samples, batch, progress)?.0)
}

fn predict_timed(
    net: &LocNet,
    samples: &dyn Samples,
    batch: usize,
    progress: bool,
) -> Result<(Vec<Prediction>, f64)> {
    let n = samples.len();
    let bar = if progress {
        ProgressBar::new(n as u64)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) =
        ProgressStyle::with_template("evaluating [{bar:30}] {pos}/{len} ({per_sec}, {eta})")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    let mut out = Vec::with_capacity(n);
    let mut model_secs = 0.0;
    let idx: Vec<usize> = (0..n).collect();
    for chunk in idx.chunks(batch.max(1)) {
        let loaded: Vec<_> = chunk
            .par_iter()
            .map(|&i| samples.get(i))
            .collect::<Result<_>>()?;
        let images: Vec<_> = loaded.iter().map(|s| s.image.clone()).collect();
        // With test-time turns or repairs, the network's time includes turning the views and
        // repairing the frames.
        let (t, raw) = if net.turns().is_some() || net.repairs_glitches() {
            let t = Instant::now();
            (t, net.infer_images(&images)?)
        } else {
            let xs = net.preprocess(&images)?;
            let t = Instant::now();
            (t, net.infer(&xs)?)
        };
        let rows = raw.to_vec2::<f32>()?;
        model_secs += t.elapsed().as_secs_f64();
        let poses = outputs_to_poses(&raw)?;
        for (((&i, s), (pose, _)), r) in chunk.iter().zip(loaded).zip(poses).zip(rows) {
            out.push(Prediction {
                index: i,
                session: s.session,
                truth: s.pose,
                pred: pose,
                raw: [r[0], r[1], r[2], r[3]],
            });
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    Ok((out, model_secs))
}

/// (2-D position error in metres, heading error in degrees) statistics.
pub(crate) fn summarise_errors(preds: &[Prediction]) -> (ErrorStats, ErrorStats) {
    let pos: Vec<f32> = preds.iter().map(Prediction::pos_err_m).collect();
    let head: Vec<f32> = preds.iter().map(Prediction::heading_err_deg).collect();
    (ErrorStats::of(&pos), ErrorStats::of(&head))
}

/// Evaluates `net` on `samples` (batch size `batch`; `progress` shows a bar).
pub fn evaluate(
    net: &LocNet,
    samples: &dyn Samples,
    batch: usize,
    progress: bool,
) -> Result<EvalReport> {
    Ok(evaluate_with_loss(net, samples, batch, progress)?.0)
}

/// [`evaluate`] and the [`validation_loss`] of the same predictions, in one pass.
pub fn evaluate_with_loss(
    net: &LocNet,
    samples: &dyn Samples,
    batch: usize,
    progress: bool,
) -> Result<(EvalReport, f32)> {
    if samples.is_empty() {
        return Err(VisionError::EmptySet("test"));
    }
    let t0 = Instant::now();
    let (preds, model_secs) = predict_timed(net, samples, batch, progress)?;
    let total = t0.elapsed().as_secs_f64();
    let loss = mean_l1(&preds);
    let report = report_from(
        net.spec().architecture.name(),
        preds,
        batch,
        model_secs,
        total,
    );
    Ok((report, loss))
}

fn report_from(
    arch: &str,
    preds: Vec<Prediction>,
    batch: usize,
    model_secs: f64,
    total_secs: f64,
) -> EvalReport {
    let col = |f: fn(&Prediction) -> f32| ErrorStats::of(&preds.iter().map(f).collect::<Vec<_>>());
    let mut by_session: BTreeMap<&str, Vec<Prediction>> = BTreeMap::new();
    for p in &preds {
        by_session
            .entry(p.session.as_str())
            .or_default()
            .push(p.clone());
    }
    let sessions = by_session
        .into_iter()
        .map(|(s, ps)| {
            let (pos, head) = summarise_errors(&ps);
            SessionReport {
                session: s.to_string(),
                n: ps.len(),
                pos_cm: pos.scaled(100.0),
                heading_deg: head,
            }
        })
        .collect();
    let n = preds.len();
    EvalReport {
        architecture: arch.to_string(),
        n,
        x_cm: col(Prediction::x_err_m).scaled(100.0),
        y_cm: col(Prediction::y_err_m).scaled(100.0),
        pos_cm: col(Prediction::pos_err_m).scaled(100.0),
        heading_deg: col(Prediction::heading_err_deg),
        sessions,
        subsets: Vec::new(),
        batch_size: batch,
        model_images_per_s: (n as f64 / model_secs.max(1e-9)) as f32,
        pipeline_images_per_s: (n as f64 / total_secs.max(1e-9)) as f32,
        predictions: preds,
    }
}

impl EvalReport {
    /// Adds the errors of the predictions `keep` selects as subset `name` (nothing if it
    /// selects none).
    pub fn add_subset(&mut self, name: &str, keep: impl Fn(&Prediction) -> bool) {
        let ps: Vec<Prediction> = self
            .predictions
            .iter()
            .filter(|p| keep(p))
            .cloned()
            .collect();
        if ps.is_empty() {
            return;
        }
        let (pos, head) = summarise_errors(&ps);
        self.subsets.push(SessionReport {
            session: name.to_string(),
            n: ps.len(),
            pos_cm: pos.scaled(100.0),
            heading_deg: head,
        });
    }

    /// The report as Markdown (Table I layout, paper's numbers for comparison).
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# Localization accuracy ({}, {} test images)\n",
            self.architecture, self.n
        );
        let _ = writeln!(
            s,
            "| error | mean | std | median | p95 | max | paper (mean / std) |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|");
        let row = |s: &mut String, name: &str, e: &ErrorStats, unit: &str, paper: &str| {
            let _ = writeln!(
                s,
                "| {name} ({unit}) | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {paper} |",
                e.mean, e.std, e.median, e.p95, e.max
            );
        };
        row(&mut s, "x", &self.x_cm, "cm", "4.47");
        row(&mut s, "y", &self.y_cm, "cm", "4.56");
        row(&mut s, "2D position", &self.pos_cm, "cm", "7.32 / 6.49");
        row(&mut s, "heading", &self.heading_deg, "deg", "1.53 / 3.72");
        for (title, what, rows) in [
            ("Per session", "session", &self.sessions),
            ("Subsets", "subset", &self.subsets),
        ] {
            if rows.is_empty() {
                continue;
            }
            let _ = writeln!(s, "\n## {title}\n");
            let _ = writeln!(
                s,
                "| {what} | n | 2D mean (cm) | 2D median (cm) | heading mean (deg) | heading median (deg) |"
            );
            let _ = writeln!(s, "|---|---|---|---|---|---|");
            for r in rows {
                let _ = writeln!(
                    s,
                    "| {} | {} | {:.2} | {:.2} | {:.2} | {:.2} |",
                    r.session,
                    r.n,
                    r.pos_cm.mean,
                    r.pos_cm.median,
                    r.heading_deg.mean,
                    r.heading_deg.median
                );
            }
        }
        let _ = writeln!(
            s,
            "\nThroughput (batch {}): network {:.1} images/s, end to end {:.1} images/s.",
            self.batch_size, self.model_images_per_s, self.pipeline_images_per_s
        );
        s
    }
}

/// Writes `eval.md`, `eval.json`, `predictions.csv`, `error_histogram.png` and
/// `scatter.png` into `dir` (created if needed). Returns the written paths.
pub fn write_eval_report(report: &EvalReport, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| VisionError::io(dir, e))?;
    let write = |name: &str, body: String| -> Result<PathBuf> {
        let p = dir.join(name);
        std::fs::write(&p, body).map_err(|e| VisionError::io(&p, e))?;
        Ok(p)
    };
    let mut paths = vec![
        write("eval.md", report.to_markdown())?,
        write("eval.json", serde_json::to_string_pretty(report)?)?,
    ];
    let mut csv = String::from(
        "index,session,x_true_m,y_true_m,yaw_true_rad,x_pred_m,y_pred_m,yaw_pred_rad,pos_err_m,heading_err_deg\n",
    );
    for p in &report.predictions {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{}",
            p.index,
            p.session.replace(',', ";"),
            p.truth.x_m,
            p.truth.y_m,
            p.truth.yaw_rad,
            p.pred.x_m,
            p.pred.y_m,
            p.pred.yaw_rad,
            p.pos_err_m(),
            p.heading_err_deg()
        );
    }
    paths.push(write("predictions.csv", csv)?);
    let hist = dir.join("error_histogram.png");
    plot::error_histogram(&hist, &report.predictions)?;
    let scatter = dir.join("scatter.png");
    plot::scatter(&scatter, &report.predictions)?;
    paths.push(hist);
    paths.push(scatter);
    Ok(paths)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::Pose2;

    #[test]
    fn stats_match_numpy() {
        // numpy: a = [1, 2, 3, 4, 10]; mean 4, std 3.1623 (ddof 0), median 3, p95 8.8
        let s = ErrorStats::of(&[3.0, 1.0, 10.0, 2.0, 4.0]);
        assert!((s.mean - 4.0).abs() < 1e-6);
        assert!((s.std - 10f32.sqrt()).abs() < 1e-5);
        assert_eq!(s.median, 3.0);
        assert!((s.p95 - 8.8).abs() < 1e-5);
        assert_eq!(s.max, 10.0);
    }

    #[test]
    fn heading_error_wraps() {
        let p = Prediction {
            index: 0,
            session: "a".into(),
            truth: Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 179f32.to_radians(),
            },
            pred: Pose2 {
                x_m: 0.03,
                y_m: 0.04,
                yaw_rad: -179f32.to_radians(),
            },
            raw: [0.0; 4],
        };
        assert!((p.heading_err_deg() - 2.0).abs() < 1e-3);
        assert!((p.pos_err_m() - 0.05).abs() < 1e-6);
    }
}
