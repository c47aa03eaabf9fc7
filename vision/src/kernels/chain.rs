//! A chain of convolutions and max-pools (VGG's feature stack) for training, whose
//! intermediate activations never enter Candle's gradient store.
//!
//! Candle's backward pass starts the gradient of every tensor it sees as `zeros_like` and adds
//! each contribution into it: for VGG-16 at batch 2, about 135 MB of activation gradients
//! zero-filled, added and freed per step, on one thread while the other core waits
//! (BENCHMARKS.md). [`conv_pool_chain_nhwc`] is one Candle op per convolution, as
//! [`super::conv2d_nhwc_oihw`] (each takes its kernel and bias, so each kernel's gradient goes
//! to its variable directly), but the activations between the ops travel through a tape the
//! ops share, not through Candle: every op but the last hands Candle a one-element token
//! instead of its output (the token orders the ops; its gradient is a zero), keeps the output
//! on the tape for the next op, and in the backward pass takes its output's gradient from the
//! tape and leaves its input's gradient there for the op before it. Candle runs the backward
//! passes in reverse order of the forward ones (each op's backward pass needs its token's
//! gradient, which the next op's backward pass produces), and the max-pool after a convolution
//! runs inside that convolution's op.
//!
//! A 3x3, stride-1, padding-1 layer with at least `winograd::MIN_CHANNELS` input channels
//! (all of VGG-16's but the first) is computed by Winograd F(2x2, 3x3) (the `winograd`
//! module): its forward pass, its input gradient (the convolution of its output gradient with
//! the flipped kernel) and, from `winograd::WEIGHT_GRAD_MIN_CHANNELS` channels on, its kernel
//! gradient; 2.25x fewer multiplies, numbers within 1e-5 of the direct path's scale (tested).
//! Every other layer's forward numbers are those of the chain of [`super::conv2d_nhwc`] and
//! [`super::max_pool2x2_nhwc`] (the same functions compute them), and so are its kernel and
//! bias gradients, with one exception that changes their rounding: the input gradient of a
//! stride-1 layer with at most [`DX_AS_CONV_MAX_COUT`] output channels is the convolution of
//! its output gradient with the flipped kernel ([`backward_stride1`]), one long product per
//! tile instead of a short one and a col2im scatter.

use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor, bail};

use super::oihw::{pack_oihw, unpack_to_oihw};
use rayon::prelude::*;

use super::{
    ConvBwd, ConvSpec, Geom, View, contiguous, conv_forward, conv2d_nhwc_oihw, device_is_cpu,
    ensure_f32, f32_slice, geom, im2col, mask_relu_grad, matmul, max_pool2x2, max_pool2x2_grad,
    max_pool2x2_nhwc, winograd, with_scratch,
};

/// One convolution of [`conv_pool_chain_nhwc`], optionally followed by a 2x2 max-pool.
#[derive(Debug, Clone, Copy)]
pub struct ChainConv<'a> {
    /// Kernel, `[Cout, Cin, K, K]` (PyTorch's layout).
    pub w: &'a Tensor,
    /// Bias, `[Cout]`.
    pub b: &'a Tensor,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both axes, both sides).
    pub pad: usize,
    /// A 2x2 max-pool with stride 2 (floor) on the convolution's output.
    pub pool: bool,
}

/// `x -> conv_0 -> [pool] -> ReLU -> conv_1 -> [pool] -> ReLU -> ... -> conv_n -> [pool]` on
/// NHWC activations: every convolution but the first gets its input through a ReLU (which
/// commutes with the max-pool), the last output does not.
///
/// `x` is `[B, H, W, Cin]` (any strides). Returns the last output, `[B, Ho, Wo, Cout]`,
/// contiguous: the numbers of the chain of [`super::conv2d_nhwc_oihw`] and
/// [`super::max_pool2x2_nhwc`], bit for bit where no layer is computed by Winograd and within
/// 1e-5 of the output's scale where some are (see the module docs; both tested).
/// Differentiable in `x` and every kernel and bias, the gradients those of that chain up to
/// rounding (tested within 1e-5 relative, 1e-4 with Winograd layers). On a non-CPU device it
/// is that chain. The ops keep every layer's output (and each pooled layer's map before the
/// pool) until their backward pass or until the graph is dropped, about what Candle would keep
/// for the chain.
pub fn conv_pool_chain_nhwc(x: &Tensor, layers: &[ChainConv]) -> candle_core::Result<Tensor> {
    if !device_is_cpu(x) || layers.is_empty() {
        let mut y = x.clone();
        for (i, l) in layers.iter().enumerate() {
            let spec = ConvSpec {
                stride: l.stride,
                pad: l.pad,
                relu_input: i > 0,
            };
            y = conv2d_nhwc_oihw(&y, l.w, l.b, spec)?;
            if l.pool {
                y = max_pool2x2_nhwc(&y)?;
            }
        }
        return Ok(y);
    }
    ensure_f32(x)?;
    let (b, mut h, mut w, mut cin) = x.dims4()?;
    let mut stages = Vec::with_capacity(layers.len());
    for (i, l) in layers.iter().enumerate() {
        let (cout, wcin, k, k2) = l.w.dims4()?;
        if k != k2 || wcin != cin || l.b.dims1()? != cout {
            bail!(
                "conv_pool_chain_nhwc: layer {i}: input with {cin} channels, w {:?}, b {:?} do not fit",
                l.w.dims(),
                l.b.dims()
            );
        }
        ensure_f32(l.w)?;
        ensure_f32(l.b)?;
        let g = geom(&[b, h, w, cin], k, l.stride, l.pad);
        if !g.kernel_fits() {
            bail!("conv_pool_chain_nhwc: layer {i}: input {h}x{w} is smaller than the kernel {k}");
        }
        stages.push(Stage {
            g,
            cout,
            pool: l.pool,
            index: i,
            last: i + 1 == layers.len(),
        });
        (h, w, cin) = if l.pool {
            (g.ho / 2, g.wo / 2, cout)
        } else {
            (g.ho, g.wo, cout)
        };
    }
    let tape = Arc::new(Mutex::new(Tape {
        outs: vec![None; layers.len()],
        pre_pool: vec![None; layers.len()],
        grads: vec![None; layers.len()],
    }));
    let mut y = x.clone();
    for (s, l) in stages.into_iter().zip(layers) {
        y = y.apply_op3(
            &l.w.contiguous()?,
            &l.b.contiguous()?,
            StageOp {
                stage: s,
                tape: tape.clone(),
                packed: Mutex::new(None),
            },
        )?;
    }
    Ok(y)
}

/// Most output channels of a layer whose input gradient [`backward_stride1`] computes. The
/// products of the usual way (`gy * W^T`, then col2im) are `Cout` long: for VGG-16's 64 and
/// 128 channels the convolution was faster (batch 2, 224x224 64 -> 64: 262 -> 222 ms per
/// backward pass, 112x112 128 -> 128: 211 -> 201 ms), for 256 and 512 it was slower (190 ->
/// 194, 205 -> 218 ms; BENCHMARKS.md).
const DX_AS_CONV_MAX_COUT: usize = 128;

/// What the ops of one chain share.
struct Tape {
    /// Output of each layer (pooled where it pools) but the last: the next layer's input,
    /// contiguous NHWC.
    outs: Vec<Option<Arc<Vec<f32>>>>,
    /// Each pooling layer's convolution output, for the pool's backward pass.
    pre_pool: Vec<Option<Arc<Vec<f32>>>>,
    /// Gradient of the loss with respect to `outs[i]`, left by layer `i + 1`'s backward pass.
    grads: Vec<Option<Vec<f32>>>,
}

#[derive(Debug, Clone, Copy)]
struct Stage {
    /// The convolution (its input is the previous layer's output).
    g: Geom,
    cout: usize,
    pool: bool,
    index: usize,
    last: bool,
}

impl Stage {
    /// Dimensions of the convolution's output.
    fn conv_dims(&self) -> [usize; 4] {
        [self.g.b, self.g.ho, self.g.wo, self.cout]
    }

    /// Dimensions of the layer's output.
    fn out_dims(&self) -> [usize; 4] {
        let [b, h, w, c] = self.conv_dims();
        if self.pool {
            [b, h / 2, w / 2, c]
        } else {
            [b, h, w, c]
        }
    }

    /// The contiguous NHWC view of the layer's input.
    fn dense_view(&self) -> View {
        View::dense(&self.g)
    }

    /// Whether [`backward_stride1`] computes the input gradient: stride 1, padding below the
    /// kernel, and at most [`DX_AS_CONV_MAX_COUT`] output channels or a transposed
    /// convolution that Winograd computes (`winograd::fits`: 3x3, padding 1, enough channels).
    fn dx_as_convolution(&self) -> bool {
        self.g.stride == 1
            && self.g.pad < self.g.k
            && (self.cout <= DX_AS_CONV_MAX_COUT || winograd::fits(&self.transposed()))
    }

    /// The geometry of the input gradient as a convolution of the output gradient (stride 1):
    /// input `[B, Ho, Wo, Cout]`, output `[B, H, W, Cin]`, padding `K - 1 - pad`.
    fn transposed(&self) -> Geom {
        let g = &self.g;
        Geom {
            b: g.b,
            h: g.ho,
            w: g.wo,
            cin: self.cout,
            ho: g.h,
            wo: g.w,
            k: g.k,
            stride: 1,
            pad: (g.k - 1).saturating_sub(g.pad),
        }
    }

    fn conv_bwd(&self, need_gx: bool) -> ConvBwd {
        ConvBwd {
            k: self.g.k,
            stride: self.g.stride,
            pad: self.g.pad,
            relu_input: self.index > 0,
            need_gx,
        }
    }
}

fn lock(tape: &Mutex<Tape>) -> MutexGuard<'_, Tape> {
    tape.lock().unwrap_or_else(|e| e.into_inner())
}

/// One layer: (input, or the previous layer's token; w `[Cout,Cin,K,K]`; b) -> the output
/// (last layer) or a token.
struct StageOp {
    stage: Stage,
    tape: Arc<Mutex<Tape>>,
    /// The kernel as `[K, K, Cin, Cout]`, packed by the forward pass for the backward pass.
    packed: Mutex<Option<Arc<Vec<f32>>>>,
}

/// The one-element stand-in that the ops hand Candle for an output kept on the tape.
fn token() -> (CpuStorage, Shape) {
    (CpuStorage::F32(vec![0.0]), Shape::from(1))
}

impl CustomOp3 for StageOp {
    fn name(&self) -> &'static str {
        "blimp-conv-pool-chain"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let st = &self.stage;
        let w = contiguous(s2, l2, "conv chain w")?;
        let bias = contiguous(s3, l3, "conv chain b")?;
        let packed = pack_oihw(w, st.cout, st.g.cin, st.g.k * st.g.k);
        let forward = |x: &[f32], v: View, relu: bool| {
            winograd::try_forward(x, v, &st.g, relu, &packed, bias)
                .unwrap_or_else(|| conv_forward(x, v, &st.g, relu, &packed, bias))
        };
        let y = if st.index == 0 {
            forward(f32_slice(s1, "conv chain x")?, View::of(l1)?, false)
        } else {
            let Some(input) = lock(&self.tape).outs[st.index - 1].clone() else {
                bail!("conv chain: layer {} ran before its input", st.index);
            };
            forward(&input, st.dense_view(), true)
        };
        *self.packed.lock().unwrap_or_else(|e| e.into_inner()) = Some(Arc::new(packed));
        let out = if st.pool {
            let p = max_pool2x2(&y, st.conv_dims());
            lock(&self.tape).pre_pool[st.index] = Some(Arc::new(y));
            p
        } else {
            y
        };
        if st.last {
            return Ok((CpuStorage::F32(out), Shape::from(&st.out_dims())));
        }
        lock(&self.tape).outs[st.index] = Some(Arc::new(out));
        Ok(token())
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let st = &self.stage;
        let Some(packed) = self
            .packed
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
        else {
            bail!("conv chain: backward pass without a forward pass");
        };
        // The first layer's input is the chain's input (a gradient only if it is tracked);
        // every other layer's input gradient goes onto the tape.
        let need_gx = st.index > 0 || x.track_op();
        let flat = x.apply_op3_no_bwd(
            w,
            &grad.contiguous()?,
            &StageBwd {
                stage: *st,
                tape: self.tape.clone(),
                packed,
                need_gx,
            },
        )?;
        let (k, cin, cout) = (st.g.k, st.g.cin, st.cout);
        let nw = k * k * cin * cout;
        let (gx, off) = if st.index == 0 && need_gx {
            let nx = x.elem_count();
            (Some(flat.narrow(0, 0, nx)?.reshape(x.shape())?), nx)
        } else if st.index > 0 {
            (Some(x.zeros_like()?), 0) // the token's gradient
        } else {
            (None, 0)
        };
        let gw = flat.narrow(0, off, nw)?.reshape((cout, cin, k, k))?;
        let gb = flat.narrow(0, off + nw, cout)?;
        Ok((gx, Some(gw), Some(gb)))
    }
}

/// Backward pass of one layer: (input or token, w, output gradient or the token's) ->
/// `[gx (first layer, if wanted) | gw ([Cout,Cin,K,K]) | gb]`; a later layer's input gradient
/// goes onto the tape.
struct StageBwd {
    stage: Stage,
    tape: Arc<Mutex<Tape>>,
    packed: Arc<Vec<f32>>,
    need_gx: bool,
}

impl CustomOp3 for StageBwd {
    fn name(&self) -> &'static str {
        "blimp-conv-pool-chain-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let st = &self.stage;
        let (g_out, pre_pool, input) = {
            let mut t = lock(&self.tape);
            let g_out = if st.last {
                None
            } else {
                match t.grads[st.index].take() {
                    Some(g) => Some(g),
                    None => bail!("conv chain: layer {} has no output gradient", st.index),
                }
            };
            // What only this backward pass needs is dropped from the tape with it.
            let pre_pool = t.pre_pool[st.index].take();
            let input = if st.index > 0 {
                t.outs[st.index - 1].take()
            } else {
                None
            };
            (g_out, pre_pool, input)
        };
        let g_out = match &g_out {
            Some(g) => g.as_slice(),
            None => {
                if l3.dims() != st.out_dims() {
                    bail!("conv chain backward: grad {:?} does not fit", l3.dims());
                }
                contiguous(s3, l3, "conv chain grad")?
            }
        };
        let pooled;
        let gy = match (st.pool, &pre_pool) {
            (false, _) => g_out,
            (true, Some(y)) => {
                pooled = max_pool2x2_grad(y, st.conv_dims(), g_out);
                &pooled
            }
            (true, None) => bail!(
                "conv chain: layer {} lost its map before the pool",
                st.index
            ),
        };
        let (x, v) = match &input {
            None => (f32_slice(s1, "conv chain x")?, View::of(l1)?),
            Some(input) => (input.as_slice(), st.dense_view()),
        };
        let mut out = if self.need_gx && st.dx_as_convolution() {
            let w = contiguous(s2, l2, "conv chain w")?;
            let flipped = flip_oihw(w, st.cout, st.g.cin, st.g.k);
            backward_stride1(st, x, v, &self.packed, &flipped, gy)
        } else {
            st.conv_bwd(self.need_gx)
                .run(x, v, &self.packed, gy, &st.g, st.cout)
        };
        let g = &st.g;
        let nx = if self.need_gx {
            g.b * g.h * g.w * g.cin
        } else {
            0
        };
        let tail = out.split_off(nx);
        let nw = g.kkc() * st.cout;
        let mut params = vec![0f32; tail.len()];
        unpack_to_oihw(&tail[..nw], st.cout, g.cin, g.k * g.k, &mut params[..nw]);
        params[nw..].copy_from_slice(&tail[nw..]);
        let res = if st.index > 0 {
            lock(&self.tape).grads[st.index - 1] = Some(out);
            params
        } else if self.need_gx {
            out.extend_from_slice(&params);
            out
        } else {
            params
        };
        let n = res.len();
        Ok((CpuStorage::F32(res), Shape::from(n)))
    }
}

/// `[Cout, Cin, K, K]` -> `[K, K, Cout, Cin]` with the taps reversed (`(ky, kx)` to
/// `(K-1-ky, K-1-kx)`): the kernel of the input gradient as a convolution of the output
/// gradient ([`backward_stride1`]).
fn flip_oihw(w: &[f32], cout: usize, cin: usize, k: usize) -> Vec<f32> {
    let kk = k * k;
    let mut out = vec![0f32; w.len()];
    if out.is_empty() {
        return out;
    }
    const BLOCK: usize = 16;
    // Task j writes rows (tap, co) for co in block j and every tap: one slice per tap.
    let mut tasks: Vec<Vec<&mut [f32]>> = (0..cout.div_ceil(BLOCK)).map(|_| Vec::new()).collect();
    for tap in out.chunks_exact_mut(cout * cin) {
        for (j, s) in tap.chunks_mut(BLOCK * cin).enumerate() {
            tasks[j].push(s);
        }
    }
    tasks.into_par_iter().enumerate().for_each(|(j, mut taps)| {
        let nco = taps[0].len() / cin;
        for c in 0..nco {
            let src = &w[(j * BLOCK + c) * cin * kk..][..cin * kk];
            for (ci, s) in src.chunks_exact(kk).enumerate() {
                for (t, &v) in s.iter().enumerate() {
                    taps[kk - 1 - t][c * cin + ci] = v;
                }
            }
        }
    });
    out
}

/// The backward pass of a stride-1 convolution (padding below `K`), whose input gradient is
/// itself a convolution: `gx = conv(gy, flipped)` with padding `K - 1 - pad`, straight into
/// `gx`, instead of `gy * W^T` into a `K*K*Cin`-wide buffer that col2im then scatters and adds:
/// by Winograd where the transposed convolution fits it, else one product per tile of input
/// pixels (`K*K*Cout` long). `wp` is the kernel as `[K, K, Cin, Cout]`, `flipped` from
/// [`flip_oihw`]. The weight and bias gradients are `winograd::weight_grad`'s where that fits,
/// else [`ConvBwd::run`]'s. Returns `[gx | gw (packed) | gb]` as `ConvBwd::run` does.
fn backward_stride1(
    st: &Stage,
    x: &[f32],
    v: View,
    wp: &[f32],
    flipped: &[f32],
    gy: &[f32],
) -> Vec<f32> {
    let (g, cout) = (&st.g, st.cout);
    let params = if winograd::weight_grad_fits(g, cout) && v.is_dense(g) {
        winograd::weight_grad(
            &x[v.off..][..g.b * g.h * g.w * g.cin],
            g,
            st.index > 0,
            gy,
            cout,
        )
    } else {
        st.conv_bwd(false).run(x, v, wp, gy, g, cout)
    };
    let gt = st.transposed();
    let vt = View::dense(&gt);
    let (hwc, kkc, tile) = (g.h * g.w * g.cin, gt.kkc(), gt.tile());
    let mut out = vec![0f32; g.b * hwc + params.len()];
    let (gx, rest) = out.split_at_mut(g.b * hwc);
    rest.copy_from_slice(&params);
    if winograd::fits(&gt) {
        let u = winograd::transform_kernel(flipped, cout, g.cin);
        winograd::conv3x3(gy, &gt, false, &u, None, g.cin, gx);
        if st.index > 0 {
            gx.par_chunks_mut(hwc.max(1))
                .enumerate()
                .for_each(|(bi, gxb)| mask_relu_grad(x, v, g, bi, gxb));
        }
        return out;
    }
    gx.par_chunks_mut(hwc.max(1))
        .enumerate()
        .for_each(|(bi, gxb)| {
            gxb.par_chunks_mut(tile * g.cin)
                .enumerate()
                .for_each(|(t, ot)| {
                    let np = ot.len() / g.cin;
                    with_scratch(np * kkc, |col| {
                        im2col(gy, vt, &gt, bi, t * tile, np, false, col);
                        matmul(
                            np, g.cin, kkc, ot, g.cin, false, col, kkc, 1, flipped, g.cin, 1,
                        );
                    });
                });
            if st.index > 0 {
                mask_relu_grad(x, v, g, bi, gxb);
            }
        });
    out
}
