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
