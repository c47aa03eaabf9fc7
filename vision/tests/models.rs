//! Model structure, backends and decoding.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

use candle_core::{DType, Device, Tensor};
use vision::{
    Architecture, CompactConfig, ConvBackend, LocNet, ModelSpec, Pose2, Vgg16Config, VggHead,
    VisionError,
};

mod common;
use common::{largest_magnitude, max_abs_diff};

fn compact(hw: [usize; 2], widths: Vec<usize>, hidden: usize) -> LocNet {
    let arch = Architecture::Compact(CompactConfig {
        widths,
        hidden,
        input_hw: hw,
        ..Default::default()
    });
    LocNet::new(
        ModelSpec {
            architecture: arch,
            ..Default::default()
        },
        &Device::Cpu,
        42,
    )
    .unwrap()
}

fn vgg(div: usize, head: VggHead, hw: [usize; 2]) -> LocNet {
    let arch = Architecture::Vgg16(Vgg16Config {
        width_div: div,
        head,
        input_hw: hw,
        ..Default::default()
    });
    LocNet::new(
        ModelSpec {
            architecture: arch,
            ..Default::default()
        },
        &Device::Cpu,
        1,
    )
    .unwrap()
}

fn input(b: usize, h: usize, w: usize, seed: u64) -> Tensor {
    let n = b * 3 * h * w;
    let v: Vec<f32> = (0..n)
        .map(|i| (((i as u64 * 2654435761 + seed) % 1000) as f32 / 500.0) - 1.0)
        .collect();
    Tensor::from_vec(v, (b, 3, h, w), &Device::Cpu).unwrap()
}

#[test]
fn compact_default_costs_match_the_documented_table() {
    // vision/src/models/compact.rs documents 290,148 parameters and 47.53 M MACs at 224x224.
    let net = compact([224, 224], CompactConfig::default().widths, 0);
    assert_eq!(net.params(), 290_148);
    assert_eq!(net.macs(), 47_525_888);
    let names: Vec<String> = net.named_vars().into_iter().map(|(n, _)| n).collect();
    assert!(
        names.contains(&"convs.0.weight".to_string()) && names.contains(&"head.weight".to_string())
    );
    assert_eq!(names.len(), 14);
}

#[test]
fn vgg16_full_size_costs_and_torchvision_names() {
    // Building the real VGG-16 allocates 138 M parameters (0.55 GB); the Linear head variant
    // is 14.8 M. Check torchvision's names and the cost figures from the module docs.
    let net = vgg(1, VggHead::Linear, [224, 224]);
    assert_eq!(net.params(), 14_714_688 + 25_088 * 4 + 4);
    let conv_macs = net.macs() - 25_088 * 4;
    assert_eq!(conv_macs, 15_346_630_656);
    let names: Vec<String> = net.named_vars().into_iter().map(|(n, _)| n).collect();
    let mut want: Vec<String> = [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]
        .iter()
        .flat_map(|i| [format!("features.{i}.bias"), format!("features.{i}.weight")])
        .chain([
            "classifier.bias".to_string(),
            "classifier.weight".to_string(),
        ])
        .collect();
    want.sort();
    assert_eq!(names, want);
}

#[test]
fn vgg16_classifier_layout_uses_classifier_0_3_6() {
    let net = vgg(16, VggHead::Classifier, [32, 32]);
    let dims: std::collections::HashMap<String, Vec<usize>> = net
        .named_vars()
        .into_iter()
        .map(|(n, v)| (n, v.dims().to_vec()))
        .collect();
    assert_eq!(dims["classifier.0.weight"], [256, 32 * 49]);
    assert_eq!(dims["classifier.3.weight"], [256, 256]);
    assert_eq!(dims["classifier.6.weight"], [4, 256]);
    assert_eq!(dims["features.28.weight"], [32, 32, 3, 3]);
}

#[test]
fn compact_fast_and_candle_backends_agree_on_outputs_and_gradients() {
    let mut net = compact([64, 48], vec![4, 8, 8, 16], 8);
    let xs = input(3, 64, 48, 1);
    let y = Tensor::from_vec(
        (0..12).map(|i| i as f32 / 12.0).collect::<Vec<_>>(),
        (3, 4),
        &Device::Cpu,
    )
    .unwrap();
    let mut results = Vec::new();
    for backend in [ConvBackend::Fast, ConvBackend::Candle] {
        net.set_backend(backend);
        let out = net.forward(&xs).unwrap();
        let loss = vision::l1_loss(&out, &y).unwrap();
        let grads = loss.backward().unwrap();
        let g: Vec<(String, Tensor)> = net
            .named_vars()
            .into_iter()
            .map(|(n, v)| (n, grads.get(&v).unwrap().clone()))
            .collect();
        results.push((out, g));
    }
    let d = max_abs_diff(&results[0].0, &results[1].0);
    assert!(d < 1e-4, "outputs differ by {d}");
    for ((n, a), (_, b)) in results[0].1.iter().zip(&results[1].1) {
        let scale = largest_magnitude(b).max(1e-3);
        let d = max_abs_diff(a, b) / scale;
        assert!(d < 1e-3, "gradient of {n} differs by {d} (relative)");
    }
}

#[test]
fn vgg16_fast_and_candle_backends_agree() {
    for head in [VggHead::Linear, VggHead::Classifier] {
        let mut net = vgg(16, head, [40, 36]); // 40x36 -> 1x1 features, adaptive pool replicates
        let xs = input(2, 40, 36, 3);
        net.set_backend(ConvBackend::Fast);
        let a = net.forward(&xs).unwrap();
        net.set_backend(ConvBackend::Candle);
        let b = net.forward(&xs).unwrap();
        assert_eq!(a.dims(), [2, 4]);
        let d = max_abs_diff(&a, &b);
        assert!(d < 1e-4, "{head:?}: outputs differ by {d}");
    }
}

/// Output and the gradient of every variable (by name) of an L1 loss on `xs` against `ys`.
fn output_and_gradients(net: &LocNet, xs: &Tensor, ys: &Tensor) -> (Tensor, Vec<(String, Tensor)>) {
    let out = net.forward(xs).unwrap();
    let grads = vision::l1_loss(&out, ys).unwrap().backward().unwrap();
    let g = net
        .named_vars()
        .into_iter()
        .map(|(n, v)| {
            let g = grads
                .get(&v)
                .unwrap_or_else(|| panic!("no gradient for {n}"));
            (n, g.clone())
        })
        .collect();
    (out, g)
}

#[test]
fn vgg16_fast_and_candle_backends_agree_on_gradients() {
    // The training path of the `Fast` backend (custom ops, kernels in PyTorch's layout)
    // against Candle's own conv2d, max-pool and autograd. Tolerance: max |difference| at most
    // 1e-4 of the reference gradient's max |value|, per variable.
    for head in [VggHead::Linear, VggHead::Classifier] {
        let mut net = vgg(16, head, [64, 48]);
        let xs = input(2, 64, 48, 9);
        // Targets below every output: with two images an L1 loss can otherwise cancel the
        // bias gradients exactly (opposite signs), which would hide a wrong one.
        let ys = Tensor::from_vec(
            (0..8).map(|i| -10.0 - i as f32).collect::<Vec<_>>(),
            (2, 4),
            &Device::Cpu,
        )
        .unwrap();
        net.set_backend(ConvBackend::Fast);
        let (out_fast, g_fast) = output_and_gradients(&net, &xs, &ys);
        net.set_backend(ConvBackend::Candle);
        let (out_ref, g_ref) = output_and_gradients(&net, &xs, &ys);
        let d = max_abs_diff(&out_fast, &out_ref);
        assert!(d < 1e-4, "{head:?}: outputs differ by {d}");
        assert_eq!(g_fast.len(), g_ref.len());
        for ((n, a), (_, b)) in g_fast.iter().zip(&g_ref) {
            assert_eq!(a.dims(), b.dims(), "{head:?}: {n}");
            let scale = largest_magnitude(b);
            assert!(scale > 0.0, "{head:?}: {n} has a zero gradient");
            let d = max_abs_diff(a, b) / scale;
            assert!(
                d < 1e-4,
                "{head:?}: gradient of {n} differs by {d} (relative)"
            );
        }
    }
}

#[test]
fn adaptive_avg_pool_matches_pytorch_bins() {
    // PyTorch AdaptiveAvgPool2d((7,7)) on a 10-wide row: bins [0,2) [1,3) [2,5) [4,6) [5,8) [7,9) [8,10)
    let x = Tensor::arange(0f32, 10.0, &Device::Cpu)
        .unwrap()
        .reshape((1, 1, 1, 10))
        .unwrap();
    let x = x.broadcast_as((1, 1, 7, 10)).unwrap().contiguous().unwrap();
    let y = vision::adaptive_avg_pool2d(&x, 7, 7).unwrap();
    let row = y
        .get(0)
        .unwrap()
        .get(0)
        .unwrap()
        .get(0)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(row, [0.5, 1.5, 3.0, 4.5, 6.0, 7.5, 8.5]);
}

#[test]
fn heading_is_atan2_of_the_normalised_vector() {
    let (p, norm) = Pose2::from_output([1.0, -2.0, 0.0, 2.0]);
    assert_eq!((p.x_m, p.y_m), (1.0, -2.0));
    assert!((p.yaw_rad - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
    assert!((norm - 2.0).abs() < 1e-6);
    let (p, _) = Pose2::from_output([0.0, 0.0, -3.0, -1e-9]);
    assert!((p.yaw_rad.abs() - std::f32::consts::PI).abs() < 1e-5);
    let t = Pose2 {
        x_m: 0.5,
        y_m: 0.25,
        yaw_rad: -0.7,
    }
    .to_target();
    let (back, _) = Pose2::from_output(t);
    assert!((back.yaw_rad + 0.7).abs() < 1e-6);
}

#[test]
fn wrong_input_size_is_a_clear_error() {
    let net = compact([64, 64], vec![4, 8], 0);
    let err = net.forward(&input(1, 32, 64, 0)).unwrap_err();
    match err {
        VisionError::WrongInputSize {
            expected_h: 64,
            expected_w: 64,
            got_h: 32,
            got_w: 64,
        } => {}
        other => panic!("unexpected error {other}"),
    }
    // predict() resizes instead
    let img = image::RgbImage::new(100, 80);
    assert_eq!(net.predict(&[img]).unwrap().len(), 1);
}

#[test]
fn seeded_initialisation_is_reproducible() {
    let a = compact([32, 32], vec![4, 8], 0);
    let b = compact([32, 32], vec![4, 8], 0);
    let xs = input(1, 32, 32, 5);
    assert_eq!(
        max_abs_diff(&a.forward(&xs).unwrap(), &b.forward(&xs).unwrap()),
        0.0
    );
    let arch = Architecture::Compact(CompactConfig {
        widths: vec![4, 8],
        input_hw: [32, 32],
        ..Default::default()
    });
    let c = LocNet::new(
        ModelSpec {
            architecture: arch,
            ..Default::default()
        },
        &Device::Cpu,
        43,
    )
    .unwrap();
    assert!(max_abs_diff(&a.forward(&xs).unwrap(), &c.forward(&xs).unwrap()) > 0.0);
    let _ = DType::F32;
}

#[test]
fn compact_inference_path_is_forward_bit_for_bit() {
    // The shipped architecture (stride-1 layers, a hidden layer) and the default one, batch 1
    // (split across threads inside each layer) and batch 3 (split over images).
    let shipped = CompactConfig {
        widths: vec![16, 32, 64, 64, 64, 128, 128, 128],
        strides: Some(vec![2, 2, 2, 1, 2, 1, 2, 1]),
        hidden: 256,
        input_hw: [64, 96],
        ..Default::default()
    };
    let default = CompactConfig {
        input_hw: [64, 64],
        ..Default::default()
    };
    for config in [shipped, default] {
        let [h, w] = config.input_hw;
        let net = LocNet::new(
            ModelSpec {
                architecture: Architecture::Compact(config),
                ..Default::default()
            },
            &Device::Cpu,
            7,
        )
        .unwrap();
        for b in [1, 3] {
            let xs = input(b, h, w, b as u64);
            let a = net.forward(&xs).unwrap().to_vec2::<f32>().unwrap();
            let f = net.infer(&xs).unwrap().to_vec2::<f32>().unwrap();
            assert_eq!(a, f, "batch {b}");
        }
    }
}

#[test]
fn shipped_model_inference_path_is_forward_bit_for_bit() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/compact.safetensors");
    let net = LocNet::load(&path, &Device::Cpu).unwrap();
    let [h, w] = net.input_hw();
    for b in [1, 4] {
        let xs = input(b, h, w, 11 + b as u64);
        let a = net.forward(&xs).unwrap().to_vec2::<f32>().unwrap();
        let f = net.infer(&xs).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(a, f, "batch {b}");
    }
}

#[test]
fn vgg_inference_path_is_forward_bit_for_bit() {
    let net = vgg(16, VggHead::Classifier, [32, 48]);
    for b in [1, 3] {
        let xs = input(b, 32, 48, 5 + b as u64);
        let a = net.forward(&xs).unwrap().to_vec2::<f32>().unwrap();
        let f = net.infer(&xs).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(a, f, "batch {b}");
    }
}

#[test]
fn inference_after_the_weights_change_uses_the_new_weights() {
    // The packed-kernel cache of `infer` must not outlive a change through the Var handles.
    let net = compact([32, 32], vec![8, 16], 0);
    let xs = input(1, 32, 32, 3);
    let before = net.infer(&xs).unwrap().to_vec2::<f32>().unwrap();
    for (_, v) in net.named_vars() {
        v.set(&(v.as_tensor() * 0.5).unwrap()).unwrap();
    }
    let after = net.infer(&xs).unwrap().to_vec2::<f32>().unwrap();
    let reference = net.forward(&xs).unwrap().to_vec2::<f32>().unwrap();
    assert_ne!(before, after);
    assert_eq!(after, reference);
}

#[test]
fn frozen_layers_take_no_gradient_and_change_nothing_else() {
    // Frozen first convolutions run outside the graph; a frozen middle layer or the hidden
    // layer is a constant inside it. The output and the trained layers' gradients are the same
    // numbers as with every layer trained.
    let xs = input(3, 64, 48, 7);
    let ys = Tensor::from_vec(
        (0..12).map(|i| (i as f32 / 6.0) - 1.0).collect::<Vec<_>>(),
        (3, 4),
        &Device::Cpu,
    )
    .unwrap();
    let (out_all, grads_all) =
        output_and_gradients(&compact([64, 48], vec![4, 8, 8, 16], 8), &xs, &ys);
    for trained in [
        vec!["convs.2", "convs.3", "hidden", "head"],
        vec!["convs.1", "convs.3", "head"],
        vec!["head"],
        vec!["convs.0", "head"],
    ] {
        let mut net = compact([64, 48], vec![4, 8, 8, 16], 8);
        let prefixes: Vec<String> = trained.iter().map(|s| s.to_string()).collect();
        net.freeze_untrained(&prefixes);
        let out = net.forward(&xs).unwrap();
        assert_eq!(
            max_abs_diff(&out, &out_all),
            0.0,
            "{trained:?}: the output changed"
        );
        let grads = vision::l1_loss(&out, &ys).unwrap().backward().unwrap();
        for ((name, var), (_, g_all)) in net.named_vars().iter().zip(&grads_all) {
            let is_trained = trained.iter().any(|p| name.starts_with(p));
            match grads.get(var) {
                Some(g) => {
                    assert!(is_trained, "{trained:?}: frozen {name} took a gradient");
                    let d = max_abs_diff(g, g_all) / largest_magnitude(g_all).max(1e-3);
                    assert!(d < 1e-6, "{trained:?}: gradient of {name} differs by {d}");
                }
                None => assert!(!is_trained, "{trained:?}: no gradient for trained {name}"),
            }
        }
    }
}
