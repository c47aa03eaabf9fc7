//! A GCS and the vehicle in one process over a seeded lossy link (after MAVSDK's
//! `mission_transfer_lossy`): uploads and downloads either complete exactly or leave the old
//! plan, and with 15 % loss each way nearly all complete thanks to the retries.

use std::collections::VecDeque;
use std::time::Duration;

use mavlink::MavHeader;
use mavlink::dialects::common::{
    MISSION_ACK_DATA, MISSION_COUNT_DATA, MISSION_REQUEST_INT_DATA, MISSION_REQUEST_LIST_DATA,
    MavMessage, MavMissionResult,
};
use missions::{MissionServer, MissionType, RawItem, StoredPlan, TransferConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};
const STEP: Duration = Duration::from_millis(10);
const LOSS: f64 = 0.15;

fn waypoints(n: u16, z: f32) -> Vec<RawItem> {
    (0..n)
        .map(|seq| RawItem {
            seq,
            frame: 1,
            command: 16,
            current: seq == 0,
            autocontinue: true,
            params: [0.0, 0.25, 0.0, f32::NAN],
            x: i32::from(seq) * 5_000,
            y: -i32::from(seq) * 5_000,
            z,
            mission_type: MissionType::Mission,
        })
        .collect()
}

struct Link {
    rng: ChaCha8Rng,
    to_vehicle: VecDeque<MavMessage>,
}

impl Link {
    fn send(&mut self, m: MavMessage) {
        if !self.rng.gen_bool(LOSS) {
            self.to_vehicle.push_back(m);
        }
    }
}

/// Drive the server for up to `limit`; `gcs` reacts to each message that survives the link and
/// to its own timer, and returns `true` when it is finished.
fn run(
    server: &mut MissionServer,
    link: &mut Link,
    now: &mut Duration,
    limit: Duration,
    mut gcs: impl FnMut(Option<&MavMessage>, Duration, &mut Link) -> bool,
) -> bool {
    let end = *now + limit;
    while *now < end {
        while let Some(m) = link.to_vehicle.pop_front() {
            server.handle_message(*now, &GCS, &m);
        }
        if server.poll_timeout().is_some_and(|t| t <= *now) {
            server.handle_timeout(*now);
        }
        while let Some(out) = server.poll_transmit() {
            if link.rng.gen_bool(LOSS) {
                continue;
            }
            if gcs(Some(&out.message), *now, link) {
                return true;
            }
        }
        if gcs(None, *now, link) {
            return true;
        }
        *now += STEP;
    }
    false
}

#[test]
fn lossy_uploads_complete_or_leave_the_old_plan() {
    let old = waypoints(3, -1.0);
    let new = waypoints(20, -1.8);
    let mut completed = 0;
    for seed in 0..100u64 {
        let mut server = MissionServer::new(1, 1, TransferConfig::default());
        server
            .set_plan(MissionType::Mission, StoredPlan::new(old.clone()))
            .expect("valid");
        let mut link = Link {
            rng: ChaCha8Rng::seed_from_u64(seed),
            to_vehicle: VecDeque::new(),
        };
        let mut now = Duration::ZERO;
        let count = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: new.len() as u16,
            target_system: 1,
            target_component: 1,
            mission_type: MissionType::Mission.to_mav(),
            opaque_id: 0,
        });
        link.send(count.clone());
        // QGroundControl-like GCS: answers requests, resends COUNT if it never hears back.
        let mut last_heard = now;
        let mut accepted = false;
        let items = new.clone();
        let done = run(
            &mut server,
            &mut link,
            &mut now,
            Duration::from_secs(30),
            |m, now, link| {
                match m {
                    Some(MavMessage::MISSION_REQUEST_INT(r)) => {
                        last_heard = now;
                        if let Some(it) = items.get(usize::from(r.seq)) {
                            link.send(MavMessage::MISSION_ITEM_INT(it.to_item_int(1, 1)));
                        }
                    }
                    Some(MavMessage::MISSION_ACK(a)) => {
                        accepted = a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED;
                        return true;
                    }
                    Some(_) => {}
                    None if now - last_heard >= Duration::from_millis(1500) => {
                        last_heard = now;
                        link.send(count.clone());
                    }
                    None => {}
                }
                false
            },
        );
        let stored = &server.plan(MissionType::Mission).items;
        assert!(
            stored == &old || stored == &new,
            "seed {seed}: a mixture was stored"
        );
        if done && accepted {
            assert_eq!(stored, &new, "seed {seed}: ACCEPTED but not stored");
            completed += 1;
        }
    }
    assert!(completed >= 90, "only {completed}/100 uploads completed");
}

#[test]
fn lossy_downloads_return_the_stored_plan() {
    let plan = waypoints(25, -1.5);
    let mut completed = 0;
    for seed in 0..100u64 {
        let mut server = MissionServer::new(1, 1, TransferConfig::default());
        server
            .set_plan(MissionType::Mission, StoredPlan::new(plan.clone()))
            .expect("valid");
        let mut link = Link {
            rng: ChaCha8Rng::seed_from_u64(1000 + seed),
            to_vehicle: VecDeque::new(),
        };
        let mut now = Duration::ZERO;
        let list = MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
            mission_type: MissionType::Mission.to_mav(),
        });
        let request = |seq: u16| {
            MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq,
                target_system: 1,
                target_component: 1,
                mission_type: MissionType::Mission.to_mav(),
            })
        };
        link.send(list.clone());
        // QGroundControl-like: 250 ms retry on items, REQUEST_LIST again until COUNT arrives.
        let mut count: Option<u16> = None;
        let mut got: Vec<RawItem> = Vec::new();
        let mut last_sent = now;
        let done = run(
            &mut server,
            &mut link,
            &mut now,
            Duration::from_secs(30),
            |m, now, link| {
                match m {
                    Some(MavMessage::MISSION_COUNT(c)) if count.is_none() => {
                        count = Some(c.count);
                        last_sent = now;
                        link.send(request(0));
                    }
                    Some(MavMessage::MISSION_ITEM_INT(it)) if usize::from(it.seq) == got.len() => {
                        got.push(RawItem::from_item_int(it));
                        last_sent = now;
                        if Some(got.len() as u16) == count {
                            link.send(MavMessage::MISSION_ACK(MISSION_ACK_DATA {
                                target_system: 1,
                                target_component: 1,
                                mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
                                mission_type: MissionType::Mission.to_mav(),
                                opaque_id: 0,
                            }));
                            return true;
                        }
                        link.send(request(got.len() as u16));
                    }
                    Some(_) => {}
                    None if now - last_sent >= Duration::from_millis(250) => {
                        last_sent = now;
                        match count {
                            None => link.send(list.clone()),
                            Some(_) => link.send(request(got.len() as u16)),
                        }
                    }
                    None => {}
                }
                false
            },
        );
        if done {
            assert_eq!(got, plan, "seed {seed}");
            completed += 1;
        }
    }
    assert_eq!(completed, 100, "downloads are GCS-driven and always finish");
}
