//! Mission-transfer tests, modelled on MAVSDK's `mavlink_mission_transfer_client_test.cpp`,
//! seen from the vehicle: a scripted GCS and a virtual clock.
#![allow(deprecated)] // the legacy MISSION_ITEM / MISSION_REQUEST are exercised on purpose

use super::*;
use crate::command::{AltitudeRef, Command, MissionItem, Position};
use crate::geo::GeoOrigin;
use MavMissionResult::*;
use mavlink::dialects::common::{
    HEARTBEAT_DATA, MISSION_CLEAR_ALL_DATA, MISSION_ITEM_DATA, MISSION_REQUEST_DATA,
    MISSION_REQUEST_LIST_DATA, MavCmd, MavFrame, PARAM_REQUEST_LIST_DATA,
};

const VEHICLE: (u8, u8) = (1, 1);
const QGC: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};
const SCRIPT: MavHeader = MavHeader {
    system_id: 254,
    component_id: 1,
    sequence: 0,
};

struct Harness {
    server: MissionServer,
    now: Duration,
}

impl Harness {
    fn new() -> Self {
        Self {
            server: MissionServer::new(VEHICLE.0, VEHICLE.1, TransferConfig::default()),
            now: Duration::from_secs(100),
        }
    }

    fn send(&mut self, from: &MavHeader, msg: MavMessage) -> bool {
        self.server.handle_message(self.now, from, &msg)
    }

    /// Everything the server wants to send, checking each is addressed to `to`.
    fn out_to(&mut self, to: &MavHeader) -> Vec<MavMessage> {
        let mut v = Vec::new();
        while let Some(o) = self.server.poll_transmit() {
            assert_eq!(
                (u32::from(o.target_system), o.target_component),
                (to.system_id, to.component_id),
                "{:?}",
                o.message
            );
            v.push(o.message);
        }
        v
    }

    fn out(&mut self) -> Vec<MavMessage> {
        self.out_to(&QGC)
    }

    fn events(&mut self) -> Vec<Event> {
        std::iter::from_fn(|| self.server.poll_event()).collect()
    }

    /// Advance the virtual clock, firing the timeout when it is due (the driver's job).
    fn advance(&mut self, d: Duration) {
        self.now += d;
        if self.server.poll_timeout().is_some_and(|t| t <= self.now) {
            self.server.handle_timeout(self.now);
        }
    }

    /// A complete, well-behaved upload; returns the ACK.
    fn upload(&mut self, from: &MavHeader, t: MissionType, items: &[RawItem]) -> MISSION_ACK_DATA {
        assert!(self.send(from, count(items.len() as u16, t)));
        loop {
            let out = self.out_to(from);
            assert_eq!(out.len(), 1, "{out:?}");
            match &out[0] {
                MavMessage::MISSION_REQUEST_INT(r) => {
                    assert_eq!(r.mission_type, t.to_mav());
                    self.send(from, item_int(&items[usize::from(r.seq)]));
                }
                MavMessage::MISSION_ACK(a) => return a.clone(),
                m => panic!("unexpected {m:?}"),
            }
        }
    }
}

fn count(n: u16, t: MissionType) -> MavMessage {
    MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: n,
        target_system: VEHICLE.0,
        target_component: VEHICLE.1,
        mission_type: t.to_mav(),
        opaque_id: 0,
    })
}

fn item_int(raw: &RawItem) -> MavMessage {
    MavMessage::MISSION_ITEM_INT(raw.to_item_int(VEHICLE.0, VEHICLE.1))
}

fn request_int(seq: u16, t: MissionType) -> MavMessage {
    MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
        seq,
        target_system: VEHICLE.0,
        target_component: VEHICLE.1,
        mission_type: t.to_mav(),
    })
}

fn request_list(t: MissionType) -> MavMessage {
    MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
        target_system: VEHICLE.0,
        target_component: VEHICLE.1,
        mission_type: t.to_mav(),
    })
}

fn gcs_ack(result: MavMissionResult, t: MissionType) -> MavMessage {
    MavMessage::MISSION_ACK(MISSION_ACK_DATA {
        target_system: VEHICLE.0,
        target_component: VEHICLE.1,
        mavtype: result,
        mission_type: t.to_mav(),
        opaque_id: 0,
    })
}

fn clear_all(mt: MavMissionType) -> MavMessage {
    MavMessage::MISSION_CLEAR_ALL(MISSION_CLEAR_ALL_DATA {
        target_system: VEHICLE.0,
        target_component: VEHICLE.1,
        mission_type: mt,
    })
}

#[allow(clippy::too_many_arguments)] // one argument per wire field reads best in the tables
fn raw(
    seq: u16,
    t: MissionType,
    frame: u8,
    command: u16,
    params: [f32; 4],
    x: i32,
    y: i32,
    z: f32,
) -> RawItem {
    RawItem {
        seq,
        frame,
        command,
        current: seq == 0,
        autocontinue: true,
        params,
        x,
        y,
        z,
        mission_type: t,
    }
}

/// The paper's square, the way QGroundControl sends it: takeoff, four frame-3 waypoints with
/// degE7, a DO_JUMP back to the first waypoint, RTL.
fn square_mission() -> Vec<RawItem> {
    let o = GeoOrigin::default();
    let mut items = vec![
        MissionItem {
            seq: 0,
            command: Command::Takeoff {
                position: Position::Current {
                    alt_m: 1.8,
                    alt: AltitudeRef::RelativeHome,
                },
            },
            autocontinue: true,
        }
        .to_raw(),
    ];
    for (i, [n, e]) in [[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]]
        .into_iter()
        .enumerate()
    {
        let (lat, lon, _) = o.to_global([n, e, 0.0]);
        items.push(raw(
            i as u16 + 1,
            MissionType::Mission,
            3,
            16,
            [0.0, 0.25, 0.0, f32::NAN],
            (lat * 1e7).round() as i32,
            (lon * 1e7).round() as i32,
            1.8,
        ));
    }
    items.push(raw(
        5,
        MissionType::Mission,
        2,
        177,
        [1.0, 1.0, 0.0, 0.0],
        0,
        0,
        0.0,
    ));
    items.push(raw(6, MissionType::Mission, 2, 20, [0.0; 4], 0, 0, 0.0));
    items
}

fn fence_plan() -> Vec<RawItem> {
    [[-1.5, -1.5], [-1.5, 1.5], [1.5, 1.5], [1.5, -1.5]]
        .iter()
        .enumerate()
        .map(|(i, [n, e])| {
            raw(
                i as u16,
                MissionType::Fence,
                1,
                5001,
                [4.0, 0.0, 0.0, 0.0],
                (n * 1e4) as i32,
                (e * 1e4) as i32,
                0.0,
            )
        })
        .chain(std::iter::once(raw(
            4,
            MissionType::Fence,
            1,
            5004,
            [0.3, 0.0, 0.0, 0.0],
            5000,
            5000,
            0.0,
        )))
        .collect()
}

fn rally_plan() -> Vec<RawItem> {
    vec![
        raw(0, MissionType::Rally, 1, 5100, [0.0; 4], 10_000, 0, -1.0),
        raw(1, MissionType::Rally, 1, 5100, [0.0; 4], -10_000, 0, -1.0),
    ]
}

fn plan_for(t: MissionType) -> Vec<RawItem> {
    match t {
        MissionType::Mission => square_mission(),
        MissionType::Fence => fence_plan(),
        MissionType::Rally => rally_plan(),
    }
}

#[test]
fn fixtures_are_valid() {
    for t in MissionType::ALL {
        let decoded = validate_plan(t, &plan_for(t)).expect("a valid fixture");
        assert_eq!(decoded.mission_type(), t, "{t:?}");
    }
}

#[test]
fn upload_each_type() {
    for t in MissionType::ALL {
        let mut h = Harness::new();
        let items = plan_for(t);
        let ack = h.upload(&QGC, t, &items);
        assert_eq!(ack.mavtype, MAV_MISSION_ACCEPTED);
        assert_eq!(ack.mission_type, t.to_mav());
        assert_ne!(ack.opaque_id, 0);
        assert_eq!(h.server.plan(t).items, items);
        assert_eq!(h.server.plan(t).opaque_id, ack.opaque_id);
        // The vehicle gets the plan decoded, as the upload was validated.
        assert_eq!(Ok(h.server.decoded(t)), validate_plan(t, &items).as_ref());
        assert_eq!(
            h.events(),
            vec![Event::PlanChanged {
                mission_type: t,
                opaque_id: ack.opaque_id
            }]
        );
        assert_eq!(h.server.poll_timeout(), None, "idle after the upload");
        for other in MissionType::ALL.into_iter().filter(|o| *o != t) {
            assert!(
                h.server.plan(other).items.is_empty(),
                "other plans untouched"
            );
            assert_eq!(h.server.decoded(other), &DecodedPlan::empty(other));
        }
    }
}

#[test]
fn download_each_type() {
    for t in MissionType::ALL {
        let mut h = Harness::new();
        let items = plan_for(t);
        h.server
            .set_plan(t, StoredPlan::new(items.clone()))
            .expect("valid");
        assert!(h.send(&QGC, request_list(t)));
        let out = h.out();
        let [MavMessage::MISSION_COUNT(c)] = out.as_slice() else {
            panic!("{out:?}")
        };
        assert_eq!(usize::from(c.count), items.len());
        assert_eq!(c.opaque_id, h.server.plan(t).opaque_id);
        assert_eq!(c.mission_type, t.to_mav());
        let mut got = Vec::new();
        for seq in 0..c.count {
            h.send(&QGC, request_int(seq, t));
            let out = h.out();
            let [MavMessage::MISSION_ITEM_INT(m)] = out.as_slice() else {
                panic!("{out:?}")
            };
            assert_eq!((m.target_system, m.target_component), (255, 190));
            got.push(RawItem::from_item_int(m));
        }
        assert_eq!(got, items);
        assert!(h.server.is_busy());
        h.send(&QGC, gcs_ack(MAV_MISSION_ACCEPTED, t));
        assert!(!h.server.is_busy());
        assert!(h.out().is_empty());
        assert!(h.events().is_empty());
    }
}

#[test]
fn legacy_mission_request_is_answered_with_item_int() {
    let mut h = Harness::new();
    h.server
        .set_plan(MissionType::Mission, StoredPlan::new(square_mission()))
        .expect("valid");
    #[allow(deprecated)] // the legacy MISSION_REQUEST, on purpose
    let req = MavMessage::MISSION_REQUEST(MISSION_REQUEST_DATA {
        seq: 2,
        target_system: 1,
        target_component: 1,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
    });
    assert!(h.send(&QGC, req));
    let out = h.out();
    let [MavMessage::MISSION_ITEM_INT(m)] = out.as_slice() else {
        panic!("{out:?}")
    };
    assert_eq!(m.seq, 2);
    assert_eq!(RawItem::from_item_int(m), square_mission()[2]);
}

#[test]
fn download_empty_plan() {
    let mut h = Harness::new();
    h.send(&QGC, request_list(MissionType::Fence));
    let out = h.out();
    let [MavMessage::MISSION_COUNT(c)] = out.as_slice() else {
        panic!("{out:?}")
    };
    assert_eq!(c.count, 0);
    assert_ne!(c.opaque_id, 0);
    assert!(!h.server.is_busy(), "nothing to track for an empty plan");
    h.send(&QGC, gcs_ack(MAV_MISSION_ACCEPTED, MissionType::Fence));
    assert!(h.out().is_empty());
}

#[test]
fn count_zero_clears() {
    let mut h = Harness::new();
    h.upload(&QGC, MissionType::Mission, &square_mission());
    h.events();
    h.send(&QGC, count(0, MissionType::Mission));
    let out = h.out();
    let [MavMessage::MISSION_ACK(a)] = out.as_slice() else {
        panic!("{out:?}")
    };
    assert_eq!(a.mavtype, MAV_MISSION_ACCEPTED);
    assert!(h.server.plan(MissionType::Mission).items.is_empty());
    assert_eq!(a.opaque_id, h.server.plan(MissionType::Mission).opaque_id);
    assert!(matches!(h.events()[..], [Event::PlanChanged { .. }]));
    assert!(!h.server.is_busy());
}

#[test]
fn clear_all_one_type_and_all_types() {
    let mut h = Harness::new();
    for t in MissionType::ALL {
        h.server
            .set_plan(t, StoredPlan::new(plan_for(t)))
            .expect("valid");
    }
    h.send(&QGC, clear_all(MavMissionType::MAV_MISSION_TYPE_FENCE));
    let out = h.out();
    assert!(matches!(&out[..], [MavMessage::MISSION_ACK(a)] if a.mavtype == MAV_MISSION_ACCEPTED));
    assert!(h.server.plan(MissionType::Fence).items.is_empty());
    assert!(!h.server.plan(MissionType::Mission).items.is_empty());
    assert_eq!(
        h.server.decoded(MissionType::Fence),
        &DecodedPlan::empty(MissionType::Fence)
    );
    h.send(&QGC, clear_all(MavMissionType::MAV_MISSION_TYPE_ALL));
    let out = h.out();
    assert!(matches!(&out[..], [MavMessage::MISSION_ACK(a)]
        if a.mavtype == MAV_MISSION_ACCEPTED && a.mission_type == MavMissionType::MAV_MISSION_TYPE_ALL));
    for t in MissionType::ALL {
        assert!(h.server.plan(t).items.is_empty());
        assert_eq!(h.server.decoded(t), &DecodedPlan::empty(t));
    }
    assert_eq!(h.events().len(), 4);
}

#[test]
fn resends_request_on_timeout() {
    let mut h = Harness::new();
    let items = square_mission();
    h.send(&QGC, count(items.len() as u16, MissionType::Mission));
    assert!(matches!(&h.out()[..], [MavMessage::MISSION_REQUEST_INT(r)] if r.seq == 0));
    assert_eq!(
        h.server.poll_timeout(),
        Some(h.now + Duration::from_millis(250))
    );
    h.advance(Duration::from_millis(249));
    assert!(h.out().is_empty(), "not yet");
    h.advance(Duration::from_millis(1));
    assert!(matches!(&h.out()[..], [MavMessage::MISSION_REQUEST_INT(r)] if r.seq == 0));
    // Item 0 arrives; item 1's request is lost; the vehicle asks again.
    h.send(&QGC, item_int(&items[0]));
    assert!(matches!(&h.out()[..], [MavMessage::MISSION_REQUEST_INT(r)] if r.seq == 1));
    h.advance(Duration::from_millis(250));
    assert!(matches!(&h.out()[..], [MavMessage::MISSION_REQUEST_INT(r)] if r.seq == 1));
    for it in &items[1..] {
        h.send(&QGC, item_int(it));
    }
    let out = h.out();
    assert!(
        matches!(out.last(), Some(MavMessage::MISSION_ACK(a)) if a.mavtype == MAV_MISSION_ACCEPTED)
    );
    assert_eq!(h.server.plan(MissionType::Mission).items, items);
}

#[test]
fn gives_up_after_max_retries() {
    let mut h = Harness::new();
    h.server
        .set_plan(MissionType::Mission, StoredPlan::new(square_mission()))
        .expect("valid");
    let old = h.server.plan(MissionType::Mission).clone();
    h.send(&QGC, count(3, MissionType::Mission));
    h.out();
    let mut requests = 0;
    for _ in 0..20 {
        h.advance(Duration::from_millis(250));
        for m in h.out() {
            match m {
                MavMessage::MISSION_REQUEST_INT(r) => {
                    assert_eq!(r.seq, 0);
                    requests += 1;
                }
                MavMessage::MISSION_ACK(a) => {
                    assert_eq!(a.mavtype, MAV_MISSION_ERROR);
                    assert_eq!(requests, 5, "exactly max_retries resends first");
                    assert_eq!(
                        h.events(),
                        vec![Event::TransferFailed {
                            mission_type: MissionType::Mission,
                            direction: Direction::Upload,
                            reason: TransferFailure::TimedOut
                        }]
                    );
                    assert_eq!(h.server.poll_timeout(), None);
                    assert_eq!(h.server.plan(MissionType::Mission), &old);
                    return;
                }
                m => panic!("{m:?}"),
            }
        }
    }
    panic!("never gave up");
}

#[test]
fn gcs_cancel_ends_upload_and_keeps_old_plan() {
    let mut h = Harness::new();
    let items = square_mission();
    h.server
        .set_plan(MissionType::Mission, StoredPlan::new(items.clone()))
        .expect("valid");
    h.send(&QGC, count(2, MissionType::Mission));
    h.send(
        &QGC,
        item_int(&raw(0, MissionType::Mission, 1, 16, [0.0; 4], 0, 0, -1.0)),
    );
    h.out();
    h.send(
        &QGC,
        gcs_ack(MAV_MISSION_OPERATION_CANCELLED, MissionType::Mission),
    );
    assert!(h.out().is_empty(), "no reply to a cancel");
    assert!(!h.server.is_busy());
    assert_eq!(
        h.events(),
        vec![Event::TransferFailed {
            mission_type: MissionType::Mission,
            direction: Direction::Upload,
            reason: TransferFailure::CancelledByGcs {
                result: MAV_MISSION_OPERATION_CANCELLED
            }
        }]
    );
    // A late item is ignored.
    h.send(
        &QGC,
        item_int(&raw(1, MissionType::Mission, 1, 16, [0.0; 4], 0, 0, -1.0)),
    );
    assert!(h.out().is_empty());
    assert_eq!(h.server.plan(MissionType::Mission).items, items);
}

#[test]
fn gcs_cancel_ends_download() {
    let mut h = Harness::new();
    h.server
        .set_plan(MissionType::Rally, StoredPlan::new(rally_plan()))
        .expect("valid");
    h.send(&QGC, request_list(MissionType::Rally));
    h.send(
        &QGC,
        gcs_ack(MAV_MISSION_OPERATION_CANCELLED, MissionType::Rally),
    );
    assert!(!h.server.is_busy());
    assert!(matches!(
        h.events()[..],
        [Event::TransferFailed {
            direction: Direction::Download,
            reason: TransferFailure::CancelledByGcs { .. },
            ..
        }]
    ));
}

#[test]
fn early_accepted_ack_is_ignored() {
    let mut h = Harness::new();
    let items = rally_plan();
    h.send(&QGC, count(2, MissionType::Rally));
    h.send(&QGC, gcs_ack(MAV_MISSION_ACCEPTED, MissionType::Rally));
    assert!(
        h.server.is_busy(),
        "an ACCEPTED from the GCS does not end an upload"
    );
    h.send(&QGC, item_int(&items[0]));
    h.send(&QGC, item_int(&items[1]));
    let out = h.out();
    assert!(
        matches!(out.last(), Some(MavMessage::MISSION_ACK(a)) if a.mavtype == MAV_MISSION_ACCEPTED)
    );
}

#[test]
fn duplicate_item_re_requests_the_expected_one() {
    let mut h = Harness::new();
    let items = square_mission();
    h.send(&QGC, count(items.len() as u16, MissionType::Mission));
    h.send(&QGC, item_int(&items[0]));
    h.out();
    h.send(&QGC, item_int(&items[0]));
    assert!(matches!(&h.out()[..], [MavMessage::MISSION_REQUEST_INT(r)] if r.seq == 1));
    for it in &items[1..] {
        h.send(&QGC, item_int(it));
        h.send(&QGC, item_int(it)); // every item twice
    }
    assert_eq!(
        h.server.plan(MissionType::Mission).items,
        items,
        "no duplicates stored"
    );
    let out = h.out();
    let acks = out
        .iter()
        .filter(|m| matches!(m, MavMessage::MISSION_ACK(_)))
        .count();
    assert_eq!(acks, 2, "the duplicate of the last item gets the ACK again");
}

#[test]
fn out_of_order_item_is_dropped() {
    let mut h = Harness::new();
    let items = square_mission();
    h.send(&QGC, count(items.len() as u16, MissionType::Mission));
    h.out();
    h.send(&QGC, item_int(&items[2]));
    assert!(matches!(&h.out()[..], [MavMessage::MISSION_REQUEST_INT(r)] if r.seq == 0));
    let ack = h.upload(&QGC, MissionType::Mission, &items);
    assert_eq!(ack.mavtype, MAV_MISSION_ACCEPTED);
    assert_eq!(h.server.plan(MissionType::Mission).items, items);
}

#[test]
fn unrelated_messages_mid_transfer() {
    let mut h = Harness::new();
    let items = fence_plan();
    h.send(&QGC, count(items.len() as u16, MissionType::Fence));
    h.out();
    let noise = [
        MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
        MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        }),
        // Mission traffic for another vehicle.
        MavMessage::MISSION_ITEM_INT(items[0].to_item_int(2, 1)),
        MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: 1,
            target_component: 2,
            ..Default::default()
        }),
    ];
    for (i, it) in items.iter().enumerate() {
        for n in &noise {
            assert!(!h.send(&QGC, n.clone()), "{n:?}");
        }
        h.send(&QGC, item_int(it));
        let out = h.out();
        if i + 1 < items.len() {
            assert!(
                matches!(&out[..], [MavMessage::MISSION_REQUEST_INT(r)] if usize::from(r.seq) == i + 1)
            );
        } else {
            assert!(
                matches!(&out[..], [MavMessage::MISSION_ACK(a)] if a.mavtype == MAV_MISSION_ACCEPTED)
            );
        }
    }
}

#[test]
fn broadcast_target_is_accepted() {
    let mut h = Harness::new();
    let msg = MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
        target_system: 0,
        target_component: 0,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
    });
    assert!(h.send(&QGC, msg));
    assert_eq!(h.out().len(), 1);
}

#[test]
fn wrong_mission_type_item_is_ignored() {
    let mut h = Harness::new();
    let items = rally_plan();
    h.send(&QGC, count(2, MissionType::Rally));
    h.out();
    let mut wrong = items[0];
    wrong.mission_type = MissionType::Fence;
    assert!(h.send(&QGC, item_int(&wrong)));
    assert!(h.out().is_empty());
    assert!(h.server.is_busy());
    let ack = h.upload(&QGC, MissionType::Rally, &items);
    assert_eq!(ack.mavtype, MAV_MISSION_ACCEPTED);
    assert!(h.server.plan(MissionType::Fence).items.is_empty());
}

#[test]
fn mission_type_all_is_refused_for_transfers() {
    let mut h = Harness::new();
    let msg = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: 1,
        target_system: 1,
        target_component: 1,
        mission_type: MavMissionType::MAV_MISSION_TYPE_ALL,
        opaque_id: 0,
    });
    h.send(&QGC, msg);
    assert!(
        matches!(&h.out()[..], [MavMessage::MISSION_ACK(a)] if a.mavtype == MAV_MISSION_UNSUPPORTED)
    );
    assert!(!h.server.is_busy());
}

#[test]
fn another_gcs_is_denied_while_busy() {
    let mut h = Harness::new();
    let items = square_mission();
    h.send(&QGC, count(items.len() as u16, MissionType::Mission));
    h.out();
    h.send(&SCRIPT, count(1, MissionType::Mission));
    assert!(
        matches!(&h.out_to(&SCRIPT)[..], [MavMessage::MISSION_ACK(a)] if a.mavtype == MAV_MISSION_DENIED)
    );
    h.send(&SCRIPT, clear_all(MavMissionType::MAV_MISSION_TYPE_MISSION));
    assert!(
        matches!(&h.out_to(&SCRIPT)[..], [MavMessage::MISSION_ACK(a)] if a.mavtype == MAV_MISSION_DENIED)
    );
    // Its items are not mixed into ours.
    h.send(
        &SCRIPT,
        item_int(&raw(0, MissionType::Mission, 1, 16, [0.0; 4], 0, 0, -1.0)),
    );
    assert!(h.out_to(&SCRIPT).is_empty());
    // It may still read the stored (old) plan.
    h.send(&SCRIPT, request_list(MissionType::Mission));
    assert!(matches!(&h.out_to(&SCRIPT)[..], [MavMessage::MISSION_COUNT(c)] if c.count == 0));
    for it in &items {
        h.send(&QGC, item_int(it));
    }
    assert!(
        matches!(h.out().last(), Some(MavMessage::MISSION_ACK(a)) if a.mavtype == MAV_MISSION_ACCEPTED)
    );
    assert_eq!(h.server.plan(MissionType::Mission).items, items);
}

#[test]
fn new_count_from_same_gcs_restarts() {
    let mut h = Harness::new();
    let items = rally_plan();
    h.send(&QGC, count(5, MissionType::Mission));
    h.send(&QGC, item_int(&square_mission()[0]));
    h.out();
    h.send(&QGC, count(2, MissionType::Rally));
    assert!(matches!(&h.out()[..], [MavMessage::MISSION_REQUEST_INT(r)]
        if r.seq == 0 && r.mission_type == MavMissionType::MAV_MISSION_TYPE_RALLY));
    assert!(matches!(
        h.events()[..],
        [Event::TransferFailed {
            reason: TransferFailure::Superseded,
            ..
        }]
    ));
    let ack = h.upload(&QGC, MissionType::Rally, &items);
    assert_eq!(ack.mavtype, MAV_MISSION_ACCEPTED);
    assert!(h.server.plan(MissionType::Mission).items.is_empty());
}

#[test]
fn nack_for_bad_frame_command_and_param_keeps_old_plan() {
    let bad_items = [
        (
            raw(1, MissionType::Mission, 8, 16, [0.0; 4], 0, 0, -1.0),
            MAV_MISSION_UNSUPPORTED_FRAME,
        ),
        (
            raw(1, MissionType::Mission, 1, 31, [0.0; 4], 0, 0, -1.0),
            MAV_MISSION_UNSUPPORTED,
        ),
        (
            raw(
                1,
                MissionType::Mission,
                1,
                16,
                [-2.0, 0.0, 0.0, 0.0],
                0,
                0,
                -1.0,
            ),
            MAV_MISSION_INVALID_PARAM1,
        ),
        (
            raw(1, MissionType::Mission, 1, 16, [0.0; 4], 0, 0, f32::NAN),
            MAV_MISSION_INVALID_PARAM7,
        ),
    ];
    for (bad, want) in bad_items {
        let mut h = Harness::new();
        h.server
            .set_plan(MissionType::Mission, StoredPlan::new(square_mission()))
            .expect("valid");
        let old = h.server.plan(MissionType::Mission).clone();
        let mut items = square_mission();
        items.truncate(3);
        items[1] = bad;
        let ack = h.upload(&QGC, MissionType::Mission, &items);
        assert_eq!(ack.mavtype, want, "{bad:?}");
        assert_eq!(h.server.plan(MissionType::Mission), &old);
        assert_eq!(
            h.events(),
            vec![Event::TransferFailed {
                mission_type: MissionType::Mission,
                direction: Direction::Upload,
                reason: TransferFailure::Rejected {
                    seq: Some(1),
                    result: want
                }
            }]
        );
        assert!(!h.server.is_busy());
        // The rest of the upload is ignored.
        h.send(&QGC, item_int(&items[2]));
        assert!(h.out().is_empty());
    }
}

#[test]
fn plan_level_error_after_last_item_keeps_old_plan() {
    let mut h = Harness::new();
    h.server
        .set_plan(MissionType::Mission, StoredPlan::new(square_mission()))
        .expect("valid");
    let old = h.server.plan(MissionType::Mission).clone();
    let mut items = square_mission();
    items[5].params[0] = 40.0; // DO_JUMP past the end
    let ack = h.upload(&QGC, MissionType::Mission, &items);
    assert_eq!(ack.mavtype, MAV_MISSION_INVALID_PARAM1);
    assert_eq!(h.server.plan(MissionType::Mission), &old);
    // A fence polygon that is cut short is caught the same way.
    let mut fence = fence_plan();
    fence.remove(3);
    for (i, it) in fence.iter_mut().enumerate() {
        it.seq = i as u16;
    }
    let ack = h.upload(&QGC, MissionType::Fence, &fence);
    assert_eq!(ack.mavtype, MAV_MISSION_INVALID_PARAM1);
    assert!(h.server.plan(MissionType::Fence).items.is_empty());
}

#[test]
fn too_many_items_is_no_space() {
    let mut h = Harness::new();
    h.send(&QGC, count(1001, MissionType::Mission));
    assert!(
        matches!(&h.out()[..], [MavMessage::MISSION_ACK(a)] if a.mavtype == MAV_MISSION_NO_SPACE)
    );
    assert!(!h.server.is_busy());
    h.send(&QGC, count(1000, MissionType::Mission));
    assert!(matches!(&h.out()[..], [MavMessage::MISSION_REQUEST_INT(_)]));
}

#[test]
#[allow(deprecated)] // the legacy MISSION_ITEM upload, on purpose
fn legacy_float_items_upload() {
    let mut h = Harness::new();
    let o = GeoOrigin::default();
    let (lat, lon, _) = o.to_global([1.0, -1.0, 0.0]);
    h.send(&SCRIPT, count(2, MissionType::Mission));
    h.out_to(&SCRIPT);
    let item = |seq: u16, frame: MavFrame, x: f32, y: f32, z: f32| {
        MavMessage::MISSION_ITEM(MISSION_ITEM_DATA {
            param4: f32::NAN,
            x,
            y,
            z,
            seq,
            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
            target_system: 1,
            target_component: 1,
            frame,
            current: u8::from(seq == 0),
            autocontinue: 1,
            ..Default::default()
        })
    };
    h.send(
        &SCRIPT,
        item(
            0,
            MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            lat as f32,
            lon as f32,
            1.8,
        ),
    );
    h.send(
        &SCRIPT,
        item(1, MavFrame::MAV_FRAME_LOCAL_NED, 0.5, -0.25, -1.0),
    );
    let out = h.out_to(&SCRIPT);
    assert!(
        matches!(out.last(), Some(MavMessage::MISSION_ACK(a)) if a.mavtype == MAV_MISSION_ACCEPTED)
    );
    let stored = &h.server.plan(MissionType::Mission).items;
    assert!(
        (f64::from(stored[0].x) - lat * 1e7).abs() < 100.0,
        "degE7 after conversion"
    );
    assert!((f64::from(stored[0].y) - lon * 1e7).abs() < 100.0);
    assert_eq!(
        (stored[1].x, stored[1].y, stored[1].z),
        (5_000, -2_500, -1.0)
    );
}

#[test]
fn download_request_out_of_range() {
    let mut h = Harness::new();
    h.server
        .set_plan(MissionType::Rally, StoredPlan::new(rally_plan()))
        .expect("valid");
    h.send(&QGC, request_list(MissionType::Rally));
    h.out();
    h.send(&QGC, request_int(2, MissionType::Rally));
    assert!(
        matches!(&h.out()[..], [MavMessage::MISSION_ACK(a)] if a.mavtype == MAV_MISSION_INVALID_SEQUENCE)
    );
    assert!(!h.server.is_busy());
    assert!(matches!(
        h.events()[..],
        [Event::TransferFailed {
            direction: Direction::Download,
            ..
        }]
    ));
}

#[test]
fn download_resends_count_then_times_out() {
    let mut h = Harness::new();
    h.server
        .set_plan(MissionType::Mission, StoredPlan::new(square_mission()))
        .expect("valid");
    h.send(&QGC, request_list(MissionType::Mission));
    assert_eq!(h.out().len(), 1);
    let mut counts = 0;
    for _ in 0..10 {
        h.advance(Duration::from_millis(1500));
        counts += h
            .out()
            .iter()
            .filter(|m| matches!(m, MavMessage::MISSION_COUNT(_)))
            .count();
    }
    assert_eq!(counts, 5);
    assert!(!h.server.is_busy());
    assert!(matches!(
        h.events()[..],
        [Event::TransferFailed {
            direction: Direction::Download,
            reason: TransferFailure::TimedOut,
            ..
        }]
    ));
}

#[test]
fn download_without_final_ack_ends_quietly() {
    let mut h = Harness::new();
    h.server
        .set_plan(MissionType::Rally, StoredPlan::new(rally_plan()))
        .expect("valid");
    h.send(&QGC, request_list(MissionType::Rally));
    h.send(&QGC, request_int(0, MissionType::Rally));
    h.send(&QGC, request_int(1, MissionType::Rally));
    assert_eq!(h.out().len(), 3);
    h.advance(Duration::from_millis(1500));
    assert!(!h.server.is_busy());
    assert!(h.out().is_empty());
    assert!(h.events().is_empty());
}

#[test]
fn download_item_resent_on_timeout() {
    let mut h = Harness::new();
    h.server
        .set_plan(MissionType::Mission, StoredPlan::new(square_mission()))
        .expect("valid");
    h.send(&QGC, request_list(MissionType::Mission));
    h.send(&QGC, request_int(0, MissionType::Mission));
    h.out();
    h.advance(Duration::from_millis(1500));
    assert!(matches!(&h.out()[..], [MavMessage::MISSION_ITEM_INT(m)] if m.seq == 0));
}

#[test]
fn lost_final_ack_is_resent() {
    let mut h = Harness::new();
    let items = rally_plan();
    let ack = h.upload(&QGC, MissionType::Rally, &items);
    h.send(&QGC, item_int(&items[1]));
    let out = h.out();
    assert!(matches!(&out[..], [MavMessage::MISSION_ACK(a)]
        if a.mavtype == MAV_MISSION_ACCEPTED && a.opaque_id == ack.opaque_id));
    assert_eq!(h.events().len(), 1, "the plan changed once");
}

#[test]
fn opaque_ids_follow_content() {
    let a = StoredPlan::new(square_mission());
    let b = StoredPlan::new(square_mission());
    let mut other = square_mission();
    other[1].z = 1.7;
    let c = StoredPlan::new(other);
    assert_eq!(a.opaque_id, b.opaque_id);
    assert_ne!(a.opaque_id, c.opaque_id);
    assert_ne!(StoredPlan::default().opaque_id, 0);
}

#[test]
fn set_plan_validates() {
    let mut h = Harness::new();
    let mut items = square_mission();
    items[3].seq = 9;
    assert_eq!(
        h.server
            .set_plan(MissionType::Mission, StoredPlan::new(items)),
        Err((9, MAV_MISSION_INVALID_SEQUENCE))
    );
    assert_eq!(
        h.server
            .set_plan(MissionType::Fence, StoredPlan::new(square_mission())),
        Err((0, MAV_MISSION_INVALID))
    );
    // A stale id from disk is replaced by the content's id.
    let plan = StoredPlan {
        items: rally_plan(),
        opaque_id: 7,
    };
    h.server.set_plan(MissionType::Rally, plan).expect("valid");
    assert_eq!(
        h.server.plan(MissionType::Rally).opaque_id,
        plan_id(&rally_plan())
    );
    assert!(h.events().is_empty());
}

#[test]
fn stored_plan_serde_round_trip() {
    let plan = StoredPlan::new(square_mission());
    let json = serde_json::to_string(&plan).expect("serializes");
    let back: StoredPlan = serde_json::from_str(&json).expect("deserializes");
    assert_eq!(back, plan);
}
