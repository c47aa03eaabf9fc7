//! Ground-station links: any number of endpoints, each a [`crate::endpoint::Endpoint`].
//! Messages for the vehicle go to it; everything else a ground station sends is routed to the
//! other endpoints (so two GCSes, or a GCS and a script, see each other). Every frame sent and
//! received can be written to a tlog.
//!
//! No endpoint can end or stall the caller: [`GcsLinks::poll`], [`GcsLinks::send`] and
//! [`GcsLinks::flush_vehicle`] return no endpoint errors. Each endpoint's errors are counted in
//! its [`EndpointStats::errors`], logged at most once per [`FAULT_LOG_INTERVAL`] (with the
//! number left out) and the endpoint is tried again on the next call; a serial device or
//! `tcpout` server that goes away and comes back is announced to the ground stations
//! (STATUSTEXT through [`Vehicle::announce`]). One `poll` handles at most
//! [`MAX_FRAMES_PER_POLL`] frames per endpoint and stops reading and handling that endpoint
//! after [`POLL_BUDGET`]; the rest waits for the next `poll`. A frame that decodes as a
//! HEARTBEAT (any type) makes its sender a heartbeat peer of its endpoint
//! ([`Endpoint::confirm_heartbeat`]), so that floods from new sources cannot push it out.
//! The router remembers only where each system was last heard, to route replies to it; whether
//! a ground station is still there is the vehicle's to judge ([`Vehicle::last_gcs_heartbeat`],
//! which the GCS-loss failsafe reads), from the heartbeats the router hands it.
//!
//! With a signing key ([`GcsLinks::enable_signing`], policy in [`crate::signing::GcsSigning`]):
//! every frame the vehicle sends is signed, and every frame received must verify before it
//! reaches the vehicle or another endpoint; rejected frames are counted in
//! [`RouterStats::signing`] and go nowhere. Routed frames keep their sender's signature.
//! SETUP_SIGNING addressed to us is handled here, not by the vehicle.

use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::{MavMessage, MavSeverity};
use mavlink::{MavHeader, Message};

use crate::endpoint::Source;
use crate::endpoint::{
    Endpoint, EndpointSpec, EndpointStats, LinkError, LinkEvent, MAX_FRAMES_PER_POLL, POLL_BUDGET,
    Received, RecvLimits,
};
use crate::frame::{RawFrame, encode};
use crate::signing::{GcsSigning, SigningOptions, SigningStore, SigningStoreError, unix_now};
use crate::store::StateDir;
use crate::tlog::TlogWriter;
use vehicle::Vehicle;

/// An endpoint's errors are logged at most once per this interval (10 s); the lines left out
/// are counted in the next one.
pub const FAULT_LOG_INTERVAL: Duration = Duration::from_secs(10);

/// Errors of the GCS links.
#[derive(Debug, thiserror::Error)]
pub enum RouterError {
    /// An endpoint could not be opened.
    #[error(transparent)]
    Link(#[from] crate::endpoint::LinkError),
    /// The tlog failed.
    #[error(transparent)]
    Tlog(#[from] crate::tlog::TlogError),
}

/// What the router has passed, refused and dropped since it started (counts of frames).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RouterStats {
    /// Frames for the vehicle that decoded.
    pub to_vehicle: u64,
    /// Frames that did not decode (unknown message or enum value).
    pub undecodable: u64,
    /// Frames routed between endpoints.
    pub routed: u64,
    /// Frames sent by the vehicle (per endpoint send counted once).
    pub sent: u64,
    /// Message signing: frames accepted and rejected (by reason), SETUP_SIGNING obeyed and
    /// refused.
    pub signing: crate::signing::SigningStats,
}

/// Sees every message the vehicle sends (after framing), e.g. to mirror it elsewhere. Called
/// on the control thread: an implementation must not block (queue and return).
pub trait Tap: Send {
    /// One message as it went out: its header, the decoded message and the wire frame.
    fn sent(&mut self, header: &MavHeader, msg: &MavMessage, frame: &[u8]);
}

/// The set of GCS endpoints.
pub struct GcsLinks {
    endpoints: Vec<Endpoint>,
    tlog: Option<TlogWriter>,
    system_id: u8,
    component_id: u8,
    sequence: u8,
    stats: RouterStats,
    /// Frames received but not handled yet, per endpoint (at most [`MAX_FRAMES_PER_POLL`]).
    backlog: Vec<VecDeque<Received>>,
    /// Error logging per endpoint.
    faults: Vec<FaultLog>,
    received: Vec<Received>,
    taps: Vec<Box<dyn Tap>>,
    /// Where each (system, component) was last heard: endpoint index and time, at most
    /// [`MAX_HEARD`] entries (the oldest go first).
    heard: BTreeMap<(u8, u8), (usize, Duration)>,
    signing: GcsSigning,
    signing_store: Option<SigningStore>,
    /// When the last warning about rejected frames was logged (wall clock).
    rejection_warned: Option<Duration>,
}

/// Rate-limited logging of one endpoint's errors.
#[derive(Debug, Default)]
struct FaultLog {
    logged_at: Option<Instant>,
    left_out: u64,
}

impl FaultLog {
    /// Logs `error` unless one was logged less than [`FAULT_LOG_INTERVAL`] ago.
    fn note(&mut self, error: &LinkError) {
        let now = Instant::now();
        if self
            .logged_at
            .is_some_and(|t| now.duration_since(t) < FAULT_LOG_INTERVAL)
        {
            self.left_out += 1;
            return;
        }
        let cause = std::error::Error::source(error).map_or(String::new(), |s| format!(": {s}"));
        tracing::warn!(
            similar_errors_not_logged = self.left_out,
            "{error}{cause}; the endpoint keeps running"
        );
        self.logged_at = Some(now);
        self.left_out = 0;
    }
}

impl GcsLinks {
    /// Opens every endpoint. The vehicle's own ids are used in the headers it sends.
    pub fn open(
        specs: &[EndpointSpec],
        system_id: u8,
        component_id: u8,
    ) -> Result<Self, RouterError> {
        let endpoints = specs
            .iter()
            .map(Endpoint::open)
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            backlog: endpoints.iter().map(|_| VecDeque::new()).collect(),
            faults: endpoints.iter().map(|_| FaultLog::default()).collect(),
            endpoints,
            tlog: None,
            system_id,
            component_id,
            sequence: 0,
            stats: RouterStats::default(),
            received: Vec::new(),
            taps: Vec::new(),
            heard: BTreeMap::new(),
            signing: GcsSigning::default(),
            signing_store: None,
            rejection_warned: None,
        })
    }

    /// Signs and verifies with `options.key` from now on, or with the key SETUP_SIGNING left in
    /// `state_dir` (see [`GcsSigning::new`]); the signing state (key set by SETUP_SIGNING,
    /// timestamp) is kept in `state_dir` if given. Without a key signing stays off until a
    /// SETUP_SIGNING over serial turns it on.
    pub fn enable_signing(
        &mut self,
        options: &SigningOptions,
        state_dir: Option<&StateDir>,
    ) -> Result<(), SigningStoreError> {
        let store = state_dir.map(|d| SigningStore::new(d.clone()));
        let stored = match &store {
            Some(s) => s.load()?,
            None => None,
        };
        self.signing = GcsSigning::new(options, stored, store.is_some(), 0);
        self.signing_store = store;
        Ok(())
    }

    /// The signing key in use; `None`: signing is off.
    pub fn signing_key(&self) -> Option<&crate::signing::SigningKey> {
        self.signing.key()
    }

    /// Writes every frame sent and received to `tlog` from now on.
    pub fn set_tlog(&mut self, tlog: TlogWriter) {
        self.tlog = Some(tlog);
    }

    /// Adds a tap that sees every message the vehicle sends.
    pub fn add_tap(&mut self, tap: Box<dyn Tap>) {
        self.taps.push(tap);
    }

    /// The endpoints (for their addresses and statistics).
    pub fn endpoints(&self) -> &[Endpoint] {
        &self.endpoints
    }

    /// Per-endpoint statistics.
    pub fn endpoint_stats(&self) -> Vec<EndpointStats> {
        self.endpoints.iter().map(|e| e.stats()).collect()
    }

    /// Router counters.
    pub fn stats(&self) -> RouterStats {
        RouterStats {
            signing: self.signing.stats(),
            ..self.stats
        }
    }

    /// Reads every endpoint, hands messages for us to `vehicle`, routes the rest; announces
    /// lost and restored links through `vehicle`. Bounded per endpoint by
    /// [`MAX_FRAMES_PER_POLL`] and [`POLL_BUDGET`]; endpoint errors are counted and logged,
    /// never returned.
    pub fn poll(&mut self, now: Duration, vehicle: &mut Vehicle) {
        for i in 0..self.endpoints.len() {
            let deadline = Instant::now() + POLL_BUDGET;
            if self.backlog[i].is_empty() {
                let mut received = std::mem::take(&mut self.received);
                let limits = RecvLimits {
                    max_frames: MAX_FRAMES_PER_POLL,
                    deadline,
                };
                if let Err(e) = self.endpoints[i].recv(&mut received, limits) {
                    self.faults[i].note(&e);
                }
                self.backlog[i].extend(received.drain(..));
                self.received = received;
            }
            while let Some(received) = self.backlog[i].pop_front() {
                self.handle_frame(i, received, now, vehicle);
                if Instant::now() >= deadline {
                    break;
                }
            }
        }
        self.announce_link_events(vehicle);
    }

    /// One frame from endpoint `i`: to the vehicle, to the other endpoints, or both.
    fn handle_frame(&mut self, i: usize, received: Received, now: Duration, vehicle: &mut Vehicle) {
        let frame = &received.frame;
        let source = received.source;
        // SETUP_SIGNING carries a secret key in the clear: never into the tlog.
        if frame.message_id != SETUP_SIGNING_ID {
            self.log(&frame.bytes);
        }
        let unix_now = unix_now();
        let admission = self.signing.admit(frame, source, unix_now);
        if self.setup_signing(frame, admission, source, vehicle) {
            return;
        }
        if let Err(why) = admission {
            tracing::debug!(
                "frame {} from {}/{} via {source} rejected: {why}",
                frame.message_id,
                frame.system_id,
                frame.component_id
            );
            self.warn_rejections(unix_now, source, &why);
            return;
        }
        self.note_heard(frame.system_id, frame.component_id, i, now);
        let for_us = match frame.target() {
            Some((sys, _)) => sys == self.system_id || sys == 0,
            None => true,
        };
        let only_us = matches!(frame.target(), Some((sys, _)) if sys == self.system_id);
        if !only_us {
            self.stats.routed += 1;
            let to = self.links_of(frame.target());
            let others = self.endpoints.iter_mut().zip(&mut self.faults);
            for (j, (e, fault)) in others.enumerate() {
                if j != i
                    && to.as_ref().is_none_or(|to| to.contains(&j))
                    && let Err(err) = e.send(&frame.bytes)
                {
                    fault.note(&err);
                }
            }
        }
        if !for_us {
            return;
        }
        match frame.decode() {
            Ok((header, msg)) => {
                self.stats.to_vehicle += 1;
                if let MavMessage::HEARTBEAT(_) = &msg {
                    self.endpoints[i].confirm_heartbeat(received.source);
                }
                vehicle.handle_message(now, &header, &msg);
            }
            Err(_) => {
                self.stats.undecodable += 1;
                if let Some(ack) =
                    unsupported_command_ack(frame, self.system_id, self.component_id, self.sequence)
                {
                    self.sequence = self.sequence.wrapping_add(1);
                    let Some(ack) = self.sign(ack, unix_now) else {
                        return;
                    };
                    self.log(&ack);
                    // The answer goes back where the command came from.
                    if let Err(err) = self.endpoints[i].send(&ack) {
                        self.faults[i].note(&err);
                    }
                }
            }
        }
    }

    /// Tells the ground stations (through `vehicle`) about serial devices and `tcpout` servers
    /// lost and back.
    fn announce_link_events(&mut self, vehicle: &mut Vehicle) {
        for e in &mut self.endpoints {
            while let Some(event) = e.poll_event() {
                let (severity, text) = link_event_text(e.spec(), &event);
                vehicle.announce(severity, text);
            }
        }
    }

    /// Sends everything the vehicle has queued to every endpoint (announcing link events
    /// first). Endpoint errors are counted and logged, never returned.
    pub fn flush_vehicle(&mut self, vehicle: &mut Vehicle) {
        self.announce_link_events(vehicle);
        while let Some(msg) = vehicle.poll_transmit() {
            self.send(&msg);
        }
    }

    /// Sends one message from the vehicle to every endpoint. Endpoint errors are counted and
    /// logged, never returned.
    pub fn send(&mut self, msg: &MavMessage) {
        let header = MavHeader {
            system_id: u32::from(self.system_id),
            component_id: self.component_id,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let Some(bytes) = self.sign(encode(header, msg), unix_now()) else {
            return;
        };
        self.log(&bytes);
        for tap in &mut self.taps {
            tap.sent(&header, msg, &bytes);
        }
        self.stats.sent += 1;
        let target = msg
            .target_system_id()
            .map(|sys| (sys, msg.target_component_id().unwrap_or(0)));
        let to = self.links_of(target);
        for (j, (e, fault)) in self.endpoints.iter_mut().zip(&mut self.faults).enumerate() {
            if to.as_ref().is_none_or(|to| to.contains(&j))
                && let Err(err) = e.send(&bytes)
            {
                fault.note(&err);
            }
        }
    }

    /// Remembers that (system, component) was heard on endpoint `i`.
    fn note_heard(&mut self, system: u8, component: u8, i: usize, now: Duration) {
        if self.heard.len() >= MAX_HEARD && !self.heard.contains_key(&(system, component)) {
            let oldest = self
                .heard
                .iter()
                .min_by_key(|(_, (_, at))| *at)
                .map(|(k, _)| *k);
            if let Some(k) = oldest {
                self.heard.remove(&k);
            }
        }
        self.heard.insert((system, component), (i, now));
    }

    /// The endpoints a message addressed to `target` goes to (MAVLink routing): where that
    /// system and component was last heard (any component of it for component 0, or when the
    /// component was never heard). `None`, every endpoint: no target, the broadcast system 0,
    /// or a system never heard.
    fn links_of(&self, target: Option<(u8, u8)>) -> Option<Vec<usize>> {
        let (sys, comp) = target?;
        if sys == 0 {
            return None;
        }
        if comp != 0
            && let Some((i, _)) = self.heard.get(&(sys, comp))
        {
            return Some(vec![*i]);
        }
        let links: Vec<usize> = self
            .heard
            .range((sys, 0)..=(sys, u8::MAX))
            .map(|(_, (i, _))| *i)
            .collect();
        (!links.is_empty()).then_some(links)
    }

    /// Flushes the tlog.
    pub fn flush_tlog(&mut self) -> Result<(), RouterError> {
        if let Some(t) = &mut self.tlog {
            t.flush()?;
        }
        Ok(())
    }

    /// Signs one of our frames if there is a key (and first writes the timestamp reservation
    /// if it ran out); `None` if it could not be signed (counted, logged).
    fn sign(&mut self, frame: Vec<u8>, unix_now: Duration) -> Option<Vec<u8>> {
        let signed = self.signing.sign(frame, unix_now);
        self.persist_signing();
        signed
            .map_err(|e| tracing::error!("outgoing frame dropped: {e}"))
            .ok()
    }

    /// A warning about rejected frames, at most every [`REJECTION_WARNING_EVERY`]: one line
    /// per frame would let a flood fill the log.
    fn warn_rejections(
        &mut self,
        unix_now: Duration,
        source: Source,
        why: &crate::signing::Rejection,
    ) {
        if self
            .rejection_warned
            .is_some_and(|t| unix_now.saturating_sub(t) < REJECTION_WARNING_EVERY)
        {
            return;
        }
        self.rejection_warned = Some(unix_now);
        let v = self.signing.stats().verify;
        tracing::warn!(
            "message signing: rejected a frame from {source} ({why}); so far unsigned {}, bad signature {}, replayed {}, stale {}, too far ahead {} (details at --log link=debug)",
            v.unsigned,
            v.bad_signature,
            v.replayed,
            v.stale,
            v.too_far_ahead
        );
    }

    /// Obeys or refuses a SETUP_SIGNING addressed to us; `false` if `frame` is not one.
    fn setup_signing(
        &mut self,
        frame: &RawFrame,
        admission: Result<crate::signing::Admission, crate::signing::Rejection>,
        source: Source,
        vehicle: &mut Vehicle,
    ) -> bool {
        if frame.message_id != SETUP_SIGNING_ID {
            return false;
        }
        let Ok((_, MavMessage::SETUP_SIGNING(setup))) = frame.decode() else {
            return false;
        };
        if setup.target_system != self.system_id
            || (setup.target_component != 0 && setup.target_component != self.component_id)
        {
            return false;
        }
        let from = format!("{}/{}", frame.system_id, frame.component_id);
        match self.signing.setup(&setup, admission, source) {
            Ok(key) => {
                tracing::warn!(
                    "SETUP_SIGNING from {from} via {source}: new signing key {}",
                    key.fingerprint()
                );
                if self.signing_store.is_none() {
                    tracing::warn!("no state directory: the new signing key lasts until exit");
                }
                self.persist_signing();
                vehicle.announce(
                    MavSeverity::MAV_SEVERITY_NOTICE,
                    format!("signing key changed to {}", key.fingerprint()),
                );
            }
            // Refusals of unauthenticated frames get no answer: a reply would only help an
            // attacker (and amplify a flood).
            Err(e) if admission.is_err() => {
                tracing::debug!("SETUP_SIGNING from {from} via {source}: {e}");
            }
            Err(e) => {
                tracing::warn!("SETUP_SIGNING from {from} via {source}: {e}");
                vehicle.announce(MavSeverity::MAV_SEVERITY_WARNING, e.to_string());
            }
        }
        true
    }

    /// Writes the signing state if it changed. A failure is logged; signing carries on (the
    /// next write is tried when the next reservation runs out).
    fn persist_signing(&mut self) {
        let Some(state) = self.signing.take_persist() else {
            return;
        };
        if let Some(store) = &self.signing_store
            && let Err(e) = store.save(&state)
        {
            tracing::error!("signing state not saved: {e}");
        }
    }

    fn log(&mut self, bytes: &[u8]) {
        if let Some(t) = &mut self.tlog {
            let us = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_micros() as u64);
            if let Err(e) = t.write(us, bytes) {
                tracing::warn!("tlog write failed, logging stopped: {e}");
                self.tlog = None;
            }
        }
    }
}

/// What to tell people about `event` of endpoint `spec`, e.g. "serial:/dev/ttyUSB0:57600 lost:
/// Broken pipe; reopening" (a warning) or "tcpout:10.0.0.2:5760 reconnected" (a notice).
pub fn link_event_text(spec: &EndpointSpec, event: &LinkEvent) -> (MavSeverity, String) {
    let (retrying, back) = match spec {
        EndpointSpec::TcpOut(_) => ("reconnecting", "reconnected"),
        _ => ("reopening", "reopened"),
    };
    match event {
        LinkEvent::Lost { error } => (
            MavSeverity::MAV_SEVERITY_WARNING,
            format!("{spec} lost: {error}; {retrying}"),
        ),
        LinkEvent::Restored => (MavSeverity::MAV_SEVERITY_NOTICE, format!("{spec} {back}")),
    }
}

/// Rejected frames are reported in the log at most this often.
const REJECTION_WARNING_EVERY: Duration = Duration::from_secs(10);

/// Most (system, component) pairs the router remembers for routing by target.
pub const MAX_HEARD: usize = 256;

/// SETUP_SIGNING's message id.
const SETUP_SIGNING_ID: u32 = 256;

/// A COMMAND_LONG or COMMAND_INT whose command the dialect does not know cannot be decoded,
/// so its COMMAND_ACK (MAV_RESULT_UNSUPPORTED) is built from the raw payload here.
pub fn unsupported_command_ack(
    frame: &RawFrame,
    system_id: u8,
    component_id: u8,
    sequence: u8,
) -> Option<Vec<u8>> {
    const COMMAND_INT: u32 = 75;
    const COMMAND_LONG: u32 = 76;
    const COMMAND_ACK: u32 = 77;
    const COMMAND_ACK_CRC_EXTRA: u8 = 143;
    if frame.message_id != COMMAND_LONG && frame.message_id != COMMAND_INT {
        return None;
    }
    // Zero-extend truncated MAVLink 2 payloads.
    let mut payload = frame.payload().to_vec();
    payload.resize(35, 0);
    let command = u16::from_le_bytes([payload[28], payload[29]]);
    let target_system = payload[30];
    if target_system != 0 && target_system != system_id {
        return None;
    }
    // COMMAND_ACK wire order: command u16, result u8, progress u8, result_param2 i32,
    // target_system u8, target_component u8.
    let mut ack = vec![0u8; 10];
    ack[0..2].copy_from_slice(&command.to_le_bytes());
    ack[2] = 3; // MAV_RESULT_UNSUPPORTED
    ack[8] = frame.system_id;
    ack[9] = frame.component_id;
    let mut bytes = vec![
        0xFD,
        ack.len() as u8,
        0,
        0,
        sequence,
        system_id,
        component_id,
    ];
    bytes.extend_from_slice(&COMMAND_ACK.to_le_bytes()[..3]);
    bytes.extend_from_slice(&ack);
    let crc = mavlink::calculate_crc(&bytes[1..], COMMAND_ACK_CRC_EXTRA);
    bytes.extend_from_slice(&crc.to_le_bytes());
    Some(bytes)
}
