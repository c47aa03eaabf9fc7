//! Persistence: the key and the newest timestamp in the state directory ([`SigningStore`]).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::*;
use crate::store::{StateDir, StoreError};

/// What the state directory keeps about signing (`signing.json`, mode 0600).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoredSigning {
    /// Every timestamp signed after a restart is later than this, 10 µs since 2015 (written
    /// ahead of use, [`TIMESTAMP_RESERVE_TICKS`] at a time).
    pub timestamp: u64,
    /// The key SETUP_SIGNING installed, 64 hex characters; `None`: the `--signing-key` file's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// Fingerprint of the `--signing-key` key that `key` replaced: while the file still holds
    /// that key, `key` wins; once the file holds another key, the file wins.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replaces: Option<String>,
}

/// Errors of the signing state file.
#[derive(Debug, thiserror::Error)]
pub enum SigningStoreError {
    /// The file could not be read.
    #[error("reading signing state {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        #[source]
        source: std::io::Error,
    },
    /// The file does not parse. It is left in place: it may hold the only copy of a key.
    #[error(
        "signing state {path} is corrupt ({reason}); fix it or remove it (a key SETUP_SIGNING set is then lost)"
    )]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Writing it failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The signing state file in a state directory.
#[derive(Clone, Debug)]
pub struct SigningStore {
    dir: StateDir,
}

impl SigningStore {
    /// The signing state of `dir`.
    pub fn new(dir: StateDir) -> Self {
        Self { dir }
    }

    /// The file's path.
    pub fn path(&self) -> PathBuf {
        self.dir.path().join(STATE_FILE)
    }

    /// Reads the state; `None` if there is none yet. A key in it is checked; a file others can
    /// read is logged as a warning.
    pub fn load(&self) -> Result<Option<StoredSigning>, SigningStoreError> {
        let path = self.path();
        let text = match std::fs::read(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => return Err(SigningStoreError::Io { path, source }),
        };
        let corrupt = |reason: String| SigningStoreError::Corrupt {
            path: path.clone(),
            reason,
        };
        let state: StoredSigning =
            serde_json::from_slice(&text).map_err(|e| corrupt(e.to_string()))?;
        if let Some(key) = &state.key {
            SigningKey::parse_hex(key.as_bytes()).map_err(|e| corrupt(format!("key: {e}")))?;
        }
        if let Some(warning) = permissions_warning(&path) {
            tracing::warn!("{warning}");
        }
        Ok(Some(state))
    }

    /// Writes the state atomically, mode 0600.
    pub fn save(&self, state: &StoredSigning) -> Result<(), StoreError> {
        let json = serde_json::to_vec_pretty(state).unwrap_or_default();
        self.dir.write_atomic_private(STATE_FILE, &json)
    }
}
