//! Model files: round trip and every documented failure.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use vision::{
    Architecture, CompactConfig, LocNet, ModelFileProblem, ModelSpec, Normalisation, Provenance,
    VisionError,
};

fn small_net() -> LocNet {
    let arch = Architecture::Compact(CompactConfig {
        widths: vec![4, 8],
        hidden: 0,
        input_hw: [32, 32],
        ..Default::default()
    });
    let spec = ModelSpec {
        architecture: arch,
        normalisation: Normalisation {
            mean: [0.5, 0.4, 0.3],
            std: [0.2, 0.25, 0.3],
        },
        provenance: Provenance {
            dataset: "data/test".into(),
            room: "lab-3x3".into(),
            training: "{\"epochs\":1}".into(),
        },
    };
    LocNet::new(spec, &Device::Cpu, 3).unwrap()
}

/// Reads a model file's tensors and metadata, lets `edit` change them, writes `out`.
fn rewrite(
    src: &Path,
    out: &Path,
    edit: impl FnOnce(&mut HashMap<String, Tensor>, &mut HashMap<String, String>),
) {
    let bytes = std::fs::read(src).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    let mut tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
    edit(&mut tensors, &mut meta);
    safetensors::serialize_to_file(
        tensors.iter().map(|(k, v)| (k.as_str(), v)),
        Some(meta),
        out,
    )
    .unwrap();
}

fn problem(path: &Path) -> ModelFileProblem {
    match vision::load(path, &Device::Cpu) {
        Err(VisionError::ModelFile { problem, .. }) => problem,
        Err(other) => panic!("expected a model-file error, got {other}"),
        Ok(_) => panic!("expected {} to be rejected", path.display()),
    }
}

#[test]
fn round_trip_keeps_weights_and_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let net = small_net();
    vision::save(&net, &path).unwrap();
    let back = vision::load(&path, &Device::Cpu).unwrap();
    assert_eq!(back.spec(), net.spec());
    let img = image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([x as u8 * 8, y as u8 * 8, 100]));
    let a = net.predict(std::slice::from_ref(&img)).unwrap();
    let b = back.predict(&[img]).unwrap();
    assert_eq!(a, b);
    let bytes = std::fs::read(&path).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = header.metadata().clone().unwrap();
    assert_eq!(meta["architecture"], "compact");
    assert_eq!(meta["input_size"], "32x32");
    assert_eq!(meta["room"], "lab-3x3");
    assert_eq!(meta["format"], vision::FORMAT);
}

#[test]
fn missing_tensor_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
    );
    vision::save(&small_net(), &a).unwrap();
    rewrite(&a, &b, |t, _| {
        t.remove("convs.1.bias");
    });
    let p = problem(&b);
    assert!(
        matches!(&p, ModelFileProblem::MissingTensor(n) if n == "convs.1.bias"),
        "{p}"
    );
    assert!(p.to_string().contains("convs.1.bias"));
}

#[test]
fn wrong_shape_is_reported_with_both_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
    );
    vision::save(&small_net(), &a).unwrap();
    rewrite(&a, &b, |t, _| {
        t.insert(
            "convs.1.weight".into(),
            Tensor::zeros((8, 4, 5, 5), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    match problem(&b) {
        ModelFileProblem::WrongShape {
            name,
            expected,
            found,
        } => {
            assert_eq!(name, "convs.1.weight");
            assert_eq!(expected, [8, 4, 3, 3]);
            assert_eq!(found, [8, 4, 5, 5]);
        }
        p => panic!("unexpected {p}"),
    }
}

#[test]
fn unknown_architecture_and_missing_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
        dir.path().join("c.safetensors"),
    );
    vision::save(&small_net(), &a).unwrap();
    rewrite(&a, &b, |_, m| {
        m.insert("architecture".into(), "resnet50".into());
    });
    assert!(matches!(problem(&b), ModelFileProblem::UnknownArchitecture(n) if n == "resnet50"));
    rewrite(&a, &c, |_, m| {
        m.remove("normalisation");
    });
    assert!(matches!(
        problem(&c),
        ModelFileProblem::MissingMetadata("normalisation")
    ));
}

#[test]
fn wrong_input_size_in_metadata_or_weights() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
        dir.path().join("c.safetensors"),
    );
    vision::save(&small_net(), &a).unwrap();
    // metadata disagrees with the config
    rewrite(&a, &b, |_, m| {
        m.insert("input_size".into(), "64x64".into());
    });
    assert!(matches!(
        problem(&b),
        ModelFileProblem::WrongInputSize { h: 64, w: 64, .. }
    ));
    // config and size say 64x64 but the head was trained for 32x32 inputs
    rewrite(&a, &c, |_, m| {
        m.insert("input_size".into(), "64x64".into());
        let cfg = m["config"].replace("[32,32]", "[64,64]");
        m.insert("config".into(), cfg);
    });
    let p = problem(&c);
    assert!(
        matches!(p, ModelFileProblem::WrongInputSize { h: 64, w: 64, .. }),
        "{p}"
    );
    assert!(p.to_string().contains("head.weight"), "{p}");
}

#[test]
fn unexpected_tensor_and_garbage_files_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
        dir.path().join("c.safetensors"),
    );
    vision::save(&small_net(), &a).unwrap();
    rewrite(&a, &b, |t, _| {
        t.insert(
            "convs.7.weight".into(),
            Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    assert!(matches!(problem(&b), ModelFileProblem::UnexpectedTensor(n) if n == "convs.7.weight"));
    std::fs::write(&c, b"definitely not safetensors").unwrap();
    assert!(matches!(problem(&c), ModelFileProblem::NotSafetensors(_)));
    let missing = vision::load(&dir.path().join("nope.safetensors"), &Device::Cpu).unwrap_err();
    assert!(matches!(missing, VisionError::Io { .. }), "{missing}");
}

#[test]
fn average_is_the_mean_of_each_weight_and_refuses_other_models() {
    let dir = tempfile::tempdir().unwrap();
    let spec = small_net().spec().clone();
    let nets: Vec<LocNet> = (0..3)
        .map(|seed| LocNet::new(spec.clone(), &Device::Cpu, seed).unwrap())
        .collect();
    let paths: Vec<_> = (0..3)
        .map(|i| dir.path().join(format!("m{i}.safetensors")))
        .collect();
    for (n, p) in nets.iter().zip(&paths) {
        vision::save(n, p).unwrap();
    }
    // The second one as a training checkpoint: its optimiser tensors are not weights.
    rewrite(&paths[1], &paths[1], |t, _| {
        t.insert(
            "optim.momentum.head.weight".into(),
            Tensor::ones((4, 8 * 8 * 8), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let refs: Vec<&Path> = paths.iter().map(|p| p.as_path()).collect();
    let avg = vision::average(&refs, &Device::Cpu).unwrap();
    for (name, var) in avg.named_vars() {
        let got: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let parts: Vec<Vec<f32>> = nets
            .iter()
            .map(|n| {
                let v = n
                    .named_vars()
                    .into_iter()
                    .find(|(k, _)| *k == name)
                    .unwrap()
                    .1;
                v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()
            })
            .collect();
        assert_ne!(
            parts[0], parts[1],
            "{name}: the seeds give different weights"
        );
        for (i, g) in got.iter().enumerate() {
            let mean = (parts[0][i] + parts[1][i] + parts[2][i]) / 3.0;
            assert!((g - mean).abs() <= 1e-6, "{name}[{i}]: {g} vs {mean}");
        }
    }
    let training: serde_json::Value =
        serde_json::from_str(&avg.spec().provenance.training).unwrap();
    assert_eq!(training["average_of"][2], "m2.safetensors");
    assert_eq!(training["training"]["epochs"], 1);
    assert_eq!(avg.spec().architecture, spec.architecture);

    let mut other = spec.clone();
    other.normalisation.mean = [0.0; 3];
    let odd = dir.path().join("odd.safetensors");
    vision::save(&LocNet::new(other, &Device::Cpu, 0).unwrap(), &odd).unwrap();
    match vision::average(&[&paths[0], &odd], &Device::Cpu) {
        Err(VisionError::ModelFile {
            path,
            problem: ModelFileProblem::NotAveragable { what, .. },
        }) => {
            assert_eq!(path, odd);
            assert_eq!(what, "normalisation");
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    let mut wider = spec;
    wider.architecture = Architecture::Compact(CompactConfig {
        widths: vec![4, 16],
        hidden: 0,
        input_hw: [32, 32],
        ..Default::default()
    });
    vision::save(&LocNet::new(wider, &Device::Cpu, 0).unwrap(), &odd).unwrap();
    let e = vision::average(&[&paths[0], &odd], &Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("its architecture differs"), "{e}");
    assert!(vision::average(&[], &Device::Cpu).is_err());
}

#[test]
fn test_time_turns_are_saved_with_the_model_and_checked_when_read() {
    let dir = tempfile::tempdir().unwrap();
    let mut net = small_net();
    let turns = vision::TestTimeTurns {
        turns_deg: vec![0.0, -5.0, 5.0],
        camera: vision::ViewCamera::default(),
    };
    let img = image::RgbImage::from_fn(32, 32, |x, y| {
        image::Rgb([(x * 8) as u8, (y * 8) as u8, ((x * y) % 255) as u8])
    });
    let plain = net.infer_images(std::slice::from_ref(&img)).unwrap();
    let direct = net
        .infer(&net.preprocess(std::slice::from_ref(&img)).unwrap())
        .unwrap();
    assert_eq!(
        plain.to_vec2::<f32>().unwrap(),
        direct.to_vec2::<f32>().unwrap(),
        "no turns: the network's own output"
    );
    // Out of range: refused, the net keeps none.
    let mut bad = turns.clone();
    bad.turns_deg = vec![0.0; 10];
    assert!(net.set_turns(Some(bad)).is_err());
    assert!(net.turns().is_none());
    net.set_turns(Some(turns.clone())).unwrap();
    let turned = net.predict(std::slice::from_ref(&img)).unwrap();
    let path = dir.path().join("m.safetensors");
    net.save(&path).unwrap();
    let back = vision::load(&path, &Device::Cpu).unwrap();
    assert_eq!(back.turns(), Some(&turns));
    assert_eq!(back.predict(std::slice::from_ref(&img)).unwrap(), turned);
    // A file whose turns are out of range names the key.
    let broken = dir.path().join("broken.safetensors");
    rewrite(&path, &broken, |_, meta| {
        meta.insert(
            "test_time_turns".into(),
            r#"{"turns_deg":[0.0,90.0],"camera":{"hfov_deg":100.0,"k1":0.0,"tilt_deg":0.0,"offset_body_m":[0.0,0.0,0.0]}}"#.into(),
        );
    });
    let err = vision::load(&broken, &Device::Cpu).unwrap_err().to_string();
    assert!(
        err.contains("test_time_turns") && err.contains("90"),
        "{err}"
    );
}

#[test]
fn glitch_repair_is_saved_with_the_model_and_repairs_what_the_network_sees() {
    let dir = tempfile::tempdir().unwrap();
    let mut net = small_net();
    let clean = image::RgbImage::from_fn(32, 32, |x, y| {
        image::Rgb([(100 + x * 2) as u8, (80 + y * 2) as u8, 120])
    });
    // Magenta bands over rows 8-9 and 20-21 (the wireless camera's colour bands).
    let mut banded = clean.clone();
    for y in [8, 9, 20, 21] {
        for x in 0..32 {
            let p = banded.get_pixel_mut(x, y);
            for (v, t) in p.0.iter_mut().zip([255u16, 0, 255]) {
                *v = ((u16::from(*v) + 3 * t) / 4) as u8;
            }
        }
    }
    let of = |net: &LocNet, img: &image::RgbImage| {
        net.infer_images(std::slice::from_ref(img))
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()
    };
    assert!(!net.repairs_glitches(), "off unless asked");
    assert_ne!(of(&net, &banded), of(&net, &clean));
    let path = dir.path().join("plain.safetensors");
    net.save(&path).unwrap();
    assert!(
        !vision::load(&path, &Device::Cpu)
            .unwrap()
            .repairs_glitches()
    );
    net.set_repair_glitches(true);
    let path = dir.path().join("m.safetensors");
    net.save(&path).unwrap();
    let back = vision::load(&path, &Device::Cpu).unwrap();
    assert!(back.repairs_glitches());
    assert_eq!(
        of(&back, &banded),
        of(&back, &clean),
        "the bands filled in from the rows around them: the clean picture's output"
    );
    assert_eq!(
        of(&back, &clean),
        of(&small_net(), &clean),
        "a clean frame as it is"
    );
    // A value other than true or false names the key.
    let broken = dir.path().join("broken.safetensors");
    rewrite(&path, &broken, |_, meta| {
        meta.insert("repair_glitches".into(), "yes".into());
    });
    match problem(&broken) {
        ModelFileProblem::BadMetadata { key, value, .. } => {
            assert_eq!((key, value.as_str()), ("repair_glitches", "yes"));
        }
        other => panic!("{other:?}"),
    }
}
