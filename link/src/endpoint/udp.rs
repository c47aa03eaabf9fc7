//! `udpout` and `udpin`: one datagram socket, a decoder and a token bucket per peer.

use super::*; // the parent's imports, limits and shared types

#[derive(Debug)]
pub(super) struct UdpPeer {
    pub(super) decoder: FrameDecoder,
    pub(super) bucket: TokenBucket,
    pub(super) last_heard: Instant,
    /// Sent a valid HEARTBEAT: never evicted for a newcomer.
    pub(super) heartbeat: bool,
}

/// `udpout` (with a `target`) and `udpin` (replying to recent peers).
#[derive(Debug)]
pub(super) struct Udp {
    pub(super) socket: UdpSocket,
    pub(super) target: Option<SocketAddr>,
    pub(super) peers: BTreeMap<SocketAddr, UdpPeer>,
    pub(super) retired: DecoderStats,
    pub(super) buf: Vec<u8>,
}

impl Udp {
    pub(super) fn bind(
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

    pub(super) fn forget_silent_peers(&mut self, now: Instant) {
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
    pub(super) fn admit(
        &mut self,
        from: SocketAddr,
        now: Instant,
        c: &mut Counters,
    ) -> Option<&mut UdpPeer> {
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

    pub(super) fn send_to(
        &self,
        frame: &[u8],
        to: SocketAddr,
        c: &mut Counters,
    ) -> Result<(), Failure> {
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
