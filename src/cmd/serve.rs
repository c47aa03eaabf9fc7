//! `blimp serve`: the simulated blimp disarmed on the floor, in real time (or `--speed N`),
//! for ground stations to fly: upload a mission, arm, start it, take over in guided mode. The
//! same software-in-the-loop simulator as `blimp sim`, without the built-in experiment.

use std::process::ExitCode;

use super::sim::{SitlArgs, sitl_options};
use super::stop_flag;
use runtime::config::Config;
use runtime::experiment;

/// `blimp serve` arguments.
#[derive(clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub sitl: SitlArgs,
}

/// Runs `blimp serve` until Ctrl-C.
pub fn run(args: ServeArgs, config: Config) -> anyhow::Result<ExitCode> {
    let stop = stop_flag()?;
    let (quiet, out) = (args.sitl.quiet, args.sitl.out.clone());
    let sitl = sitl_options(args.sitl, config, true)?;
    if !quiet {
        println!(
            "serving: simulated blimp disarmed on the floor, waiting for a ground station (Ctrl-C to stop)"
        );
    }
    let flight_csv = out.as_deref().map(|d| d.join("flight.csv"));
    experiment::serve(&sitl, &stop, !quiet, flight_csv.as_deref())?;
    Ok(ExitCode::SUCCESS)
}
