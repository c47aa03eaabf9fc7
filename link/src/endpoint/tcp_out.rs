//! `tcpout`: one connection to a server, reconnected with back-off.

use super::*; // the parent's imports, limits and shared types

#[derive(Debug)]
pub(super) enum TcpOutState {
    /// Waiting to start the next attempt.
    Idle {
        retry_at: Instant,
    },
    /// A background thread is connecting.
    Connecting(Receiver<io::Result<(TcpStream, SocketAddr)>>),
    Connected(TcpConn),
}

#[derive(Debug)]
pub(super) struct TcpOut {
    pub(super) addrs: Vec<SocketAddr>,
    pub(super) state: TcpOutState,
    pub(super) backoff: Duration,
    /// Lost a connection and not yet back: the next connection is a [`LinkEvent::Restored`].
    pub(super) lost: bool,
    pub(super) retired: DecoderStats,
    pub(super) buf: Vec<u8>,
}

/// Tries each resolved address in turn, like `TcpStream::connect`, but with a timeout.
pub(super) fn connect_any(addrs: &[SocketAddr]) -> io::Result<(TcpStream, SocketAddr)> {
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
    pub(super) fn new(addrs: Vec<SocketAddr>) -> Self {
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

    pub(super) fn start_attempt(&mut self) {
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

    pub(super) fn schedule_retry(&mut self, c: &mut Counters, error: &dyn fmt::Display) {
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
    pub(super) fn advance(&mut self, c: &mut Counters) {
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

    pub(super) fn lose_connection(&mut self, c: &mut Counters, reason: &dyn fmt::Display) {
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
