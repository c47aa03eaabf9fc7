//! The Zenoh telemetry mirror: every message the vehicle sends, published on Zenoh for remote
//! observers, laid out as BlueOS mavlink-server does so its tools read us.
//!
//! | key | encoding | payload |
//! |---|---|---|
//! | `mavlink/{sysid}/{compid}/{MESSAGE_NAME}` | `application/json;mavlink` | `{"header": {"system_id", "component_id", "sequence"}, "message": {"type": "HEARTBEAT", ...}}` (the `mavlink` crate's serde form, as mavlink-server) |
//! | `mavlink_raw/out` | `application/octet-stream;mavlink` | the MAVLink 2 frame as sent |
//! | `blimp/{sysid}/pose` | `application/json` | [`PoseSample`] |
//! | `blimp/{sysid}/status` (queryable) | `application/json` | [`VehicleStatus`], last known values |
//! | `blimp/{sysid}/online` (liveliness token) | | present while the mirror runs |
//!
//! Every key is under the configured namespace, if any. The mirror only publishes and answers
//! status queries: nothing that arrives over Zenoh reaches the vehicle.
//!
//! The control thread never waits on Zenoh: [`MirrorTap`] (a [`crate::router::Tap`]) copies
//! each message into a bounded queue (dropping the oldest when full, counted in
//! [`MirrorStats::dropped`]) and wakes a task on the mirror's own multi-thread tokio runtime,
//! which serialises and publishes. That task publishes with `CongestionControl::Block` (as
//! mavlink-server does): when Zenoh's transmit queue is full it waits, so messages are lost
//! only in the bounded queue, where they are counted, never silently inside Zenoh. A subscriber
//! that stops reading for Zenoh's `wait_before_close` (5 s) gets its link closed.
//!
//! - [`Mirror`]: the session, the runtime and the publishing task.
//! - [`Observer`]: the other side, used by `blimp observe` and the tests.
//! - [`bench_mirror`]: latency, sustained rate and control-loop cost.

mod bench;
mod config;
mod observer;
mod queue;
mod status;

pub use bench::{BenchReport, bench_mirror, free_tcp_port, wait_online};
pub use config::{DEFAULT_ENDPOINT, MirrorConfig, ZenohMode, prefixed, session_config};
pub use observer::{Observer, ObserverConfig, ObserverEvent};
pub use queue::DropOldest;
pub use status::{
    BatteryStatus, LocalizationHealth, MissionProgress, PoseSample, StatusTracker, VehicleStatus,
    mode_name,
};

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, Message};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

use crate::router::Tap;

/// Key of the raw frames (BlueOS mavlink-server's).
pub const RAW_KEY: &str = "mavlink_raw/out";

/// Errors of the mirror.
#[derive(Debug, thiserror::Error)]
pub enum MirrorError {
    /// The tokio runtime could not start.
    #[error("starting the mirror runtime: {0}")]
    Runtime(#[from] std::io::Error),
    /// Zenoh refused the configuration or could not open the session.
    #[error("zenoh: {0}")]
    Zenoh(zenoh::Error),
}

impl From<zenoh::Error> for MirrorError {
    fn from(e: zenoh::Error) -> Self {
        MirrorError::Zenoh(e)
    }
}

/// Counters of the mirror.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MirrorStats {
    /// Messages queued by the tap.
    pub queued: u64,
    /// Messages published (JSON and raw frame).
    pub published: u64,
    /// Messages dropped because the queue was full.
    pub dropped: u64,
    /// Puts Zenoh refused.
    pub errors: u64,
}

/// One message as the vehicle sent it.
struct Item {
    header: MavHeader,
    msg: MavMessage,
    frame: Vec<u8>,
    unix_s: f64,
}

struct Shared {
    queue: Mutex<DropOldest<Item>>,
    wake: tokio::sync::Notify,
    closed: AtomicBool,
    queued: AtomicU64,
    published: AtomicU64,
    dropped: AtomicU64,
    errors: AtomicU64,
    tracker: Mutex<StatusTracker>,
}

impl Shared {
    fn stats(&self) -> MirrorStats {
        MirrorStats {
            queued: self.queued.load(Ordering::Relaxed),
            published: self.published.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            errors: self.errors.load(Ordering::Relaxed),
        }
    }
}

/// The running mirror. Dropping it withdraws the liveliness token and closes the session.
pub struct Mirror {
    shared: Arc<Shared>,
    session: Option<zenoh::Session>,
    token: Option<zenoh::liveliness::LivelinessToken>,
    runtime: Option<tokio::runtime::Runtime>,
    system_id: u8,
}

impl Mirror {
    /// Opens the Zenoh session for vehicle `system_id` and starts publishing what its taps
    /// queue. `pose_source` labels the pose samples (`truth`, `cnn`).
    pub fn start(
        config: &MirrorConfig,
        system_id: u8,
        pose_source: &str,
    ) -> Result<Self, MirrorError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("zenoh-mirror")
            .enable_all()
            .build()?;
        let zconfig = config.zenoh_config()?;
        let session = block(&runtime, zenoh::open(zconfig))?;
        let shared = Arc::new(Shared {
            queue: Mutex::new(DropOldest::new(config.queue_capacity.max(1))),
            wake: tokio::sync::Notify::new(),
            closed: AtomicBool::new(false),
            queued: AtomicU64::new(0),
            published: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            errors: AtomicU64::new(0),
            tracker: Mutex::new(StatusTracker::new(system_id, pose_source)),
        });
        let status_key = config.key(&format!("blimp/{system_id}/status"));
        let queryable = block(&runtime, async {
            session
                .declare_queryable(status_key.clone())
                .with(zenoh::handlers::RingChannel::new(16))
                .await
        })?;
        let token = block(
            &runtime,
            session
                .liveliness()
                .declare_token(config.key(&format!("blimp/{system_id}/online"))),
        )?;
        {
            let shared = shared.clone();
            runtime.spawn(async move {
                while let Ok(query) = queryable.recv_async().await {
                    let json = status_json(&shared);
                    if let Err(e) = query
                        .reply(status_key.clone(), json)
                        .encoding(Encoding::APPLICATION_JSON)
                        .await
                    {
                        tracing::debug!("status reply failed: {e}");
                    }
                }
            });
        }
        runtime.spawn(publish_loop(
            session.clone(),
            shared.clone(),
            config.namespace.clone(),
            system_id,
        ));
        tracing::info!(
            "zenoh mirror up ({:?}, listen {:?}, connect {:?}, namespace {:?})",
            config.mode,
            config.listen,
            config.connect,
            config.namespace
        );
        Ok(Self {
            shared,
            session: Some(session),
            token: Some(token),
            runtime: Some(runtime),
            system_id,
        })
    }

    /// A tap for [`crate::router::GcsLinks::add_tap`]; any number may exist.
    pub fn tap(&self) -> MirrorTap {
        MirrorTap {
            shared: self.shared.clone(),
        }
    }

    /// The vehicle's system id.
    pub fn system_id(&self) -> u8 {
        self.system_id
    }

    /// Samples published and dropped, and commands received, since the mirror started.
    pub fn stats(&self) -> MirrorStats {
        self.shared.stats()
    }

    /// The status the queryable answers with.
    pub fn status(&self) -> VehicleStatus {
        let s = self.shared.stats();
        let mut t = self
            .shared
            .tracker
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        t.set_counters(s.published, s.dropped);
        t.status().clone()
    }

    /// Labels later pose samples with `source`.
    pub fn set_pose_source(&self, source: &str) {
        self.shared
            .tracker
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .set_source(source);
    }

    /// Waits (up to `timeout`) until everything queued so far is published.
    pub fn flush(&self, timeout: Duration) -> bool {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let s = self.shared.stats();
            if s.published + s.dropped + s.errors >= s.queued {
                return true;
            }
            if std::time::Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

impl Drop for Mirror {
    fn drop(&mut self) {
        self.shared.closed.store(true, Ordering::Relaxed);
        self.shared.wake.notify_one();
        if let Some(rt) = self.runtime.take() {
            if let Some(token) = self.token.take() {
                let _ = block(&rt, async {
                    tokio::time::timeout(Duration::from_secs(1), token.undeclare()).await
                });
            }
            if let Some(session) = self.session.take() {
                let _ = block(&rt, async {
                    tokio::time::timeout(Duration::from_secs(2), session.close()).await
                });
            }
            rt.shutdown_timeout(Duration::from_secs(1));
        }
    }
}

/// Queues what the vehicle sends for the mirror. Never blocks: a short lock on the queue, a
/// copy of the message, a wake-up.
pub struct MirrorTap {
    shared: Arc<Shared>,
}

impl Tap for MirrorTap {
    fn sent(&mut self, header: &MavHeader, msg: &MavMessage, frame: &[u8]) {
        if self.shared.closed.load(Ordering::Relaxed) {
            return;
        }
        let item = Item {
            header: *header,
            msg: msg.clone(),
            frame: frame.to_vec(),
            unix_s: unix_now_s(),
        };
        let (was_empty, dropped) = {
            let mut q = self
                .shared
                .queue
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            (q.is_empty(), q.push(item))
        };
        self.shared.queued.fetch_add(1, Ordering::Relaxed);
        if dropped.is_some() {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        }
        // The publishing task drains everything it finds, so it needs waking (a syscall
        // when it sleeps) only for the first message after it emptied the queue.
        if was_empty {
            self.shared.wake.notify_one();
        }
    }
}

fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn status_json(shared: &Shared) -> String {
    let s = shared.stats();
    let mut t = shared
        .tracker
        .lock()
        .unwrap_or_else(PoisonError::into_inner);
    t.set_counters(s.published, s.dropped);
    serde_json::to_string(t.status()).unwrap_or_default()
}

/// The JSON the mirror publishes for one message: `{header, message}`.
pub fn message_json(header: &MavHeader, msg: &MavMessage) -> serde_json::Value {
    serde_json::json!({ "header": header, "message": msg })
}

/// The JSON key of one message: `mavlink/{sysid}/{compid}/{NAME}` under `namespace`.
pub fn message_key(namespace: &str, header: &MavHeader, msg: &MavMessage) -> String {
    prefixed(
        namespace,
        &format!(
            "mavlink/{}/{}/{}",
            header.system_id,
            header.component_id,
            msg.message_name()
        ),
    )
}

async fn publish_loop(
    session: zenoh::Session,
    shared: Arc<Shared>,
    namespace: String,
    system_id: u8,
) {
    let json_encoding = Encoding::APPLICATION_JSON.with_schema("mavlink");
    let raw = match session
        .declare_publisher(prefixed(&namespace, RAW_KEY))
        .encoding(Encoding::APPLICATION_OCTET_STREAM.with_schema("mavlink"))
        .congestion_control(CongestionControl::Block)
        .await
    {
        Ok(p) => p,
        Err(e) => {
            tracing::error!("zenoh mirror: declaring {RAW_KEY}: {e}");
            return;
        }
    };
    let pose_key = prefixed(&namespace, &format!("blimp/{system_id}/pose"));
    let mut publishers: HashMap<String, zenoh::pubsub::Publisher<'static>> = HashMap::new();
    let mut batch = Vec::new();
    loop {
        {
            let mut q = shared.queue.lock().unwrap_or_else(PoisonError::into_inner);
            q.drain_into(&mut batch);
        }
        if batch.is_empty() {
            if shared.closed.load(Ordering::Relaxed) {
                return;
            }
            shared.wake.notified().await;
            continue;
        }
        for item in batch.drain(..) {
            let pose = shared
                .tracker
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .update(&item.msg, item.unix_s);
            let key = message_key(&namespace, &item.header, &item.msg);
            if !publishers.contains_key(&key) {
                match session
                    .declare_publisher(key.clone())
                    .encoding(json_encoding.clone())
                    .congestion_control(CongestionControl::Block)
                    .await
                {
                    Ok(p) => {
                        publishers.insert(key.clone(), p);
                    }
                    Err(e) => {
                        tracing::warn!("zenoh mirror: declaring {key}: {e}");
                        shared.errors.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                }
            }
            let mut ok = raw.put(item.frame).await.is_ok();
            if let Some(p) = publishers.get(&key) {
                let json = message_json(&item.header, &item.msg).to_string();
                ok &= p.put(json).await.is_ok();
            }
            if let Some(pose) = pose
                && let Ok(json) = serde_json::to_string(&pose)
            {
                ok &= session
                    .put(pose_key.clone(), json)
                    .encoding(Encoding::APPLICATION_JSON)
                    .await
                    .is_ok();
            }
            if ok {
                shared.published.fetch_add(1, Ordering::Relaxed);
            } else {
                shared.errors.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// Runs a Zenoh builder (an `IntoFuture`) to completion on `rt`.
pub(crate) fn block<F: std::future::IntoFuture>(rt: &tokio::runtime::Runtime, f: F) -> F::Output {
    rt.block_on(f.into_future())
}
