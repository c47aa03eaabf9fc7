//! The training loop: the paper's recipe (L1 loss on `(x, y, cos psi, sin psi)`, SGD momentum
//! 0.9, batch 16, 25 epochs, learning rate stepped every epoch) with seeded shuffling,
//! optional augmentation, validation and a checkpoint every epoch, and resume.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use image::RgbImage;
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::data::{AugmentFn, ColourJitter, LabelledImage, Samples};
use crate::error::{Result, VisionError};
use crate::eval::{mean_l1, predict_all, summarise_errors};
use crate::modelfile::{self, OPTIM_PREFIX};
use crate::models::{
    Architecture, LocNet, ModelSpec, Normalisation, Provenance, images_to_tensor,
    images_to_tensor_nhwc,
};
use crate::optim::{Adam, AdamParams, SgdMomentum, SgdParams, StepLr};
use crate::plot;
use crate::views::ViewAugment;

/// Training settings. Defaults are the paper's recipe where it gives one; the learning rate and
/// `lr_gamma` (which the paper does not state) are chosen for training `compact` from scratch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Network to train (default: `compact` at 224x224).
    pub architecture: Architecture,
    /// Input normalisation stored with the model (default: ImageNet's).
    pub normalisation: Normalisation,
    /// Epochs (default 25).
    pub epochs: usize,
    /// Batch size (default 16).
    pub batch_size: usize,
    /// SGD settings (default lr 0.01, momentum 0.9, no weight decay, no Nesterov).
    pub sgd: SgdParams,
    /// Adam instead of SGD (default: SGD, the paper's): its `lr` is the schedule's initial
    /// rate and `sgd` is unused. Per-session heads always use SGD.
    pub adam: Option<AdamParams>,
    /// Learning-rate multiplier per step (default 0.9).
    pub lr_gamma: f64,
    /// Epochs between learning-rate steps (default 1: every epoch, as in the paper).
    pub lr_step_epochs: usize,
    /// Epoch at which the schedule is at `sgd.lr` and starts stepping (default 0). Set to the
    /// first epoch of a resumed run for a warm restart.
    pub lr_start_epoch: usize,
    /// Seed for initialisation, shuffling and augmentation (default 0).
    pub seed: u64,
    /// Colour jitter on training images (default off).
    pub colour_jitter: Option<ColourJitter>,
    /// Synthetic views of training images: the camera turned about its centre, the label
    /// moved to match (default off; applied before colour jitter).
    pub view_augment: Option<ViewAugment>,
    /// Continue from this checkpoint (written by an earlier run with the same settings).
    pub resume: Option<PathBuf>,
    /// Start from the weights of this model file or checkpoint instead of a fresh
    /// initialisation (fine-tuning, e.g. the shipped model on a recorded room): its architecture
    /// and normalisation must be the configuration's; the optimiser's momentum starts at zero and
    /// epochs count from 0. Not with `resume`.
    pub init: Option<PathBuf>,
    /// Name of the training data set, stored with the model.
    pub dataset: String,
    /// Room (scene) of the training data, stored with the model.
    pub room: String,
    /// Learning-rate schedule (default: the paper's step decay).
    pub schedule: LrSchedule,
    /// Train only the variables whose names start with one of these prefixes (e.g. `head`,
    /// `hidden`, `convs.5`), the others frozen at their initial values; empty: train all.
    pub train_only: Vec<String>,
    /// Pretraining with one output layer per training session (per room, in a
    /// `--random-rooms` dataset), each initialised from the network's `head`: the layers below
    /// learn features that locate the camera in any room, while no single output has to serve
    /// rooms whose frames disagree (scene-coordinate pretraining, as ACE does). The session
    /// heads are dropped at the end: the model keeps its initial `head`, to be trained on the
    /// new room. `compact` only; no validation (the validation sessions have no head; the
    /// model is the last epoch); not with `resume`.
    pub per_session_heads: bool,
}

/// How the learning rate moves over the epochs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `sgd.lr * lr_gamma ^ steps`, a step every `lr_step_epochs` from `lr_start_epoch`
    /// (PyTorch's `StepLR`, the paper's recipe).
    #[default]
    Step,
    /// Cosine annealing from `sgd.lr` at epoch 0 to `sgd.lr / 100` at the last epoch
    /// (PyTorch's `CosineAnnealingLR` with `eta_min = lr / 100`): a run planned to a fixed
    /// number of epochs, as `blimp adapt` does for its time budget.
    Cosine,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            architecture: Architecture::default(),
            normalisation: Normalisation::default(),
            epochs: 25,
            batch_size: 16,
            sgd: SgdParams::default(),
            adam: None,
            lr_gamma: 0.9,
            lr_step_epochs: 1,
            lr_start_epoch: 0,
            seed: 0,
            colour_jitter: None,
            view_augment: None,
            resume: None,
            init: None,
            dataset: String::new(),
            room: String::new(),
            schedule: LrSchedule::Step,
            train_only: Vec::new(),
            per_session_heads: false,
        }
    }
}

/// Run-time options of [`train`] that are not training settings.
pub struct TrainHooks<'a> {
    /// Show an indicatif progress bar (loss, images/s) on stderr.
    pub progress: bool,
    /// Extra augmentation after colour jitter (e.g. camera glitches).
    pub augment: Option<&'a AugmentFn>,
    /// Called after every epoch.
    pub on_epoch: Option<&'a mut dyn FnMut(&EpochStats)>,
    /// Where to train (default: CPU).
    pub device: Device,
    /// Stop before an epoch that would end after this instant (judged by the last epoch's
    /// duration): a time budget. The model is the best epoch so far, as always.
    pub deadline: Option<Instant>,
    /// With a deadline and the cosine schedule: anneal over the time from the first batch to
    /// the deadline instead of over `epochs` (the rate set before every batch from the share
    /// of that time spent), running epochs, up to four times `epochs`, until the next would
    /// end after the deadline. However the machine's speed changes during the run (a noisy
    /// laptop), the rate has annealed by its end; `epochs` is then only the plan.
    pub anneal_to_deadline: bool,
}

impl Default for TrainHooks<'_> {
    fn default() -> Self {
        Self {
            progress: false,
            augment: None,
            on_epoch: None,
            device: Device::Cpu,
            deadline: None,
            anneal_to_deadline: false,
        }
    }
}

pub use crate::results::EpochStats;

/// What [`train`] produced.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainReport {
    /// Every epoch, including those of a resumed run.
    pub epochs: Vec<EpochStats>,
    /// Epoch whose weights were saved as the model (lowest validation loss, or the last epoch
    /// without a validation set).
    pub best_epoch: usize,
    /// The model file.
    pub model: PathBuf,
    /// The latest checkpoint (for `resume`).
    pub checkpoint: PathBuf,
    /// Training-curve plot.
    pub curve_png: PathBuf,
    /// Epoch figures as JSON.
    pub history_json: PathBuf,
}

/// The network's optimiser: SGD with momentum (the paper's) or Adam.
enum Optimiser {
    Sgd(SgdMomentum),
    Adam(Adam),
}

impl Optimiser {
    fn new(vars: Vec<(String, candle_core::Var)>, config: &TrainConfig) -> Result<Self> {
        Ok(match config.adam {
            None => Self::Sgd(SgdMomentum::new(vars, config.sgd)?),
            Some(a) => Self::Adam(Adam::new(vars, a)?),
        })
    }

    fn set_learning_rate(&mut self, lr: f64) {
        match self {
            Self::Sgd(o) => o.set_learning_rate(lr),
            Self::Adam(o) => o.set_learning_rate(lr),
        }
    }

    fn step(&mut self, grads: &candle_core::backprop::GradStore) -> Result<()> {
        match self {
            Self::Sgd(o) => o.step(grads),
            Self::Adam(o) => o.step(grads),
        }
    }

    fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        match self {
            Self::Sgd(o) => o.backward_step(loss),
            Self::Adam(o) => o.backward_step(loss),
        }
    }

    /// The state for a checkpoint, named below [`OPTIM_PREFIX`]: `momentum.VAR` for SGD,
    /// `adam.m.VAR`, `adam.v.VAR` and `adam.step.VAR` for Adam.
    fn buffers(&self) -> Result<Vec<(String, Tensor)>> {
        Ok(match self {
            Self::Sgd(o) => o
                .buffers()
                .into_iter()
                .map(|(n, t)| (format!("momentum.{n}"), t))
                .collect(),
            Self::Adam(o) => o
                .buffers()?
                .into_iter()
                .map(|(n, t)| (format!("adam.{n}"), t))
                .collect(),
        })
    }

    /// Restores one tensor of [`buffers`](Self::buffers); a checkpoint of the other
    /// optimiser is refused.
    fn set_buffer(&mut self, name: &str, t: Tensor) -> Result<()> {
        match (self, name.split_once('.')) {
            (Self::Sgd(o), Some(("momentum", var))) => o.set_buffer(var, t),
            (Self::Adam(o), Some(("adam", state))) => o.set_buffer(state, t),
            (Self::Sgd(_), _) => Err(VisionError::Config(format!(
                "the checkpoint holds optimiser state `{name}`, not SGD's momentum (resume with the optimiser it was trained with)"
            ))),
            (Self::Adam(_), _) => Err(VisionError::Config(format!(
                "the checkpoint holds optimiser state `{name}`, not Adam's (resume with the optimiser it was trained with)"
            ))),
        }
    }
}

/// An empty sample set (the validation set of a per-session-heads run).
struct NoSamples;

impl Samples for NoSamples {
    fn len(&self) -> usize {
        0
    }

    fn get(&self, _: usize) -> Result<LabelledImage> {
        Err(VisionError::EmptySet("validation"))
    }
}

/// One output layer per training session: weights `[G, 4, F]` and biases `[G, 4]`, each
/// session's initialised from the network's `head`, with their own optimiser of the run's
/// kind. A head sees about one sample of a batch: under SGD its rate is the batch size times
/// the network's (each head's step is then the mean over its own samples, not diluted by the
/// batch); Adam's step does not scale with the gradient, so there it is
/// [`ADAM_HEAD_RATE_FACTOR`] times the network's.
struct SessionHeads {
    /// Head index of every training sample.
    of_sample: Vec<u32>,
    weight: candle_core::Var,
    bias: candle_core::Var,
    opt: Optimiser,
}

/// The per-session heads' rate under Adam, as a multiple of the network's.
const ADAM_HEAD_RATE_FACTOR: f64 = 4.0;

impl SessionHeads {
    /// The heads' learning rate when the network's is `lr`.
    fn rate(&self, lr: f64, batch_size: usize) -> f64 {
        match self.opt {
            Optimiser::Sgd(_) => lr * batch_size as f64,
            Optimiser::Adam(_) => lr * ADAM_HEAD_RATE_FACTOR,
        }
    }

    fn new(net: &LocNet, train: &dyn Samples, config: &TrainConfig) -> Result<Self> {
        let mut names: Vec<String> = Vec::new();
        let mut of_sample = Vec::with_capacity(train.len());
        for i in 0..train.len() {
            let session = train.get(i)?.session;
            let k = match names.iter().position(|n| *n == session) {
                Some(k) => k,
                None => {
                    names.push(session);
                    names.len() - 1
                }
            };
            of_sample.push(k as u32);
        }
        let vars = net.named_vars();
        let find = |name: &str| {
            vars.iter()
                .find(|(n, _)| n == name)
                .map(|(_, v)| v.as_tensor().clone())
                .ok_or_else(|| VisionError::Config(format!("the network has no {name}")))
        };
        let (w, b) = (find("head.weight")?, find("head.bias")?);
        let g = names.len();
        let weight = candle_core::Var::from_tensor(&w.unsqueeze(0)?.repeat((g, 1, 1))?)?;
        let bias = candle_core::Var::from_tensor(&b.unsqueeze(0)?.repeat((g, 1))?)?;
        let opt = Optimiser::new(
            vec![
                ("session_heads.weight".into(), weight.clone()),
                ("session_heads.bias".into(), bias.clone()),
            ],
            config,
        )?;
        Ok(Self {
            of_sample,
            weight,
            bias,
            opt,
        })
    }

    /// The outputs of the samples `idx` (in `xs`), each through its session's head.
    fn forward(&self, net: &LocNet, xs: &Tensor, idx: &[usize]) -> Result<Tensor> {
        let f = net.features_t(xs)?;
        let k: Vec<u32> = idx.iter().map(|&i| self.of_sample[i]).collect();
        let k = Tensor::from_vec(k, idx.len(), xs.device())?;
        let w = self.weight.as_tensor().index_select(&k, 0)?; // [B, 4, F]
        let b = self.bias.as_tensor().index_select(&k, 0)?; // [B, 4]
        Ok(w.matmul(&f.unsqueeze(2)?)?.squeeze(2)?.add(&b)?)
    }
}

/// The variables of `net` that `prefixes` select (all when empty); a prefix that selects
/// nothing is an error naming the network's layers.
fn trainable(net: &LocNet, prefixes: &[String]) -> Result<Vec<(String, candle_core::Var)>> {
    let vars = net.named_vars();
    if prefixes.is_empty() {
        return Ok(vars);
    }
    for p in prefixes {
        if !vars.iter().any(|(name, _)| name.starts_with(p.as_str())) {
            let mut layers: Vec<&str> = vars
                .iter()
                .filter_map(|(n, _)| n.rsplit_once('.').map(|(l, _)| l))
                .collect();
            layers.dedup();
            return Err(VisionError::Config(format!(
                "train_only: no variable starts with {p:?} (layers: {})",
                layers.join(", ")
            )));
        }
    }
    Ok(vars
        .into_iter()
        .filter(|(name, _)| trains(prefixes, name))
        .collect())
}

/// Whether `train_only` (as [`TrainConfig::train_only`]; empty: every variable) trains the
/// variable `name`.
pub(crate) fn trains(train_only: &[String], name: &str) -> bool {
    train_only.is_empty() || train_only.iter().any(|p| name.starts_with(p.as_str()))
}

/// L1 loss, mean over all elements (PyTorch's `nn.L1Loss()`).
pub fn l1_loss(pred: &Tensor, target: &Tensor) -> candle_core::Result<Tensor> {
    (pred - target)?.abs()?.mean_all()
}

/// Path of the checkpoint that belongs to model file `out`.
pub fn checkpoint_path(out: &Path) -> PathBuf {
    out.with_extension("ckpt.safetensors")
}

/// Trains a network on `train`, validating on `val` after every epoch (an empty `val` skips
/// validation). Writes the model to `out` (the best epoch by validation loss), a checkpoint
/// beside it every epoch (`<out>.ckpt.safetensors`), and at the end `<out>.curve.png` and
/// `<out>.history.json`.
pub fn train(
    config: TrainConfig,
    train: &dyn Samples,
    val: &dyn Samples,
    out: &Path,
    mut hooks: TrainHooks,
) -> Result<TrainReport> {
    if train.is_empty() {
        return Err(VisionError::EmptySet("training"));
    }
    if config.batch_size == 0 || config.epochs == 0 {
        return Err(VisionError::Config(
            "batch_size and epochs must be at least 1".into(),
        ));
    }
    if let Some(v) = &config.view_augment {
        v.validate().map_err(VisionError::Config)?;
    }
    if config.resume.is_some() && config.init.is_some() {
        return Err(VisionError::Config(
            "resume continues a checkpoint and init starts from a model's weights: give one".into(),
        ));
    }
    let device = hooks.device.clone();
    let settings = serde_json::to_string(&TrainConfig {
        resume: None,
        ..config.clone()
    })?;
    let spec = ModelSpec {
        architecture: config.architecture.clone(),
        normalisation: config.normalisation,
        provenance: Provenance {
            dataset: config.dataset.clone(),
            room: config.room.clone(),
            training: settings,
        },
    };
    let lr0 = config.adam.map_or(config.sgd.lr, |a| a.lr);
    let sched = StepLr {
        lr0,
        gamma: config.lr_gamma,
        step_size: config.lr_step_epochs,
        start_epoch: config.lr_start_epoch,
    };
    let ckpt = checkpoint_path(out);

    let (mut net, mut opt, mut history, mut best) = match (&config.resume, &config.init) {
        (Some(path), _) => resume(path, spec, &config, &device)?,
        (None, init) => {
            let net = match init {
                None => LocNet::new(spec, &device, config.seed)?,
                Some(path) => init_from(path, spec, &device)?,
            };
            let opt = Optimiser::new(trainable(&net, &config.train_only)?, &config)?;
            (net, opt, Vec::new(), None)
        }
    };
    net.freeze_untrained(&config.train_only);
    let start_epoch = history.len();
    let mut heads = if config.per_session_heads {
        if config.resume.is_some() {
            return Err(VisionError::Config(
                "per-session heads are not checkpointed: start again rather than resume".into(),
            ));
        }
        Some(SessionHeads::new(&net, train, &config)?)
    } else {
        None
    };
    let val: &dyn Samples = if heads.is_some() { &NoSamples } else { val };

    // With `anneal_to_deadline`, the cosine runs over the time from here to the deadline.
    let timed = match (hooks.deadline, config.schedule) {
        (Some(deadline), LrSchedule::Cosine) if hooks.anneal_to_deadline => {
            let from = Instant::now();
            Some((from, deadline.saturating_duration_since(from)))
        }
        _ => None,
    };
    let total = if timed.is_some() {
        4 * config.epochs
    } else {
        config.epochs
    };
    // The rate of a batch: of the epoch under the step and the epoch cosine, of the time
    // spent under the timed cosine.
    let rate_at = |epoch: usize| match (config.schedule, timed) {
        (LrSchedule::Step, _) => sched.lr(epoch),
        (LrSchedule::Cosine, None) => cosine(lr0, epoch as f64 / (total.max(2) - 1) as f64),
        (LrSchedule::Cosine, Some((from, span))) => cosine(
            lr0,
            from.elapsed().as_secs_f64() / span.as_secs_f64().max(1e-9),
        ),
    };
    // The number of epochs shown: the plan, or under the timed cosine what the time left
    // holds at the last epoch's pace.
    let mut expected = config.epochs;
    let mut epoch = start_epoch;
    while epoch < total {
        let t0 = Instant::now();
        let lr = rate_at(epoch);
        let mut order: Vec<usize> = (0..train.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(
            config.seed,
            epoch as u64,
            u64::MAX,
        )));
        let batches: Vec<&[usize]> = order.chunks(config.batch_size).collect();
        let bar = progress_bar(
            hooks.progress,
            batches.len() as u64,
            format!("epoch {}/{}", epoch + 1, expected),
        );
        let (mut loss_sum, mut seen) = (0f64, 0usize);
        let (hw, norm) = (net.input_hw(), net.spec().normalisation);
        let augment = hooks.augment;
        std::thread::scope(|scope| -> Result<()> {
            // The data pipeline runs one batch ahead on its own thread (its decoding and
            // augmentation fill the gaps of the step); the batches, and so the results, are
            // those of loading them in order.
            let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(Tensor, Tensor)>>(1);
            let (batches, config, device) = (&batches, &config, &device);
            scope.spawn(move || {
                for idx in batches {
                    let batch = load_batch(train, idx, config, epoch, augment).and_then(
                        |(images, targets)| {
                            // On the CPU, stored as the convolutions read it.
                            let xs = if device.is_cpu() {
                                images_to_tensor_nhwc(&images, hw, &norm, device)?
                            } else {
                                images_to_tensor(&images, hw, &norm, device)?
                            };
                            let ys = Tensor::from_vec(targets, (idx.len(), 4), device)?;
                            Ok((xs, ys))
                        },
                    );
                    if tx.send(batch).is_err() {
                        break; // the step stopped (an error)
                    }
                }
            });
            for (bi, batch) in rx.iter().enumerate() {
                let (xs, ys) = batch?;
                let lr = if timed.is_some() { rate_at(epoch) } else { lr };
                opt.set_learning_rate(lr);
                if let Some(h) = heads.as_mut() {
                    let head_lr = h.rate(lr, config.batch_size);
                    h.opt.set_learning_rate(head_lr);
                }
                let n = ys.dim(0)?;
                let pred = match &heads {
                    None => net.forward_t(&xs, true)?,
                    Some(h) => h.forward(&net, &xs, batches[bi])?,
                };
                let loss = l1_loss(&pred, &ys)?;
                let l = loss.to_scalar::<f32>()?;
                if !l.is_finite() {
                    bar.abandon();
                    return Err(VisionError::Diverged {
                        epoch,
                        batch: bi,
                        loss: l,
                    });
                }
                match heads.as_mut() {
                    None => opt.backward_step(&loss)?,
                    Some(h) => {
                        let grads = loss.backward()?;
                        opt.step(&grads)?;
                        h.opt.step(&grads)?;
                    }
                }
                loss_sum += l as f64 * n as f64;
                seen += n;
                let rate = seen as f32 / t0.elapsed().as_secs_f32().max(1e-6);
                bar.set_message(format!(
                    "loss {:.4} | {:.1} img/s | lr {:.2e}",
                    loss_sum / seen as f64,
                    rate,
                    lr
                ));
                bar.inc(1);
            }
            Ok(())
        })?;
        let train_secs = t0.elapsed().as_secs_f32();
        bar.finish_and_clear();
        let (val_loss, val_pos, val_head) = if val.is_empty() {
            (None, None, None)
        } else {
            let preds = predict_all(&net, val, config.batch_size.max(16), false)?;
            let vl = mean_l1(&preds);
            let (pos, head) = summarise_errors(&preds);
            (Some(vl), Some(pos.mean), Some(head.mean))
        };
        let stats = EpochStats {
            epoch,
            lr,
            train_loss: (loss_sum / seen.max(1) as f64) as f32,
            val_loss,
            val_pos_err_m: val_pos,
            val_heading_err_deg: val_head,
            images_per_s: seen as f32 / train_secs.max(1e-6),
            seconds: t0.elapsed().as_secs_f32(),
        };
        if hooks.progress {
            eprintln!("{}", describe(&stats, expected));
        }
        tracing::info!(target: "vision::train", "{}", describe(&stats, expected));
        let score = stats.val_loss.unwrap_or(-(epoch as f32)); // no validation: keep the last
        if best.is_none_or(|(_, b)| score < b) {
            best = Some((epoch, score));
            modelfile::save(&net, out)?;
        }
        history.push(stats.clone());
        save_checkpoint(&net, &opt, &history, best, &ckpt)?;
        if let Some(cb) = hooks.on_epoch.as_mut() {
            cb(&stats);
        }
        if let Some(deadline) = hooks.deadline {
            let left = deadline.saturating_duration_since(Instant::now());
            if timed.is_some() {
                let fit = (left.as_secs_f64() / t0.elapsed().as_secs_f64().max(1e-9)) as usize;
                expected = (epoch + 1 + fit).min(total);
            }
            if epoch + 1 < total && t0.elapsed() > left {
                if hooks.progress {
                    eprintln!("time budget spent: stopping after epoch {}", epoch + 1);
                }
                break;
            }
        }
        epoch += 1;
    }

    let curve_png = out.with_extension("curve.png");
    let history_json = out.with_extension("history.json");
    plot::training_curve(&curve_png, &history)?;
    std::fs::write(&history_json, serde_json::to_string_pretty(&history)?)
        .map_err(|e| VisionError::io(&history_json, e))?;
    Ok(TrainReport {
        best_epoch: best.map_or(0, |b| b.0),
        epochs: history,
        model: out.to_path_buf(),
        checkpoint: ckpt,
        curve_png,
        history_json,
    })
}

/// Cosine annealing from `lr0` at `t = 0` to `lr0 / 100` at `t = 1` (`t` clamped to [0, 1]).
fn cosine(lr0: f64, t: f64) -> f64 {
    let min = lr0 / 100.0;
    min + 0.5 * (lr0 - min) * (1.0 + (std::f64::consts::PI * t.clamp(0.0, 1.0)).cos())
}

fn describe(s: &EpochStats, epochs: usize) -> String {
    let mut line = format!(
        "epoch {}/{}: lr {:.2e}, train L1 {:.4}, {:.1} img/s",
        s.epoch + 1,
        epochs,
        s.lr,
        s.train_loss,
        s.images_per_s
    );
    if let (Some(l), Some(p), Some(h)) = (s.val_loss, s.val_pos_err_m, s.val_heading_err_deg) {
        line += &format!(
            ", val L1 {l:.4}, 2D {:.1} cm, heading {h:.2} deg",
            p * 100.0
        );
    }
    line
}

fn progress_bar(show: bool, len: u64, prefix: String) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    let style = ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} ({eta})")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(prefix);
    bar
}

/// SplitMix-style mixing of (seed, epoch, index) into one seed.
fn mix(seed: u64, a: u64, b: u64) -> u64 {
    let mut z =
        seed ^ a.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ b.wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn load_batch(
    samples: &dyn Samples,
    idx: &[usize],
    config: &TrainConfig,
    epoch: usize,
    augment: Option<&AugmentFn>,
) -> Result<(Vec<RgbImage>, Vec<f32>)> {
    let loaded: Vec<(RgbImage, [f32; 4])> = idx
        .par_iter()
        .map(|&i| {
            let s = samples.get(i)?;
            let (mut img, mut pose) = (s.image, s.pose);
            if config.colour_jitter.is_some() || augment.is_some() || config.view_augment.is_some()
            {
                let mut rng = ChaCha8Rng::seed_from_u64(mix(config.seed, epoch as u64, i as u64));
                if let Some(v) = &config.view_augment {
                    v.apply(&mut img, &mut pose, &mut rng);
                }
                if let Some(j) = &config.colour_jitter {
                    j.apply(&mut img, &mut rng);
                }
                if let Some(f) = augment {
                    f(&mut img, &mut rng);
                }
            }
            Ok((img, pose.to_target()))
        })
        .collect::<Result<_>>()?;
    let targets = loaded.iter().flat_map(|(_, t)| *t).collect();
    Ok((loaded.into_iter().map(|(i, _)| i).collect(), targets))
}

fn save_checkpoint(
    net: &LocNet,
    opt: &Optimiser,
    history: &[EpochStats],
    best: Option<(usize, f32)>,
    path: &Path,
) -> Result<()> {
    let mut meta = HashMap::new();
    meta.insert(
        "checkpoint.history".to_string(),
        serde_json::to_string(history)?,
    );
    meta.insert("checkpoint.best".to_string(), serde_json::to_string(&best)?);
    let bufs = opt
        .buffers()?
        .into_iter()
        .map(|(n, t)| (format!("{OPTIM_PREFIX}{n}"), t))
        .collect();
    modelfile::save_with(net, path, meta, bufs)
}

/// Refuses model file (or checkpoint) `path`, whose spec is `found`, unless it has the
/// architecture and normalisation of `wanted`; `verb` says what was tried ("start", "resume").
fn check_same_network(
    path: &Path,
    found: &ModelSpec,
    wanted: &ModelSpec,
    verb: &str,
) -> Result<()> {
    match found.network_difference(wanted) {
        None => Ok(()),
        Some(what) => Err(VisionError::Config(format!(
            "cannot {verb} from {}: its {what} is not the configuration's ({:?} / {:?} there, \
             {:?} / {:?} asked for)",
            path.display(),
            found.architecture,
            found.normalisation,
            wanted.architecture,
            wanted.normalisation
        ))),
    }
}

/// The network of model file (or checkpoint) `path`, which must be `spec`'s architecture and
/// normalisation, with `spec`'s provenance.
fn init_from(path: &Path, spec: ModelSpec, device: &Device) -> Result<LocNet> {
    let raw = modelfile::read(path)?;
    check_same_network(path, &raw.spec, &spec, "start")?;
    let mut net = modelfile::from_tensors(path, raw.spec, &raw.tensors, device, false)?;
    net.set_provenance(spec.provenance);
    Ok(net)
}

type Resumed = (LocNet, Optimiser, Vec<EpochStats>, Option<(usize, f32)>);

fn resume(path: &Path, spec: ModelSpec, config: &TrainConfig, device: &Device) -> Result<Resumed> {
    let raw = modelfile::read(path)?;
    check_same_network(path, &raw.spec, &spec, "resume")?;
    let history: Vec<EpochStats> = match raw.meta.get("checkpoint.history") {
        Some(h) => serde_json::from_str(h)?,
        None => {
            return Err(VisionError::Config(format!(
                "{} is a model, not a checkpoint",
                path.display()
            )));
        }
    };
    let best: Option<(usize, f32)> = match raw.meta.get("checkpoint.best") {
        Some(b) => serde_json::from_str(b)?,
        None => None,
    };
    let mut net = modelfile::from_tensors(path, raw.spec, &raw.tensors, device, false)?;
    net.set_provenance(spec.provenance);
    let mut opt = Optimiser::new(trainable(&net, &config.train_only)?, config)?;
    for (name, t) in &raw.tensors {
        if let Some(state) = name.strip_prefix(OPTIM_PREFIX) {
            opt.set_buffer(state, t.clone())?;
        }
    }
    Ok((net, opt, history, best))
}

#[cfg(test)]
mod tests {
    use super::cosine;

    #[test]
    fn cosine_anneals_from_the_rate_to_a_hundredth_and_holds_there() {
        let lr0 = 5e-4;
        assert!((cosine(lr0, 0.0) - lr0).abs() < 1e-15);
        assert!((cosine(lr0, 0.5) - (lr0 + lr0 / 100.0) / 2.0).abs() < 1e-15);
        assert!((cosine(lr0, 1.0) - lr0 / 100.0).abs() < 1e-15);
        // Past the deadline (an epoch that ran late) and before the start, clamped.
        assert_eq!(cosine(lr0, 1.7), cosine(lr0, 1.0));
        assert_eq!(cosine(lr0, -0.1), cosine(lr0, 0.0));
        let mut last = f64::INFINITY;
        for i in 0..=100 {
            let lr = cosine(lr0, i as f64 / 100.0);
            assert!(lr <= last, "not decreasing at {i}%");
            last = lr;
        }
    }
}
