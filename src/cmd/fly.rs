//! `blimp fly`: real hardware (the gondola on a serial device or UDP, a camera, the CNN, the
//! PIDs, the ground stations) on the wall clock.

use std::path::PathBuf;
use std::process::ExitCode;

use link::endpoint::EndpointSpec;

use super::{SigningArgs, ZenohArgs, gcs_endpoints, stop_flag};
use runtime::config::Config;

/// `blimp fly` arguments.
#[derive(clap::Args)]
pub struct FlyArgs {
    /// The gondola link: serial:DEVICE:BAUD (e.g. serial:/dev/ttyUSB0:115200), udpin:HOST:PORT
    /// or udpout:HOST:PORT.
    #[arg(long)]
    pub gondola: EndpointSpec,
    /// Camera: v4l2:/dev/videoN, dir:PATH (replay a folder in real time) or sim.
    #[arg(long)]
    pub camera: runtime::camera::CameraSpec,
    /// Model file (default: models/compact.safetensors, shipped).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// `cnn` (Kalman filter with outlier gating) or `raw` (unfiltered, as in the paper).
    #[arg(long, value_enum, default_value = "cnn")]
    pub localization: runtime::localization::LocalizationMode,
    /// GCS endpoint (repeatable; default udpout:127.0.0.1:14550 and udpout:127.0.0.1:14540).
    #[arg(long = "mavlink")]
    pub mavlink: Vec<EndpointSpec>,
    /// Motion-capture poses (ATT_POS_MOCAP or VISION_POSITION_ESTIMATE) on this endpoint, e.g.
    /// udpin:0.0.0.0:14560: live error against them, reported like the paper's Table II.
    #[arg(long)]
    pub truth: Option<EndpointSpec>,
    /// A truth pose further than this from an estimate's time leaves it unpaired, s.
    #[arg(long, default_value_t = 0.1)]
    pub truth_tolerance: f64,
    /// No camera frame for this long counts as "no camera frames", s.
    #[arg(long, default_value_t = 1.0)]
    pub camera_timeout: f64,
    /// Stop after this long, s (default: until Ctrl-C).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Report folder.
    #[arg(long, default_value = "blimp-fly")]
    pub out: PathBuf,
    /// State directory (mission, fence, rally, parameters). Default: the user's data
    /// directory.
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
    /// Write every MAVLink frame sent and received to this .tlog.
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    /// Load this plan (QGroundControl .plan or QGC WPL 110) as the vehicle's plan.
    #[arg(long)]
    pub mission: Option<PathBuf>,
    /// No status lines.
    #[arg(long, short)]
    pub quiet: bool,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    #[command(flatten)]
    pub signing: SigningArgs,
}

/// Runs `blimp fly`.
pub fn run(args: FlyArgs, mut config: Config) -> anyhow::Result<ExitCode> {
    config.security = args.signing.apply(config.security)?;
    let stop = stop_flag()?;
    let localization = match args.localization {
        runtime::localization::LocalizationMode::Truth => {
            anyhow::bail!("--localization truth exists in simulation only; use cnn or raw")
        }
        l => l,
    };
    let opts = runtime::fly::FlyOptions {
        bridge: runtime::bridge::BridgeOptions {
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
                .map(crate::cmd::mission::load)
                .transpose()?,
            localization_name: localization.name(),
            raw_estimator: localization == runtime::localization::LocalizationMode::Raw,
        },
        gondola: args.gondola,
        camera: args.camera,
        model: args.model.unwrap_or_else(runtime::cnn::default_model_path),
        truth: args.truth,
        camera_timeout_s: args.camera_timeout,
        truth_tolerance_s: args.truth_tolerance,
        duration_s: args.duration,
        out_dir: args.out.clone(),
        progress: !args.quiet,
    };
    let report = runtime::fly::run(&opts, &stop)?;
    if !args.quiet {
        println!("\n{}", report.markdown());
        println!("report written to {}", args.out.display());
    }
    Ok(ExitCode::SUCCESS)
}
