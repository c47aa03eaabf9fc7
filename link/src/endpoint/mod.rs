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

mod error;
mod serial;
mod source;
mod spec;
mod stream;
mod tcp_in;
mod tcp_out;
mod udp;

pub use error::{LinkError, Operation};
use serial::{Serial, open_serial};
pub use source::{EndpointStats, LinkEvent, Received, RecvLimits, Source};
pub use spec::{EndpointSpec, SpecError};
use stream::{StreamRx, StreamState, TcpConn, TxQueue};
use tcp_in::TcpIn;
use tcp_out::TcpOut;
use udp::Udp;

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
