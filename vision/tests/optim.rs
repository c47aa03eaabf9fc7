//! SGD with momentum and StepLR against torch.optim.SGD / StepLR.
//!
//! Reference numbers from torch 2.15.0 (CPU, float32), script:
//!
//! ```python
//! import torch
//! def run(**kw):
//!     w = torch.tensor([1.0, -2.0, 3.0], requires_grad=True)
//!     a = torch.tensor([0.5, 1.5, -0.25]); b = torch.tensor([0.1, -0.3, 0.2])
//!     opt = torch.optim.SGD([w], lr=0.1, **kw)
//!     for _ in range(3):
//!         opt.zero_grad()
//!         loss = (0.5 * a * w * w + b * w).sum()
//!         loss.backward()
//!         opt.step()
//!     return [round(float(v), 7) for v in w.detach()]
//! print(run(momentum=0.9))                                      # [0.67765, -0.378875, 3.3151844]
//! print(run(momentum=0.9, dampening=0.1, weight_decay=0.01))    # [0.688511, -0.4396867, 3.2819433]
//! print(run(momentum=0.9, nesterov=True, weight_decay=0.1))     # [0.4932551, 0.0997586, 3.2064788]
//! print(run())                                                  # [0.82885, -1.151075, 3.1691594]
//! ```

#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

use candle_core::{Device, Tensor, Var};
use vision::{Adam, AdamParams, SgdMomentum, SgdParams, StepLr};

/// `sum(0.5 a w^2 + b w)`, the script's loss.
fn loss(w: &Var, a: &Tensor, b: &Tensor) -> Tensor {
    ((w.sqr().unwrap() * a).unwrap() * 0.5)
        .unwrap()
        .add(&(w.as_tensor() * b).unwrap())
        .unwrap()
        .sum_all()
        .unwrap()
}

fn run(params: SgdParams) -> Vec<f32> {
    let dev = Device::Cpu;
    let w = Var::new(&[1.0f32, -2.0, 3.0], &dev).unwrap();
    let a = Tensor::new(&[0.5f32, 1.5, -0.25], &dev).unwrap();
    let b = Tensor::new(&[0.1f32, -0.3, 0.2], &dev).unwrap();
    let mut opt = SgdMomentum::new(vec![("w".into(), w.clone())], params).unwrap();
    for _ in 0..3 {
        opt.backward_step(&loss(&w, &a, &b)).unwrap();
    }
    w.to_vec1::<f32>().unwrap()
}

fn assert_close(got: &[f32], want: &[f32]) {
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 2e-6, "got {got:?}, torch gives {want:?}");
    }
}

const BASE: SgdParams = SgdParams {
    lr: 0.1,
    momentum: 0.9,
    dampening: 0.0,
    weight_decay: 0.0,
    nesterov: false,
};

#[test]
fn momentum_matches_torch() {
    assert_close(&run(BASE), &[0.67765, -0.378875, 3.3151844]);
}

#[test]
fn dampening_and_weight_decay_match_torch() {
    assert_close(
        &run(SgdParams {
            dampening: 0.1,
            weight_decay: 0.01,
            ..BASE
        }),
        &[0.688511, -0.4396867, 3.2819433],
    );
}

#[test]
fn nesterov_matches_torch() {
    assert_close(
        &run(SgdParams {
            nesterov: true,
            weight_decay: 0.1,
            ..BASE
        }),
        &[0.4932551, 0.0997586, 3.2064788],
    );
}

#[test]
fn plain_sgd_matches_torch() {
    assert_close(
        &run(SgdParams {
            momentum: 0.0,
            ..BASE
        }),
        &[0.82885, -1.151075, 3.1691594],
    );
}

#[test]
fn nesterov_needs_momentum_and_no_dampening() {
    let w = Var::new(&[1.0f32], &Device::Cpu).unwrap();
    assert!(
        SgdMomentum::new(
            vec![("w".into(), w.clone())],
            SgdParams {
                nesterov: true,
                momentum: 0.0,
                ..BASE
            }
        )
        .is_err()
    );
    assert!(
        SgdMomentum::new(
            vec![("w".into(), w)],
            SgdParams {
                nesterov: true,
                dampening: 0.5,
                ..BASE
            }
        )
        .is_err()
    );
}

#[test]
fn step_lr_matches_torch_step_lr() {
    // torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.5) with lr 0.1 gives, for
    // epochs 0..5: 0.1, 0.1, 0.05, 0.05, 0.025
    let s = StepLr {
        lr0: 0.1,
        gamma: 0.5,
        step_size: 2,
        start_epoch: 0,
    };
    let got: Vec<f64> = (0..5).map(|e| s.lr(e)).collect();
    for (g, w) in got.iter().zip([0.1, 0.1, 0.05, 0.05, 0.025]) {
        assert!((g - w).abs() < 1e-12, "{got:?}");
    }
    let every = StepLr {
        lr0: 0.01,
        gamma: 0.9,
        step_size: 1,
        start_epoch: 0,
    };
    assert!((every.lr(3) - 0.01 * 0.729).abs() < 1e-12);
    // A warm restart at epoch 45: the rate goes back to lr0 there and steps from it.
    let restart = StepLr {
        start_epoch: 45,
        ..every
    };
    assert!((restart.lr(44) - 0.01).abs() < 1e-12);
    assert!((restart.lr(45) - 0.01).abs() < 1e-12);
    assert!((restart.lr(48) - 0.01 * 0.729).abs() < 1e-12);
}

/// `n` values spread over [-1, 1], a different order for every `seed`.
fn spread(n: usize, seed: u32) -> Vec<f32> {
    (0..n as u32)
        .map(|i| ((i.wrapping_mul(2654435761) ^ seed) % 20001) as f32 / 10000.0 - 1.0)
        .collect()
}

#[test]
fn the_update_is_the_candle_expression_bit_for_bit() {
    // The CPU update runs in place on plain slices; it must give exactly what the Candle
    // expression (the other devices' path) gives, step after step. 40,000 elements: several
    // of the update's chunks.
    let dev = Device::Cpu;
    let n = 40_000;
    let vals = |seed: u32| spread(n, seed);
    for params in [
        BASE,
        SgdParams {
            dampening: 0.1,
            weight_decay: 0.01,
            ..BASE
        },
        SgdParams {
            nesterov: true,
            weight_decay: 0.1,
            ..BASE
        },
        SgdParams {
            momentum: 0.0,
            weight_decay: 0.05,
            ..BASE
        },
    ] {
        let w = Var::from_vec(vals(1), n, &dev).unwrap();
        let mut opt = SgdMomentum::new(vec![("w".into(), w.clone())], params).unwrap();
        let (mut v, mut buf) = (Tensor::from_vec(vals(1), n, &dev).unwrap(), None::<Tensor>);
        for step in 0..3u32 {
            let g = Tensor::from_vec(vals(10 + step), n, &dev).unwrap();
            // The fallback of `SgdMomentum::step`, written out.
            let mut d = if params.weight_decay != 0.0 {
                (&g + (&v * params.weight_decay).unwrap()).unwrap()
            } else {
                g.clone()
            };
            if params.momentum != 0.0 {
                let b = match buf.take() {
                    None => d.copy().unwrap(),
                    Some(b) => ((b * params.momentum).unwrap()
                        + (&d * (1.0 - params.dampening)).unwrap())
                    .unwrap(),
                };
                d = if params.nesterov {
                    (d + (&b * params.momentum).unwrap()).unwrap()
                } else {
                    b.clone()
                };
                buf = Some(b);
            }
            v = (&v - (d * params.lr).unwrap()).unwrap();
            // The optimiser, with the same gradient (a graph whose gradient for `w` is `g`).
            let loss = (w.as_tensor() * &g).unwrap().sum_all().unwrap();
            opt.backward_step(&loss).unwrap();
            assert_eq!(
                w.to_vec1::<f32>().unwrap(),
                v.to_vec1::<f32>().unwrap(),
                "{params:?}, step {step}"
            );
        }
        if let Some(b) = &buf {
            let (_, ours) = &opt.buffers()[0];
            assert_eq!(ours.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
        }
    }
}

#[test]
fn the_adam_update_is_the_candle_expression_bit_for_bit() {
    // As for SGD: the in-place CPU update against the Candle expression (the other devices'
    // path), step after step, over several chunks, with and without weight decay.
    let dev = Device::Cpu;
    let n = 40_000;
    let vals = |seed: u32| spread(n, seed);
    for p in [
        AdamParams {
            lr: 0.01,
            ..AdamParams::default()
        },
        AdamParams {
            lr: 0.003,
            beta1: 0.8,
            beta2: 0.99,
            eps: 1e-3,
            weight_decay: 0.5,
        },
    ] {
        let w = Var::from_vec(vals(1), n, &dev).unwrap();
        let mut opt = Adam::new(vec![("w".into(), w.clone())], p).unwrap();
        let mut x = Tensor::from_vec(vals(1), n, &dev).unwrap();
        let (mut m, mut v) = (x.zeros_like().unwrap(), x.zeros_like().unwrap());
        for step in 1..=4i32 {
            let g = Tensor::from_vec(vals(10 + step as u32), n, &dev).unwrap();
            // The fallback of `Adam::step`, written out.
            m = ((m * p.beta1).unwrap() + (&g * (1.0 - p.beta1)).unwrap()).unwrap();
            v = ((v * p.beta2).unwrap() + (g.sqr().unwrap() * (1.0 - p.beta2)).unwrap()).unwrap();
            let c1 = 1.0 - p.beta1.powf(f64::from(step));
            let c2 = 1.0 - p.beta2.powf(f64::from(step));
            let update = ((&m * (1.0 / c1)).unwrap()
                / ((&v * (1.0 / c2)).unwrap().sqrt().unwrap() + p.eps).unwrap())
            .unwrap();
            if p.weight_decay != 0.0 {
                x = (&x * (1.0 - p.lr * p.weight_decay)).unwrap();
            }
            x = (&x - (update * p.lr).unwrap()).unwrap();
            let loss = (w.as_tensor() * &g).unwrap().sum_all().unwrap();
            opt.backward_step(&loss).unwrap();
            assert_eq!(
                w.to_vec1::<f32>().unwrap(),
                x.to_vec1::<f32>().unwrap(),
                "{p:?}, step {step}"
            );
        }
        let saved = opt.buffers().unwrap();
        let get = |k: &str| {
            saved
                .iter()
                .find(|(n, _)| n == k)
                .unwrap()
                .1
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(get("m.w"), m.to_vec1::<f32>().unwrap());
        assert_eq!(get("v.w"), v.to_vec1::<f32>().unwrap());
    }
}

/// The same problem under Adam; torch 2.15.0, the script above with
/// `torch.optim.Adam(lr=0.1)` -> [0.7012228, -1.7005538, 3.30033] and
/// `torch.optim.AdamW(lr=0.1, betas=(0.8, 0.99), eps=1e-3, weight_decay=0.5)` ->
/// [0.5760732, -1.4318538, 2.8563912].
fn run_adam(params: AdamParams, split_after: Option<usize>) -> Vec<f32> {
    let dev = Device::Cpu;
    let w = Var::new(&[1.0f32, -2.0, 3.0], &dev).unwrap();
    let a = Tensor::new(&[0.5f32, 1.5, -0.25], &dev).unwrap();
    let b = Tensor::new(&[0.1f32, -0.3, 0.2], &dev).unwrap();
    let mut opt = Adam::new(vec![("w".into(), w.clone())], params).unwrap();
    for i in 0..3 {
        if split_after == Some(i) {
            // A checkpoint and a resume: a fresh optimiser given the saved state.
            let saved = opt.buffers().unwrap();
            assert_eq!(saved.len(), 3, "m, v and the step count");
            opt = Adam::new(vec![("w".into(), w.clone())], params).unwrap();
            for (name, t) in saved {
                opt.set_buffer(&name, t).unwrap();
            }
        }
        opt.backward_step(&loss(&w, &a, &b)).unwrap();
    }
    w.to_vec1::<f32>().unwrap()
}

#[test]
fn adam_matches_torch() {
    let adam = AdamParams {
        lr: 0.1,
        ..AdamParams::default()
    };
    assert_close(&run_adam(adam, None), &[0.7012228, -1.7005538, 3.30033]);
    let adamw = AdamParams {
        lr: 0.1,
        beta1: 0.8,
        beta2: 0.99,
        eps: 1e-3,
        weight_decay: 0.5,
    };
    assert_close(&run_adam(adamw, None), &[0.5760732, -1.4318538, 2.8563912]);
    // Saved after two steps and restored, the third step is the same.
    assert_close(
        &run_adam(adamw, Some(2)),
        &[0.5760732, -1.4318538, 2.8563912],
    );
}

#[test]
fn adam_refuses_bad_parameters_and_foreign_state() {
    let dev = Device::Cpu;
    let w = Var::new(&[1.0f32, 2.0], &dev).unwrap();
    for bad in [
        AdamParams {
            beta1: 1.0,
            ..AdamParams::default()
        },
        AdamParams {
            eps: 0.0,
            ..AdamParams::default()
        },
        AdamParams {
            lr: -1.0,
            ..AdamParams::default()
        },
    ] {
        assert!(
            Adam::new(vec![("w".into(), w.clone())], bad).is_err(),
            "{bad:?}"
        );
    }
    let mut opt = Adam::new(vec![("w".into(), w.clone())], AdamParams::default()).unwrap();
    let wrong_shape = Tensor::new(&[1.0f32, 2.0, 3.0], &dev).unwrap();
    assert!(
        opt.set_buffer("m.w", wrong_shape)
            .unwrap_err()
            .to_string()
            .contains("shape")
    );
    let two = Tensor::new(&[1.0f32, 2.0], &dev).unwrap();
    assert!(opt.set_buffer("m.other", two.clone()).is_err());
    assert!(opt.set_buffer("momentum", two).is_err());
    let half_step = Tensor::new(&[1.5f64], &dev).unwrap();
    assert!(opt.set_buffer("step.w", half_step).is_err());
}
