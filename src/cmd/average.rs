//! `blimp average`: checkpoint averaging.

use std::path::PathBuf;

use anyhow::Context;

/// `blimp average` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct AverageArgs {
    /// Model files or training checkpoints of one architecture (e.g. a run's last epochs).
    #[arg(required = true, num_args = 2..)]
    pub models: Vec<PathBuf>,
    /// The averaged model file to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// Checkpoint averaging: writes the mean of the models' weights (see [`vision::average`]).
pub fn average(args: &AverageArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        !args.models.contains(&args.out),
        "--out {} is one of the inputs; write the average elsewhere",
        args.out.display()
    );
    let paths: Vec<&std::path::Path> = args.models.iter().map(PathBuf::as_path).collect();
    let net = vision::average(&paths, &candle_core::Device::Cpu).context("averaging the models")?;
    net.save(&args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "wrote {}: the mean of {} models",
        args.out.display(),
        args.models.len()
    );
    Ok(())
}
