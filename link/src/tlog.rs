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
use std::io::{self, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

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

/// Buffered tlog writer. Call [`flush`](Self::flush) before dropping it: dropping flushes too,
/// but cannot report an error.
#[derive(Debug)]
pub struct TlogWriter {
    path: PathBuf,
    out: BufWriter<File>,
    offset: u64,
}

impl TlogWriter {
    /// Creates (or truncates) the tlog at `path`.
    pub fn create(path: &Path) -> Result<Self, TlogError> {
        let file = File::create(path).map_err(|source| TlogError::Open {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self {
            path: path.to_owned(),
            out: BufWriter::new(file),
            offset: 0,
        })
    }

    /// Appends one record. `frame` must be exactly one complete MAVLink wire frame.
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
        self.out
            .write_all(&unix_time_us.to_be_bytes())
            .and_then(|()| self.out.write_all(frame))
            .map_err(|source| TlogError::Io {
                path: self.path.clone(),
                offset: self.offset,
                source,
            })?;
        self.offset += (TIMESTAMP_LEN + frame.len()) as u64;
        Ok(())
    }

    /// Writes buffered records to the file.
    pub fn flush(&mut self) -> Result<(), TlogError> {
        self.out.flush().map_err(|source| TlogError::Io {
            path: self.path.clone(),
            offset: self.offset,
            source,
        })
    }

    fn frame_error(&self, source: FrameError) -> TlogError {
        TlogError::Frame {
            path: self.path.clone(),
            offset: self.offset,
            source,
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
