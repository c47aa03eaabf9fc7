//! `blimp`: MAVLink autopilot bridge for miniature indoor blimps, with a software-in-the-loop
//! simulator. See README.md.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::Context;
use blimp::config::{Config, SecurityConfig};
use blimp::experiment::{self, ExperimentOptions};
use blimp::sitl::{SitlOptions, Speed};
use clap::{Parser, Subcommand};
use link::endpoint::EndpointSpec;

#[derive(Parser)]
#[command(
    name = "blimp",
    version,
    about = "MAVLink autopilot bridge for miniature indoor blimps (GT-MAB), with a software-in-the-loop simulator"
)]
struct Cli {
    /// Configuration file (TOML); every section optional.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Log filter (tracing env-filter syntax), e.g. `info`, `link=debug`.
    #[arg(long, global = true, default_value = "warn")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fly the paper's experiment in simulation (take off, 2 m square counter-clockwise, land)
    /// and write the report; or, with --serve, wait for a ground station to fly it.
    Sim(SimArgs),
    /// Run the gondola microcontroller emulator on a serial device or UDP, in real time.
    Gondola(GondolaArgs),
    /// Fly real hardware: the gondola on a serial device or UDP, a V4L2 camera (or a replayed
    /// folder), the CNN, the three PIDs and the MAVLink ground stations, on the wall clock.
    Fly(FlyArgs),
    /// Benchmarks (see BENCHMARKS.md).
    Bench(blimp::bench::BenchArgs),
    /// Render a dataset of camera images and poses (or inspect one with --inspect DIR).
    Dataset(blimp::dataset_cmd::DatasetArgs),
    /// Record a dataset from a camera and motion-capture poses on a MAVLink endpoint.
    Record(blimp::record::RecordArgs),
    /// Train the localization CNN on a dataset (the paper's recipe by default).
    Train(blimp::train_cmd::TrainArgs),
    /// Adapt the CNN to a new room: from a recorded dataset (or the room's file) to a model
    /// that flies there, within a time budget (README "Fly in your own room").
    Adapt(blimp::adapt::AdaptArgs),
    /// Evaluate a model on a dataset's test split (the paper's Table I).
    Eval(blimp::train_cmd::EvalArgs),
    /// Occlusion sensitivity: slide a black patch over test images (the paper's Fig. 5).
    Ablate(blimp::train_cmd::AblateArgs),
    /// Average the weights of models or checkpoints of one run (checkpoint averaging).
    Average(blimp::train_cmd::AverageArgs),
    /// Show or convert mission files (QGroundControl .plan, QGC WPL 110).
    Mission(blimp::mission_cmd::MissionArgs),
    /// Watch every blimp on the Zenoh network (mode, pose, mission, rates), optionally
    /// recording a tlog and plotting the tracks.
    Observe(blimp::observe::ObserveArgs),
}

#[derive(clap::Args)]
struct SimArgs {
    /// Localization: `cnn` (the shipped CNN on rendered camera frames, filtered), `raw` (the
    /// same CNN unfiltered, as in the paper), `truth` (the true pose plus noise).
    #[arg(long, value_enum, default_value = "cnn")]
    localization: blimp::localization::LocalizationMode,
    /// Model file for `cnn` and `raw` (default: models/compact.safetensors, shipped).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Room file the simulated camera sees (default: the shipped room); fly a model adapted
    /// to that room with `--model` (README "Fly in your own room").
    #[arg(long)]
    room: Option<PathBuf>,
    /// Laps of the square.
    #[arg(long, default_value_t = 1)]
    laps: u32,
    /// Fly the same seed with the raw and the filtered CNN and put the numbers side by side
    /// (reports in OUT/raw, OUT/cnn, OUT/compare.md).
    #[arg(long, conflicts_with_all = ["serve", "localization"])]
    compare: bool,
    /// Time factor (simulated seconds per second), or `max`. Default: max for the built-in
    /// experiment, 1 with --serve.
    #[arg(long)]
    speed: Option<Speed>,
    /// Seed of every random generator.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// GCS endpoint (repeatable; replaces the defaults udpout:127.0.0.1:14550 and
    /// udpout:127.0.0.1:14540): udpout:HOST:PORT, udpin:HOST:PORT, tcpin:HOST:PORT,
    /// tcpout:HOST:PORT, serial:DEVICE:BAUD.
    #[arg(long = "mavlink")]
    mavlink: Vec<EndpointSpec>,
    /// No GCS endpoints at all.
    #[arg(long, conflicts_with = "mavlink")]
    no_mavlink: bool,
    /// Stay up disarmed and wait for a ground station to upload a mission, arm and start it.
    #[arg(long)]
    serve: bool,
    /// Output folder for the report (default: blimp-out). With --serve, the flight log streams
    /// to OUT/flight.csv (default: no flight log).
    #[arg(long)]
    out: Option<PathBuf>,
    /// State directory (mission, fence, rally, parameters). Default: the user's data
    /// directory with --serve, none for the built-in experiment.
    #[arg(long)]
    state_dir: Option<PathBuf>,
    /// Write every MAVLink frame sent and received to this .tlog.
    #[arg(long)]
    tlog: Option<PathBuf>,
    /// Give up after this much simulated time, s (default: 150 s per lap + 60 s).
    #[arg(long)]
    max_time: Option<f64>,
    /// No progress lines.
    #[arg(long, short)]
    quiet: bool,
    /// Fly this plan (QGroundControl .plan or QGC WPL 110: mission, fence, rally) instead of
    /// the built-in experiment; with --serve, load it as the vehicle's plan.
    #[arg(long)]
    mission: Option<PathBuf>,
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    signing: SigningArgs,
}

#[derive(clap::Args)]
struct SigningArgs {
    /// MAVLink 2 signing key: a file holding the 32-byte key as 64 hex characters (keep it
    /// mode 0600; README "Message signing" says how to make one). With a key, every frame sent
    /// is signed and frames received must be signed with it. Overrides [security]
    /// signing_key_file.
    #[arg(long, value_name = "FILE")]
    signing_key: Option<PathBuf>,
    /// With a signing key, still accept unsigned frames from this machine (127.0.0.0/8, ::1).
    #[arg(long)]
    allow_unsigned_loopback: bool,
}

impl SigningArgs {
    /// The [security] section of the configuration, then the flags; the key file is read
    /// here, so that a bad one stops the bridge before it starts.
    fn apply(&self, mut security: SecurityConfig) -> anyhow::Result<SecurityConfig> {
        if let Some(path) = &self.signing_key {
            security.signing_key_file = Some(path.clone());
        }
        security.allow_unsigned_loopback |= self.allow_unsigned_loopback;
        security.signing_key()?;
        Ok(security)
    }
}

#[derive(clap::Args)]
struct ZenohArgs {
    /// Zenoh mirror: endpoint to listen on (repeatable; replaces the default
    /// tcp/127.0.0.1:7447; tcp/127.0.0.1:0 picks a free port).
    #[arg(long)]
    zenoh_listen: Vec<String>,
    /// Zenoh mirror: endpoint to connect to (repeatable): a zenohd router, an observer.
    #[arg(long)]
    zenoh_connect: Vec<String>,
    /// Zenoh mirror: a Zenoh JSON5 configuration file (mode, TLS, ACL, ...); --zenoh-listen
    /// and --zenoh-connect apply on top.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// No Zenoh mirror.
    #[arg(long, conflicts_with_all = ["zenoh_listen", "zenoh_connect", "zenoh_config"])]
    no_zenoh: bool,
}

impl ZenohArgs {
    /// The mirror's configuration: the [zenoh] section of the configuration, then the flags.
    fn apply(&self, mut zenoh: link::mirror::MirrorConfig) -> link::mirror::MirrorConfig {
        zenoh.enabled &= !self.no_zenoh;
        if self.zenoh_config.is_some() {
            zenoh.config_file = self.zenoh_config.clone();
        }
        zenoh.connect.extend(self.zenoh_connect.iter().cloned());
        if !self.zenoh_listen.is_empty() || self.zenoh_config.is_some() {
            zenoh.listen = self.zenoh_listen.clone();
        }
        zenoh
    }
}

#[derive(clap::Args)]
struct FlyArgs {
    /// The gondola link: serial:DEVICE:BAUD (e.g. serial:/dev/ttyUSB0:115200), udpin:HOST:PORT
    /// or udpout:HOST:PORT.
    #[arg(long)]
    gondola: EndpointSpec,
    /// Camera: v4l2:/dev/videoN, dir:PATH (replay a folder in real time) or sim.
    #[arg(long)]
    camera: blimp::camera::CameraSpec,
    /// Model file (default: models/compact.safetensors, shipped).
    #[arg(long)]
    model: Option<PathBuf>,
    /// `cnn` (Kalman filter with outlier gating) or `raw` (unfiltered, as in the paper).
    #[arg(long, value_enum, default_value = "cnn")]
    localization: blimp::localization::LocalizationMode,
    /// GCS endpoint (repeatable; default udpout:127.0.0.1:14550 and udpout:127.0.0.1:14540).
    #[arg(long = "mavlink")]
    mavlink: Vec<EndpointSpec>,
    /// Motion-capture poses (ATT_POS_MOCAP or VISION_POSITION_ESTIMATE) on this endpoint, e.g.
    /// udpin:0.0.0.0:14560: live error against them, reported like the paper's Table II.
    #[arg(long)]
    truth: Option<EndpointSpec>,
    /// A truth pose further than this from an estimate's time leaves it unpaired, s.
    #[arg(long, default_value_t = 0.1)]
    truth_tolerance: f64,
    /// No camera frame for this long counts as "no camera frames", s.
    #[arg(long, default_value_t = 1.0)]
    camera_timeout: f64,
    /// Stop after this long, s (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Report folder.
    #[arg(long, default_value = "blimp-fly")]
    out: PathBuf,
    /// State directory (mission, fence, rally, parameters). Default: the user's data
    /// directory.
    #[arg(long)]
    state_dir: Option<PathBuf>,
    /// Write every MAVLink frame sent and received to this .tlog.
    #[arg(long)]
    tlog: Option<PathBuf>,
    /// Load this plan (QGroundControl .plan or QGC WPL 110) as the vehicle's plan.
    #[arg(long)]
    mission: Option<PathBuf>,
    /// No status lines.
    #[arg(long, short)]
    quiet: bool,
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    signing: SigningArgs,
}

#[derive(clap::Args)]
struct GondolaArgs {
    /// The link: serial:DEVICE:BAUD, udpin:HOST:PORT or udpout:HOST:PORT.
    #[arg(long)]
    link: EndpointSpec,
    /// Seed of the emulator's random draws (the plant's wind gusts, the laser's noise).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// MAVLink 2 signing key file (64 hex characters), the same as the bridge's: frames sent
    /// are signed, frames received must be. Overrides [security] signing_key_file.
    #[arg(long, value_name = "FILE")]
    signing_key: Option<PathBuf>,
}

/// The GCS endpoints given, or the defaults (QGroundControl's 14550 and MAVSDK's 14540).
fn gcs_endpoints(given: Vec<EndpointSpec>) -> anyhow::Result<Vec<EndpointSpec>> {
    if !given.is_empty() {
        return Ok(given);
    }
    ["udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540"]
        .into_iter()
        .map(|s| s.parse().map_err(anyhow::Error::msg))
        .collect()
}

fn main() -> ExitCode {
    vision::kernels::tune_process_at_startup();
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_new(&cli.log)
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

/// `e` and its causes, `a: b: c`, leaving out a cause its parent's message already ends with
/// (library errors that print their source as well as returning it).
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let s = cause.to_string();
        if !s.is_empty() && out.ends_with(&s) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&s);
    }
    out
}

fn stop_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))
        .context("installing the Ctrl-C handler")?;
    Ok(stop)
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    // Validated as it loads ([sim] included): every bad value is an error naming its key.
    let mut config = Config::load(cli.config.as_deref())?;
    match cli.command {
        Command::Sim(args) => {
            config.security = args.signing.apply(config.security)?;
            let stop = stop_flag()?;
            let mavlink = if args.no_mavlink {
                Vec::new()
            } else {
                gcs_endpoints(args.mavlink)?
            };
            let state_dir = match (args.state_dir, args.serve) {
                (Some(d), _) => Some(d),
                (None, true) => dirs::data_dir().map(|d| d.join("blimp").join("state")),
                (None, false) => None,
            };
            let speed = args.speed.unwrap_or(if args.serve {
                Speed::Factor(1.0)
            } else {
                Speed::Max
            });
            let zenoh = args.zenoh.apply(config.zenoh.clone());
            let sitl = SitlOptions {
                config,
                seed: args.seed,
                speed,
                mavlink,
                tlog: args.tlog,
                state_dir,
                start: (0.0, 0.0, 0.0),
                plan: args
                    .mission
                    .as_deref()
                    .map(blimp::mission_cmd::load)
                    .transpose()?,
                localization: args.localization,
                model: args.model.clone(),
                room: args
                    .room
                    .as_deref()
                    .map(blimp::dataset_cmd::read_room)
                    .transpose()?,
                zenoh: Some(zenoh),
            };
            if args.serve {
                if !args.quiet {
                    println!(
                        "serving: simulated blimp disarmed on the floor, waiting for a ground station (Ctrl-C to stop)"
                    );
                }
                let flight_csv = args.out.as_deref().map(|d| d.join("flight.csv"));
                experiment::serve(&sitl, &stop, !args.quiet, flight_csv.as_deref())?;
                return Ok(ExitCode::SUCCESS);
            }
            let laps = args.laps.max(1);
            let out = args.out.unwrap_or_else(|| PathBuf::from("blimp-out"));
            let opts = ExperimentOptions {
                sitl,
                laps,
                out_dir: out.clone(),
                max_sim_time_s: args.max_time.unwrap_or(150.0 * f64::from(laps) + 60.0),
                progress: !args.quiet,
            };
            if args.compare {
                let (raw, cnn, table) = experiment::compare(&opts, &stop)?;
                println!("\n{table}");
                println!("reports written to {}", out.display());
                return Ok(if raw.success && cnn.success {
                    ExitCode::SUCCESS
                } else {
                    ExitCode::from(2)
                });
            }
            let report = experiment::run(&opts, &stop)?;
            println!("\n{}", report.markdown());
            println!("report written to {}", out.display());
            Ok(if report.success {
                ExitCode::SUCCESS
            } else {
                eprintln!(
                    "mission failed: {}",
                    report.failure.as_deref().unwrap_or("unknown")
                );
                ExitCode::from(2)
            })
        }
        Command::Fly(args) => {
            config.security = args.signing.apply(config.security)?;
            let stop = stop_flag()?;
            let localization = match args.localization {
                blimp::localization::LocalizationMode::Truth => {
                    anyhow::bail!("--localization truth exists in simulation only; use cnn or raw")
                }
                l => l,
            };
            let opts = blimp::fly::FlyOptions {
                bridge: blimp::bridge::BridgeOptions {
                    zenoh: Some(args.zenoh.apply(config.zenoh.clone())),
                    config,
                    mavlink: gcs_endpoints(args.mavlink)?,
                    tlog: args.tlog,
                    state_dir: args
                        .state_dir
                        .or_else(|| dirs::data_dir().map(|d| d.join("blimp").join("state"))),
                    plan: args
                        .mission
                        .as_deref()
                        .map(blimp::mission_cmd::load)
                        .transpose()?,
                    localization_name: localization.name(),
                    raw_estimator: localization == blimp::localization::LocalizationMode::Raw,
                },
                gondola: args.gondola,
                camera: args.camera,
                model: args.model.unwrap_or_else(blimp::cnn::default_model_path),
                truth: args.truth,
                camera_timeout_s: args.camera_timeout,
                truth_tolerance_s: args.truth_tolerance,
                duration_s: args.duration,
                out_dir: args.out.clone(),
                progress: !args.quiet,
            };
            let report = blimp::fly::run(&opts, &stop)?;
            if !args.quiet {
                println!("\n{}", report.markdown());
                println!("report written to {}", args.out.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Gondola(args) => {
            if let Some(path) = args.signing_key {
                config.security.signing_key_file = Some(path);
            }
            let key = config.security.signing_key()?;
            let stop = stop_flag()?;
            println!(
                "gondola emulator on {}{} (Ctrl-C to stop)",
                args.link,
                if key.is_some() { ", signed" } else { "" }
            );
            blimp::emulator::run(
                &args.link,
                config.sim,
                args.seed,
                &stop,
                Duration::from_millis(2),
                key,
            )?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Mission(args) => {
            blimp::mission_cmd::run(&args, &config.vehicle.origin).map(|()| ExitCode::SUCCESS)
        }
        Command::Observe(args) => blimp::observe::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench(args) => blimp::bench::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Dataset(args) => blimp::dataset_cmd::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Record(args) => blimp::record::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Train(args) => blimp::train_cmd::train(&args).map(|()| ExitCode::SUCCESS),
        Command::Adapt(args) => blimp::adapt::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Eval(args) => blimp::train_cmd::eval(&args).map(|()| ExitCode::SUCCESS),
        Command::Ablate(args) => blimp::train_cmd::ablate(&args).map(|()| ExitCode::SUCCESS),
        Command::Average(args) => blimp::train_cmd::average(&args).map(|()| ExitCode::SUCCESS),
    }
}

#[cfg(test)]
mod tests {
    use super::error_chain;

    #[test]
    fn a_cause_already_in_its_parents_message_is_printed_once() {
        #[derive(Debug)]
        struct Io {
            path: String,
            source: std::io::Error,
        }
        impl std::fmt::Display for Io {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "{}: {}", self.path, self.source)
            }
        }
        impl std::error::Error for Io {
            fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
                Some(&self.source)
            }
        }
        let e = anyhow::Error::new(Io {
            path: "/x".into(),
            source: std::io::Error::other("gone"),
        })
        .context("loading");
        assert_eq!(error_chain(&e), "loading: /x: gone");
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_chain(&plain), "outer: inner");
    }
}
