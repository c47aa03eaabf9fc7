//! Training loop, resume, evaluation reports and ablation on a tiny synthetic task.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

use candle_core::Device;
use image::{Rgb, RgbImage};
use vision::{
    AblationConfig, Architecture, CompactConfig, EpochStats, InMemorySamples, LabelledImage, Pose2,
    SgdParams, TrainConfig, TrainHooks,
};

/// A white square whose position encodes (x, y) on a background whose colour encodes the heading.
fn synthetic(n: usize, seed: u64, session: &str) -> InMemorySamples {
    let mut s = Vec::new();
    for i in 0..n {
        let k = (i as u64 * 7919 + seed * 104729) % 10007;
        let x = (k % 97) as f32 / 96.0 * 2.0 - 1.0;
        let y = (k % 89) as f32 / 88.0 * 2.0 - 1.0;
        let yaw = (k % 83) as f32 / 82.0 * 6.0 - 3.0;
        let bg = Rgb([
            ((yaw.cos() + 1.0) * 100.0) as u8,
            ((yaw.sin() + 1.0) * 100.0) as u8,
            60,
        ]);
        let mut img = RgbImage::from_pixel(32, 32, bg);
        let (px, py) = (((x + 1.0) * 12.0) as u32, ((y + 1.0) * 12.0) as u32);
        for yy in py..py + 8 {
            for xx in px..px + 8 {
                img.put_pixel(xx, yy, Rgb([255, 255, 255]));
            }
        }
        s.push(LabelledImage {
            image: img,
            pose: Pose2 {
                x_m: x,
                y_m: y,
                yaw_rad: yaw,
            },
            session: session.to_string(),
        });
    }
    InMemorySamples(s)
}

fn config(epochs: usize) -> TrainConfig {
    TrainConfig {
        architecture: Architecture::Compact(CompactConfig {
            widths: vec![8, 16, 16],
            hidden: 0,
            input_hw: [32, 32],
            ..Default::default()
        }),
        epochs,
        batch_size: 8,
        sgd: SgdParams {
            lr: 0.02,
            ..Default::default()
        },
        lr_gamma: 0.9,
        seed: 11,
        colour_jitter: Some(vision::ColourJitter {
            brightness: 0.1,
            contrast: 0.1,
            saturation: 0.1,
        }),
        dataset: "synthetic".into(),
        room: "none".into(),
        ..Default::default()
    }
}

fn weights(path: &std::path::Path) -> Vec<f32> {
    let net = vision::load(path, &Device::Cpu).unwrap();
    net.named_vars()
        .into_iter()
        .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
        .collect()
}

#[test]
fn training_learns_writes_its_files_and_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = (synthetic(64, 1, "a"), synthetic(16, 2, "b"));

    // GIVEN four uninterrupted epochs
    let straight = dir.path().join("straight.safetensors");
    let mut seen = Vec::new();
    let mut on_epoch = |s: &EpochStats| seen.push(s.epoch);
    let glitch = |img: &mut RgbImage, _: &mut rand_chacha::ChaCha8Rng| {
        img.put_pixel(0, 0, Rgb([255, 0, 255]))
    };
    let hooks = TrainHooks {
        augment: Some(&glitch),
        on_epoch: Some(&mut on_epoch),
        ..Default::default()
    };
    let report = vision::train(config(4), &train, &val, &straight, hooks).unwrap();
    assert_eq!(seen, [0, 1, 2, 3]);
    assert_eq!(report.epochs.len(), 4);
    let first = &report.epochs[0];
    let last = &report.epochs[3];
    assert!(
        last.train_loss < 0.8 * first.train_loss,
        "loss did not fall: {first:?} -> {last:?}"
    );
    assert!(
        (report.epochs[1].lr - 0.02 * 0.9).abs() < 1e-12,
        "lr not stepped per epoch"
    );
    for p in [
        &report.model,
        &report.checkpoint,
        &report.curve_png,
        &report.history_json,
    ] {
        assert!(p.exists(), "{} missing", p.display());
    }
    let model = vision::load(&report.model, &Device::Cpu).unwrap();
    assert_eq!(model.spec().provenance.dataset, "synthetic");
    assert!(model.spec().provenance.training.contains("\"epochs\":4"));

    // WHEN the same run is split in two: 2 epochs, then resume from the checkpoint to 4
    let split = dir.path().join("split.safetensors");
    let glitch2 = |img: &mut RgbImage, _: &mut rand_chacha::ChaCha8Rng| {
        img.put_pixel(0, 0, Rgb([255, 0, 255]))
    };
    let hooks = TrainHooks {
        augment: Some(&glitch2),
        ..Default::default()
    };
    vision::train(config(2), &train, &val, &split, hooks).unwrap();
    let resumed_cfg = TrainConfig {
        resume: Some(vision::checkpoint_path(&split)),
        ..config(4)
    };
    let hooks = TrainHooks {
        augment: Some(&glitch2),
        ..Default::default()
    };
    let resumed = vision::train(resumed_cfg, &train, &val, &split, hooks).unwrap();

    // THEN the history and final weights are identical (seeded shuffling, augmentation and
    // restored momentum buffers)
    assert_eq!(resumed.epochs.len(), 4);
    for (a, b) in report.epochs.iter().zip(&resumed.epochs) {
        assert_eq!(a.train_loss, b.train_loss, "epoch {}", a.epoch);
        assert_eq!(a.val_loss, b.val_loss, "epoch {}", a.epoch);
    }
    assert_eq!(
        weights(&vision::checkpoint_path(&straight)),
        weights(&vision::checkpoint_path(&split))
    );
}

#[test]
fn resume_refuses_a_different_network() {
    let dir = tempfile::tempdir().unwrap();
    let train = synthetic(16, 1, "a");
    let out = dir.path().join("m.safetensors");
    vision::train(
        config(1),
        &train,
        &InMemorySamples::default(),
        &out,
        TrainHooks::default(),
    )
    .unwrap();
    // a resume of that checkpoint with another network, or another normalisation, is refused
    let refused = |mut other: TrainConfig, what: &str| {
        other.resume = Some(vision::checkpoint_path(&out));
        let err = vision::train(
            other,
            &train,
            &InMemorySamples::default(),
            &out,
            TrainHooks::default(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("cannot resume"), "{err}");
        assert!(err.to_string().contains(what), "{err}");
    };
    let mut other = config(2);
    other.architecture = Architecture::Compact(CompactConfig {
        widths: vec![8, 8],
        input_hw: [32, 32],
        ..Default::default()
    });
    refused(other, "architecture");
    let mut other = config(2);
    other.normalisation = vision::Normalisation {
        mean: [0.5; 3],
        std: [0.5; 3],
    };
    refused(other, "normalisation");
    let err = vision::train(
        config(1),
        &InMemorySamples::default(),
        &train,
        &out,
        TrainHooks::default(),
    )
    .unwrap_err();
    assert!(matches!(err, vision::VisionError::EmptySet("training")));
}

#[test]
fn init_starts_from_a_models_weights_and_refuses_another_network() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = (synthetic(64, 1, "a"), synthetic(16, 2, "b"));
    let base = dir.path().join("base.safetensors");
    let trained = vision::train(config(3), &train, &val, &base, TrainHooks::default()).unwrap();

    // GIVEN a run started from the trained model with a learning rate of zero
    let frozen = |init: Option<std::path::PathBuf>| TrainConfig {
        sgd: SgdParams {
            lr: 0.0,
            ..Default::default()
        },
        init,
        ..config(1)
    };
    let tuned = dir.path().join("tuned.safetensors");
    let run = vision::train(
        frozen(Some(base.clone())),
        &train,
        &val,
        &tuned,
        TrainHooks::default(),
    )
    .unwrap();
    // THEN its model is the trained one, weight for weight, and validates as well as it did,
    // with a history that starts at epoch 0 and a provenance that names the starting point
    assert_eq!(weights(&tuned), weights(&base));
    assert_eq!(run.epochs.len(), 1);
    let best = trained.epochs[trained.best_epoch].val_loss.unwrap();
    assert!((run.epochs[0].val_loss.unwrap() - best).abs() < 1e-5);
    let training = vision::load(&tuned, &Device::Cpu)
        .unwrap()
        .spec()
        .provenance
        .training
        .clone();
    assert!(training.contains("base.safetensors"), "{training}");
    // while the same run from a fresh initialisation is not
    let fresh = dir.path().join("fresh.safetensors");
    vision::train(frozen(None), &train, &val, &fresh, TrainHooks::default()).unwrap();
    assert_ne!(weights(&fresh), weights(&base));

    // WHEN the model is another network, or init comes with resume
    let mut other = frozen(Some(base.clone()));
    other.architecture = Architecture::Compact(CompactConfig {
        widths: vec![8, 8],
        input_hw: [32, 32],
        ..Default::default()
    });
    let err = vision::train(other, &train, &val, &tuned, TrainHooks::default()).unwrap_err();
    assert!(err.to_string().contains("cannot start from"), "{err}");
    assert!(err.to_string().contains("architecture"), "{err}");
    let mut other = frozen(Some(base.clone()));
    other.normalisation = vision::Normalisation {
        mean: [0.5; 3],
        std: [0.5; 3],
    };
    let err = vision::train(other, &train, &val, &tuned, TrainHooks::default()).unwrap_err();
    assert!(err.to_string().contains("normalisation"), "{err}");
    let both = TrainConfig {
        resume: Some(vision::checkpoint_path(&base)),
        ..frozen(Some(base.clone()))
    };
    let err = vision::train(both, &train, &val, &tuned, TrainHooks::default()).unwrap_err();
    assert!(err.to_string().contains("give one"), "{err}");
}

#[test]
fn evaluation_reports_and_ablation_maps_are_written() {
    let dir = tempfile::tempdir().unwrap();
    let train = synthetic(32, 1, "a");
    let mut test = synthetic(12, 3, "s1");
    test.0.extend(synthetic(8, 4, "s2").0);
    let out = dir.path().join("m.safetensors");
    vision::train(
        config(1),
        &train,
        &InMemorySamples::default(),
        &out,
        TrainHooks::default(),
    )
    .unwrap();
    let net = vision::load(&out, &Device::Cpu).unwrap();

    let mut report = vision::evaluate(&net, &test, 8, false).unwrap();
    assert_eq!(report.n, 20);
    report.add_subset("first five", |p| p.index < 5);
    report.add_subset("none", |_| false);
    assert_eq!(report.subsets.len(), 1, "an empty subset is left out");
    let five = &report.subsets[0];
    let mean5 = report.predictions[..5]
        .iter()
        .map(|p| p.pos_err_m())
        .sum::<f32>()
        * 100.0
        / 5.0;
    assert_eq!(five.n, 5);
    assert!((five.pos_cm.mean - mean5).abs() < 1e-3);
    assert_eq!(
        report
            .sessions
            .iter()
            .map(|s| (s.session.as_str(), s.n))
            .collect::<Vec<_>>(),
        [("s1", 12), ("s2", 8)]
    );
    // 2-D error is at least each axis error, and at most their sum
    assert!(report.pos_cm.mean >= report.x_cm.mean.max(report.y_cm.mean) - 1e-3);
    assert!(report.pos_cm.mean <= report.x_cm.mean + report.y_cm.mean + 1e-3);
    assert!(report.heading_deg.max <= 180.0);
    let paths = vision::write_eval_report(&report, &dir.path().join("eval")).unwrap();
    for p in &paths {
        assert!(
            std::fs::metadata(p).unwrap().len() > 0,
            "{} empty",
            p.display()
        );
    }
    let md = std::fs::read_to_string(dir.path().join("eval/eval.md")).unwrap();
    assert!(
        md.contains("| 2D position (cm) |")
            && md.contains("| s2 | 8 |")
            && md.contains("| first five | 5 |"),
        "{md}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("eval/eval.json")).unwrap())
            .unwrap();
    assert_eq!(json["n"], 20);

    let sample = vision::Samples::get(&test, 0).unwrap();
    let cfg = AblationConfig {
        patch: 10,
        stride: 11,
        batch: 4,
    };
    let map = vision::ablate(&net, &sample, cfg).unwrap();
    assert_eq!((map.rows, map.cols), (3, 3)); // (32 - 10) / 11 + 1
    assert_eq!(map.pos_delta_m.len(), 9);
    assert!(
        map.pos_delta_m.iter().any(|d| *d != 0.0),
        "occlusion changed nothing"
    );
    let files =
        vision::write_ablation(&sample.image, &map, &dir.path().join("ablate"), "img0").unwrap();
    let png = image::open(&files[0]).unwrap();
    assert_eq!((png.width(), png.height()), (2 * 32 * 14, 32 * 14)); // two panels, zoomed to >= 448 px
}

/// The synthetic task in a "room" whose frame is the first one turned half round: the same
/// images, the opposite positions (x, y) -> (-x, -y).
fn turned_round(mut set: InMemorySamples, session: &str) -> InMemorySamples {
    for s in &mut set.0 {
        s.pose.x_m = -s.pose.x_m;
        s.pose.y_m = -s.pose.y_m;
        s.session = session.to_string();
    }
    set
}

#[test]
fn per_session_heads_fit_rooms_whose_frames_disagree_and_keep_the_shared_head() {
    per_session_heads_against_one_head(None);
}

#[test]
fn per_session_heads_fit_rooms_whose_frames_disagree_under_adam_too() {
    per_session_heads_against_one_head(Some(vision::AdamParams {
        lr: 2e-3,
        ..Default::default()
    }));
}

/// Trains one shared head and one head per session, with SGD (`adam` none) or Adam, and
/// checks what per-session heads promise.
fn per_session_heads_against_one_head(adam: Option<vision::AdamParams>) {
    // GIVEN two sessions showing the same images with opposite position labels (one room
    // and the same room turned round): one shared output can only learn their mean
    let dir = tempfile::tempdir().unwrap();
    let mut both = synthetic(64, 1, "a").0;
    both.extend(turned_round(synthetic(64, 1, "a"), "b").0);
    let train = InMemorySamples(both);
    let val = synthetic(16, 9, "v");
    let shared = dir.path().join("shared.safetensors");
    let report = |path: &std::path::Path, per_session_heads: bool| {
        let cfg = TrainConfig {
            per_session_heads,
            colour_jitter: None,
            adam,
            ..config(6)
        };
        vision::train(cfg, &train, &val, path, TrainHooks::default()).unwrap()
    };
    let one = report(&shared, false);
    // WHEN each session has its own head
    let multi = dir.path().join("multi.safetensors");
    let many = report(&multi, true);
    // THEN they fit both sessions far better, skip the validation (its session has no head),
    // and the written model keeps its initial head (to be trained on the new room)
    let last = |r: &vision::TrainReport| r.epochs.last().unwrap().train_loss;
    assert!(
        last(&many) < 0.8 * last(&one),
        "per-session {} vs shared {}",
        last(&many),
        last(&one)
    );
    assert!(many.epochs.iter().all(|e| e.val_loss.is_none()));
    assert_eq!(many.best_epoch, 5, "the last epoch");
    let head = |p: &std::path::Path| {
        let net = vision::load(p, &Device::Cpu).unwrap();
        net.named_vars()
            .into_iter()
            .filter(|(n, _)| n.starts_with("head."))
            .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect::<Vec<f32>>()
    };
    let fresh = vision::LocNet::new(
        vision::ModelSpec {
            architecture: config(1).architecture,
            normalisation: Default::default(),
            provenance: Default::default(),
        },
        &Device::Cpu,
        11,
    )
    .unwrap();
    let initial: Vec<f32> = fresh
        .named_vars()
        .into_iter()
        .filter(|(n, _)| n.starts_with("head."))
        .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
        .collect();
    assert_eq!(head(&multi), initial, "the shared head is untouched");
    assert_ne!(weights(&multi), weights(&shared));
}

#[test]
fn adam_with_synthetic_views_learns_and_resumes_exactly_and_refuses_an_sgd_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = (synthetic(64, 1, "a"), synthetic(16, 2, "b"));
    let adam = |epochs: usize| TrainConfig {
        adam: Some(vision::AdamParams {
            lr: 2e-3,
            ..Default::default()
        }),
        view_augment: Some(vision::ViewAugment::default()),
        ..config(epochs)
    };
    // GIVEN four uninterrupted epochs with Adam and turned views
    let straight = dir.path().join("straight.safetensors");
    let report = vision::train(adam(4), &train, &val, &straight, TrainHooks::default()).unwrap();
    let (first, last) = (&report.epochs[0], &report.epochs[3]);
    assert!(
        last.train_loss < 0.8 * first.train_loss,
        "loss did not fall: {first:?} -> {last:?}"
    );
    // WHEN the same run is split in two
    let split = dir.path().join("split.safetensors");
    vision::train(adam(2), &train, &val, &split, TrainHooks::default()).unwrap();
    let resumed_cfg = TrainConfig {
        resume: Some(vision::checkpoint_path(&split)),
        ..adam(4)
    };
    let resumed = vision::train(resumed_cfg, &train, &val, &split, TrainHooks::default()).unwrap();
    // THEN the moments and step counts were restored: the same losses and weights
    for (a, b) in report.epochs.iter().zip(&resumed.epochs) {
        assert_eq!(a.train_loss, b.train_loss, "epoch {}", a.epoch);
    }
    assert_eq!(
        weights(&vision::checkpoint_path(&straight)),
        weights(&vision::checkpoint_path(&split))
    );
    // AND an SGD checkpoint is not resumed with Adam, nor an Adam one with SGD
    let sgd = dir.path().join("sgd.safetensors");
    vision::train(config(1), &train, &val, &sgd, TrainHooks::default()).unwrap();
    let resume_error = |from: &std::path::Path, cfg: TrainConfig| {
        let cfg = TrainConfig {
            resume: Some(vision::checkpoint_path(from)),
            ..cfg
        };
        vision::train(cfg, &train, &val, from, TrainHooks::default())
            .unwrap_err()
            .to_string()
    };
    let err = resume_error(&sgd, adam(2));
    assert!(err.contains("not Adam's"), "{err}");
    let err = resume_error(&straight, config(5));
    assert!(err.contains("not SGD's momentum"), "{err}");
}
