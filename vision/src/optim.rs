//! SGD with momentum (PyTorch's `torch.optim.SGD` semantics) and a step learning-rate schedule.
//!
//! Candle's own `SGD` has no momentum. This one follows PyTorch exactly:
//!
//! ```text
//! g  = grad + weight_decay * p
//! b  = g                                  (first step)
//! b  = momentum * b + (1 - dampening) * g (later steps)
//! g  = g + momentum * b  if nesterov, else  g = b
//! p  = p - lr * g
//! ```

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{Result, VisionError};

/// Hyper-parameters of [`SgdMomentum`]; defaults are the paper's (momentum 0.9).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SgdParams {
    /// Learning rate.
    pub lr: f64,
    /// Momentum factor (0 = plain SGD).
    pub momentum: f64,
    /// Dampening for momentum.
    pub dampening: f64,
    /// L2 penalty.
    pub weight_decay: f64,
    /// Nesterov momentum (needs momentum > 0 and dampening = 0, as in PyTorch).
    pub nesterov: bool,
}

impl Default for SgdParams {
    fn default() -> Self {
        Self {
            lr: 0.01,
            momentum: 0.9,
            dampening: 0.0,
            weight_decay: 0.0,
            nesterov: false,
        }
    }
}

/// SGD with momentum over named variables.
pub struct SgdMomentum {
    vars: Vec<(String, Var)>,
    bufs: Vec<Option<Tensor>>,
    params: SgdParams,
}

impl SgdMomentum {
    /// Optimises `vars` (names are used to save and restore the momentum buffers).
    pub fn new(vars: Vec<(String, Var)>, params: SgdParams) -> Result<Self> {
        if params.nesterov && (params.momentum <= 0.0 || params.dampening != 0.0) {
            return Err(VisionError::Config(
                "nesterov momentum requires a momentum and zero dampening".into(),
            ));
        }
        if !(params.lr >= 0.0 && params.momentum >= 0.0 && params.weight_decay >= 0.0) {
            return Err(VisionError::Config(format!(
                "invalid SGD parameters {params:?}"
            )));
        }
        let bufs = vec![None; vars.len()];
        Ok(Self { vars, bufs, params })
    }

    /// Current learning rate.
    pub fn learning_rate(&self) -> f64 {
        self.params.lr
    }

    /// Sets the learning rate (for schedules).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// One update from the gradients in `grads`. Variables without a gradient are skipped
    /// (their momentum buffer is left as it is, as in PyTorch).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        let p = self.params;
        for ((_, var), buf) in self.vars.iter().zip(self.bufs.iter_mut()) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            if let Some((v, b)) = fused_update_cpu(p, var.as_tensor(), g, buf.as_ref()) {
                var.set(&Tensor::from_vec(v, var.shape(), var.device())?)?;
                if p.momentum != 0.0 {
                    *buf = Some(Tensor::from_vec(b, var.shape(), var.device())?);
                }
                continue;
            }
            let mut d = if p.weight_decay != 0.0 {
                (g + (var.as_tensor() * p.weight_decay)?)?
            } else {
                g.clone()
            };
            if p.momentum != 0.0 {
                let b = match buf.take() {
                    None => d.copy()?,
                    Some(b) => ((b * p.momentum)? + (&d * (1.0 - p.dampening))?)?,
                };
                d = if p.nesterov {
                    (d + (&b * p.momentum)?)?
                } else {
                    b.clone()
                };
                *buf = Some(b);
            }
            var.set(&(var.as_tensor() - (d * p.lr)?)?)?;
        }
        Ok(())
    }

    /// `loss.backward()` then [`step`](Self::step).
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// The momentum buffers that exist, by variable name (for checkpoints).
    pub fn buffers(&self) -> Vec<(String, Tensor)> {
        self.vars
            .iter()
            .zip(&self.bufs)
            .filter_map(|((n, _), b)| b.as_ref().map(|b| (n.clone(), b.clone())))
            .collect()
    }

    /// Restores a momentum buffer saved by [`buffers`](Self::buffers).
    pub fn set_buffer(&mut self, name: &str, t: Tensor) -> Result<()> {
        let Some(i) = self.vars.iter().position(|(n, _)| n == name) else {
            return Err(VisionError::Config(format!(
                "momentum buffer for unknown variable `{name}`"
            )));
        };
        if t.dims() != self.vars[i].1.dims() {
            return Err(VisionError::Config(format!(
                "momentum buffer `{name}` has shape {:?}, the variable {:?}",
                t.dims(),
                self.vars[i].1.dims()
            )));
        }
        self.bufs[i] = Some(t.to_device(self.vars[i].1.device())?);
        Ok(())
    }
}

/// PyTorch's `StepLR`: `lr(epoch) = lr0 * gamma ^ floor((epoch - start_epoch) / step_size)`,
/// stepped once per epoch, and `lr0` before `start_epoch`. The paper steps every epoch
/// (`step_size = 1`) from epoch 0; a later `start_epoch` is a warm restart of a resumed run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepLr {
    /// Initial learning rate.
    pub lr0: f64,
    /// Multiplier applied every `step_size` epochs.
    pub gamma: f64,
    /// Epochs between steps (>= 1).
    pub step_size: usize,
    /// Epoch (0-based) whose rate is `lr0`; steps are counted from it.
    #[serde(default)]
    pub start_epoch: usize,
}

impl StepLr {
    /// Learning rate for `epoch` (0-based).
    pub fn lr(&self, epoch: usize) -> f64 {
        let steps = epoch.saturating_sub(self.start_epoch) / self.step_size.max(1);
        self.lr0 * self.gamma.powi(steps as i32)
    }
}

/// The update of [`SgdMomentum::step`] for one variable in one multi-threaded pass over plain
/// slices (contiguous f32 CPU tensors; `None` otherwise, and the caller uses Candle's ops):
/// `(new value, new momentum buffer)`, the buffer empty without momentum. The same f32
/// operations in the same order as the Candle expression (`x * s` is Candle's `affine`,
/// `x * s + 0`), so the same numbers; it saves a dozen tensor passes (and Candle's thread
/// hand-offs) per variable and step.
fn fused_update_cpu(
    p: SgdParams,
    var: &Tensor,
    g: &Tensor,
    buf: Option<&Tensor>,
) -> Option<(Vec<f32>, Vec<f32>)> {
    use rayon::prelude::*;
    if !var.device().is_cpu() || var.dtype() != candle_core::DType::F32 {
        return None;
    }
    let g = g.contiguous().ok()?;
    let mut ts = vec![var, &g];
    ts.extend(buf);
    let (wd, mu, damp, lr) = (
        p.weight_decay as f32,
        p.momentum as f32,
        (1.0 - p.dampening) as f32,
        p.lr as f32,
    );
    let affine = |x: f32, s: f32| x * s + 0.0;
    crate::kernels::with_cpu_f32(&ts, |s| {
        let (v, g) = (s[0], s[1]);
        let b = s.get(2).copied();
        if g.len() != v.len() || b.is_some_and(|b| b.len() != v.len()) {
            return None;
        }
        let n = v.len();
        let mut new_v = vec![0f32; n];
        let mut new_b = vec![0f32; if p.momentum != 0.0 { n } else { 0 }];
        const CHUNK: usize = 1 << 14;
        let one = |i0: usize, nv: &mut [f32], nb: &mut [f32]| {
            for j in 0..nv.len() {
                let i = i0 + j;
                let mut d = if wd != 0.0 {
                    g[i] + affine(v[i], wd)
                } else {
                    g[i]
                };
                if p.momentum != 0.0 {
                    let bb = match b {
                        None => d,
                        Some(b) => affine(b[i], mu) + affine(d, damp),
                    };
                    d = if p.nesterov { d + affine(bb, mu) } else { bb };
                    nb[j] = bb;
                }
                nv[j] = v[i] - affine(d, lr);
            }
        };
        if p.momentum != 0.0 {
            new_v
                .par_chunks_mut(CHUNK)
                .zip(new_b.par_chunks_mut(CHUNK))
                .enumerate()
                .for_each(|(c, (nv, nb))| one(c * CHUNK, nv, nb));
        } else {
            new_v
                .par_chunks_mut(CHUNK)
                .enumerate()
                .for_each(|(c, nv)| one(c * CHUNK, nv, &mut []));
        }
        Some((new_v, new_b))
    })
    .ok()
    .flatten()
}
