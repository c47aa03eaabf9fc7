//! Configuration of the Zenoh mirror, and its translation to a [`zenoh::Config`].

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// The loopback endpoint the mirror listens on by default, and the one `blimp observe`
/// connects to by default.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// The Zenoh role of the session.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Talks to peers directly and accepts clients (the default).
    #[default]
    Peer,
    /// One session to a router or peer (`connect` must name it).
    Client,
    /// A router: routes for clients and other routers.
    Router,
}

impl ZenohMode {
    fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
            ZenohMode::Router => "router",
        }
    }
}

/// `[zenoh]` section: where and how the mirror publishes.
///
/// Defaults: on, peer mode, listening on [`DEFAULT_ENDPOINT`] (loopback only), no connect
/// endpoints, multicast scouting off, no namespace, a queue of 1024 messages.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MirrorConfig {
    /// Mirror at all.
    pub enabled: bool,
    /// Zenoh mode.
    pub mode: ZenohMode,
    /// Endpoints to listen on (`tcp/HOST:PORT`; port 0 picks a free one).
    pub listen: Vec<String>,
    /// Endpoints to connect to (a zenohd router, an observer, another blimp).
    pub connect: Vec<String>,
    /// Multicast scouting (finds peers on the LAN; off by default).
    pub multicast_scouting: bool,
    /// Prefix of every key (`fleet-a` gives `fleet-a/mavlink/1/1/HEARTBEAT`); empty: none.
    pub namespace: String,
    /// A Zenoh JSON5 configuration file. It is the base; the fields above are applied on top
    /// where they differ from their defaults (mode, listen, connect, multicast_scouting).
    pub config_file: Option<PathBuf>,
    /// Messages queued between the control loop and the Zenoh session; on overflow the oldest
    /// is dropped (and counted).
    pub queue_capacity: usize,
}

impl Default for MirrorConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            mode: ZenohMode::Peer,
            listen: vec![DEFAULT_ENDPOINT.to_string()],
            connect: Vec::new(),
            multicast_scouting: false,
            namespace: String::new(),
            config_file: None,
            queue_capacity: 1024,
        }
    }
}

impl MirrorConfig {
    /// The key `rest` under the namespace.
    pub fn key(&self, rest: &str) -> String {
        prefixed(&self.namespace, rest)
    }

    /// The Zenoh session configuration.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, zenoh::Error> {
        session_config(
            self.config_file.as_deref(),
            self.mode,
            &self.listen,
            &self.connect,
            self.multicast_scouting,
        )
    }
}

/// `rest` under `namespace` (none when empty).
pub fn prefixed(namespace: &str, rest: &str) -> String {
    let ns = namespace.trim_matches('/');
    if ns.is_empty() {
        rest.to_string()
    } else {
        format!("{ns}/{rest}")
    }
}

/// Builds a session configuration: a JSON5 file (or Zenoh's defaults) with mode, endpoints and
/// scouting applied on top. Without a file, every value given here is applied; with one, only
/// non-empty endpoint lists (mode and scouting still apply).
pub fn session_config(
    file: Option<&std::path::Path>,
    mode: ZenohMode,
    listen: &[String],
    connect: &[String],
    multicast_scouting: bool,
) -> Result<zenoh::Config, zenoh::Error> {
    let mut c = match file {
        Some(path) => zenoh::Config::from_file(path)?,
        None => zenoh::Config::default(),
    };
    c.insert_json5("mode", &format!("\"{}\"", mode.as_str()))?;
    if file.is_none() || !listen.is_empty() {
        c.insert_json5("listen/endpoints", &serde_json::to_string(listen)?)?;
    }
    if file.is_none() || !connect.is_empty() {
        c.insert_json5("connect/endpoints", &serde_json::to_string(connect)?)?;
    }
    c.insert_json5(
        "scouting/multicast/enabled",
        if multicast_scouting { "true" } else { "false" },
    )?;
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_loopback_peer_without_scouting() {
        let c = MirrorConfig::default();
        assert!(c.enabled);
        assert_eq!(c.mode, ZenohMode::Peer);
        assert_eq!(c.listen, vec![DEFAULT_ENDPOINT.to_string()]);
        assert!(!c.multicast_scouting);
        assert!(c.zenoh_config().is_ok());
    }

    #[test]
    fn parses_a_section_and_rejects_unknown_fields() {
        let c: MirrorConfig =
            serde_json::from_str(r#"{"mode":"client","connect":["tcp/10.0.0.1:7447"]}"#)
                .expect("parses");
        assert_eq!(c.mode, ZenohMode::Client);
        assert_eq!(c.listen, vec![DEFAULT_ENDPOINT.to_string()]);
        assert!(serde_json::from_str::<MirrorConfig>(r#"{"lissen":[]}"#).is_err());
    }

    #[test]
    fn namespace_prefixes_keys() {
        assert_eq!(prefixed("", "blimp/1/pose"), "blimp/1/pose");
        assert_eq!(
            prefixed("/fleet-a/", "blimp/1/pose"),
            "fleet-a/blimp/1/pose"
        );
    }
}
