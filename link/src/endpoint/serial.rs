//! `serial:DEVICE:BAUD`: the line, reopened with back-off when the device goes away.

use super::*; // the parent's imports, limits and shared types

/// A serial port opened with a zero timeout: serialport reports "no data" and "cannot write
/// now" as `TimedOut`, which this adapter turns into `WouldBlock`.
pub(super) struct ZeroTimeoutPort(Box<dyn serialport::SerialPort>);

pub(super) fn timed_out_to_would_block(e: io::Error) -> io::Error {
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

pub(super) fn open_serial(path: &str, baud: u32) -> Result<ZeroTimeoutPort, serialport::Error> {
    serialport::new(path, baud)
        .timeout(Duration::ZERO)
        .open()
        .map(ZeroTimeoutPort)
}

/// An open serial device.
pub(super) struct SerialLine {
    pub(super) port: ZeroTimeoutPort,
    pub(super) rx: StreamRx,
    pub(super) tx: TxQueue,
    pub(super) opened_at: Instant,
}

impl SerialLine {
    pub(super) fn new(port: ZeroTimeoutPort) -> Self {
        Self {
            port,
            rx: StreamRx::new(Source::Serial),
            tx: TxQueue::new(SERIAL_TX_QUEUE),
            opened_at: Instant::now(),
        }
    }
}

/// A serial device that is reopened with backoff when it goes away.
pub(super) struct Serial {
    pub(super) path: String,
    pub(super) baud: u32,
    /// `None` while the device is gone.
    pub(super) line: Option<SerialLine>,
    /// When to try reopening (while `line` is `None`).
    pub(super) retry_at: Instant,
    /// The delay after the next failure.
    pub(super) backoff: Duration,
    pub(super) retired: DecoderStats,
    pub(super) buf: Vec<u8>,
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
    pub(super) fn new(path: String, baud: u32, port: ZeroTimeoutPort) -> Self {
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
    pub(super) fn lose(&mut self, error: &io::Error, c: &mut Counters) {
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
    pub(super) fn advance(&mut self, c: &mut Counters) {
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
