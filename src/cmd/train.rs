//! `blimp train`: the CNN on datasets in the `dataset` format (rendered by `blimp dataset` or
//! recorded by `blimp record`), and the dataset loading that `eval` and `adapt` share.

use std::path::{Path, PathBuf};

use anyhow::Context;
use vision::{Architecture, CompactConfig, LabelledImage, Pose2, Samples, TrainConfig, TrainHooks};

/// A dataset split as training samples, decoded into memory once (a 15,000-image split at
/// 128x128 is about 0.7 GB).
pub struct SplitSamples {
    samples: Vec<LabelledImage>,
    room: String,
    camera: Option<vision::ViewCamera>,
}

impl SplitSamples {
    /// Loads every image of `split` (checking the dataset as `dataset::load` does).
    pub fn load(root: &Path, split: &str) -> anyhow::Result<Self> {
        let ds =
            dataset::load(root).with_context(|| format!("loading dataset {}", root.display()))?;
        let sp = ds
            .split(split)
            .with_context(|| format!("dataset {} has no `{split}` split", root.display()))?;
        eprintln!(
            "loading {} {split} images from {}",
            sp.samples.len(),
            sp.dir.display()
        );
        let samples = (0..sp.samples.len())
            .map(|i| {
                let s = &sp.samples[i];
                let image = sp.load_image(i)?;
                Ok(LabelledImage {
                    image,
                    pose: Pose2 {
                        x_m: s.position_ned_m[0] as f32,
                        y_m: s.position_ned_m[1] as f32,
                        yaw_rad: s.yaw_rad as f32,
                    },
                    session: s.session.to_string(),
                })
            })
            .collect::<Result<Vec<_>, dataset::DatasetError>>()?;
        Ok(Self {
            samples,
            room: room_description(&ds.info),
            camera: view_camera(&ds.info.camera),
        })
    }

    /// The samples, in the split's order.
    pub fn into_samples(self) -> Vec<LabelledImage> {
        self.samples
    }

    /// The samples, in the split's order, borrowed.
    pub fn samples(&self) -> &[LabelledImage] {
        &self.samples
    }

    /// The room the frames show, as the dataset describes it (for a model's metadata).
    pub fn room(&self) -> &str {
        &self.room
    }

    /// The camera the frames were taken with, if the dataset says (its field of view at least).
    pub fn camera(&self) -> Option<vision::ViewCamera> {
        self.camera
    }
}

/// The camera of a `dataset.toml` `[camera]` table (the renderer's camera model, as `blimp
/// dataset` writes it): `None` without `hfov_deg` (a recording's table names its source, not
/// its lens) or when the table is not a valid camera model.
pub fn view_camera(table: &toml::Table) -> Option<vision::ViewCamera> {
    table.get("hfov_deg")?;
    let c: sim::render::CameraModel = toml::Value::Table(table.clone()).try_into().ok()?;
    c.validate().ok()?;
    Some(lens(&c))
}

/// The synthetic views' camera of a renderer camera model.
pub fn lens(c: &sim::render::CameraModel) -> vision::ViewCamera {
    vision::ViewCamera {
        hfov_deg: c.hfov_deg,
        k1: c.k1,
        tilt_deg: c.tilt_deg,
        offset_body_m: c.offset_body_m,
    }
}

/// `name (source)` from `dataset.toml`'s room table, e.g. `default office (rendered)`.
fn room_description(info: &dataset::DatasetInfo) -> String {
    match info.room.get("name").and_then(|v| v.as_str()) {
        Some(name) => format!("{name} ({})", info.source),
        None => format!("not described ({} data)", info.source),
    }
}

impl Samples for SplitSamples {
    fn len(&self) -> usize {
        self.samples.len()
    }

    fn get(&self, i: usize) -> vision::Result<LabelledImage> {
        Ok(self.samples[i].clone())
    }
}

/// `blimp train` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct TrainArgs {
    /// Dataset folder (with `train` and `test` splits; `test` is the validation set unless
    /// `--val` names another).
    #[arg(long)]
    pub data: PathBuf,
    /// Dataset folder whose `test` split is the validation set instead of `--data`'s: one
    /// fixed validation set for a run that trains on a fresh dataset every few epochs.
    #[arg(long, value_name = "DIR")]
    pub val: Option<PathBuf>,
    /// Model file to write (safetensors with metadata).
    #[arg(long)]
    pub out: PathBuf,
    /// Epochs (the paper: 25).
    #[arg(long, default_value_t = 25)]
    pub epochs: usize,
    /// Batch size (the paper: 16).
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Initial learning rate.
    #[arg(long, default_value_t = 0.01)]
    pub lr: f64,
    /// Optimiser: `sgd` (momentum 0.9, the paper's) or `adam` (PyTorch's defaults).
    #[arg(long, value_enum, default_value = "sgd")]
    pub optimiser: OptimiserArg,
    /// Learning-rate factor applied every epoch.
    #[arg(long, default_value_t = 0.9)]
    pub gamma: f64,
    /// Epoch (0-based) at which the rate is `--lr`, stepping by `--gamma` from there. With
    /// `--resume`, the first epoch of this run makes a warm restart.
    #[arg(long, default_value_t = 0)]
    pub lr_from_epoch: usize,
    /// Network input size (square), pixels; images are resized to it (default 128).
    ///
    /// With `--resume` and `--init` the network options (`--arch`, `--input`, `--hidden`,
    /// `--widths`, `--strides`) default to the file's network, and those given must describe
    /// it.
    #[arg(long)]
    pub input: Option<usize>,
    /// Width of the hidden fully connected layer of `compact` (0: none; default 256).
    #[arg(long)]
    pub hidden: Option<usize>,
    /// Output channels of each `compact` convolution, comma separated
    /// (default 16,32,64,64,128,128).
    #[arg(long, value_delimiter = ',')]
    pub widths: Option<Vec<usize>>,
    /// Stride (1 or 2) of each `compact` convolution, comma separated, as many as `--widths`
    /// (default: all 2).
    #[arg(long, value_delimiter = ',')]
    pub strides: Option<Vec<usize>>,
    /// Architecture: `compact` (default) or `vgg16`.
    #[arg(long)]
    pub arch: Option<String>,
    /// Seed (initialisation, shuffling, augmentation).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Colour jitter on training images.
    #[arg(long)]
    pub jitter: bool,
    /// Fraction of training images (0..1) given an extra wireless-camera glitch (tear, colour
    /// bands or roll, as the renderer draws them), on top of those already in the data; the
    /// label stays the true pose, so the network learns to see through them.
    #[arg(long, default_value_t = 0.0)]
    pub glitches: f64,
    /// Synthetic views: turn three training images in four by up to 10 deg about the vertical
    /// (and roll and pitch them by up to 3 deg), the heading label turned with them; needs the
    /// camera's field of view in the dataset's `dataset.toml` (rendered datasets have it).
    #[arg(long)]
    pub views: bool,
    /// Continue from the checkpoint an earlier run wrote next to `--out`.
    #[arg(long)]
    pub resume: bool,
    /// Start from the weights of this model file (or checkpoint) instead of a fresh
    /// initialisation: fine-tuning, e.g. the shipped model on a dataset recorded in your room.
    /// The network is the file's; the momentum starts at zero and epochs count from 1. Not
    /// with `--resume` (which continues the checkpoint of `--out`).
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Keep a copy of the checkpoint after every epoch N (1-based, as the progress shows),
    /// `<out>.epochNNN.ckpt.safetensors` (about twice the model's size each), for
    /// `blimp average`.
    #[arg(long)]
    pub keep_epochs: bool,
    /// Where to train: `cpu` or `cuda[:N]` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Learning-rate schedule: `step` (`--gamma` every epoch, the paper's) or `cosine`
    /// (annealed from `--lr` to `--lr`/100 over `--epochs`).
    #[arg(long, value_enum, default_value = "step")]
    pub schedule: ScheduleArg,
    /// Train only the layers whose names start with these prefixes, comma separated (e.g.
    /// `hidden,head`; the convolutions are `convs.0` up, as many as the network has); default:
    /// every layer. For `compact`, the frozen layers take no gradient and the backward pass
    /// stops above the lowest trained convolution, so a step is faster.
    #[arg(long, value_delimiter = ',')]
    pub train_only: Vec<String>,
    /// Pretrain with one output layer per training session (one per room in a
    /// `blimp dataset --random-rooms` dataset); the written model keeps its starting `head`
    /// for `blimp adapt` to train on the new room. No validation: the model is the last epoch.
    #[arg(long, conflicts_with = "resume")]
    pub per_session_heads: bool,
}

/// `--optimiser`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum OptimiserArg {
    /// SGD with momentum 0.9.
    Sgd,
    /// Adam (betas 0.9, 0.999; eps 1e-8).
    Adam,
}

/// `--schedule`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ScheduleArg {
    /// Step decay by `--gamma` every epoch.
    Step,
    /// Cosine annealing over `--epochs`.
    Cosine,
}

/// Where `--keep-epochs` keeps the checkpoint of 1-based epoch `n` of model file `out`.
pub fn epoch_checkpoint_path(out: &Path, n: usize) -> PathBuf {
    out.with_extension(format!("epoch{n:03}.ckpt.safetensors"))
}

/// `cpu`, `cuda` or `cuda:N` as a Candle device.
pub fn parse_device(s: &str) -> anyhow::Result<candle_core::Device> {
    let ordinal = match s {
        "cpu" => return Ok(candle_core::Device::Cpu),
        "cuda" => 0,
        _ => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => n,
            _ => anyhow::bail!("unknown device {s:?} (cpu, cuda, cuda:N)"),
        },
    };
    if !cfg!(feature = "cuda") {
        anyhow::bail!(
            "device {s:?}: this blimp was built without CUDA (rebuild with `--features cuda`)"
        );
    }
    candle_core::Device::new_cuda(ordinal).with_context(|| format!("opening CUDA device {ordinal}"))
}

/// Trains a model.
pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    let train = SplitSamples::load(&args.data, "train")?;
    let val = SplitSamples::load(args.val.as_ref().unwrap_or(&args.data), "test")?;
    let from_file = match (&args.init, args.resume) {
        (Some(path), _) => Some(path.clone()),
        (None, true) => Some(vision::checkpoint_path(&args.out)),
        (None, false) => None,
    };
    let file_spec = match from_file {
        Some(path) => Some(
            vision::load(&path, &candle_core::Device::Cpu)
                .with_context(|| format!("reading the network of {}", path.display()))?
                .spec()
                .clone(),
        ),
        None => None,
    };
    // The network and its input normalisation come from the file; network options given with
    // a file override it, and the library refuses what does not fit.
    let normalisation = file_spec.as_ref().map(|s| s.normalisation);
    let architecture = architecture(args, file_spec.map(|s| s.architecture))?;
    let mut config = TrainConfig {
        architecture,
        normalisation: normalisation.unwrap_or_default(),
        epochs: args.epochs,
        batch_size: args.batch,
        lr_gamma: args.gamma,
        lr_start_epoch: args.lr_from_epoch,
        seed: args.seed,
        colour_jitter: args.jitter.then_some(vision::ColourJitter {
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
        }),
        resume: args.resume.then(|| vision::checkpoint_path(&args.out)),
        init: args.init.clone(),
        dataset: match &args.val {
            Some(val) => format!(
                "{} (validation: the test split of {})",
                args.data.display(),
                val.display()
            ),
            None => args.data.display().to_string(),
        },
        room: train.room().to_string(),
        schedule: match args.schedule {
            ScheduleArg::Step => vision::LrSchedule::Step,
            ScheduleArg::Cosine => vision::LrSchedule::Cosine,
        },
        train_only: args.train_only.clone(),
        per_session_heads: args.per_session_heads,
        view_augment: match (args.views, train.camera()) {
            (false, _) => None,
            (true, Some(camera)) => Some(vision::ViewAugment {
                camera,
                ..vision::ViewAugment::default()
            }),
            (true, None) => anyhow::bail!(
                "--views: {} does not give its camera's field of view (dataset.toml [camera] hfov_deg)",
                args.data.display()
            ),
        },
        ..TrainConfig::default()
    };
    config.sgd.lr = args.lr;
    if args.optimiser == OptimiserArg::Adam {
        config.adam = Some(vision::AdamParams {
            lr: args.lr,
            ..vision::AdamParams::default()
        });
    }
    if let Some(parent) = args.out.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.glitches),
        "--glitches must be in [0, 1], got {}",
        args.glitches
    );
    let glitches = glitch_augmentation(args.glitches);
    let ckpt = vision::checkpoint_path(&args.out);
    let mut on_epoch = |e: &vision::EpochStats| {
        eprintln!("{e:?}");
        if args.keep_epochs {
            let kept = epoch_checkpoint_path(&args.out, e.epoch + 1);
            if let Err(err) = std::fs::copy(&ckpt, &kept) {
                eprintln!("warning: could not keep {}: {err}", kept.display());
            }
        }
    };
    let hooks = TrainHooks {
        progress: true,
        on_epoch: Some(&mut on_epoch),
        augment: (args.glitches > 0.0).then_some(&glitches as &vision::AugmentFn),
        device,
        deadline: None,
        anneal_to_deadline: false,
    };
    let report = vision::train(config, &train, &val, &args.out, hooks)?;
    println!(
        "best epoch {}: model written to {}",
        report.best_epoch,
        report.model.display()
    );
    println!("training curve: {}", report.curve_png.display());
    Ok(())
}

/// The network `blimp train`'s network options describe, the others taken from `base` (the
/// network of `--init` or `--resume`) or the defaults.
fn architecture(args: &TrainArgs, base: Option<Architecture>) -> anyhow::Result<Architecture> {
    let base_name = match &base {
        Some(Architecture::Vgg16(_)) => "vgg16",
        _ => "compact",
    };
    Ok(match args.arch.as_deref().unwrap_or(base_name) {
        "compact" => {
            let base = match base {
                Some(Architecture::Compact(c)) => c,
                _ => CompactConfig {
                    hidden: 256,
                    input_hw: [128, 128],
                    ..CompactConfig::default()
                },
            };
            Architecture::Compact(CompactConfig {
                widths: args.widths.clone().unwrap_or(base.widths),
                strides: args.strides.clone().or(base.strides),
                hidden: args.hidden.unwrap_or(base.hidden),
                input_hw: args.input.map_or(base.input_hw, |n| [n, n]),
                ..CompactConfig::default()
            })
        }
        "vgg16" => {
            let base = match base {
                Some(Architecture::Vgg16(c)) => c,
                _ => vision::Vgg16Config {
                    input_hw: [128, 128],
                    ..vision::Vgg16Config::default()
                },
            };
            Architecture::Vgg16(vision::Vgg16Config {
                input_hw: args.input.map_or(base.input_hw, |n| [n, n]),
                ..base
            })
        }
        other => anyhow::bail!("unknown architecture {other:?} (compact, vgg16)"),
    })
}

/// Augmentation that gives a fraction `rate` of images one of the renderer's glitches (tear,
/// colour bands or roll; not a frozen frame, which needs the previous image).
pub fn glitch_augmentation(
    rate: f64,
) -> impl Fn(&mut sim::render::RgbImage, &mut rand_chacha::ChaCha8Rng) + Sync {
    let effects = sim::render::Effects {
        glitch_rate: rate,
        glitch_weights: sim::render::GlitchWeights {
            frozen: 0.0,
            ..sim::render::GlitchWeights::default()
        },
        ..sim::render::Effects::default()
    };
    move |img, rng| {
        let mut mix = sim::render::SplitMix::new(rand::RngCore::next_u64(rng));
        let (w, h) = img.dimensions();
        if let Some(g) = sim::render::draw_glitch(&effects, w, h, &mut mix) {
            sim::render::apply_glitch(img, &g, None, &mut mix);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{glitch_augmentation, parse_device, room_description};
    use rand::SeedableRng;

    #[test]
    fn the_room_comes_from_the_dataset() {
        let image = dataset::ImageInfo {
            width_px: 8,
            height_px: 8,
            format: dataset::ImageFormat::Png,
        };
        let mut info = dataset::DatasetInfo::new(image, "recorded");
        assert_eq!(room_description(&info), "not described (recorded data)");
        info.room.insert("name".into(), "lab 2".into());
        assert_eq!(room_description(&info), "lab 2 (recorded)");
    }

    #[test]
    fn devices_parse_or_say_what_is_wrong() {
        assert!(parse_device("cpu").expect("cpu").is_cpu());
        for bad in ["gpu", "cuda:x", "cuda:"] {
            let e = parse_device(bad).expect_err(bad).to_string();
            assert!(e.contains("unknown device"), "{e}");
        }
        if !cfg!(feature = "cuda") {
            let e = parse_device("cuda:1").expect_err("no CUDA").to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
    }

    fn picture() -> sim::render::RgbImage {
        sim::render::RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, ((x * y) % 251) as u8])
        })
    }

    #[test]
    fn glitch_augmentation_glitches_the_requested_fraction() {
        let clean = picture();
        let count = |rate: f64| {
            let f = glitch_augmentation(rate);
            (0..400u64)
                .filter(|&s| {
                    let mut img = clean.clone();
                    f(&mut img, &mut rand_chacha::ChaCha8Rng::seed_from_u64(s));
                    img != clean
                })
                .count()
        };
        assert_eq!(count(0.0), 0);
        assert_eq!(count(1.0), 400, "every frame glitched (no frozen frames)");
        let some = count(0.25);
        assert!((60..140).contains(&some), "{some} of 400 at rate 0.25");
    }

    #[test]
    fn a_datasets_camera_table_gives_the_views_their_lens() {
        let table: toml::Table = toml::from_str(
            "hfov_deg = 100.0\nk1 = 0.0\ntilt_deg = 4\noffset_body_m = [0.1, 0, -0.05]\nwidth_px = 128",
        )
        .expect("toml");
        let c = super::view_camera(&table).expect("a lens");
        assert_eq!((c.hfov_deg, c.k1, c.tilt_deg), (100.0, 0.0, 4.0));
        assert_eq!(c.offset_body_m, [0.1, 0.0, -0.05]);
        // A recording's table names its source, not its lens: no views.
        let recorded: toml::Table = toml::from_str("source = \"v4l2:/dev/video0\"").expect("toml");
        assert_eq!(super::view_camera(&recorded), None);
    }
}
