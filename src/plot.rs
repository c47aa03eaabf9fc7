//! Figures (PNG, plotters): the top-down trajectory (true path, estimate, waypoints).

use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;

use crate::report::FlightLog;

/// Top-down view of the flight: x (north) up, y (east) right, as on a map.
pub fn trajectory(
    path: &Path,
    log: &FlightLog,
    waypoints_ned_m: &[[f64; 3]],
) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (900, 900)).into_drawing_area();
    root.fill(&WHITE).context("plot background")?;
    let (lo, hi) = (-2.0, 2.0);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Top-down trajectory (x north up, y east right)",
            ("sans-serif", 24),
        )
        .margin(20)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(lo..hi, lo..hi)
        .context("plot axes")?;
    chart
        .configure_mesh()
        .x_desc("y east (m)")
        .y_desc("x north (m)")
        .draw()
        .context("plot mesh")?;
    let flying = || log.samples.iter().filter(|s| s.armed);
    chart
        .draw_series(LineSeries::new(
            flying().map(|s| (s.truth_ned_m[1], s.truth_ned_m[0])),
            BLUE.stroke_width(2),
        ))
        .context("plot truth")?
        .label("true path")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    chart
        .draw_series(LineSeries::new(
            flying().map(|s| (s.estimate.position_ned_m[1], s.estimate.position_ned_m[0])),
            RED.mix(0.7),
        ))
        .context("plot estimate")?
        .label("estimate")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    chart
        .draw_series(
            waypoints_ned_m
                .iter()
                .map(|w| Circle::new((w[1], w[0]), 8, BLACK.stroke_width(2))),
        )
        .context("plot waypoints")?
        .label("waypoints")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .context("plot legend")?;
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
