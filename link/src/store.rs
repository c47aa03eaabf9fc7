//! The state directory: mission, fence, rally plans and parameters, persisted so they survive
//! a restart. Every write is atomic (temporary file, fsync, rename, fsync of the directory); a
//! corrupt file is reported clearly and moved aside (`NAME.corrupt-UNIXTIME`), never silently
//! replaced or deleted. Temporary files left by a process killed mid-write (`.NAME.tmp-PID`)
//! are removed when the directory is opened; one process uses a state directory at a time.
//!
//! [`writer::StateWriter`] does the writing on a background thread, so the control loop never
//! waits for the disk.

pub mod writer;

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use missions::{MissionType, StoredPlan};

/// Errors of the state directory.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// File system trouble.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done.
        action: &'static str,
        /// Which file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// A value that JSON cannot hold exactly (a non-finite parameter) was refused.
    #[error("{name} = {value} cannot be stored: parameters must be finite")]
    NonFinite {
        /// The parameter.
        name: String,
        /// Its value.
        value: f64,
    },
    /// A file could not be parsed; it was moved aside.
    #[error("{path} is corrupt ({reason}); moved aside to {moved_to}")]
    Corrupt {
        /// Which file.
        path: PathBuf,
        /// Parse error.
        reason: String,
        /// Where it is now.
        moved_to: PathBuf,
    },
}

/// A state directory.
#[derive(Clone, Debug)]
pub struct StateDir {
    root: PathBuf,
}

fn plan_file(t: MissionType) -> &'static str {
    match t {
        MissionType::Mission => "mission.json",
        MissionType::Fence => "fence.json",
        MissionType::Rally => "rally.json",
    }
}

const PARAMS_FILE: &str = "params.json";

impl StateDir {
    /// Opens (and creates) a state directory, removing the temporary files of writes that
    /// never finished (`.NAME.tmp-PID`: the process was killed between creating and renaming
    /// them; the file they were meant to replace is intact).
    pub fn open(root: &Path) -> Result<Self, StoreError> {
        fs::create_dir_all(root).map_err(|source| StoreError::Io {
            action: "creating",
            path: root.to_path_buf(),
            source,
        })?;
        let entries = fs::read_dir(root).map_err(|source| StoreError::Io {
            action: "listing",
            path: root.to_path_buf(),
            source,
        })?;
        for entry in entries.flatten() {
            let name = entry.file_name();
            if is_temp_name(&name.to_string_lossy()) {
                let path = entry.path();
                match fs::remove_file(&path) {
                    Ok(()) => tracing::info!("removed unfinished write {}", path.display()),
                    Err(e) => tracing::warn!("cannot remove {}: {e}", path.display()),
                }
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
        })
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// Writes `bytes` to `name` atomically.
    pub fn write_atomic(&self, name: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let path = self.root.join(name);
        let tmp = self.root.join(temp_name(name));
        let io = |action: &'static str, p: &Path| {
            let p = p.to_path_buf();
            move |source| StoreError::Io {
                action,
                path: p,
                source,
            }
        };
        let written = fs::File::create(&tmp)
            .map_err(io("creating", &tmp))
            .and_then(|mut f| {
                f.write_all(bytes).map_err(io("writing", &tmp))?;
                f.sync_all().map_err(io("syncing", &tmp))
            });
        if let Err(e) = written {
            let _ = fs::remove_file(&tmp);
            return Err(e);
        }
        if let Err(e) = fs::rename(&tmp, &path) {
            let _ = fs::remove_file(&tmp);
            return Err(io("renaming into", &path)(e));
        }
        // The rename is durable only once the directory is.
        let dir = fs::File::open(&self.root).map_err(io("opening", &self.root))?;
        dir.sync_all().map_err(io("syncing", &self.root))?;
        Ok(())
    }

    /// As [`write_atomic`](Self::write_atomic), for secrets: the file is created readable and
    /// writable by its owner only (mode 0600) before anything is written to it.
    pub fn write_atomic_private(&self, name: &str, bytes: &[u8]) -> Result<(), StoreError> {
        use std::os::unix::fs::OpenOptionsExt;
        let path = self.root.join(name);
        let tmp = self
            .root
            .join(format!(".{name}.tmp-{}", std::process::id()));
        let err = |action: &'static str, p: &Path| {
            let p = p.to_path_buf();
            move |source| StoreError::Io {
                action,
                path: p,
                source,
            }
        };
        // A temporary file left by a crash may be readable by others: never write into it.
        let _ = fs::remove_file(&tmp);
        let mut f = fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&tmp)
            .map_err(err("creating", &tmp))?;
        f.write_all(bytes).map_err(err("writing", &tmp))?;
        f.sync_all().map_err(err("syncing", &tmp))?;
        drop(f);
        fs::rename(&tmp, &path).map_err(err("renaming into", &path))?;
        if let Ok(dir) = fs::File::open(&self.root) {
            let _ = dir.sync_all();
        }
        Ok(())
    }

    fn read_json<T: serde::de::DeserializeOwned>(
        &self,
        name: &str,
    ) -> Result<Option<T>, StoreError> {
        let path = self.root.join(name);
        let text = match fs::read(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => {
                return Err(StoreError::Io {
                    action: "reading",
                    path,
                    source,
                });
            }
        };
        match serde_json::from_slice(&text) {
            Ok(v) => Ok(Some(v)),
            Err(e) => {
                let stamp = SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .map_or(0, |d| d.as_secs());
                let moved_to = self.root.join(format!("{name}.corrupt-{stamp}"));
                fs::rename(&path, &moved_to).map_err(|source| StoreError::Io {
                    action: "moving aside",
                    path: path.clone(),
                    source,
                })?;
                Err(StoreError::Corrupt {
                    path,
                    reason: e.to_string(),
                    moved_to,
                })
            }
        }
    }

    /// Saves a plan. Every float survives exactly, non-finite ones included (see
    /// [`missions::RawItem`]'s serialization).
    pub fn save_plan(&self, t: MissionType, plan: &StoredPlan) -> Result<(), StoreError> {
        self.write_atomic(plan_file(t), &plan_json(plan))
    }

    /// Loads a plan, `None` if never saved.
    pub fn load_plan(&self, t: MissionType) -> Result<Option<StoredPlan>, StoreError> {
        self.read_json(plan_file(t))
    }

    /// Saves parameters by name; a non-finite value is refused ([`StoreError::NonFinite`])
    /// and nothing is written.
    pub fn save_params(&self, params: &BTreeMap<String, f64>) -> Result<(), StoreError> {
        self.write_atomic(PARAMS_FILE, &params_json(params)?)
    }

    /// Loads parameters, `None` if never saved.
    pub fn load_params(&self) -> Result<Option<BTreeMap<String, f64>>, StoreError> {
        self.read_json(PARAMS_FILE)
    }
}

/// The temporary file a write of `name` goes through: `.NAME.tmp-PID`.
fn temp_name(name: &str) -> String {
    format!(".{name}.tmp-{}", std::process::id())
}

/// Whether `name` is a temporary file of [`StateDir::write_atomic`] (of any process).
fn is_temp_name(name: &str) -> bool {
    name.strip_prefix('.')
        .and_then(|rest| rest.rsplit_once(".tmp-"))
        .is_some_and(|(file, pid)| {
            !file.is_empty() && !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit())
        })
}

fn plan_json(plan: &StoredPlan) -> Vec<u8> {
    // A plan is integers, booleans and floats that serialize as numbers or strings: it cannot
    // fail to serialize.
    serde_json::to_vec_pretty(plan).unwrap_or_default()
}

fn params_json(params: &BTreeMap<String, f64>) -> Result<Vec<u8>, StoreError> {
    if let Some((name, value)) = params.iter().find(|(_, v)| !v.is_finite()) {
        return Err(StoreError::NonFinite {
            name: name.clone(),
            value: *value,
        });
    }
    Ok(serde_json::to_vec_pretty(params).unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_round_trip_and_corrupt_file_is_moved_aside() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = StateDir::open(dir.path()).expect("open");
        assert!(store.load_params().expect("empty").is_none());
        let mut p = BTreeMap::new();
        p.insert("DIST_KP".to_string(), 0.5);
        store.save_params(&p).expect("save");
        assert_eq!(store.load_params().expect("load"), Some(p));
        fs::write(dir.path().join(PARAMS_FILE), b"{ not json").expect("corrupt");
        let err = store.load_params().expect_err("corrupt");
        let StoreError::Corrupt { moved_to, .. } = &err else {
            panic!("{err}")
        };
        assert!(moved_to.exists(), "the corrupt file is kept");
        assert!(err.to_string().contains("params.json"));
        assert!(store.load_params().expect("gone").is_none());
    }

    #[test]
    fn open_removes_unfinished_writes_and_keeps_everything_else() {
        let dir = tempfile::tempdir().expect("tempdir");
        let keep = [
            "mission.json",
            ".hidden",
            ".mission.json.tmp-",
            "mission.json.tmp-12",
            ".mission.json.tmp-12x",
        ];
        for name in keep
            .iter()
            .chain(&[".mission.json.tmp-4242", ".params.json.tmp-7"])
        {
            fs::write(dir.path().join(name), b"{}").expect("write");
        }
        StateDir::open(dir.path()).expect("open");
        let mut left: Vec<String> = fs::read_dir(dir.path())
            .expect("list")
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        let mut want: Vec<String> = keep.iter().map(|s| s.to_string()).collect();
        want.sort();
        assert_eq!(left, want);
    }
}
