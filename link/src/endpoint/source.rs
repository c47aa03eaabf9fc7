//! What an endpoint reports: counters, where a frame came from, the receive limits, link events.

use super::*; // the parent's imports, limits and shared types

/// Counters of one endpoint since it was opened, plus the current peer count.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EndpointStats {
    /// Frames received (CRC-valid).
    pub frames_in: u64,
    /// Frames accepted for sending, counted once per destination (a `udpin` send to 3 peers
    /// counts 3).
    pub frames_out: u64,
    /// Bytes read from the OS, frames or not.
    pub bytes_in: u64,
    /// Bytes handed to the OS.
    pub bytes_out: u64,
    /// Frames not sent, per destination: socket or line buffer full, or `tcpout` disconnected.
    pub dropped_out: u64,
    /// Candidate frames with a bad CRC, over all decoders of this endpoint.
    pub crc_errors: u64,
    /// Candidate frames whose message id the common dialect does not know.
    pub unknown_messages: u64,
    /// TCP connections lost (clients of `tcpin`, the server of `tcpout`).
    pub disconnects: u64,
    /// Failed `tcpout` connection attempts.
    pub connect_failures: u64,
    /// `tcpout` connections made again after a loss, and serial devices reopened.
    pub reconnects: u64,
    /// Socket or device errors survived (returned as [`LinkError`]s, the endpoint kept going).
    pub errors: u64,
    /// Frames (CRC-valid, counted in `frames_in`) dropped because their source exceeded its
    /// token bucket ([`PEER_RATE_HZ`], [`PEER_BURST_FRAMES`]).
    pub rate_limited: u64,
    /// New senders or TCP clients turned away because every slot held a heartbeat peer.
    pub peers_refused: u64,
    /// Peers or TCP clients forgotten to make room for a new one (never heartbeat peers).
    pub peers_evicted: u64,
    /// Destinations a send reaches now: `udpout` 1, `udpin` peers heard in the last 10 s,
    /// `tcpin` connected clients, `tcpout` 1 when connected else 0, serial 1 when open else 0.
    pub peers: usize,
    /// Of the tracked peers or clients, those confirmed by [`Endpoint::confirm_heartbeat`].
    pub heartbeat_peers: usize,
}

/// Where a received frame came from, within its endpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Source {
    /// A UDP peer, by its address.
    Udp(SocketAddr),
    /// A TCP connection, by the peer's address.
    Tcp(SocketAddr),
    /// The serial line.
    Serial,
}

impl Source {
    /// Whether the frame came from this machine: 127.0.0.0/8, `::1` or an IPv4-mapped loopback
    /// address. A serial line is not loopback.
    pub fn is_loopback(&self) -> bool {
        matches!(self, Self::Udp(addr) | Self::Tcp(addr) if addr.ip().to_canonical().is_loopback())
    }
}

impl fmt::Display for Source {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Udp(addr) => write!(f, "udp {addr}"),
            Self::Tcp(addr) => write!(f, "tcp {addr}"),
            Self::Serial => f.write_str("serial line"),
        }
    }
}

/// A received frame and its source.
#[derive(Clone, Debug)]
pub struct Received {
    /// Who sent it (pass to [`Endpoint::confirm_heartbeat`] when it is a valid HEARTBEAT).
    pub source: Source,
    /// The CRC-valid frame.
    pub frame: RawFrame,
}

/// How much one [`Endpoint::recv`] may do.
#[derive(Clone, Copy, Debug)]
pub struct RecvLimits {
    /// Most frames to decode (returned or rate-limited).
    pub max_frames: usize,
    /// Stop reading once the wall clock passes this.
    pub deadline: Instant,
}

impl RecvLimits {
    /// [`MAX_FRAMES_PER_POLL`] frames and [`POLL_BUDGET`] from `now`.
    pub fn per_poll(now: Instant) -> Self {
        Self {
            max_frames: MAX_FRAMES_PER_POLL,
            deadline: now + POLL_BUDGET,
        }
    }
}

/// A change of an endpoint's connection that people should hear about.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LinkEvent {
    /// The serial device or the `tcpout` server went away; the endpoint keeps retrying.
    Lost {
        /// Why, as the operating system said it.
        error: String,
    },
    /// The device was reopened, or the server reconnected, after a [`LinkEvent::Lost`].
    Restored,
}
