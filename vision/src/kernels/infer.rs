//! Inference-only forward pass of a convolution chain on plain f32 buffers.
//!
//! No autograd graph, no Candle op per layer: the activations of a whole pass live in a
//! per-thread arena of two ping-pong buffers that grows to the largest layer once and is
//! reused by every later call (no allocation per call in steady state), each layer is
//! `conv(relu(x)) + b` with the bias as the product's initial value and the ReLU applied while
//! im2col copies (as [`super::conv2d_nhwc`] does), and the work split suits the batch:
//!
//! * at least as many images as threads: depth first, one task per image that takes it through
//!   the whole chain on one thread, tile by tile with single-threaded `gemm`s (as
//!   [`super::conv2d_nhwc`]), its activations in that thread's arena, where they stay in cache
//!   (layer by layer over a batch of 16, every layer's maps went through memory: the shipped
//!   network's batch of 16 took about 12 % longer, the 224x224 compact one about 17 %);
//! * a map large enough for several tiles per thread (VGG's layers at batch 1): the same,
//!   tile by tile;
//! * otherwise (batch 1 on the shipped network, the flying case, where every layer is one
//!   tile): the im2col of a tile is split across the threads by rows, then one `gemm` call
//!   splits the product across them (over output channels and pixels) — so a single image uses
//!   every core instead of one.
//!
//! The numbers are those of [`super::conv2d_nhwc`] chained with ReLUs (tested bit for bit):
//! the same im2col layout, the same `gemm` products; only who computes which tile differs.

use rayon::prelude::*;
use std::cell::RefCell;

use super::{Geom, View, gather_nhwc, geom, im2col, matmul_with, max_pool2x2_into, winograd};

/// One layer of [`conv_chain_relu`].
#[derive(Debug, Clone, Copy)]
pub(crate) enum InferLayer<'a> {
    /// A convolution (whose input goes through a ReLU unless it is the chain's input).
    Conv(InferConv<'a>),
    /// 2x2 max-pool, stride 2 (as [`super::max_pool2x2_nhwc`]; it commutes with the ReLU).
    Pool,
}

/// A convolution of [`conv_chain_relu`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct InferConv<'a> {
    /// Kernel, `[K, K, Cin, Cout]` row-major; with `winograd`, its transform
    /// `[16, Cin, Cout]` ([`super::winograd_kernel`]).
    pub w: &'a [f32],
    /// Bias, `[Cout]`.
    pub b: &'a [f32],
    /// Kernel size.
    pub k: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both axes, both sides).
    pub pad: usize,
    /// Computed by Winograd F(2x2, 3x3) (the `winograd` module; VGG-16 only): a layer that
    /// fits it (kernel 3, stride 1, padding 1, enough input channels) and is not the chain's
    /// first. The shipped and compact networks leave it `false`.
    pub winograd: bool,
}

#[derive(Default)]
struct Arena {
    /// Ping-pong activation buffers.
    act: [Vec<f32>; 2],
    /// Shared im2col buffer of the few-images path.
    col: Vec<f32>,
    /// The input gathered into contiguous NHWC.
    input: Vec<f32>,
}

thread_local! {
    static ARENA: RefCell<Arena> = RefCell::new(Arena::default());
    /// The last layer's output of a depth-first batch (the images' passes use their threads'
    /// arenas).
    static BATCH_OUT: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// `relu(conv_n(... relu(conv_0(x))))` for an input view `v` of `x` with `dims`
/// `[B, H, W, Cin]`: calls `f` with the last layer's output, contiguous `[B, Ho, Wo, Cout]`,
/// and its `(Ho, Wo, Cout)`. Layers must fit (checked by the caller: `Cin` of each layer is
/// the `Cout` of the one before, kernels no larger than the padded input).
pub(crate) fn conv_chain_relu<R>(
    x: &[f32],
    v: View,
    dims: [usize; 4],
    layers: &[InferLayer],
    f: impl FnOnce(&[f32], (usize, usize, usize)) -> R,
) -> R {
    let threads = rayon::current_num_threads().max(1);
    let [b, h, w, c] = dims;
    if threads > 1 && b >= threads && !layers.is_empty() {
        // Depth first: each image goes through the whole chain on one thread, its activations
        // in that thread's arena (they stay in its cache), rather than every layer over the
        // whole batch. The same tiles and single-threaded products as the layer-by-layer
        // split over images, so the same numbers.
        let (ho, wo, co) = chain_out(dims, layers);
        let per = ho * wo * co;
        return BATCH_OUT.with(|cell| {
            let mut buf = cell.borrow_mut();
            grow(&mut buf, b * per);
            let all = &mut buf[..b * per];
            all.par_chunks_mut(per.max(1))
                .enumerate()
                .for_each(|(i, o)| {
                    let vi = View {
                        off: v.off + i * v.sb,
                        ..v
                    };
                    run_chain(x, vi, [1, h, w, c], layers, true, |last, _| {
                        o.copy_from_slice(last)
                    });
                });
            f(all, (ho, wo, co))
        });
    }
    run_chain(x, v, dims, layers, false, f)
}

/// `(Ho, Wo, Cout)` of the last layer of `layers` on an input of `dims`.
fn chain_out(dims: [usize; 4], layers: &[InferLayer]) -> (usize, usize, usize) {
    let [b, mut h, mut w, mut c] = dims;
    for layer in layers {
        match layer {
            InferLayer::Pool => (h, w) = (h / 2, w / 2),
            InferLayer::Conv(l) => {
                let g = geom(&[b, h, w, c], l.k, l.stride, l.pad);
                (h, w, c) = (g.ho, g.wo, l.b.len());
            }
        }
    }
    (h, w, c)
}

/// [`conv_chain_relu`] layer by layer; `serial`: all of it on this thread (one image of a
/// depth-first batch).
fn run_chain<R>(
    x: &[f32],
    v: View,
    dims: [usize; 4],
    layers: &[InferLayer],
    serial: bool,
    f: impl FnOnce(&[f32], (usize, usize, usize)) -> R,
) -> R {
    ARENA.with(|cell| {
        let mut arena = cell.borrow_mut();
        let Arena { act, col, input } = &mut *arena;
        let [b, mut h, mut w, mut cin] = dims;
        // A strided input (an NCHW tensor seen as NHWC) is gathered into NHWC once: im2col
        // then copies whole pixel runs instead of single values.
        let (x, v) = if !v.is_dense(&geom(&dims, 1, 1, 0)) {
            let n = b * h * w * cin;
            grow(input, n);
            gather_nhwc(x, v, dims, &mut input[..n]);
            let g = geom(&dims, 1, 1, 0);
            (&input[..n], View::dense(&g))
        } else {
            (x, v)
        };
        let mut cur: Option<usize> = None; // index of the buffer holding the input
        for layer in layers {
            let dst = cur.map_or(0, |c| 1 - c);
            let l = match layer {
                InferLayer::Conv(l) => l,
                InferLayer::Pool => {
                    let (ho, wo) = (h / 2, w / 2);
                    let n = b * ho * wo * cin;
                    grow(&mut act[dst], n);
                    let (a0, a1) = act.split_at_mut(1);
                    let (src, out) = if dst == 0 {
                        (&a1[0][..], &mut a0[0][..n])
                    } else {
                        (&a0[0][..], &mut a1[0][..n])
                    };
                    match cur {
                        None => max_pool2x2_into(x, [b, h, w, cin], out, serial),
                        Some(_) => max_pool2x2_into(src, [b, h, w, cin], out, serial),
                    }
                    cur = Some(dst);
                    (h, w) = (ho, wo);
                    continue;
                }
            };
            let cout = l.b.len();
            let g = geom(&[b, h, w, cin], l.k, l.stride, l.pad);
            let n = g.b * g.pixels() * cout;
            grow(&mut act[dst], n);
            let (a0, a1) = act.split_at_mut(1);
            let (src, out) = if dst == 0 {
                (&a1[0][..], &mut a0[0][..n])
            } else {
                (&a0[0][..], &mut a1[0][..n])
            };
            // The ReLU of each layer's output is applied as the next layer reads it (im2col;
            // as `conv2d_nhwc` does) and, for the last layer, in one pass before `f`.
            match cur {
                None if l.winograd => {
                    let x = &x[v.off..][..input_len(&g)]; // dense: gathered above
                    winograd::conv3x3(x, &g, false, l.w, Some(l.b), cout, out)
                }
                None => {
                    let input = LayerInput { x, v, relu: false };
                    conv_layer(input, &g, l, out, col, serial)
                }
                Some(_) if l.winograd => {
                    winograd::conv3x3(&src[..input_len(&g)], &g, true, l.w, Some(l.b), cout, out)
                }
                Some(_) => {
                    let v = View::dense(&g);
                    let input = LayerInput {
                        x: src,
                        v,
                        relu: true,
                    };
                    conv_layer(input, &g, l, out, col, serial)
                }
            }
            cur = Some(dst);
            (h, w, cin) = (g.ho, g.wo, cout);
        }
        match cur {
            Some(c) => {
                let last = &mut act[c][..b * h * w * cin];
                if last.len() >= PAR_MIN_FLOATS && !serial {
                    last.par_chunks_mut(PAR_MIN_FLOATS).for_each(relu_in_place);
                } else {
                    relu_in_place(last);
                }
                f(last, (h, w, cin))
            }
            None => {
                // No layers: the input itself (copied to contiguous NHWC).
                let n = b * h * w * cin;
                grow(&mut act[0], n);
                let out = &mut act[0][..n];
                gather_nhwc(x, v, [b, h, w, cin], out);
                f(out, (h, w, cin))
            }
        }
    })
}

/// Floats of `g`'s input (contiguous NHWC).
fn input_len(g: &Geom) -> usize {
    g.b * g.h * g.w * g.cin
}

/// (image, tile) tasks per thread from which a layer is split by task rather than inside each
/// product.
const TASKS_PER_THREAD: usize = 4;

/// Below this many f32s, a pass (im2col of a tile, a ReLU) is not worth a rayon fork-join.
const PAR_MIN_FLOATS: usize = 1 << 15;

/// Bias into every row of `ot` (`[np, cout]`), then `ot += col * w`.
fn tile_product(np: usize, kkc: usize, col: &[f32], l: &InferConv, ot: &mut [f32], par: bool) {
    let cout = l.b.len();
    for row in ot.chunks_exact_mut(cout) {
        row.copy_from_slice(l.b);
    }
    matmul_with(
        np, cout, kkc, ot, cout, true, col, kkc, 1, l.w, cout, 1, par,
    );
}

fn relu_in_place(v: &mut [f32]) {
    for x in v {
        *x = x.max(0.0);
    }
}

/// A layer's input: the map `x` seen through `v`, and whether a ReLU applies as it is read.
#[derive(Clone, Copy)]
struct LayerInput<'a> {
    x: &'a [f32],
    v: View,
    relu: bool,
}

/// One convolution of the chain into `out`; `serial`: all of it on this thread.
fn conv_layer(
    input: LayerInput,
    g: &Geom,
    l: &InferConv,
    out: &mut [f32],
    col_buf: &mut Vec<f32>,
    serial: bool,
) {
    let LayerInput {
        x,
        v,
        relu: relu_in,
    } = input;
    let cout = l.b.len();
    let (pp, kkc, tile) = (g.pixels(), g.kkc(), g.tile());
    let tile_task = |(bi, t, ot): (usize, usize, &mut [f32])| {
        let np = ot.len() / cout;
        super::with_scratch(np * kkc, |col| {
            im2col(x, v, g, bi, t * tile, np, relu_in, col);
            tile_product(np, kkc, col, l, ot, false);
        });
    };
    if serial {
        for (bi, ob) in out.chunks_exact_mut(pp * cout).enumerate() {
            for (t, ot) in ob.chunks_mut(tile * cout).enumerate() {
                tile_task((bi, t, ot));
            }
        }
        return;
    }
    let threads = rayon::current_num_threads().max(1);
    // Enough (image, tile) tasks to keep every thread busy on its own single-threaded product
    // (VGG's large maps even at batch 1): split by task; otherwise split each product.
    if g.b * pp.div_ceil(tile) >= TASKS_PER_THREAD * threads || g.b >= threads || threads == 1 {
        out.par_chunks_mut(pp * cout)
            .enumerate()
            .for_each(|(bi, ob)| {
                ob.par_chunks_mut(tile * cout)
                    .enumerate()
                    .for_each(|(t, ot)| tile_task((bi, t, ot)));
            });
        return;
    }
    // Fewer images than threads: split each tile's im2col by rows, then let one gemm call
    // split the product.
    grow(col_buf, tile * kkc);
    let rows_per_job = tile.div_ceil(2 * threads).max(1);
    for (bi, ob) in out.chunks_exact_mut(pp * cout).enumerate() {
        for (t, ot) in ob.chunks_mut(tile * cout).enumerate() {
            let np = ot.len() / cout;
            let col = &mut col_buf[..np * kkc];
            if col.len() >= PAR_MIN_FLOATS {
                col.par_chunks_mut(rows_per_job * kkc)
                    .enumerate()
                    .for_each(|(j, c)| {
                        let p0 = t * tile + j * rows_per_job;
                        im2col(x, v, g, bi, p0, c.len() / kkc, relu_in, c);
                    });
            } else {
                im2col(x, v, g, bi, t * tile, np, relu_in, col);
            }
            tile_product(np, kkc, col, l, ot, true);
        }
    }
}

/// `dst[m x n] = x[m x k] * w^T + b`, `w` `[n, k]` row-major (a PyTorch `Linear`), with an
/// optional ReLU; `dst` is overwritten. Same products as Candle's `Linear` (the bias is added
/// after the product).
pub(crate) fn linear(x: &[f32], m: usize, w: &[f32], b: &[f32], relu: bool, dst: &mut [f32]) {
    let n = b.len();
    let k = w.len().checked_div(n).unwrap_or(0);
    matmul_with(m, n, k, dst, n, false, x, k, 1, w, 1, k, true);
    for row in dst.chunks_exact_mut(n.max(1)) {
        for (d, bb) in row.iter_mut().zip(b) {
            *d += bb;
            if relu {
                *d = d.max(0.0);
            }
        }
    }
}
