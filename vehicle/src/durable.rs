//! Durable before acknowledged: a plan or parameter change is answered (MISSION_ACK,
//! PARAM_VALUE) only once the driver has written it to the state directory. The vehicle asks
//! with [`VehicleEvent::Persist`], holds the answer, and releases it when the driver calls
//! [`Vehicle::persisted`]; a failed write puts back what is on disk and answers with the error.

use std::collections::{BTreeMap, VecDeque};

use mavlink::dialects::common::*;
use missions::{MissionType, StoredPlan};

use super::params::{self, Settings};
use super::{PersistRequest, Vehicle, VehicleEvent};

/// Answers waiting for their writes, and what the state directory holds.
#[derive(Debug)]
pub(super) struct Durability {
    next_token: u64,
    held: VecDeque<Held>,
    /// What was last confirmed on disk, per plan (index of [`MissionType::index`]).
    plans_on_disk: [StoredPlan; 3],
    /// The settings last confirmed on disk.
    settings_on_disk: Settings,
    /// Outstanding requests: token and what it wrote, oldest first.
    outstanding: VecDeque<(u64, Written)>,
    /// Tokens confirmed (`true`: written) whose answers are not released yet.
    results: BTreeMap<u64, bool>,
}

#[derive(Debug)]
struct Held {
    /// Released once every one of these tokens is confirmed.
    tokens: Vec<u64>,
    message: MavMessage,
}

#[derive(Debug)]
enum Written {
    Plan(MissionType, StoredPlan),
    Params(Box<Settings>),
}

impl Durability {
    pub(super) fn new(settings: &Settings) -> Self {
        Self {
            next_token: 1,
            held: VecDeque::new(),
            plans_on_disk: [(); 3].map(|_| StoredPlan::new(Vec::new())),
            settings_on_disk: settings.clone(),
            outstanding: VecDeque::new(),
            results: BTreeMap::new(),
        }
    }

    /// Marks `plan` as what the disk holds (a plan loaded at start-up).
    pub(super) fn plan_loaded(&mut self, t: MissionType, plan: &StoredPlan) {
        self.plans_on_disk[t.index()] = plan.clone();
    }

    /// Answers held, oldest first.
    pub(super) fn held_len(&self) -> usize {
        self.held.len()
    }
}

impl Vehicle {
    /// Asks the driver to write a plan; returns the token.
    pub(super) fn persist_plan(&mut self, t: MissionType) -> u64 {
        let plan = self.missions.plan(t).clone();
        let token = self.next_persist_token();
        self.durability
            .outstanding
            .push_back((token, Written::Plan(t, plan.clone())));
        self.events.push_back(VehicleEvent::Persist {
            token,
            request: PersistRequest::Plan {
                mission_type: t,
                plan,
            },
        });
        token
    }

    /// Asks the driver to write the parameters; returns the token.
    pub(super) fn persist_params(&mut self) -> u64 {
        let token = self.next_persist_token();
        self.durability
            .outstanding
            .push_back((token, Written::Params(Box::new(self.settings.clone()))));
        self.events.push_back(VehicleEvent::Persist {
            token,
            request: PersistRequest::Params(params::snapshot(&self.settings)),
        });
        token
    }

    fn next_persist_token(&mut self) -> u64 {
        let t = self.durability.next_token;
        self.durability.next_token += 1;
        t
    }

    /// Holds `message` until every token in `tokens` is confirmed.
    pub(super) fn hold(&mut self, tokens: Vec<u64>, message: MavMessage) {
        if tokens.is_empty() {
            self.outbox.push_back(message);
        } else {
            self.durability.held.push_back(Held { tokens, message });
        }
    }

    /// The driver wrote (`Ok`) or failed to write (`Err` with the reason) what the
    /// [`VehicleEvent::Persist`] with `token` asked for. On success the answers that waited
    /// for it go out. On failure the vehicle goes back to what the state directory holds and
    /// answers with the error: MISSION_ACK `MAV_MISSION_ERROR`, PARAM_VALUE with the stored
    /// value, and a STATUSTEXT with the reason. Unknown tokens are ignored.
    pub fn persisted(&mut self, token: u64, result: Result<(), String>) {
        let Some(pos) = self
            .durability
            .outstanding
            .iter()
            .position(|(t, _)| *t == token)
        else {
            return;
        };
        let Some((_, written)) = self.durability.outstanding.remove(pos) else {
            return;
        };
        let ok = result.is_ok();
        match (&written, result) {
            (Written::Plan(t, plan), Ok(())) => {
                self.durability.plans_on_disk[t.index()] = plan.clone()
            }
            (Written::Params(s), Ok(())) => self.durability.settings_on_disk = (**s).clone(),
            (Written::Plan(t, plan), Err(why)) => {
                // Back to the stored plan, unless a later upload replaced this one already.
                if self.missions.plan(*t).opaque_id == plan.opaque_id {
                    let stored = self.durability.plans_on_disk[t.index()].clone();
                    if self.missions.set_plan(*t, stored).is_ok() {
                        self.apply_plan(*t);
                    }
                }
                self.text(
                    MavSeverity::MAV_SEVERITY_ERROR,
                    format!("{t:?} plan not saved, kept the stored one: {why}"),
                );
            }
            (Written::Params(_), Err(why)) => {
                self.settings = self.durability.settings_on_disk.clone();
                self.autopilot.set_config(self.settings.autopilot.clone());
                self.text(
                    MavSeverity::MAV_SEVERITY_ERROR,
                    format!("parameters not saved, kept the stored values: {why}"),
                );
            }
        }
        // Answers go out in order: release from the front every held message whose tokens
        // are all confirmed (with the failure answer if one of them failed). Each call costs
        // what it releases, so a burst of thousands of confirmations stays linear.
        self.durability.results.insert(token, ok);
        while let Some(front) = self.durability.held.front() {
            let results = &self.durability.results;
            if !front.tokens.iter().all(|t| results.contains_key(t)) {
                break;
            }
            let failed = front.tokens.iter().any(|t| results.get(t) == Some(&false));
            let Some(mut h) = self.durability.held.pop_front() else {
                break;
            };
            for t in &h.tokens {
                self.durability.results.remove(t);
            }
            if failed {
                self.fail_answer(&mut h.message);
            }
            self.outbox.push_back(h.message);
        }
        // Confirmed tokens no held answer waits for (older than every waiting one) are done.
        // Holds are made in token order, so the front has the oldest.
        let oldest_waiting = self
            .durability
            .held
            .front()
            .and_then(|h| h.tokens.iter().copied().min());
        match oldest_waiting {
            Some(t) => self.durability.results.retain(|k, _| *k >= t),
            None => self.durability.results.clear(),
        }
    }

    /// Turns a held success answer into the failure answer.
    fn fail_answer(&self, message: &mut MavMessage) {
        match message {
            MavMessage::MISSION_ACK(ack) => {
                ack.mavtype = MavMissionResult::MAV_MISSION_ERROR;
                ack.opaque_id = 0;
            }
            MavMessage::PARAM_VALUE(pv) => {
                let name = pv.param_id.to_str().unwrap_or("").trim_end_matches('\0');
                if let Some(p) = params::by_name(&self.settings, name) {
                    pv.param_value = p.wire_value;
                }
            }
            _ => {}
        }
    }

    /// Answers waiting for the state directory (MISSION_ACK, PARAM_VALUE).
    pub fn answers_waiting_for_disk(&self) -> usize {
        self.durability.held_len()
    }
}
