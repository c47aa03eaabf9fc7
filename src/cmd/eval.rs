//! `blimp eval`: a model's error on a dataset split (the paper's Table I).

use anyhow::Context;
use std::path::PathBuf;

use vision::LabelledImage;

use super::train::{SplitSamples, parse_device};

/// `blimp eval` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct EvalArgs {
    /// Dataset folder; its `test` split is evaluated.
    #[arg(long)]
    pub data: PathBuf,
    /// Model file (default: the shipped model).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Report folder.
    #[arg(long, default_value = "blimp-eval")]
    pub out: PathBuf,
    /// Split to evaluate.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Where to run the network: `cpu` or `cuda[:N]` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Test-time turns, degrees, comma separated (e.g. `0,-4,4,-8,8`; `0` alone: none),
    /// instead of the model's own: each image is seen turned by each, through the dataset's
    /// lens, and the predictions turned back and averaged.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub turns: Option<Vec<f64>>,
    /// Repair glitched frames (tears, rolls, colour bands) before the network sees them, or
    /// not, instead of the model's own setting.
    #[arg(long, value_name = "on|off", value_parser = parse_on_off)]
    pub repair_glitches: Option<bool>,
}

/// `on` or `off`.
fn parse_on_off(s: &str) -> Result<bool, String> {
    match s {
        "on" => Ok(true),
        "off" => Ok(false),
        _ => Err(format!("expected `on` or `off`, got `{s}`")),
    }
}

/// Evaluates a model: the paper's Table I plus medians, p95, per-session rows, throughput.
pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let model = args
        .model
        .clone()
        .unwrap_or_else(runtime::cnn::default_model_path);
    let device = parse_device(&args.device)?;
    let mut net = runtime::cnn::load_model_on(&model, &device)?;
    let samples = SplitSamples::load(&args.data, &args.split)?;
    if let Some(turns) = &args.turns {
        let turns = if turns.as_slice() == [0.0] {
            None
        } else {
            let camera = samples.camera().with_context(|| {
                format!(
                    "--turns: {} does not give its camera's field of view (dataset.toml [camera] hfov_deg)",
                    args.data.display()
                )
            })?;
            Some(vision::TestTimeTurns {
                turns_deg: turns.clone(),
                camera,
            })
        };
        net.set_turns(turns).context("--turns")?;
    }
    if let Some(on) = args.repair_glitches {
        net.set_repair_glitches(on);
    }
    if net.repairs_glitches() {
        eprintln!("glitched frames repaired (tears, rolls, colour bands) before inference");
    }
    if let Some(t) = net.turns() {
        eprintln!(
            "test-time turns {:?} deg ({} inferences an image)",
            t.turns_deg,
            t.turns_deg.len()
        );
    }
    let mut report = vision::evaluate(&net, &samples, 16, true)?;
    let flagged = glitch_flags(samples.samples());
    report.add_subset("frames the glitch detector flags", |p| flagged[p.index]);
    report.add_subset("frames it passes", |p| !flagged[p.index]);
    let files = vision::write_eval_report(&report, &args.out)?;
    println!(
        "{} images: x {:.2} cm, y {:.2} cm, 2D {:.2} cm (std {:.2}), heading {:.2} deg (std {:.2}); paper: 4.47, 4.56, 7.32 (6.49), 1.53 (3.72)",
        report.n,
        report.x_cm.mean,
        report.y_cm.mean,
        report.pos_cm.mean,
        report.pos_cm.std,
        report.heading_deg.mean,
        report.heading_deg.std
    );
    if let [bad, good] = report.subsets.as_slice() {
        println!(
            "{} frames flagged as glitched (2D {:.2} cm, heading {:.2} deg); the other {}: 2D {:.2} cm, heading {:.2} deg",
            bad.n,
            bad.pos_cm.mean,
            bad.heading_deg.mean,
            good.n,
            good.pos_cm.mean,
            good.heading_deg.mean
        );
    }
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(())
}

/// Which samples [`runtime::camera::GlitchDetector`] flags, looking at each session's frames in
/// order (as a camera would deliver them).
fn glitch_flags(samples: &[LabelledImage]) -> Vec<bool> {
    let mut detector = runtime::camera::GlitchDetector::default();
    let mut session: Option<&str> = None;
    samples
        .iter()
        .map(|s| {
            if session != Some(s.session.as_str()) {
                detector = runtime::camera::GlitchDetector::default();
                session = Some(s.session.as_str());
            }
            detector.observe(&s.image).is_some()
        })
        .collect()
}
