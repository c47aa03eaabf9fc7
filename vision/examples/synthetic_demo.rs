//! Trains `compact` (narrow, 64x64) on a synthetic task for a few epochs and writes every
//! figure: training curve, evaluation report, ablation overlays. A smoke test of the whole
//! pipeline without a rendered dataset.
//!
//! ```text
//! cargo run --release -p vision --example synthetic_demo -- /tmp/vision-demo
//! ```

use image::{Rgb, RgbImage};
use vision::{
    AblationConfig, Architecture, CompactConfig, InMemorySamples, LabelledImage, Pose2, SgdParams,
    TrainConfig, TrainHooks,
};

fn synthetic(n: usize, seed: u64, session: &str) -> InMemorySamples {
    let s = (0..n)
        .map(|i| {
            let k = (i as u64 * 7919 + seed * 104729) % 100_003;
            let x = (k % 997) as f32 / 996.0 * 3.0 - 1.5;
            let y = (k % 991) as f32 / 990.0 * 3.0 - 1.5;
            let yaw = (k % 983) as f32 / 982.0 * 6.2 - 3.1;
            let bg = Rgb([
                ((yaw.cos() + 1.0) * 100.0) as u8,
                ((yaw.sin() + 1.0) * 100.0) as u8,
                60,
            ]);
            let mut img = RgbImage::from_pixel(64, 64, bg);
            let (px, py) = (((x + 1.5) * 16.0) as u32, ((y + 1.5) * 16.0) as u32);
            for yy in py..(py + 12).min(64) {
                for xx in px..(px + 12).min(64) {
                    img.put_pixel(xx, yy, Rgb([255, 255, 255]));
                }
            }
            LabelledImage {
                image: img,
                pose: Pose2 {
                    x_m: x,
                    y_m: y,
                    yaw_rad: yaw,
                },
                session: session.to_string(),
            }
        })
        .collect();
    InMemorySamples(s)
}

fn main() -> vision::Result<()> {
    let out = std::path::PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "/tmp/vision-demo".into()),
    );
    let train = synthetic(2000, 1, "train");
    let val = synthetic(200, 2, "val");
    let mut test = synthetic(150, 3, "session-a");
    test.0.extend(synthetic(150, 4, "session-b").0);
    let config = TrainConfig {
        architecture: Architecture::Compact(CompactConfig {
            widths: vec![16, 32, 32, 64],
            input_hw: [64, 64],
            ..Default::default()
        }),
        epochs: 8,
        sgd: SgdParams {
            lr: 0.01,
            ..Default::default()
        },
        lr_gamma: 0.8,
        dataset: "synthetic square".into(),
        room: "none".into(),
        ..Default::default()
    };
    let model = out.join("model.safetensors");
    let report = vision::train(
        config,
        &train,
        &val,
        &model,
        TrainHooks {
            progress: true,
            ..Default::default()
        },
    )?;
    println!(
        "best epoch {}, curve {}",
        report.best_epoch,
        report.curve_png.display()
    );
    let net = vision::load(&model, &candle_core::Device::Cpu)?;
    let eval = vision::evaluate(&net, &test, 32, true)?;
    println!("{}", eval.to_markdown());
    vision::write_eval_report(&eval, &out.join("eval"))?;
    for i in [0, 151] {
        let s = vision::Samples::get(&test, i)?;
        let map = vision::ablate(
            &net,
            &s,
            AblationConfig {
                patch: 10,
                stride: 2,
                batch: 64,
            },
        )?;
        vision::write_ablation(&s.image, &map, &out.join("ablation"), &format!("test{i}"))?;
    }
    Ok(())
}
