//! Byte streams (TCP, serial): the bounded send queue and the receive side shared by every stream transport.

use super::*; // the parent's imports, limits and shared types

/// Bytes accepted for a stream but not yet taken by the OS. Whole frames only: a frame that does
/// not fit is dropped, never cut, so the stream stays in sync.
#[derive(Debug)]
pub(super) struct TxQueue {
    pub(super) pending: Vec<u8>,
    pub(super) capacity: usize,
}

impl TxQueue {
    pub(super) fn new(capacity: usize) -> Self {
        Self {
            pending: Vec::new(),
            capacity,
        }
    }

    /// Writes as much of the queue as the OS takes now.
    pub(super) fn flush(&mut self, w: &mut impl Write, c: &mut Counters) -> io::Result<()> {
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
    pub(super) fn send(
        &mut self,
        w: &mut impl Write,
        frame: &[u8],
        c: &mut Counters,
    ) -> io::Result<()> {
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
pub(super) enum StreamState {
    Open,
    /// The peer closed the connection (read returned 0).
    Closed,
}

/// One byte stream's receiving side: its decoder and its sender's token bucket.
#[derive(Debug)]
pub(super) struct StreamRx {
    pub(super) source: Source,
    pub(super) decoder: FrameDecoder,
    pub(super) bucket: TokenBucket,
    /// When a read last returned bytes.
    pub(super) last_heard: Instant,
}

impl StreamRx {
    pub(super) fn new(source: Source) -> Self {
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
    pub(super) fn read(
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
pub(super) struct TcpConn {
    pub(super) stream: TcpStream,
    pub(super) peer: SocketAddr,
    pub(super) rx: StreamRx,
    pub(super) tx: TxQueue,
    /// Sent a valid HEARTBEAT: never evicted for a newcomer.
    pub(super) heartbeat: bool,
}

impl TcpConn {
    pub(super) fn new(stream: TcpStream, peer: SocketAddr) -> io::Result<Self> {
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
    pub(super) fn poll(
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
