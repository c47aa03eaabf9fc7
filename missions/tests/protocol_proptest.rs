//! Property test: random sequences of mission-protocol messages from two GCSs, with a virtual
//! clock, never panic, and every stored plan is always either the one before or a complete,
//! validated new one announced by an event.
#![allow(deprecated)] // legacy MISSION_ITEM is part of the alphabet on purpose

use std::time::Duration;

use mavlink::MavHeader;
use mavlink::dialects::common::{
    HEARTBEAT_DATA, MISSION_ACK_DATA, MISSION_CLEAR_ALL_DATA, MISSION_COUNT_DATA,
    MISSION_ITEM_DATA, MISSION_REQUEST_INT_DATA, MISSION_REQUEST_LIST_DATA, MavMessage,
    MavMissionResult, MavMissionType,
};
use missions::{
    Event, MissionServer, MissionType, RawItem, TransferConfig, mav_cmd, mav_frame, plan_id,
    validate_plan,
};
use proptest::prelude::*;

const GCS: [MavHeader; 2] = [
    MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    },
    MavHeader {
        system_id: 254,
        component_id: 1,
        sequence: 0,
    },
];

#[derive(Clone, Debug)]
enum Op {
    Count {
        gcs: usize,
        t: u8,
        n: u16,
    },
    Item {
        gcs: usize,
        t: u8,
        seq: u16,
        kind: u8,
        legacy: bool,
    },
    /// Answer the last request this GCS received, with a valid item of the requested type.
    Respond {
        gcs: usize,
        kind: u8,
    },
    Request {
        gcs: usize,
        t: u8,
        seq: u16,
    },
    RequestList {
        gcs: usize,
        t: u8,
    },
    Ack {
        gcs: usize,
        t: u8,
        result: u8,
    },
    ClearAll {
        gcs: usize,
        t: u8,
    },
    Advance {
        ms: u64,
    },
    Noise {
        gcs: usize,
    },
    WrongTarget {
        gcs: usize,
        n: u16,
    },
}

fn op() -> impl Strategy<Value = Op> {
    let gcs = 0..2usize;
    let t = 0..4u8; // 3 = MAV_MISSION_TYPE_ALL
    prop_oneof![
        1 => (gcs.clone(), t.clone(), 0..6u16).prop_map(|(gcs, t, n)| Op::Count { gcs, t, n }),
        1 => (gcs.clone(), t.clone(), 0..7u16, 0..8u8, any::<bool>())
            .prop_map(|(gcs, t, seq, kind, legacy)| Op::Item { gcs, t, seq, kind, legacy }),
        4 => (gcs.clone(), 0..8u8).prop_map(|(gcs, kind)| Op::Respond { gcs, kind }),
        1 => (gcs.clone(), t.clone(), 0..7u16).prop_map(|(gcs, t, seq)| Op::Request { gcs, t, seq }),
        1 => (gcs.clone(), t.clone()).prop_map(|(gcs, t)| Op::RequestList { gcs, t }),
        1 => (gcs.clone(), t.clone(), 0..16u8).prop_map(|(gcs, t, result)| Op::Ack { gcs, t, result }),
        1 => (gcs.clone(), t.clone()).prop_map(|(gcs, t)| Op::ClearAll { gcs, t }),
        1 => (0..2000u64).prop_map(|ms| Op::Advance { ms }),
        1 => gcs.clone().prop_map(|gcs| Op::Noise { gcs }),
        1 => (gcs, 0..6u16).prop_map(|(gcs, n)| Op::WrongTarget { gcs, n }),
    ]
}

fn mav_type(t: u8) -> MavMissionType {
    match t {
        0 => MavMissionType::MAV_MISSION_TYPE_MISSION,
        1 => MavMissionType::MAV_MISSION_TYPE_FENCE,
        2 => MavMissionType::MAV_MISSION_TYPE_RALLY,
        _ => MavMissionType::MAV_MISSION_TYPE_ALL,
    }
}

fn result(r: u8) -> MavMissionResult {
    use MavMissionResult::*;
    [
        MAV_MISSION_ACCEPTED,
        MAV_MISSION_ERROR,
        MAV_MISSION_UNSUPPORTED_FRAME,
        MAV_MISSION_UNSUPPORTED,
        MAV_MISSION_NO_SPACE,
        MAV_MISSION_INVALID,
        MAV_MISSION_INVALID_PARAM1,
        MAV_MISSION_INVALID_PARAM2,
        MAV_MISSION_INVALID_PARAM3,
        MAV_MISSION_INVALID_PARAM4,
        MAV_MISSION_INVALID_PARAM5_X,
        MAV_MISSION_INVALID_PARAM6_Y,
        MAV_MISSION_INVALID_PARAM7,
        MAV_MISSION_INVALID_SEQUENCE,
        MAV_MISSION_DENIED,
        MAV_MISSION_OPERATION_CANCELLED,
    ][usize::from(r % 16)]
}

/// An item of (nominal) type `t`; `kind` picks a variant, some of them invalid on their own or
/// in combination (DO_JUMP targets, fence polygon runs).
fn item(t: u8, seq: u16, kind: u8) -> RawItem {
    let mission_type = match t {
        1 => MissionType::Fence,
        2 => MissionType::Rally,
        _ => MissionType::Mission,
    };
    let base = RawItem {
        seq,
        frame: 1,
        command: 16,
        current: seq == 0,
        autocontinue: true,
        params: [0.0; 4],
        x: i32::from(kind) * 1000,
        y: -i32::from(seq) * 1000,
        z: -1.5,
        mission_type,
    };
    match (mission_type, kind) {
        (_, 7) => RawItem { frame: 42, ..base }, // unsupported frame
        (_, 6) => RawItem {
            command: 183,
            ..base
        }, // unsupported command
        (MissionType::Mission, 0..=2) => base,
        (MissionType::Mission, 3) => RawItem {
            frame: 2,
            command: 177,
            params: [f32::from(kind), 1.0, 0.0, 0.0],
            ..base
        },
        (MissionType::Mission, 4) => RawItem {
            frame: 3,
            x: 337_771_000,
            y: -843_980_000,
            ..base
        },
        (MissionType::Mission, _) => RawItem {
            params: [-1.0, 0.0, 0.0, 0.0],
            ..base
        },
        (MissionType::Fence, 0..=2) => RawItem {
            command: 5003,
            params: [2.0, 0.0, 0.0, 0.0],
            ..base
        },
        (MissionType::Fence, 3 | 4) => RawItem {
            command: 5001,
            params: [3.0, 0.0, 0.0, 0.0],
            ..base
        },
        (MissionType::Fence, _) => RawItem {
            command: 5004,
            params: [-2.0, 0.0, 0.0, 0.0],
            ..base
        },
        (MissionType::Rally, 0..=4) => RawItem {
            command: 5100,
            ..base
        },
        (MissionType::Rally, _) => RawItem {
            command: 5100,
            z: f32::NAN,
            ..base
        },
    }
}

fn to_msg(raw: &RawItem, legacy: bool, mt: MavMissionType) -> MavMessage {
    let mut m = raw.to_item_int(1, 1);
    m.mission_type = mt;
    if legacy {
        let scale = match raw.frame {
            0 | 3 | 5 | 6 | 10 | 11 => 1e-7,
            2 => 1.0,
            _ => 1e-4,
        };
        MavMessage::MISSION_ITEM(MISSION_ITEM_DATA {
            param1: m.param1,
            param2: m.param2,
            param3: m.param3,
            param4: m.param4,
            x: (f64::from(m.x) * scale) as f32,
            y: (f64::from(m.y) * scale) as f32,
            z: m.z,
            seq: m.seq,
            command: m.command,
            target_system: 1,
            target_component: 1,
            frame: m.frame,
            current: m.current,
            autocontinue: m.autocontinue,
            mission_type: mt,
        })
    } else {
        MavMessage::MISSION_ITEM_INT(m)
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn random_traffic_keeps_plans_valid(ops in prop::collection::vec(op(), 1..80)) {
        let config = TransferConfig { max_items: 5, ..TransferConfig::default() };
        let mut server = MissionServer::new(1, 1, config);
        let mut now = Duration::from_secs(1);
        let mut last_request: [Option<(u16, MavMissionType)>; 2] = [None, None];
        for op in ops {
            let _ = &op;
            let before: Vec<_> = MissionType::ALL.iter().map(|t| server.plan(*t).clone()).collect();
            match op {
                Op::Count { gcs, t, n } => {
                    let m = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                        count: n, target_system: 1, target_component: 1,
                        mission_type: mav_type(t), opaque_id: 0,
                    });
                    prop_assert!(server.handle_message(now, &GCS[gcs], &m));
                }
                Op::Item { gcs, t, seq, kind, legacy } => {
                    let m = to_msg(&item(t, seq, kind), legacy, mav_type(t));
                    prop_assert!(server.handle_message(now, &GCS[gcs], &m));
                }
                Op::Respond { gcs, kind } => {
                    if let Some((seq, mt)) = last_request[gcs] {
                        let t = mt as u8;
                        let m = to_msg(&item(t, seq, kind % 6), false, mt);
                        server.handle_message(now, &GCS[gcs], &m);
                    }
                }
                Op::Request { gcs, t, seq } => {
                    let m = MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                        seq, target_system: 1, target_component: 1, mission_type: mav_type(t),
                    });
                    prop_assert!(server.handle_message(now, &GCS[gcs], &m));
                }
                Op::RequestList { gcs, t } => {
                    let m = MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
                        target_system: 1, target_component: 1, mission_type: mav_type(t),
                    });
                    prop_assert!(server.handle_message(now, &GCS[gcs], &m));
                }
                Op::Ack { gcs, t, result: r } => {
                    let m = MavMessage::MISSION_ACK(MISSION_ACK_DATA {
                        target_system: 1, target_component: 1, mavtype: result(r),
                        mission_type: mav_type(t), opaque_id: 0,
                    });
                    prop_assert!(server.handle_message(now, &GCS[gcs], &m));
                }
                Op::ClearAll { gcs, t } => {
                    let m = MavMessage::MISSION_CLEAR_ALL(MISSION_CLEAR_ALL_DATA {
                        target_system: 1, target_component: 1, mission_type: mav_type(t),
                    });
                    prop_assert!(server.handle_message(now, &GCS[gcs], &m));
                }
                Op::Advance { ms } => {
                    now += Duration::from_millis(ms);
                    while let Some(deadline) = server.poll_timeout() {
                        if deadline > now {
                            break;
                        }
                        server.handle_timeout(now);
                    }
                }
                Op::Noise { gcs } => {
                    let m = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
                    prop_assert!(!server.handle_message(now, &GCS[gcs], &m));
                }
                Op::WrongTarget { gcs, n } => {
                    let m = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                        count: n, target_system: 7, target_component: 1,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION, opaque_id: 0,
                    });
                    prop_assert!(!server.handle_message(now, &GCS[gcs], &m));
                }
            }

            let events: Vec<Event> = std::iter::from_fn(|| server.poll_event()).collect();
            while let Some(out) = server.poll_transmit() {
                let to = GCS.iter().position(|g| {
                    (u32::from(out.target_system), out.target_component) == (g.system_id, g.component_id)
                });
                prop_assert!(to.is_some(), "sent to a stranger: {:?}", out);
                if let (Some(i), MavMessage::MISSION_REQUEST_INT(r)) = (to, &out.message) {
                    last_request[i] = Some((r.seq, r.mission_type));
                }
                if let MavMessage::MISSION_ITEM_INT(m) = &out.message {
                    // Items are always served from a stored, valid plan.
                    prop_assert!(mav_cmd(m.command as u16).is_some() && mav_frame(m.frame as u8).is_some());
                }
            }
            if let Some(deadline) = server.poll_timeout() {
                prop_assert!(deadline > now, "a deadline in the past was never fired");
            }

            for (i, t) in MissionType::ALL.into_iter().enumerate() {
                let plan = server.plan(t);
                prop_assert!(plan.items.len() <= 5);
                // The decoded plan handed to the vehicle is the stored one, decoded.
                let decoded = validate_plan(t, &plan.items);
                prop_assert_eq!(decoded.as_ref(), Ok(server.decoded(t)));
                prop_assert_eq!(plan.opaque_id, plan_id(&plan.items));
                prop_assert_ne!(plan.opaque_id, 0);
                if *plan != before[i] {
                    let announced = events.iter().any(|e| matches!(e,
                        Event::PlanChanged { mission_type, opaque_id }
                            if *mission_type == t && *opaque_id == plan.opaque_id));
                    prop_assert!(announced, "plan {:?} changed without an event", t);
                }
            }
        }
    }
}
