//! The custom NHWC convolution / pooling ops against Candle's own ops and finite differences.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vision::kernels::{
    ChainConv, ConvSpec, StackConv, conv_pool_chain_nhwc, conv_stack_nhwc, conv2d_nhwc,
    conv2d_nhwc_oihw, max_pool2x2_nhwc,
};

mod common;
use common::{largest_magnitude, max_abs_diff};

fn rand_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
}

/// Random 3x3 kernels `[Cout, Cin, 3, 3]` and biases `[Cout]`, one pair per `(Cin, Cout)`,
/// drawn in that order (kernel, then bias).
fn random_3x3_params(
    rng: &mut ChaCha8Rng,
    layers: impl Iterator<Item = (usize, usize)>,
) -> Vec<(Var, Var)> {
    layers
        .map(|(cin, cout)| {
            (
                Var::from_vec(
                    rand_vec(rng, 9 * cin * cout),
                    (cout, cin, 3, 3),
                    &Device::Cpu,
                )
                .unwrap(),
                Var::from_vec(rand_vec(rng, cout), cout, &Device::Cpu).unwrap(),
            )
        })
        .collect()
}

/// Largest `|a - b|` relative to the largest magnitude of `b` (which must not be all zero).
fn relative_diff(a: &Tensor, b: &Tensor) -> f32 {
    let scale = largest_magnitude(b);
    assert!(scale > 0.0, "nothing to compare against: all zero");
    max_abs_diff(a, b) / scale
}

/// The gradients of `sum(got * r)` and `sum(want * r)` for one random `r` (seeded): every
/// output element weighted differently, so a misplaced gradient shows.
fn backward_weighted(
    got: &Tensor,
    want: &Tensor,
    seed: u64,
) -> (
    candle_core::backprop::GradStore,
    candle_core::backprop::GradStore,
) {
    let r = Tensor::from_vec(
        rand_vec(&mut ChaCha8Rng::seed_from_u64(seed), want.elem_count()),
        want.dims(),
        &Device::Cpu,
    )
    .unwrap();
    let grads = |t: &Tensor| (t * &r).unwrap().sum_all().unwrap().backward().unwrap();
    (grads(got), grads(want))
}

/// A `[B, 3, H, W]` input of random values for a conv / max-pool chain.
fn random_nchw_input(rng: &mut ChaCha8Rng, b: usize, h: usize, w: usize) -> Var {
    Var::from_vec(rand_vec(rng, b * 3 * h * w), (b, 3, h, w), &Device::Cpu).unwrap()
}

/// The chain of `params` with `(stride, pool after)` per layer, padding 1.
fn chain_of<'a>(params: &'a [(Var, Var)], layers: &[(usize, bool)]) -> Vec<ChainConv<'a>> {
    params
        .iter()
        .zip(layers)
        .map(|((w, bias), &(stride, pool))| ChainConv {
            w,
            b: bias,
            stride,
            pad: 1,
            pool,
        })
        .collect()
}

/// The same chain as per-layer ops: `conv2d_nhwc_oihw` (ReLU on every input but the first)
/// and `max_pool2x2_nhwc`.
fn per_layer_ops(x: &Tensor, params: &[(Var, Var)], layers: &[(usize, bool)]) -> Tensor {
    let mut y = x.clone();
    for (i, ((w, bias), &(stride, pool))) in params.iter().zip(layers).enumerate() {
        let spec = ConvSpec {
            stride,
            pad: 1,
            relu_input: i > 0,
        };
        y = conv2d_nhwc_oihw(&y, w, bias, spec).unwrap();
        if pool {
            y = max_pool2x2_nhwc(&y).unwrap();
        }
    }
    y
}

/// Candle reference: (ReLU +) NCHW conv2d + bias, returned as NHWC.
fn reference(x_nchw: &Tensor, w_oikk: &Tensor, b: &Tensor, spec: ConvSpec) -> Tensor {
    let cout = b.dim(0).unwrap();
    let x = if spec.relu_input {
        x_nchw.relu().unwrap()
    } else {
        x_nchw.clone()
    };
    let y = x
        .conv2d(w_oikk, spec.pad, spec.stride, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap())
        .unwrap();
    y.permute((0, 2, 3, 1)).unwrap()
}

struct Case {
    b: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
    spec: ConvSpec,
}

const CASES: [Case; 8] = [
    Case {
        b: 2,
        cin: 3,
        cout: 4,
        h: 9,
        w: 11,
        k: 3,
        spec: ConvSpec {
            stride: 2,
            pad: 1,
            relu_input: false,
        },
    },
    Case {
        b: 1,
        cin: 5,
        cout: 7,
        h: 8,
        w: 8,
        k: 3,
        spec: ConvSpec {
            stride: 1,
            pad: 1,
            relu_input: true,
        },
    },
    Case {
        b: 3,
        cin: 4,
        cout: 2,
        h: 7,
        w: 6,
        k: 3,
        spec: ConvSpec {
            stride: 1,
            pad: 0,
            relu_input: false,
        },
    },
    Case {
        b: 2,
        cin: 6,
        cout: 5,
        h: 10,
        w: 9,
        k: 1,
        spec: ConvSpec {
            stride: 1,
            pad: 0,
            relu_input: true,
        },
    },
    Case {
        b: 2,
        cin: 2,
        cout: 3,
        h: 12,
        w: 12,
        k: 5,
        spec: ConvSpec {
            stride: 3,
            pad: 2,
            relu_input: false,
        },
    },
    // Fewer output pixels (2x2) than the minimum tile.
    Case {
        b: 2,
        cin: 3,
        cout: 2,
        h: 3,
        w: 4,
        k: 3,
        spec: ConvSpec {
            stride: 2,
            pad: 1,
            relu_input: true,
        },
    },
    // A tall-thin image with more output pixels than one tile (tile = 2^18 / kkc rows).
    Case {
        b: 2,
        cin: 1,
        cout: 3,
        h: 200,
        w: 190,
        k: 3,
        spec: ConvSpec {
            stride: 1,
            pad: 1,
            relu_input: true,
        },
    },
    // A deep layer on a larger map: several forward tiles (2^18 / kkc = 113 pixels, at
    // least 256) and several backward tiles (at least 1024 pixels), as VGG's 512-channel
    // layers have.
    Case {
        b: 2,
        cin: 256,
        cout: 3,
        h: 33,
        w: 40,
        k: 3,
        spec: ConvSpec {
            stride: 1,
            pad: 1,
            relu_input: true,
        },
    },
];

struct Inputs {
    x_nchw: Tensor,
    w_oikk: Var,
    b: Var,
    x_var: Var, // NHWC contiguous, as a Var so that its gradient is computed
}

fn inputs(c: &Case, seed: u64) -> Inputs {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dev = Device::Cpu;
    let x_nchw = Tensor::from_vec(
        rand_vec(&mut rng, c.b * c.cin * c.h * c.w),
        (c.b, c.cin, c.h, c.w),
        &dev,
    )
    .unwrap();
    let w = Tensor::from_vec(
        rand_vec(&mut rng, c.cout * c.cin * c.k * c.k),
        (c.cout, c.cin, c.k, c.k),
        &dev,
    )
    .unwrap();
    let b = Tensor::from_vec(rand_vec(&mut rng, c.cout), c.cout, &dev).unwrap();
    let x_var =
        Var::from_tensor(&x_nchw.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap()).unwrap();
    Inputs {
        x_nchw,
        w_oikk: Var::from_tensor(&w).unwrap(),
        b: Var::from_tensor(&b).unwrap(),
        x_var,
    }
}

fn ours(x_nhwc: &Tensor, w_oikk: &Tensor, b: &Tensor, spec: ConvSpec) -> Tensor {
    let w = w_oikk.permute((2, 3, 1, 0)).unwrap();
    conv2d_nhwc(x_nhwc, &w, b, spec).unwrap()
}

#[test]
fn forward_matches_candle_conv2d_for_contiguous_and_strided_inputs() {
    for (i, c) in CASES.iter().enumerate() {
        let inp = inputs(c, i as u64);
        let want = reference(&inp.x_nchw, &inp.w_oikk, &inp.b, c.spec);
        // contiguous NHWC input
        let got = ours(&inp.x_var, &inp.w_oikk, &inp.b, c.spec);
        assert_eq!(got.dims(), want.dims(), "case {i}");
        let d = max_abs_diff(&got, &want);
        assert!(d < 1e-4, "case {i}: contiguous input differs by {d}");
        // NCHW tensor viewed as NHWC (strided; the first layer of every model)
        let got = ours(
            &inp.x_nchw.permute((0, 2, 3, 1)).unwrap(),
            &inp.w_oikk,
            &inp.b,
            c.spec,
        );
        let d = max_abs_diff(&got, &want);
        assert!(d < 1e-4, "case {i}: strided input differs by {d}");
    }
}

#[test]
fn kernel_in_pytorch_layout_gives_the_permuted_kernels_numbers_bit_for_bit() {
    for (i, c) in CASES.iter().enumerate() {
        let inp = inputs(c, 200 + i as u64);
        let run = |oihw: bool| {
            // A fresh graph each time: the same variables, the same random output weights.
            let y = if oihw {
                conv2d_nhwc_oihw(&inp.x_var, &inp.w_oikk, &inp.b, c.spec).unwrap()
            } else {
                ours(&inp.x_var, &inp.w_oikk, &inp.b, c.spec)
            };
            let r = Tensor::from_vec(
                rand_vec(&mut ChaCha8Rng::seed_from_u64(12), y.elem_count()),
                y.dims(),
                &Device::Cpu,
            )
            .unwrap();
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let grads: Vec<Vec<f32>> = [inp.x_var.as_tensor(), &inp.w_oikk, &inp.b]
                .iter()
                .map(|v| flat(g.get(v).unwrap()))
                .collect();
            (flat(&y), grads)
        };
        let (y_perm, g_perm) = run(false);
        let (y_oihw, g_oihw) = run(true);
        assert_eq!(y_perm, y_oihw, "case {i}: output");
        for (n, (a, b)) in ["input", "weight", "bias"]
            .iter()
            .zip(g_perm.iter().zip(&g_oihw))
        {
            assert_eq!(a, b, "case {i}: {n} gradient");
        }
    }
}

#[test]
fn gradients_match_candle_backprop() {
    for (i, c) in CASES.iter().enumerate() {
        if c.spec.stride > 1 && c.h % c.spec.stride != c.w % c.spec.stride {
            // Candle 0.11.1's conv2d backward derives conv_transpose2d's output padding from
            // the height only and uses it for both axes, so it fails ("shape mismatch in add")
            // when H and W differ in parity under a stride. Our op is checked against finite
            // differences for this case instead.
            continue;
        }
        let inp = inputs(c, 100 + i as u64);
        let want = reference(&inp.x_nchw, &inp.w_oikk, &inp.b, c.spec);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let r = Tensor::from_vec(
            rand_vec(&mut rng, want.elem_count()),
            want.dims(),
            &Device::Cpu,
        )
        .unwrap();

        // Candle: gradient w.r.t. an NCHW variable.
        let x_nchw_var = Var::from_tensor(&inp.x_nchw).unwrap();
        let loss_ref = (reference(&x_nchw_var, &inp.w_oikk, &inp.b, c.spec) * &r)
            .unwrap()
            .sum_all()
            .unwrap();
        let g_ref = loss_ref.backward().unwrap();
        let loss = (ours(&inp.x_var, &inp.w_oikk, &inp.b, c.spec) * &r)
            .unwrap()
            .sum_all()
            .unwrap();
        let g = loss.backward().unwrap();

        let gx_ref = g_ref
            .get(&x_nchw_var)
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap();
        let gx = g.get(&inp.x_var).expect("input gradient");
        let d = max_abs_diff(gx, &gx_ref);
        assert!(d < 1e-3, "case {i}: input gradient differs by {d}");
        for (name, v) in [("weight", &inp.w_oikk), ("bias", &inp.b)] {
            let want = g_ref.get(v).unwrap();
            let got = g
                .get(v)
                .unwrap_or_else(|| panic!("case {i}: no {name} gradient"));
            let scale = largest_magnitude(want).max(1.0);
            let d = max_abs_diff(got, want) / scale;
            assert!(
                d < 1e-4,
                "case {i}: {name} gradient differs by {d} (relative)"
            );
        }
    }
}

#[test]
fn gradients_match_finite_differences() {
    // Without ReLU the convolution is linear in each argument, so central differences are exact
    // up to f32 rounding; with ReLU we stay away from kinks by using a small step.
    for (i, c) in CASES.iter().take(6).enumerate() {
        let inp = inputs(c, 200 + i as u64);
        let out_dims = ours(&inp.x_var, &inp.w_oikk, &inp.b, c.spec)
            .dims()
            .to_vec();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let r = Tensor::from_vec(
            rand_vec(&mut rng, out_dims.iter().product()),
            out_dims,
            &Device::Cpu,
        )
        .unwrap();
        let loss_of = |x: &Tensor, w: &Tensor, b: &Tensor| -> f64 {
            let y = ours(x, w, b, c.spec)
                .to_dtype(candle_core::DType::F64)
                .unwrap();
            (y * r.to_dtype(candle_core::DType::F64).unwrap())
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let loss = (ours(&inp.x_var, &inp.w_oikk, &inp.b, c.spec) * &r)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let eps = 1e-3f32;
        for (which, var) in [(0, &inp.x_var), (1, &inp.w_oikk), (2, &inp.b)] {
            let g = grads
                .get(var)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let base = var.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for _ in 0..6 {
                let j = rng.gen_range(0..base.len());
                let bump = |delta: f32| {
                    let mut v = base.clone();
                    v[j] += delta;
                    let t = Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap();
                    match which {
                        0 => loss_of(&t, &inp.w_oikk, &inp.b),
                        1 => loss_of(&inp.x_var, &t, &inp.b),
                        _ => loss_of(&inp.x_var, &inp.w_oikk, &t),
                    }
                };
                let fd = (bump(eps) - bump(-eps)) / (2.0 * eps as f64);
                let tol = 2e-2 * fd.abs().max(1.0);
                assert!(
                    (fd - g[j] as f64).abs() < tol,
                    "case {i}, arg {which}, element {j}: analytic {} vs finite difference {fd}",
                    g[j]
                );
            }
        }
    }
}

#[test]
fn first_layer_input_gets_no_gradient() {
    // An input that does not track gradients must not be given one (the op skips that work).
    let c = &CASES[0];
    let inp = inputs(c, 1);
    let y = ours(
        &inp.x_nchw.permute((0, 2, 3, 1)).unwrap(),
        &inp.w_oikk,
        &inp.b,
        c.spec,
    );
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(&inp.x_nchw).is_none());
    assert!(g.get(&inp.w_oikk).is_some());
}

#[test]
fn max_pool_matches_candle_forward_and_brute_force_backward() {
    // The backward pass is checked against a brute-force loop, not against Candle: Candle
    // 0.11.1's max_pool2d backward (backprop.rs, Op::MaxPool2D) multiplies the gradient by
    // avg_pool(mask) = 1/4 where it should divide by the number of maxima, so its gradients
    // are 4x too small (measured: [0, 0.25, ...] where PyTorch gives [0, 1, ...]).
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for (b, c, h, w) in [(2, 3, 8, 6), (1, 4, 7, 9)] {
        let xs = rand_vec(&mut rng, b * c * h * w);
        let x = Tensor::from_vec(xs.clone(), (b, c, h, w), &Device::Cpu).unwrap();
        let want = x.max_pool2d(2).unwrap();
        let xn = Var::from_tensor(&x.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap()).unwrap();
        let got = max_pool2x2_nhwc(&xn).unwrap();
        assert_eq!(got.dims(), [b, h / 2, w / 2, c]);
        assert!(max_abs_diff(&got.permute((0, 3, 1, 2)).unwrap(), &want) == 0.0);
        let rv = rand_vec(&mut rng, want.elem_count());
        let r = Tensor::from_vec(rv.clone(), want.dims(), &Device::Cpu).unwrap();
        let g = (got * r.permute((0, 2, 3, 1)).unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g = g
            .get(&xn)
            .unwrap()
            .permute((0, 3, 1, 2))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // brute force, NCHW
        let (ho, wo) = (h / 2, w / 2);
        let mut gx = vec![0f32; xs.len()];
        for bi in 0..b {
            for ci in 0..c {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let at = |dy: usize, dx: usize| {
                            ((bi * c + ci) * h + 2 * oy + dy) * w + 2 * ox + dx
                        };
                        let mut best = at(0, 0);
                        for (dy, dx) in [(0, 1), (1, 0), (1, 1)] {
                            if xs[at(dy, dx)] > xs[best] {
                                best = at(dy, dx);
                            }
                        }
                        gx[best] += rv[((bi * c + ci) * ho + oy) * wo + ox];
                    }
                }
            }
        }
        let d = g
            .iter()
            .zip(&gx)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            d < 1e-6,
            "max-pool gradient differs by {d} for {:?}",
            (b, c, h, w)
        );
    }
}

#[test]
fn max_pool_ties_go_to_the_first_element_like_pytorch() {
    // x = ones: PyTorch's max_pool2d backward puts the whole gradient on the window's first
    // element (row-major).
    let x = Var::from_tensor(
        &Tensor::ones((1, 2, 2, 1), candle_core::DType::F32, &Device::Cpu).unwrap(),
    )
    .unwrap();
    let g = max_pool2x2_nhwc(&x)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let gx = g
        .get(&x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(gx, [1.0, 0.0, 0.0, 0.0]);
}

#[test]
fn rejects_mismatched_shapes() {
    let dev = Device::Cpu;
    let x = Tensor::zeros((1, 5, 5, 3), candle_core::DType::F32, &dev).unwrap();
    let w = Tensor::zeros((3, 3, 4, 8), candle_core::DType::F32, &dev).unwrap(); // Cin 4 != 3
    let b = Tensor::zeros(8, candle_core::DType::F32, &dev).unwrap();
    let spec = ConvSpec {
        stride: 1,
        pad: 1,
        relu_input: false,
    };
    assert!(conv2d_nhwc(&x, &w, &b, spec).is_err());
    let x64 = x.to_dtype(candle_core::DType::F64).unwrap();
    let w = Tensor::zeros((3, 3, 3, 8), candle_core::DType::F32, &dev).unwrap();
    assert!(conv2d_nhwc(&x64, &w, &b, spec).is_err());
}

/// A three-layer chain (mixed strides, odd sizes) as one `conv_stack_nhwc` op and as chained
/// `conv2d_nhwc` ops: same output, same gradients for every kernel, bias and the input.
#[test]
fn conv_stack_matches_the_chain_of_single_convolutions() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (b, h, w) = (3, 13, 10);
    let layers = [(3usize, 5usize, 2usize), (5, 6, 1), (6, 4, 2)];
    let x_nchw = Var::from_vec(
        rand_vec(&mut rng, b * 3 * h * w),
        (b, 3, h, w),
        &Device::Cpu,
    )
    .unwrap();
    let params = random_3x3_params(&mut rng, layers.iter().map(|l| (l.0, l.1)));
    let ws: Vec<Tensor> = params
        .iter()
        .map(|(w, _)| w.permute((2, 3, 1, 0)).unwrap().contiguous().unwrap())
        .collect();
    let x = x_nchw.permute((0, 2, 3, 1)).unwrap();

    let mut chain = x.clone();
    for (i, ((_, bias), w)) in params.iter().zip(&ws).enumerate() {
        let spec = ConvSpec {
            stride: layers[i].2,
            pad: 1,
            relu_input: i > 0,
        };
        chain = conv2d_nhwc(&chain, w, bias, spec).unwrap();
    }
    // The stack takes the kernels in their own layout, the chain permuted.
    let convs: Vec<StackConv> = params
        .iter()
        .zip(&layers)
        .map(|((w, bias), l)| StackConv {
            w,
            b: bias,
            stride: l.2,
            pad: 1,
        })
        .collect();
    let stacked = conv_stack_nhwc(&x, &convs).unwrap();
    assert_eq!(stacked.dims(), chain.dims());
    assert!(max_abs_diff(&stacked, &chain) < 1e-5);

    let r = Tensor::from_vec(
        rand_vec(&mut rng, chain.elem_count()),
        chain.dims(),
        &Device::Cpu,
    )
    .unwrap();
    let g_chain = (chain * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g_stack = (stacked * &r)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let mut checked = 0;
    for v in params
        .iter()
        .flat_map(|(w, b)| [w.as_tensor(), b.as_tensor()])
        .chain([x_nchw.as_tensor()])
    {
        let want = g_chain.get(v).expect("chain gradient");
        let got = g_stack.get(v).expect("stack gradient");
        assert!(
            max_abs_diff(got, want) < 1e-4,
            "gradient of {:?} differs",
            v.dims()
        );
        checked += 1;
    }
    assert_eq!(checked, 7);

    // Without gradients it is the plain chain; a kernel that does not fit is refused.
    let plain = conv_stack_nhwc(
        &x_nchw.as_tensor().detach().permute((0, 2, 3, 1)).unwrap(),
        &convs,
    );
    assert!(plain.is_ok());
    let bad = [convs[0], convs[2]];
    let err = conv_stack_nhwc(&x, &bad).unwrap_err().to_string();
    assert!(err.contains("layer 1"), "{err}");
}

/// A chain whose layers are wide enough for Winograd F(2x2, 3x3) (16 or more input channels:
/// the forward pass and input gradient; 128 or more in and out: the kernel gradient too), on
/// odd maps (15x13, pooled to 7x6 and 3x3) and channel counts that are not multiples of 8, as
/// `conv_pool_chain_nhwc` and as the per-layer ops (the direct path): output and every
/// gradient within 1e-4 of the tensor's largest magnitude.
#[test]
fn conv_pool_chain_with_winograd_layers_matches_the_per_layer_ops() {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let (b, h, w) = (2, 15, 13);
    // (cin, cout, pool after)
    let layers = [
        (3usize, 16usize, true),
        (16, 20, false),
        (20, 129, false),
        (129, 130, true),
        (130, 9, false),
    ];
    let x_nchw = random_nchw_input(&mut rng, b, h, w);
    let params = random_3x3_params(&mut rng, layers.iter().map(|l| (l.0, l.1)));
    let shape: Vec<(usize, bool)> = layers.iter().map(|l| (1, l.2)).collect();
    let chain = chain_of(&params, &shape);
    let x = x_nchw.permute((0, 2, 3, 1)).unwrap();
    let want = per_layer_ops(&x, &params, &shape);
    let got = conv_pool_chain_nhwc(&x, &chain).unwrap();
    assert_eq!(got.dims(), want.dims());
    let d = relative_diff(&got, &want);
    assert!(d < 1e-4, "output differs by {d} (relative)");
    let (g_got, g_want) = backward_weighted(&got, &want, 32);
    for (i, (w, bias)) in params.iter().enumerate() {
        for (name, v) in [("kernel", w), ("bias", bias)] {
            let d = relative_diff(g_got.get(v).unwrap(), g_want.get(v).unwrap());
            assert!(
                d < 1e-4,
                "layer {i}: {name} gradient differs by {d} (relative)"
            );
        }
    }
    let d = relative_diff(g_got.get(&x_nchw).unwrap(), g_want.get(&x_nchw).unwrap());
    assert!(d < 1e-4, "input gradient differs by {d} (relative)");
}

/// A four-layer conv / max-pool chain (pools after layers 0 and 2, a stride 2, odd sizes) as
/// `conv_pool_chain_nhwc` and as the per-layer ops: the same output bit for bit, and the same
/// gradients for every kernel, bias and the (NCHW, strided) input within 1e-5 of each
/// gradient's largest magnitude (the chain computes a stride-1 layer's input gradient as a
/// convolution of its output gradient, which sums in another order); with an untracked input,
/// no input gradient.
#[test]
fn conv_pool_chain_matches_the_per_layer_ops() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (b, h, w) = (2, 23, 18);
    // (cin, cout, stride, pool after)
    let layers = [
        (3usize, 6usize, 1usize, true),
        (6, 8, 1, false),
        (8, 8, 2, true),
        (8, 5, 1, false),
    ];
    let x_nchw = random_nchw_input(&mut rng, b, h, w);
    let params = random_3x3_params(&mut rng, layers.iter().map(|l| (l.0, l.1)));
    let shape: Vec<(usize, bool)> = layers.iter().map(|l| (l.2, l.3)).collect();
    let chain = chain_of(&params, &shape);
    let per_layer = |x: &Tensor| per_layer_ops(x, &params, &shape);
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for tracked_input in [true, false] {
        let x = if tracked_input {
            x_nchw.permute((0, 2, 3, 1)).unwrap()
        } else {
            x_nchw.as_tensor().detach().permute((0, 2, 3, 1)).unwrap()
        };
        let want = per_layer(&x);
        let got = conv_pool_chain_nhwc(&x, &chain).unwrap();
        assert_eq!(got.dims(), want.dims());
        assert_eq!(flat(&got), flat(&want), "output");
        let (g_got, g_want) = backward_weighted(&got, &want, 22);
        let close = |a: &Tensor, b: &Tensor, what: &str| {
            let d = relative_diff(a, b);
            assert!(d < 1e-5, "{what}: differs by {d} (relative)");
        };
        for (i, (w, bias)) in params.iter().enumerate() {
            for (name, v) in [("kernel", w), ("bias", bias)] {
                let (a, b) = (g_got.get(v).unwrap(), g_want.get(v).unwrap());
                close(a, b, &format!("layer {i}: {name} gradient"));
            }
        }
        match (g_got.get(&x_nchw), g_want.get(&x_nchw)) {
            (Some(a), Some(b)) => {
                assert!(tracked_input);
                close(a, b, "input gradient");
            }
            (None, None) => assert!(!tracked_input),
            _ => panic!("input gradient in one and not the other"),
        }
    }
    // A kernel that does not fit its input is refused, naming the layer.
    let bad = [chain[0], chain[2]];
    let err = conv_pool_chain_nhwc(&x_nchw.permute((0, 2, 3, 1)).unwrap(), &bad)
        .unwrap_err()
        .to_string();
    assert!(err.contains("layer 1"), "{err}");
}
