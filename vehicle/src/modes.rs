//! Flight modes on the wire. The vehicle reports the PX4 custom-mode layout
//! (`main << 16 | sub << 24`), which MAVSDK and QGroundControl decode, and the standard-mode
//! numbers of AVAILABLE_MODES / CURRENT_MODE. It also accepts ArduPilot Blimp's mode numbers
//! (0-6), which pymavlink and MAVProxy send to a `MAV_TYPE_AIRSHIP` that is not PX4: in a
//! SET_MODE `custom_mode` word they are below 65,536, where a PX4 word never is; in a
//! DO_SET_MODE (param2 = main mode or Blimp mode, param3 = PX4 sub mode) see [`from_do_set_mode`].

use autopilot::Mode;

/// PX4 main modes used here.
pub const PX4_MAIN_MANUAL: u8 = 1;
/// PX4 POSCTL.
pub const PX4_MAIN_POSCTL: u8 = 3;
/// PX4 AUTO (sub mode says which).
pub const PX4_MAIN_AUTO: u8 = 4;
/// PX4 OFFBOARD.
pub const PX4_MAIN_OFFBOARD: u8 = 6;
/// PX4 AUTO sub modes.
pub const PX4_SUB_TAKEOFF: u8 = 2;
/// AUTO_LOITER.
pub const PX4_SUB_LOITER: u8 = 3;
/// AUTO_MISSION.
pub const PX4_SUB_MISSION: u8 = 4;
/// AUTO_RTL.
pub const PX4_SUB_RTL: u8 = 5;
/// AUTO_LAND.
pub const PX4_SUB_LAND: u8 = 6;

/// A mode as the vehicle reports it: the autopilot's modes plus manual (sticks).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum VehicleMode {
    /// MANUAL_CONTROL sticks drive the motors through the mixer.
    Manual,
    /// One of the autopilot's modes.
    Auto(Mode),
    /// PX4's AUTO_TAKEOFF: climbing on the spot to the takeoff height; Hold once there.
    Takeoff,
}

/// What a DO_SET_MODE asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModeRequest {
    /// A mode.
    Mode(VehicleMode),
    /// PX4's AUTO_TAKEOFF: climb to the takeoff height, then hold.
    Takeoff,
}

impl VehicleMode {
    /// Every mode, in the order of AVAILABLE_MODES.
    pub const ALL: [VehicleMode; 7] = [
        VehicleMode::Manual,
        VehicleMode::Takeoff,
        VehicleMode::Auto(Mode::Hold),
        VehicleMode::Auto(Mode::Auto),
        VehicleMode::Auto(Mode::Guided),
        VehicleMode::Auto(Mode::Return),
        VehicleMode::Auto(Mode::Land),
    ];

    /// PX4 `custom_mode` value.
    pub fn custom_mode(self) -> u32 {
        let (main, sub) = match self {
            VehicleMode::Manual => (PX4_MAIN_MANUAL, 0),
            VehicleMode::Takeoff => (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
            VehicleMode::Auto(Mode::Hold) => (PX4_MAIN_AUTO, PX4_SUB_LOITER),
            VehicleMode::Auto(Mode::Auto) => (PX4_MAIN_AUTO, PX4_SUB_MISSION),
            VehicleMode::Auto(Mode::Guided) => (PX4_MAIN_OFFBOARD, 0),
            VehicleMode::Auto(Mode::Return) => (PX4_MAIN_AUTO, PX4_SUB_RTL),
            VehicleMode::Auto(Mode::Land) => (PX4_MAIN_AUTO, PX4_SUB_LAND),
        };
        (u32::from(main) << 16) | (u32::from(sub) << 24)
    }

    /// Human name (AVAILABLE_MODES mode_name, STATUSTEXT).
    pub fn name(self) -> &'static str {
        match self {
            VehicleMode::Manual => "Manual",
            VehicleMode::Takeoff => "Takeoff",
            VehicleMode::Auto(Mode::Hold) => "Hold",
            VehicleMode::Auto(Mode::Auto) => "Mission",
            VehicleMode::Auto(Mode::Guided) => "Guided",
            VehicleMode::Auto(Mode::Return) => "Return",
            VehicleMode::Auto(Mode::Land) => "Land",
        }
    }

    /// MAV_STANDARD_MODE number (0 = not a standard mode).
    pub fn standard_mode(self) -> u8 {
        match self {
            VehicleMode::Manual => 0,
            VehicleMode::Takeoff => 8, // MAV_STANDARD_MODE_TAKEOFF
            VehicleMode::Auto(Mode::Hold) => 1, // MAV_STANDARD_MODE_POSITION_HOLD
            VehicleMode::Auto(Mode::Auto) => 6, // MAV_STANDARD_MODE_MISSION
            VehicleMode::Auto(Mode::Guided) => 0, // not a standard mode
            VehicleMode::Auto(Mode::Return) => 5, // MAV_STANDARD_MODE_SAFE_RECOVERY
            VehicleMode::Auto(Mode::Land) => 7, // MAV_STANDARD_MODE_LAND
        }
    }

    /// The mode a MAV_STANDARD_MODE number asks for (MAV_CMD_DO_SET_STANDARD_MODE), if this
    /// vehicle has it.
    pub fn from_standard_mode(n: u8) -> Option<ModeRequest> {
        if n == 8 {
            return Some(ModeRequest::Takeoff);
        }
        Self::ALL
            .into_iter()
            .find(|m| n != 0 && m.standard_mode() == n)
            .map(ModeRequest::Mode)
    }
}

/// ArduPilot Blimp's mode numbers (its `custom_mode`; pymavlink's `mode_mapping_blimp`).
pub mod blimp {
    /// LAND: descend on the spot and disarm.
    pub const LAND: u32 = 0;
    /// MANUAL: sticks.
    pub const MANUAL: u32 = 1;
    /// VELOCITY: sticks command velocities (no such mode here).
    pub const VELOCITY: u32 = 2;
    /// LOITER: hold position.
    pub const LOITER: u32 = 3;
    /// RTL: return home.
    pub const RTL: u32 = 4;
    /// AUTO: fly the mission.
    pub const AUTO: u32 = 5;
    /// HOLD: stay where it is.
    pub const HOLD: u32 = 6;
}

/// Decodes an ArduPilot Blimp mode number. VELOCITY has no counterpart here (`None`); HOLD
/// and LOITER both hold the position.
pub fn from_blimp(mode: u32) -> Option<ModeRequest> {
    let m = match mode {
        blimp::LAND => VehicleMode::Auto(Mode::Land),
        blimp::MANUAL => VehicleMode::Manual,
        blimp::LOITER | blimp::HOLD => VehicleMode::Auto(Mode::Hold),
        blimp::RTL => VehicleMode::Auto(Mode::Return),
        blimp::AUTO => VehicleMode::Auto(Mode::Auto),
        _ => return None,
    };
    Some(ModeRequest::Mode(m))
}

/// Decodes a SET_MODE `custom_mode` word: a PX4 word (main mode in bits 16-23, so at least
/// 65,536) or, below that, an ArduPilot Blimp mode number.
pub fn from_set_mode(custom_mode: u32) -> Option<ModeRequest> {
    if custom_mode < 1 << 16 {
        from_blimp(custom_mode)
    } else {
        from_custom_mode(custom_mode)
    }
}

/// Decodes MAV_CMD_DO_SET_MODE's param2 (`main`) and param3 (`sub`), as sent by PX4 clients
/// (MAVSDK, QGroundControl: PX4 main and sub mode) and by ArduPilot clients (pymavlink's
/// `set_mode_apm`, MAVProxy: the Blimp mode number in param2, param3 zero). A PX4 sub mode
/// (param3 != 0) or a whole PX4 word in param2 is PX4; otherwise the two layouts agree on 1
/// (manual) and 3 (PX4 POSCTL, Blimp LOITER: both hold), and where only one of them has a mode
/// it is that one: 0 LAND, 4 RTL and 5 AUTO are Blimp's (PX4's AUTO needs a sub mode; ACRO is
/// not flown here), 6 is PX4's OFFBOARD (guided; with no setpoint it holds where it is, which
/// is also what Blimp's HOLD does). 2 (PX4 ALTCTL, Blimp VELOCITY) is neither.
pub fn from_do_set_mode(main: f32, sub: f32) -> Option<ModeRequest> {
    if !(main.is_finite() && sub.is_finite() && main >= 0.0 && sub >= 0.0) {
        return None;
    }
    if main.fract() != 0.0 || sub.fract() != 0.0 || main > u32::MAX as f32 {
        return None;
    }
    let (main, sub) = (main as u32, sub as u32);
    if main >= 1 << 16 {
        return if sub == 0 {
            from_custom_mode(main)
        } else {
            None
        };
    }
    if sub != 0 {
        return match (u8::try_from(main), u8::try_from(sub)) {
            (Ok(m), Ok(s)) => from_px4(m, s),
            _ => None,
        };
    }
    match main {
        blimp::LAND | blimp::RTL | blimp::AUTO => from_blimp(main),
        m => from_px4(m as u8, 0),
    }
}

/// Decodes PX4 main/sub modes (DO_SET_MODE param2/param3, or a custom_mode word).
pub fn from_px4(main: u8, sub: u8) -> Option<ModeRequest> {
    Some(match (main, sub) {
        (PX4_MAIN_MANUAL, _) => ModeRequest::Mode(VehicleMode::Manual),
        (PX4_MAIN_POSCTL, _) => ModeRequest::Mode(VehicleMode::Auto(Mode::Hold)),
        (PX4_MAIN_AUTO, PX4_SUB_LOITER) => ModeRequest::Mode(VehicleMode::Auto(Mode::Hold)),
        (PX4_MAIN_AUTO, PX4_SUB_MISSION) => ModeRequest::Mode(VehicleMode::Auto(Mode::Auto)),
        (PX4_MAIN_AUTO, PX4_SUB_RTL) => ModeRequest::Mode(VehicleMode::Auto(Mode::Return)),
        (PX4_MAIN_AUTO, PX4_SUB_LAND) => ModeRequest::Mode(VehicleMode::Auto(Mode::Land)),
        (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF) => ModeRequest::Takeoff,
        (PX4_MAIN_OFFBOARD, _) => ModeRequest::Mode(VehicleMode::Auto(Mode::Guided)),
        _ => return None,
    })
}

/// Decodes a `custom_mode` word.
pub fn from_custom_mode(custom_mode: u32) -> Option<ModeRequest> {
    from_px4(
        ((custom_mode >> 16) & 0xff) as u8,
        ((custom_mode >> 24) & 0xff) as u8,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_mode_round_trips_through_custom_mode() {
        for m in VehicleMode::ALL {
            let want = if m == VehicleMode::Takeoff {
                ModeRequest::Takeoff
            } else {
                ModeRequest::Mode(m)
            };
            assert_eq!(from_custom_mode(m.custom_mode()), Some(want), "{m:?}");
        }
        // MAVSDK's Mission mode: main 4, sub 4.
        assert_eq!(
            VehicleMode::Auto(Mode::Auto).custom_mode(),
            (4 << 16) | (4 << 24)
        );
        assert_eq!(from_px4(9, 9), None);
    }

    #[test]
    fn px4_clients_and_ardupilot_clients_both_get_their_modes() {
        let auto = Some(ModeRequest::Mode(VehicleMode::Auto(Mode::Auto)));
        let hold = Some(ModeRequest::Mode(VehicleMode::Auto(Mode::Hold)));
        let rtl = Some(ModeRequest::Mode(VehicleMode::Auto(Mode::Return)));
        let land = Some(ModeRequest::Mode(VehicleMode::Auto(Mode::Land)));
        let guided = Some(ModeRequest::Mode(VehicleMode::Auto(Mode::Guided)));
        // MAVSDK / QGC (PX4 main, sub).
        assert_eq!(from_do_set_mode(4.0, 4.0), auto);
        assert_eq!(from_do_set_mode(4.0, 3.0), hold);
        assert_eq!(from_do_set_mode(4.0, 5.0), rtl);
        assert_eq!(from_do_set_mode(4.0, 6.0), land);
        assert_eq!(from_do_set_mode(4.0, 2.0), Some(ModeRequest::Takeoff));
        assert_eq!(from_do_set_mode(6.0, 0.0), guided);
        assert_eq!(from_do_set_mode(3.0, 0.0), hold);
        // MAVProxy / pymavlink's set_mode_apm (Blimp numbers, param3 0).
        assert_eq!(from_do_set_mode(5.0, 0.0), auto);
        assert_eq!(from_do_set_mode(4.0, 0.0), rtl);
        assert_eq!(from_do_set_mode(0.0, 0.0), land);
        assert_eq!(
            from_do_set_mode(1.0, 0.0),
            Some(ModeRequest::Mode(VehicleMode::Manual))
        );
        assert_eq!(from_do_set_mode(2.0, 0.0), None);
        // A whole PX4 word in param2.
        let word = VehicleMode::Auto(Mode::Auto).custom_mode() as f32;
        assert_eq!(from_do_set_mode(word, 0.0), auto);
        // Nonsense.
        for (m, s) in [
            (f32::NAN, 0.0),
            (-1.0, 0.0),
            (4.5, 0.0),
            (4.0, 300.0),
            (f32::INFINITY, 0.0),
        ] {
            assert_eq!(from_do_set_mode(m, s), None, "{m} {s}");
        }
        // SET_MODE words.
        assert_eq!(from_set_mode(blimp::AUTO), auto);
        assert_eq!(from_set_mode(blimp::HOLD), hold);
        assert_eq!(from_set_mode(blimp::VELOCITY), None);
        assert_eq!(
            from_set_mode(VehicleMode::Auto(Mode::Return).custom_mode()),
            rtl
        );
        assert_eq!(from_set_mode(7), None);
    }

    #[test]
    fn standard_modes_round_trip() {
        for m in VehicleMode::ALL {
            let n = m.standard_mode();
            if n == 0 {
                continue;
            }
            let want = if m == VehicleMode::Takeoff {
                ModeRequest::Takeoff
            } else {
                ModeRequest::Mode(m)
            };
            assert_eq!(VehicleMode::from_standard_mode(n), Some(want), "{m:?}");
        }
        assert_eq!(VehicleMode::from_standard_mode(0), None);
        assert_eq!(VehicleMode::from_standard_mode(2), None); // orbit
    }
}
