//! The vehicle side of the MAVLink mission protocol, as a sans-IO state machine.
//!
//! Feed it every received message with [`MissionServer::handle_message`], call
//! [`MissionServer::handle_timeout`] when [`MissionServer::poll_timeout`] says so, and drain
//! [`MissionServer::poll_transmit`] and [`MissionServer::poll_event`] after each call. It never
//! reads a clock: `now` is any monotonic `Duration` since an arbitrary epoch, and deadlines come
//! back on the same scale.
//!
//! One transfer (upload or download, of any of the three plan types) is tracked at a time, with
//! one GCS (`(system id, component id)`). What happens to a message that arrives meanwhile:
//!
//! | message | from the transfer's GCS | from another GCS |
//! |---|---|---|
//! | `MISSION_COUNT` | restarts as a new upload | `MISSION_ACK DENIED` |
//! | `MISSION_CLEAR_ALL` | ends the transfer, clears | `MISSION_ACK DENIED` |
//! | `MISSION_REQUEST_LIST` | restarts as a new download | answered, not tracked |
//! | `MISSION_REQUEST(_INT)` | answered (tracked in a download) | answered from the stored plan |
//! | `MISSION_ITEM(_INT)` | used if it is the upload's type | ignored |
//! | `MISSION_ACK` | error codes cancel, `ACCEPTED` ends a download | ignored |
//!
//! Requests are always answered from the *stored* plan, which an upload replaces only after its
//! last item has been validated together with the rest of the plan, so every reader sees either
//! the old plan or the complete new one, never a mixture.
//!
//! Known limitations (intentional): one tracked transfer at a time; partial lists
//! (`MISSION_WRITE_PARTIAL_LIST`, `MISSION_REQUEST_PARTIAL_LIST`) are not handled (the method
//! returns `false` for them); `MISSION_SET_CURRENT` and `MISSION_CURRENT` belong to the mission
//! executor, not to the transfer protocol.

use std::collections::VecDeque;
use std::time::Duration;

use mavlink::MavHeader;
use mavlink::dialects::common::{
    MISSION_ACK_DATA, MISSION_COUNT_DATA, MISSION_REQUEST_INT_DATA, MavMessage, MavMissionResult,
    MavMissionType,
};
use serde::{Deserialize, Serialize};

use crate::command::{MissionItem, Position, decode_item, decode_mission};
use crate::fence::{Geofence, check_fence_item, check_rally_item, decode_fence, decode_rally};
use crate::raw::{MissionType, RawItem};

use MavMissionResult::{
    MAV_MISSION_ACCEPTED, MAV_MISSION_DENIED, MAV_MISSION_ERROR, MAV_MISSION_INVALID,
    MAV_MISSION_INVALID_SEQUENCE, MAV_MISSION_NO_SPACE, MAV_MISSION_UNSUPPORTED,
};

/// Timeouts and limits of the transfer protocol (defaults from the MAVLink mission service and
/// QGroundControl's `PlanManager`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransferConfig {
    /// How long to wait for the GCS's next request or final ACK during a download (1500 ms).
    pub ack_timeout: Duration,
    /// How long to wait for a requested item during an upload before asking again (250 ms).
    pub item_timeout: Duration,
    /// How many times to resend before giving up on a transfer (5).
    pub max_retries: u8,
    /// The largest plan accepted, per plan type; a bigger `MISSION_COUNT` gets `NO_SPACE` (1000).
    pub max_items: u16,
}

impl Default for TransferConfig {
    fn default() -> Self {
        Self {
            ack_timeout: Duration::from_millis(1500),
            item_timeout: Duration::from_millis(250),
            max_retries: 5,
            max_items: 1000,
        }
    }
}

/// One plan as stored on the vehicle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoredPlan {
    /// The items, `seq` equal to their index.
    pub items: Vec<RawItem>,
    /// The plan's id (`MISSION_ACK.opaque_id` on upload, `MISSION_COUNT.opaque_id` on
    /// download, `MISSION_CURRENT.*_id`): a hash of the items, never 0 ("not supported").
    pub opaque_id: u32,
}

impl StoredPlan {
    /// A plan of these items, with its id computed.
    pub fn new(items: Vec<RawItem>) -> Self {
        let opaque_id = plan_id(&items);
        Self { items, opaque_id }
    }
}

impl Default for StoredPlan {
    /// The empty plan.
    fn default() -> Self {
        Self::new(Vec::new())
    }
}

/// A plan decoded and validated once, by [`validate_plan`]: what the vehicle flies, fences
/// itself with or returns to. The [`MissionServer`] keeps one per plan type beside its wire form
/// ([`StoredPlan`]) and hands it out with [`MissionServer::decoded`], so nothing downstream
/// decodes raw items again.
#[derive(Clone, Debug, PartialEq)]
pub enum DecodedPlan {
    /// A mission: its items in order (`seq` equal to the index), every `DO_JUMP` inside it.
    Mission(Vec<MissionItem>),
    /// A geofence; an empty one allows everything.
    Fence(Geofence),
    /// Rally points (return-to-launch targets), in order.
    Rally(Vec<Position>),
}

impl DecodedPlan {
    /// The empty plan of a type (what `count = 0` or `MISSION_CLEAR_ALL` leaves).
    pub fn empty(t: MissionType) -> Self {
        match t {
            MissionType::Mission => Self::Mission(Vec::new()),
            MissionType::Fence => Self::Fence(Geofence::default()),
            MissionType::Rally => Self::Rally(Vec::new()),
        }
    }

    /// Which plan this is.
    pub fn mission_type(&self) -> MissionType {
        match self {
            Self::Mission(_) => MissionType::Mission,
            Self::Fence(_) => MissionType::Fence,
            Self::Rally(_) => MissionType::Rally,
        }
    }
}

/// The opaque id of a list of items: 32-bit FNV-1a over every field, mapped away from 0.
pub fn plan_id(items: &[RawItem]) -> u32 {
    let mut h: u32 = 0x811c_9dc5;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= u32::from(*b);
            h = h.wrapping_mul(0x0100_0193);
        }
    };
    eat(&(items.len() as u64).to_le_bytes());
    for it in items {
        eat(&it.seq.to_le_bytes());
        eat(&[it.frame, u8::from(it.current), u8::from(it.autocontinue)]);
        eat(&it.command.to_le_bytes());
        for p in it.params {
            eat(&p.to_bits().to_le_bytes());
        }
        eat(&it.x.to_le_bytes());
        eat(&it.y.to_le_bytes());
        eat(&it.z.to_bits().to_le_bytes());
        eat(&[it.mission_type.index() as u8]);
    }
    if h == 0 { 1 } else { h }
}

/// Check one item of a plan of type `t` on its own, as on arrival during an upload.
pub fn check_item(t: MissionType, raw: &RawItem) -> Result<(), MavMissionResult> {
    if raw.mission_type != t {
        return Err(MAV_MISSION_INVALID);
    }
    match t {
        MissionType::Mission => decode_item(raw).map(|_| ()),
        MissionType::Fence => check_fence_item(raw),
        MissionType::Rally => check_rally_item(raw).map(|_| ()),
    }
}

/// Check a whole plan of type `t` and decode it: every item, seqs `0..n`, and what spans items
/// (DO_JUMP targets, fence polygon vertex runs). The error carries the seq of the offending
/// item; every item is checked on its own before anything that spans items.
pub fn validate_plan(
    t: MissionType,
    items: &[RawItem],
) -> Result<DecodedPlan, (u16, MavMissionResult)> {
    match t {
        // Each checks every item (its seq, then the item) before anything that spans items.
        MissionType::Mission => decode_mission(items).map(DecodedPlan::Mission),
        MissionType::Rally => decode_rally(items).map(DecodedPlan::Rally),
        MissionType::Fence => {
            // Every item first, so a bad item is blamed before a polygon run it cuts short.
            for (index, raw) in items.iter().enumerate() {
                if usize::from(raw.seq) != index {
                    return Err((raw.seq, MAV_MISSION_INVALID_SEQUENCE));
                }
                check_item(t, raw).map_err(|r| (raw.seq, r))?;
            }
            decode_fence(items).map(DecodedPlan::Fence)
        }
    }
}

/// Why the vehicle cannot fly a plan that is valid MAVLink (a target outside the room or the
/// geofence, above the height limit, a speed above the limit).
#[derive(Clone, Debug, PartialEq)]
pub struct Infeasible {
    /// The item to blame.
    pub seq: u16,
    /// The MISSION_ACK code to answer with (e.g. `MAV_MISSION_DENIED`, `MAV_MISSION_INVALID_PARAM5_X`).
    pub result: MavMissionResult,
    /// Why, for people.
    pub reason: String,
}

/// The vehicle's own check of an uploaded plan, run after the protocol checks and before the
/// plan is accepted: an upload it refuses is answered with the refusal's code and leaves the
/// stored plan as it was.
pub trait Feasibility: std::fmt::Debug + Send + Sync {
    /// Whether the vehicle can fly (or use) `plan`, already decoded and valid MAVLink.
    fn check(&self, plan: &DecodedPlan) -> Result<(), Infeasible>;
}

/// A message for the driver to send.
#[derive(Clone, Debug, PartialEq)]
pub struct Outgoing {
    /// System the message is addressed to (also written into the message).
    pub target_system: u8,
    /// Component the message is addressed to (also written into the message).
    pub target_component: u8,
    /// The message.
    pub message: MavMessage,
}

/// Which way a transfer went.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// GCS to vehicle.
    Upload,
    /// Vehicle to GCS.
    Download,
}

/// Why a transfer ended without success.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransferFailure {
    /// The vehicle refused: it sent `MISSION_ACK` with `result` (for the item `seq`, when one
    /// item was to blame).
    Rejected {
        /// The offending item, if any.
        seq: Option<u16>,
        /// The code sent.
        result: MavMissionResult,
    },
    /// The GCS sent `MISSION_ACK` with an error code (e.g. `OPERATION_CANCELLED`).
    CancelledByGcs {
        /// The code received.
        result: MavMissionResult,
    },
    /// No answer after `max_retries` resends.
    TimedOut,
    /// The same GCS started another transfer before this upload finished.
    Superseded,
}

/// Something the vehicle should know about.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Event {
    /// An upload was refused by the vehicle's [`Feasibility`] check (sent before the
    /// [`Event::TransferFailed`] of the same upload): say `reason` to the operator.
    Infeasible {
        /// Which plan.
        mission_type: MissionType,
        /// The item to blame.
        seq: u16,
        /// Why, for people (e.g. "waypoint 1.50 m outside the geofence").
        reason: String,
    },
    /// A stored plan was replaced (upload accepted, `count = 0`, or `MISSION_CLEAR_ALL`).
    /// Persist it ([`MissionServer::plan`]) and reload it into the executor
    /// ([`MissionServer::decoded`]).
    PlanChanged {
        /// Which plan.
        mission_type: MissionType,
        /// Its new id.
        opaque_id: u32,
    },
    /// A transfer ended without success; a failed upload left the stored plan as it was.
    TransferFailed {
        /// Which plan.
        mission_type: MissionType,
        /// Upload or download.
        direction: Direction,
        /// What ended the transfer (timeout, refusal, cancellation, ...).
        reason: TransferFailure,
    },
}

type Gcs = (u8, u8);

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Sent {
    Count,
    Item(u16),
}

#[derive(Clone, Debug)]
enum Transfer {
    Idle,
    Upload {
        gcs: Gcs,
        mission_type: MissionType,
        count: u16,
        items: Vec<RawItem>,
        retries: u8,
        deadline: Duration,
    },
    Download {
        gcs: Gcs,
        mission_type: MissionType,
        count: u16,
        last_sent: Sent,
        retries: u8,
        deadline: Duration,
    },
}

/// The last upload that completed, so a GCS that missed the final ACK (and resends its last
/// item) gets it again.
#[derive(Clone, Copy, Debug)]
struct Completed {
    gcs: Gcs,
    mission_type: MissionType,
    last_seq: u16,
    opaque_id: u32,
}

/// One plan type's accepted plan: the wire form (served, persisted) and the same plan decoded.
#[derive(Clone, Debug)]
struct Accepted {
    stored: StoredPlan,
    decoded: DecodedPlan,
}

impl Accepted {
    fn empty(t: MissionType) -> Self {
        Self {
            stored: StoredPlan::default(),
            decoded: DecodedPlan::empty(t),
        }
    }
}

/// The vehicle side of the mission protocol for all three plan types. See the module docs.
#[derive(Clone, Debug)]
pub struct MissionServer {
    system_id: u8,
    component_id: u8,
    config: TransferConfig,
    /// Indexed by [`MissionType::index`].
    plans: [Accepted; 3],
    transfer: Transfer,
    completed: Option<Completed>,
    transmit: VecDeque<Outgoing>,
    events: VecDeque<Event>,
    feasibility: Option<std::sync::Arc<dyn Feasibility>>,
}

/// The mission-protocol messages this server handles, with their addressing.
#[allow(deprecated)] // legacy MISSION_ITEM / MISSION_REQUEST are still answered
fn mission_target(msg: &MavMessage) -> Option<(u8, u8)> {
    use MavMessage as M;
    Some(match msg {
        M::MISSION_COUNT(m) => (m.target_system, m.target_component),
        M::MISSION_ITEM(m) => (m.target_system, m.target_component),
        M::MISSION_ITEM_INT(m) => (m.target_system, m.target_component),
        M::MISSION_REQUEST(m) => (m.target_system, m.target_component),
        M::MISSION_REQUEST_INT(m) => (m.target_system, m.target_component),
        M::MISSION_REQUEST_LIST(m) => (m.target_system, m.target_component),
        M::MISSION_ACK(m) => (m.target_system, m.target_component),
        M::MISSION_CLEAR_ALL(m) => (m.target_system, m.target_component),
        _ => return None,
    })
}

impl MissionServer {
    /// A server for the vehicle `system_id`/`component_id`, with empty plans.
    pub fn new(system_id: u8, component_id: u8, config: TransferConfig) -> Self {
        Self {
            system_id,
            component_id,
            config,
            plans: MissionType::ALL.map(Accepted::empty),
            transfer: Transfer::Idle,
            completed: None,
            transmit: VecDeque::new(),
            events: VecDeque::new(),
            feasibility: None,
        }
    }

    /// Installs (or removes) the vehicle's feasibility check of uploads.
    pub fn set_feasibility(&mut self, check: Option<std::sync::Arc<dyn Feasibility>>) {
        self.feasibility = check;
    }

    /// The transfer configuration.
    pub fn config(&self) -> &TransferConfig {
        &self.config
    }

    /// The stored plan of a type, in its wire form (what downloads serve and the state
    /// directory keeps).
    pub fn plan(&self, t: MissionType) -> &StoredPlan {
        &self.plans[t.index()].stored
    }

    /// The stored plan of a type, decoded (what the vehicle flies): the same plan as
    /// [`MissionServer::plan`], decoded once when it was accepted.
    pub fn decoded(&self, t: MissionType) -> &DecodedPlan {
        &self.plans[t.index()].decoded
    }

    /// Replace a stored plan (from the state directory or a file), validated like an upload.
    /// The id is recomputed from the items. No event is emitted: the caller made the change.
    pub fn set_plan(
        &mut self,
        t: MissionType,
        plan: StoredPlan,
    ) -> Result<(), (u16, MavMissionResult)> {
        if plan.items.len() > usize::from(self.config.max_items) {
            return Err((0, MAV_MISSION_NO_SPACE));
        }
        let decoded = validate_plan(t, &plan.items)?;
        self.plans[t.index()] = Accepted {
            stored: StoredPlan::new(plan.items),
            decoded,
        };
        self.completed = None;
        Ok(())
    }

    /// `true` while an upload or download is being tracked.
    pub fn is_busy(&self) -> bool {
        !matches!(self.transfer, Transfer::Idle)
    }

    /// Handle a received message. Returns `true` when it was a mission-protocol message
    /// addressed to this vehicle (our system id or 0, our component id or 0), whether or not it
    /// changed anything; `false` for anything else, which the caller may route elsewhere.
    #[allow(deprecated)] // legacy MISSION_ITEM / MISSION_REQUEST are still answered
    pub fn handle_message(&mut self, now: Duration, from: &MavHeader, msg: &MavMessage) -> bool {
        let Some((ts, tc)) = mission_target(msg) else {
            return false;
        };
        if (ts != 0 && ts != self.system_id) || (tc != 0 && tc != self.component_id) {
            return false;
        }
        // MAVLink 1/2 system ids are 8 bits; the crate's wider ids are non-standard.
        let Ok(sys) = u8::try_from(from.system_id) else {
            return false;
        };
        let gcs = (sys, from.component_id);
        match msg {
            MavMessage::MISSION_COUNT(m) => self.on_count(now, gcs, m.count, m.mission_type),
            MavMessage::MISSION_ITEM_INT(m) => {
                if let Some(t) = MissionType::from_mav(m.mission_type) {
                    self.on_item(now, gcs, t, RawItem::from_item_int(m));
                }
            }
            MavMessage::MISSION_ITEM(m) => {
                if let Some(t) = MissionType::from_mav(m.mission_type) {
                    self.on_item(now, gcs, t, RawItem::from_item(m));
                }
            }
            MavMessage::MISSION_REQUEST_INT(m) => self.on_request(now, gcs, m.seq, m.mission_type),
            MavMessage::MISSION_REQUEST(m) => self.on_request(now, gcs, m.seq, m.mission_type),
            MavMessage::MISSION_REQUEST_LIST(m) => self.on_request_list(now, gcs, m.mission_type),
            MavMessage::MISSION_ACK(m) => self.on_ack(gcs, m.mavtype, m.mission_type),
            MavMessage::MISSION_CLEAR_ALL(m) => self.on_clear_all(gcs, m.mission_type),
            _ => return false,
        }
        true
    }

    /// Act on an expired deadline: resend, or give up after `max_retries`. Harmless to call
    /// early or often.
    pub fn handle_timeout(&mut self, now: Duration) {
        match &mut self.transfer {
            Transfer::Idle => {}
            Transfer::Upload {
                gcs,
                mission_type,
                items,
                retries,
                deadline,
                ..
            } => {
                if now < *deadline {
                    return;
                }
                let (gcs, t, seq) = (*gcs, *mission_type, items.len() as u16);
                if *retries >= self.config.max_retries {
                    self.transfer = Transfer::Idle;
                    self.send_ack(gcs, MAV_MISSION_ERROR, t.to_mav(), 0);
                    self.fail(t, Direction::Upload, TransferFailure::TimedOut);
                } else {
                    *retries += 1;
                    *deadline = now + self.config.item_timeout;
                    self.send_request(gcs, t, seq);
                }
            }
            Transfer::Download {
                gcs,
                mission_type,
                count,
                last_sent,
                retries,
                deadline,
            } => {
                if now < *deadline {
                    return;
                }
                let (gcs, t, sent) = (*gcs, *mission_type, *last_sent);
                if sent == Sent::Item(count.saturating_sub(1)) {
                    // Everything was sent and the GCS's final ACK never came; scripts often
                    // skip it. If the last item was lost, the GCS will ask again.
                    self.transfer = Transfer::Idle;
                } else if *retries >= self.config.max_retries {
                    self.transfer = Transfer::Idle;
                    self.fail(t, Direction::Download, TransferFailure::TimedOut);
                } else {
                    *retries += 1;
                    *deadline = now + self.config.ack_timeout;
                    match sent {
                        Sent::Count => self.send_count(gcs, t),
                        Sent::Item(seq) => self.send_item(gcs, t, seq),
                    }
                }
            }
        }
    }

    /// When [`MissionServer::handle_timeout`] next needs calling, if a transfer is in progress.
    pub fn poll_timeout(&self) -> Option<Duration> {
        match &self.transfer {
            Transfer::Idle => None,
            Transfer::Upload { deadline, .. } | Transfer::Download { deadline, .. } => {
                Some(*deadline)
            }
        }
    }

    /// The next message to send.
    pub fn poll_transmit(&mut self) -> Option<Outgoing> {
        self.transmit.pop_front()
    }

    /// The next event.
    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    // ---- message handlers ----

    fn transfer_gcs(&self) -> Option<Gcs> {
        match &self.transfer {
            Transfer::Idle => None,
            Transfer::Upload { gcs, .. } | Transfer::Download { gcs, .. } => Some(*gcs),
        }
    }

    /// End the current transfer because its GCS started something new.
    fn abandon(&mut self) {
        if let Transfer::Upload { mission_type, .. } = self.transfer {
            self.fail(mission_type, Direction::Upload, TransferFailure::Superseded);
        }
        self.transfer = Transfer::Idle;
    }

    fn on_count(&mut self, now: Duration, gcs: Gcs, count: u16, mt: MavMissionType) {
        match self.transfer_gcs() {
            Some(busy) if busy != gcs => {
                self.send_ack(gcs, MAV_MISSION_DENIED, mt, 0);
                return;
            }
            Some(_) => {
                // A repeated COUNT (our first request was lost) restarts just the same.
                self.abandon();
            }
            None => {}
        }
        let Some(t) = MissionType::from_mav(mt) else {
            self.send_ack(gcs, MAV_MISSION_UNSUPPORTED, mt, 0);
            return;
        };
        self.completed = None;
        if count > self.config.max_items {
            self.send_ack(gcs, MAV_MISSION_NO_SPACE, mt, 0);
            self.fail(
                t,
                Direction::Upload,
                TransferFailure::Rejected {
                    seq: None,
                    result: MAV_MISSION_NO_SPACE,
                },
            );
            return;
        }
        if count == 0 {
            let id = self.replace_plan(t, Vec::new(), DecodedPlan::empty(t));
            self.send_ack(gcs, MAV_MISSION_ACCEPTED, mt, id);
            return;
        }
        self.transfer = Transfer::Upload {
            gcs,
            mission_type: t,
            count,
            items: Vec::with_capacity(usize::from(count)),
            retries: 0,
            deadline: now + self.config.item_timeout,
        };
        self.send_request(gcs, t, 0);
    }

    fn on_item(&mut self, now: Duration, gcs: Gcs, t: MissionType, mut raw: RawItem) {
        let item_timeout = self.config.item_timeout;
        let Transfer::Upload {
            gcs: up_gcs,
            mission_type,
            count,
            items,
            retries,
            deadline,
        } = &mut self.transfer
        else {
            // Idle: the GCS may have missed our final ACK and resent its last item.
            if let Some(c) = self.completed
                && c.gcs == gcs
                && c.mission_type == t
                && c.last_seq == raw.seq
            {
                self.send_ack(gcs, MAV_MISSION_ACCEPTED, t.to_mav(), c.opaque_id);
            }
            return;
        };
        if *up_gcs != gcs || *mission_type != t {
            // Not part of this upload (QGroundControl drops mismatched types the same way).
            return;
        }
        let expected = items.len() as u16;
        if raw.seq != expected {
            // Out of order or a duplicate: drop it and ask again for the one we need.
            *deadline = now + item_timeout;
            self.send_request(gcs, t, expected);
            return;
        }
        raw.mission_type = t;
        if let Err(result) = check_item(t, &raw) {
            self.transfer = Transfer::Idle;
            self.reject(gcs, t, Some(raw.seq), result);
            return;
        }
        items.push(raw);
        *retries = 0;
        if items.len() < usize::from(*count) {
            *deadline = now + item_timeout;
            self.send_request(gcs, t, expected + 1);
            return;
        }
        let items = std::mem::take(items);
        self.transfer = Transfer::Idle;
        let decoded = match validate_plan(t, &items) {
            Ok(decoded) => decoded,
            Err((seq, result)) => {
                self.reject(gcs, t, Some(seq), result);
                return;
            }
        };
        if let Some(Err(e)) = self.feasibility.as_ref().map(|f| f.check(&decoded)) {
            self.events.push_back(Event::Infeasible {
                mission_type: t,
                seq: e.seq,
                reason: e.reason,
            });
            self.reject(gcs, t, Some(e.seq), e.result);
            return;
        }
        let id = self.replace_plan(t, items, decoded);
        self.completed = Some(Completed {
            gcs,
            mission_type: t,
            last_seq: expected,
            opaque_id: id,
        });
        self.send_ack(gcs, MAV_MISSION_ACCEPTED, t.to_mav(), id);
    }

    fn on_request(&mut self, now: Duration, gcs: Gcs, seq: u16, mt: MavMissionType) {
        let Some(t) = MissionType::from_mav(mt) else {
            return;
        };
        let ack_timeout = self.config.ack_timeout;
        let tracked = match &mut self.transfer {
            Transfer::Download {
                gcs: dl_gcs,
                mission_type,
                last_sent,
                retries,
                deadline,
                ..
            } if *dl_gcs == gcs && *mission_type == t => {
                *last_sent = Sent::Item(seq);
                *retries = 0;
                *deadline = now + ack_timeout;
                true
            }
            _ => false,
        };
        if usize::from(seq) >= self.plans[t.index()].stored.items.len() {
            self.send_ack(gcs, MAV_MISSION_INVALID_SEQUENCE, mt, 0);
            if tracked {
                self.transfer = Transfer::Idle;
                self.fail(
                    t,
                    Direction::Download,
                    TransferFailure::Rejected {
                        seq: Some(seq),
                        result: MAV_MISSION_INVALID_SEQUENCE,
                    },
                );
            }
            return;
        }
        self.send_item(gcs, t, seq);
    }

    fn on_request_list(&mut self, now: Duration, gcs: Gcs, mt: MavMissionType) {
        let Some(t) = MissionType::from_mav(mt) else {
            self.send_ack(gcs, MAV_MISSION_UNSUPPORTED, mt, 0);
            return;
        };
        match self.transfer_gcs() {
            Some(busy) if busy != gcs => {
                // Someone else's transfer: answer from the stored plan, untracked; the GCS
                // drives the rest with its requests.
                self.send_count(gcs, t);
                return;
            }
            Some(_) => self.abandon(),
            None => {}
        }
        let count = self.plans[t.index()].stored.items.len() as u16;
        self.send_count(gcs, t);
        if count > 0 {
            self.transfer = Transfer::Download {
                gcs,
                mission_type: t,
                count,
                last_sent: Sent::Count,
                retries: 0,
                deadline: now + self.config.ack_timeout,
            };
        }
    }

    fn on_ack(&mut self, gcs: Gcs, result: MavMissionResult, mt: MavMissionType) {
        let Some(t) = MissionType::from_mav(mt) else {
            return;
        };
        let (direction, mine) = match &self.transfer {
            Transfer::Upload {
                gcs: g,
                mission_type,
                ..
            } => (Direction::Upload, *g == gcs && *mission_type == t),
            Transfer::Download {
                gcs: g,
                mission_type,
                ..
            } => (Direction::Download, *g == gcs && *mission_type == t),
            Transfer::Idle => return,
        };
        if !mine {
            return;
        }
        if result == MAV_MISSION_ACCEPTED {
            // The end of a download; during an upload it means nothing and is ignored.
            if direction == Direction::Download {
                self.transfer = Transfer::Idle;
            }
            return;
        }
        self.transfer = Transfer::Idle;
        self.fail(t, direction, TransferFailure::CancelledByGcs { result });
    }

    fn on_clear_all(&mut self, gcs: Gcs, mt: MavMissionType) {
        match self.transfer_gcs() {
            Some(busy) if busy != gcs => {
                self.send_ack(gcs, MAV_MISSION_DENIED, mt, 0);
                return;
            }
            Some(_) => self.abandon(),
            None => {}
        }
        self.completed = None;
        let id = match MissionType::from_mav(mt) {
            Some(t) => self.replace_plan(t, Vec::new(), DecodedPlan::empty(t)),
            None => {
                for t in MissionType::ALL {
                    self.replace_plan(t, Vec::new(), DecodedPlan::empty(t));
                }
                0
            }
        };
        self.send_ack(gcs, MAV_MISSION_ACCEPTED, mt, id);
    }

    // ---- helpers ----

    /// `decoded` is `items` decoded (by [`validate_plan`], or empty for empty `items`).
    fn replace_plan(&mut self, t: MissionType, items: Vec<RawItem>, decoded: DecodedPlan) -> u32 {
        let stored = StoredPlan::new(items);
        let id = stored.opaque_id;
        self.plans[t.index()] = Accepted { stored, decoded };
        self.events.push_back(Event::PlanChanged {
            mission_type: t,
            opaque_id: id,
        });
        id
    }

    fn reject(&mut self, gcs: Gcs, t: MissionType, seq: Option<u16>, result: MavMissionResult) {
        self.send_ack(gcs, result, t.to_mav(), 0);
        self.fail(
            t,
            Direction::Upload,
            TransferFailure::Rejected { seq, result },
        );
    }

    fn fail(&mut self, t: MissionType, direction: Direction, reason: TransferFailure) {
        self.events.push_back(Event::TransferFailed {
            mission_type: t,
            direction,
            reason,
        });
    }

    fn push(&mut self, gcs: Gcs, message: MavMessage) {
        self.transmit.push_back(Outgoing {
            target_system: gcs.0,
            target_component: gcs.1,
            message,
        });
    }

    fn send_ack(&mut self, gcs: Gcs, result: MavMissionResult, mt: MavMissionType, opaque_id: u32) {
        self.push(
            gcs,
            MavMessage::MISSION_ACK(MISSION_ACK_DATA {
                target_system: gcs.0,
                target_component: gcs.1,
                mavtype: result,
                mission_type: mt,
                opaque_id,
            }),
        );
    }

    fn send_request(&mut self, gcs: Gcs, t: MissionType, seq: u16) {
        self.push(
            gcs,
            MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq,
                target_system: gcs.0,
                target_component: gcs.1,
                mission_type: t.to_mav(),
            }),
        );
    }

    fn send_count(&mut self, gcs: Gcs, t: MissionType) {
        let plan = &self.plans[t.index()].stored;
        let message = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: plan.items.len() as u16,
            target_system: gcs.0,
            target_component: gcs.1,
            mission_type: t.to_mav(),
            opaque_id: plan.opaque_id,
        });
        self.push(gcs, message);
    }

    fn send_item(&mut self, gcs: Gcs, t: MissionType, seq: u16) {
        if let Some(item) = self.plans[t.index()].stored.items.get(usize::from(seq)) {
            let message = MavMessage::MISSION_ITEM_INT(item.to_item_int(gcs.0, gcs.1));
            self.push(gcs, message);
        }
    }
}

#[cfg(test)]
#[path = "server_tests.rs"]
mod tests;
