//! Flight modes on the wire, in the PX4 custom-mode layout (`main << 16 | sub << 24`) so that
//! MAVSDK and QGroundControl decode them, plus the standard-mode numbers of AVAILABLE_MODES.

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
    pub const ALL: [VehicleMode; 6] = [
        VehicleMode::Manual,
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
            VehicleMode::Auto(Mode::Hold) => 1, // MAV_STANDARD_MODE_POSITION_HOLD
            VehicleMode::Auto(Mode::Auto) => 6, // MAV_STANDARD_MODE_MISSION
            VehicleMode::Auto(Mode::Guided) => 0, // not a standard mode
            VehicleMode::Auto(Mode::Return) => 5, // MAV_STANDARD_MODE_SAFE_RECOVERY
            VehicleMode::Auto(Mode::Land) => 7, // MAV_STANDARD_MODE_LAND
        }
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
            assert_eq!(
                from_custom_mode(m.custom_mode()),
                Some(ModeRequest::Mode(m)),
                "{m:?}"
            );
        }
        // MAVSDK's Mission mode: main 4, sub 4.
        assert_eq!(
            VehicleMode::Auto(Mode::Auto).custom_mode(),
            (4 << 16) | (4 << 24)
        );
        assert_eq!(from_px4(9, 9), None);
    }
}
