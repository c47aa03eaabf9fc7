//! `MissionServer` on fake time: arbitrary MISSION_* messages (through the frame decoder) and
//! timeouts. Invariants: no panic, the stored plans keep `seq` equal to their index, every
//! outgoing message is addressed to a sender we heard from, and the queues stay bounded.

#![no_main]

#[path = "common.rs"]
mod common;

use std::collections::BTreeSet;
use std::time::Duration;

use common::{Bytes, MISSION_MESSAGE_IDS, message, time_step};
use libfuzzer_sys::fuzz_target;
use link::frame::FrameDecoder;
use missions::{MissionServer, MissionType, TransferConfig};

fuzz_target!(|data: &[u8]| {
    let mut b = Bytes::new(data);
    let config = TransferConfig {
        max_items: 64,
        ..TransferConfig::default()
    };
    let mut server = MissionServer::new(1, 1, config);
    let mut decoder = FrameDecoder::new();
    let mut now = Duration::ZERO;
    let mut senders = BTreeSet::new();
    let mut ops = 0;
    while !b.is_empty() && ops < 1024 {
        ops += 1;
        now += time_step(&mut b);
        if b.u8() % 4 == 0 {
            server.handle_timeout(now);
        } else if let Some(m) = message(&mut b, MISSION_MESSAGE_IDS, &mut decoder) {
            senders.insert((m.header.system_id as u8, m.header.component_id));
            server.handle_message(now, &m.header, &m.message);
        }
        let mut out = 0;
        while let Some(o) = server.poll_transmit() {
            out += 1;
            assert!(
                senders.contains(&(o.target_system, o.target_component)),
                "sent to {}:{}, which never spoke",
                o.target_system,
                o.target_component
            );
        }
        assert!(out <= 8, "one input gave {out} messages");
        let mut events = 0;
        while server.poll_event().is_some() {
            events += 1;
        }
        assert!(events <= 8, "one input gave {events} events");
        if let Some(t) = server.poll_timeout() {
            assert!(
                t <= now + Duration::from_secs(60),
                "timeout {t:?} far past {now:?}"
            );
        }
    }
    for t in [MissionType::Mission, MissionType::Fence, MissionType::Rally] {
        let plan = server.plan(t);
        assert!(plan.items.len() <= 64, "{} items stored", plan.items.len());
        for (i, item) in plan.items.iter().enumerate() {
            assert_eq!(usize::from(item.seq), i, "stored item out of order");
        }
    }
});
