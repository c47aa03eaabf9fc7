//! The `.tlog` telemetry log format of MAVProxy, QGroundControl and pymavlink.
//!
//! A tlog is a bare sequence of records, with no file header:
//!
//! ```text
//! | 8 bytes: big-endian u64, microseconds since the Unix epoch | one raw MAVLink frame (v1, v2 or signed v2) |
//! ```
//!
//! The frame's own length field delimits the record, so frames are stored verbatim, including
//! messages of other dialects. MAVProxy stores its link number in the two lowest bits of the
//! timestamp; [`TlogReader`] hands the timestamp back untouched.
//!
//! [`TlogReader`] does not check CRCs (a log may hold frames of dialects this build does not
//! know); [`RawFrame::decode`] does. A truncated last record (a crash while writing) or a record
//! that does not start with a MAVLink STX is reported as an error with its byte offset, after
//! which the iterator ends: without a sync marker in the timestamp, resynchronising inside a
//! tlog would be guesswork.
//!
//! ```
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use link::frame::encode;
//! use link::tlog::{TlogReader, TlogWriter};
//! use mavlink::dialects::common::{HEARTBEAT_DATA, MavMessage};
//! use mavlink::MavHeader;
//!
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("flight.tlog");
//! let header = MavHeader { system_id: 1, component_id: 1, sequence: 0 };
//! let mut writer = TlogWriter::create(&path)?;
//! writer.write(1_700_000_000_000_000, &encode(header, &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())))?;
//! writer.flush()?;
//! let records: Vec<_> = TlogReader::open(&path)?.collect::<Result<_, _>>()?;
//! assert_eq!(records[0].0, 1_700_000_000_000_000);
//! assert_eq!(records[0].1.message_id, 0);
//! # Ok(())
//! # }
//! ```

use std::fs::File;
use std::io::{self, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::frame::{FrameError, MAX_FRAME_LEN, RawFrame, wire_len};

/// Length of the timestamp that starts every record, in bytes.
pub const TIMESTAMP_LEN: usize = 8;

/// Bytes of a frame read before its length is known (STX, length, incompat flags).
const FRAME_PREFIX_LEN: usize = 3;

/// Errors reading or writing a tlog; each names the file, and the record's byte offset where
/// one applies.
#[derive(Debug, thiserror::Error)]
pub enum TlogError {
    /// The file could not be created or opened.
    #[error("cannot open tlog {path}")]
    Open {
        /// The tlog file.
        path: PathBuf,
        /// The operating system's reason.
        #[source]
        source: io::Error,
    },
    /// Reading or writing failed.
    #[error("I/O error on tlog {path} at byte {offset}")]
    Io {
        /// The tlog file.
        path: PathBuf,
        /// Byte offset of the record being read or written.
        offset: u64,
        /// The operating system's reason.
        #[source]
        source: io::Error,
    },
    /// The file ends in the middle of a record.
    #[error(
        "tlog {path} is truncated: the record at byte {offset} needs {needed} bytes, only {available} remain"
    )]
    Truncated {
        /// The tlog file.
        path: PathBuf,
        /// Byte offset of the incomplete record.
        offset: u64,
        /// Bytes the record needs (timestamp + frame, as far as known).
        needed: usize,
        /// Bytes present before the end of the file.
        available: usize,
    },
    /// The record does not hold a MAVLink frame (or the writer was handed something else).
    #[error("tlog {path}: bad MAVLink frame in the record at byte {offset}")]
    Frame {
        /// The tlog file.
        path: PathBuf,
        /// Byte offset of the record.
        offset: u64,
        /// What is wrong with the frame.
        #[source]
        source: FrameError,
    },
}

/// Records gathered before they go to the writer thread, bytes.
pub const BATCH_BYTES: usize = 16 * 1024;

/// A batch older than this (by the records' own timestamps) goes to the writer thread even if
/// not full, µs: a crash loses at most about this much of the log.
pub const BATCH_AGE_US: u64 = 500_000;

/// Batches the queue to the writer thread holds (at most 1 MiB of records waiting).
pub const QUEUE_BATCHES: usize = 64;

/// How long [`TlogWriter::flush`] waits for the writer thread.
const FLUSH_TIMEOUT: Duration = Duration::from_secs(5);

/// What the control thread hands the writer thread.
enum Chunk {
    Records(Vec<u8>),
    /// Write what came before, fsync, answer.
    Flush(mpsc::Sender<Result<(), (u64, io::Error)>>),
}

/// Tlog writer that never blocks its caller on the disk: [`write`](Self::write) gathers
/// records in memory ([`BATCH_BYTES`], [`BATCH_AGE_US`]) and hands full batches to a
/// background thread through a bounded queue ([`QUEUE_BATCHES`]). If the queue is full (the
/// disk has stalled for as long as it takes to fill it), the batch is dropped, whole records
/// only, and counted ([`dropped_records`](Self::dropped_records)); the log stays readable. A
/// write error on the thread is returned by the next [`write`](Self::write) or
/// [`flush`](Self::flush). Call [`flush`](Self::flush) before dropping it: dropping flushes
/// too (waiting at most 5 s), but cannot report an error.
pub struct TlogWriter {
    path: PathBuf,
    queue: Option<SyncSender<Chunk>>,
    batch: Vec<u8>,
    batch_records: u64,
    batch_started_us: Option<u64>,
    /// Bytes accepted (queued or in the batch), for error offsets.
    offset: u64,
    dropped_records: u64,
    /// The thread's first error: file offset and reason.
    failed: Arc<Mutex<Option<(u64, io::Error)>>>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for TlogWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlogWriter")
            .field("path", &self.path)
            .field("offset", &self.offset)
            .field("dropped_records", &self.dropped_records)
            .finish_non_exhaustive()
    }
}

impl TlogWriter {
    /// Creates (or truncates) the tlog at `path` and starts its writer thread.
    pub fn create(path: &Path) -> Result<Self, TlogError> {
        let open = |source| TlogError::Open {
            path: path.to_owned(),
            source,
        };
        let file = File::create(path).map_err(open)?;
        let (queue, rx) = mpsc::sync_channel(QUEUE_BATCHES);
        let failed = Arc::new(Mutex::new(None));
        let thread_failed = Arc::clone(&failed);
        let thread = std::thread::Builder::new()
            .name("tlog-writer".into())
            .spawn(move || write_batches(file, &rx, &thread_failed))
            .map_err(open)?;
        Ok(Self {
            path: path.to_owned(),
            queue: Some(queue),
            batch: Vec::with_capacity(BATCH_BYTES + MAX_FRAME_LEN + TIMESTAMP_LEN),
            batch_records: 0,
            batch_started_us: None,
            offset: 0,
            dropped_records: 0,
            failed,
            thread: Some(thread),
        })
    }

    /// Appends one record. `frame` must be exactly one complete MAVLink wire frame. Never waits
    /// for the disk.
    pub fn write(&mut self, unix_time_us: u64, frame: &[u8]) -> Result<(), TlogError> {
        match wire_len(frame) {
            Ok(Some(len)) if len == frame.len() => {}
            Ok(expected) => {
                return Err(self.frame_error(FrameError::Length {
                    expected: expected.unwrap_or(FRAME_PREFIX_LEN),
                    actual: frame.len(),
                }));
            }
            Err(source) => return Err(self.frame_error(source)),
        }
        self.check_thread()?;
        self.batch.extend_from_slice(&unix_time_us.to_be_bytes());
        self.batch.extend_from_slice(frame);
        self.batch_records += 1;
        self.offset += (TIMESTAMP_LEN + frame.len()) as u64;
        let started = *self.batch_started_us.get_or_insert(unix_time_us);
        if self.batch.len() >= BATCH_BYTES || unix_time_us.saturating_sub(started) >= BATCH_AGE_US {
            self.hand_over();
        }
        Ok(())
    }

    /// Records dropped because the writer thread fell behind.
    pub fn dropped_records(&self) -> u64 {
        self.dropped_records
    }

    /// Writes every record so far to the file and fsyncs it; waits for the writer thread (at
    /// most 5 s).
    pub fn flush(&mut self) -> Result<(), TlogError> {
        self.check_thread()?;
        if self.dropped_records > 0 {
            tracing::warn!(
                "tlog {}: {} records dropped (the disk fell behind)",
                self.path.display(),
                self.dropped_records
            );
        }
        let deadline = Instant::now() + FLUSH_TIMEOUT;
        let batch = self.take_batch();
        let (answer, answered) = mpsc::channel();
        let mut chunks = [Chunk::Records(batch), Chunk::Flush(answer)].into_iter();
        let mut next = chunks.next();
        let timed_out = || {
            io::Error::new(
                io::ErrorKind::TimedOut,
                "the tlog writer did not finish within 5 s",
            )
        };
        let gone = || io::Error::other("the tlog writer thread is gone");
        let mut result = Ok(());
        while let Some(chunk) = next.take() {
            let Some(queue) = &self.queue else {
                result = Err(gone());
                break;
            };
            match queue.try_send(chunk) {
                Ok(()) => next = chunks.next(),
                Err(TrySendError::Full(chunk)) if Instant::now() < deadline => {
                    next = Some(chunk);
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(TrySendError::Full(_)) => result = Err(timed_out()),
                Err(TrySendError::Disconnected(_)) => result = Err(gone()),
            }
        }
        let result = result.map_err(|e| (self.offset, e)).and_then(|()| {
            let left = deadline.saturating_duration_since(Instant::now());
            answered
                .recv_timeout(left)
                .map_err(|_| (self.offset, timed_out()))
        });
        result
            .and_then(|r| r)
            .map_err(|(offset, source)| TlogError::Io {
                path: self.path.clone(),
                offset,
                source,
            })
    }

    fn take_batch(&mut self) -> Vec<u8> {
        self.batch_records = 0;
        self.batch_started_us = None;
        std::mem::replace(
            &mut self.batch,
            Vec::with_capacity(BATCH_BYTES + MAX_FRAME_LEN + TIMESTAMP_LEN),
        )
    }

    /// Queues the batch, or drops it if the queue is full.
    fn hand_over(&mut self) {
        let records = self.batch_records;
        let batch = self.take_batch();
        let Some(queue) = &self.queue else { return };
        match queue.try_send(Chunk::Records(batch)) {
            Ok(()) => {}
            Err(TrySendError::Full(Chunk::Records(batch))) => {
                if self.dropped_records == 0 {
                    tracing::warn!(
                        "tlog {}: the disk is behind, dropping records",
                        self.path.display()
                    );
                }
                self.dropped_records += records;
                self.offset -= batch.len() as u64;
            }
            // The thread only stops after an error, which `check_thread` reports.
            Err(_) => {}
        }
    }

    /// The writer thread's error, if it had one.
    fn check_thread(&self) -> Result<(), TlogError> {
        let mut failed = self.failed.lock().unwrap_or_else(|e| e.into_inner());
        match failed.take() {
            Some((offset, source)) => {
                let err = TlogError::Io {
                    path: self.path.clone(),
                    offset,
                    source: io::Error::new(source.kind(), source.to_string()),
                };
                *failed = Some((offset, source));
                Err(err)
            }
            None => Ok(()),
        }
    }

    fn frame_error(&self, source: FrameError) -> TlogError {
        TlogError::Frame {
            path: self.path.clone(),
            offset: self.offset,
            source,
        }
    }
}

impl Drop for TlogWriter {
    fn drop(&mut self) {
        if self.check_thread().is_ok()
            && let Err(e) = self.flush()
        {
            tracing::error!("{e}");
        }
        // Closing the queue ends the thread once it has written what it holds.
        self.queue = None;
        if let Some(t) = self.thread.take()
            && t.is_finished()
        {
            let _ = t.join();
        }
    }
}

/// The writer thread: writes batches in order until the queue closes or a write fails.
fn write_batches(
    mut file: File,
    queue: &Receiver<Chunk>,
    failed: &Mutex<Option<(u64, io::Error)>>,
) {
    let mut offset = 0u64;
    for chunk in queue {
        let result = match chunk {
            Chunk::Records(bytes) => match file.write_all(&bytes) {
                Ok(()) => {
                    offset += bytes.len() as u64;
                    continue;
                }
                Err(e) => Err(e),
            },
            Chunk::Flush(answer) => {
                // A pipe or character device cannot be synced (EINVAL): nothing to wait for.
                let r = match file.sync_data() {
                    Err(e) if e.kind() == io::ErrorKind::InvalidInput => Ok(()),
                    r => r,
                };
                let _ = answer.send(
                    r.as_ref()
                        .map(|_| ())
                        .map_err(|e| (offset, io::Error::new(e.kind(), e.to_string()))),
                );
                r
            }
        };
        if let Err(e) = result {
            let mut slot = failed.lock().unwrap_or_else(|e| e.into_inner());
            *slot = Some((offset, e));
            return;
        }
    }
}

/// Iterator over the records of a tlog: `(unix_time_us, frame)`; see the [module docs](self).
#[derive(Debug)]
pub struct TlogReader {
    path: PathBuf,
    input: BufReader<File>,
    /// Byte offset of the next record.
    offset: u64,
    /// Set after the end of the file or the first error.
    done: bool,
}

impl TlogReader {
    /// Opens the tlog at `path` for reading.
    pub fn open(path: &Path) -> Result<Self, TlogError> {
        let file = File::open(path).map_err(|source| TlogError::Open {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self {
            path: path.to_owned(),
            input: BufReader::new(file),
            offset: 0,
            done: false,
        })
    }

    /// Reads one record; `Ok(None)` at a clean end of file.
    fn read_record(&mut self) -> Result<Option<(u64, RawFrame)>, TlogError> {
        let mut timestamp = [0u8; TIMESTAMP_LEN];
        match self.read_full(&mut timestamp)? {
            0 => return Ok(None),
            TIMESTAMP_LEN => {}
            available => return Err(self.truncated(TIMESTAMP_LEN + FRAME_PREFIX_LEN, available)),
        }
        let mut frame = vec![0u8; FRAME_PREFIX_LEN];
        let got = self.read_full(&mut frame)?;
        if got < FRAME_PREFIX_LEN {
            return Err(self.truncated(TIMESTAMP_LEN + FRAME_PREFIX_LEN, TIMESTAMP_LEN + got));
        }
        let len = match wire_len(&frame) {
            Ok(Some(len)) => len,
            // Unreachable with three bytes present; treat it as a bad frame, not a panic.
            Ok(None) => {
                return Err(self.bad_frame(FrameError::Length {
                    expected: MAX_FRAME_LEN,
                    actual: got,
                }));
            }
            Err(source) => return Err(self.bad_frame(source)),
        };
        frame.resize(len, 0);
        let got = self.read_full(&mut frame[FRAME_PREFIX_LEN..])?;
        if got < len - FRAME_PREFIX_LEN {
            return Err(self.truncated(TIMESTAMP_LEN + len, TIMESTAMP_LEN + FRAME_PREFIX_LEN + got));
        }
        let frame = RawFrame::from_bytes(frame).map_err(|source| self.bad_frame(source))?;
        self.offset += (TIMESTAMP_LEN + len) as u64;
        Ok(Some((u64::from_be_bytes(timestamp), frame)))
    }

    /// Fills `buf` as far as the file allows; returns the bytes read (less only at end of file).
    fn read_full(&mut self, buf: &mut [u8]) -> Result<usize, TlogError> {
        let mut filled = 0;
        while filled < buf.len() {
            match self.input.read(&mut buf[filled..]) {
                Ok(0) => break,
                Ok(n) => filled += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(TlogError::Io {
                        path: self.path.clone(),
                        offset: self.offset,
                        source,
                    });
                }
            }
        }
        Ok(filled)
    }

    fn truncated(&self, needed: usize, available: usize) -> TlogError {
        TlogError::Truncated {
            path: self.path.clone(),
            offset: self.offset,
            needed,
            available,
        }
    }

    fn bad_frame(&self, source: FrameError) -> TlogError {
        TlogError::Frame {
            path: self.path.clone(),
            offset: self.offset,
            source,
        }
    }
}

impl Iterator for TlogReader {
    type Item = Result<(u64, RawFrame), TlogError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let record = self.read_record();
        if !matches!(record, Ok(Some(_))) {
            self.done = true;
        }
        record.transpose()
    }
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::OpenOptionsExt as _;
    use std::time::Instant;

    use mavlink::MavHeader;
    use mavlink::dialects::common::{HEARTBEAT_DATA, MavMessage};

    use super::*;
    use crate::frame::encode;

    fn heartbeat(seq: u8) -> Vec<u8> {
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: seq,
        };
        encode(header, &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()))
    }

    #[test]
    fn a_stalled_disk_drops_whole_records_and_never_blocks_the_writer() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("stalled.tlog");
        // A FIFO nobody reads stands for a disk that stopped: the writer thread blocks once
        // the pipe's buffer is full.
        nix::unistd::mkfifo(&path, nix::sys::stat::Mode::S_IRWXU).expect("mkfifo");
        let reader = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(nix::libc::O_NONBLOCK)
            .open(&path)
            .expect("open the reading end");
        let mut writer = TlogWriter::create(&path).expect("create");
        let frame = heartbeat(0);
        let records = 200_000u64;
        let started = Instant::now();
        let mut slowest = Duration::ZERO;
        for i in 0..records {
            let t = Instant::now();
            writer.write(1_000 * i, &frame).expect("write");
            slowest = slowest.max(t.elapsed());
        }
        let total = started.elapsed();
        assert!(writer.dropped_records() > 0, "the queue filled");
        assert!(
            slowest < Duration::from_millis(50) && total < Duration::from_secs(5),
            "slowest write {slowest:?}, all {total:?}"
        );
        // Let the "disk" go on: everything not dropped arrives, as whole records.
        let drain = std::thread::spawn(move || {
            use std::io::Read as _;
            let mut reader = reader;
            let mut bytes = Vec::new();
            let mut buf = [0u8; 65536];
            let quiet_until = |t: Instant| t + Duration::from_millis(500);
            let mut until = quiet_until(Instant::now());
            while Instant::now() < until {
                match reader.read(&mut buf) {
                    Ok(0) | Err(_) => std::thread::sleep(Duration::from_millis(1)),
                    Ok(n) => {
                        bytes.extend_from_slice(&buf[..n]);
                        until = quiet_until(Instant::now());
                    }
                }
            }
            bytes
        });
        writer.flush().expect("flush once the disk is back");
        let dropped = writer.dropped_records();
        drop(writer);
        let bytes = drain.join().expect("drain");
        let record_len = (TIMESTAMP_LEN + frame.len()) as u64;
        assert_eq!(bytes.len() as u64 % record_len, 0, "whole records only");
        assert_eq!(bytes.len() as u64 / record_len + dropped, records);
        for record in bytes.chunks(record_len as usize) {
            assert_eq!(&record[TIMESTAMP_LEN..], &frame[..]);
        }
    }

    #[test]
    fn records_reach_the_file_in_batches_by_size_and_age() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("batches.tlog");
        let mut writer = TlogWriter::create(&path).expect("create");
        let frame = heartbeat(1);
        let wait_for_len = |want: u64| {
            let deadline = Instant::now() + Duration::from_secs(5);
            while std::fs::metadata(&path).map_or(0, |m| m.len()) < want
                && Instant::now() < deadline
            {
                std::thread::sleep(Duration::from_millis(2));
            }
            std::fs::metadata(&path).map_or(0, |m| m.len())
        };
        let record_len = (TIMESTAMP_LEN + frame.len()) as u64;
        writer.write(0, &frame).expect("write");
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(wait_for_len(0), 0, "one young record waits in the batch");
        // Half a second later by the records' clock the batch goes out.
        writer.write(BATCH_AGE_US, &frame).expect("write");
        assert_eq!(wait_for_len(2 * record_len), 2 * record_len);
        writer.flush().expect("flush");
        assert_eq!(writer.dropped_records(), 0);
    }
}
