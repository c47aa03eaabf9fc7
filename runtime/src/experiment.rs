//! The paper's waypoint experiment: take off to 1.8 m, fly the 2 m x 2 m square
//! counter-clockwise (0.25 m acceptance) for N laps, land; then the report.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use missions::{MissionType, RawItem, StoredPlan};
use vehicle::VehicleEvent;

use crate::flight_log::{FlightLog, Keep, table_ii};
use crate::report::{FlightReport, PAPER, lap_times};
use crate::sitl::{Pacer, Sitl, SitlOptions, Speed};

const NAV_WAYPOINT: u16 = 16;
const NAV_LAND: u16 = 21;
const NAV_TAKEOFF: u16 = 22;
const DO_JUMP: u16 = 177;
const FRAME_LOCAL_NED: u8 = 1;
const FRAME_MISSION: u8 = 2;

/// The square's corners in flying order, counter-clockwise seen from above (x north up, y
/// east right): north-east, north-west, south-west, south-east. Local NED, m.
pub fn square_corners(height_m: f64) -> [[f64; 3]; 4] {
    [
        [1.0, 1.0, -height_m],
        [1.0, -1.0, -height_m],
        [-1.0, -1.0, -height_m],
        [-1.0, 1.0, -height_m],
    ]
}

/// The built-in mission, as MISSION_ITEM_INT items in the local NED frame: takeoff, the four
/// corners, a DO_JUMP back to the first corner for every further lap, the first corner again
/// (closing the last lap), land. Returns the items and the sequence numbers that mark the start
/// and end of laps (arrivals at the first corner).
pub fn paper_mission(laps: u32, height_m: f64) -> (Vec<RawItem>, Vec<u16>) {
    let mut items = Vec::new();
    let mut push = |frame: u8, command: u16, params: [f32; 4], ned: [f64; 3]| {
        let seq = items.len() as u16;
        items.push(RawItem {
            seq,
            frame,
            command,
            current: seq == 0,
            autocontinue: true,
            params,
            x: (ned[0] * 1e4).round() as i32,
            y: (ned[1] * 1e4).round() as i32,
            z: ned[2] as f32,
            mission_type: MissionType::Mission,
        });
        seq
    };
    push(
        FRAME_LOCAL_NED,
        NAV_TAKEOFF,
        [0.0; 4],
        [0.0, 0.0, -height_m],
    );
    let corners = square_corners(height_m);
    let first = push(
        FRAME_LOCAL_NED,
        NAV_WAYPOINT,
        [0.0, 0.25, 0.0, f32::NAN],
        corners[0],
    );
    for c in &corners[1..] {
        push(
            FRAME_LOCAL_NED,
            NAV_WAYPOINT,
            [0.0, 0.25, 0.0, f32::NAN],
            *c,
        );
    }
    if laps > 1 {
        push(
            FRAME_MISSION,
            DO_JUMP,
            [f32::from(first), (laps - 1) as f32, 0.0, 0.0],
            [0.0; 3],
        );
    }
    let close = push(
        FRAME_LOCAL_NED,
        NAV_WAYPOINT,
        [0.0, 0.25, 0.0, f32::NAN],
        corners[0],
    );
    push(
        FRAME_LOCAL_NED,
        NAV_LAND,
        [0.0, 0.0, 0.0, f32::NAN],
        [corners[0][0], corners[0][1], 0.0],
    );
    (items, vec![first, close])
}

/// The cross-track figure of the paper's square: from the first arrival at the first corner
/// to the last arrival at the closing corner (`lap_seqs` as from [`paper_mission`]).
pub fn square_cross_track(
    log: &FlightLog,
    lap_seqs: &[u16],
    height_m: f64,
) -> Option<crate::report::CrossTrack> {
    let marks = log.arrivals_at(lap_seqs);
    let (first, last) = (marks.first()?, marks.last()?);
    crate::report::cross_track(log, &square_corners(height_m), *first, *last)
}

/// What to fly.
#[derive(Clone, Debug)]
pub struct ExperimentOptions {
    /// SITL wiring.
    pub sitl: SitlOptions,
    /// Laps of the square.
    pub laps: u32,
    /// Where the report goes.
    pub out_dir: PathBuf,
    /// Give up after this much simulated time, s.
    pub max_sim_time_s: f64,
    /// Print progress lines.
    pub progress: bool,
}

/// Flies the built-in experiment and writes the report. Returns it (success or not).
pub fn run(opts: &ExperimentOptions, stop: &Arc<AtomicBool>) -> anyhow::Result<FlightReport> {
    let wall = Instant::now();
    let mut sitl = Sitl::new(&opts.sitl)?;
    // The flight log streams to flight.csv as it is recorded; memory stays bounded.
    sitl.log = FlightLog::new(Some(&opts.out_dir.join("flight.csv")), Keep::Report)?;
    let height = opts
        .sitl
        .config
        .settings
        .autopilot
        .guidance
        .takeoff_height_m;
    let custom = opts.sitl.plan.is_some();
    let lap_seqs = if custom {
        Vec::new()
    } else {
        let (items, lap_seqs) = paper_mission(opts.laps, height);
        sitl.vehicle_mut()
            .load_plan(MissionType::Mission, StoredPlan::new(items))
            .map_err(|(seq, e)| {
                anyhow::anyhow!("built-in mission rejected at item {seq}: {e:?}")
            })?;
        lap_seqs
    };
    let say = |t: Duration, text: &str| {
        if opts.progress {
            println!("[{:7.2} s] {text}", t.as_secs_f64());
        }
    };
    let pacer = Pacer::new(opts.sitl.speed, sitl.now());
    let mut started = false;
    let mut failure: Option<String> = None;
    let mut landed = false;
    let mut completed = false;
    let mut last_refusal = String::new();
    let mut lap = 0u32;
    while !stop.load(Ordering::Relaxed) {
        sitl.set_peer_clock_scale(pacer.recent(sitl.now()));
        sitl.tick();
        let now = sitl.now();
        if !started {
            match sitl.vehicle_mut().arm_and_start() {
                Ok(()) => {
                    started = true;
                    let what = if custom {
                        format!(
                            "{} items from the plan file",
                            sitl.vehicle().autopilot().mission_len()
                        )
                    } else {
                        format!(
                            "take off to {height:.1} m, {} lap(s) of the 2 m square",
                            opts.laps
                        )
                    };
                    say(now, &format!("armed, mission started: {what}"));
                }
                Err(why) => {
                    if why != last_refusal && now > Duration::from_secs(1) {
                        say(now, &format!("waiting to arm: {why}"));
                    }
                    last_refusal = why;
                    if now > Duration::from_secs(10) {
                        failure = Some(format!("could not arm within 10 s: {last_refusal}"));
                        break;
                    }
                }
            }
        }
        for ev in std::mem::take(&mut sitl.events) {
            match ev {
                VehicleEvent::ItemReached(seq) => {
                    sitl.log.reached.push((now.as_secs_f64(), seq));
                    if lap_seqs.contains(&seq) {
                        if lap > 0 {
                            let times = lap_times(&sitl.log, &lap_seqs);
                            say(
                                now,
                                &format!(
                                    "lap {lap} done in {:.1} s",
                                    times.last().copied().unwrap_or(0.0)
                                ),
                            );
                        }
                        lap += 1;
                    }
                    let t = sitl.truth();
                    say(
                        now,
                        &format!(
                            "reached item {seq} at ({:+.2}, {:+.2}) m, height {:.2} m",
                            t.position_ned_m[0],
                            t.position_ned_m[1],
                            t.height_m()
                        ),
                    );
                }
                VehicleEvent::Landed => {
                    say(now, "landed");
                    landed = true;
                }
                VehicleEvent::MissionComplete => {
                    say(now, "mission complete");
                    completed = true;
                }
                VehicleEvent::Text(_, text) if text.contains("failsafe") => say(now, &text),
                _ => {}
            }
        }
        // The flight ends on landing; a plan file need not end with a landing, so for it the
        // end of the mission is the end of the flight.
        if landed || (custom && completed) {
            if !completed {
                failure = Some("landed before the mission was complete (failsafe)".into());
            }
            break;
        }
        if now.as_secs_f64() > opts.max_sim_time_s {
            failure = Some(format!(
                "mission not finished after {:.0} s of simulated time",
                opts.max_sim_time_s
            ));
            break;
        }
        pacer.wait(now, stop, || sitl.service_gcs());
    }
    if stop.load(Ordering::Relaxed) && !landed && failure.is_none() {
        failure = Some("interrupted".into());
    }
    if let Some(speed) = pacer.achieved(sitl.now()) {
        say(sitl.now(), &speed_line(opts.sitl.speed, speed));
    }
    sitl.finish();
    sitl.log.finish()?;
    let success = completed && failure.is_none();
    let report = FlightReport {
        localization: opts.sitl.localization.name().into(),
        model: (opts.sitl.localization != crate::localization::LocalizationMode::Truth).then(
            || {
                opts.sitl
                    .model
                    .clone()
                    .unwrap_or_else(crate::cnn::default_model_path)
                    .display()
                    .to_string()
            },
        ),
        room: opts
            .sitl
            .room
            .as_ref()
            .map_or_else(|| sim::render::Room::default().name, |r| r.name.clone()),
        localizer: sitl.localizer_stats(),
        seed: opts.sitl.seed,
        laps: opts.laps,
        success,
        failure,
        flight_time_s: sitl.now().as_secs_f64(),
        wall_time_s: wall.elapsed().as_secs_f64(),
        lap_times_s: lap_times(&sitl.log, &lap_seqs),
        arrivals: sitl.log.reached.iter().map(|(t, s)| (*s, *t)).collect(),
        table_ii: table_ii(&sitl.log),
        cross_track: if custom {
            None
        } else {
            square_cross_track(&sitl.log, &lap_seqs, height)
        },
        paper_table_ii: PAPER,
    };
    let waypoints = if custom {
        sitl.vehicle().autopilot().mission_waypoints()
    } else {
        square_corners(height).to_vec()
    };
    report.write(&opts.out_dir, &sitl.log, &waypoints)?;
    Ok(report)
}

/// "simulated time ran at 2.31x the wall clock (asked 4x; every control step waits for its
/// camera fix)".
fn speed_line(asked: Speed, achieved: f64) -> String {
    match asked {
        Speed::Factor(f) if achieved < 0.95 * f => format!(
            "simulated time ran at {achieved:.2}x the wall clock (asked {f}x: every control step waits for its camera fix)"
        ),
        Speed::Factor(f) => {
            format!("simulated time ran at {achieved:.2}x the wall clock (asked {f}x)")
        }
        Speed::Max => format!(
            "simulated time ran at {achieved:.2}x the wall clock (as fast as the CPU allows)"
        ),
    }
}

/// `blimp serve`: the simulated vehicle stays up, disarmed, until a GCS flies it; runs
/// until `stop`. The flight log streams to `flight_csv` if given; nothing of it stays in
/// memory (memory stays flat however long it serves).
pub fn serve(
    opts: &SitlOptions,
    stop: &Arc<AtomicBool>,
    progress: bool,
    flight_csv: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let mut sitl = Sitl::new(opts)?;
    sitl.log = FlightLog::new(flight_csv, Keep::Nothing)?;
    let pacer = Pacer::new(opts.speed, sitl.now());
    let mut said_speed = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let recent = pacer.recent(sitl.now());
        sitl.set_peer_clock_scale(recent);
        sitl.tick();
        let now = sitl.now();
        // A machine too slow for the asked speed slows the simulation (every step waits for
        // its camera fix): say so, at most every 30 s.
        if let Speed::Factor(f) = opts.speed
            && progress
            && recent < 0.9 * f
            && said_speed.elapsed() >= Duration::from_secs(30)
        {
            said_speed = Instant::now();
            println!(
                "[{:7.2} s] {}",
                now.as_secs_f64(),
                speed_line(opts.speed, recent)
            );
        }
        for ev in std::mem::take(&mut sitl.events) {
            if progress {
                match ev {
                    VehicleEvent::Text(_, t) => println!("[{:7.2} s] {t}", now.as_secs_f64()),
                    VehicleEvent::ModeChanged(m) => {
                        println!("[{:7.2} s] mode {}", now.as_secs_f64(), m.name())
                    }
                    _ => {}
                }
            }
        }
        pacer.wait(now, stop, || sitl.service_gcs());
    }
    sitl.finish();
    sitl.log.finish()
}

/// `--compare`: the same seed flown with the raw (unfiltered) and the filtered CNN; the
/// reports go to `out/raw` and `out/cnn`. Returns both and a side-by-side Markdown table.
pub fn compare(
    opts: &ExperimentOptions,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<(FlightReport, FlightReport, String)> {
    use crate::localization::LocalizationMode;
    let run_with = |mode: LocalizationMode| {
        let mut o = opts.clone();
        o.sitl.localization = mode;
        o.out_dir = opts.out_dir.join(mode.name());
        run(&o, stop)
    };
    let raw = run_with(LocalizationMode::Raw)?;
    let cnn = run_with(LocalizationMode::Cnn)?;
    let mut s = String::from(
        "| error (mean ± std) | raw CNN (paper's pipeline) | CNN + filter | paper Table II |\n|---|---|---|---|\n",
    );
    let cm =
        |st: &crate::flight_log::Stat| format!("{:.1} ± {:.1} cm", st.mean * 100.0, st.std * 100.0);
    let (a, b) = (&raw.table_ii, &cnn.table_ii);
    for (name, x, y, paper) in [
        ("x", &a.x_m, &b.x_m, "-"),
        ("y", &a.y_m, &b.y_m, "-"),
        ("2D", &a.horizontal_m, &b.horizontal_m, "17.8 cm"),
        ("height", &a.height_m, &b.height_m, "3.8 cm"),
        ("3D", &a.three_d_m, &b.three_d_m, "19.8 cm"),
    ] {
        s.push_str(&format!("| {name} | {} | {} | {paper} |\n", cm(x), cm(y)));
    }
    s.push_str(&format!(
        "| heading | {:.2} ± {:.2} deg | {:.2} ± {:.2} deg | 2.55 deg |\n",
        a.heading_deg.mean, a.heading_deg.std, b.heading_deg.mean, b.heading_deg.std
    ));
    let lap = |r: &FlightReport| {
        r.lap_times_s
            .first()
            .map_or("-".into(), |l| format!("{l:.1} s"))
    };
    s.push_str(&format!(
        "| lap time | {} | {} | 55 s |\n",
        lap(&raw),
        lap(&cnn)
    ));
    let path = |r: &FlightReport| {
        r.cross_track.map_or("-".into(), |x| {
            format!(
                "{:.1} / {:.1} / {:.1} cm",
                x.mean_m * 100.0,
                x.p95_m * 100.0,
                x.max_m * 100.0
            )
        })
    };
    s.push_str(&format!(
        "| cross-track (mean / p95 / max) | {} | {} | - |\n",
        path(&raw),
        path(&cnn)
    ));
    s.push_str(&format!(
        "| mission | {} | {} | |\n",
        if raw.success { "complete" } else { "FAILED" },
        if cnn.success { "complete" } else { "FAILED" }
    ));
    std::fs::write(opts.out_dir.join("compare.md"), &s).context("writing compare.md")?;
    Ok((raw, cnn, s))
}
