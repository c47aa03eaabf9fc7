//! Fast CPU convolution and pooling as Candle custom ops (NHWC, im2col/col2im + `gemm`).
//!
//! Stock Candle 0.11 computes a convolution's input gradient with a scalar loop
//! (`conv_transpose2d`), which makes a training step 8-11x slower than PyTorch on two cores
//! (see `shared/reference/cnn-and-dynamics.md` §0, §7). These ops keep activations in NHWC,
//! so that an output tile of a convolution is exactly one matrix product:
//!
//! * forward: `out[p, co] = sum_r col[p, r] * W[r, co] + b[co]`, where `col` is the im2col of
//!   the input (row `p` = output pixel, column `r = (ky, kx, ci)`) and `W` is the kernel in
//!   `[K, K, Cin, Cout]` layout; the bias is the gemm's initial value;
//! * backward, one op per layer: for each tile, `dcol = g * W^T` and col2im scatter it into the
//!   input gradient, and `dW += col^T * g`, `db += sum g` into per-thread accumulators.
//!
//! The ReLU is fused on the *input* side ([`ConvSpec::relu_input`]: the op computes
//! `conv(relu(x))`): im2col clamps while it copies, and the backward pass masks the input
//! gradient with `x > 0` from the op's own input, so neither direction needs an extra pass over
//! the activations or the op's output. A network `conv -> ReLU -> conv -> ReLU` is written
//! `conv(x) -> conv(relu_input) -> ... -> relu` (and `relu(maxpool(y)) = maxpool(relu(y))`).
//!
//! Work is split with rayon over (image, tile of output pixels) in the forward pass and over
//! images in the backward pass; each tile is one single-threaded `gemm` call (the crate Candle
//! itself uses, with AVX2/AVX-512 kernels).
//!
//! For training, [`conv_stack_nhwc`] runs a whole chain `conv -> ReLU -> ... -> conv` as one
//! op, so that Candle's gradient store never sees the activations between the layers (it would
//! zero-fill and add every one of them; see the `stack` module); it takes the kernels in
//! PyTorch's layout and packs them itself. [`conv_pool_chain_nhwc`]
//! (VGG-16's feature stack) does the same for convolutions and max-pools with one op per
//! convolution, each taking its kernel in PyTorch's layout ([`conv2d_nhwc_oihw`]), so that
//! the kernels need neither a permuted copy nor a concatenation per step (see the `chain`
//! module).
//!
//! VGG-16's 3x3, stride-1 layers (in [`conv_pool_chain_nhwc`] and VGG-16's inference chain,
//! not in the shipped or compact networks, whose numbers stay those of the direct path) are
//! computed by Winograd F(2x2, 3x3): 2.25x fewer multiplies, within 1e-5 of the direct path's
//! numbers (see the `winograd` module).
//!
//! The input of [`conv2d_nhwc`] may be any strided view (for example an NCHW tensor viewed as
//! NHWC with `permute((0, 2, 3, 1))`); im2col reads it through its strides, so the first layer
//! needs no layout copy. Outputs are contiguous NHWC.
//!
//! On a non-CPU device (the `cuda` feature) the same functions fall back to Candle's own
//! `conv2d` / `max_pool2d`, so models are device-agnostic.
//!
//! Known limitations (intentional): f32 only, square kernels, no dilation or groups; max-pool
//! is 2x2 with stride 2 (VGG's) only. Gradients of gradients are not supported.

#![allow(unsafe_code)] // `gemm::gemm` is an unsafe fn over raw pointers; see `matmul`.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Device, Layout, Shape, Tensor, bail,
};
use rayon::prelude::*;
use std::cell::RefCell;

mod chain;
mod infer;
mod oihw;
mod stack;
mod winograd;
pub use chain::{ChainConv, conv_pool_chain_nhwc};
pub(crate) use infer::{InferConv, InferLayer, conv_chain_relu, linear};
pub use oihw::conv2d_nhwc_oihw;
pub use stack::{StackConv, conv_stack_nhwc};
pub(crate) use winograd::{fits_layer as winograd_fits, transform_kernel as winograd_kernel};

/// Target size (in f32s) of one im2col tile buffer: about 1 MB, so a tile and its slice of the
/// kernel stay in L2.
const TILE_FLOATS: usize = 1 << 18;

/// Fewest output pixels of a forward tile. Deep layers (`K * K * Cin` = 4608 for VGG's 512
/// channels) would otherwise get tiles of 56 pixels, and each tile's product re-packs the
/// whole kernel for them.
const MIN_TILE_PIXELS: usize = 256;

/// Fewest output pixels of a backward tile: every tile adds its weight gradient (`K * K * Cin
/// x Cout`, 9.4 MB for VGG's 512 channels) into the accumulator, so deep layers want few,
/// long tiles.
const MIN_BWD_TILE_PIXELS: usize = 1024;

/// Largest output map (pixels per image) whose backward pass runs over the whole batch at once
/// (`ConvBwd::run_batched`): 8x8.
const BATCHED_BWD_MAX_PIXELS: usize = 64;

/// Largest im2col of a whole batch (f32s) for that path: 16 MB.
const BATCHED_BWD_MAX_FLOATS: usize = 1 << 22;

/// Convolution settings for [`conv2d_nhwc`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both axes, both sides).
    pub pad: usize,
    /// Apply ReLU to the *input* first: the op computes `conv(relu(x))` (fused into im2col;
    /// the backward pass masks the input gradient with `x > 0`).
    pub relu_input: bool,
}

/// Output size of a convolution along one axis.
pub fn conv_out_size(input: usize, k: usize, stride: usize, pad: usize) -> usize {
    (input + 2 * pad).saturating_sub(k) / stride + 1
}

#[derive(Debug, Clone, Copy)]
struct Geom {
    b: usize,
    h: usize,
    w: usize,
    cin: usize,
    ho: usize,
    wo: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

impl Geom {
    fn kkc(&self) -> usize {
        self.k * self.k * self.cin
    }
    fn pixels(&self) -> usize {
        self.ho * self.wo
    }
    /// Output pixels per forward tile: an im2col of about [`TILE_FLOATS`], at least
    /// [`MIN_TILE_PIXELS`] (the whole map where it is smaller).
    fn tile(&self) -> usize {
        self.tile_of_at_least(MIN_TILE_PIXELS)
    }
    /// Output pixels per backward tile: as [`Geom::tile`], but at least
    /// [`MIN_BWD_TILE_PIXELS`].
    fn bwd_tile(&self) -> usize {
        self.tile_of_at_least(MIN_BWD_TILE_PIXELS)
    }
    /// An im2col of about [`TILE_FLOATS`], at least `min_pixels` rows, at most the whole map.
    fn tile_of_at_least(&self, min_pixels: usize) -> usize {
        (TILE_FLOATS / self.kkc().max(1))
            .max(min_pixels)
            .min(self.pixels().max(1))
    }
    /// The padded input is at least as large as the kernel.
    fn kernel_fits(&self) -> bool {
        self.h + 2 * self.pad >= self.k && self.w + 2 * self.pad >= self.k
    }
}

/// A 4-D strided view `[B, H, W, C]` over a slice.
#[derive(Debug, Clone, Copy)]
pub(crate) struct View {
    pub(crate) off: usize,
    pub(crate) sb: usize,
    pub(crate) sh: usize,
    pub(crate) sw: usize,
    pub(crate) sc: usize,
}

impl View {
    /// The contiguous NHWC layout of `g`'s input.
    fn dense(g: &Geom) -> Self {
        Self {
            off: 0,
            sb: g.h * g.w * g.cin,
            sh: g.w * g.cin,
            sw: g.cin,
            sc: 1,
        }
    }

    /// Whether this is the contiguous NHWC layout of `g`'s input.
    fn is_dense(&self, g: &Geom) -> bool {
        self.sc == 1 && self.sw == g.cin && self.sh == g.w * g.cin && self.sb == g.h * g.w * g.cin
    }

    fn of(l: &Layout) -> candle_core::Result<Self> {
        let s = l.stride();
        if s.len() != 4 {
            bail!("expected a 4-D tensor, got shape {:?}", l.dims());
        }
        Ok(Self {
            off: l.start_offset(),
            sb: s[0],
            sh: s[1],
            sw: s[2],
            sc: s[3],
        })
    }
}

/// Copies view `v` of `x` (`dims` `[B, H, W, C]`) into contiguous NHWC `out`.
pub(crate) fn gather_nhwc(x: &[f32], v: View, dims: [usize; 4], out: &mut [f32]) {
    let [_, h, w, c] = dims;
    if h * w * c == 0 {
        return;
    }
    for (bi, ob) in out.chunks_exact_mut(h * w * c).enumerate() {
        for (yy, orow) in ob.chunks_exact_mut(w * c).enumerate() {
            let row = v.off + bi * v.sb + yy * v.sh;
            for ch in 0..c {
                let src = row + ch * v.sc;
                for (xx, o) in orow.iter_mut().skip(ch).step_by(c).enumerate() {
                    *o = x[src + xx * v.sw];
                }
            }
        }
    }
}

fn f32_slice<'a>(s: &'a CpuStorage, what: &str) -> candle_core::Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v.as_slice()),
        _ => bail!("{what}: only f32 tensors are supported"),
    }
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let v = f32_slice(s, what)?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{what}: expected a contiguous tensor"),
    }
}

thread_local! {
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` with a thread-local scratch buffer of at least `n` floats (contents unspecified).
fn with_scratch<R>(n: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|cell| {
        let mut buf = cell.borrow_mut();
        if buf.len() < n {
            buf.resize(n, 0.0);
        }
        f(&mut buf[..n])
    })
}

/// `dst[m x n] = (accumulate ? dst : 0) + lhs[m x k] * rhs[k x n]`, single-threaded.
/// Matrices are given as (slice, row stride, column stride).
#[allow(clippy::too_many_arguments)] // BLAS-style: the dimensions and strides are the arguments
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    rhs_cs: usize,
) {
    matmul_with(
        m, n, k, dst, dst_rs, accumulate, lhs, lhs_rs, lhs_cs, rhs, rhs_rs, rhs_cs, false,
    );
}

/// [`matmul`], split across rayon's threads by `gemm` itself when `parallel` (and the product
/// is large enough for `gemm` to bother).
#[allow(clippy::too_many_arguments)] // BLAS-style: the dimensions and strides are the arguments
fn matmul_with(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    rhs_cs: usize,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    // Bounds: every element the kernel may touch is inside the slices.
    assert!(dst.len() >= (m - 1) * dst_rs + n, "matmul: dst too small");
    if k > 0 {
        assert!(
            lhs.len() > (m - 1) * lhs_rs + (k - 1) * lhs_cs,
            "matmul: lhs too small"
        );
        assert!(
            rhs.len() > (k - 1) * rhs_rs + (n - 1) * rhs_cs,
            "matmul: rhs too small"
        );
    }
    // SAFETY: the asserts above keep every accessed element inside the three slices; `dst`
    // is borrowed mutably and does not alias `lhs`/`rhs` (distinct borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            if parallel && rayon::current_num_threads() > 1 {
                gemm::Parallelism::Rayon(rayon::current_num_threads())
            } else {
                gemm::Parallelism::None
            },
        )
    }
}

/// im2col of output pixels `p0 .. p0 + np` of image `b` into `col` (`np` rows of `kkc`).
#[allow(clippy::too_many_arguments)] // the pixel range and the layer geometry are the arguments
fn im2col(
    x: &[f32],
    v: View,
    g: &Geom,
    b: usize,
    p0: usize,
    np: usize,
    relu: bool,
    col: &mut [f32],
) {
    let (k, cin) = (g.k, g.cin);
    let kc = k * cin;
    let dense = v.sc == 1 && v.sw == cin;
    for (i, row) in col[..np * g.kkc()].chunks_exact_mut(g.kkc()).enumerate() {
        let p = p0 + i;
        let (oy, ox) = (p / g.wo, p % g.wo);
        let iy0 = (oy * g.stride) as isize - g.pad as isize;
        let ix0 = (ox * g.stride) as isize - g.pad as isize;
        let kx_lo = (-ix0).clamp(0, k as isize) as usize;
        let kx_hi = (g.w as isize - ix0).clamp(0, k as isize) as usize;
        for ky in 0..k {
            let seg = &mut row[ky * kc..(ky + 1) * kc];
            let iy = iy0 + ky as isize;
            if iy < 0 || iy >= g.h as isize || kx_lo >= kx_hi {
                seg.fill(0.0);
                continue;
            }
            seg[..kx_lo * cin].fill(0.0);
            seg[kx_hi * cin..].fill(0.0);
            let base =
                v.off + b * v.sb + iy as usize * v.sh + (ix0 + kx_lo as isize) as usize * v.sw;
            let dst = &mut seg[kx_lo * cin..kx_hi * cin];
            if dense {
                let src = &x[base..base + dst.len()];
                if relu {
                    for (d, s) in dst.iter_mut().zip(src) {
                        *d = s.max(0.0);
                    }
                } else {
                    dst.copy_from_slice(src);
                }
            } else {
                for (kx, px) in dst.chunks_exact_mut(cin).enumerate() {
                    let src = base + kx * v.sw;
                    for (c, d) in px.iter_mut().enumerate() {
                        let val = x[src + c * v.sc];
                        *d = if relu { val.max(0.0) } else { val };
                    }
                }
            }
        }
    }
}

/// col2im: adds `dcol` (rows = output pixels `p0 ..`) into one contiguous `[H, W, Cin]` image.
fn col2im_add(dcol: &[f32], g: &Geom, p0: usize, np: usize, gx: &mut [f32]) {
    let (k, cin) = (g.k, g.cin);
    let kc = k * cin;
    for (i, row) in dcol[..np * g.kkc()].chunks_exact(g.kkc()).enumerate() {
        let p = p0 + i;
        let (oy, ox) = (p / g.wo, p % g.wo);
        let iy0 = (oy * g.stride) as isize - g.pad as isize;
        let ix0 = (ox * g.stride) as isize - g.pad as isize;
        let kx_lo = (-ix0).clamp(0, k as isize) as usize;
        let kx_hi = (g.w as isize - ix0).clamp(0, k as isize) as usize;
        if kx_lo >= kx_hi {
            continue;
        }
        for ky in 0..k {
            let iy = iy0 + ky as isize;
            if iy < 0 || iy >= g.h as isize {
                continue;
            }
            let base = (iy as usize * g.w + (ix0 + kx_lo as isize) as usize) * cin;
            let src = &row[ky * kc + kx_lo * cin..ky * kc + kx_hi * cin];
            for (d, s) in gx[base..base + src.len()].iter_mut().zip(src) {
                *d += s;
            }
        }
    }
}

/// Runs `f` with the contiguous f32 data of each CPU tensor in `ts`, borrowed (no copy);
/// an error for a tensor that is not a contiguous f32 CPU tensor.
pub(crate) fn with_cpu_f32<R>(
    ts: &[&Tensor],
    f: impl FnOnce(&[&[f32]]) -> R,
) -> candle_core::Result<R> {
    let guards: Vec<_> = ts.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(ts.len());
    for (s, l) in &guards {
        match &**s {
            candle_core::Storage::Cpu(c) => slices.push(contiguous(c, l, "tensor")?),
            _ => bail!("expected a CPU tensor"),
        }
    }
    Ok(f(&slices))
}

/// Zeroes the input gradient `gxb` of image `bi` where the op's input `x` (view `v`) is not
/// positive: d relu(x) / dx = [x > 0].
fn mask_relu_grad(x: &[f32], v: View, g: &Geom, bi: usize, gxb: &mut [f32]) {
    if v.sc == 1 && v.sw == g.cin && v.sh == g.w * g.cin {
        // Contiguous image: one vectorisable pass.
        let xb = &x[v.off + bi * v.sb..][..gxb.len()];
        for (d, s) in gxb.iter_mut().zip(xb) {
            // A select, not a conditional store, so that it vectorises.
            *d = if *s <= 0.0 { 0.0 } else { *d };
        }
        return;
    }
    for yy in 0..g.h {
        for xx in 0..g.w {
            let base = v.off + bi * v.sb + yy * v.sh + xx * v.sw;
            let row = &mut gxb[(yy * g.w + xx) * g.cin..(yy * g.w + xx + 1) * g.cin];
            for (c, d) in row.iter_mut().enumerate() {
                if x[base + c * v.sc] <= 0.0 {
                    *d = 0.0;
                }
            }
        }
    }
}

fn device_is_cpu(t: &Tensor) -> bool {
    matches!(t.device(), Device::Cpu)
}

/// 2-D convolution on NHWC activations.
///
/// * `x`: `[B, H, W, Cin]`, f32, any strides;
/// * `w`: `[K, K, Cin, Cout]` (i.e. PyTorch's `[Cout, Cin, K, K]` permuted `(2, 3, 1, 0)`);
/// * `b`: `[Cout]`.
///
/// Returns `[B, Ho, Wo, Cout]`, contiguous. Differentiable in all three arguments.
pub fn conv2d_nhwc(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    spec: ConvSpec,
) -> candle_core::Result<Tensor> {
    let (k, cout) = conv_args("conv2d_nhwc", x, w, b, KernelLayout::Kkio)?;
    if !device_is_cpu(x) {
        // Device fallback: Candle's own (cuDNN where enabled) convolution.
        let xn = x.permute((0, 3, 1, 2))?;
        let xn = if spec.relu_input { xn.relu()? } else { xn };
        let wn = w.permute((3, 2, 0, 1))?.contiguous()?;
        let y = xn
            .conv2d(&wn, spec.pad, spec.stride, 1, 1)?
            .broadcast_add(&b.reshape((1, cout, 1, 1))?)?;
        return y.permute((0, 2, 3, 1))?.contiguous();
    }
    x.apply_op3(&w.contiguous()?, &b.contiguous()?, ConvFwd { spec, k })
}

/// How a convolution kernel's four dimensions are ordered.
#[derive(Clone, Copy)]
pub(crate) enum KernelLayout {
    /// `[K, K, Cin, Cout]` (ours).
    Kkio,
    /// `[Cout, Cin, K, K]` (PyTorch's).
    Oihw,
}

/// Checks the arguments of the convolution op `op`: `x` `[B, H, W, Cin]`, `w` a square kernel
/// in `layout` that fits `x`, `b` `[Cout]`, all f32. Returns `(K, Cout)`.
pub(crate) fn conv_args(
    op: &str,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    layout: KernelLayout,
) -> candle_core::Result<(usize, usize)> {
    let (_, _, _, cin) = x.dims4()?;
    let (k, k2, wcin, cout, names) = match (layout, w.dims4()?) {
        (KernelLayout::Kkio, (k, k2, wcin, cout)) => (k, k2, wcin, cout, "[K,K,Cin,Cout]"),
        (KernelLayout::Oihw, (cout, wcin, k, k2)) => (k, k2, wcin, cout, "[Cout,Cin,K,K]"),
    };
    if k != k2 || wcin != cin || b.dims1()? != cout {
        bail!(
            "{op}: x {:?}, w {:?}, b {:?} do not fit ([B,H,W,Cin], {names}, [Cout])",
            x.dims(),
            w.dims(),
            b.dims()
        );
    }
    for t in [x, w, b] {
        ensure_f32(t)?;
    }
    Ok((k, cout))
}

/// The forward convolution op: (x, w, b) -> y.
struct ConvFwd {
    spec: ConvSpec,
    k: usize,
}

fn geom(x_dims: &[usize], k: usize, stride: usize, pad: usize) -> Geom {
    let (b, h, w, cin) = (x_dims[0], x_dims[1], x_dims[2], x_dims[3]);
    Geom {
        b,
        h,
        w,
        cin,
        ho: conv_out_size(h, k, stride, pad),
        wo: conv_out_size(w, k, stride, pad),
        k,
        stride,
        pad,
    }
}

/// The geometry of a single convolution's forward op on an input of `dims`; an error where the
/// padded input is smaller than the kernel.
fn conv2d_geom(dims: &[usize], k: usize, spec: ConvSpec) -> candle_core::Result<Geom> {
    let g = geom(dims, k, spec.stride, spec.pad);
    if !g.kernel_fits() {
        bail!(
            "conv2d: input {}x{} is smaller than the kernel {}",
            g.h,
            g.w,
            g.k
        );
    }
    Ok(g)
}

impl CustomOp3 for ConvFwd {
    fn name(&self) -> &'static str {
        "blimp-conv2d-nhwc"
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
        let x = f32_slice(s1, "conv2d x")?;
        let v = View::of(l1)?;
        let wm = contiguous(s2, l2, "conv2d w")?;
        let bias = contiguous(s3, l3, "conv2d b")?;
        let cout = l2.dims()[3];
        let g = conv2d_geom(l1.dims(), self.k, self.spec)?;
        let out = conv_forward(x, v, &g, self.spec.relu_input, wm, bias);
        Ok((CpuStorage::F32(out), Shape::from((g.b, g.ho, g.wo, cout))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (b, h, wd, cin) = x.dims4()?;
        let cout = w.dim(3)?;
        let need_gx = x.track_op();
        let flat = x.apply_op3_no_bwd(
            w,
            &grad,
            &ConvBwd {
                k: self.k,
                stride: self.spec.stride,
                pad: self.spec.pad,
                relu_input: self.spec.relu_input,
                need_gx,
            },
        )?;
        let nx = if need_gx { b * h * wd * cin } else { 0 };
        let nw = self.k * self.k * cin * cout;
        let gx = if need_gx {
            Some(flat.narrow(0, 0, nx)?.reshape((b, h, wd, cin))?)
        } else {
            None
        };
        let gw = flat
            .narrow(0, nx, nw)?
            .reshape((self.k, self.k, cin, cout))?;
        let gb = flat.narrow(0, nx + nw, cout)?;
        Ok((gx, Some(gw), Some(gb)))
    }
}

/// `conv(relu?(x))` of input view `v` with kernel `wm` `[K,K,Cin,Cout]` and `bias` `[Cout]`:
/// contiguous `[B, Ho, Wo, Cout]`.
fn conv_forward(x: &[f32], v: View, g: &Geom, relu: bool, wm: &[f32], bias: &[f32]) -> Vec<f32> {
    let cout = bias.len();
    let (pp, kkc, tile) = (g.pixels(), g.kkc(), g.tile());
    let mut out = vec![0f32; g.b * pp * cout];
    out.par_chunks_mut(pp * cout)
        .enumerate()
        .for_each(|(bi, ob)| {
            ob.par_chunks_mut(tile * cout)
                .enumerate()
                .for_each(|(t, ot)| {
                    let np = ot.len() / cout;
                    with_scratch(np * kkc, |col| {
                        im2col(x, v, g, bi, t * tile, np, relu, col);
                        for row in ot.chunks_exact_mut(cout) {
                            row.copy_from_slice(bias);
                        }
                        matmul(np, cout, kkc, ot, cout, true, col, kkc, 1, wm, cout, 1);
                    });
                });
        });
    out
}

/// The whole backward pass of one convolution: (x, w `[K,K,Cin,Cout]`, g `[B,Ho,Wo,Cout]`) ->
/// flat `[gx (B*H*W*Cin, only if need_gx) | gw (K*K*Cin*Cout) | gb (Cout)]`.
#[derive(Debug, Clone, Copy)]
struct ConvBwd {
    k: usize,
    stride: usize,
    pad: usize,
    relu_input: bool,
    need_gx: bool,
}

impl ConvBwd {
    /// Gradients from image `bi`: input gradient into `gxb` (if wanted), weight and bias
    /// gradients added into `acc`.
    #[allow(clippy::too_many_arguments)] // one image's slices of every tensor of the layer
    fn image(
        &self,
        x: &[f32],
        v: View,
        wm: &[f32],
        gy: &[f32],
        g: &Geom,
        cout: usize,
        bi: usize,
        gxb: Option<&mut [f32]>,
        acc: &mut [f32],
    ) {
        let (pp, kkc, tile) = (g.pixels(), g.kkc(), g.bwd_tile());
        let nw = kkc * cout;
        let mut gxb = gxb;
        with_scratch(tile * kkc, |col| {
            for t in 0..pp.div_ceil(tile) {
                let p0 = t * tile;
                let np = tile.min(pp - p0);
                let gt = &gy[(bi * pp + p0) * cout..(bi * pp + p0 + np) * cout];
                if let Some(gxb) = gxb.as_deref_mut() {
                    // dcol[np x kkc] = g[np x cout] * W^T, W^T(co, r) = wm[r * cout + co]
                    matmul(np, kkc, cout, col, kkc, false, gt, cout, 1, wm, 1, cout);
                    col2im_add(col, g, p0, np, gxb);
                }
                im2col(x, v, g, bi, p0, np, self.relu_input, col);
                // dW[kkc x cout] += col^T[kkc x np] * g[np x cout]
                matmul(
                    kkc,
                    cout,
                    np,
                    &mut acc[..nw],
                    cout,
                    true,
                    col,
                    1,
                    kkc,
                    gt,
                    cout,
                    1,
                );
                let db = &mut acc[nw..];
                for row in gt.chunks_exact(cout) {
                    for (d, s) in db.iter_mut().zip(row) {
                        *d += s;
                    }
                }
            }
        });
        if let (Some(gxb), true) = (gxb, self.relu_input) {
            mask_relu_grad(x, v, g, bi, gxb);
        }
    }

    /// All images at once, for small maps: one im2col of the whole batch, then one
    /// (multi-threaded) product for the weight gradient over all `B * Ho * Wo` pixels, and one
    /// for the input gradient, instead of a short product per image (`k` = the pixels of one
    /// image, 16 for a 4x4 map) that re-reads and re-writes the whole weight-gradient
    /// accumulator for every image.
    fn run_batched(
        &self,
        x: &[f32],
        v: View,
        wm: &[f32],
        gy: &[f32],
        g: &Geom,
        cout: usize,
    ) -> Vec<f32> {
        let (pp, kkc) = (g.pixels(), g.kkc());
        let nw = kkc * cout;
        let hwc = g.h * g.w * g.cin;
        let nx = if self.need_gx { g.b * hwc } else { 0 };
        let m = g.b * pp;
        let mut out = vec![0f32; nx + nw + cout];
        let (gx, rest) = out.split_at_mut(nx);
        let (gw, gb) = rest.split_at_mut(nw);
        let mut col = vec![0f32; m * kkc];
        col.par_chunks_mut((pp * kkc).max(1))
            .enumerate()
            .for_each(|(bi, c)| im2col(x, v, g, bi, 0, pp, self.relu_input, c));
        // dW[kkc x cout] = col^T[kkc x m] * g[m x cout]
        matmul_with(
            kkc, cout, m, gw, cout, false, &col, 1, kkc, gy, cout, 1, true,
        );
        for row in gy.chunks_exact(cout.max(1)) {
            for (d, s) in gb.iter_mut().zip(row) {
                *d += s;
            }
        }
        if self.need_gx {
            // dcol[m x kkc] = g[m x cout] * W^T
            matmul_with(
                m, kkc, cout, &mut col, kkc, false, gy, cout, 1, wm, 1, cout, true,
            );
            gx.par_chunks_mut(hwc.max(1))
                .enumerate()
                .for_each(|(bi, gxb)| {
                    col2im_add(&col[bi * pp * kkc..(bi + 1) * pp * kkc], g, 0, pp, gxb);
                    if self.relu_input {
                        mask_relu_grad(x, v, g, bi, gxb);
                    }
                });
        }
        out
    }

    /// All images: `[gx (if need_gx) | gw | gb]`.
    fn run(&self, x: &[f32], v: View, wm: &[f32], gy: &[f32], g: &Geom, cout: usize) -> Vec<f32> {
        if g.pixels() <= BATCHED_BWD_MAX_PIXELS
            && g.b > 1
            && g.b * g.pixels() * g.kkc() <= BATCHED_BWD_MAX_FLOATS
        {
            return self.run_batched(x, v, wm, gy, g, cout);
        }
        let g = *g;
        let nw = g.kkc() * cout;
        let hwc = g.h * g.w * g.cin;
        let nx = if self.need_gx { g.b * hwc } else { 0 };
        let mut out = vec![0f32; nx + nw + cout];
        let (gx, acc_out) = out.split_at_mut(nx);
        // A few images per accumulator: enough groups to balance threads (a core may be busy
        // elsewhere), few enough that the weight-gradient accumulators stay cheap.
        let min_len = (g.b / (4 * rayon::current_num_threads().max(1))).max(1);
        let zero = || vec![0f32; nw + cout];
        let add = |mut a: Vec<f32>, b: Vec<f32>| {
            for (a, b) in a.iter_mut().zip(&b) {
                *a += b;
            }
            a
        };
        let acc = if self.need_gx {
            gx.par_chunks_mut(hwc.max(1))
                .enumerate()
                .with_min_len(min_len)
                .fold(zero, |mut acc, (bi, gxb)| {
                    self.image(x, v, wm, gy, &g, cout, bi, Some(gxb), &mut acc);
                    acc
                })
                .reduce(zero, add)
        } else {
            (0..g.b)
                .into_par_iter()
                .with_min_len(min_len)
                .fold(zero, |mut acc, bi| {
                    self.image(x, v, wm, gy, &g, cout, bi, None, &mut acc);
                    acc
                })
                .reduce(zero, add)
        };
        acc_out.copy_from_slice(&acc);
        out
    }
}

impl CustomOp3 for ConvBwd {
    fn name(&self) -> &'static str {
        "blimp-conv2d-nhwc-backward"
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
        let x = f32_slice(s1, "conv2d x")?;
        let v = View::of(l1)?;
        let wm = contiguous(s2, l2, "conv2d w")?;
        let gy = contiguous(s3, l3, "conv2d grad")?;
        let cout = l2.dims()[3];
        let g = geom(l1.dims(), self.k, self.stride, self.pad);
        if l3.dims() != [g.b, g.ho, g.wo, cout] {
            bail!("conv2d backward: grad {:?} does not fit {:?}", l3.dims(), g);
        }
        let out = self.run(x, v, wm, gy, &g, cout);
        let n = out.len();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }
}

/// 2x2 max-pool with stride 2 on NHWC activations (`[B,H,W,C]` -> `[B,H/2,W/2,C]`, floor).
/// Ties go to the first maximum in row-major window order, as in PyTorch. Differentiable.
pub fn max_pool2x2_nhwc(x: &Tensor) -> candle_core::Result<Tensor> {
    x.dims4()?;
    ensure_f32(x)?;
    if !device_is_cpu(x) {
        return x
            .permute((0, 3, 1, 2))?
            .max_pool2d(2)?
            .permute((0, 2, 3, 1))?
            .contiguous();
    }
    x.contiguous()?.apply_op1(MaxPool2)
}

struct MaxPool2;

/// Index (0..4, row-major) of the first maximum of a 2x2 window.
#[inline]
fn argmax4(v: [f32; 4]) -> usize {
    let mut best = 0;
    for i in 1..4 {
        if v[i] > v[best] || v[i].is_nan() && !v[best].is_nan() {
            best = i;
        }
    }
    best
}

impl CustomOp1 for MaxPool2 {
    fn name(&self) -> &'static str {
        "blimp-maxpool2x2-nhwc"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "maxpool x")?;
        let d = l.dims();
        let dims = [d[0], d[1], d[2], d[3]];
        let out = max_pool2x2(x, dims);
        Ok((
            CpuStorage::F32(out),
            Shape::from((d[0], d[1] / 2, d[2] / 2, d[3])),
        ))
    }
    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(
            arg.apply_op2_no_bwd(&grad.contiguous()?, &MaxPool2Grad)?,
        ))
    }
}

struct MaxPool2Grad;

impl CustomOp2 for MaxPool2Grad {
    fn name(&self) -> &'static str {
        "blimp-maxpool2x2-nhwc-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s1, l1, "maxpool x")?;
        let gy = contiguous(s2, l2, "maxpool grad")?;
        let d = l1.dims();
        let gx = max_pool2x2_grad(x, [d[0], d[1], d[2], d[3]], gy);
        Ok((CpuStorage::F32(gx), l1.shape().clone()))
    }
}

/// 2x2 max-pool, stride 2, of contiguous NHWC `x` with `dims` `[B, H, W, C]`: contiguous
/// `[B, H/2, W/2, C]` (floor; ties to the first maximum in row-major window order).
pub(crate) fn max_pool2x2(x: &[f32], dims: [usize; 4]) -> Vec<f32> {
    let [b, h, w, c] = dims;
    let mut out = vec![0f32; b * (h / 2) * (w / 2) * c];
    max_pool2x2_into(x, dims, &mut out, false);
    out
}

/// [`max_pool2x2`] into `out` (`[B, H/2, W/2, C]`, overwritten); `serial`: on this thread only,
/// else split by output rows across the threads.
pub(crate) fn max_pool2x2_into(x: &[f32], dims: [usize; 4], out: &mut [f32], serial: bool) {
    let [_, h, w, c] = dims;
    let (ho, wo) = (h / 2, w / 2);
    if out.is_empty() {
        return;
    }
    let pool_row = |(row, o): (usize, &mut [f32])| {
        let (bi, oy) = (row / ho, row % ho);
        let r0 = ((bi * h + 2 * oy) * w) * c;
        let r1 = r0 + w * c;
        for ox in 0..wo {
            for ch in 0..c {
                let i = 2 * ox * c + ch;
                let v = [x[r0 + i], x[r0 + i + c], x[r1 + i], x[r1 + i + c]];
                o[ox * c + ch] = v[argmax4(v)];
            }
        }
    };
    if serial {
        out.chunks_mut(wo * c).enumerate().for_each(pool_row);
    } else {
        out.par_chunks_mut(wo * c).enumerate().for_each(pool_row);
    }
}

/// The gradient of [`max_pool2x2`] with respect to its input `x` (`dims` `[B, H, W, C]`),
/// given the output's gradient `gy`: each output's gradient goes to its window's (first)
/// maximum; an odd last row or column gets none.
pub(crate) fn max_pool2x2_grad(x: &[f32], dims: [usize; 4], gy: &[f32]) -> Vec<f32> {
    let [_, h, w, c] = dims;
    let (ho, wo) = (h / 2, w / 2);
    let mut gx = vec![0f32; x.len()];
    if ho == 0 || wo == 0 {
        return gx;
    }
    gx.par_chunks_mut(h * w * c)
        .enumerate()
        .for_each(|(bi, gxb)| {
            // One chunk = two input rows = one output row (an odd last row gets no gradient).
            for (oy, gxr) in gxb.chunks_exact_mut(2 * w * c).take(ho).enumerate() {
                let r0 = ((bi * h + 2 * oy) * w) * c;
                let r1 = r0 + w * c;
                let go = &gy[(bi * ho + oy) * wo * c..(bi * ho + oy + 1) * wo * c];
                for ox in 0..wo {
                    for ch in 0..c {
                        let i = 2 * ox * c + ch;
                        let v = [x[r0 + i], x[r0 + i + c], x[r1 + i], x[r1 + i + c]];
                        let at = [i, i + c, w * c + i, w * c + i + c][argmax4(v)];
                        gxr[at] += go[ox * c + ch];
                    }
                }
            }
        });
    gx
}

/// Makes glibc keep freed buffers of up to 32 MB in the heap instead of unmapping them (and
/// keep up to 256 MB of free heap). A training step allocates and frees activation- and
/// gradient-sized buffers by the dozen; by default each one over 128 kB is a fresh mapping,
/// paid for with page faults, zeroing and TLB-shootdown interrupts on every core — a quarter
/// of a training step of the shipped network on two cores (BENCHMARKS.md). Process-wide, so
/// for programs to call at start-up; a no-op where the C library is not glibc.
pub fn retain_large_allocations() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[allow(unsafe_code)]
    // SAFETY: mallopt only changes allocator tunables; it is thread-safe and any values are
    // valid (it returns 0 for ones it rejects, which leaves the defaults).
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}

/// Start-up tuning for a program that runs these networks on the CPU: call it first thing in
/// `main`, before any thread is started.
///
/// * [`retain_large_allocations`];
/// * Candle's element-wise ops run on the calling thread (`CANDLE_NUM_THREADS=1`, unless that
///   variable is already set). Candle 0.11 otherwise keeps its own pool of
///   `RAYON_NUM_THREADS - 1` extra threads that spin between ops, next to rayon's pool (which
///   the convolutions use): on two cores, a training step of the shipped network spent about a
///   third of its time in that pool's barrier (BENCHMARKS.md, "CNN"); the element-wise work
///   itself (optimiser, gradient sums) is small.
///
/// The variable is set only while the process has a single thread (read from
/// `/proc/self/status` on Linux; elsewhere it is left alone), so that no other thread can be
/// reading the environment.
pub fn tune_process_at_startup() {
    retain_large_allocations();
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() && single_threaded() {
        // SAFETY: the process has one thread (checked just above), so nothing reads the
        // environment concurrently.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}

/// Whether this process has exactly one thread (Linux; `false` where unknown).
fn single_threaded() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("Threads:").map(|n| n.trim() == "1"))
        })
        .unwrap_or(false)
}

/// Checks that `t` is f32 (the only dtype the custom ops support).
pub(crate) fn ensure_f32(t: &Tensor) -> candle_core::Result<()> {
    if t.dtype() != DType::F32 {
        bail!("expected f32, got {:?}", t.dtype());
    }
    Ok(())
}
