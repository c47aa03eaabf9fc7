//! The state directory's writer thread: the control loop hands it plans and parameters without
//! waiting, and learns when each is on disk.
//!
//! - [`StateWriter::submit`] never blocks: the request goes into a bounded channel, or, while
//!   the channel is full, waits on the control thread (one slot per file, newest content
//!   wins) and is sent by a later [`submit`](StateWriter::submit) or
//!   [`poll`](StateWriter::poll). Nothing is dropped.
//! - The thread coalesces: of everything queued for one file only the newest content is
//!   written, and that one write confirms every token it replaced.
//! - Each write is atomic and durable ([`StateDir::write_atomic`]: temporary file, fsync,
//!   rename, fsync of the directory) before its tokens are reported, through
//!   [`poll`](StateWriter::poll), as [`Completion`]s; a failed write reports its error to every
//!   token it covered.
//!
//! ```
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use std::collections::BTreeMap;
//! use std::time::Duration;
//! use link::store::StateDir;
//! use link::store::writer::StateWriter;
//! use vehicle::PersistRequest;
//!
//! let dir = tempfile::tempdir()?;
//! let store = StateDir::open(dir.path())?;
//! let mut writer = StateWriter::spawn(store.clone())?;
//! let params = BTreeMap::from([("DIST_KP".to_string(), 0.25)]);
//! writer.submit(1, PersistRequest::Params(params.clone()));
//! let done = writer.finish(Duration::from_secs(5));
//! assert_eq!(done[0].token, 1);
//! assert!(done[0].result.is_ok());
//! assert_eq!(store.load_params()?, Some(params));
//! # Ok(())
//! # }
//! ```

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use missions::MissionType;

use super::StateDir;
use vehicle::PersistRequest;

/// Requests the channel to the writer thread holds; more wait on the control thread,
/// coalesced per file.
pub const QUEUE_CAPACITY: usize = 64;

/// Files of the state directory: the three plans, then the parameters.
const FILES: usize = 4;

/// A request is on disk (`Ok`) or could not be written (`Err` with the reason, naming the
/// file).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Completion {
    /// The token the request was submitted with.
    pub token: u64,
    /// The outcome of the write that covered it.
    pub result: Result<(), String>,
}

/// One write: the newest content for one file and every token it answers, oldest first.
#[derive(Debug)]
struct Job {
    tokens: Vec<u64>,
    request: PersistRequest,
}

impl Job {
    /// Folds a newer request for the same file into this one.
    fn absorb(&mut self, newer: Job) {
        self.tokens.extend(newer.tokens);
        self.request = newer.request;
    }
}

fn file_index(request: &PersistRequest) -> usize {
    match request {
        PersistRequest::Plan { mission_type, .. } => mission_type.index(),
        PersistRequest::Params(_) => MissionType::ALL.len(),
    }
}

/// Puts `job` into its file's slot, coalescing with what is there.
fn merge(slots: &mut [Option<Job>; FILES], job: Job) {
    match &mut slots[file_index(&job.request)] {
        Some(older) => older.absorb(job),
        slot @ None => *slot = Some(job),
    }
}

/// The background writer of a [`StateDir`]; see the [module docs](self).
#[derive(Debug)]
pub struct StateWriter {
    jobs: Option<SyncSender<Job>>,
    /// Requests the channel had no room for, one per file (index: [`file_index`]).
    waiting: [Option<Job>; FILES],
    /// Completions made on this side (the thread is gone).
    failed: VecDeque<Completion>,
    done: Receiver<Completion>,
    /// Tokens submitted and not yet reported by [`poll`](Self::poll).
    outstanding: usize,
    writes: Arc<AtomicU64>,
    thread: Option<JoinHandle<()>>,
}

impl StateWriter {
    /// Starts the writer thread for `dir`.
    pub fn spawn(dir: StateDir) -> std::io::Result<Self> {
        Self::spawn_with(dir, QUEUE_CAPACITY, None)
    }

    /// `gate`: the thread waits for it before its first write (tests: fill the queue first).
    fn spawn_with(
        dir: StateDir,
        capacity: usize,
        gate: Option<Receiver<()>>,
    ) -> std::io::Result<Self> {
        let (jobs, job_rx) = mpsc::sync_channel::<Job>(capacity);
        let (done_tx, done) = mpsc::channel();
        let writes = Arc::new(AtomicU64::new(0));
        let counter = Arc::clone(&writes);
        let thread = std::thread::Builder::new()
            .name("state-dir-writer".into())
            .spawn(move || {
                if let Some(gate) = gate {
                    let _ = gate.recv();
                }
                run(&dir, &job_rx, &done_tx, &counter);
            })?;
        Ok(Self {
            jobs: Some(jobs),
            waiting: Default::default(),
            failed: VecDeque::new(),
            done,
            outstanding: 0,
            writes,
            thread: Some(thread),
        })
    }

    /// Hands `request` to the writer under `token`; never blocks. The token is reported by
    /// [`poll`](Self::poll) once the content (or newer content for the same file) is on disk.
    pub fn submit(&mut self, token: u64, request: PersistRequest) {
        self.outstanding += 1;
        merge(
            &mut self.waiting,
            Job {
                tokens: vec![token],
                request,
            },
        );
        self.send_waiting();
    }

    /// The next finished token, if any (never blocks); also retries sending requests that
    /// found the queue full.
    pub fn poll(&mut self) -> Option<Completion> {
        self.send_waiting();
        let c = self
            .failed
            .pop_front()
            .or_else(|| self.done.try_recv().ok())?;
        self.outstanding = self.outstanding.saturating_sub(1);
        Some(c)
    }

    /// Tokens submitted and not yet reported.
    pub fn outstanding(&self) -> usize {
        self.outstanding
    }

    /// Files written so far (one write may confirm many tokens).
    pub fn writes(&self) -> u64 {
        self.writes.load(Ordering::Relaxed)
    }

    /// Waits at most `timeout` for every outstanding token and stops the thread; returns the
    /// completions not yet polled. Tokens still unwritten at the deadline are not reported
    /// (their writes may still finish while the process lives).
    pub fn finish(mut self, timeout: Duration) -> Vec<Completion> {
        let deadline = Instant::now() + timeout;
        let mut out = Vec::new();
        while self.outstanding > 0 {
            if let Some(c) = self.poll() {
                out.push(c);
                continue;
            }
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            // Short waits, so that requests still waiting for room are sent meanwhile.
            let wait = (deadline - now).min(Duration::from_millis(10));
            match self.done.recv_timeout(wait) {
                Ok(c) => {
                    self.outstanding -= 1;
                    out.push(c);
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    self.fail_waiting("the state directory writer stopped");
                    if self.failed.is_empty() {
                        break;
                    }
                }
            }
        }
        self.jobs = None;
        if self.outstanding == 0
            && let Some(t) = self.thread.take()
        {
            let _ = t.join();
        }
        if self.outstanding > 0 {
            tracing::error!(
                "state directory: {} write(s) unfinished after {:.1} s",
                self.outstanding,
                timeout.as_secs_f64()
            );
        }
        out
    }

    fn send_waiting(&mut self) {
        let Some(jobs) = &self.jobs else {
            self.fail_waiting("the state directory writer stopped");
            return;
        };
        let mut stopped = false;
        for slot in &mut self.waiting {
            let Some(job) = slot.take() else { continue };
            match jobs.try_send(job) {
                Ok(()) => {}
                Err(TrySendError::Full(job)) => *slot = Some(job),
                Err(TrySendError::Disconnected(job)) => {
                    *slot = Some(job);
                    stopped = true;
                }
            }
        }
        if stopped {
            self.fail_waiting("the state directory writer stopped");
        }
    }

    /// Reports every waiting token as failed (the thread is gone).
    fn fail_waiting(&mut self, why: &str) {
        for job in self.waiting.iter_mut().filter_map(Option::take) {
            for token in job.tokens {
                self.failed.push_back(Completion {
                    token,
                    result: Err(why.to_string()),
                });
            }
        }
    }
}

/// The thread: takes everything queued, keeps the newest content per file, writes each file,
/// reports every token it covered; until the sending side is dropped.
fn run(dir: &StateDir, jobs: &Receiver<Job>, done: &mpsc::Sender<Completion>, writes: &AtomicU64) {
    while let Ok(first) = jobs.recv() {
        let mut batch: [Option<Job>; FILES] = Default::default();
        merge(&mut batch, first);
        while let Ok(job) = jobs.try_recv() {
            merge(&mut batch, job);
        }
        for job in batch.into_iter().flatten() {
            let result = match &job.request {
                PersistRequest::Plan { mission_type, plan } => dir.save_plan(*mission_type, plan),
                PersistRequest::Params(values) => dir.save_params(values),
            }
            .map_err(|e| e.to_string());
            writes.fetch_add(1, Ordering::Relaxed);
            if let Err(e) = &result {
                tracing::error!("state directory: {e}");
            }
            for token in job.tokens {
                if done
                    .send(Completion {
                        token,
                        result: result.clone(),
                    })
                    .is_err()
                {
                    return;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;
    use std::fs;

    use missions::{RawItem, StoredPlan};

    use super::*;

    fn params(kp: f64) -> PersistRequest {
        PersistRequest::Params(BTreeMap::from([("DIST_KP".to_string(), kp)]))
    }

    fn plan(z: f32) -> StoredPlan {
        StoredPlan::new(vec![RawItem {
            seq: 0,
            frame: 1,
            command: 16,
            current: true,
            autocontinue: true,
            params: [0.0, f32::INFINITY, f32::NEG_INFINITY, f32::NAN],
            x: 1,
            y: 2,
            z,
            mission_type: MissionType::Mission,
        }])
    }

    fn mission(z: f32) -> PersistRequest {
        PersistRequest::Plan {
            mission_type: MissionType::Mission,
            plan: plan(z),
        }
    }

    fn drain(w: StateWriter) -> Vec<Completion> {
        w.finish(Duration::from_secs(10))
    }

    #[test]
    fn queued_requests_for_one_file_are_written_once_and_confirm_every_token() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = StateDir::open(dir.path()).expect("open");
        let (open_gate, gate) = mpsc::channel();
        let mut w = StateWriter::spawn_with(store.clone(), 2, Some(gate)).expect("spawn");
        for token in 1..=100 {
            w.submit(token, params(token as f64 / 100.0));
        }
        // The channel holds two; the other 98 wait coalesced on this side.
        assert_eq!(w.outstanding(), 100);
        assert!(w.waiting[3].as_ref().is_some_and(|j| j.tokens.len() == 98));
        open_gate.send(()).expect("gate");
        let writes = Arc::clone(&w.writes);
        let done = drain(w);
        let tokens: Vec<u64> = done.iter().map(|c| c.token).collect();
        assert_eq!(
            tokens,
            (1..=100).collect::<Vec<_>>(),
            "every token, in order"
        );
        assert!(done.iter().all(|c| c.result.is_ok()));
        let n = writes.load(Ordering::Relaxed);
        assert!((1..=2).contains(&n), "100 requests in {n} writes");
        let saved = store.load_params().expect("load").expect("saved");
        assert_eq!(saved["DIST_KP"], 1.0, "the newest content is on disk");
    }

    #[test]
    fn completions_come_once_per_token_in_order_per_file_and_files_hold_the_newest() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = StateDir::open(dir.path()).expect("open");
        let mut w = StateWriter::spawn(store.clone()).expect("spawn");
        let mut polled = Vec::new();
        for token in 1..=40u64 {
            if token % 2 == 0 {
                w.submit(token, params(token as f64 / 100.0));
            } else {
                w.submit(token, mission(token as f32));
            }
            polled.extend(std::iter::from_fn(|| w.poll()));
        }
        polled.extend(drain(w));
        let mut tokens: Vec<u64> = polled.iter().map(|c| c.token).collect();
        for parity in [0, 1] {
            let per_file: Vec<u64> = tokens.iter().copied().filter(|t| t % 2 == parity).collect();
            assert!(per_file.windows(2).all(|w| w[0] < w[1]), "{per_file:?}");
        }
        tokens.sort_unstable();
        assert_eq!(tokens, (1..=40).collect::<Vec<_>>());
        assert!(polled.iter().all(|c| c.result.is_ok()));
        assert_eq!(
            store.load_params().expect("load").expect("saved")["DIST_KP"],
            0.4
        );
        assert_eq!(
            store.load_plan(MissionType::Mission).expect("load"),
            Some(plan(39.0)),
            "bit for bit, infinities and NaN included"
        );
    }

    #[test]
    fn a_failed_write_reports_its_error_to_every_token_it_covers() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = StateDir::open(dir.path()).expect("open");
        // A non-empty directory where the plan file goes: the rename fails, even for root.
        fs::create_dir_all(dir.path().join("mission.json").join("x")).expect("block");
        let (open_gate, gate) = mpsc::channel();
        let mut w = StateWriter::spawn_with(store.clone(), 8, Some(gate)).expect("spawn");
        for token in 1..=5 {
            w.submit(token, mission(token as f32));
        }
        w.submit(6, params(0.5));
        open_gate.send(()).expect("gate");
        let done = drain(w);
        assert_eq!(done.len(), 6);
        for c in &done {
            if c.token == 6 {
                assert_eq!(c.result, Ok(()), "the parameters still save");
            } else {
                let err = c.result.as_ref().expect_err("the plan write failed");
                assert!(err.contains("mission.json"), "{err}");
            }
        }
        let left: Vec<_> = fs::read_dir(dir.path())
            .expect("list")
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        assert!(
            left.iter().all(|n| !n.contains(".tmp-")),
            "no temporary file left: {left:?}"
        );
    }

    #[test]
    fn non_finite_parameters_are_refused_with_their_name() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = StateDir::open(dir.path()).expect("open");
        let mut w = StateWriter::spawn(store.clone()).expect("spawn");
        w.submit(
            1,
            PersistRequest::Params(BTreeMap::from([("HGT_KP".to_string(), f64::INFINITY)])),
        );
        let done = drain(w);
        let err = done[0].result.as_ref().expect_err("refused");
        assert!(err.contains("HGT_KP") && err.contains("inf"), "{err}");
        assert_eq!(store.load_params().expect("load"), None, "nothing written");
    }
}
