//! Parity with PyTorch/torchvision on committed fixtures (see tests/data/make_parity_fixture.py;
//! CI does not need PyTorch).

#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use vision::{Architecture, CompactConfig, ConvBackend, ModelSpec, Normalisation, VggHead};

mod common;
use common::max_abs_diff;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

fn io(name: &str) -> Tensor {
    let t = candle_core::safetensors::load(data("parity_io.safetensors"), &Device::Cpu).unwrap();
    t.get(name)
        .unwrap_or_else(|| panic!("{name} not in parity_io"))
        .clone()
}

#[test]
fn vgg16_matches_torchvision_in_both_head_layouts_and_both_backends() {
    for (file, out, head, div) in [
        (
            "vgg16_div16_linear.safetensors",
            "vgg_linear_output",
            VggHead::Linear,
            16,
        ),
        (
            "vgg16_div32_classifier.safetensors",
            "vgg_classifier_output",
            VggHead::Classifier,
            32,
        ),
    ] {
        let mut net = vision::load_torchvision_vgg16(
            &data(file),
            &Device::Cpu,
            [64, 48],
            Normalisation::default(),
            false,
        )
        .unwrap();
        match &net.spec().architecture {
            Architecture::Vgg16(c) => assert_eq!(
                (c.head, c.width_div),
                (head, div),
                "{file}: layout detection"
            ),
            other => panic!("{other:?}"),
        }
        let want = io(out);
        for backend in [ConvBackend::Fast, ConvBackend::Candle] {
            net.set_backend(backend);
            let got = net.forward(&io("vgg_input")).unwrap();
            let d = max_abs_diff(&got, &want);
            assert!(
                d < 1e-5,
                "{file} / {backend:?}: differs from torchvision by {d}"
            );
        }
    }
}

#[test]
fn compact_matches_the_pytorch_module() {
    let arch = Architecture::Compact(CompactConfig {
        widths: vec![4, 8, 8, 16],
        hidden: 8,
        input_hw: [64, 48],
        ..Default::default()
    });
    let spec = ModelSpec {
        architecture: arch,
        ..Default::default()
    };
    let net =
        vision::load_state_dict(&data("compact_small.safetensors"), spec, &Device::Cpu).unwrap();
    let got = net.forward(&io("compact_input")).unwrap();
    let d = max_abs_diff(&got, &io("compact_output"));
    assert!(d < 1e-5, "compact differs from PyTorch by {d}");
}

#[test]
fn imagenet_style_file_needs_new_head() {
    // A file whose classifier is not 4-output: with new_head the features load and the head is
    // fresh; without, a clear error.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("imagenet.safetensors");
    let mut t =
        candle_core::safetensors::load(data("vgg16_div16_linear.safetensors"), &Device::Cpu)
            .unwrap();
    t.insert(
        "classifier.weight".into(),
        Tensor::zeros((1000, 32 * 49), candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    t.insert(
        "classifier.bias".into(),
        Tensor::zeros(1000, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&t, &path).unwrap();
    let err = vision::load_torchvision_vgg16(
        &path,
        &Device::Cpu,
        [64, 48],
        Normalisation::default(),
        false,
    )
    .unwrap_err();
    assert!(err.to_string().contains("4 outputs"), "{err}");
    let net = vision::load_torchvision_vgg16(
        &path,
        &Device::Cpu,
        [64, 48],
        Normalisation::default(),
        true,
    )
    .unwrap();
    let f0 = net
        .named_vars()
        .into_iter()
        .find(|(n, _)| n == "features.0.weight")
        .unwrap()
        .1;
    assert_eq!(max_abs_diff(&f0, &t["features.0.weight"]), 0.0);
}
