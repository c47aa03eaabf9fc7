//! `blimp sim`: the paper's experiment in simulation (take off, the 2 m square, land) and its
//! report; `--compare` flies the raw and the filtered CNN side by side. (`--serve` is `blimp
//! serve`.)

use std::path::PathBuf;
use std::process::ExitCode;

use link::endpoint::EndpointSpec;

use super::{SigningArgs, ZenohArgs, gcs_endpoints, stop_flag};
use runtime::config::Config;
use runtime::experiment::{self, ExperimentOptions};
use runtime::sitl::{SitlOptions, Speed};

/// What `blimp sim` and `blimp serve` share: the simulated blimp, its localization, the ground
/// station links and the outputs.
#[derive(clap::Args)]
pub struct SitlArgs {
    /// Localization: `cnn` (the shipped CNN on rendered camera frames, filtered), `raw` (the
    /// same CNN unfiltered, as in the paper), `truth` (the true pose plus noise).
    #[arg(long, value_enum, default_value = "cnn")]
    pub localization: runtime::localization::LocalizationMode,
    /// Model file for `cnn` and `raw` (default: models/compact.safetensors, shipped).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Room file the simulated camera sees (default: the shipped room); fly a model adapted
    /// to that room with `--model` (README "Fly in your own room").
    #[arg(long)]
    pub room: Option<PathBuf>,
    /// Time factor (simulated seconds per second), or `max`. Default: max for `blimp sim`'s
    /// experiment, 1 for `blimp serve`.
    #[arg(long)]
    pub speed: Option<Speed>,
    /// Seed of every random generator.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// GCS endpoint (repeatable; replaces the defaults udpout:127.0.0.1:14550 and
    /// udpout:127.0.0.1:14540): udpout:HOST:PORT, udpin:HOST:PORT, tcpin:HOST:PORT,
    /// tcpout:HOST:PORT, serial:DEVICE:BAUD.
    #[arg(long = "mavlink")]
    pub mavlink: Vec<EndpointSpec>,
    /// No GCS endpoints at all.
    #[arg(long, conflicts_with = "mavlink")]
    pub no_mavlink: bool,
    /// Output folder. `blimp sim`: the report (default: blimp-out). `blimp serve`: the flight
    /// log streams to OUT/flight.csv (default: no flight log).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// State directory (mission, fence, rally, parameters). Default: the user's data directory
    /// for `blimp serve`, none for `blimp sim`'s experiment.
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
    /// Write every MAVLink frame sent and received to this .tlog.
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    /// No progress lines.
    #[arg(long, short)]
    pub quiet: bool,
    /// A plan (QGroundControl .plan or QGC WPL 110: mission, fence, rally): `blimp sim` flies
    /// it instead of the built-in experiment; `blimp serve` loads it as the vehicle's plan.
    #[arg(long)]
    pub mission: Option<PathBuf>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    #[command(flatten)]
    pub signing: SigningArgs,
}

/// `blimp sim` arguments.
#[derive(clap::Args)]
pub struct SimArgs {
    #[command(flatten)]
    pub sitl: SitlArgs,
    /// Laps of the square.
    #[arg(long, default_value_t = 1)]
    pub laps: u32,
    /// Fly the same seed with the raw and the filtered CNN and put the numbers side by side
    /// (reports in OUT/raw, OUT/cnn, OUT/compare.md).
    #[arg(long, conflicts_with_all = ["serve", "localization"])]
    pub compare: bool,
    /// Do not fly the experiment: serve the simulated blimp to ground stations, as `blimp
    /// serve` does (kept for scripts written before `blimp serve`).
    #[arg(long)]
    pub serve: bool,
    /// Give up after this much simulated time, s (default: 150 s per lap + 60 s).
    #[arg(long)]
    pub max_time: Option<f64>,
}

/// The simulation options of `args` for the experiment (`serve: false`) or for serving.
pub(crate) fn sitl_options(
    args: SitlArgs,
    mut config: Config,
    serve: bool,
) -> anyhow::Result<SitlOptions> {
    config.security = args.signing.apply(config.security)?;
    let mavlink = if args.no_mavlink {
        Vec::new()
    } else {
        gcs_endpoints(args.mavlink)?
    };
    let state_dir = match (args.state_dir, serve) {
        (Some(d), _) => Some(d),
        (None, true) => dirs::data_dir().map(|d| d.join("blimp").join("state")),
        (None, false) => None,
    };
    let speed = args.speed.unwrap_or(if serve {
        Speed::Factor(1.0)
    } else {
        Speed::Max
    });
    let zenoh = args.zenoh.apply(config.zenoh.clone());
    Ok(SitlOptions {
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
            .map(crate::cmd::mission::load)
            .transpose()?,
        localization: args.localization,
        model: args.model,
        room: args
            .room
            .as_deref()
            .map(crate::cmd::dataset::read_room)
            .transpose()?,
        zenoh: Some(zenoh),
    })
}

/// Runs `blimp sim`.
pub fn run(args: SimArgs, config: Config) -> anyhow::Result<ExitCode> {
    if args.serve {
        return super::serve::run(super::serve::ServeArgs { sitl: args.sitl }, config);
    }
    let stop = stop_flag()?;
    let (quiet, out) = (args.sitl.quiet, args.sitl.out.clone());
    let sitl = sitl_options(args.sitl, config, false)?;
    let laps = args.laps.max(1);
    let out = out.unwrap_or_else(|| PathBuf::from("blimp-out"));
    let opts = ExperimentOptions {
        sitl,
        laps,
        out_dir: out.clone(),
        max_sim_time_s: args.max_time.unwrap_or(150.0 * f64::from(laps) + 60.0),
        progress: !quiet,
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
