//! SGD with momentum (PyTorch's `torch.optim.SGD` semantics), Adam (`torch.optim.AdamW`'s) and
//! a step learning-rate schedule.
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
            if update_in_place_cpu(p, var.as_tensor(), g, buf)? {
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

    /// The momentum buffers that exist, by variable name (for checkpoints). The tensors are
    /// the optimiser's own, which later steps update in place: save (or copy) them before the
    /// next step.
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
        // A copy: the steps update the buffer in place, and `t` is the caller's.
        self.bufs[i] = Some(t.to_device(self.vars[i].1.device())?.copy()?);
        Ok(())
    }
}

/// Hyper-parameters of [`Adam`]; defaults are PyTorch's (`betas = (0.9, 0.999)`,
/// `eps = 1e-8`), without weight decay.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamParams {
    /// Learning rate.
    pub lr: f64,
    /// Decay of the mean of the gradients, in [0, 1).
    pub beta1: f64,
    /// Decay of the mean of their squares, in [0, 1).
    pub beta2: f64,
    /// Added to the root of the second moment, > 0.
    pub eps: f64,
    /// Decoupled weight decay (AdamW): `p -= lr * weight_decay * p` each step.
    pub weight_decay: f64,
}

impl Default for AdamParams {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Adam over named variables, as PyTorch's `AdamW` (Adam itself with `weight_decay = 0`):
///
/// ```text
/// t = t + 1
/// p = p - lr * weight_decay * p
/// m = beta1 * m + (1 - beta1) * g
/// v = beta2 * v + (1 - beta2) * g^2
/// p = p - lr * (m / (1 - beta1^t)) / (sqrt(v / (1 - beta2^t)) + eps)
/// ```
pub struct Adam {
    vars: Vec<(String, Var)>,
    /// First and second moments, per variable, once it has had a gradient.
    moments: Vec<Option<(Tensor, Tensor)>>,
    /// Steps taken per variable (PyTorch counts them per parameter).
    steps: Vec<u64>,
    params: AdamParams,
}

impl Adam {
    /// Optimises `vars` (names are used to save and restore the moments).
    pub fn new(vars: Vec<(String, Var)>, params: AdamParams) -> Result<Self> {
        let p = params;
        if !(p.lr >= 0.0
            && (0.0..1.0).contains(&p.beta1)
            && (0.0..1.0).contains(&p.beta2)
            && p.eps > 0.0
            && p.weight_decay >= 0.0)
        {
            return Err(VisionError::Config(format!(
                "invalid Adam parameters {params:?}"
            )));
        }
        let n = vars.len();
        Ok(Self {
            vars,
            moments: vec![None; n],
            steps: vec![0; n],
            params,
        })
    }

    /// Sets the learning rate (for schedules).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// One update from the gradients in `grads`; variables without a gradient are skipped.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        let p = self.params;
        for (((_, var), moments), t) in self
            .vars
            .iter()
            .zip(self.moments.iter_mut())
            .zip(self.steps.iter_mut())
        {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            *t += 1;
            let (m, v) = match moments.take() {
                None => (g.zeros_like()?, g.zeros_like()?),
                Some(mv) => mv,
            };
            let c1 = 1.0 - p.beta1.powf(*t as f64);
            let c2 = 1.0 - p.beta2.powf(*t as f64);
            if adam_in_place_cpu(p, (c1, c2), var.as_tensor(), g, &m, &v)? {
                *moments = Some((m, v));
                continue;
            }
            let m = ((m * p.beta1)? + (g * (1.0 - p.beta1))?)?;
            let v = ((v * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let update = ((&m * (1.0 / c1))? / ((&v * (1.0 / c2))?.sqrt()? + p.eps)?)?;
            let mut x = var.as_tensor().clone();
            if p.weight_decay != 0.0 {
                x = (&x * (1.0 - p.lr * p.weight_decay))?;
            }
            var.set(&(x - (update * p.lr)?)?)?;
            *moments = Some((m, v));
        }
        Ok(())
    }

    /// `loss.backward()` then [`step`](Self::step).
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// The state for a checkpoint: `m.NAME`, `v.NAME` and `step.NAME` (a one-element f64
    /// tensor) for every variable that has had a gradient. The moments are the optimiser's
    /// own, which later steps update in place: save (or copy) them before the next step.
    pub fn buffers(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (((n, var), mv), &t) in self.vars.iter().zip(&self.moments).zip(&self.steps) {
            if let Some((m, v)) = mv {
                out.push((format!("m.{n}"), m.clone()));
                out.push((format!("v.{n}"), v.clone()));
                out.push((format!("step.{n}"), Tensor::new(&[t as f64], var.device())?));
            }
        }
        Ok(out)
    }

    /// Restores one tensor saved by [`buffers`](Self::buffers) (`m.NAME`, `v.NAME`,
    /// `step.NAME`); a variable's state counts once all three are in.
    pub fn set_buffer(&mut self, name: &str, t: Tensor) -> Result<()> {
        let (kind, var_name) = name.split_once('.').ok_or_else(|| {
            VisionError::Config(format!("Adam state `{name}` is not m.*, v.* or step.*"))
        })?;
        let Some(i) = self.vars.iter().position(|(n, _)| n == var_name) else {
            return Err(VisionError::Config(format!(
                "Adam state for unknown variable `{var_name}`"
            )));
        };
        let var = &self.vars[i].1;
        let shape_ok = |t: &Tensor| t.dims() == var.dims();
        match kind {
            "step" => {
                let v = t
                    .flatten_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_vec1::<f64>()?;
                match v.as_slice() {
                    [s] if *s >= 0.0 && s.fract() == 0.0 => self.steps[i] = *s as u64,
                    _ => {
                        return Err(VisionError::Config(format!(
                            "Adam state `{name}` is not a step count"
                        )));
                    }
                }
            }
            "m" | "v" if shape_ok(&t) => {
                let t = t.to_device(var.device())?.copy()?;
                let (m, v) = match self.moments[i].take() {
                    Some(mv) => mv,
                    None => (var.as_tensor().zeros_like()?, var.as_tensor().zeros_like()?),
                };
                self.moments[i] = Some(if kind == "m" { (t, v) } else { (m, t) });
            }
            "m" | "v" => {
                return Err(VisionError::Config(format!(
                    "Adam state `{name}` has shape {:?}, the variable {:?}",
                    t.dims(),
                    var.dims()
                )));
            }
            _ => {
                return Err(VisionError::Config(format!(
                    "Adam state `{name}` is not m.*, v.* or step.*"
                )));
            }
        }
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

/// The update of [`SgdMomentum::step`] for one variable, in place, on contiguous f32 CPU
/// tensors (`Ok(false)`, nothing done, otherwise: the caller uses Candle's ops): the momentum
/// buffer in one multi-threaded pass, then the variable in another. The same f32 operations
/// in the same order as the Candle expression (`x * s` is Candle's `affine`, `x * s + 0`), so
/// the same numbers; it saves a dozen tensor passes, their allocations and Candle's thread
/// hand-offs per variable and step.
fn update_in_place_cpu(
    p: SgdParams,
    var: &Tensor,
    g: &Tensor,
    buf: &mut Option<Tensor>,
) -> Result<bool> {
    let cpu_f32 = |t: &Tensor| {
        t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && t.is_contiguous()
    };
    if !cpu_f32(var) || g.dims() != var.dims() || buf.as_ref().is_some_and(|b| !cpu_f32(b)) {
        return Ok(false);
    }
    let g = g.contiguous()?;
    if p.momentum != 0.0 {
        match buf {
            Some(b) => b.inplace_op3(&g, var, &Pass::Buffer(p))?,
            None => {
                // First step: the buffer is `d`.
                let b = var.copy()?;
                b.inplace_op3(&g, var, &Pass::FirstBuffer(p))?;
                *buf = Some(b);
            }
        }
    }
    let b = buf.as_ref().filter(|_| p.momentum != 0.0).unwrap_or(&g);
    var.inplace_op3(&g, b, &Pass::Value(p))?;
    Ok(true)
}

/// Elements per task of the update passes.
const CHUNK: usize = 1 << 14;

/// One pass of [`update_in_place_cpu`], an in-place op with two sources. With
/// `d = g + weight_decay * v` (`g` without weight decay):
enum Pass {
    /// On the new momentum buffer, sources `g`, `v`: `b = d`.
    FirstBuffer(SgdParams),
    /// On the momentum buffer, sources `g`, `v`: `b = momentum * b + (1 - dampening) * d`.
    Buffer(SgdParams),
    /// On the variable, sources `g`, `b` (`b` is `g` without momentum): `v = v - lr * u`, where
    /// `u = d + momentum * b` with Nesterov momentum, `b` with plain momentum, `d` without.
    Value(SgdParams),
}

/// `x * s + 0`: Candle's `affine`, which `tensor * f64` is.
#[inline]
fn affine(x: f32, s: f32) -> f32 {
    x * s + 0.0
}

/// Contiguous f32 data of a CPU operand of an in-place op.
fn operand<'a>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (candle_core::CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("optimiser update: expected contiguous f32 operands"),
    }
}

impl candle_core::InplaceOp3 for Pass {
    fn name(&self) -> &'static str {
        "blimp-sgd-momentum"
    }

    fn cpu_fwd(
        &self,
        dst: &mut candle_core::CpuStorage,
        dst_l: &candle_core::Layout,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        use rayon::prelude::*;
        let (dst, g, other) = operands(dst, dst_l, (s1, l1), (s2, l2))?;
        let (Pass::FirstBuffer(p) | Pass::Buffer(p) | Pass::Value(p)) = *self;
        let (wd, mu, damp, lr) = (
            p.weight_decay as f32,
            p.momentum as f32,
            (1.0 - p.dampening) as f32,
            p.lr as f32,
        );
        let d = |g: f32, v: f32| if wd != 0.0 { g + affine(v, wd) } else { g };
        let one = |x: &mut f32, g: f32, o: f32| match self {
            // `x` is the buffer and `o` the variable.
            Pass::FirstBuffer(_) => *x = d(g, o),
            Pass::Buffer(_) => *x = affine(*x, mu) + affine(d(g, o), damp),
            // `x` is the variable and `o` the buffer.
            Pass::Value(_) => {
                let u = if p.momentum == 0.0 {
                    d(g, *x)
                } else if p.nesterov {
                    d(g, *x) + affine(o, mu)
                } else {
                    o
                };
                *x -= affine(u, lr);
            }
        };
        dst.par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK).zip(other.par_chunks(CHUNK)))
            .for_each(|(x, (g, o))| {
                for ((x, &g), &o) in x.iter_mut().zip(g).zip(o) {
                    one(x, g, o);
                }
            });
        Ok(())
    }
}

/// The update of [`Adam::step`] for one variable, in place, on contiguous f32 CPU tensors
/// (`Ok(false)`, nothing done, otherwise: the caller uses Candle's ops): the two moments in
/// one multi-threaded pass each, then the variable in a third. `(c1, c2)` are the bias
/// corrections `1 - beta^t`. The same f32 operations in the same order as the Candle
/// expression, so the same numbers (tested); it saves about a dozen tensor passes and their
/// allocations per variable and step.
fn adam_in_place_cpu(
    p: AdamParams,
    (c1, c2): (f64, f64),
    var: &Tensor,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
) -> Result<bool> {
    let cpu_f32 = |t: &Tensor| {
        t.device().is_cpu()
            && t.dtype() == candle_core::DType::F32
            && t.is_contiguous()
            && t.dims() == var.dims()
    };
    if ![var, g, m, v].into_iter().all(cpu_f32) {
        return Ok(false);
    }
    m.inplace_op2(g, &Moment((1.0 - p.beta1) as f32, p.beta1 as f32, false))?;
    v.inplace_op2(g, &Moment((1.0 - p.beta2) as f32, p.beta2 as f32, true))?;
    var.inplace_op3(
        m,
        v,
        &AdamValue {
            lr: p.lr as f32,
            decay: (p.weight_decay != 0.0).then_some((1.0 - p.lr * p.weight_decay) as f32),
            c1_inv: (1.0 / c1) as f32,
            c2_inv: (1.0 / c2) as f32,
            eps: p.eps as f32,
        },
    )?;
    Ok(true)
}

/// On a moment, source `g`: `m = beta * m + (1 - beta) * g` (`g^2` for the second moment).
/// Fields: `1 - beta`, `beta`, whether `g` is squared.
struct Moment(f32, f32, bool);

impl candle_core::InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "blimp-adam-moment"
    }

    fn cpu_fwd(
        &self,
        dst: &mut candle_core::CpuStorage,
        dst_l: &candle_core::Layout,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        use rayon::prelude::*;
        let g = operand(s, l)?;
        let dst = destination(dst, dst_l, g.len())?;
        let Moment(one_less, beta, square) = *self;
        // The branches outside the loops, so that these vectorise.
        dst.par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK))
            .for_each(|(m, g)| {
                if square {
                    for (m, &g) in m.iter_mut().zip(g) {
                        *m = affine(*m, beta) + affine(g * g, one_less);
                    }
                } else {
                    for (m, &g) in m.iter_mut().zip(g) {
                        *m = affine(*m, beta) + affine(g, one_less);
                    }
                }
            });
        Ok(())
    }
}

/// On the variable, sources `m`, `v`: `x = x * decay` (with weight decay), then
/// `x = x - lr * (m * c1_inv) / (sqrt(v * c2_inv) + eps)`.
struct AdamValue {
    lr: f32,
    decay: Option<f32>,
    c1_inv: f32,
    c2_inv: f32,
    eps: f32,
}

impl candle_core::InplaceOp3 for AdamValue {
    fn name(&self) -> &'static str {
        "blimp-adam-value"
    }

    fn cpu_fwd(
        &self,
        dst: &mut candle_core::CpuStorage,
        dst_l: &candle_core::Layout,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        use rayon::prelude::*;
        let (dst, m, v) = operands(dst, dst_l, (s1, l1), (s2, l2))?;
        dst.par_chunks_mut(CHUNK)
            .zip(m.par_chunks(CHUNK).zip(v.par_chunks(CHUNK)))
            .for_each(|(x, (m, v))| {
                // `sqrt(..) + eps` is Candle's affine with a factor of 1.
                let update = |m: f32, v: f32| {
                    affine(m, self.c1_inv) / (affine(v, self.c2_inv).sqrt() * 1.0 + self.eps)
                };
                // The branch outside the loops, so that these vectorise.
                match self.decay {
                    Some(d) => {
                        for ((x, &m), &v) in x.iter_mut().zip(m).zip(v) {
                            *x = affine(*x, d) - affine(update(m, v), self.lr);
                        }
                    }
                    None => {
                        for ((x, &m), &v) in x.iter_mut().zip(m).zip(v) {
                            *x -= affine(update(m, v), self.lr);
                        }
                    }
                }
            });
        Ok(())
    }
}

/// The contiguous f32 data of an in-place op with two sources, checked to be of one length.
fn operands<'a>(
    dst: &'a mut candle_core::CpuStorage,
    dst_l: &candle_core::Layout,
    (s1, l1): (&'a candle_core::CpuStorage, &candle_core::Layout),
    (s2, l2): (&'a candle_core::CpuStorage, &candle_core::Layout),
) -> candle_core::Result<(&'a mut [f32], &'a [f32], &'a [f32])> {
    let (a, b) = (operand(s1, l1)?, operand(s2, l2)?);
    if a.len() != b.len() {
        candle_core::bail!("optimiser update: operands of different sizes");
    }
    Ok((destination(dst, dst_l, a.len())?, a, b))
}

/// The contiguous f32 data of an in-place op's destination, checked to be `len` long.
fn destination<'a>(
    dst: &'a mut candle_core::CpuStorage,
    l: &candle_core::Layout,
    len: usize,
) -> candle_core::Result<&'a mut [f32]> {
    let (candle_core::CpuStorage::F32(dv), Some((lo, hi))) = (dst, l.contiguous_offsets()) else {
        candle_core::bail!("optimiser update: expected a contiguous f32 destination");
    };
    if hi - lo != len {
        candle_core::bail!("optimiser update: operands of different sizes");
    }
    Ok(&mut dv[lo..hi])
}
