//! Benchmark of the mirror on loopback: latency from `GcsLinks::send` to a Zenoh subscriber in
//! another session, the highest sustained rate without loss, and what the tap costs the
//! control loop.

use std::net::{TcpListener, UdpSocket};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::{ATTITUDE_DATA, MavMessage};

use super::{Mirror, MirrorConfig, MirrorError, Observer, ObserverConfig, ObserverEvent};
use crate::endpoint::EndpointSpec;
use crate::frame::FrameDecoder;
use crate::router::GcsLinks;

/// Results of [`bench_mirror`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BenchReport {
    /// Messages in the latency run.
    pub latency_samples: usize,
    /// Send -> subscriber callback, median, µs.
    pub latency_p50_us: f64,
    /// Send -> subscriber callback, 99th percentile, µs.
    pub latency_p99_us: f64,
    /// (offered rate msg/s, received / sent, mirror drops) per rate tried.
    pub rates: Vec<(f64, f64, u64)>,
    /// Highest offered rate with every message received and none dropped, msg/s.
    pub max_lossless_rate: f64,
    /// `GcsLinks::send` to one UDP endpoint without the tap: median, p99, ns.
    pub send_without_tap_ns: (f64, f64),
    /// The same with the mirror's tap: median, p99, ns.
    pub send_with_tap_ns: (f64, f64),
}

/// A free TCP port on loopback (bound and released; racy but fine for a benchmark or test).
pub fn free_tcp_port() -> std::io::Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Runs the benchmark: `latency_n` messages at 500 Hz for the latency, one second at each of
/// `rates` (msg/s) for the sustained rate, `cost_n` sends each way for the cost.
pub fn bench_mirror(
    latency_n: usize,
    rates: &[f64],
    cost_n: usize,
) -> Result<BenchReport, MirrorError> {
    let port = free_tcp_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let config = MirrorConfig {
        listen: vec![endpoint.clone()],
        queue_capacity: 4096,
        ..MirrorConfig::default()
    };
    let mirror = Mirror::start(&config, 1, "bench")?;
    let observer = Observer::open(&ObserverConfig {
        connect: vec![endpoint],
        ..ObserverConfig::default()
    })?;
    wait_online(&observer, 1, Duration::from_secs(5));
    // Declarations propagate asynchronously: let the subscriber reach the mirror.
    std::thread::sleep(Duration::from_millis(300));

    let sink = UdpSocket::bind("127.0.0.1:0")?;
    let spec: EndpointSpec = format!("udpout:{}", sink.local_addr()?)
        .parse()
        .map_err(|e| std::io::Error::other(format!("{e:?}")))?;
    let mut plain = GcsLinks::open(std::slice::from_ref(&spec), 1, 1)
        .map_err(|e| std::io::Error::other(e.to_string()))?;
    let mut tapped = GcsLinks::open(std::slice::from_ref(&spec), 1, 1)
        .map_err(|e| std::io::Error::other(e.to_string()))?;
    tapped.add_tap(Box::new(mirror.tap()));
    let mut report = BenchReport::default();

    // Latency: paced sends; each frame carries its index in time_boot_ms.
    let mut sent_us = vec![0u64; latency_n];
    let mut got_us = vec![0u64; latency_n];
    let mut decoder = FrameDecoder::new();
    let period = Duration::from_micros(2000);
    let mut next = Instant::now();
    for (i, at) in sent_us.iter_mut().enumerate() {
        *at = unix_us();
        tapped.send(&attitude(i as u32));
        next += period;
        while Instant::now() < next {
            drain(&observer, &mut decoder, &mut got_us);
            std::thread::yield_now();
        }
    }
    let end = Instant::now() + Duration::from_secs(1);
    while Instant::now() < end && got_us.contains(&0) {
        drain(&observer, &mut decoder, &mut got_us);
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut lat: Vec<f64> = sent_us
        .iter()
        .zip(&got_us)
        .filter(|&(_, &g)| g != 0)
        .map(|(&s, &g)| g.saturating_sub(s) as f64)
        .collect();
    report.latency_samples = lat.len();
    (report.latency_p50_us, report.latency_p99_us) = p50_p99(&mut lat);

    // Sustained rate: one second at each rate, counting what arrives.
    for &rate in rates {
        let n = rate.round() as usize;
        let mut got = vec![0u64; n];
        let drops_before = mirror.stats().dropped;
        let start = Instant::now();
        for i in 0..n {
            let due = start + Duration::from_secs_f64(i as f64 / rate);
            while Instant::now() < due {
                drain(&observer, &mut decoder, &mut got);
            }
            tapped.send(&attitude(i as u32));
        }
        mirror.flush(Duration::from_secs(2));
        let end = Instant::now() + Duration::from_secs(1);
        while Instant::now() < end && got.contains(&0) {
            drain(&observer, &mut decoder, &mut got);
            std::thread::sleep(Duration::from_millis(1));
        }
        let received = got.iter().filter(|&&g| g != 0).count();
        let drops = mirror.stats().dropped - drops_before;
        report
            .rates
            .push((rate, received as f64 / n.max(1) as f64, drops));
        if received == n && drops == 0 && rate > report.max_lossless_rate {
            report.max_lossless_rate = rate;
        }
    }

    // Cost on the control loop: each send timed alone, at 1 kHz.
    for (links, out) in [
        (&mut plain, &mut report.send_without_tap_ns),
        (&mut tapped, &mut report.send_with_tap_ns),
    ] {
        let mut ns = Vec::with_capacity(cost_n);
        for i in 0..cost_n {
            let msg = attitude(i as u32);
            let t = Instant::now();
            links.send(&msg);
            ns.push(t.elapsed().as_nanos() as f64);
            let until = t + Duration::from_millis(1);
            while Instant::now() < until {
                while observer.try_recv().is_some() {}
                std::thread::yield_now();
            }
        }
        *out = p50_p99(&mut ns);
    }
    Ok(report)
}

fn attitude(i: u32) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: i,
        yaw: 0.25,
        ..ATTITUDE_DATA::default()
    })
}

fn drain(observer: &Observer, decoder: &mut FrameDecoder, got: &mut [u64]) {
    while let Some(ev) = observer.try_recv() {
        if let ObserverEvent::Frame { unix_us, bytes } = ev {
            decoder.push(&bytes);
            while let Some(f) = decoder.next_frame() {
                if let Ok((_, MavMessage::ATTITUDE(a))) = f.decode()
                    && let Some(slot) = got.get_mut(a.time_boot_ms as usize)
                    && *slot == 0
                {
                    *slot = unix_us;
                }
            }
        }
    }
}

/// Waits for the liveliness token of `system_id`.
pub fn wait_online(observer: &Observer, system_id: u8, timeout: Duration) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if let Some(ObserverEvent::Online(id)) = observer.recv_timeout(Duration::from_millis(50))
            && id == system_id
        {
            return true;
        }
    }
    false
}

fn p50_p99(v: &mut [f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}

fn unix_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}
