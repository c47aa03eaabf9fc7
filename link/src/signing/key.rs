//! Signing keys: the 32-byte secret, its text and file forms, and the key file's permissions.

use std::fmt;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::*;

/// A 32-byte MAVLink 2 signing key. Its `Debug` output shows a fingerprint, never the key.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey(pub(super) [u8; KEY_LEN]);

impl fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "SigningKey(fingerprint {})", self.fingerprint())
    }
}

/// Why text is not a signing key.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum KeyFormatError {
    /// Not 64 characters once surrounding whitespace is removed.
    #[error(
        "expected 64 hex characters (a 32-byte key) and nothing else but whitespace around them, found {found} characters"
    )]
    Length {
        /// Characters found (bytes, after trimming whitespace).
        found: usize,
    },
    /// A character that is not a hex digit.
    #[error("character {character:?} at position {position} is not a hex digit")]
    NotHex {
        /// The offending character.
        character: char,
        /// Its index among the 64, from 0.
        position: usize,
    },
    /// All 32 bytes zero: SETUP_SIGNING uses it to switch signing off, so it is not a key.
    #[error("the all-zero key is not a key (SETUP_SIGNING uses it to switch signing off)")]
    Zero,
}

/// Why a key file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    /// The file could not be read.
    #[error("cannot read signing key file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        #[source]
        source: std::io::Error,
    },
    /// The file does not hold a key.
    #[error("signing key file {path}: {source}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with its content.
        #[source]
        source: KeyFormatError,
    },
}

/// A key read from a file, and a warning if others can read the file.
#[derive(Clone, Debug)]
pub struct KeyFile {
    /// The key.
    pub key: SigningKey,
    /// Set when group or others have any access to the file (its mode is not 0600 or 0400).
    pub warning: Option<String>,
}

impl SigningKey {
    /// The key with these bytes.
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// The key MAVProxy's `signing setup PASSPHRASE` derives: SHA-256 of the passphrase.
    pub fn from_passphrase(passphrase: &str) -> Self {
        Self(Sha256::digest(passphrase.as_bytes()).into())
    }

    /// The key's bytes.
    pub fn as_bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// Parses 64 hex characters (either case), with any whitespace around them.
    pub fn parse_hex(text: &[u8]) -> Result<Self, KeyFormatError> {
        let text = text.trim_ascii();
        if text.len() != 2 * KEY_LEN {
            return Err(KeyFormatError::Length { found: text.len() });
        }
        let mut bytes = [0u8; KEY_LEN];
        hex::decode_to_slice(text, &mut bytes).map_err(|e| match e {
            hex::FromHexError::InvalidHexCharacter { c, index } => KeyFormatError::NotHex {
                character: c,
                position: index,
            },
            hex::FromHexError::OddLength | hex::FromHexError::InvalidStringLength => {
                KeyFormatError::Length { found: text.len() }
            }
        })?;
        if bytes == [0; KEY_LEN] {
            return Err(KeyFormatError::Zero);
        }
        Ok(Self(bytes))
    }

    /// The key as 64 lowercase hex characters (the key file format).
    pub fn to_hex(&self) -> String {
        hex::encode(self.0)
    }

    /// A short, non-secret name for the key: 16 hex characters of a hash of it. Two keys with
    /// the same fingerprint are the same key (for all practical purposes).
    pub fn fingerprint(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"blimp signing key fingerprint\0");
        h.update(self.0);
        hex::encode(&h.finalize()[..8])
    }

    /// Reads a key file: 64 hex characters, whitespace around them allowed (a trailing newline).
    pub fn load(path: &Path) -> Result<KeyFile, KeyError> {
        let text = std::fs::read(path).map_err(|source| KeyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let key = Self::parse_hex(&text).map_err(|source| KeyError::Format {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(KeyFile {
            key,
            warning: permissions_warning(path),
        })
    }
}

/// A warning when group or others have any access to `path` (a secret should be mode 0600).
pub fn permissions_warning(path: &Path) -> Option<String> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(path).ok()?.permissions().mode() & 0o777;
    (mode & 0o077 != 0).then(|| {
        format!(
            "{} holds a signing key but group or others can access it (mode {mode:04o}); chmod 600 it",
            path.display()
        )
    })
}
