//! `blimp ablate`: occlusion sensitivity (the paper's Fig. 5).

use std::path::PathBuf;

use anyhow::Context;
use vision::{LabelledImage, Pose2};

/// `blimp ablate` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct AblateArgs {
    /// Dataset folder.
    #[arg(long)]
    pub data: PathBuf,
    /// Model file (default: the shipped model).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "blimp-ablation")]
    pub out: PathBuf,
    /// Indices of the test images to analyse.
    #[arg(long, value_delimiter = ',', default_value = "0,100,200,300")]
    pub images: Vec<usize>,
    /// Patch size, pixels (the paper: 10).
    #[arg(long, default_value_t = 10)]
    pub patch: usize,
}

/// The paper's Fig. 5: slide a black patch, map the change in position and heading error.
pub fn ablate(args: &AblateArgs) -> anyhow::Result<()> {
    let model = args
        .model
        .clone()
        .unwrap_or_else(runtime::cnn::default_model_path);
    let net = runtime::cnn::load_model(&model)?;
    let ds = dataset::load(&args.data)
        .with_context(|| format!("loading dataset {}", args.data.display()))?;
    let sp = ds.split("test").context("dataset has no test split")?;
    for &i in &args.images {
        let s = sp
            .samples
            .get(i)
            .with_context(|| format!("test split has {} images, no index {i}", sp.samples.len()))?;
        let image = sp.load_image(i)?;
        let sample = LabelledImage {
            image: image.clone(),
            pose: Pose2 {
                x_m: s.position_ned_m[0] as f32,
                y_m: s.position_ned_m[1] as f32,
                yaw_rad: s.yaw_rad as f32,
            },
            session: s.session.to_string(),
        };
        let map = vision::ablate(
            &net,
            &sample,
            vision::AblationConfig {
                patch: args.patch,
                ..vision::AblationConfig::default()
            },
        )?;
        for f in vision::write_ablation(&image, &map, &args.out, &format!("image{i:05}"))? {
            println!("wrote {}", f.display());
        }
    }
    Ok(())
}
