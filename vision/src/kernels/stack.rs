//! A chain of convolutions as one custom op, for training.
//!
//! Candle's backward pass adds every gradient it receives into its gradient store, and the
//! store starts each entry as `zeros_like` of the tensor: for every activation between two
//! layers that is an allocation, a zero fill and an add, three single-threaded passes over an
//! activation-sized buffer. For the `compact` network at 224x224, batch 16, those passes alone
//! measured about 22 ms on this 2-core machine, against about 55 ms for the whole backward
//! pass of a training step (BENCHMARKS.md). [`conv_stack_nhwc`] runs the
//! whole chain `conv -> ReLU -> conv -> ... -> conv` as one op: the activations between layers
//! stay inside it (kept for the backward pass), and the backward pass walks the layers in
//! reverse handing each input gradient straight to the layer below. The gradient store then
//! sees only the input, the parameters and the output. The kernels come in PyTorch's
//! `[Cout, Cin, K, K]`, as the model's variables hold them, and the op packs them itself (as
//! [`super::conv2d_nhwc_oihw`] does, and for the same reason: a permuted copy of every kernel
//! per step in the graph would be a strided single-threaded copy forward, and two more entries
//! per kernel in the gradient store backward, each a zero fill and an add).

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor, bail};

use super::oihw::{pack_oihw, unpack_to_oihw};
use super::{
    ConvBwd, ConvSpec, Geom, View, contiguous, conv_forward, conv2d_nhwc_oihw, device_is_cpu,
    ensure_f32, f32_slice, gather_nhwc, geom,
};

/// One convolution of [`conv_stack_nhwc`]: kernel `w` `[Cout, Cin, K, K]` (PyTorch's layout),
/// bias `b` `[Cout]`.
#[derive(Debug, Clone, Copy)]
pub struct StackConv<'a> {
    /// Kernel, `[Cout, Cin, K, K]`.
    pub w: &'a Tensor,
    /// Bias, `[Cout]`.
    pub b: &'a Tensor,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both axes, both sides).
    pub pad: usize,
}

/// `conv_n(relu(... conv_1(relu(conv_0(x)))))` on NHWC activations: the input of every layer
/// but the first goes through a ReLU, the output of the last does not.
///
/// `x` is `[B, H, W, Cin]` (any strides). Returns `[B, Ho, Wo, Cout]` of the last layer,
/// contiguous. Same numbers as chaining [`super::conv2d_nhwc`] (tested), differentiable in `x`
/// and every kernel and bias. When nothing needs a gradient, on a non-CPU device, or for a
/// single layer, it is exactly that chain (as [`conv2d_nhwc_oihw`]); otherwise one op that
/// keeps the intermediate activations (about one activation-sized buffer per layer) and the
/// packed kernels until the graph is dropped.
pub fn conv_stack_nhwc(x: &Tensor, convs: &[StackConv]) -> candle_core::Result<Tensor> {
    let tracked = x.track_op() || convs.iter().any(|c| c.w.track_op() || c.b.track_op());
    if !tracked || convs.len() < 2 || !device_is_cpu(x) {
        let mut y = x.clone();
        for (i, c) in convs.iter().enumerate() {
            let spec = ConvSpec {
                stride: c.stride,
                pad: c.pad,
                relu_input: i > 0,
            };
            y = conv2d_nhwc_oihw(&y, c.w, c.b, spec)?;
        }
        return Ok(y);
    }
    ensure_f32(x)?;
    let (b, mut h, mut w, mut cin) = x.dims4()?;
    let mut layers = Vec::with_capacity(convs.len());
    let mut parts = Vec::with_capacity(2 * convs.len());
    let mut offset = 0;
    for (i, c) in convs.iter().enumerate() {
        let (cout, wcin, k, k2) = c.w.dims4()?;
        if k != k2 || wcin != cin || c.b.dims1()? != cout {
            bail!(
                "conv_stack_nhwc: layer {i}: input with {cin} channels, w {:?}, b {:?} do not fit",
                c.w.dims(),
                c.b.dims()
            );
        }
        let g = geom(&[b, h, w, cin], k, c.stride, c.pad);
        if !g.kernel_fits() {
            bail!("conv_stack_nhwc: layer {i}: input {h}x{w} is smaller than the kernel {k}");
        }
        ensure_f32(c.w)?;
        ensure_f32(c.b)?;
        layers.push(StackLayer { g, cout, offset });
        offset += g.kkc() * cout + cout;
        parts.push(c.w.flatten_all()?);
        parts.push(c.b.clone());
        (h, w, cin) = (g.ho, g.wo, cout);
    }
    let params = Tensor::cat(&parts, 0)?;
    x.apply_op2(
        &params,
        ConvStack {
            layers: Arc::new(layers),
            saved: Mutex::new(None),
        },
    )
}

#[derive(Debug, Clone, Copy)]
struct StackLayer {
    g: Geom,
    cout: usize,
    /// Start of this layer's `[w | b]` in the parameters (the same in their packed copy).
    offset: usize,
}

impl StackLayer {
    /// This layer's kernel and bias in `params` (or their packed copy).
    fn weights<'a>(&self, params: &'a [f32]) -> (&'a [f32], &'a [f32]) {
        let nw = self.g.kkc() * self.cout;
        params[self.offset..self.offset + nw + self.cout].split_at(nw)
    }

    fn view(&self) -> View {
        View::dense(&self.g)
    }
}

/// Forward op: (x, parameters: every layer's kernel `[Cout, Cin, K, K]` flattened, then its
/// bias) -> output of the last layer.
struct ConvStack {
    layers: Arc<Vec<StackLayer>>,
    /// What the forward pass keeps for the backward pass.
    saved: Mutex<Option<Arc<Saved>>>,
}

impl ConvStack {
    /// `params` with every kernel packed as `[K, K, Cin, Cout]` (on rayon's threads).
    fn pack(&self, params: &[f32]) -> Vec<f32> {
        let mut packed = Vec::with_capacity(params.len());
        for l in self.layers.iter() {
            let (w, b) = l.weights(params);
            packed.extend(pack_oihw(w, l.cout, l.g.cin, l.g.k * l.g.k));
            packed.extend_from_slice(b);
        }
        packed
    }
}

/// What [`ConvStack`]'s forward pass keeps for the backward pass.
struct Saved {
    /// The parameters with every kernel packed as `[K, K, Cin, Cout]` (the layout the
    /// products read), the biases as they are.
    packed: Vec<f32>,
    /// Inputs of layers 1.. (outputs of layers ..n-1).
    acts: Vec<Vec<f32>>,
    /// The op's input as contiguous NHWC, where it came as a strided view (an NCHW tensor
    /// seen as NHWC): gathered once, so that im2col copies pixel runs in both passes.
    input: Option<Vec<f32>>,
}

impl CustomOp2 for ConvStack {
    fn name(&self) -> &'static str {
        "blimp-conv-stack-nhwc"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, "conv stack x")?;
        let params = contiguous(s2, l2, "conv stack parameters")?;
        let packed = self.pack(params);
        let params = &packed[..];
        let mut acts: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        let (v0, g0) = (View::of(l1)?, self.layers[0].g);
        let input = (!v0.is_dense(&g0)).then(|| {
            let mut buf = vec![0f32; g0.b * g0.h * g0.w * g0.cin];
            gather_nhwc(x, v0, [g0.b, g0.h, g0.w, g0.cin], &mut buf);
            buf
        });
        for (i, l) in self.layers.iter().enumerate() {
            let (wm, bias) = l.weights(params);
            let y = match (acts.last(), &input) {
                (None, None) => conv_forward(x, v0, &l.g, false, wm, bias),
                (None, Some(xin)) => conv_forward(xin, l.view(), &l.g, false, wm, bias),
                (Some(prev), _) => conv_forward(prev, l.view(), &l.g, i > 0, wm, bias),
            };
            acts.push(y);
        }
        let out = acts.pop().unwrap_or_default();
        let last = self.layers[self.layers.len() - 1];
        *self.saved.lock().unwrap_or_else(|e| e.into_inner()) = Some(Arc::new(Saved {
            packed,
            acts,
            input,
        }));
        Ok((
            CpuStorage::F32(out),
            Shape::from((last.g.b, last.g.ho, last.g.wo, last.cout)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let Some(saved) = self.saved.lock().unwrap_or_else(|e| e.into_inner()).clone() else {
            bail!("conv stack: backward pass without a forward pass");
        };
        let need_gx = x.track_op();
        let flat = x.apply_op3_no_bwd(
            params,
            &grad.contiguous()?,
            &ConvStackBwd {
                layers: self.layers.clone(),
                saved,
                need_gx,
            },
        )?;
        let nx = if need_gx { x.elem_count() } else { 0 };
        let gx = if need_gx {
            Some(flat.narrow(0, 0, nx)?.reshape(x.shape())?)
        } else {
            None
        };
        let gp = flat.narrow(0, nx, params.elem_count())?;
        Ok((gx, Some(gp)))
    }
}

/// Backward op: (x, packed parameters, output gradient) -> `[gx (if need_gx) | g params]`.
struct ConvStackBwd {
    layers: Arc<Vec<StackLayer>>,
    saved: Arc<Saved>,
    need_gx: bool,
}

impl CustomOp3 for ConvStackBwd {
    fn name(&self) -> &'static str {
        "blimp-conv-stack-nhwc-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        _s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, "conv stack x")?;
        // The products read the forward pass's packed copy of the parameters.
        let params = &self.saved.packed[..];
        if l2.shape().elem_count() != params.len() {
            bail!("conv stack backward: parameters of another size than the forward pass's");
        }
        let gy = contiguous(s3, l3, "conv stack grad")?;
        let last = self.layers[self.layers.len() - 1];
        if l3.dims() != [last.g.b, last.g.ho, last.g.wo, last.cout] {
            bail!(
                "conv stack backward: grad {:?} does not fit the output",
                l3.dims()
            );
        }
        let mut gparams = vec![0f32; params.len()];
        let mut g_out: Option<Vec<f32>> = None;
        for (i, l) in self.layers.iter().enumerate().rev() {
            let (wm, _) = l.weights(params);
            let need = i > 0 || self.need_gx;
            let bwd = ConvBwd {
                k: l.g.k,
                stride: l.g.stride,
                pad: l.g.pad,
                relu_input: i > 0,
                need_gx: need,
            };
            let gy_i = g_out.as_deref().unwrap_or(gy);
            let mut r = match (i, &self.saved.input) {
                (0, None) => bwd.run(x, View::of(l1)?, wm, gy_i, &l.g, l.cout),
                (0, Some(xin)) => bwd.run(xin, l.view(), wm, gy_i, &l.g, l.cout),
                _ => bwd.run(&self.saved.acts[i - 1], l.view(), wm, gy_i, &l.g, l.cout),
            };
            let nx = if need {
                l.g.b * l.g.h * l.g.w * l.g.cin
            } else {
                0
            };
            // The kernel gradient back in the variable's layout, then the bias gradient.
            let nw = l.g.kkc() * l.cout;
            let (gw, gb) = r[nx..].split_at(nw);
            let (dw, db) = gparams[l.offset..l.offset + nw + l.cout].split_at_mut(nw);
            unpack_to_oihw(gw, l.cout, l.g.cin, l.g.k * l.g.k, dw);
            db.copy_from_slice(gb);
            r.truncate(nx);
            g_out = Some(r);
        }
        let out = match (self.need_gx, g_out) {
            (true, Some(mut gx)) => {
                gx.extend_from_slice(&gparams);
                gx
            }
            _ => gparams,
        };
        let n = out.len();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }
}
