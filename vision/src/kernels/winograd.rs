//! Winograd F(2x2, 3x3) convolution for 3x3, stride-1, padding-1 layers (all of VGG-16's but
//! the first), after Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks"
//! (CVPR 2016).
//!
//! The output is cut into tiles of 2x2 pixels; a tile is computed from the 4x4 input patch
//! around it as `Y = A^T [(G g G^T) ⊙ (B^T d B)] A` for each pair of channels, summed over the
//! input channels. The sum over channels at each of the 16 positions `ξ` of the transformed
//! patch is a matrix product, `M_ξ[tiles x Cout] = V_ξ[tiles x Cin] * U_ξ[Cin x Cout]`, done
//! by the same `gemm` as the direct path: 16 multiplies per tile and channel pair instead of
//! 36, 2.25x fewer. The transforms themselves (`V` from the input, `Y` from `M`) are additions
//! only, vectorised over channels (NHWC keeps them contiguous).
//!
//! The input gradient of such a layer is the same kind of convolution of the output gradient,
//! with the flipped kernel (see the `chain` module), so the training path uses this for it too.
//!
//! Numerics: not the direct path's rounding. The transforms add and subtract up to 16 inputs
//! (exact coefficients 1, 1/2), so the error grows with the spread of the values: within 1e-5
//! of the output's largest magnitude on random inputs (tested). Work split: a
//! block of whole tile rows per task when the layer has enough of them for every thread;
//! otherwise the blocks one after the other, each with its transforms split across the
//! threads by tile rows and its 16 products by `ξ`. Either way the same products with the same
//! shapes, so the numbers do not depend on the split or the number of threads.
//!
//! Known limitations (intentional): kernel 3, stride 1, padding 1 only; the input must be
//! contiguous NHWC; worth it only from [`MIN_CHANNELS`] input channels.

use rayon::prelude::*;

use super::{Geom, View, matmul, with_scratch};

/// Positions of a transformed 4x4 patch.
const XI: usize = 16;

/// Channels per step of the transforms (one or two SIMD registers).
const LANES: usize = 8;

/// Fewest input channels of a layer worth this: below it the products are too short (VGG's
/// first layer, 3 channels, keeps the direct path).
pub(crate) const MIN_CHANNELS: usize = 16;

/// Fewest tiles per block: each block's 16 products pack `Cin x Cout` of the kernel, so a
/// block should have enough rows to pay for it.
const MIN_BLOCK_TILES: usize = 64;

/// Target size (f32s) of a block's transformed input or product: about 1 MB, so it stays in L2.
const BLOCK_FLOATS: usize = 1 << 18;

/// Blocks per thread from which a layer is split by block rather than inside each block.
const BLOCKS_PER_THREAD: usize = 2;

/// `G g G^T` as weights of the 3x3 taps: `COEF[ξ][t]` for `ξ = 4a + b`, `t = 3 ky + kx`,
/// `G = [[1, 0, 0], [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]]`.
const COEF: [[f32; 9]; XI] = coefficients();

const fn coefficients() -> [[f32; 9]; XI] {
    const G: [[f32; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    let mut c = [[0f32; 9]; XI];
    let mut xi = 0;
    while xi < XI {
        let mut t = 0;
        while t < 9 {
            c[xi][t] = G[xi / 4][t / 3] * G[xi % 4][t % 3];
            t += 1;
        }
        xi += 1;
    }
    c
}

/// Whether a convolution of geometry `g` is one this module computes: kernel 3, stride 1,
/// padding 1, at least [`MIN_CHANNELS`] input channels.
pub(crate) fn fits(g: &Geom) -> bool {
    fits_layer(g.k, g.stride, g.pad, g.cin) && g.pixels() > 0
}

/// [`fits`] for a layer given by its kernel size, stride, padding and input channels.
pub(crate) fn fits_layer(k: usize, stride: usize, pad: usize, cin: usize) -> bool {
    k == 3 && stride == 1 && pad == 1 && cin >= MIN_CHANNELS
}

/// The kernel transform `U_ξ = G g G^T`: `packed` `[3, 3, Cin, Cout]` (the direct path's
/// layout) -> `[16, Cin, Cout]`, on rayon's threads. Each `U_ξ` is a sum of the tap matrices
/// with the weights [`COEF`], so the work is contiguous axpys.
pub(crate) fn transform_kernel(packed: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let n = cin * cout;
    let mut u = vec![0f32; XI * n];
    if n == 0 {
        return u;
    }
    assert_eq!(packed.len(), 9 * n, "winograd: kernel is not 3x3");
    // A task is one chunk of positions (`ci * Cout + co`) in all 16 matrices, so that the 9
    // taps' chunks it reads stay in L1.
    const CHUNK: usize = 1024;
    let mut tasks: Vec<Vec<&mut [f32]>> = (0..n.div_ceil(CHUNK)).map(|_| Vec::new()).collect();
    for ux in u.chunks_exact_mut(n) {
        for (j, s) in ux.chunks_mut(CHUNK).enumerate() {
            tasks[j].push(s);
        }
    }
    tasks.into_par_iter().enumerate().for_each(|(j, mut outs)| {
        let p0 = j * CHUNK;
        for (xi, o) in outs.iter_mut().enumerate() {
            for (t, &c) in COEF[xi].iter().enumerate() {
                if c != 0.0 {
                    let src = &packed[t * n + p0..][..o.len()];
                    for (d, s) in o.iter_mut().zip(src) {
                        *d += c * s;
                    }
                }
            }
        }
    });
    u
}

/// `conv(relu?(x)) + bias` of input view `v` of `x` (geometry `g`) by [`conv3x3`], with the
/// kernel `packed` as `[3, 3, Cin, Cout]`: `None` when the layer does not [`fits`] or the
/// input is not contiguous NHWC (the caller then takes the direct path).
pub(crate) fn try_forward(
    x: &[f32],
    v: View,
    g: &Geom,
    relu: bool,
    packed: &[f32],
    bias: &[f32],
) -> Option<Vec<f32>> {
    if !fits(g) || !v.is_dense(g) {
        return None;
    }
    let cout = bias.len();
    let u = transform_kernel(packed, g.cin, cout);
    let mut out = vec![0f32; g.b * g.pixels() * cout];
    let x = &x[v.off..][..g.b * g.h * g.w * g.cin];
    conv3x3(x, g, relu, &u, Some(bias), cout, &mut out);
    Some(out)
}

/// The blocking of one layer: tile rows per block.
#[derive(Debug, Clone, Copy)]
struct Plan {
    /// Tile rows and columns per image.
    th: usize,
    tw: usize,
    /// Tile rows per block.
    rows: usize,
}

impl Plan {
    fn new(g: &Geom, cout: usize) -> Self {
        Self::with_target(g, cout, BLOCK_FLOATS)
    }

    /// Blocks of whole tile rows whose transformed input or products are about `target`
    /// f32s, at least [`MIN_BLOCK_TILES`] tiles (or the whole map).
    fn with_target(g: &Geom, cout: usize, target: usize) -> Self {
        let (th, tw) = (g.ho.div_ceil(2), g.wo.div_ceil(2));
        let per_row = XI * tw * g.cin.max(cout);
        let rows = (target / per_row.max(1))
            .max(MIN_BLOCK_TILES.div_ceil(tw.max(1)))
            .clamp(1, th.max(1));
        Self { th, tw, rows }
    }

    fn blocks_per_image(&self) -> usize {
        self.th.div_ceil(self.rows)
    }

    /// Tiles of block `j` (the last may be short).
    fn tiles(&self, j: usize) -> usize {
        let r0 = j * self.rows;
        (self.th.min(r0 + self.rows) - r0) * self.tw
    }
}

/// `out = conv3x3(relu?(x)) + bias` for a layer that [`fits`]: `x` contiguous NHWC
/// `[B, H, W, Cin]` (geometry `g`), `u` from [`transform_kernel`], `bias` `[Cout]` (none:
/// zero), `out` `[B, H, W, Cout]` (overwritten).
pub(crate) fn conv3x3(
    x: &[f32],
    g: &Geom,
    relu: bool,
    u: &[f32],
    bias: Option<&[f32]>,
    cout: usize,
    out: &mut [f32],
) {
    let plan = Plan::new(g, cout);
    let by_block =
        g.b * plan.blocks_per_image() >= BLOCKS_PER_THREAD * rayon::current_num_threads();
    conv3x3_split(x, g, relu, u, bias, cout, out, by_block);
}

/// [`conv3x3`] with the work split chosen by the caller: one task per block (`by_block`) or
/// the blocks in turn, each split across the threads.
#[allow(clippy::too_many_arguments)] // conv3x3's arguments and the split
fn conv3x3_split(
    x: &[f32],
    g: &Geom,
    relu: bool,
    u: &[f32],
    bias: Option<&[f32]>,
    cout: usize,
    out: &mut [f32],
    by_block: bool,
) {
    assert!(
        fits(g),
        "winograd: not a 3x3, stride-1, padding-1 layer: {g:?}"
    );
    let cin = g.cin;
    assert_eq!(x.len(), g.b * g.h * g.w * cin, "winograd: input size");
    assert_eq!(u.len(), XI * cin * cout, "winograd: kernel size");
    assert_eq!(out.len(), g.b * g.pixels() * cout, "winograd: output size");
    if let Some(b) = bias {
        assert_eq!(b.len(), cout, "winograd: bias size");
    }
    let plan = Plan::new(g, cout);
    let band = 2 * plan.rows * g.wo * cout; // output floats per block
    let image = g.pixels() * cout;
    let ctx = Ctx {
        x,
        g,
        relu,
        u,
        bias,
        cout,
        plan,
    };
    if by_block {
        out.par_chunks_mut(image).enumerate().for_each(|(bi, ob)| {
            ob.par_chunks_mut(band).enumerate().for_each(|(j, oc)| {
                let nt = plan.tiles(j);
                with_scratch(nt * XI * (cin + cout), |s| {
                    let (v, m) = s.split_at_mut(nt * XI * cin);
                    ctx.block(bi, j, v, m, oc, false);
                });
            });
        });
    } else {
        let most = plan.tiles(0);
        let mut v = vec![0f32; most * XI * cin];
        let mut m = vec![0f32; most * XI * cout];
        for (bi, ob) in out.chunks_mut(image).enumerate() {
            for (j, oc) in ob.chunks_mut(band).enumerate() {
                let nt = plan.tiles(j);
                ctx.block(
                    bi,
                    j,
                    &mut v[..nt * XI * cin],
                    &mut m[..nt * XI * cout],
                    oc,
                    true,
                );
            }
        }
    }
}

/// Fewest input and output channels of a layer whose weight gradient [`weight_grad`] is worth
/// computing: VGG-16's 64-channel layers at 224x224 and 112x112 were slower than the direct
/// path (batch 2, loaded machine: 201 -> 206 ms for the backward pass of 64 -> 64 at 224x224),
/// the 128-channel and deeper ones faster (128 -> 128 at 112x112: 192 -> 141 ms; 512 -> 512 at
/// 28x28: 191 -> 125 ms).
pub(crate) const WEIGHT_GRAD_MIN_CHANNELS: usize = 128;

/// Whether [`weight_grad`] computes this layer's weight gradient: it [`fits`], with at least
/// [`WEIGHT_GRAD_MIN_CHANNELS`] input and output channels.
pub(crate) fn weight_grad_fits(g: &Geom, cout: usize) -> bool {
    fits(g) && g.cin.min(cout) >= WEIGHT_GRAD_MIN_CHANNELS
}

/// Target size (f32s) of a weight-gradient block's transformed input or output gradient:
/// larger than [`BLOCK_FLOATS`], since each block's 16 products (`Cin x Cout`, summed over the
/// block's tiles) read and write the whole accumulator.
const WEIGHT_GRAD_BLOCK_FLOATS: usize = 1 << 21;

/// The weight and bias gradients of [`conv3x3`] (with the same `x`, `g`, `relu`) given the
/// output's gradient `gy` `[B, H, W, Cout]`: `[gw ([3, 3, Cin, Cout]) | gb ([Cout])]`, the
/// layout of the direct path's backward pass.
///
/// The forward pass's transpose: the gradient of `U_ξ` is `Σ_tiles V_ξ^T * Y_ξ`, where
/// `Y = A gy A^T` is each 2x2 tile of the output gradient transformed (zero past the map's
/// edge), one `Cin x Cout` product per `ξ` summed over the tiles (16 multiplies per tile and
/// channel pair instead of 36); the kernel's gradient is `G^T dU G`. The blocks run one after
/// the other, each with its transforms split across the threads by tile rows and its 16
/// products by `ξ` (each into its own accumulator, so no per-thread copies to add).
pub(crate) fn weight_grad(x: &[f32], g: &Geom, relu: bool, gy: &[f32], cout: usize) -> Vec<f32> {
    assert!(
        fits(g),
        "winograd: not a 3x3, stride-1, padding-1 layer: {g:?}"
    );
    let cin = g.cin;
    assert_eq!(x.len(), g.b * g.h * g.w * cin, "winograd: input size");
    assert_eq!(gy.len(), g.b * g.pixels() * cout, "winograd: gradient size");
    let plan = Plan::with_target(g, cout, WEIGHT_GRAD_BLOCK_FLOATS);
    // Blocks of tile rows of the whole batch (row `r` = image `r / th`, tile row `r % th`), so
    // that small maps make few long products; balanced in size.
    let rows = g.b * plan.th;
    let per_block = rows.div_ceil(rows.div_ceil(plan.rows.max(1)));
    let ctx = Ctx {
        x,
        g,
        relu,
        u: &[],
        bias: None,
        cout,
        plan,
    };
    let tw = plan.tw;
    let most = per_block * tw;
    let mut v = vec![0f32; most * XI * cin];
    let mut y = vec![0f32; most * XI * cout];
    let mut du = vec![0f32; XI * cin * cout];
    for r0 in (0..rows).step_by(per_block.max(1)) {
        let nt = (rows.min(r0 + per_block) - r0) * tw;
        let (v, y) = (&mut v[..nt * XI * cin], &mut y[..nt * XI * cout]);
        let at = |r: usize| ((r0 + r) / plan.th, (r0 + r) % plan.th);
        v.par_chunks_mut(tw * XI * cin)
            .enumerate()
            .for_each(|(r, vr)| {
                let (bi, ty) = at(r);
                ctx.input_row(bi, ty, vr)
            });
        y.par_chunks_mut(tw * XI * cout)
            .enumerate()
            .for_each(|(r, yr)| {
                let (bi, ty) = at(r);
                ctx.grad_row(gy, bi, ty, yr)
            });
        {
            let (v, y) = (&*v, &*y);
            du.par_chunks_mut(cin * cout)
                .enumerate()
                .for_each(|(xi, d)| {
                    // dU_ξ[Cin x Cout] += V_ξ^T[Cin x nt] * Y_ξ[nt x Cout]
                    matmul(
                        cin,
                        cout,
                        nt,
                        d,
                        cout,
                        true,
                        &v[xi * cin..],
                        1,
                        XI * cin,
                        &y[xi * cout..],
                        XI * cout,
                        1,
                    );
                });
        }
    }
    let mut out = inverse_kernel_transform(&du, cin, cout);
    out.extend(bias_grad(gy, cout));
    out
}

/// `G^T dU G`: `du` `[16, Cin, Cout]` -> `[3, 3, Cin, Cout]` (the transpose of
/// [`transform_kernel`]: tap `t` is the sum of the `dU_ξ` with the weights `COEF[ξ][t]`).
fn inverse_kernel_transform(du: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let n = cin * cout;
    let mut out = vec![0f32; 9 * n];
    if n == 0 {
        return out;
    }
    const CHUNK: usize = 1024;
    let mut tasks: Vec<Vec<&mut [f32]>> = (0..n.div_ceil(CHUNK)).map(|_| Vec::new()).collect();
    for tap in out.chunks_exact_mut(n) {
        for (j, s) in tap.chunks_mut(CHUNK).enumerate() {
            tasks[j].push(s);
        }
    }
    tasks.into_par_iter().enumerate().for_each(|(j, mut taps)| {
        let p0 = j * CHUNK;
        for (t, o) in taps.iter_mut().enumerate() {
            for (xi, row) in COEF.iter().enumerate() {
                let c = row[t];
                if c != 0.0 {
                    let src = &du[xi * n + p0..][..o.len()];
                    for (d, s) in o.iter_mut().zip(src) {
                        *d += c * s;
                    }
                }
            }
        }
    });
    out
}

/// `Σ gy` over every pixel of every image: the bias gradient, `[Cout]`.
fn bias_grad(gy: &[f32], cout: usize) -> Vec<f32> {
    let zero = || vec![0f32; cout];
    if cout == 0 {
        return zero();
    }
    gy.par_chunks(cout * 1024)
        .fold(zero, |mut acc, rows| {
            for row in rows.chunks_exact(cout) {
                for (a, v) in acc.iter_mut().zip(row) {
                    *a += v;
                }
            }
            acc
        })
        .reduce(zero, |mut a, b| {
            for (x, y) in a.iter_mut().zip(&b) {
                *x += y;
            }
            a
        })
}

/// One layer's arguments, shared by its blocks.
/// `fn $name(&self, args)` runs `$lanes` compiled for AVX2 (`$avx2`) where the CPU has it,
/// else as it is: the same operations in 8-wide registers, so the same numbers (tested). Our
/// code builds for baseline x86-64; only these hot loops are worth a second copy.
macro_rules! dispatch_avx2 {
    ($(#[$doc:meta])* fn $name:ident / $avx2:ident => $lanes:ident($($arg:ident: $ty:ty),*)) => {
        $(#[$doc])*
        fn $name(&self, $($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 (checked just above).
                return unsafe { self.$avx2($($arg),*) };
            }
            self.$lanes($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn $avx2(&self, $($arg: $ty),*) {
            self.$lanes($($arg),*)
        }
    };
}

struct Ctx<'a> {
    x: &'a [f32],
    g: &'a Geom,
    relu: bool,
    u: &'a [f32],
    bias: Option<&'a [f32]>,
    cout: usize,
    plan: Plan,
}

impl Ctx<'_> {
    /// Block `j` of image `bi` into its band of output rows `oc`, with scratch `v` (the
    /// transformed input, `[tiles, 16, Cin]`) and `m` (the products, `[16, tiles, Cout]`);
    /// each stage split across the threads when `parallel`.
    fn block(
        &self,
        bi: usize,
        j: usize,
        v: &mut [f32],
        m: &mut [f32],
        oc: &mut [f32],
        parallel: bool,
    ) {
        let (cin, cout, tw) = (self.g.cin, self.cout, self.plan.tw);
        let ty0 = j * self.plan.rows;
        let nt = v.len() / (XI * cin);
        let in_row = |(r, vr): (usize, &mut [f32])| self.input_row(bi, ty0 + r, vr);
        let orow = 2 * self.g.wo * cout;
        if parallel {
            v.par_chunks_mut(tw * XI * cin).enumerate().for_each(in_row);
        } else {
            v.chunks_mut(tw * XI * cin).enumerate().for_each(in_row);
        }
        self.products(v, m, nt, parallel);
        let m = &*m;
        let out_row = |(r, or): (usize, &mut [f32])| self.output_row(m, nt, r * tw, or);
        if parallel {
            oc.par_chunks_mut(orow).enumerate().for_each(out_row);
        } else {
            oc.chunks_mut(orow).enumerate().for_each(out_row);
        }
    }

    /// The block's 16 products `M_ξ[nt x Cout] = V_ξ[nt x Cin] * U_ξ[Cin x Cout]`, `v`
    /// `[nt, 16, Cin]`, `m` `[16, nt, Cout]`; one task per `ξ` when `parallel`.
    fn products(&self, v: &[f32], m: &mut [f32], nt: usize, parallel: bool) {
        let (cin, cout) = (self.g.cin, self.cout);
        let product = |(xi, mx): (usize, &mut [f32])| {
            matmul(
                nt,
                cout,
                cin,
                mx,
                cout,
                false,
                &v[xi * cin..],
                XI * cin,
                1,
                &self.u[xi * cin * cout..],
                cout,
                1,
            );
        };
        if parallel {
            m.par_chunks_mut(nt * cout).enumerate().for_each(product);
        } else {
            m.chunks_mut(nt * cout).enumerate().for_each(product);
        }
    }

    dispatch_avx2! {
        /// `V = B^T d B` of every tile of tile row `ty` of image `bi` into `vr`
        /// (`[tw, 16, Cin]`), with `B^T = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0],
        /// [0, 1, 0, -1]]`.
        fn input_row / input_row_avx2 => input_row_lanes(bi: usize, ty: usize, vr: &mut [f32])
    }

    #[inline(always)]
    fn input_row_lanes(&self, bi: usize, ty: usize, vr: &mut [f32]) {
        let (g, cin) = (self.g, self.g.cin);
        let zeros = [0f32; LANES];
        let image = &self.x[bi * g.h * g.w * cin..][..g.h * g.w * cin];
        for (tx, vt) in vr.chunks_exact_mut(XI * cin).enumerate() {
            // The 16 input pixels of the patch (rows 2ty-1 .. 2ty+2, columns 2tx-1 ..), None
            // in the padding.
            let mut px: [Option<usize>; XI] = [None; XI];
            for (i, p) in px.iter_mut().enumerate() {
                let iy = (2 * ty + i / 4) as isize - 1;
                let ix = (2 * tx + i % 4) as isize - 1;
                if iy >= 0 && (iy as usize) < g.h && ix >= 0 && (ix as usize) < g.w {
                    *p = Some((iy as usize * g.w + ix as usize) * cin);
                }
            }
            let mut c0 = 0;
            while c0 < cin {
                let n = LANES.min(cin - c0);
                let mut d = [[0f32; LANES]; XI];
                for (di, p) in d.iter_mut().zip(&px) {
                    let src = match p {
                        Some(o) => &image[o + c0..][..n],
                        None => &zeros[..n],
                    };
                    load(di, src, n);
                    if self.relu {
                        for v in di.iter_mut() {
                            *v = v.max(0.0);
                        }
                    }
                }
                let t = input_transform(&d);
                for (xi, tv) in t.iter().enumerate() {
                    store(&mut vt[xi * cin + c0..], tv, n);
                }
                c0 += n;
            }
        }
    }

    dispatch_avx2! {
        /// `Y = A gy A^T` of every 2x2 tile of tile row `ty` of image `bi`'s output
        /// gradient (`gy` `[B, Ho, Wo, Cout]`; zero past the map's edge) into `yr`
        /// (`[tw, 16, Cout]`), with `A = [[1, 0], [1, 1], [1, -1], [0, -1]]`.
        fn grad_row / grad_row_avx2 => grad_row_lanes(
            gy: &[f32], bi: usize, ty: usize, yr: &mut [f32]
        )
    }

    #[inline(always)]
    fn grad_row_lanes(&self, gy: &[f32], bi: usize, ty: usize, yr: &mut [f32]) {
        let (g, cout) = (self.g, self.cout);
        let zeros = [0f32; LANES];
        let image = &gy[bi * g.pixels() * cout..][..g.pixels() * cout];
        for (tx, yt) in yr.chunks_exact_mut(XI * cout).enumerate() {
            let mut px: [Option<usize>; 4] = [None; 4];
            for (i, p) in px.iter_mut().enumerate() {
                let (oy, ox) = (2 * ty + i / 2, 2 * tx + i % 2);
                if oy < g.ho && ox < g.wo {
                    *p = Some((oy * g.wo + ox) * cout);
                }
            }
            let mut c0 = 0;
            while c0 < cout {
                let n = LANES.min(cout - c0);
                let mut q = [[0f32; LANES]; 4];
                for (qi, p) in q.iter_mut().zip(&px) {
                    match p {
                        Some(o) => load(qi, &image[o + c0..], n),
                        None => load(qi, &zeros, n),
                    }
                }
                let t = grad_transform(&q);
                for (xi, tv) in t.iter().enumerate() {
                    store(&mut yt[xi * cout + c0..], tv, n);
                }
                c0 += n;
            }
        }
    }

    dispatch_avx2! {
        /// `Y = A^T M A + bias` of the tiles `t0 ..` (one tile row) of the block's products
        /// `m` (`nt` tiles) into `or`, the row's one or two output rows, with
        /// `A^T = [[1, 1, 1, 0], [0, 1, -1, -1]]`; a tile's pixels past the map's edge are
        /// dropped.
        fn output_row / output_row_avx2 => output_row_lanes(
            m: &[f32], nt: usize, t0: usize, or: &mut [f32]
        )
    }

    #[inline(always)]
    fn output_row_lanes(&self, m: &[f32], nt: usize, t0: usize, or: &mut [f32]) {
        let (wo, cout) = (self.g.wo, self.cout);
        let rows = or.len() / (wo * cout);
        for tx in 0..self.plan.tw {
            let t = t0 + tx;
            let mut c0 = 0;
            while c0 < cout {
                let n = LANES.min(cout - c0);
                let mut q = [[0f32; LANES]; XI];
                for (xi, qx) in q.iter_mut().enumerate() {
                    load(qx, &m[(xi * nt + t) * cout + c0..], n);
                }
                let mut b = [0f32; LANES];
                if let Some(bias) = self.bias {
                    load(&mut b, &bias[c0..], n);
                }
                let y = output_transform(&q);
                for (i, yi) in y.iter().enumerate() {
                    let (oy, ox) = (i / 2, 2 * tx + i % 2);
                    if oy < rows && ox < wo {
                        let mut yb = *yi;
                        for (v, bb) in yb.iter_mut().zip(b) {
                            *v += bb;
                        }
                        store(&mut or[(oy * wo + ox) * cout + c0..], &yb, n);
                    }
                }
                c0 += n;
            }
        }
    }
}

/// The first `n` (at most [`LANES`]) values of `src` into `dst`: a fixed-size copy when
/// `n == LANES` (the compiler turns it into vector moves; a variable length is a `memcpy` call).
#[inline(always)]
fn load(dst: &mut [f32; LANES], src: &[f32], n: usize) {
    if n == LANES {
        dst.copy_from_slice(&src[..LANES]);
    } else {
        dst[..n].copy_from_slice(&src[..n]);
    }
}

/// The first `n` (at most [`LANES`]) values of `src` into `dst`, as [`load`].
#[inline(always)]
fn store(dst: &mut [f32], src: &[f32; LANES], n: usize) {
    if n == LANES {
        dst[..LANES].copy_from_slice(src);
    } else {
        dst[..n].copy_from_slice(&src[..n]);
    }
}

/// `B^T d B` of one patch, lane by lane (`d[4r + c]` = row `r`, column `c`).
#[inline(always)]
fn input_transform(d: &[[f32; LANES]; XI]) -> [[f32; LANES]; XI] {
    let mut e = [[0f32; LANES]; XI];
    for c in 0..4 {
        for l in 0..LANES {
            let (d0, d1, d2, d3) = (d[c][l], d[4 + c][l], d[8 + c][l], d[12 + c][l]);
            e[c][l] = d0 - d2;
            e[4 + c][l] = d1 + d2;
            e[8 + c][l] = d2 - d1;
            e[12 + c][l] = d1 - d3;
        }
    }
    let mut v = [[0f32; LANES]; XI];
    for r in 0..4 {
        let q = 4 * r;
        for l in 0..LANES {
            let (e0, e1, e2, e3) = (e[q][l], e[q + 1][l], e[q + 2][l], e[q + 3][l]);
            v[q][l] = e0 - e2;
            v[q + 1][l] = e1 + e2;
            v[q + 2][l] = e2 - e1;
            v[q + 3][l] = e1 - e3;
        }
    }
    v
}

/// `A gy A^T` of one 2x2 tile `[g00, g01, g10, g11]`, lane by lane (`[4a + b]`).
#[inline(always)]
fn grad_transform(q: &[[f32; LANES]; 4]) -> [[f32; LANES]; XI] {
    // Rows: A applied to the two rows of the tile, for each of its two columns.
    let mut r = [[0f32; LANES]; 8];
    for j in 0..2 {
        for l in 0..LANES {
            let (g0, g1) = (q[j][l], q[2 + j][l]);
            r[j][l] = g0;
            r[2 + j][l] = g0 + g1;
            r[4 + j][l] = g0 - g1;
            r[6 + j][l] = -g1;
        }
    }
    let mut y = [[0f32; LANES]; XI];
    for a in 0..4 {
        for l in 0..LANES {
            let (r0, r1) = (r[2 * a][l], r[2 * a + 1][l]);
            y[4 * a][l] = r0;
            y[4 * a + 1][l] = r0 + r1;
            y[4 * a + 2][l] = r0 - r1;
            y[4 * a + 3][l] = -r1;
        }
    }
    y
}

/// `A^T m A` of one tile's products, lane by lane: `[y00, y01, y10, y11]`.
#[inline(always)]
fn output_transform(m: &[[f32; LANES]; XI]) -> [[f32; LANES]; 4] {
    let mut s = [[0f32; LANES]; 8];
    for c in 0..4 {
        for l in 0..LANES {
            let (m0, m1, m2, m3) = (m[c][l], m[4 + c][l], m[8 + c][l], m[12 + c][l]);
            s[c][l] = m0 + m1 + m2;
            s[4 + c][l] = m1 - m2 - m3;
        }
    }
    let mut y = [[0f32; LANES]; 4];
    for i in 0..2 {
        let q = 4 * i;
        for l in 0..LANES {
            let (s0, s1, s2, s3) = (s[q][l], s[q + 1][l], s[q + 2][l], s[q + 3][l]);
            y[2 * i][l] = s0 + s1 + s2;
            y[2 * i + 1][l] = s1 - s2 - s3;
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::super::{conv_forward, geom};
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rand_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
    }

    /// Largest difference relative to the largest magnitude of `want`.
    fn rel_err(got: &[f32], want: &[f32]) -> f32 {
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let d = got
            .iter()
            .zip(want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        d / scale.max(f32::MIN_POSITIVE)
    }

    /// GIVEN random maps (a channel count that is not a multiple of 8, a ReLU on the input),
    /// WHEN the transforms run as this CPU dispatches them (AVX2 where it has it) and as the
    /// portable lanes, THEN they agree bit for bit.
    #[test]
    fn the_dispatched_transforms_are_the_portable_ones_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (b, h, w, cin, cout) = (2, 9, 7, 21, 19);
        let g = geom(&[b, h, w, cin], 3, 1, 1);
        let x = rand_vec(&mut rng, b * h * w * cin);
        let bias = rand_vec(&mut rng, cout);
        let ctx = Ctx {
            x: &x,
            g: &g,
            relu: true,
            u: &[],
            bias: Some(&bias),
            cout,
            plan: Plan::new(&g, cout),
        };
        let (th, tw) = (ctx.plan.th, ctx.plan.tw);
        for bi in 0..b {
            for ty in 0..th {
                let (mut a, mut p) = (vec![0f32; tw * XI * cin], vec![1f32; tw * XI * cin]);
                ctx.input_row(bi, ty, &mut a);
                ctx.input_row_lanes(bi, ty, &mut p);
                assert_eq!(a, p, "input row {ty} of image {bi}");
            }
        }
        let gy = rand_vec(&mut rng, b * g.pixels() * cout);
        for ty in 0..th {
            let (mut a, mut p) = (vec![0f32; tw * XI * cout], vec![1f32; tw * XI * cout]);
            ctx.grad_row(&gy, 1, ty, &mut a);
            ctx.grad_row_lanes(&gy, 1, ty, &mut p);
            assert_eq!(a, p, "gradient row {ty}");
        }
        let nt = th * tw;
        let m = rand_vec(&mut rng, XI * nt * cout);
        for ty in 0..th {
            let rows = (g.ho - 2 * ty).min(2);
            let (mut a, mut p) = (
                vec![0f32; rows * g.wo * cout],
                vec![1f32; rows * g.wo * cout],
            );
            ctx.output_row(&m, nt, ty * tw, &mut a);
            ctx.output_row_lanes(&m, nt, ty * tw, &mut p);
            assert_eq!(a, p, "output row {ty}");
        }
    }

    /// GIVEN random inputs (odd and even maps, channel counts that are not multiples of 8),
    /// WHEN convolved by Winograd (both work splits) and by the direct im2col path,
    /// THEN they agree within 1e-5 of the output's scale.
    #[test]
    fn matches_the_direct_convolution() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (b, h, w, cin, cout, relu) in [
            (1, 7, 7, 16, 8, true),
            (2, 14, 14, 20, 13, false),
            (1, 5, 9, 33, 17, true),
            (3, 8, 6, 64, 64, true),
            (1, 1, 1, 16, 3, false),
            (2, 28, 3, 19, 24, true),
        ] {
            let g = geom(&[b, h, w, cin], 3, 1, 1);
            let x = rand_vec(&mut rng, b * h * w * cin);
            let packed = rand_vec(&mut rng, 9 * cin * cout);
            let bias = rand_vec(&mut rng, cout);
            let v = View::dense(&g);
            let want = conv_forward(&x, v, &g, relu, &packed, &bias);
            let u = transform_kernel(&packed, cin, cout);
            for by_block in [false, true] {
                let mut got = vec![f32::NAN; want.len()];
                conv3x3_split(&x, &g, relu, &u, Some(&bias), cout, &mut got, by_block);
                let e = rel_err(&got, &want);
                assert!(
                    e < 1e-5,
                    "{b}x{h}x{w}x{cin} -> {cout} (by block {by_block}): {e}"
                );
            }
            let mut a = vec![0f32; want.len()];
            let mut c = vec![0f32; want.len()];
            conv3x3_split(&x, &g, relu, &u, Some(&bias), cout, &mut a, false);
            conv3x3_split(&x, &g, relu, &u, Some(&bias), cout, &mut c, true);
            assert_eq!(a, c, "the split changes no number");
        }
    }

    /// GIVEN random inputs and output gradients (odd maps, odd channel counts),
    /// WHEN the weight and bias gradients are computed by Winograd and by the direct path,
    /// THEN they agree within 1e-5 of the gradient's scale.
    #[test]
    fn weight_gradient_matches_the_direct_path() {
        use super::super::ConvBwd;
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for (b, h, w, cin, cout, relu) in [
            (1, 7, 7, 16, 8, true),
            (2, 14, 14, 20, 13, false),
            (1, 5, 9, 33, 17, true),
            (3, 9, 6, 64, 40, true),
            (2, 1, 1, 16, 3, false),
        ] {
            let g = geom(&[b, h, w, cin], 3, 1, 1);
            let x = rand_vec(&mut rng, b * h * w * cin);
            let gy = rand_vec(&mut rng, b * h * w * cout);
            let packed = rand_vec(&mut rng, 9 * cin * cout);
            let v = View::dense(&g);
            let bwd = ConvBwd {
                k: 3,
                stride: 1,
                pad: 1,
                relu_input: relu,
                need_gx: false,
            };
            let want = bwd.run(&x, v, &packed, &gy, &g, cout);
            let got = weight_grad(&x, &g, relu, &gy, cout);
            assert_eq!(got.len(), want.len());
            let nw = 9 * cin * cout;
            let e = rel_err(&got[..nw], &want[..nw]);
            assert!(e < 1e-5, "{b}x{h}x{w}x{cin} -> {cout}: kernel gradient {e}");
            let e = rel_err(&got[nw..], &want[nw..]);
            assert!(e < 1e-5, "{b}x{h}x{w}x{cin} -> {cout}: bias gradient {e}");
        }
    }

    #[test]
    fn fits_only_3x3_stride_1_padding_1_with_enough_channels() {
        assert!(fits(&geom(&[1, 8, 8, 16], 3, 1, 1)));
        assert!(!fits(&geom(&[1, 8, 8, 15], 3, 1, 1)));
        assert!(!fits(&geom(&[1, 8, 8, 64], 3, 2, 1)));
        assert!(!fits(&geom(&[1, 8, 8, 64], 3, 1, 0)));
        assert!(!fits(&geom(&[1, 8, 8, 64], 5, 1, 1)));
    }
}
