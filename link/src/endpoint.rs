//! MAVLink endpoints: UDP, TCP and serial transports behind one non-blocking interface.
//!
//! An [`EndpointSpec`] is parsed once from the address grammar of rust-mavlink and MAVProxy
//! (`udpout:HOST:PORT`, `udpin:HOST:PORT`, `tcpin:HOST:PORT`, `tcpout:HOST:PORT`,
//! `serial:DEVICE:BAUD`). [`Endpoint::open`] turns it into a live, non-blocking [`Endpoint`]; a
//! driver loop calls [`Endpoint::poll_recv`] and [`Endpoint::send`] and never waits on the
//! network. Every byte stream (one UDP peer, one TCP connection, the serial line) has its own
//! [`FrameDecoder`], so interleaved senders cannot corrupt each other's frames.
//!
//! | spec | receives from | [`send`](Endpoint::send) goes to |
//! |---|---|---|
//! | `udpout:HOST:PORT` | anyone who answers | HOST:PORT |
//! | `udpin:HOST:PORT` (binds; port 0 picks one) | anyone | every peer heard from in the last [`UDP_PEER_TIMEOUT`] (10 s); none yet: nothing, not an error |
//! | `tcpin:HOST:PORT` (binds; port 0 picks one) | every client | every connected client; dead clients are dropped |
//! | `tcpout:HOST:PORT` | the server | the server; while disconnected frames are dropped and counted, and the connection is retried with backoff (100 ms doubling to 5 s) |
//! | `serial:DEVICE:BAUD` | the line | the line; while the device is gone frames are dropped and counted, and it is reopened with backoff ([`SERIAL_RETRY_MIN`] doubling to [`SERIAL_RETRY_MAX`]) |
//!
//! Limits, so that a busy, stuck or hostile peer cannot stall the caller or grow memory without
//! bound:
//! - one receive call decodes at most [`MAX_FRAMES_PER_POLL`] frames and stops once
//!   [`POLL_BUDGET`] of wall-clock time has passed ([`RecvLimits`]); what is left waits in the
//!   socket buffer or the peer's decoder for the next call, nothing is dropped for it;
//! - every source (UDP peer, TCP connection, serial line) has a token bucket of
//!   [`PEER_BURST_FRAMES`] frames refilled at [`PEER_RATE_HZ`] frames/s; frames beyond it are
//!   dropped and counted in [`EndpointStats::rate_limited`];
//! - stream transports queue at most [`TCP_TX_QUEUE`] (TCP) or [`SERIAL_TX_QUEUE`] (serial)
//!   bytes that the OS could not take yet, and drop whole frames beyond that (counted in
//!   [`EndpointStats::dropped_out`]); UDP has no queue (a datagram is sent or dropped);
//! - UDP endpoints track at most [`MAX_PEERS`] peers and TCP listeners at most [`MAX_PEERS`]
//!   clients. A peer the caller has vouched for with [`Endpoint::confirm_heartbeat`] (it sent
//!   a valid HEARTBEAT) is never evicted: it leaves only by silence ([`UDP_PEER_TIMEOUT`]) or by
//!   hanging up. A new sender takes a free slot or evicts the longest-silent peer that is not a
//!   heartbeat peer; when every slot holds a heartbeat peer it is refused (counted in
//!   [`EndpointStats::peers_refused`]).
//!
//! Errors: failures to open the endpoint (bind, resolve, open the device) are returned by
//! [`Endpoint::open`] as [`LinkError`]s naming the endpoint. Once open, an endpoint survives
//! every failure: a TCP client that hangs up is dropped and counted in
//! [`EndpointStats::disconnects`]; a `tcpout` server or a serial device that goes away is
//! retried with backoff and reported as a [`LinkEvent`]; a socket error is returned as a
//! [`LinkError`] and counted in [`EndpointStats::errors`], and the next call tries again.
//! ICMP-driven `ConnectionRefused`/`ConnectionReset` on UDP (nobody listening yet) are not errors:
//! the frame counts as dropped. Frames with a bad CRC or an unknown message id are skipped and
//! counted, never returned as errors.

use std::collections::{BTreeMap, VecDeque};
use std::fmt;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::num::ParseIntError;
use std::str::FromStr;
use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::time::{Duration, Instant};

use crate::frame::{DecoderStats, FrameDecoder, RawFrame};

/// A UDP peer that has been silent this long no longer receives `udpin` traffic (10 s).
pub const UDP_PEER_TIMEOUT: Duration = Duration::from_secs(10);
/// Most UDP peers (or TCP clients) one endpoint tracks; see the [module docs](self) for who is
/// evicted when a new one arrives.
pub const MAX_PEERS: usize = 64;
/// Most reads (datagrams or stream reads) per socket in one receive call.
pub const MAX_READS_PER_POLL: usize = 256;
/// Most frames one receive call decodes (returned or rate-limited), per endpoint.
pub const MAX_FRAMES_PER_POLL: usize = 256;
/// Wall-clock time after which a receive call stops reading (2 ms), per endpoint: the control
/// period is 33 ms.
pub const POLL_BUDGET: Duration = Duration::from_millis(2);
/// Most TCP clients a `tcpin` endpoint accepts in one receive call.
pub const MAX_ACCEPTS_PER_POLL: usize = 16;
/// Sustained frames per second one source (UDP peer, TCP connection, serial line) may send.
/// A real ground station stays far below: 50 Hz setpoints, a 1 Hz heartbeat, a parameter list
/// (one request) and a mission upload or download (one frame per item, each on request).
pub const PEER_RATE_HZ: f64 = 2000.0;
/// Frames one source may send at once before [`PEER_RATE_HZ`] applies: a whole 1000-item
/// mission answered back to back fits twice.
pub const PEER_BURST_FRAMES: f64 = 2000.0;
/// First delay before a lost serial device is reopened; it doubles up to [`SERIAL_RETRY_MAX`].
pub const SERIAL_RETRY_MIN: Duration = Duration::from_millis(500);
/// Longest delay between attempts to reopen a serial device. A line that stayed up this long
/// before it was lost starts again at [`SERIAL_RETRY_MIN`].
pub const SERIAL_RETRY_MAX: Duration = Duration::from_secs(5);
/// Most [`LinkEvent`]s an endpoint keeps for [`Endpoint::poll_event`]; older ones are dropped.
pub const MAX_LINK_EVENTS: usize = 32;
/// Bytes a TCP connection queues when the socket buffer is full (64 KiB).
pub const TCP_TX_QUEUE: usize = 64 * 1024;
/// Bytes the serial line queues when the UART buffer is full (1 KiB, about 90 ms at 115200
/// baud), so that stale actuator commands are dropped rather than delivered late.
pub const SERIAL_TX_QUEUE: usize = 1024;
/// First delay before a failed `tcpout` connection is retried; it doubles up to
/// [`TCP_RETRY_MAX`].
pub const TCP_RETRY_MIN: Duration = Duration::from_millis(100);
/// Longest delay between `tcpout` connection attempts.
pub const TCP_RETRY_MAX: Duration = Duration::from_secs(5);
/// A `tcpout` connection attempt that takes longer than this fails (it runs off the caller's
/// thread, so it never blocks `poll_recv` or `send`).
pub const TCP_CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

const UDP_RECV_BUFFER: usize = 64 * 1024;
const STREAM_RECV_BUFFER: usize = 16 * 1024;

// ---------------------------------------------------------------------------------------------
// Specs
// ---------------------------------------------------------------------------------------------

/// Where an endpoint connects or listens; parsed from `scheme:address` and displayed the same way.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum EndpointSpec {
    /// Send to a fixed `host:port`; accept replies from anyone.
    UdpOut(String),
    /// Listen on `host:port` and reply to every recent sender.
    UdpIn(String),
    /// Listen for TCP clients on `host:port`.
    TcpIn(String),
    /// Connect to a TCP server at `host:port`, reconnecting when it goes away.
    TcpOut(String),
    /// A serial device at a baud rate (bits per second).
    Serial {
        /// Device path, e.g. `/dev/ttyUSB0`.
        path: String,
        /// Baud rate in bits per second, > 0.
        baud: u32,
    },
}

/// Why an endpoint string does not parse; each variant quotes the whole string.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SpecError {
    /// No `scheme:` prefix.
    #[error(
        "endpoint `{spec}`: missing scheme, expected udpout:, udpin:, tcpin:, tcpout: or serial:"
    )]
    MissingScheme {
        /// The string that was parsed.
        spec: String,
    },
    /// The scheme is not one of the five known ones.
    #[error(
        "endpoint `{spec}`: unknown scheme `{scheme}`, expected udpout, udpin, tcpin, tcpout or serial"
    )]
    UnknownScheme {
        /// The string that was parsed.
        spec: String,
        /// The scheme found.
        scheme: String,
    },
    /// `HOST:PORT` lacks the host.
    #[error("endpoint `{spec}`: missing host, expected {scheme}:HOST:PORT")]
    MissingHost {
        /// The string that was parsed.
        spec: String,
        /// The scheme.
        scheme: &'static str,
    },
    /// `HOST:PORT` lacks the port.
    #[error("endpoint `{spec}`: missing port, expected {scheme}:HOST:PORT")]
    MissingPort {
        /// The string that was parsed.
        spec: String,
        /// The scheme.
        scheme: &'static str,
    },
    /// The port is not a number in 0..=65535.
    #[error("endpoint `{spec}`: bad port `{port}`")]
    BadPort {
        /// The string that was parsed.
        spec: String,
        /// The port text.
        port: String,
        /// Why it is not a port.
        #[source]
        source: ParseIntError,
    },
    /// Port 0 means "any port" when binding, but cannot be a destination.
    #[error("endpoint `{spec}`: port 0 cannot be a destination")]
    ZeroDestinationPort {
        /// The string that was parsed.
        spec: String,
    },
    /// `serial:` without a device path.
    #[error("endpoint `{spec}`: missing device, expected serial:DEVICE:BAUD")]
    MissingDevice {
        /// The string that was parsed.
        spec: String,
    },
    /// `serial:DEVICE` without a baud rate.
    #[error("endpoint `{spec}`: missing baud rate, expected serial:DEVICE:BAUD")]
    MissingBaud {
        /// The string that was parsed.
        spec: String,
    },
    /// The baud rate is not a positive integer.
    #[error("endpoint `{spec}`: bad baud rate `{baud}`, expected a positive integer")]
    BadBaud {
        /// The string that was parsed.
        spec: String,
        /// The baud rate text.
        baud: String,
    },
}

impl EndpointSpec {
    /// The scheme, as written before the first `:`.
    pub fn scheme(&self) -> &'static str {
        match self {
            Self::UdpOut(_) => "udpout",
            Self::UdpIn(_) => "udpin",
            Self::TcpIn(_) => "tcpin",
            Self::TcpOut(_) => "tcpout",
            Self::Serial { .. } => "serial",
        }
    }
}

/// Splits `host:port` (IPv6 hosts in brackets, `[::1]:14550`) and checks the port.
fn parse_host_port(spec: &str, scheme: &'static str, rest: &str) -> Result<String, SpecError> {
    let Some((host, port)) = rest.rsplit_once(':').filter(|(_, port)| !port.is_empty()) else {
        return Err(SpecError::MissingPort {
            spec: spec.to_owned(),
            scheme,
        });
    };
    if host.is_empty() || host == "[]" {
        return Err(SpecError::MissingHost {
            spec: spec.to_owned(),
            scheme,
        });
    }
    let port: u16 = port.parse().map_err(|source| SpecError::BadPort {
        spec: spec.to_owned(),
        port: port.to_owned(),
        source,
    })?;
    if port == 0 && matches!(scheme, "udpout" | "tcpout") {
        return Err(SpecError::ZeroDestinationPort {
            spec: spec.to_owned(),
        });
    }
    Ok(rest.to_owned())
}

impl FromStr for EndpointSpec {
    type Err = SpecError;

    fn from_str(spec: &str) -> Result<Self, SpecError> {
        let Some((scheme, rest)) = spec.split_once(':') else {
            return Err(SpecError::MissingScheme {
                spec: spec.to_owned(),
            });
        };
        match scheme {
            "udpout" => parse_host_port(spec, "udpout", rest).map(Self::UdpOut),
            "udpin" => parse_host_port(spec, "udpin", rest).map(Self::UdpIn),
            "tcpin" => parse_host_port(spec, "tcpin", rest).map(Self::TcpIn),
            "tcpout" => parse_host_port(spec, "tcpout", rest).map(Self::TcpOut),
            "serial" => {
                let Some((path, baud)) = rest.rsplit_once(':') else {
                    return Err(if rest.is_empty() {
                        SpecError::MissingDevice {
                            spec: spec.to_owned(),
                        }
                    } else {
                        SpecError::MissingBaud {
                            spec: spec.to_owned(),
                        }
                    });
                };
                if path.is_empty() {
                    return Err(SpecError::MissingDevice {
                        spec: spec.to_owned(),
                    });
                }
                if baud.is_empty() {
                    return Err(SpecError::MissingBaud {
                        spec: spec.to_owned(),
                    });
                }
                match baud.parse::<u32>() {
                    Ok(baud) if baud > 0 => Ok(Self::Serial {
                        path: path.to_owned(),
                        baud,
                    }),
                    _ => Err(SpecError::BadBaud {
                        spec: spec.to_owned(),
                        baud: baud.to_owned(),
                    }),
                }
            }
            _ => Err(SpecError::UnknownScheme {
                spec: spec.to_owned(),
                scheme: scheme.to_owned(),
            }),
        }
    }
}

impl fmt::Display for EndpointSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UdpOut(addr) | Self::UdpIn(addr) | Self::TcpIn(addr) | Self::TcpOut(addr) => {
                write!(f, "{}:{addr}", self.scheme())
            }
            Self::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Errors and stats
// ---------------------------------------------------------------------------------------------

/// What an endpoint was doing when the operating system said no.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Operation {
    /// Setting a socket option (non-blocking mode).
    Configure,
    /// Accepting a TCP client.
    Accept,
    /// Receiving from a socket or the serial line.
    Receive,
    /// Sending to a UDP peer.
    SendTo(SocketAddr),
    /// Writing to the serial line.
    Write,
}

impl fmt::Display for Operation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Configure => f.write_str("configuring the socket"),
            Self::Accept => f.write_str("accepting a client"),
            Self::Receive => f.write_str("receiving"),
            Self::SendTo(peer) => write!(f, "sending to {peer}"),
            Self::Write => f.write_str("writing"),
        }
    }
}

/// Endpoint failures; each names the endpoint.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The host name did not resolve.
    #[error("endpoint {endpoint}: cannot resolve `{address}`")]
    Resolve {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// The `host:port` looked up.
        address: String,
        /// The resolver's reason.
        #[source]
        source: io::Error,
    },
    /// The host name resolved to nothing.
    #[error("endpoint {endpoint}: `{address}` resolves to no socket address")]
    NoAddress {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// The `host:port` looked up.
        address: String,
    },
    /// The local address could not be bound.
    #[error("endpoint {endpoint}: cannot bind {address}")]
    Bind {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// The address tried.
        address: SocketAddr,
        /// The operating system's reason.
        #[source]
        source: io::Error,
    },
    /// The serial device could not be opened or configured.
    #[error("endpoint {endpoint}: cannot open serial device {path} at {baud} baud")]
    OpenSerial {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// The device path.
        path: String,
        /// The requested baud rate.
        baud: u32,
        /// What serialport reported.
        #[source]
        source: serialport::Error,
    },
    /// A socket or device operation failed.
    #[error("endpoint {endpoint}: {operation} failed")]
    Io {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// What was being done.
        operation: Operation,
        /// The operating system's reason.
        #[source]
        source: io::Error,
    },
}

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

// ---------------------------------------------------------------------------------------------
// Endpoint
// ---------------------------------------------------------------------------------------------

/// An I/O failure inside a transport, before the endpoint adds its name.
struct Failure {
    operation: Operation,
    source: io::Error,
}

/// The part of the stats that transports update directly, and the events they raise.
#[derive(Debug, Default)]
struct Counters {
    frames_in: u64,
    frames_out: u64,
    bytes_in: u64,
    bytes_out: u64,
    dropped_out: u64,
    disconnects: u64,
    connect_failures: u64,
    reconnects: u64,
    errors: u64,
    rate_limited: u64,
    peers_refused: u64,
    peers_evicted: u64,
    events: VecDeque<LinkEvent>,
}

impl Counters {
    fn event(&mut self, event: LinkEvent) {
        if self.events.len() >= MAX_LINK_EVENTS {
            self.events.pop_front();
        }
        self.events.push_back(event);
    }
}

/// A per-source token bucket: [`PEER_BURST_FRAMES`] tokens, refilled at [`PEER_RATE_HZ`].
#[derive(Debug)]
struct TokenBucket {
    tokens: f64,
    refilled_at: Instant,
}

impl TokenBucket {
    fn new(now: Instant) -> Self {
        Self {
            tokens: PEER_BURST_FRAMES,
            refilled_at: now,
        }
    }

    /// Takes one token; `false` when there is none.
    fn take(&mut self, now: Instant) -> bool {
        let dt_s = now
            .saturating_duration_since(self.refilled_at)
            .as_secs_f64();
        self.tokens = (self.tokens + dt_s * PEER_RATE_HZ).min(PEER_BURST_FRAMES);
        self.refilled_at = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// Where one receive call puts its frames, and how much room and time it has left.
struct Inbox<'a> {
    out: &'a mut Vec<Received>,
    room: usize,
    deadline: Instant,
    now: Instant,
}

impl Inbox<'_> {
    /// No more frames or time for this call.
    fn full(&self) -> bool {
        self.room == 0 || Instant::now() >= self.deadline
    }

    /// Moves complete frames from `decoder` to the inbox while there is room; frames over the
    /// source's rate are dropped (and use room too). The rest stays in the decoder.
    fn drain(
        &mut self,
        source: Source,
        decoder: &mut FrameDecoder,
        bucket: &mut TokenBucket,
        c: &mut Counters,
    ) {
        while self.room > 0 {
            let Some(frame) = decoder.next_frame() else {
                return;
            };
            self.room -= 1;
            c.frames_in += 1;
            if bucket.take(self.now) {
                self.out.push(Received { source, frame });
            } else {
                c.rate_limited += 1;
            }
        }
    }
}

/// One kind of transport; [`Endpoint`] adds the spec to errors and owns the counters.
trait Transport: fmt::Debug + Send {
    fn local_addr(&self) -> Option<SocketAddr>;
    fn poll_recv(&mut self, inbox: &mut Inbox<'_>, c: &mut Counters) -> Result<(), Failure>;
    fn send(&mut self, frame: &[u8], c: &mut Counters) -> Result<(), Failure>;
    fn peers(&self) -> usize;
    /// Decoder counters, including those of peers already forgotten.
    fn decoder_stats(&self) -> DecoderStats;
    /// Marks `source` as a heartbeat peer (no effect where there is no peer table).
    fn confirm_heartbeat(&mut self, _source: Source) {}
    /// Tracked peers marked by [`Transport::confirm_heartbeat`].
    fn heartbeat_peers(&self) -> usize {
        0
    }
}

/// A live, non-blocking MAVLink endpoint; see the [module docs](self).
#[derive(Debug)]
pub struct Endpoint {
    spec: EndpointSpec,
    transport: Box<dyn Transport>,
    counters: Counters,
    /// Scratch space of [`Endpoint::poll_recv`].
    received: Vec<Received>,
}

impl Endpoint {
    /// Opens the endpoint without blocking on the network: `udpin`/`tcpin` bind (port 0 picks a
    /// free port), `udpout` resolves its destination, `tcpout` resolves and starts connecting in
    /// the background, `serial` opens the device at the baud rate.
    pub fn open(spec: &EndpointSpec) -> Result<Self, LinkError> {
        let transport: Box<dyn Transport> = match spec {
            EndpointSpec::UdpOut(address) => {
                let target = resolve(spec, address)?;
                let any: SocketAddr = if target.is_ipv4() {
                    (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
                } else {
                    (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                };
                Box::new(Udp::bind(spec, any, Some(target))?)
            }
            EndpointSpec::UdpIn(address) => {
                Box::new(Udp::bind(spec, resolve(spec, address)?, None)?)
            }
            EndpointSpec::TcpIn(address) => Box::new(TcpIn::bind(spec, resolve(spec, address)?)?),
            EndpointSpec::TcpOut(address) => {
                let addrs = resolve_all(spec, address)?;
                Box::new(TcpOut::new(addrs))
            }
            EndpointSpec::Serial { path, baud } => {
                let port = open_serial(path, *baud).map_err(|source| LinkError::OpenSerial {
                    endpoint: spec.clone(),
                    path: path.clone(),
                    baud: *baud,
                    source,
                })?;
                Box::new(Serial::new(path.clone(), *baud, port))
            }
        };
        tracing::debug!(endpoint = %spec, local = ?transport.local_addr(), "endpoint open");
        Ok(Self {
            spec: spec.clone(),
            transport,
            counters: Counters::default(),
            received: Vec::new(),
        })
    }

    /// The spec this endpoint was opened from.
    pub fn spec(&self) -> &EndpointSpec {
        &self.spec
    }

    /// The bound or connected local socket address; `None` for serial and for a `tcpout` that is
    /// not connected.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.transport.local_addr()
    }

    /// Reads what is available now, within [`RecvLimits::per_poll`], without blocking and
    /// appends the decoded frames to `out`, in arrival order per source. See [`Endpoint::recv`].
    pub fn poll_recv(&mut self, out: &mut Vec<RawFrame>) -> Result<(), LinkError> {
        let mut received = std::mem::take(&mut self.received);
        let result = self.recv(&mut received, RecvLimits::per_poll(Instant::now()));
        out.extend(received.drain(..).map(|r| r.frame));
        self.received = received;
        result
    }

    /// Reads what is available now without blocking, up to `limits`, and appends each frame
    /// with its source to `out`, in arrival order per source. Frames not read yet stay in the
    /// socket buffer or the source's decoder for the next call.
    ///
    /// Also drives reconnection (`tcpout`, serial). An `Err` is a socket error, counted in
    /// [`EndpointStats::errors`]; the endpoint stays usable, and frames decoded before the
    /// error are still appended.
    pub fn recv(&mut self, out: &mut Vec<Received>, limits: RecvLimits) -> Result<(), LinkError> {
        let mut inbox = Inbox {
            out,
            room: limits.max_frames,
            deadline: limits.deadline,
            now: Instant::now(),
        };
        let result = self.transport.poll_recv(&mut inbox, &mut self.counters);
        result.map_err(|f| self.error(f))
    }

    /// Tells the endpoint that `source` sent a valid (CRC-checked, decoded) HEARTBEAT: from now
    /// on it keeps its slot in the peer table until it falls silent or hangs up. Unknown
    /// sources are ignored.
    pub fn confirm_heartbeat(&mut self, source: Source) {
        self.transport.confirm_heartbeat(source);
    }

    /// The oldest connection change not yet taken (at most [`MAX_LINK_EVENTS`] are kept).
    pub fn poll_event(&mut self) -> Option<LinkEvent> {
        self.counters.events.pop_front()
    }

    /// Sends one wire frame to this endpoint's destinations (see the table in the
    /// [module docs](self)) without blocking. A full buffer drops the frame and counts it.
    pub fn send(&mut self, frame: &[u8]) -> Result<(), LinkError> {
        self.transport
            .send(frame, &mut self.counters)
            .map_err(|f| self.error(f))
    }

    /// Counters since the endpoint was opened.
    pub fn stats(&self) -> EndpointStats {
        let c = &self.counters;
        let d = self.transport.decoder_stats();
        EndpointStats {
            frames_in: c.frames_in,
            frames_out: c.frames_out,
            bytes_in: c.bytes_in,
            bytes_out: c.bytes_out,
            dropped_out: c.dropped_out,
            crc_errors: d.crc_errors,
            unknown_messages: d.unknown_messages,
            disconnects: c.disconnects,
            connect_failures: c.connect_failures,
            reconnects: c.reconnects,
            errors: c.errors,
            rate_limited: c.rate_limited,
            peers_refused: c.peers_refused,
            peers_evicted: c.peers_evicted,
            peers: self.transport.peers(),
            heartbeat_peers: self.transport.heartbeat_peers(),
        }
    }

    fn error(&mut self, failure: Failure) -> LinkError {
        self.counters.errors += 1;
        LinkError::Io {
            endpoint: self.spec.clone(),
            operation: failure.operation,
            source: failure.source,
        }
    }
}

fn resolve_all(spec: &EndpointSpec, address: &str) -> Result<Vec<SocketAddr>, LinkError> {
    let addrs: Vec<SocketAddr> = address
        .to_socket_addrs()
        .map_err(|source| LinkError::Resolve {
            endpoint: spec.clone(),
            address: address.to_owned(),
            source,
        })?
        .collect();
    if addrs.is_empty() {
        return Err(LinkError::NoAddress {
            endpoint: spec.clone(),
            address: address.to_owned(),
        });
    }
    Ok(addrs)
}

fn resolve(spec: &EndpointSpec, address: &str) -> Result<SocketAddr, LinkError> {
    resolve_all(spec, address).map(|addrs| addrs[0])
}

/// The error that means "nothing more right now" on a non-blocking socket. (A TCP `TimedOut`
/// is a dead connection, not this; the serial port's zero-timeout `TimedOut` is translated by
/// [`ZeroTimeoutPort`].)
fn is_would_block(e: &io::Error) -> bool {
    e.kind() == io::ErrorKind::WouldBlock
}

/// A UDP error that an ICMP message from the destination caused (nobody listens there yet):
/// the datagram is lost, the socket is fine. Linux reports none on unconnected sockets; other
/// systems report them on the next send or receive.
fn is_icmp_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused | io::ErrorKind::ConnectionReset
    )
}

// ---------------------------------------------------------------------------------------------
// UDP
// ---------------------------------------------------------------------------------------------

#[derive(Debug)]
struct UdpPeer {
    decoder: FrameDecoder,
    bucket: TokenBucket,
    last_heard: Instant,
    /// Sent a valid HEARTBEAT: never evicted for a newcomer.
    heartbeat: bool,
}

/// `udpout` (with a `target`) and `udpin` (replying to recent peers).
#[derive(Debug)]
struct Udp {
    socket: UdpSocket,
    target: Option<SocketAddr>,
    peers: BTreeMap<SocketAddr, UdpPeer>,
    retired: DecoderStats,
    buf: Vec<u8>,
}

impl Udp {
    fn bind(
        spec: &EndpointSpec,
        local: SocketAddr,
        target: Option<SocketAddr>,
    ) -> Result<Self, LinkError> {
        let socket = UdpSocket::bind(local).map_err(|source| LinkError::Bind {
            endpoint: spec.clone(),
            address: local,
            source,
        })?;
        socket
            .set_nonblocking(true)
            .map_err(|source| LinkError::Io {
                endpoint: spec.clone(),
                operation: Operation::Configure,
                source,
            })?;
        Ok(Self {
            socket,
            target,
            peers: BTreeMap::new(),
            retired: DecoderStats::default(),
            buf: vec![0; UDP_RECV_BUFFER],
        })
    }

    fn forget_silent_peers(&mut self, now: Instant) {
        let retired = &mut self.retired;
        self.peers.retain(|_, peer| {
            let live = now.duration_since(peer.last_heard) < UDP_PEER_TIMEOUT;
            if !live {
                *retired += peer.decoder.stats();
            }
            live
        });
    }

    /// The table entry of `from`, making room for a newcomer by evicting the longest-silent
    /// peer that is not a heartbeat peer; `None` when every slot holds a heartbeat peer.
    fn admit(&mut self, from: SocketAddr, now: Instant, c: &mut Counters) -> Option<&mut UdpPeer> {
        if !self.peers.contains_key(&from) && self.peers.len() >= MAX_PEERS {
            let oldest = self
                .peers
                .iter()
                .filter(|(_, peer)| !peer.heartbeat)
                .min_by_key(|(_, peer)| peer.last_heard)
                .map(|(addr, _)| *addr);
            let Some(peer) = oldest.and_then(|addr| self.peers.remove(&addr)) else {
                c.peers_refused += 1;
                return None;
            };
            self.retired += peer.decoder.stats();
            c.peers_evicted += 1;
        }
        let peer = self.peers.entry(from).or_insert_with(|| {
            tracing::debug!(peer = %from, "new UDP peer");
            UdpPeer {
                decoder: FrameDecoder::new(),
                bucket: TokenBucket::new(now),
                last_heard: now,
                heartbeat: false,
            }
        });
        peer.last_heard = now;
        Some(peer)
    }

    fn send_to(&self, frame: &[u8], to: SocketAddr, c: &mut Counters) -> Result<(), Failure> {
        match self.socket.send_to(frame, to) {
            Ok(n) if n == frame.len() => {
                c.frames_out += 1;
                c.bytes_out += n as u64;
                Ok(())
            }
            // A datagram is sent whole or not at all; a short count would be an OS oddity.
            Ok(_) => {
                c.dropped_out += 1;
                Ok(())
            }
            Err(e) if is_would_block(&e) || is_icmp_error(&e) => {
                c.dropped_out += 1;
                Ok(())
            }
            Err(source) => {
                c.dropped_out += 1;
                Err(Failure {
                    operation: Operation::SendTo(to),
                    source,
                })
            }
        }
    }
}

impl Transport for Udp {
    fn local_addr(&self) -> Option<SocketAddr> {
        self.socket.local_addr().ok()
    }

    fn poll_recv(&mut self, inbox: &mut Inbox<'_>, c: &mut Counters) -> Result<(), Failure> {
        let now = inbox.now;
        self.forget_silent_peers(now);
        // First what earlier calls left in the decoders.
        for (&addr, peer) in &mut self.peers {
            if inbox.full() {
                return Ok(());
            }
            if peer.decoder.buffered() > 0 {
                inbox.drain(Source::Udp(addr), &mut peer.decoder, &mut peer.bucket, c);
            }
        }
        for _ in 0..MAX_READS_PER_POLL {
            if inbox.full() {
                break;
            }
            let mut buf = std::mem::take(&mut self.buf);
            let received = self.socket.recv_from(&mut buf);
            let result = match received {
                Ok((n, from)) => {
                    c.bytes_in += n as u64;
                    if let Some(peer) = self.admit(from, now, c) {
                        peer.decoder.push(&buf[..n]);
                        inbox.drain(Source::Udp(from), &mut peer.decoder, &mut peer.bucket, c);
                    }
                    Ok(true)
                }
                Err(e) if is_would_block(&e) => Ok(false),
                Err(e) if e.kind() == io::ErrorKind::Interrupted || is_icmp_error(&e) => Ok(true),
                Err(source) => Err(Failure {
                    operation: Operation::Receive,
                    source,
                }),
            };
            self.buf = buf;
            if !result? {
                break;
            }
        }
        Ok(())
    }

    fn send(&mut self, frame: &[u8], c: &mut Counters) -> Result<(), Failure> {
        if let Some(target) = self.target {
            return self.send_to(frame, target, c);
        }
        self.forget_silent_peers(Instant::now());
        // Try every peer, then report the first failure: one unreachable peer must not starve
        // the others.
        let mut first_failure = None;
        for &peer in self.peers.keys() {
            if let Err(failure) = self.send_to(frame, peer, c) {
                first_failure.get_or_insert(failure);
            }
        }
        first_failure.map_or(Ok(()), Err)
    }

    fn peers(&self) -> usize {
        if self.target.is_some() {
            return 1;
        }
        let now = Instant::now();
        self.peers
            .values()
            .filter(|peer| now.duration_since(peer.last_heard) < UDP_PEER_TIMEOUT)
            .count()
    }

    fn decoder_stats(&self) -> DecoderStats {
        let mut stats = self.retired;
        for peer in self.peers.values() {
            stats += peer.decoder.stats();
        }
        stats
    }

    fn confirm_heartbeat(&mut self, source: Source) {
        if let Source::Udp(addr) = source
            && let Some(peer) = self.peers.get_mut(&addr)
        {
            peer.heartbeat = true;
        }
    }

    fn heartbeat_peers(&self) -> usize {
        self.peers.values().filter(|peer| peer.heartbeat).count()
    }
}

// ---------------------------------------------------------------------------------------------
// Byte streams (TCP, serial)
// ---------------------------------------------------------------------------------------------

/// Bytes accepted for a stream but not yet taken by the OS. Whole frames only: a frame that does
/// not fit is dropped, never cut, so the stream stays in sync.
#[derive(Debug)]
struct TxQueue {
    pending: Vec<u8>,
    capacity: usize,
}

impl TxQueue {
    fn new(capacity: usize) -> Self {
        Self {
            pending: Vec::new(),
            capacity,
        }
    }

    /// Writes as much of the queue as the OS takes now.
    fn flush(&mut self, w: &mut impl Write, c: &mut Counters) -> io::Result<()> {
        let mut written = 0;
        let result = loop {
            if written == self.pending.len() {
                break Ok(());
            }
            match w.write(&self.pending[written..]) {
                Ok(0) => break Err(io::ErrorKind::WriteZero.into()),
                Ok(n) => written += n,
                Err(e) if is_would_block(&e) => break Ok(()),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => break Err(e),
            }
        };
        self.pending.drain(..written);
        c.bytes_out += written as u64;
        result
    }

    /// Queues `frame` (or drops and counts it when the queue is full) and writes what it can.
    fn send(&mut self, w: &mut impl Write, frame: &[u8], c: &mut Counters) -> io::Result<()> {
        self.flush(w, c)?;
        if self.pending.len() + frame.len() > self.capacity {
            c.dropped_out += 1;
            return Ok(());
        }
        self.pending.extend_from_slice(frame);
        c.frames_out += 1;
        self.flush(w, c)
    }
}

/// What became of a stream after reading from it.
enum StreamState {
    Open,
    /// The peer closed the connection (read returned 0).
    Closed,
}

/// One byte stream's receiving side: its decoder and its sender's token bucket.
#[derive(Debug)]
struct StreamRx {
    source: Source,
    decoder: FrameDecoder,
    bucket: TokenBucket,
    /// When a read last returned bytes.
    last_heard: Instant,
}

impl StreamRx {
    fn new(source: Source) -> Self {
        let now = Instant::now();
        Self {
            source,
            decoder: FrameDecoder::new(),
            bucket: TokenBucket::new(now),
            last_heard: now,
        }
    }

    /// Hands on what the decoder still holds, then reads what `r` has now and decodes it, until
    /// the inbox is full: what is not read stays in the OS buffer.
    fn read(
        &mut self,
        r: &mut impl Read,
        buf: &mut [u8],
        inbox: &mut Inbox<'_>,
        c: &mut Counters,
    ) -> io::Result<StreamState> {
        inbox.drain(self.source, &mut self.decoder, &mut self.bucket, c);
        for _ in 0..MAX_READS_PER_POLL {
            if inbox.full() {
                break;
            }
            match r.read(buf) {
                Ok(0) => return Ok(StreamState::Closed),
                Ok(n) => {
                    c.bytes_in += n as u64;
                    self.last_heard = inbox.now;
                    self.decoder.push(&buf[..n]);
                    inbox.drain(self.source, &mut self.decoder, &mut self.bucket, c);
                }
                Err(e) if is_would_block(&e) => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(StreamState::Open)
    }
}

/// One TCP connection with its own decoder and send queue.
#[derive(Debug)]
struct TcpConn {
    stream: TcpStream,
    peer: SocketAddr,
    rx: StreamRx,
    tx: TxQueue,
    /// Sent a valid HEARTBEAT: never evicted for a newcomer.
    heartbeat: bool,
}

impl TcpConn {
    fn new(stream: TcpStream, peer: SocketAddr) -> io::Result<Self> {
        stream.set_nonblocking(true)?;
        // Frames are small and latency matters more than packing them.
        stream.set_nodelay(true)?;
        Ok(Self {
            stream,
            peer,
            rx: StreamRx::new(Source::Tcp(peer)),
            tx: TxQueue::new(TCP_TX_QUEUE),
            heartbeat: false,
        })
    }

    /// Reads, decodes and flushes; `Err` or `Closed` mean the connection is gone.
    fn poll(
        &mut self,
        buf: &mut [u8],
        inbox: &mut Inbox<'_>,
        c: &mut Counters,
    ) -> io::Result<StreamState> {
        let state = self.rx.read(&mut self.stream, buf, inbox, c)?;
        self.tx.flush(&mut self.stream, c)?;
        Ok(state)
    }
}

// ---------------------------------------------------------------------------------------------
// tcpin
// ---------------------------------------------------------------------------------------------

#[derive(Debug)]
struct TcpIn {
    listener: TcpListener,
    clients: Vec<TcpConn>,
    retired: DecoderStats,
    buf: Vec<u8>,
}

impl TcpIn {
    fn bind(spec: &EndpointSpec, local: SocketAddr) -> Result<Self, LinkError> {
        let listener = TcpListener::bind(local).map_err(|source| LinkError::Bind {
            endpoint: spec.clone(),
            address: local,
            source,
        })?;
        listener
            .set_nonblocking(true)
            .map_err(|source| LinkError::Io {
                endpoint: spec.clone(),
                operation: Operation::Configure,
                source,
            })?;
        Ok(Self {
            listener,
            clients: Vec::new(),
            retired: DecoderStats::default(),
            buf: vec![0; STREAM_RECV_BUFFER],
        })
    }

    /// Accepts up to [`MAX_ACCEPTS_PER_POLL`] clients; with the table full, a newcomer evicts
    /// the longest-silent client that is not a heartbeat peer, or is refused.
    fn accept(&mut self, c: &mut Counters) -> Result<(), Failure> {
        for _ in 0..MAX_ACCEPTS_PER_POLL {
            match self.listener.accept() {
                Ok((stream, peer)) => {
                    if self.clients.len() >= MAX_PEERS {
                        let oldest = (0..self.clients.len())
                            .filter(|&i| !self.clients[i].heartbeat)
                            .min_by_key(|&i| self.clients[i].rx.last_heard);
                        let Some(index) = oldest else {
                            tracing::debug!(%peer, max = MAX_PEERS, "tcpin: every client is a heartbeat peer, refusing");
                            c.peers_refused += 1;
                            continue;
                        };
                        self.drop_client(index, &"evicted for a new client", c);
                        c.peers_evicted += 1;
                    }
                    match TcpConn::new(stream, peer) {
                        Ok(conn) => {
                            tracing::info!(%peer, "tcpin: client connected");
                            self.clients.push(conn);
                        }
                        Err(e) => {
                            tracing::warn!(%peer, error = %e, "tcpin: cannot configure client, dropping it");
                        }
                    }
                }
                Err(e) if is_would_block(&e) => return Ok(()),
                // The client gave up before we accepted it; the listener is fine.
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::ConnectionAborted | io::ErrorKind::Interrupted
                    ) => {}
                Err(source) => {
                    return Err(Failure {
                        operation: Operation::Accept,
                        source,
                    });
                }
            }
        }
        Ok(())
    }

    fn drop_client(&mut self, index: usize, reason: &dyn fmt::Display, c: &mut Counters) {
        let conn = self.clients.swap_remove(index);
        tracing::info!(peer = %conn.peer, %reason, "tcpin: client gone");
        self.retired += conn.rx.decoder.stats();
        c.disconnects += 1;
    }
}

impl Transport for TcpIn {
    fn local_addr(&self) -> Option<SocketAddr> {
        self.listener.local_addr().ok()
    }

    fn poll_recv(&mut self, inbox: &mut Inbox<'_>, c: &mut Counters) -> Result<(), Failure> {
        // A failed accept (out of file descriptors) leaves the clients to be served.
        let accepted = self.accept(c);
        let mut i = 0;
        while i < self.clients.len() {
            match self.clients[i].poll(&mut self.buf, inbox, c) {
                Ok(StreamState::Open) => i += 1,
                Ok(StreamState::Closed) => self.drop_client(i, &"closed by peer", c),
                Err(e) => self.drop_client(i, &e, c),
            }
        }
        accepted
    }

    fn send(&mut self, frame: &[u8], c: &mut Counters) -> Result<(), Failure> {
        let mut i = 0;
        while i < self.clients.len() {
            let conn = &mut self.clients[i];
            match conn.tx.send(&mut conn.stream, frame, c) {
                Ok(()) => i += 1,
                Err(e) => self.drop_client(i, &e, c),
            }
        }
        Ok(())
    }

    fn peers(&self) -> usize {
        self.clients.len()
    }

    fn decoder_stats(&self) -> DecoderStats {
        let mut stats = self.retired;
        for conn in &self.clients {
            stats += conn.rx.decoder.stats();
        }
        stats
    }

    fn confirm_heartbeat(&mut self, source: Source) {
        if let Source::Tcp(addr) = source
            && let Some(conn) = self.clients.iter_mut().find(|conn| conn.peer == addr)
        {
            conn.heartbeat = true;
        }
    }

    fn heartbeat_peers(&self) -> usize {
        self.clients.iter().filter(|conn| conn.heartbeat).count()
    }
}

// ---------------------------------------------------------------------------------------------
// tcpout
// ---------------------------------------------------------------------------------------------

#[derive(Debug)]
enum TcpOutState {
    /// Waiting to start the next attempt.
    Idle {
        retry_at: Instant,
    },
    /// A background thread is connecting.
    Connecting(Receiver<io::Result<(TcpStream, SocketAddr)>>),
    Connected(TcpConn),
}

#[derive(Debug)]
struct TcpOut {
    addrs: Vec<SocketAddr>,
    state: TcpOutState,
    backoff: Duration,
    /// Lost a connection and not yet back: the next connection is a [`LinkEvent::Restored`].
    lost: bool,
    retired: DecoderStats,
    buf: Vec<u8>,
}

/// Tries each resolved address in turn, like `TcpStream::connect`, but with a timeout.
fn connect_any(addrs: &[SocketAddr]) -> io::Result<(TcpStream, SocketAddr)> {
    let mut last = io::Error::new(io::ErrorKind::InvalidInput, "no address to connect to");
    for &addr in addrs {
        match TcpStream::connect_timeout(&addr, TCP_CONNECT_TIMEOUT) {
            Ok(stream) => return Ok((stream, addr)),
            Err(e) => last = e,
        }
    }
    Err(last)
}

impl TcpOut {
    fn new(addrs: Vec<SocketAddr>) -> Self {
        let mut this = Self {
            addrs,
            state: TcpOutState::Idle {
                retry_at: Instant::now(),
            },
            backoff: TCP_RETRY_MIN,
            lost: false,
            retired: DecoderStats::default(),
            buf: vec![0; STREAM_RECV_BUFFER],
        };
        this.start_attempt();
        this
    }

    fn start_attempt(&mut self) {
        let (tx, rx) = mpsc::channel();
        let addrs = self.addrs.clone();
        let spawned = std::thread::Builder::new()
            .name("tcpout-connect".into())
            .spawn(move || {
                // The endpoint may have been dropped meanwhile; then nobody wants the result.
                let _ = tx.send(connect_any(&addrs));
            });
        self.state = match spawned {
            Ok(_) => TcpOutState::Connecting(rx),
            Err(e) => {
                tracing::warn!(error = %e, "tcpout: cannot start a connection thread");
                TcpOutState::Idle {
                    retry_at: Instant::now() + self.backoff,
                }
            }
        };
    }

    fn schedule_retry(&mut self, c: &mut Counters, error: &dyn fmt::Display) {
        c.connect_failures += 1;
        let level_warn = c.connect_failures == 1;
        if level_warn {
            tracing::warn!(addrs = ?self.addrs, %error, retry_in = ?self.backoff, "tcpout: connect failed, retrying");
        } else {
            tracing::debug!(addrs = ?self.addrs, %error, retry_in = ?self.backoff, "tcpout: connect failed, retrying");
        }
        self.state = TcpOutState::Idle {
            retry_at: Instant::now() + self.backoff,
        };
        self.backoff = (self.backoff * 2).min(TCP_RETRY_MAX);
    }

    /// Moves the connection state machine forward without blocking.
    fn advance(&mut self, c: &mut Counters) {
        match &self.state {
            TcpOutState::Idle { retry_at } if Instant::now() >= *retry_at => self.start_attempt(),
            TcpOutState::Idle { .. } | TcpOutState::Connected(_) => {}
            TcpOutState::Connecting(rx) => match rx.try_recv() {
                Err(TryRecvError::Empty) => {}
                Ok(Ok((stream, peer))) => match TcpConn::new(stream, peer) {
                    Ok(conn) => {
                        tracing::info!(%peer, "tcpout: connected");
                        self.backoff = TCP_RETRY_MIN;
                        self.state = TcpOutState::Connected(conn);
                        if std::mem::take(&mut self.lost) {
                            c.reconnects += 1;
                            c.event(LinkEvent::Restored);
                        }
                    }
                    Err(e) => self.schedule_retry(c, &e),
                },
                Ok(Err(e)) => self.schedule_retry(c, &e),
                Err(TryRecvError::Disconnected) => {
                    self.schedule_retry(c, &"connection thread ended without a result");
                }
            },
        }
    }

    fn lose_connection(&mut self, c: &mut Counters, reason: &dyn fmt::Display) {
        if let TcpOutState::Connected(conn) = &self.state {
            tracing::warn!(peer = %conn.peer, %reason, "tcpout: connection lost, reconnecting");
            self.retired += conn.rx.decoder.stats();
        }
        c.disconnects += 1;
        if !self.lost {
            self.lost = true;
            c.event(LinkEvent::Lost {
                error: reason.to_string(),
            });
        }
        self.start_attempt();
    }
}

impl Transport for TcpOut {
    fn local_addr(&self) -> Option<SocketAddr> {
        match &self.state {
            TcpOutState::Connected(conn) => conn.stream.local_addr().ok(),
            _ => None,
        }
    }

    fn poll_recv(&mut self, inbox: &mut Inbox<'_>, c: &mut Counters) -> Result<(), Failure> {
        self.advance(c);
        if let TcpOutState::Connected(conn) = &mut self.state {
            match conn.poll(&mut self.buf, inbox, c) {
                Ok(StreamState::Open) => {}
                Ok(StreamState::Closed) => self.lose_connection(c, &"closed by peer"),
                Err(e) => self.lose_connection(c, &e),
            }
        }
        Ok(())
    }

    fn send(&mut self, frame: &[u8], c: &mut Counters) -> Result<(), Failure> {
        self.advance(c);
        let TcpOutState::Connected(conn) = &mut self.state else {
            c.dropped_out += 1;
            return Ok(());
        };
        if let Err(e) = conn.tx.send(&mut conn.stream, frame, c) {
            self.lose_connection(c, &e);
        }
        Ok(())
    }

    fn peers(&self) -> usize {
        usize::from(matches!(self.state, TcpOutState::Connected(_)))
    }

    fn decoder_stats(&self) -> DecoderStats {
        let mut stats = self.retired;
        if let TcpOutState::Connected(conn) = &self.state {
            stats += conn.rx.decoder.stats();
        }
        stats
    }
}

// ---------------------------------------------------------------------------------------------
// serial
// ---------------------------------------------------------------------------------------------

/// A serial port opened with a zero timeout: serialport reports "no data" and "cannot write
/// now" as `TimedOut`, which this adapter turns into `WouldBlock`.
struct ZeroTimeoutPort(Box<dyn serialport::SerialPort>);

fn timed_out_to_would_block(e: io::Error) -> io::Error {
    if e.kind() == io::ErrorKind::TimedOut {
        io::ErrorKind::WouldBlock.into()
    } else {
        e
    }
}

impl Read for ZeroTimeoutPort {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.0.read(buf).map_err(timed_out_to_would_block)
    }
}

impl Write for ZeroTimeoutPort {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.0.write(buf).map_err(timed_out_to_would_block)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.0.flush().map_err(timed_out_to_would_block)
    }
}

fn open_serial(path: &str, baud: u32) -> Result<ZeroTimeoutPort, serialport::Error> {
    serialport::new(path, baud)
        .timeout(Duration::ZERO)
        .open()
        .map(ZeroTimeoutPort)
}

/// An open serial device.
struct SerialLine {
    port: ZeroTimeoutPort,
    rx: StreamRx,
    tx: TxQueue,
    opened_at: Instant,
}

impl SerialLine {
    fn new(port: ZeroTimeoutPort) -> Self {
        Self {
            port,
            rx: StreamRx::new(Source::Serial),
            tx: TxQueue::new(SERIAL_TX_QUEUE),
            opened_at: Instant::now(),
        }
    }
}

/// A serial device that is reopened with backoff when it goes away.
struct Serial {
    path: String,
    baud: u32,
    /// `None` while the device is gone.
    line: Option<SerialLine>,
    /// When to try reopening (while `line` is `None`).
    retry_at: Instant,
    /// The delay after the next failure.
    backoff: Duration,
    retired: DecoderStats,
    buf: Vec<u8>,
}

impl fmt::Debug for Serial {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Serial")
            .field("path", &self.path)
            .field("baud", &self.baud)
            .field("open", &self.line.is_some())
            .field("backoff", &self.backoff)
            .finish_non_exhaustive()
    }
}

impl Serial {
    fn new(path: String, baud: u32, port: ZeroTimeoutPort) -> Self {
        Self {
            path,
            baud,
            line: Some(SerialLine::new(port)),
            retry_at: Instant::now(),
            backoff: SERIAL_RETRY_MIN,
            retired: DecoderStats::default(),
            buf: vec![0; STREAM_RECV_BUFFER],
        }
    }

    /// Closes the device after `error` and schedules the reopening.
    fn lose(&mut self, error: &io::Error, c: &mut Counters) {
        let Some(line) = self.line.take() else {
            return;
        };
        self.retired += line.rx.decoder.stats();
        if line.opened_at.elapsed() >= SERIAL_RETRY_MAX {
            self.backoff = SERIAL_RETRY_MIN;
        }
        tracing::warn!(path = %self.path, %error, retry_in = ?self.backoff, "serial: device lost, reopening");
        c.disconnects += 1;
        c.event(LinkEvent::Lost {
            error: error.to_string(),
        });
        self.retry_at = Instant::now() + self.backoff;
        self.backoff = (self.backoff * 2).min(SERIAL_RETRY_MAX);
    }

    /// Reopens the device when the backoff has passed.
    fn advance(&mut self, c: &mut Counters) {
        if self.line.is_some() || Instant::now() < self.retry_at {
            return;
        }
        match open_serial(&self.path, self.baud) {
            Ok(port) => {
                tracing::info!(path = %self.path, "serial: device reopened");
                self.line = Some(SerialLine::new(port));
                c.reconnects += 1;
                c.event(LinkEvent::Restored);
            }
            Err(error) => {
                tracing::debug!(path = %self.path, %error, retry_in = ?self.backoff, "serial: cannot reopen yet");
                c.connect_failures += 1;
                self.retry_at = Instant::now() + self.backoff;
                self.backoff = (self.backoff * 2).min(SERIAL_RETRY_MAX);
            }
        }
    }
}

impl Transport for Serial {
    fn local_addr(&self) -> Option<SocketAddr> {
        None
    }

    fn poll_recv(&mut self, inbox: &mut Inbox<'_>, c: &mut Counters) -> Result<(), Failure> {
        self.advance(c);
        let Some(line) = &mut self.line else {
            return Ok(());
        };
        // A serial line has no "closed by peer": a read of 0 bytes just means nothing more now,
        // and a vanished device (or a hung-up pty) shows up as an error.
        let result = line
            .rx
            .read(&mut line.port, &mut self.buf, inbox, c)
            .and_then(|_| line.tx.flush(&mut line.port, c));
        if let Err(e) = result {
            self.lose(&e, c);
        }
        Ok(())
    }

    fn send(&mut self, frame: &[u8], c: &mut Counters) -> Result<(), Failure> {
        self.advance(c);
        let Some(line) = &mut self.line else {
            c.dropped_out += 1;
            return Ok(());
        };
        if let Err(e) = line.tx.send(&mut line.port, frame, c) {
            self.lose(&e, c);
        }
        Ok(())
    }

    fn peers(&self) -> usize {
        usize::from(self.line.is_some())
    }

    fn decoder_stats(&self) -> DecoderStats {
        let mut stats = self.retired;
        if let Some(line) = &self.line {
            stats += line.rx.decoder.stats();
        }
        stats
    }
}
