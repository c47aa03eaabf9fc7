//! `blimp`: MAVLink autopilot bridge for miniature indoor blimps, with a software-in-the-loop
//! simulator. See README.md. This file parses the command line; each subcommand is a file in
//! `src/cmd/`.

use std::path::PathBuf;
use std::process::ExitCode;

use blimp::cmd;
use clap::{Parser, Subcommand};
use runtime::config::Config;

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
    /// and write the report.
    Sim(cmd::sim::SimArgs),
    /// Serve the simulated blimp to ground stations (QGroundControl, MAVSDK, pymavlink) in real
    /// time: disarmed on the floor until one uploads a mission, arms and starts it.
    Serve(cmd::serve::ServeArgs),
    /// Run the gondola microcontroller emulator on a serial device or UDP, in real time.
    Gondola(cmd::gondola::GondolaArgs),
    /// Fly real hardware: the gondola on a serial device or UDP, a V4L2 camera (or a replayed
    /// folder), the CNN, the three PIDs and the MAVLink ground stations, on the wall clock.
    Fly(cmd::fly::FlyArgs),
    /// Benchmarks (see BENCHMARKS.md).
    Bench(cmd::bench::BenchArgs),
    /// Render a dataset of camera images and poses (or inspect one with --inspect DIR).
    Dataset(cmd::dataset::DatasetArgs),
    /// Record a dataset from a camera and motion-capture poses on a MAVLink endpoint.
    Record(cmd::record::RecordArgs),
    /// Train the localization CNN on a dataset (the paper's recipe by default).
    Train(cmd::train::TrainArgs),
    /// Adapt the CNN to a new room: from a recorded dataset (or the room's file) to a model
    /// that flies there, within a time budget (README "Fly in your own room").
    Adapt(cmd::adapt::AdaptArgs),
    /// Evaluate a model on a dataset's test split (the paper's Table I).
    Eval(cmd::eval::EvalArgs),
    /// Occlusion sensitivity: slide a black patch over test images (the paper's Fig. 5).
    Ablate(cmd::ablate::AblateArgs),
    /// Average the weights of models or checkpoints of one run (checkpoint averaging).
    Average(cmd::average::AverageArgs),
    /// Show or convert mission files (QGroundControl .plan, QGC WPL 110).
    Mission(cmd::mission::MissionArgs),
    /// Watch every blimp on the Zenoh network (mode, pose, mission, rates), optionally
    /// recording a tlog and plotting the tracks.
    Observe(cmd::observe::ObserveArgs),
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

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    // Validated as it loads ([sim] included): every bad value is an error naming its key.
    let config = Config::load(cli.config.as_deref())?;
    match cli.command {
        Command::Sim(args) => cmd::sim::run(args, config),
        Command::Serve(args) => cmd::serve::run(args, config),
        Command::Fly(args) => cmd::fly::run(args, config),
        Command::Gondola(args) => cmd::gondola::run(args, config),
        Command::Mission(args) => {
            cmd::mission::run(&args, &config.vehicle.origin).map(|()| ExitCode::SUCCESS)
        }
        Command::Observe(args) => cmd::observe::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench(args) => cmd::bench::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Dataset(args) => cmd::dataset::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Record(args) => cmd::record::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Train(args) => cmd::train::train(&args).map(|()| ExitCode::SUCCESS),
        Command::Adapt(args) => cmd::adapt::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Eval(args) => cmd::eval::eval(&args).map(|()| ExitCode::SUCCESS),
        Command::Ablate(args) => cmd::ablate::ablate(&args).map(|()| ExitCode::SUCCESS),
        Command::Average(args) => cmd::average::average(&args).map(|()| ExitCode::SUCCESS),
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
