//! `blimp adapt`: from a dataset of a new room (recorded with `blimp record`, or rendered from
//! the room's file) to a model that flies there, within a time budget.
//!
//! It decides what a user would otherwise have to: the starting point (the room-agnostic
//! pretrained model `models/agnostic.safetensors` when it is there, else the shipped model),
//! the optimiser (Adam over every layer), the validation split (a whole held-out session, as the
//! test set will be), the augmentation (colour jitter, wireless-camera glitches and synthetic
//! views), the schedule (cosine annealing over the time the budget leaves for training, the
//! epochs it holds planned on this machine before it starts), and at the end whether the
//! model averages its last epochs, repairs glitched frames and turns its views at test time
//! (each kept when it lowers the validation loss). It refuses a dataset that is too small or
//! that does not cover the flight area and the headings, saying which.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use vision::{InMemorySamples, LabelledImage, Samples, TrainConfig, TrainHooks};

use crate::cmd::train::{SplitSamples, glitch_augmentation, parse_device};

/// Fewest training images `blimp adapt` accepts.
pub const MIN_TRAIN_IMAGES: usize = 500;
/// Most images `--room` renders (about 200 s of rendering on two cores; a bigger number is a
/// typo, not a plan: the disk and the time budget would not hold it).
pub const MAX_RENDERS: usize = 100_000;
/// Fewest training images of `--data` beside `--room`'s renders (the renders cover the flight
/// area; these are what the validation is held out from).
pub const MIN_IMAGES_BESIDE_RENDERS: usize = 100;
/// Least share of the flight area's 0.25 m cells the training poses must visit.
pub const MIN_AREA_COVERAGE: f64 = 0.7;
/// Fewest of the 36 ten-degree heading bins the training poses must visit.
pub const MIN_HEADING_BINS: usize = 30;
/// Most validation images (an even subsample of the held-out session beyond it).
const MAX_VAL_IMAGES: usize = 800;
/// Epochs at the end of the run whose weights are averaged (checkpoint averaging).
pub const AVERAGE_LAST: usize = 8;
/// The test-time turns `blimp adapt` tries, degrees (kept when they validate better).
pub const TEST_TIME_TURNS_DEG: [f64; 5] = [0.0, -4.0, 4.0, -8.0, 8.0];

/// `blimp adapt` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct AdaptArgs {
    /// Dataset of the new room (`blimp record` or `blimp dataset`): its `train` split is
    /// trained on (a session held out for validation); its `test` split, if any, is only
    /// evaluated at the end.
    #[arg(long, required_unless_present = "room")]
    pub data: Option<PathBuf>,
    /// Room file of the new room (README "Fly in your own room"): renders `--renders` images
    /// of it to train on (zero-shot: a model before the first flight); with `--data`, the
    /// renders and the recorded images are trained on together.
    #[arg(long)]
    pub room: Option<PathBuf>,
    /// Model file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Time budget, minutes (rendering, training and evaluation together).
    #[arg(long, default_value_t = 30.0)]
    pub minutes: f64,
    /// Starting point (default: models/agnostic.safetensors if present, else the shipped
    /// models/compact.safetensors).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Images rendered of `--room` (training; a tenth more for its test split), 500 to 100,000.
    #[arg(long, default_value_t = 8_000)]
    pub renders: usize,
    /// Seed (rendering, shuffling, augmentation).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Where to train: `cpu` or `cuda[:N]` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Camera model of `--data`'s frames (TOML, as `blimp dataset --camera`: hfov_deg, k1,
    /// offset_body_m, tilt_deg), for the synthetic views when its `dataset.toml` does not give
    /// the field of view (`blimp record` does not know the lens); without either, no views.
    #[arg(long, value_name = "FILE")]
    pub camera: Option<PathBuf>,
}

/// The starting point when `--init` is not given: the room-agnostic model if it ships, else
/// the default room's.
pub fn default_init() -> PathBuf {
    let agnostic = runtime::cnn::default_model_path().with_file_name("agnostic.safetensors");
    if agnostic.exists() {
        agnostic
    } else {
        runtime::cnn::default_model_path()
    }
}

/// Why a dataset cannot be adapted to, or `None` if it can: too few images, or poses that do
/// not cover the flight area or the headings. With `beside_renders` (recordings trained on
/// together with `--room`'s renders, which cover the flight area and the headings), the
/// recordings only need enough images to validate on: at least [`MIN_IMAGES_BESIDE_RENDERS`],
/// wherever they were taken.
pub fn refusal(
    samples: &[dataset::PoseRow],
    flight_area_m: f64,
    beside_renders: bool,
) -> Option<String> {
    let (least, purpose) = if beside_renders {
        (MIN_IMAGES_BESIDE_RENDERS, " beside renders, to validate on")
    } else {
        (MIN_TRAIN_IMAGES, "")
    };
    if samples.len() < least {
        return Some(format!(
            "{} training images; blimp adapt needs at least {least}{purpose} (record longer)",
            samples.len()
        ));
    }
    if beside_renders {
        return None;
    }
    let c = dataset::coverage(samples, flight_area_m, 0.25);
    let area = c.cells_covered as f64 / c.cells_total.max(1) as f64;
    if area < MIN_AREA_COVERAGE {
        return Some(format!(
            "the poses visit {:.0}% of the flight area's {} cm cells (at least {:.0}% needed): walk the blimp over all of the {flight_area_m} m x {flight_area_m} m area",
            100.0 * area,
            (c.cell_m * 100.0).round(),
            100.0 * MIN_AREA_COVERAGE
        ));
    }
    if c.heading_bins_covered < MIN_HEADING_BINS {
        return Some(format!(
            "the poses face {} of 36 ten-degree heading bins (at least {MIN_HEADING_BINS} needed): turn the blimp all the way round as you walk",
            c.heading_bins_covered
        ));
    }
    None
}

/// Frames of one session closer together than this, s (median) draw a note: the same number of
/// frames spread over a longer walk adapts better.
pub const CLOSE_FRAMES_S: f64 = 0.3;

/// A note when a recording's frames lie close together in time: the median gap between
/// consecutive frames of a session below [`CLOSE_FRAMES_S`]. In two evaluation rooms, 10,000
/// frames 0.5 s apart adapted to 7.7 and 7.4 cm where 10,000 taken 0.2 s apart reached 10.3
/// and 8.9 cm (BENCHMARKS.md, "Adapting to a new room"); a camera at 30 Hz takes them 33 ms
/// apart.
pub fn spacing_note(samples: &[dataset::PoseRow]) -> Option<String> {
    let mut by_session: std::collections::BTreeMap<u32, Vec<f64>> = Default::default();
    for s in samples {
        by_session.entry(s.session).or_default().push(s.timestamp_s);
    }
    let mut gaps = Vec::new();
    let mut span_s = 0.0;
    for times in by_session.values_mut() {
        times.sort_by(f64::total_cmp);
        gaps.extend(times.windows(2).map(|w| w[1] - w[0]));
        span_s += times.last().unwrap_or(&0.0) - times.first().unwrap_or(&0.0);
    }
    if gaps.is_empty() {
        return None;
    }
    gaps.sort_by(f64::total_cmp);
    let median_s = gaps[gaps.len() / 2];
    (median_s < CLOSE_FRAMES_S).then(|| {
        format!(
            "the training frames are {median_s:.2} s apart (median; {:.0} min of recording in all): as many frames spread over a longer walk adapt better (blimp record --every 0.5)",
            span_s / 60.0
        )
    })
}

/// Splits training samples into (train, validation): a whole session held out (the one whose
/// size is nearest a tenth of the data) when there are three or more, else the last tenth of
/// every session.
pub fn hold_out(samples: Vec<LabelledImage>) -> (Vec<LabelledImage>, Vec<LabelledImage>) {
    let mut sessions: Vec<(String, usize)> = Vec::new();
    for s in &samples {
        match sessions.iter_mut().find(|(n, _)| *n == s.session) {
            Some(e) => e.1 += 1,
            None => sessions.push((s.session.clone(), 1)),
        }
    }
    let tenth = samples.len() / 10;
    if sessions.len() >= 3 {
        let (held, _) = sessions
            .iter()
            .min_by_key(|(_, n)| n.abs_diff(tenth))
            .cloned()
            .unwrap_or_default();
        return samples.into_iter().partition(|s| s.session != held);
    }
    let mut seen: Vec<(String, usize)> = Vec::new();
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for s in samples {
        let total = sessions
            .iter()
            .find(|(n, _)| *n == s.session)
            .map_or(1, |e| e.1);
        let k = match seen.iter_mut().find(|(n, _)| *n == s.session) {
            Some(e) => {
                e.1 += 1;
                e.1
            }
            None => {
                seen.push((s.session.clone(), 1));
                1
            }
        };
        if k > total - total / 10 {
            val.push(s);
        } else {
            train.push(s);
        }
    }
    (train, val)
}

/// At most `max` samples, evenly spaced.
fn thin(samples: Vec<LabelledImage>, max: usize) -> Vec<LabelledImage> {
    if samples.len() <= max {
        return samples;
    }
    let step = samples.len() as f64 / max as f64;
    (0..max)
        .filter_map(|i| samples.get((i as f64 * step) as usize).cloned())
        .collect()
}

/// The flight area of a dataset (its room table's `flight_area_m`, else 3 m).
fn flight_area_m(info: &dataset::DatasetInfo) -> f64 {
    info.room
        .get("flight_area_m")
        .and_then(|v| v.as_float())
        .unwrap_or(3.0)
}

/// Loads a dataset's `train` split after checking it can be adapted to, and its `test`
/// split if it has one; `beside_renders` as [`refusal`]'s. Also the train split's
/// [`spacing_note`].
fn load_checked(
    root: &Path,
    beside_renders: bool,
) -> anyhow::Result<(SplitSamples, Option<SplitSamples>, Option<String>)> {
    let ds = dataset::load(root).with_context(|| format!("loading dataset {}", root.display()))?;
    let train = ds
        .split("train")
        .with_context(|| format!("dataset {} has no `train` split", root.display()))?;
    if let Some(why) = refusal(&train.samples, flight_area_m(&ds.info), beside_renders) {
        anyhow::bail!("dataset {} cannot be adapted to: {why}", root.display());
    }
    let note = spacing_note(&train.samples);
    let test = match ds.split("test") {
        Some(_) => Some(SplitSamples::load(root, "test")?),
        None => None,
    };
    Ok((SplitSamples::load(root, "train")?, test, note))
}

/// Where `--room` renders go: `<out>.renders/` beside the model.
pub fn renders_dir(out: &Path) -> PathBuf {
    out.with_extension("renders")
}

/// The plan `blimp adapt` trains by.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// Training epochs that fit the time budget (passes over the training images).
    pub epochs: usize,
    /// Initial learning rate of Adam, which trains every layer (cosine annealing to a
    /// hundredth).
    pub lr: f64,
    /// Measured training throughput, images/s.
    pub images_per_s: f64,
    /// Time kept for the final evaluations, s.
    pub eval_s: f64,
}

/// Plans the training of `n_train` images (validating `n_val` every epoch, then evaluating
/// `n_eval` once) in the time `remaining` on this machine, timing a few training steps of
/// `net` (its weights change: pass a copy the caller does not train).
pub fn plan(
    net: &vision::LocNet,
    n_train: usize,
    n_val: usize,
    n_eval: usize,
    remaining: Duration,
) -> anyhow::Result<Plan> {
    let timing = vision::bench_train_step(net, 16, 2, 6).context("timing a training step")?;
    // Loading and augmenting run beside the step; validation is a forward pass (about a
    // third of a training step per image).
    let ips = timing.images_per_s.max(1e-3);
    let epoch_s = 1.08 * n_train as f64 / ips + n_val as f64 / (3.0 * ips);
    let epochs = ((remaining.mul_f64(0.95).as_secs_f64() / epoch_s).floor() as usize).clamp(1, 400);
    // Leave time for the final evaluations.
    let eval_s = n_eval as f64 / (3.0 * ips);
    let epochs = ((epochs as f64) * (1.0 - eval_s / remaining.as_secs_f64().max(1.0)))
        .floor()
        .max(1.0) as usize;
    Ok(Plan {
        epochs,
        lr: 5e-4,
        images_per_s: ips,
        eval_s,
    })
}

/// One line of the paper's Table I.
fn table_line(name: &str, r: &vision::EvalReport) -> String {
    format!(
        "| {name} | {} | {:.2} | {:.2} | {:.2} ({:.2}) | {:.2} ({:.2}) |",
        r.n,
        r.x_cm.mean,
        r.y_cm.mean,
        r.pos_cm.mean,
        r.pos_cm.std,
        r.heading_deg.mean,
        r.heading_deg.std
    )
}

/// Runs `blimp adapt`.
pub fn run(args: &AdaptArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    anyhow::ensure!(
        args.minutes.is_finite() && args.minutes > 0.0 && args.minutes <= 24.0 * 60.0,
        "--minutes must be in (0, 1440], got {}",
        args.minutes
    );
    let budget = Duration::from_secs_f64(args.minutes * 60.0);
    let deadline = started + budget;
    let device = parse_device(&args.device)?;
    let init = args.init.clone().unwrap_or_else(default_init);
    let start = runtime::cnn::load_model(&init)?;
    let spec = start.spec().clone();
    let [h, w] = start.input_hw();
    eprintln!(
        "starting point: {} ({}, trained on {})",
        init.display(),
        spec.architecture.name(),
        spec.provenance.room
    );

    let mut train: Vec<LabelledImage> = Vec::new();
    let mut val: Vec<LabelledImage> = Vec::new();
    let mut tests: Vec<(String, SplitSamples)> = Vec::new();
    let mut rooms = Vec::new();
    let mut sources = Vec::new();
    // The camera of each source, for the synthetic views.
    let mut cameras: Vec<Option<vision::ViewCamera>> = Vec::new();
    // Advice on `--data`'s frames, repeated in the report.
    let mut note: Option<String> = None;
    if let Some(room) = &args.room {
        anyhow::ensure!(
            (MIN_TRAIN_IMAGES..=MAX_RENDERS).contains(&args.renders),
            "--renders must be in {MIN_TRAIN_IMAGES}..={MAX_RENDERS}, got {}",
            args.renders
        );
        let dir = renders_dir(&args.out);
        let t0 = Instant::now();
        eprintln!(
            "rendering {} images of {} into {}",
            args.renders,
            room.display(),
            dir.display()
        );
        crate::cmd::dataset::generate(&render_args(args, room, &dir, w, h), &dir)?;
        eprintln!("rendered in {:.0} s", t0.elapsed().as_secs_f64());
        // Rendered by adapt itself: no note on how they were taken.
        let (tr, test, _) = load_checked(&dir, false)?;
        rooms.push(tr.room().to_string());
        cameras.push(tr.camera());
        sources.push(format!("{} renders of {}", tr.len(), room.display()));
        train.extend(tr.into_samples());
        // Renders only: the renders' own unseen sessions validate.
        if let (None, Some(test)) = (&args.data, test) {
            val = thin(test.into_samples(), MAX_VAL_IMAGES);
        }
    }
    if let Some(data) = &args.data {
        let (tr, test, spacing) = load_checked(data, args.room.is_some())?;
        if let Some(n) = &spacing {
            eprintln!("note: {n}");
        }
        note = spacing;
        rooms.push(tr.room().to_string());
        cameras.push(match &args.camera {
            Some(file) => Some(camera_file(file)?),
            None => tr.camera(),
        });
        sources.push(format!("{} images of {}", tr.len(), data.display()));
        let (t, v) = hold_out(tr.into_samples());
        train.extend(t);
        val = thin(v, MAX_VAL_IMAGES);
        if let Some(test) = test {
            tests.push((format!("test split of {}", data.display()), test));
        }
    }
    anyhow::ensure!(!val.is_empty(), "no validation images could be held out");
    let views = views_for(&cameras);
    match &views {
        Some(v) => eprintln!(
            "synthetic views: {:.0}% of the images turned by up to {} deg (rolled and pitched by up to {} deg), the {} deg camera",
            100.0 * v.probability,
            v.max_yaw_deg,
            v.max_roll_deg,
            v.camera.hfov_deg
        ),
        None => eprintln!(
            "no synthetic views: the dataset does not give its camera's field of view (pass --camera FILE)"
        ),
    }

    let remaining = deadline.saturating_duration_since(Instant::now());
    // The final evaluations, over the validation set: the average of the last epochs, the
    // chosen model repairing glitched frames, then with test-time turns (one inference a
    // turn); then the final model over the validation and test sets (with turns, if kept).
    let turns = TEST_TIME_TURNS_DEG.len();
    let n_eval: usize =
        (2 + 2 * turns) * val.len() + turns * tests.iter().map(|(_, t)| t.len()).sum::<usize>();
    // The starting point's weights are read again by training (`init`): this copy is the probe.
    let plan = plan(&start, train.len(), val.len(), n_eval, remaining)?;
    eprintln!(
        "plan: {} epochs of {} images ({} validation, a held-out session), {:.0} images/s measured, Adam over every layer, cosine over the time left from lr {}, colour jitter and 3% glitches",
        plan.epochs,
        train.len(),
        val.len(),
        plan.images_per_s,
        plan.lr,
    );
    let config = TrainConfig {
        architecture: spec.architecture.clone(),
        normalisation: spec.normalisation,
        epochs: plan.epochs,
        batch_size: 16,
        seed: args.seed,
        colour_jitter: Some(vision::ColourJitter {
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
        }),
        init: Some(init.clone()),
        dataset: sources.join(" + "),
        room: rooms.join(" + "),
        schedule: vision::LrSchedule::Cosine,
        view_augment: views,
        adam: Some(vision::AdamParams {
            lr: plan.lr,
            ..vision::AdamParams::default()
        }),
        ..TrainConfig::default()
    };
    if let Some(parent) = args.out.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let glitches = glitch_augmentation(0.03);
    // The last epochs' weights, kept for averaging (a copy of each epoch's checkpoint, the
    // oldest dropped past AVERAGE_LAST).
    let ckpt = vision::checkpoint_path(&args.out);
    let mut kept: std::collections::VecDeque<PathBuf> = std::collections::VecDeque::new();
    let mut keep = |e: &vision::EpochStats| {
        let copy = crate::cmd::train::epoch_checkpoint_path(&args.out, e.epoch + 1);
        match std::fs::copy(&ckpt, &copy) {
            Ok(_) => kept.push_back(copy),
            Err(err) => eprintln!("warning: could not keep {}: {err}", copy.display()),
        }
        while kept.len() > AVERAGE_LAST {
            if let Some(old) = kept.pop_front() {
                let _ = std::fs::remove_file(old);
            }
        }
    };
    let hooks = TrainHooks {
        progress: true,
        augment: Some(&glitches as &vision::AugmentFn),
        on_epoch: Some(&mut keep),
        device,
        deadline: Some(deadline - Duration::from_secs_f64(plan.eval_s)),
        anneal_to_deadline: true,
    };
    let (train_set, val_set) = (InMemorySamples(train), InMemorySamples(val));
    let report = vision::train(config, &train_set, &val_set, &args.out, hooks);
    let kept: Vec<PathBuf> = kept.into_iter().collect();
    let report = report?;
    let best = &report.epochs[report.best_epoch.min(report.epochs.len() - 1)];
    let averaged = average_if_better(&args.out, &kept, &val_set, best);
    for k in &kept {
        let _ = std::fs::remove_file(k);
    }
    let (averaged, loss) = averaged?;
    let (repaired, loss) = repair_if_better(&args.out, &val_set, loss)?;
    let turned = match &views {
        Some(v) => turns_if_better(&args.out, v.camera, &val_set, loss)?,
        None => "none (the lens is not known)".to_string(),
    };

    let net = runtime::cnn::load_model(&args.out)?;
    let mut table = vec![
        "| set | images | x (cm) | y (cm) | 2D (cm) (std) | heading (deg) (std) |".to_string(),
        "|---|---|---|---|---|---|".to_string(),
        table_line(
            "validation (held-out session)",
            &vision::evaluate(&net, &val_set, 16, false)?,
        ),
    ];
    for (name, set) in &tests {
        table.push(table_line(name, &vision::evaluate(&net, set, 16, false)?));
    }
    table.push("| the paper (Table I) | 14,000 | 4.47 | 4.56 | 7.32 (6.49) | 1.53 (3.72) |".into());
    let summary = format!(
        "# blimp adapt\n\nstarting point: {}\ndata: {}\n{}plan: {} epochs planned, {} run (best {}), Adam lr {} cosine, every layer trained, {:.0} images/s\nmodel: {}\nglitch repair: {}\ntest-time turns: {}\nwall time: {:.1} min of {:.1}\n\n{}\n\nmodel: {}\ntraining curve: {}\n",
        init.display(),
        sources.join(" + "),
        note.map(|n| format!("note: {n}\n")).unwrap_or_default(),
        plan.epochs,
        report.epochs.len(),
        best.epoch + 1,
        plan.lr,
        plan.images_per_s,
        averaged,
        repaired,
        turned,
        started.elapsed().as_secs_f64() / 60.0,
        args.minutes,
        table.join("\n"),
        report.model.display(),
        report.curve_png.display()
    );
    let md = args.out.with_extension("adapt.md");
    std::fs::write(&md, &summary).with_context(|| format!("writing {}", md.display()))?;
    println!("{summary}report: {}", md.display());
    Ok(())
}

/// Checkpoint averaging at the end of a run: the mean of the `kept` epochs' weights replaces
/// the model at `out` (the best epoch, whose validation figures training recorded in `best`)
/// when its validation loss is lower. Says which it kept, and that model's validation loss.
fn average_if_better(
    out: &Path,
    kept: &[PathBuf],
    val: &InMemorySamples,
    best: &vision::EpochStats,
) -> anyhow::Result<(String, f32)> {
    let (Some(lb), Some(pos_m), Some(head_deg)) =
        (best.val_loss, best.val_pos_err_m, best.val_heading_err_deg)
    else {
        anyhow::bail!("the best epoch has no validation figures");
    };
    let b = format!("{:.2} cm, {head_deg:.2} deg", 100.0 * pos_m);
    if kept.len() < 2 {
        return Ok(("the best epoch".into(), lb));
    }
    let paths: Vec<&Path> = kept.iter().map(PathBuf::as_path).collect();
    let avg =
        vision::average(&paths, &candle_core::Device::Cpu).context("averaging the last epochs")?;
    let (r, la) = vision::evaluate_with_loss(&avg, val, 16, false)?;
    let a = format!("{:.2} cm, {:.2} deg", r.pos_cm.mean, r.heading_deg.mean);
    eprintln!(
        "validation: the average of the last {} epochs {a}, the best epoch {b}",
        kept.len()
    );
    if la < lb {
        avg.save(out)
            .with_context(|| format!("writing {}", out.display()))?;
        Ok((
            format!(
                "the average of the last {} epochs (validation {a} against the best epoch's {b})",
                kept.len()
            ),
            la,
        ))
    } else {
        Ok((
            format!(
                "the best epoch (validation {b} against the last {} epochs' average {a})",
                kept.len()
            ),
            lb,
        ))
    }
}

/// Tries a setting of the model at `out` (`set` applies it; `with_it` names it in the line
/// printed), whose validation loss without it is `plain`: the model file is written with it
/// when it lowers that loss. Returns whether it was kept and the validation loss with it.
fn keep_if_better(
    out: &Path,
    val: &InMemorySamples,
    plain: f32,
    with_it: &str,
    set: impl FnOnce(&mut vision::LocNet) -> vision::Result<()>,
) -> anyhow::Result<(bool, f32)> {
    let mut net = runtime::cnn::load_model(out)?;
    set(&mut net)?;
    let with = vision::validation_loss(&net, val, 16)?;
    eprintln!("validation loss: {plain:.4} as it is, {with:.4} {with_it}");
    if with < plain {
        net.save(out)
            .with_context(|| format!("writing {}", out.display()))?;
    }
    Ok((with < plain, with))
}

/// Glitch repair ([`vision::glitch`]) for the model at `out`, whose validation loss without it
/// is `plain`, when it lowers it: written into the model file. Says whether it kept it, and the
/// validation loss of the model as it now is.
fn repair_if_better(
    out: &Path,
    val: &InMemorySamples,
    plain: f32,
) -> anyhow::Result<(String, f32)> {
    let (kept, repaired) = keep_if_better(out, val, plain, "repairing glitched frames", |net| {
        net.set_repair_glitches(true);
        Ok(())
    })?;
    Ok(if kept {
        (
            format!(
                "on: tears, rolls and colour bands undone before inference (validation loss {repaired:.4} against {plain:.4} without)"
            ),
            repaired,
        )
    } else {
        (
            format!("off (validation loss {plain:.4}, {repaired:.4} repairing)"),
            plain,
        )
    })
}

/// Test-time turns ([`TEST_TIME_TURNS_DEG`] through `camera`) for the model at `out`, whose
/// validation loss without them is `plain`, when they lower it: written into the model file.
/// Says which it kept.
fn turns_if_better(
    out: &Path,
    camera: vision::ViewCamera,
    val: &InMemorySamples,
    plain: f32,
) -> anyhow::Result<String> {
    let (kept, turned) = keep_if_better(out, val, plain, "with test-time turns", |net| {
        net.set_turns(Some(vision::TestTimeTurns {
            turns_deg: TEST_TIME_TURNS_DEG.to_vec(),
            camera,
        }))
    })?;
    Ok(if kept {
        format!(
            "{TEST_TIME_TURNS_DEG:?} deg, {} inferences an image (validation loss {turned:.4} against {plain:.4} without)",
            TEST_TIME_TURNS_DEG.len()
        )
    } else {
        format!("none (validation loss {plain:.4}, {turned:.4} with {TEST_TIME_TURNS_DEG:?} deg)")
    })
}

/// A camera model file (`blimp dataset --camera`'s TOML) as the synthetic views' camera.
fn camera_file(path: &Path) -> anyhow::Result<vision::ViewCamera> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let c: sim::render::CameraModel =
        toml::from_str(&text).with_context(|| format!("camera file {}", path.display()))?;
    c.validate()
        .with_context(|| format!("camera file {}", path.display()))?;
    Ok(crate::cmd::train::lens(&c))
}

/// The synthetic views `blimp adapt` trains with: the default turns with the sources' camera,
/// when every source gives one and they agree; else none (a turn needs the lens).
pub fn views_for(cameras: &[Option<vision::ViewCamera>]) -> Option<vision::ViewAugment> {
    let first = (*cameras.first()?)?;
    cameras
        .iter()
        .all(|c| *c == Some(first))
        .then_some(vision::ViewAugment {
            camera: first,
            ..vision::ViewAugment::default()
        })
}

/// The `blimp dataset` arguments that render `--room` at the model's input size: ten
/// training sessions and two test sessions with their own scene variations.
fn render_args(
    args: &AdaptArgs,
    room: &Path,
    dir: &Path,
    w: usize,
    h: usize,
) -> crate::cmd::dataset::DatasetArgs {
    crate::cmd::dataset::DatasetArgs {
        out: Some(dir.to_path_buf()),
        train: args.renders,
        test: (args.renders / 10).max(100),
        seed: args.seed,
        train_sessions: 10,
        test_sessions: 2,
        width: Some(w as u32),
        height: Some(h as u32),
        camera: None,
        format: dataset::ImageFormat::Jpeg,
        room: Some(room.to_path_buf()),
        random_rooms: None,
        room_family: None,
        glitch_rate: 0.03,
        clean: false,
        frame_interval: 0.2,
        threads: None,
        inspect: None,
        plot: None,
        quiet: true,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(session: &str, i: usize) -> LabelledImage {
        LabelledImage {
            image: sim::render::RgbImage::new(2, 2),
            pose: vision::Pose2 {
                x_m: i as f32,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
            session: session.into(),
        }
    }

    /// A dataset of `n` training frames of the repainted office, 32x32, in `dir`.
    fn small_dataset(dir: &Path, n: usize) {
        let args = AdaptArgs {
            data: None,
            room: Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("rooms/repainted-office.toml")),
            out: dir.join("m.safetensors"),
            minutes: 1.0,
            init: None,
            renders: n,
            seed: 4,
            device: "cpu".into(),
            camera: None,
        };
        let room = args.room.clone().expect("room");
        crate::cmd::dataset::generate(&render_args(&args, &room, dir, 32, 32), dir)
            .expect("render");
    }

    #[test]
    fn close_frames_draw_a_note_and_spread_ones_none() {
        // Two sessions, each from t = 0 (so per session, not across them), shuffled.
        let rows = |gap_s: f64| -> Vec<dataset::PoseRow> {
            let mut rows: Vec<_> = (0..600)
                .map(|i| dataset::PoseRow {
                    file: String::new(),
                    timestamp_s: (i / 2) as f64 * gap_s,
                    position_ned_m: [0.0, 0.0, -1.5],
                    yaw_rad: 0.0,
                    roll_rad: 0.0,
                    pitch_rad: 0.0,
                    session: (i % 2) as u32,
                })
                .collect();
            rows.reverse();
            rows
        };
        let note = spacing_note(&rows(1.0 / 30.0)).expect("30 Hz frames");
        assert!(
            note.contains("0.03 s apart") && note.contains("--every 0.5"),
            "{note}"
        );
        // 2 sessions x 299 gaps x 0.2 s: 2.0 min.
        let note = spacing_note(&rows(0.2)).expect("0.2 s frames");
        assert!(
            note.contains("0.20 s apart") && note.contains("2 min"),
            "{note}"
        );
        assert_eq!(spacing_note(&rows(0.5)), None);
        assert_eq!(spacing_note(&rows(0.2)[..1]), None, "one frame has no gap");
    }

    #[test]
    fn recordings_beside_renders_need_only_enough_images_to_validate_on() {
        let dir = tempfile::tempdir().expect("temp dir");
        let (few, fewer) = (dir.path().join("few"), dir.path().join("fewer"));
        small_dataset(&few, 150);
        small_dataset(&fewer, 60);
        // On their own, 150 frames are too few (and cover too little).
        let e = format!(
            "{:#}",
            load_checked(&few, false).err().expect("too few alone")
        );
        assert!(
            e.contains("150 training images") && e.contains("at least 500"),
            "{e}"
        );
        // Beside renders, which cover the flight area, they are what validates.
        let (train, test, _) = load_checked(&few, true).expect("enough beside renders");
        assert_eq!(train.len(), 150);
        assert!(test.is_some());
        let e = format!(
            "{:#}",
            load_checked(&fewer, true)
                .err()
                .expect("too few to validate")
        );
        assert!(
            e.contains("60 training images") && e.contains("at least 100"),
            "{e}"
        );
    }

    #[test]
    fn a_whole_session_is_held_out_when_there_are_three() {
        let mut all = Vec::new();
        for (name, n) in [("0", 50), ("1", 11), ("2", 60)] {
            all.extend((0..n).map(|i| sample(name, i)));
        }
        let (train, val) = hold_out(all);
        assert_eq!(val.len(), 11);
        assert!(val.iter().all(|s| s.session == "1"));
        assert!(train.iter().all(|s| s.session != "1"));
    }

    #[test]
    fn with_fewer_sessions_the_last_tenth_of_each_is_held_out() {
        let all: Vec<LabelledImage> = (0..100).map(|i| sample("0", i)).collect();
        let (train, val) = hold_out(all);
        assert_eq!((train.len(), val.len()), (90, 10));
        assert!(val.iter().all(|s| s.pose.x_m >= 90.0));
    }

    fn pose(x: f64, y: f64, yaw: f64) -> dataset::PoseRow {
        dataset::PoseRow {
            file: String::new(),
            timestamp_s: 0.0,
            position_ned_m: [x, y, -1.5],
            yaw_rad: yaw,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            session: 0,
        }
    }

    #[test]
    fn small_or_narrow_datasets_are_refused_with_the_reason() {
        let few: Vec<_> = (0..100).map(|_| pose(0.0, 0.0, 0.0)).collect();
        assert!(
            refusal(&few, 3.0, false)
                .expect("too few")
                .contains("at least 500")
        );
        // A grid over the whole area, every heading: accepted.
        let full: Vec<_> = (0..3600)
            .map(|i| {
                let (a, b) = ((i % 60) as f64 / 60.0, (i / 60) as f64 / 60.0);
                let yaw = (i % 36) as f64 * 10f64.to_radians() - std::f64::consts::PI + 0.01;
                pose(3.0 * a - 1.5 + 0.01, 3.0 * b - 1.5 + 0.01, yaw)
            })
            .collect();
        assert_eq!(refusal(&full, 3.0, false), None);
        // Only one corner of the area.
        let corner: Vec<_> = full
            .iter()
            .map(|s| {
                let mut s = s.clone();
                s.position_ned_m[0] = s.position_ned_m[0] / 3.0 - 1.0;
                s
            })
            .collect();
        assert!(
            refusal(&corner, 3.0, false)
                .expect("narrow")
                .contains("flight area")
        );
        // Every place, but facing one way.
        let one_way: Vec<_> = full
            .iter()
            .map(|s| {
                let mut s = s.clone();
                s.yaw_rad = 0.3;
                s
            })
            .collect();
        assert!(
            refusal(&one_way, 3.0, false)
                .expect("one heading")
                .contains("heading")
        );
    }

    #[test]
    fn views_need_one_known_camera_for_every_source() {
        let lens = |hfov_deg: f64| {
            Some(vision::ViewCamera {
                hfov_deg,
                ..vision::ViewCamera::default()
            })
        };
        let v = views_for(&[lens(90.0), lens(90.0)]).expect("one camera");
        assert_eq!(v.camera.hfov_deg, 90.0);
        assert_eq!(v.max_yaw_deg, vision::ViewAugment::default().max_yaw_deg);
        assert_eq!(views_for(&[lens(90.0), lens(100.0)]), None, "two lenses");
        assert_eq!(views_for(&[lens(90.0), None]), None, "an unknown lens");
        assert_eq!(views_for(&[]), None);
    }

    #[test]
    fn a_camera_file_gives_the_views_their_lens() {
        let dir = tempfile::tempdir().expect("temp dir");
        let file = dir.path().join("camera.toml");
        std::fs::write(&file, "hfov_deg = 84.0\nk1 = 0.1\ntilt_deg = 5.0\n").expect("write");
        let c = camera_file(&file).expect("a good file");
        assert_eq!((c.hfov_deg, c.k1, c.tilt_deg), (84.0, 0.1, 5.0));
        std::fs::write(&file, "hfov_deg = 200.0\n").expect("write");
        let e = format!("{:#}", camera_file(&file).expect_err("out of range"));
        assert!(e.contains("hfov_deg") && e.contains("camera.toml"), "{e}");
    }

    #[test]
    fn the_plan_fits_more_epochs_of_fewer_images_in_the_same_time() {
        let net = runtime::cnn::load_model(&runtime::cnn::default_model_path()).expect("model");
        let big = plan(&net, 9_000, 800, 2_200, Duration::from_secs(600)).expect("plan");
        assert_eq!(big.lr, 5e-4);
        assert!(big.epochs >= 1);
        let small = plan(&net, 1_500, 150, 300, Duration::from_secs(600)).expect("plan");
        assert!(small.epochs > big.epochs, "{small:?} vs {big:?}");
        assert_eq!(small.lr, big.lr, "one plan for every size");
    }
}
