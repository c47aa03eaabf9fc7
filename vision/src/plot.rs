//! Figures (PNG via plotters): training curve, error histograms, predicted-vs-true scatter.

use std::path::Path;

use plotters::prelude::*;

use crate::error::{Result, VisionError};
use crate::results::{EpochStats, Prediction};

fn perr<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> VisionError + '_ {
    move |e| VisionError::Plot {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn range(values: impl Iterator<Item = f32>) -> (f32, f32) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f32::MAX, f32::MIN), |(a, b), v| (a.min(v), b.max(v)));
    if lo > hi {
        (0.0, 1.0)
    } else if (hi - lo) < 1e-6 {
        (lo - 0.5, hi + 0.5)
    } else {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    }
}

/// A tick label of the loss axis, which is drawn in log10(loss): the loss with two
/// significant digits (plotters' own log axis labels only powers of ten, so a run whose loss
/// stays within one decade, a fine-tune, got no labels at all).
fn loss_label(log10_loss: &f32) -> String {
    let loss = 10f32.powf(*log10_loss);
    let decimals = (1.0 - log10_loss.floor()).max(0.0) as usize;
    format!("{loss:.decimals$}")
}

/// Training and validation L1 loss per epoch (log scale), and validation errors.
pub(crate) fn training_curve(path: &Path, history: &[EpochStats]) -> Result<()> {
    let e = perr(path);
    let root = BitMapBackend::new(path, (1000, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let (left, right) = root.split_horizontally(500);
    let n = history.len().max(1) as f32;
    let losses = history
        .iter()
        .flat_map(|h| [Some(h.train_loss), h.val_loss])
        .flatten();
    // the loss axis is log10(loss), losses floored at 1e-6
    let log = |loss: f32| loss.max(1e-6).log10();
    let (lo, hi) = range(losses.map(log));
    let mut chart = ChartBuilder::on(&left)
        .caption("L1 loss", ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.5f32..n + 0.5, lo..hi)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc("epoch")
        .y_desc("loss (log scale)")
        .y_label_formatter(&loss_label)
        .draw()
        .map_err(&e)?;
    chart
        .draw_series(LineSeries::new(
            history
                .iter()
                .map(|h| (h.epoch as f32 + 1.0, log(h.train_loss))),
            BLUE.stroke_width(2),
        ))
        .map_err(&e)?
        .label("train")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    let val: Vec<(f32, f32)> = history
        .iter()
        .filter_map(|h| h.val_loss.map(|v| (h.epoch as f32 + 1.0, log(v))))
        .collect();
    if !val.is_empty() {
        chart
            .draw_series(LineSeries::new(val, RED.stroke_width(2)))
            .map_err(&e)?
            .label("validation")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(&e)?;

    let pos: Vec<(f32, f32)> = history
        .iter()
        .filter_map(|h| h.val_pos_err_m.map(|v| (h.epoch as f32 + 1.0, v * 100.0)))
        .collect();
    let head: Vec<(f32, f32)> = history
        .iter()
        .filter_map(|h| h.val_heading_err_deg.map(|v| (h.epoch as f32 + 1.0, v)))
        .collect();
    let (_, top) = range(pos.iter().chain(&head).map(|p| p.1));
    let mut chart = ChartBuilder::on(&right)
        .caption("validation error (mean)", ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(0.5f32..n + 0.5, 0f32..top.max(1.0))
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc("epoch")
        .y_desc("cm / deg")
        .draw()
        .map_err(&e)?;
    if !pos.is_empty() {
        chart
            .draw_series(LineSeries::new(pos, GREEN.stroke_width(2)))
            .map_err(&e)?
            .label("2D position (cm)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN));
        chart
            .draw_series(LineSeries::new(head, MAGENTA.stroke_width(2)))
            .map_err(&e)?
            .label("heading (deg)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], MAGENTA));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(&e)?;
    }
    root.present().map_err(&e)?;
    Ok(())
}

fn histogram(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    values: &[f32],
    title: &str,
    unit: &str,
    colour: RGBColor,
    e: &impl Fn(String) -> VisionError,
) -> Result<()> {
    const BINS: usize = 40;
    let mut sorted = values.to_vec();
    sorted.sort_by(f32::total_cmp);
    // Clip the axis at the 99th percentile so one outlier does not squash the plot.
    let top = sorted
        .get(((sorted.len() as f32 * 0.99) as usize).min(sorted.len().saturating_sub(1)))
        .copied()
        .unwrap_or(1.0)
        .max(1e-3);
    let width = top / BINS as f32;
    let mut counts = [0u32; BINS];
    for &v in values {
        counts[((v / width) as usize).min(BINS - 1)] += 1;
    }
    let peak = counts.iter().copied().max().unwrap_or(1).max(1);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(0f32..top, 0u32..peak + peak / 10 + 1)
        .map_err(|x| e(x.to_string()))?;
    chart
        .configure_mesh()
        .x_desc(format!(
            "error ({unit}); last bin includes everything above"
        ))
        .y_desc("images")
        .draw()
        .map_err(|x| e(x.to_string()))?;
    chart
        .draw_series(counts.iter().enumerate().map(|(i, &c)| {
            let x0 = i as f32 * width;
            Rectangle::new([(x0, 0), (x0 + width, c)], colour.filled())
        }))
        .map_err(|x| e(x.to_string()))?;
    Ok(())
}

/// Histograms of the 2-D position error (cm) and the heading error (deg).
pub(crate) fn error_histogram(path: &Path, preds: &[Prediction]) -> Result<()> {
    let e = |m: String| VisionError::Plot {
        path: path.to_path_buf(),
        message: m,
    };
    let root = BitMapBackend::new(path, (1000, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let (left, right) = root.split_horizontally(500);
    let pos: Vec<f32> = preds.iter().map(|p| p.pos_err_m() * 100.0).collect();
    let head: Vec<f32> = preds.iter().map(Prediction::heading_err_deg).collect();
    histogram(&left, &pos, "2D position error", "cm", BLUE, &e)?;
    histogram(&right, &head, "heading error", "deg", RED, &e)?;
    root.present().map_err(|x| e(x.to_string()))?;
    Ok(())
}

/// Predicted against true x, y and heading, with the identity line.
pub(crate) fn scatter(path: &Path, preds: &[Prediction]) -> Result<()> {
    let e = perr(path);
    let root = BitMapBackend::new(path, (1350, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let areas = root.split_evenly((1, 3));
    type Get = fn(&Prediction) -> (f32, f32);
    let panels: [(&str, &str, Get); 3] = [
        ("x", "m", |p| (p.truth.x_m, p.pred.x_m)),
        ("y", "m", |p| (p.truth.y_m, p.pred.y_m)),
        ("heading", "deg", |p| {
            (p.truth.yaw_rad.to_degrees(), p.pred.yaw_rad.to_degrees())
        }),
    ];
    for (area, (name, unit, get)) in areas.iter().zip(panels) {
        let pts: Vec<(f32, f32)> = preds.iter().map(get).collect();
        let (lo, hi) = range(pts.iter().flat_map(|&(a, b)| [a, b]));
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{name}: predicted vs true"), ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(lo..hi, lo..hi)
            .map_err(&e)?;
        chart
            .configure_mesh()
            .x_desc(format!("true ({unit})"))
            .y_desc(format!("predicted ({unit})"))
            .draw()
            .map_err(&e)?;
        chart
            .draw_series(LineSeries::new([(lo, lo), (hi, hi)], BLACK.mix(0.5)))
            .map_err(&e)?;
        chart
            .draw_series(
                pts.iter()
                    .map(|&(t, p)| Circle::new((t, p), 2, BLUE.mix(0.4).filled())),
            )
            .map_err(&e)?;
    }
    root.present().map_err(&e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::loss_label;

    #[test]
    fn loss_ticks_read_as_losses_with_two_significant_digits() {
        let label = |loss: f32| loss_label(&loss.log10());
        assert_eq!(label(0.0265), "0.027");
        assert_eq!(label(0.04), "0.040");
        assert_eq!(label(0.45), "0.45");
        assert_eq!(label(2.3), "2.3");
        assert_eq!(label(12.0), "12");
    }
}
