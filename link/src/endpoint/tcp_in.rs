//! `tcpin`: a listener and its clients.

use super::*; // the parent's imports, limits and shared types

#[derive(Debug)]
pub(super) struct TcpIn {
    pub(super) listener: TcpListener,
    pub(super) clients: Vec<TcpConn>,
    pub(super) retired: DecoderStats,
    pub(super) buf: Vec<u8>,
}

impl TcpIn {
    pub(super) fn bind(spec: &EndpointSpec, local: SocketAddr) -> Result<Self, LinkError> {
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
    pub(super) fn accept(&mut self, c: &mut Counters) -> Result<(), Failure> {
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

    pub(super) fn drop_client(
        &mut self,
        index: usize,
        reason: &dyn fmt::Display,
        c: &mut Counters,
    ) {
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
