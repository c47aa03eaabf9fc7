//! `blimp observe`: a live view of every blimp on the Zenoh network (from the mirror's raw
//! frames and liveliness tokens), optionally recorded as a tlog and plotted at the end.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use link::frame::FrameDecoder;
use link::mirror::{
    DEFAULT_ENDPOINT, Observer, ObserverConfig, ObserverEvent, VehicleStatus, ZenohMode, mode_name,
};
use link::tlog::TlogWriter;
use mavlink::dialects::common::{MavMessage, MavModeFlag};
use plotters::prelude::*;

/// Which blimps to show.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SysidFilter {
    /// Every one.
    All,
    /// One system id.
    One(u8),
}

impl std::str::FromStr for SysidFilter {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "all" {
            return Ok(SysidFilter::All);
        }
        s.parse()
            .map(SysidFilter::One)
            .map_err(|_| format!("expected a system id (1-255) or `all`, got {s:?}"))
    }
}

impl SysidFilter {
    fn admits(self, id: u8) -> bool {
        match self {
            SysidFilter::All => true,
            SysidFilter::One(n) => n == id,
        }
    }
}

/// Arguments of `blimp observe`.
#[derive(clap::Args, Clone, Debug)]
pub struct ObserveArgs {
    /// Zenoh endpoint to connect to (repeatable): a blimp's mirror, a zenohd router.
    /// Default: tcp/127.0.0.1:7447, the mirror of a local `blimp sim`.
    #[arg(long)]
    pub connect: Vec<String>,
    /// Zenoh endpoint to listen on (repeatable), for blimps that connect to the observer
    /// (`blimp sim --zenoh-connect`). With --listen and no --connect, nothing is connected.
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh mode: peer or client.
    #[arg(long, default_value = "peer", value_parser = parse_mode)]
    pub mode: ZenohMode,
    /// Key prefix the blimps publish under (their `[zenoh] namespace`).
    #[arg(long, default_value = "")]
    pub namespace: String,
    /// A Zenoh JSON5 configuration file (TLS, authentication); the flags apply on top.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Multicast scouting (find blimps on the LAN without endpoints).
    #[arg(long)]
    pub scouting: bool,
    /// Show one system id, or `all`.
    #[arg(long, default_value = "all")]
    pub sysid: SysidFilter,
    /// Save every received frame (of the shown blimps) to this tlog.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Draw the tracks to this PNG at the end.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Stop after this many seconds (default: Ctrl-C).
    #[arg(long)]
    pub duration: Option<f64>,
}

fn parse_mode(s: &str) -> Result<ZenohMode, String> {
    match s {
        "peer" => Ok(ZenohMode::Peer),
        "client" => Ok(ZenohMode::Client),
        "router" => Ok(ZenohMode::Router),
        _ => Err(format!("expected peer, client or router, got {s:?}")),
    }
}

/// What the observer knows about one blimp.
#[derive(Clone, Debug, Default)]
pub struct BlimpView {
    /// Liveliness token present.
    pub online: bool,
    /// Mode name.
    pub mode: Option<String>,
    /// Whether the last HEARTBEAT said the motors are armed.
    pub armed: bool,
    /// Last position, local NED m.
    pub position: Option<[f32; 3]>,
    /// Last heading, rad.
    pub yaw: Option<f32>,
    /// Mission (current, total).
    pub mission: Option<(u16, u16)>,
    /// Frames received.
    pub frames: u64,
    /// Frames missed (gaps in the MAVLink sequence).
    pub missed: u64,
    /// Frames dropped by the blimp's mirror (from its status).
    pub mirror_dropped: u64,
    /// Received frames per second, over the last second.
    pub rate_hz: f64,
    /// Track (x, y) for the plot.
    pub track: Vec<(f64, f64)>,
    last_seq: Option<u8>,
    window: u64,
}

impl BlimpView {
    fn take(&mut self, seq: u8, msg: &MavMessage) {
        self.frames += 1;
        self.window += 1;
        if let Some(last) = self.last_seq {
            self.missed += u64::from(seq.wrapping_sub(last).wrapping_sub(1));
        }
        self.last_seq = Some(seq);
        match msg {
            MavMessage::HEARTBEAT(hb) => {
                self.mode = Some(mode_name(hb.custom_mode));
                self.armed = hb
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            }
            MavMessage::LOCAL_POSITION_NED(p) => {
                self.position = Some([p.x, p.y, p.z]);
                self.track.push((f64::from(p.x), f64::from(p.y)));
            }
            MavMessage::ATTITUDE(a) => self.yaw = Some(a.yaw),
            MavMessage::MISSION_CURRENT(m) => self.mission = Some((m.seq, m.total)),
            _ => {}
        }
    }

    fn merge_status(&mut self, s: &VehicleStatus) {
        if self.mode.is_none() {
            self.mode.clone_from(&s.mode);
        }
        if let Some(a) = s.armed {
            self.armed = a;
        }
        if self.mission.is_none() {
            self.mission = s.mission.as_ref().map(|m| (m.seq, m.total));
        }
        self.mirror_dropped = s.dropped;
    }
}

/// Runs the observer until --duration or Ctrl-C. Returns the views (for tests and summaries).
pub fn run(args: &ObserveArgs) -> anyhow::Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    // A second handler (tests call run twice) is not an error worth failing for.
    let _ = ctrlc::set_handler(move || s.store(true, Ordering::Relaxed));
    let views = observe(args, &stop)?;
    if let Some(path) = &args.plot {
        plot_tracks(path, &views)?;
        println!("tracks: {}", path.display());
    }
    Ok(())
}

/// The observation loop.
pub fn observe(args: &ObserveArgs, stop: &AtomicBool) -> anyhow::Result<BTreeMap<u8, BlimpView>> {
    let connect = if args.connect.is_empty() && args.listen.is_empty() {
        vec![DEFAULT_ENDPOINT.to_string()]
    } else {
        args.connect.clone()
    };
    let observer = Observer::open(&ObserverConfig {
        mode: args.mode,
        connect,
        listen: args.listen.clone(),
        multicast_scouting: args.scouting,
        namespace: args.namespace.clone(),
        config_file: args.zenoh_config.clone(),
    })
    .context("opening the Zenoh session")?;
    let mut tlog = match &args.record {
        Some(p) => {
            Some(TlogWriter::create(p).with_context(|| format!("creating {}", p.display()))?)
        }
        None => None,
    };
    let mut views: BTreeMap<u8, BlimpView> = BTreeMap::new();
    let mut decoder = FrameDecoder::new();
    let start = Instant::now();
    let deadline = args
        .duration
        .map(|d| start + Duration::from_secs_f64(d.max(0.0)));
    let tty = std::io::stdout().is_terminal();
    let mut next_draw = start + Duration::from_secs(1);
    let mut next_status = start;
    let mut last_draw = start;
    while !stop.load(Ordering::Relaxed) && deadline.is_none_or(|d| Instant::now() < d) {
        if Instant::now() >= next_status {
            next_status = Instant::now() + Duration::from_secs(5);
            for s in observer.query_status(None, Duration::from_millis(300)) {
                if args.sysid.admits(s.system_id) {
                    views.entry(s.system_id).or_default().merge_status(&s);
                }
            }
        }
        while let Some(ev) = observer.recv_timeout(Duration::from_millis(20)) {
            match ev {
                ObserverEvent::Online(id) if args.sysid.admits(id) => {
                    views.entry(id).or_default().online = true;
                }
                ObserverEvent::Offline(id) if args.sysid.admits(id) => {
                    views.entry(id).or_default().online = false;
                }
                ObserverEvent::Frame { unix_us, bytes } => {
                    decoder.push(&bytes);
                    while let Some(frame) = decoder.next_frame() {
                        if !args.sysid.admits(frame.system_id) {
                            continue;
                        }
                        if let Some(t) = &mut tlog {
                            t.write(unix_us, &frame.bytes).context("writing the tlog")?;
                        }
                        let view = views.entry(frame.system_id).or_default();
                        if let Ok((_, msg)) = frame.decode() {
                            view.take(frame.sequence, &msg);
                        }
                    }
                }
                _ => {}
            }
            if Instant::now() >= next_draw {
                break;
            }
        }
        if Instant::now() >= next_draw {
            let dt = last_draw.elapsed().as_secs_f64().max(1e-3);
            last_draw = Instant::now();
            next_draw = last_draw + Duration::from_secs(1);
            for v in views.values_mut() {
                v.rate_hz = v.window as f64 / dt;
                v.window = 0;
            }
            draw(&views, start.elapsed(), tty);
        }
    }
    if let Some(t) = &mut tlog {
        t.flush().context("flushing the tlog")?;
    }
    if !tty {
        draw(&views, start.elapsed(), false);
    }
    Ok(views)
}

fn draw(views: &BTreeMap<u8, BlimpView>, elapsed: Duration, tty: bool) {
    let mut out = String::new();
    if tty {
        out.push_str("\x1b[2J\x1b[H");
    }
    out.push_str(&format!(
        "blimp observe  t={:.0}s  {} blimp(s)\n",
        elapsed.as_secs_f64(),
        views.len()
    ));
    out.push_str(&format!(
        "{:>5} {:<7} {:<9} {:<5} {:>7} {:>7} {:>7} {:>7} {:>9} {:>7} {:>8} {:>7} {:>7}\n",
        "sysid",
        "state",
        "mode",
        "armed",
        "x m",
        "y m",
        "h m",
        "yaw deg",
        "mission",
        "msg/s",
        "frames",
        "missed",
        "dropped"
    ));
    for (id, v) in views {
        let p = v.position;
        let f = |o: Option<f32>| o.map_or("-".to_string(), |x| format!("{x:.2}"));
        out.push_str(&format!(
            "{:>5} {:<7} {:<9} {:<5} {:>7} {:>7} {:>7} {:>7} {:>9} {:>7.1} {:>8} {:>7} {:>7}\n",
            id,
            if v.online { "online" } else { "offline" },
            v.mode.as_deref().unwrap_or("-"),
            if v.armed { "yes" } else { "no" },
            f(p.map(|p| p[0])),
            f(p.map(|p| p[1])),
            f(p.map(|p| -p[2])),
            v.yaw
                .map_or("-".to_string(), |y| format!("{:.1}", y.to_degrees())),
            v.mission
                .map_or("-".to_string(), |(s, t)| format!("{}/{}", s.min(t), t)),
            v.rate_hz,
            v.frames,
            v.missed,
            v.mirror_dropped
        ));
    }
    let mut stdout = std::io::stdout().lock();
    let _ = stdout.write_all(out.as_bytes());
    let _ = stdout.flush();
}

/// Top-down tracks of every blimp seen (x north up, y east right), one colour each.
pub fn plot_tracks(path: &Path, views: &BTreeMap<u8, BlimpView>) -> anyhow::Result<()> {
    let extent = views
        .values()
        .flat_map(|v| v.track.iter())
        .fold(2.0_f64, |m, &(x, y)| m.max(x.abs()).max(y.abs()));
    let tracks = views
        .iter()
        .enumerate()
        .map(|(i, (id, v))| runtime::plot::Track {
            label: format!("sysid {id}"),
            colour: Palette99::pick(i).to_rgba(),
            width: 2,
            points: Box::new(v.track.iter().copied()),
        })
        .collect();
    runtime::plot::top_down(
        path,
        "Observed tracks (x north up, y east right)",
        extent * 1.05,
        tracks,
        &[],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sysid_filter_parses() {
        assert_eq!("all".parse(), Ok(SysidFilter::All));
        assert_eq!("3".parse(), Ok(SysidFilter::One(3)));
        assert!("x".parse::<SysidFilter>().is_err());
        assert!(SysidFilter::One(3).admits(3) && !SysidFilter::One(3).admits(4));
    }

    #[test]
    fn view_counts_sequence_gaps() {
        let mut v = BlimpView::default();
        let hb = MavMessage::HEARTBEAT(Default::default());
        v.take(254, &hb);
        v.take(255, &hb);
        v.take(2, &hb);
        assert_eq!((v.frames, v.missed), (3, 2));
    }
}
