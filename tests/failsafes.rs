//! Every failsafe, exercised in software in the loop with the fault it exists for: a draining
//! battery, a gondola link that goes dead, ground-station heartbeats that stop, a camera that
//! goes dark and a draught that pushes the blimp over the geofence. Each test checks the action
//! (the mode) and the STATUSTEXT the operator sees.

mod common;

use common::{command, send};
use mavlink::dialects::common::*;
use missions::{MissionType, RawItem};
use runtime::config::Config;
use runtime::localization::LocalizationMode;
use runtime::sitl::{Faults, Sitl, SitlOptions};
use vehicle::VehicleEvent;

fn sitl(config: Config, plan: Option<missions::plan::PlanFile>) -> Sitl {
    Sitl::new(&SitlOptions {
        plan,
        ..SitlOptions::offline(config, 7, LocalizationMode::Truth)
    })
    .expect("sitl")
}

fn gcs_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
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

/// The texts the vehicle said since the last call.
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

fn mode(s: &Sitl) -> &'static str {
    s.vehicle().mode().name()
}

/// Sensors up, armed, taken off to 1.5 m and holding there. Returns what the vehicle said.
fn airborne(s: &mut Sitl, heartbeats: bool) -> String {
    let hb = |s: &mut Sitl| {
        if heartbeats {
            send(s, &gcs_heartbeat());
        }
    };
    run(s, 2.0, hb);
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
    run(s, 25.0, hb);
    let h = -s.truth().position_ned_m[2];
    assert!(s.vehicle().autopilot().armed(), "{}", texts(s));
    assert!(h > 1.2, "took off: {h:.2} m; {}", texts(s));
    texts(s)
}

#[test]
fn low_battery_warns_then_returns_and_lands() {
    let mut cfg = Config::default();
    // A small, nearly empty cell: 25 % of 40 mAh lasts about a minute at flight current.
    cfg.sim.battery.capacity_mah = 40.0;
    cfg.sim.battery.initial_charge = 0.25;
    let mut s = sitl(cfg, None);
    let mut said = airborne(&mut s, false);
    let mut returned = false;
    for _ in 0..120 {
        run(&mut s, 1.0, |_| {});
        said += &texts(&mut s);
        returned |= mode(&s) == "Return" || mode(&s) == "Land";
        if !s.vehicle().autopilot().armed() {
            break;
        }
    }
    assert!(said.contains("battery low"), "{said}");
    assert!(said.contains("battery critical"), "{said}");
    assert!(returned, "{said}");
    assert!(
        !s.vehicle().autopilot().armed(),
        "landed and disarmed: {said}"
    );
    // It cannot be armed again on a critical battery.
    send(
        &mut s,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    );
    run(&mut s, 0.5, |_| {});
    assert!(!s.vehicle().autopilot().armed());
    assert!(texts(&mut s).contains("battery critical"));
}

#[test]
fn a_silent_gondola_is_reported_blocks_arming_and_lands_when_it_returns() {
    let mut s = sitl(Config::default(), None);
    run(&mut s, 2.0, |_| {});
    s.set_faults(Faults {
        gondola_link_cut: true,
        ..Faults::default()
    });
    run(&mut s, 2.0, |_| {});
    assert!(texts(&mut s).contains("gondola silent"));
    send(
        &mut s,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    );
    run(&mut s, 0.2, |_| {});
    assert!(!s.vehicle().autopilot().armed());
    assert!(texts(&mut s).contains("denied: gondola silent"));
    s.set_faults(Faults::default());
    run(&mut s, 2.0, |_| {});
    assert!(texts(&mut s).contains("gondola back"));

    // In the air: the link dies for 3 s (the gondola's watchdog stops the motors), comes back,
    // and the bridge lands.
    let _ = airborne(&mut s, false);
    s.set_faults(Faults {
        gondola_link_cut: true,
        ..Faults::default()
    });
    run(&mut s, 3.0, |_| {});
    assert!(texts(&mut s).contains("gondola silent: motors stopped"));
    s.set_faults(Faults::default());
    run(&mut s, 1.0, |_| {});
    assert!(texts(&mut s).contains("gondola back: failsafe Land"));
    assert_eq!(mode(&s), "Land");
}

fn square_plan() -> missions::plan::PlanFile {
    let mission = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
        .iter()
        .enumerate()
        .map(|(i, (n, e))| RawItem {
            seq: i as u16,
            frame: 1,
            command: 16,
            current: i == 0,
            autocontinue: true,
            params: [0.0, 0.25, 0.0, f32::NAN],
            x: (n * 1e4) as i32,
            y: (e * 1e4) as i32,
            z: -1.5,
            mission_type: MissionType::Mission,
        })
        .collect();
    missions::plan::PlanFile {
        mission,
        fence: Vec::new(),
        rally: Vec::new(),
        planned_home: None,
    }
}

fn gcs_loss_in_auto(gcs_in_auto: bool) -> (String, &'static str) {
    let mut cfg = Config::default();
    cfg.settings.failsafe.gcs_in_auto = gcs_in_auto;
    let mut s = sitl(cfg, Some(square_plan()));
    let _ = airborne(&mut s, true);
    send(&mut s, &command(MavCmd::MAV_CMD_MISSION_START, [0.0; 7]));
    run(&mut s, 2.0, |s| send(s, &gcs_heartbeat()));
    assert_eq!(mode(&s), "Mission", "{}", texts(&mut s));
    // The ground station goes away.
    run(&mut s, 8.0, |_| {});
    (texts(&mut s), mode(&s))
}

#[test]
fn gcs_loss_acts_in_auto_only_when_asked() {
    let (said, mode) = gcs_loss_in_auto(true);
    assert!(said.contains("GCS link lost"), "{said}");
    assert_eq!(mode, "Hold");
    let (said, mode) = gcs_loss_in_auto(false);
    assert!(!said.contains("GCS link lost"), "{said}");
    assert_eq!(mode, "Mission");
}

#[test]
fn gcs_loss_in_guided_lands() {
    let mut cfg = Config::default();
    cfg.settings.failsafe.gcs_action = vehicle::failsafe::FailsafeAction::Land;
    let mut s = sitl(cfg, None);
    let _ = airborne(&mut s, true);
    run(&mut s, 8.0, |_| {});
    assert!(texts(&mut s).contains("GCS link lost"));
    assert_eq!(mode(&s), "Land");
}

#[test]
fn a_dark_camera_holds_height() {
    let mut s = sitl(Config::default(), None);
    let _ = airborne(&mut s, false);
    s.set_faults(Faults {
        camera_blackout: true,
        ..Faults::default()
    });
    run(&mut s, 3.0, |_| {});
    let said = texts(&mut s);
    assert!(said.contains("no valid localization"), "{said}");
    assert!(said.contains("HoldHeight"), "{said}");
    let h = -s.truth().position_ned_m[2];
    assert!(h > 1.0, "height held: {h:.2} m");
    s.set_faults(Faults::default());
    run(&mut s, 2.0, |_| {});
    assert!(texts(&mut s).contains("localization regained"));
}

#[test]
fn a_draught_over_the_fence_triggers_return() {
    let mut cfg = Config::default();
    // A steady 0.15 N draught to the north: more than the forward motors can hold against.
    cfg.sim.wind.steady_force_ne_n = [0.15, 0.0];
    let mut plan = square_plan();
    plan.mission.clear();
    plan.fence = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
        .iter()
        .enumerate()
        .map(|(i, (n, e))| RawItem {
            seq: i as u16,
            frame: 1,
            command: 5001,
            current: false,
            autocontinue: true,
            params: [4.0, 0.0, 0.0, 0.0],
            x: (n * 1e4) as i32,
            y: (e * 1e4) as i32,
            z: 0.0,
            mission_type: MissionType::Fence,
        })
        .collect();
    let mut s = sitl(cfg, Some(plan));
    run(&mut s, 2.0, |_| {});
    send(
        &mut s,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    );
    send(
        &mut s,
        &command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.5],
        ),
    );
    let mut said = String::new();
    for _ in 0..60 {
        run(&mut s, 1.0, |_| {});
        said += &texts(&mut s);
        if said.contains("geofence breached") {
            break;
        }
    }
    assert!(
        said.contains("geofence breached: failsafe Return"),
        "{said}"
    );
    assert!(s.truth().position_ned_m[0] > 1.0);
    assert_eq!(mode(&s), "Return");
}
