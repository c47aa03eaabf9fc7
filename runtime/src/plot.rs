//! Figures (PNG, plotters): the top-down trajectory (true path, estimate, waypoints).

use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;

use crate::flight_log::FlightLog;

/// Draws the legend of `chart` (upper right, white box) — every figure's legend style.
pub fn draw_legend<'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, CT>,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .context("plot legend")?;
    Ok(())
}

/// Writes the finished figure to `path`.
pub fn present(
    root: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    path: &Path,
) -> anyhow::Result<()> {
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// One line on a top-down plot.
pub struct Track<'a> {
    /// Legend text.
    pub label: String,
    /// Line colour.
    pub colour: RGBAColor,
    /// Line width, pixels.
    pub width: u32,
    /// `(north, east)` points, metres.
    pub points: Box<dyn Iterator<Item = (f64, f64)> + 'a>,
}

/// A top-down plot, as on a map: x (north) up, y (east) right, square axes of
/// `[-half_extent_m, half_extent_m]`, lines and waypoint circles.
pub fn top_down(
    path: &Path,
    title: &str,
    half_extent_m: f64,
    tracks: Vec<Track<'_>>,
    waypoints_ned_m: &[[f64; 3]],
) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (900, 900)).into_drawing_area();
    root.fill(&WHITE).context("plot background")?;
    let (lo, hi) = (-half_extent_m, half_extent_m);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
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
    for t in tracks {
        let (colour, width) = (t.colour, t.width);
        chart
            .draw_series(LineSeries::new(
                t.points.map(|(n, e)| (e, n)),
                colour.stroke_width(width),
            ))
            .context("plot track")?
            .label(t.label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(width))
            });
    }
    if !waypoints_ned_m.is_empty() {
        chart
            .draw_series(
                waypoints_ned_m
                    .iter()
                    .map(|w| Circle::new((w[1], w[0]), 8, BLACK.stroke_width(2))),
            )
            .context("plot waypoints")?
            .label("waypoints")
            .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK));
    }
    draw_legend(&mut chart)?;
    present(&root, path)
}

/// Top-down view of the flight (the paper's Fig. 7): true path, estimate, waypoints.
pub fn trajectory(
    path: &Path,
    log: &FlightLog,
    waypoints_ned_m: &[[f64; 3]],
) -> anyhow::Result<()> {
    let flying = || log.samples.iter().filter(|s| s.armed);
    let tracks = vec![
        Track {
            label: "true path".into(),
            colour: BLUE.to_rgba(),
            width: 2,
            points: Box::new(flying().map(|s| (s.truth_ned_m[0], s.truth_ned_m[1]))),
        },
        Track {
            label: "estimate".into(),
            colour: RED.mix(0.7),
            width: 1,
            points: Box::new(
                flying().map(|s| (s.estimate.position_ned_m[0], s.estimate.position_ned_m[1])),
            ),
        },
    ];
    top_down(
        path,
        "Top-down trajectory (x north up, y east right)",
        2.0,
        tracks,
        waypoints_ned_m,
    )
}

/// Heading over time: true, estimated and raw fixes, in degrees in (-180, 180] so the
/// wrap-around shows as in the paper's Fig. 8.
pub fn heading(path: &Path, log: &FlightLog) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (1200, 500)).into_drawing_area();
    root.fill(&WHITE).context("plot background")?;
    let t_end = log.samples.last().map_or(1.0, |s| s.t_s).max(1.0);
    let mut chart = ChartBuilder::on(&root)
        .caption("Heading: true vs estimated", ("sans-serif", 24))
        .margin(20)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..t_end, -180.0..180.0)
        .context("plot axes")?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("heading (deg)")
        .draw()
        .context("plot mesh")?;
    let flying = || log.samples.iter().filter(|s| s.armed);
    chart
        .draw_series(flying().filter_map(|s| {
            s.fix_yaw_rad
                .map(|y| Circle::new((s.t_s, y.to_degrees()), 1, GREEN.mix(0.5).filled()))
        }))
        .context("plot fixes")?
        .label("raw fix")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, GREEN.filled()));
    chart
        .draw_series(
            flying()
                .map(|s| Circle::new((s.t_s, s.estimate.yaw_rad.to_degrees()), 1, RED.filled())),
        )
        .context("plot estimate")?
        .label("estimate")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, RED.filled()));
    chart
        .draw_series(
            flying().map(|s| Circle::new((s.t_s, s.truth_yaw_rad.to_degrees()), 1, BLUE.filled())),
        )
        .context("plot truth")?
        .label("true")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, BLUE.filled()));
    draw_legend(&mut chart)?;
    present(&root, path)
}

/// The flight in 3D with the waypoints (the paper's Fig. 6).
pub fn trajectory_3d(
    path: &Path,
    log: &FlightLog,
    waypoints_ned_m: &[[f64; 3]],
) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (900, 800)).into_drawing_area();
    root.fill(&WHITE).context("plot background")?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "3D trajectory (x north, y east, height)",
            ("sans-serif", 24),
        )
        .margin(20)
        .build_cartesian_3d(-2.0..2.0, 0.0..2.5, -2.0..2.0)
        .context("plot axes")?;
    chart.with_projection(|mut p| {
        p.pitch = 0.5;
        p.yaw = 0.6;
        p.scale = 0.85;
        p.into_matrix()
    });
    chart.configure_axes().draw().context("plot axes")?;
    let flying = || log.samples.iter().filter(|s| s.armed);
    // Plotters' 3D axes are (x, y up, z): map east -> x, height -> y, north -> z.
    chart
        .draw_series(LineSeries::new(
            flying().map(|s| (s.truth_ned_m[1], -s.truth_ned_m[2], s.truth_ned_m[0])),
            BLUE.stroke_width(2),
        ))
        .context("plot truth")?
        .label("true path")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    chart
        .draw_series(LineSeries::new(
            flying().map(|s| {
                (
                    s.estimate.position_ned_m[1],
                    -s.estimate.position_ned_m[2],
                    s.estimate.position_ned_m[0],
                )
            }),
            RED.mix(0.6),
        ))
        .context("plot estimate")?
        .label("estimate")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    chart
        .draw_series(
            waypoints_ned_m
                .iter()
                .map(|w| Circle::new((w[1], -w[2], w[0]), 6, BLACK.stroke_width(2))),
        )
        .context("plot waypoints")?
        .label("waypoints")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK));
    draw_legend(&mut chart)?;
    present(&root, path)
}
