//! The observing side of the mirror: a Zenoh session that receives the raw frames of every
//! blimp and their liveliness, handed to a synchronous caller as [`ObserverEvent`]s.

use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use zenoh::sample::SampleKind;

use super::config::{DEFAULT_ENDPOINT, ZenohMode, prefixed, session_config};
use super::{MirrorError, RAW_KEY, VehicleStatus};

/// How an observer joins the Zenoh network.
#[derive(Clone, Debug, PartialEq)]
pub struct ObserverConfig {
    /// Zenoh mode (peer by default).
    pub mode: ZenohMode,
    /// Endpoints to connect to (default: [`DEFAULT_ENDPOINT`], a local blimp).
    pub connect: Vec<String>,
    /// Endpoints to listen on (for blimps that connect to the observer; default none).
    pub listen: Vec<String>,
    /// Multicast scouting.
    pub multicast_scouting: bool,
    /// Key prefix the blimps publish under.
    pub namespace: String,
    /// A Zenoh JSON5 configuration file as the base.
    pub config_file: Option<PathBuf>,
}

impl Default for ObserverConfig {
    fn default() -> Self {
        Self {
            mode: ZenohMode::Peer,
            connect: vec![DEFAULT_ENDPOINT.to_string()],
            listen: Vec::new(),
            multicast_scouting: false,
            namespace: String::new(),
            config_file: None,
        }
    }
}

/// What an observer receives.
#[derive(Clone, Debug, PartialEq)]
pub enum ObserverEvent {
    /// A raw MAVLink frame from `mavlink_raw/out`.
    Frame {
        /// Arrival, µs since the Unix epoch.
        unix_us: u64,
        /// The frame.
        bytes: Vec<u8>,
    },
    /// A blimp's liveliness token appeared.
    Online(u8),
    /// A blimp's liveliness token vanished.
    Offline(u8),
}

/// A running observer session. Dropping it closes the session.
pub struct Observer {
    session: Option<zenoh::Session>,
    subscriber: Option<zenoh::pubsub::Subscriber<()>>,
    liveliness: Option<zenoh::pubsub::Subscriber<()>>,
    runtime: Option<tokio::runtime::Runtime>,
    namespace: String,
    events: mpsc::Receiver<ObserverEvent>,
}

impl Observer {
    /// Opens the session and subscribes to the raw frames and the liveliness of every blimp.
    pub fn open(config: &ObserverConfig) -> Result<Self, MirrorError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("zenoh-observer")
            .enable_all()
            .build()?;
        let zconfig = session_config(
            config.config_file.as_deref(),
            config.mode,
            &config.listen,
            &config.connect,
            config.multicast_scouting,
        )?;
        let session = super::block(&runtime, zenoh::open(zconfig))?;
        let (tx, events) = mpsc::channel();
        let frames = tx.clone();
        let subscriber = super::block(
            &runtime,
            session
                .declare_subscriber(prefixed(&config.namespace, RAW_KEY))
                .callback(move |s| {
                    let _ = frames.send(ObserverEvent::Frame {
                        unix_us: unix_now_us(),
                        bytes: s.payload().to_bytes().into_owned(),
                    });
                }),
        )?;
        let ns = config.namespace.clone();
        let liveliness = super::block(
            &runtime,
            session
                .liveliness()
                .declare_subscriber(prefixed(&config.namespace, "blimp/*/online"))
                .history(true)
                .callback(move |s| {
                    let Some(id) = sysid_of(&ns, s.key_expr().as_str()) else {
                        return;
                    };
                    let _ = tx.send(match s.kind() {
                        SampleKind::Put => ObserverEvent::Online(id),
                        SampleKind::Delete => ObserverEvent::Offline(id),
                    });
                }),
        )?;
        Ok(Self {
            session: Some(session),
            subscriber: Some(subscriber),
            liveliness: Some(liveliness),
            runtime: Some(runtime),
            namespace: config.namespace.clone(),
            events,
        })
    }

    /// The next event, waiting up to `timeout`.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<ObserverEvent> {
        self.events.recv_timeout(timeout).ok()
    }

    /// The next event if one is waiting.
    pub fn try_recv(&self) -> Option<ObserverEvent> {
        self.events.try_recv().ok()
    }

    /// Asks every blimp (or one) for its status; replies that arrive within `timeout`.
    pub fn query_status(&self, system_id: Option<u8>, timeout: Duration) -> Vec<VehicleStatus> {
        let (Some(rt), Some(session)) = (&self.runtime, &self.session) else {
            return Vec::new();
        };
        let key = prefixed(
            &self.namespace,
            &match system_id {
                Some(id) => format!("blimp/{id}/status"),
                None => "blimp/*/status".to_string(),
            },
        );
        super::block(rt, async {
            let mut out = Vec::new();
            let Ok(replies) = session.get(key).timeout(timeout).await else {
                return out;
            };
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(sample) = reply.result()
                    && let Ok(text) = sample.payload().try_to_string()
                    && let Ok(status) = serde_json::from_str::<VehicleStatus>(&text)
                {
                    out.push(status);
                }
            }
            out
        })
    }

    /// The system ids whose liveliness tokens are present now.
    pub fn online(&self, timeout: Duration) -> Vec<u8> {
        let (Some(rt), Some(session)) = (&self.runtime, &self.session) else {
            return Vec::new();
        };
        let key = prefixed(&self.namespace, "blimp/*/online");
        super::block(rt, async {
            let mut out = Vec::new();
            let Ok(replies) = session.liveliness().get(key).timeout(timeout).await else {
                return out;
            };
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(sample) = reply.result()
                    && let Some(id) = sysid_of(&self.namespace, sample.key_expr().as_str())
                {
                    out.push(id);
                }
            }
            out.sort_unstable();
            out.dedup();
            out
        })
    }
}

impl Drop for Observer {
    fn drop(&mut self) {
        if let Some(rt) = self.runtime.take() {
            let sub = self.subscriber.take();
            let live = self.liveliness.take();
            let session = self.session.take();
            let _ = super::block(&rt, async {
                tokio::time::timeout(Duration::from_secs(2), async {
                    if let Some(s) = sub {
                        let _ = s.undeclare().await;
                    }
                    if let Some(s) = live {
                        let _ = s.undeclare().await;
                    }
                    if let Some(s) = session {
                        let _ = s.close().await;
                    }
                })
                .await
            });
            rt.shutdown_timeout(Duration::from_secs(1));
        }
    }
}

/// The system id in `[ns/]blimp/{id}/online`.
fn sysid_of(namespace: &str, key: &str) -> Option<u8> {
    let ns = namespace.trim_matches('/');
    let rest = if ns.is_empty() {
        key
    } else {
        key.strip_prefix(ns)?.strip_prefix('/')?
    };
    rest.strip_prefix("blimp/")?
        .strip_suffix("/online")?
        .parse()
        .ok()
}

fn unix_now_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

#[cfg(test)]
mod tests {
    use super::sysid_of;

    #[test]
    fn sysid_from_liveliness_key() {
        assert_eq!(sysid_of("", "blimp/7/online"), Some(7));
        assert_eq!(sysid_of("fleet", "fleet/blimp/12/online"), Some(12));
        assert_eq!(sysid_of("fleet", "blimp/12/online"), None);
        assert_eq!(sysid_of("", "blimp/x/online"), None);
    }
}
