//! Timing helpers for `blimp bench cnn`: inference and training-step timings on random inputs.
//!
//! Threads: both the custom ops and Candle use rayon's global pool, sized by
//! `RAYON_NUM_THREADS` (default: the number of logical CPUs). Report it with every number.

use std::time::Instant;

use candle_core::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::models::LocNet;
use crate::optim::{SgdMomentum, SgdParams};
use crate::train::l1_loss;

/// Inference timing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InferenceTiming {
    /// Images per forward pass.
    pub batch: usize,
    /// Timed passes.
    pub iters: usize,
    /// rayon threads.
    pub threads: usize,
    /// Median time of one forward pass, ms.
    pub median_ms: f64,
    /// Fastest pass, ms.
    pub min_ms: f64,
    /// Mean, ms.
    pub mean_ms: f64,
    /// Images per second at the median (for batch 1: the frame rate in Hz).
    pub images_per_s: f64,
}

/// Training-step timing (forward + L1 loss + backward + SGD-momentum update).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainStepTiming {
    /// Batch size.
    pub batch: usize,
    /// Timed steps.
    pub iters: usize,
    /// rayon threads.
    pub threads: usize,
    /// Median forward (+ loss) time, ms.
    pub forward_ms: f64,
    /// Median backward time, ms.
    pub backward_ms: f64,
    /// Median optimiser update time, ms.
    pub update_ms: f64,
    /// Median whole step, ms.
    pub step_ms: f64,
    /// Images per second at the median step.
    pub images_per_s: f64,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() { 0.0 } else { v[v.len() / 2] }
}

fn random_input(net: &LocNet, batch: usize, seed: u64) -> Result<Tensor> {
    let [h, w] = net.input_hw();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data: Vec<f32> = (0..batch * 3 * h * w)
        .map(|_| rng.gen_range(-2.0..2.0))
        .collect();
    Ok(Tensor::from_vec(data, (batch, 3, h, w), net.device())?)
}

/// Times `iters` forward passes of `batch` random images after `warmup` untimed ones.
pub fn bench_inference(
    net: &LocNet,
    batch: usize,
    warmup: usize,
    iters: usize,
) -> Result<InferenceTiming> {
    let xs = random_input(net, batch, 1)?;
    for _ in 0..warmup {
        net.infer(&xs)?.to_vec2::<f32>()?;
    }
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let t0 = Instant::now();
        net.infer(&xs)?.to_vec2::<f32>()?; // to_vec2 synchronises non-CPU devices
        t.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let mean_ms = t.iter().sum::<f64>() / t.len() as f64;
    let min_ms = t.iter().copied().fold(f64::MAX, f64::min);
    let median_ms = median(&mut t);
    Ok(InferenceTiming {
        batch,
        iters: t.len(),
        threads: rayon::current_num_threads(),
        median_ms,
        min_ms,
        mean_ms,
        images_per_s: batch as f64 * 1e3 / median_ms.max(1e-9),
    })
}

/// Times `iters` training steps (batch `batch`, random images and targets, L1 loss, SGD with
/// momentum 0.9) after `warmup` untimed ones. Updates `net`'s weights.
pub fn bench_train_step(
    net: &LocNet,
    batch: usize,
    warmup: usize,
    iters: usize,
) -> Result<TrainStepTiming> {
    let xs = random_input(net, batch, 2)?;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let ys: Vec<f32> = (0..batch * 4).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let ys = Tensor::from_vec(ys, (batch, 4), net.device())?;
    let mut opt = SgdMomentum::new(
        net.named_vars(),
        SgdParams {
            lr: 1e-4,
            ..Default::default()
        },
    )?;
    let (mut f, mut b, mut u, mut s) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for i in 0..warmup + iters.max(1) {
        let t0 = Instant::now();
        let loss = l1_loss(&net.forward_t(&xs, true)?, &ys)?;
        loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let grads = loss.backward()?;
        let t2 = Instant::now();
        opt.step(&grads)?;
        if let Some((_, v)) = net.named_vars().first() {
            v.as_tensor().sum_all()?.to_scalar::<f32>()?; // synchronise
        }
        let t3 = Instant::now();
        if i >= warmup {
            f.push((t1 - t0).as_secs_f64() * 1e3);
            b.push((t2 - t1).as_secs_f64() * 1e3);
            u.push((t3 - t2).as_secs_f64() * 1e3);
            s.push((t3 - t0).as_secs_f64() * 1e3);
        }
    }
    let step_ms = median(&mut s);
    Ok(TrainStepTiming {
        batch,
        iters: s.len(),
        threads: rayon::current_num_threads(),
        forward_ms: median(&mut f),
        backward_ms: median(&mut b),
        update_ms: median(&mut u),
        step_ms,
        images_per_s: batch as f64 * 1e3 / step_ms.max(1e-9),
    })
}
