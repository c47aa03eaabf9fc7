//! Station keeping and path following in software in the loop, through the real bridge: a
//! guided setpoint, a mission's end and a hold keep the blimp on the point (not an orbit),
//! RETURN and LAND put it down where they should, and the paper's square is flown along its
//! edges. Still air (the simulator's air currents off) unless a test says otherwise; figures
//! are measured on the simulator's true pose. `--nocapture` prints them.

mod common;

use common::{command, send};
use mavlink::dialects::common::*;
use missions::{MissionType, RawItem, StoredPlan};
use runtime::config::Config;
use runtime::experiment::{self, ExperimentOptions};
use runtime::localization::LocalizationMode;
use runtime::sitl::{Sitl, SitlOptions};
use vehicle::VehicleEvent;

fn still_air() -> Config {
    let mut c = Config::default();
    c.sim.wind.enabled = false;
    c
}

fn sitl(config: Config, localization: LocalizationMode, seed: u64) -> Sitl {
    Sitl::new(&SitlOptions::offline(config, seed, localization)).expect("sitl")
}

/// SET_POSITION_TARGET_LOCAL_NED, position only, yaw if given.
fn setpoint(ned_m: [f32; 3], yaw_rad: Option<f32>) -> MavMessage {
    let mut mask = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VY_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VZ_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AX_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AY_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE;
    if yaw_rad.is_none() {
        mask |= PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE;
    }
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: 0,
        x: ned_m[0],
        y: ned_m[1],
        z: ned_m[2],
        vx: 0.0,
        vy: 0.0,
        vz: 0.0,
        afx: 0.0,
        afy: 0.0,
        afz: 0.0,
        yaw: yaw_rad.unwrap_or(0.0),
        yaw_rate: 0.0,
        type_mask: mask,
        target_system: 1,
        target_component: 1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
    })
}

/// Runs `seconds` of simulated time; `each` runs before every tick.
fn run(s: &mut Sitl, seconds: f64, mut each: impl FnMut(&mut Sitl)) {
    let ticks = (seconds * runtime::sitl::CONTROL_RATE_HZ).round() as usize;
    for _ in 0..ticks {
        each(s);
        s.tick();
    }
}

/// A setpoint stream at 5 Hz, as a ground station sends it.
fn streaming(ned_m: [f32; 3], yaw_rad: Option<f32>) -> impl FnMut(&mut Sitl) {
    let mut n = 0u32;
    move |s: &mut Sitl| {
        if n.is_multiple_of(6) {
            send(s, &setpoint(ned_m, yaw_rad));
        }
        n += 1;
    }
}

fn texts(s: &mut Sitl) -> String {
    let all: Vec<String> = s
        .events
        .drain(..)
        .filter_map(|e| match e {
            VehicleEvent::Text(_, t) => Some(t),
            _ => None,
        })
        .collect();
    all.join(" | ")
}

/// Sensors up, armed, taken off to 1.5 m over the launch point.
fn airborne(s: &mut Sitl) {
    run(s, 2.0, |_| {});
    send(
        s,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    );
    send(
        s,
        &command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.5],
        ),
    );
    run(s, 20.0, |_| {});
    let h = s.truth().height_m();
    assert!(s.vehicle().autopilot().armed(), "{}", texts(s));
    assert!((h - 1.5).abs() < 0.15, "took off: {h:.2} m; {}", texts(s));
}

/// How well a point was kept over a window.
#[derive(Debug)]
struct Kept {
    /// Largest horizontal distance of the true position from the point, m.
    worst_m: f64,
    /// Root mean square of that distance, m.
    rms_m: f64,
    /// Largest heading change from the window's first heading (or from `yaw_rad`), deg.
    heading_deg: f64,
}

/// Measures `seconds` of station keeping at `xy_ned_m` (true pose), with `each` before every
/// tick.
fn keep(
    s: &mut Sitl,
    xy_ned_m: [f64; 2],
    yaw_rad: Option<f64>,
    seconds: f64,
    mut each: impl FnMut(&mut Sitl),
) -> Kept {
    let yaw0 = yaw_rad.unwrap_or(s.truth().yaw_rad);
    let (mut worst, mut sq, mut n, mut heading) = (0.0f64, 0.0, 0.0, 0.0f64);
    run(s, seconds, |s| {
        each(s);
        let t = s.truth();
        let d = (t.position_ned_m[0] - xy_ned_m[0]).hypot(t.position_ned_m[1] - xy_ned_m[1]);
        worst = worst.max(d);
        sq += d * d;
        n += 1.0;
        heading = heading.max(autopilot::wrap_pi(t.yaw_rad - yaw0).abs().to_degrees());
    });
    Kept {
        worst_m: worst,
        rms_m: (sq / n).sqrt(),
        heading_deg: heading,
    }
}

/// Flies a guided setpoint stream from the launch point and measures 30 s of keeping it
/// after `settle_s`.
fn guided_hold(
    config: Config,
    localization: LocalizationMode,
    seed: u64,
    sp: [f32; 3],
    yaw: Option<f32>,
    settle_s: f64,
) -> Kept {
    let mut s = sitl(config, localization, seed);
    airborne(&mut s);
    run(&mut s, settle_s, streaming(sp, yaw));
    assert_eq!(s.vehicle().mode().name(), "Guided", "{}", texts(&mut s));
    let kept = keep(
        &mut s,
        [f64::from(sp[0]), f64::from(sp[1])],
        yaw.map(f64::from),
        30.0,
        streaming(sp, yaw),
    );
    eprintln!(
        "guided {sp:?} yaw {yaw:?} ({}, seed {seed}): worst {:.3} m, rms {:.3} m, heading {:.2} deg",
        localization.name(),
        kept.worst_m,
        kept.rms_m,
        kept.heading_deg
    );
    kept
}

#[test]
fn a_guided_setpoint_is_held_on_the_point_not_orbited() {
    // GIVEN still air and truth localization, WHEN a ground station streams a setpoint 1.1 m
    // away, THEN 30 s after arriving the blimp is within 0.15 m of it and its heading within
    // 3 degrees (the old controller circled it at 0.2-0.7 m).
    for (seed, sp, yaw) in [
        (1, [1.0, 0.5, -1.5], None),
        (2, [-0.8, 0.3, -1.5], Some(1.0)),
        (3, [0.2, -0.9, -1.5], Some(-2.5)),
    ] {
        let k = guided_hold(still_air(), LocalizationMode::Truth, seed, sp, yaw, 40.0);
        assert!(k.worst_m <= 0.15, "{sp:?}: {k:?}");
        assert!(k.heading_deg <= 3.0, "{sp:?}: {k:?}");
    }
}

#[test]
fn a_stopped_setpoint_stream_holds_where_the_blimp_is() {
    // GIVEN a blimp on a guided setpoint, WHEN the stream stops, THEN the vehicle falls back
    // to hold where the blimp is and keeps that point and heading.
    let sp = [0.6, -0.7, -1.5];
    let mut s = sitl(still_air(), LocalizationMode::Truth, 4);
    airborne(&mut s);
    run(&mut s, 35.0, streaming(sp, None));
    run(&mut s, 4.0, |_| {});
    assert_eq!(s.vehicle().mode().name(), "Hold", "{}", texts(&mut s));
    let at = s.truth().position_ned_m;
    let k = keep(&mut s, [at[0], at[1]], None, 30.0, |_| {});
    eprintln!("hold after the stream stopped: {k:?}");
    assert!(k.worst_m <= 0.15 && k.heading_deg <= 3.0, "{k:?}");
}

fn item(seq: u16, command: u16, params: [f32; 4], ned_m: [f64; 3]) -> RawItem {
    RawItem {
        seq,
        frame: 1, // MAV_FRAME_LOCAL_NED
        command,
        current: seq == 0,
        autocontinue: true,
        params,
        x: (ned_m[0] * 1e4).round() as i32,
        y: (ned_m[1] * 1e4).round() as i32,
        z: ned_m[2] as f32,
        mission_type: MissionType::Mission,
    }
}

#[test]
fn the_end_of_a_mission_keeps_the_last_waypoint() {
    // GIVEN a mission of a takeoff and two waypoints and no landing, WHEN it completes, THEN
    // the blimp holds the last waypoint.
    let last = [-0.7, 0.9, -1.6];
    let mut s = sitl(still_air(), LocalizationMode::Truth, 5);
    let items = vec![
        item(0, 22, [0.0; 4], [0.0, 0.0, -1.6]),
        item(1, 16, [0.0, 0.25, 0.0, f32::NAN], [0.8, 0.2, -1.6]),
        item(2, 16, [0.0, 0.25, 0.0, f32::NAN], last),
    ];
    s.vehicle_mut()
        .load_plan(MissionType::Mission, StoredPlan::new(items))
        .expect("plan");
    run(&mut s, 2.0, |_| {});
    s.vehicle_mut().arm_and_start().expect("start");
    let mut complete = false;
    for _ in 0..120 {
        run(&mut s, 1.0, |_| {});
        complete |= s
            .events
            .iter()
            .any(|e| matches!(e, VehicleEvent::MissionComplete));
        if complete {
            break;
        }
    }
    assert!(complete, "{}", texts(&mut s));
    run(&mut s, 25.0, |_| {});
    let k = keep(&mut s, [last[0], last[1]], None, 30.0, |_| {});
    eprintln!("hold at the end of a mission: {k:?}");
    assert!(k.worst_m <= 0.15 && k.heading_deg <= 3.0, "{k:?}");
}

fn landed(s: &mut Sitl, seconds: f64) -> bool {
    for _ in 0..(seconds as usize) {
        run(s, 1.0, |_| {});
        if !s.vehicle().autopilot().armed() {
            return true;
        }
    }
    false
}

/// Returns from a point 1.4-1.5 m from home and lands; how far from home it came down, m.
fn return_and_land(localization: LocalizationMode, seed: u64, sp: [f32; 3]) -> f64 {
    let mut s = sitl(still_air(), localization, seed);
    airborne(&mut s);
    run(&mut s, 30.0, streaming(sp, None));
    send(
        &mut s,
        &command(MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH, [0.0; 7]),
    );
    assert!(landed(&mut s, 120.0), "{}", texts(&mut s));
    let p = s.truth().position_ned_m;
    let off = p[0].hypot(p[1]);
    eprintln!(
        "return from {sp:?} ({}): landed {off:.3} m from home",
        localization.name()
    );
    off
}

/// Holds a point, is told to land there; the farthest it strayed from where it was while
/// coming down, m.
fn land_on_the_spot(localization: LocalizationMode, seed: u64, sp: [f32; 3]) -> f64 {
    let mut s = sitl(still_air(), localization, seed);
    airborne(&mut s);
    run(&mut s, 35.0, streaming(sp, None));
    let at = s.truth().position_ned_m;
    send(&mut s, &command(MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]));
    let (mut worst, mut worst_height_m) = (0.0f64, 0.0);
    let mut down = false;
    for _ in 0..240 {
        run(&mut s, 0.25, |s| {
            let p = s.truth().position_ned_m;
            let d = (p[0] - at[0]).hypot(p[1] - at[1]);
            if d > worst {
                worst = d;
                worst_height_m = -p[2];
            }
        });
        if !s.vehicle().autopilot().armed() {
            down = true;
            break;
        }
    }
    assert!(down, "{}", texts(&mut s));
    eprintln!(
        "land ({}): worst {worst:.3} m from where it was told to, at {worst_height_m:.2} m up",
        localization.name()
    );
    worst
}

#[test]
fn return_and_land_put_the_blimp_down_at_home() {
    // GIVEN a blimp 1.4 m from home, WHEN it returns, THEN it lands within 0.25 m of home
    // (the old controller: 0.3-1.0 m).
    for (seed, sp) in [(6, [1.2f32, 0.8, -1.5]), (7, [-1.0, -1.1, -1.5])] {
        let off = return_and_land(LocalizationMode::Truth, seed, sp);
        assert!(off <= 0.25, "seed {seed}: landed {off:.2} m from home");
    }
}

#[test]
fn a_cnn_localized_blimp_returns_and_lands_at_home() {
    // The same on the shipped CNN's fixes (filtered), judged on the true position.
    let off = return_and_land(LocalizationMode::Cnn, 6, [1.2, 0.8, -1.5]);
    assert!(off <= 0.25, "landed {off:.2} m from home");
}

#[test]
fn land_descends_on_the_spot() {
    // GIVEN a blimp holding a point, WHEN it is told to land, THEN it goes straight down:
    // never more than 0.1 m from where it was.
    let worst = land_on_the_spot(LocalizationMode::Truth, 8, [0.5, -0.7, -1.5]);
    assert!(worst <= 0.1, "strayed {worst:.3} m while landing");
}

#[test]
fn a_cnn_localized_blimp_lands_on_the_spot() {
    // The same on the CNN's fixes, which worsen as the floor fills the camera's view: the last
    // NAV_LAND_FIN (0.6 m) comes straight down without horizontal thrust (measured: 0.036 m;
    // with horizontal corrections down to the floor, 0.30 m).
    let worst = land_on_the_spot(LocalizationMode::Cnn, 8, [0.5, -0.7, -1.5]);
    assert!(worst <= 0.1, "strayed {worst:.3} m while landing");
}

fn square(
    seed: u64,
    localization: LocalizationMode,
    config: Config,
) -> runtime::report::FlightReport {
    let dir = tempfile::tempdir().expect("tempdir");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let opts = ExperimentOptions {
        sitl: SitlOptions::offline(config, seed, localization),
        laps: 1,
        out_dir: dir.path().to_path_buf(),
        max_sim_time_s: 200.0,
        progress: false,
    };
    let r = experiment::run(&opts, &stop).expect("run");
    assert!(r.success, "{:?}", r.failure);
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("report.json")).expect("read"))
            .expect("json");
    assert!(json["cross_track"]["mean_m"].is_number(), "{json}");
    r
}

/// Flies the square on seeds 1-3 with the default configuration; checks each lap (within
/// `max_lap_s`, never more than 0.5 m off) and returns the mean cross-track over the three, m.
fn squares_mean_cross_track_m(localization: LocalizationMode, max_lap_s: f64) -> f64 {
    let mut sum = 0.0;
    for seed in [1, 2, 3] {
        let r = square(seed, localization, Config::default());
        let x = r.cross_track.expect("cross-track");
        eprintln!(
            "square seed {seed} ({}): lap {:?}, cross-track {x:?}",
            localization.name(),
            r.lap_times_s
        );
        assert!(x.max_m < 0.5, "seed {seed}: {x:?}");
        assert!(
            r.lap_times_s[0] <= max_lap_s,
            "seed {seed}: {:?}",
            r.lap_times_s
        );
        sum += x.mean_m;
    }
    sum / 3.0
}

#[test]
fn the_square_is_flown_along_its_edges() {
    // GIVEN the paper's square with line following (the default), WHEN flown, THEN the true
    // path keeps to the edges: mean cross-track <= 0.08 m over seeds 1-3 (the old navigator:
    // 0.15 m on seed 1), each lap within 48 s (the old one: 47.6 s on seed 1).
    let mean = squares_mean_cross_track_m(LocalizationMode::Truth, 48.0);
    assert!(mean <= 0.08, "mean cross-track {mean:.3} m");
}

#[test]
fn a_cnn_localized_blimp_flies_the_square_along_its_edges() {
    // GIVEN the shipped CNN on rendered frames (filtered), WHEN the square is flown, THEN the
    // true path keeps to the edges: mean cross-track <= 0.09 m over seeds 1-3 (measured 0.069,
    // 0.080, 0.064 m; issue 17 asks 0.08 m on average, BENCHMARKS.md has 15 seeds; the bound
    // leaves room for CNN flights, which differ between CPUs), each lap within 50 s.
    let mean = squares_mean_cross_track_m(LocalizationMode::Cnn, 50.0);
    assert!(mean <= 0.09, "mean cross-track {mean:.3} m");
}

#[test]
fn the_papers_steering_is_kept_as_an_option() {
    // GIVEN a steady draught across the square, WHEN it is flown pointing at each waypoint
    // (NAV_GUIDANCE = 0) and along the legs (the default), THEN both complete the lap, and
    // line following keeps closer to the legs, on average and at the 95th percentile.
    // (Measured, seed 1: line 0.066 / 0.157 m mean / p95, lap 42.6 s; the paper's steering
    // with the same gains 0.084 / 0.209 m, 43.0 s.)
    let draught = |steering| {
        let mut c = Config::default();
        c.sim.wind.force_std_xy_n = 0.0;
        c.sim.wind.force_std_z_n = 0.0;
        c.sim.wind.torque_std_yaw_nm = 0.0;
        c.sim.wind.steady_force_ne_n = [0.0015, 0.0015];
        c.settings.autopilot.guidance.steering = steering;
        let r = square(1, LocalizationMode::Truth, c);
        (r.cross_track.expect("cross-track"), r.lap_times_s[0])
    };
    let (paper, paper_lap) = draught(autopilot::Steering::PointAtWaypoint);
    let (line, line_lap) = draught(autopilot::Steering::LineFollowing);
    eprintln!("draught: paper {paper:?} lap {paper_lap:.1} s; line {line:?} lap {line_lap:.1} s");
    for (x, lap) in [(paper, paper_lap), (line, line_lap)] {
        assert!(x.max_m < 0.4, "{x:?}");
        assert!(lap <= 48.0, "{lap}");
    }
    assert!(line.mean_m < paper.mean_m - 0.01, "{line:?} vs {paper:?}");
    assert!(line.p95_m < paper.p95_m, "{line:?} vs {paper:?}");
}

#[test]
fn a_cnn_localized_blimp_holds_a_guided_setpoint() {
    // The shipped CNN on rendered frames, filtered: the estimate the blimp flies on is off by
    // several cm, so the bound is on the true position.
    let k = guided_hold(
        still_air(),
        LocalizationMode::Cnn,
        9,
        [0.8, -0.4, -1.5],
        None,
        35.0,
    );
    assert!(k.worst_m <= 0.15, "{k:?}");
    assert!(k.heading_deg <= 3.0, "{k:?}");
}

fn param_set(name: &str, value: f32, param_type: MavParamType) -> MavMessage {
    let mut id = [0u8; 16];
    id[..name.len()].copy_from_slice(name.as_bytes());
    MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: value,
        target_system: 1,
        target_component: 1,
        param_id: id.into(),
        param_type,
    })
}

#[test]
fn guidance_parameters_reach_the_autopilot() {
    // NAV_GUIDANCE (0 the paper's steering, 1 line following), NAV_LOOKAHEAD, NAV_STA_CAPT.
    let mut s = sitl(still_air(), LocalizationMode::Truth, 10);
    let guidance = |s: &Sitl| s.vehicle().autopilot().config().guidance;
    assert_eq!(guidance(&s).steering, autopilot::Steering::LineFollowing);
    let int = MavParamType::MAV_PARAM_TYPE_INT32;
    let real = MavParamType::MAV_PARAM_TYPE_REAL32;
    send(&mut s, &param_set("NAV_GUIDANCE", f32::from_bits(0), int));
    send(&mut s, &param_set("NAV_LOOKAHEAD", 0.7, real));
    send(&mut s, &param_set("NAV_STA_CAPT", 0.12, real));
    run(&mut s, 0.5, |_| {});
    let g = guidance(&s);
    assert_eq!(g.steering, autopilot::Steering::PointAtWaypoint);
    assert!((g.lookahead_m - 0.7).abs() < 1e-6 && (g.station_capture_m - 0.12).abs() < 1e-6);
    // Out of range: refused, nothing changes.
    send(&mut s, &param_set("NAV_GUIDANCE", f32::from_bits(2), int));
    send(&mut s, &param_set("NAV_LOOKAHEAD", 0.0, real));
    run(&mut s, 0.5, |_| {});
    assert_eq!(guidance(&s), g);
}

/// The figures of BENCHMARKS.md ("Station keeping and path following"): a guided setpoint
/// kept for 30 s, truth and CNN localization, still air and the simulator's air currents.
/// `cargo test --release --test station_keeping -- --ignored --nocapture`
#[test]
#[ignore = "benchmark figures, minutes with the CNN"]
fn figures() {
    for (air, config) in [
        ("still air", still_air()),
        ("air currents", Config::default()),
    ] {
        for localization in [LocalizationMode::Truth, LocalizationMode::Cnn] {
            for seed in [1, 2, 3] {
                let k = guided_hold(
                    config.clone(),
                    localization,
                    seed,
                    [1.0, 0.5, -1.5],
                    None,
                    40.0,
                );
                eprintln!(
                    "FIGURE {air}, {}, seed {seed}: worst {:.3} m, rms {:.3} m, heading {:.2} deg",
                    localization.name(),
                    k.worst_m,
                    k.rms_m,
                    k.heading_deg
                );
            }
        }
    }
}
