//! The `blimp` command line as a user runs it.

use std::path::Path;
use std::process::Command;

fn blimp() -> Command {
    Command::new(env!("CARGO_BIN_EXE_blimp"))
}

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("missions/tests/data")
        .join(name)
}

#[test]
fn sim_flies_the_square_and_exits_zero_with_a_report() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = blimp()
        .args([
            "sim",
            "--no-mavlink",
            "--localization",
            "truth",
            "--seed",
            "2",
            "--out",
        ])
        .arg(dir.path())
        .output()
        .expect("run");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("mission complete"), "{stdout}");
    assert!(stdout.contains("| 3D (cm) |"), "{stdout}");
    assert!(dir.path().join("report.json").exists());
}

#[test]
fn a_failing_mission_exits_nonzero_with_the_reason() {
    let dir = tempfile::tempdir().expect("tempdir");
    // 5 s of simulated time is not enough for a lap.
    let out = blimp()
        .args([
            "sim",
            "--no-mavlink",
            "--localization",
            "truth",
            "--max-time",
            "5",
            "-q",
            "--out",
        ])
        .arg(dir.path())
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("mission not finished after 5 s"));
}

#[test]
fn a_bad_config_value_exits_one_naming_the_key_instead_of_panicking() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (text, key) in [
        (
            "[settings]\npose_rate_hz = nan\n",
            "settings.pose_rate_hz = NaN is outside [1, 100]",
        ),
        (
            "[localization]\noutlier_probability = nan\n",
            "localization.outlier_probability = NaN",
        ),
        ("[settings]\npose_rate_hz = \"fast\"\n", "pose_rate_hz"),
    ] {
        let config = dir.path().join("bad.toml");
        std::fs::write(&config, text).expect("write config");
        let out = blimp()
            .arg("--config")
            .arg(&config)
            .args([
                "sim",
                "--no-mavlink",
                "--no-zenoh",
                "-q",
                "--localization",
                "truth",
                "--out",
            ])
            .arg(dir.path().join("out"))
            .output()
            .expect("run");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{text}: {stderr}");
        assert!(stderr.contains(key), "{text}: {stderr}");
        assert!(stderr.contains("bad.toml"), "the file is named: {stderr}");
    }
}

#[test]
fn mission_show_and_convert_round_trip() {
    let dir = tempfile::tempdir().expect("tempdir");
    let show = blimp()
        .args(["mission", "show"])
        .arg(fixture("square.plan"))
        .output()
        .expect("show");
    let text = String::from_utf8_lossy(&show.stdout);
    assert!(show.status.success(), "{text}");
    assert!(
        text.contains("take off to") && text.contains("jump to item 1"),
        "{text}"
    );
    let wpl = dir.path().join("square.waypoints");
    let back = dir.path().join("back.plan");
    assert!(
        blimp()
            .args(["mission", "convert"])
            .arg(fixture("square.plan"))
            .arg(&wpl)
            .status()
            .expect("convert")
            .success()
    );
    assert!(
        std::fs::read_to_string(&wpl)
            .expect("wpl")
            .starts_with("QGC WPL 110")
    );
    assert!(
        blimp()
            .args(["mission", "convert"])
            .arg(&wpl)
            .arg(&back)
            .status()
            .expect("convert back")
            .success()
    );
    let again = blimp()
        .args(["mission", "show"])
        .arg(&back)
        .output()
        .expect("show back");
    // WPL carries no fence: compare the mission part only.
    let mission = |s: &str| {
        s.lines()
            .take_while(|l| !l.starts_with("fence"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(
        mission(&text),
        mission(&String::from_utf8_lossy(&again.stdout))
    );
}

#[test]
fn a_bad_mission_file_is_a_clear_error() {
    for (name, needle) in [
        ("not_json.plan", "not_json.plan"),
        ("wrong_file_type.plan", "fileType"),
        ("wpl_field_count.waypoints", "line"),
    ] {
        let out = blimp()
            .args(["mission", "show"])
            .arg(fixture(name))
            .output()
            .expect("run");
        assert!(!out.status.success(), "{name} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{name}: {err}");
    }
    let out = blimp()
        .args([
            "sim",
            "--no-mavlink",
            "--localization",
            "truth",
            "--mission",
            "/nonexistent/x.plan",
        ])
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/x.plan"));
}

#[test]
fn sim_flies_a_plan_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let plan = dir.path().join("m.waypoints");
    // Take off, two waypoints, land; local NED frame (1), x/y in metres.
    std::fs::write(
        &plan,
        "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t0\t0\t0\t1\n\
         1\t0\t1\t22\t0\t0\t0\t0\t0\t0\t-1.5\t1\n\
         2\t0\t1\t16\t0\t0.25\t0\t0\t1\t0\t-1.5\t1\n\
         3\t0\t1\t16\t0\t0.25\t0\t0\t1\t1\t-1.5\t1\n\
         4\t0\t1\t21\t0\t0\t0\t0\t1\t1\t0\t1\n",
    )
    .expect("write plan");
    let out = blimp()
        .args([
            "sim",
            "--no-mavlink",
            "--localization",
            "truth",
            "--mission",
        ])
        .arg(&plan)
        .arg("--out")
        .arg(dir.path().join("o"))
        .output()
        .expect("run");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("reached item 2")
            && stdout.contains("reached item 3")
            && stdout.contains("landed"),
        "{stdout}"
    );
}

#[test]
fn train_keeps_each_epoch_average_writes_a_model_eval_loads_and_init_fine_tunes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let run = |args: &[&str]| {
        let out = blimp().args(args).output().expect("run");
        let text = format!(
            "{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        (out.status.success(), text)
    };
    // a 32x32 dataset: (folder, training frames, training sessions, test frames, seed)
    let render = |out: &str, train: &str, sessions: &str, test: &str, seed: &str| {
        let (ok, text) = run(&[
            "dataset",
            "--out",
            out,
            "--width",
            "32",
            "--height",
            "32",
            "--train",
            train,
            "--test",
            test,
            "--train-sessions",
            sessions,
            "--test-sessions",
            "1",
            "--seed",
            seed,
        ]);
        assert!(ok, "{text}");
    };
    let d = data.to_str().expect("utf-8 path");
    render(d, "24", "2", "8", "3");
    let model = dir.path().join("m.safetensors");
    let m = model.to_str().expect("utf-8 path");
    let (ok, text) = run(&[
        "train",
        "--data",
        d,
        "--out",
        m,
        "--epochs",
        "2",
        "--input",
        "32",
        "--widths",
        "4,8",
        "--hidden",
        "0",
        "--keep-epochs",
    ]);
    assert!(ok, "{text}");
    let kept: Vec<_> = (1..=2)
        .map(|n| dir.path().join(format!("m.epoch{n:03}.ckpt.safetensors")))
        .collect();
    for k in &kept {
        assert!(k.is_file(), "{} missing: {text}", k.display());
    }
    assert!(!dir.path().join("m.epoch003.ckpt.safetensors").exists());
    let avg = dir.path().join("avg.safetensors");
    let (ok, text) = run(&[
        "average",
        "--out",
        avg.to_str().expect("utf-8 path"),
        kept[0].to_str().expect("utf-8 path"),
        kept[1].to_str().expect("utf-8 path"),
    ]);
    assert!(ok && text.contains("the mean of 2 models"), "{text}");
    let report = dir.path().join("eval");
    let (ok, text) = run(&[
        "eval",
        "--data",
        d,
        "--model",
        avg.to_str().expect("utf-8 path"),
        "--out",
        report.to_str().expect("utf-8 path"),
    ]);
    assert!(ok && text.contains("8 images"), "{text}");
    // --val: another dataset's test split validates, and the model says which
    let other = dir.path().join("other");
    let o = other.to_str().expect("utf-8 path");
    render(o, "2", "1", "6", "4");
    let validated = dir.path().join("v.safetensors");
    let v = validated.to_str().expect("utf-8 path");
    let (ok, text) = run(&[
        "train", "--data", d, "--val", o, "--out", v, "--epochs", "1", "--input", "32", "--widths",
        "4,8", "--hidden", "0",
    ]);
    let loading = format!(
        "loading 6 test images from {}",
        other.join("test").display()
    );
    assert!(ok && text.contains(&loading), "{text}");
    let provenance = vision::load(&validated, &candle_core::Device::Cpu)
        .expect("load the model")
        .spec()
        .provenance
        .clone();
    assert_eq!(
        provenance.dataset,
        format!("{d} (validation: the test split of {o})"),
        "{text}"
    );
    assert_eq!(provenance.room, "default office (rendered)");
    // Fine-tuning the average: the network comes from the file, so no network options are
    // needed (the default input of 128 px and hidden layer of 256 would not fit it)...
    let tuned = dir.path().join("tuned.safetensors");
    let t = tuned.to_str().expect("utf-8 path");
    let a = avg.to_str().expect("utf-8 path");
    let fine_tune = [
        "train", "--data", d, "--out", t, "--epochs", "1", "--init", a,
    ];
    let (ok, text) = run(&fine_tune);
    assert!(ok && text.contains("best epoch 0"), "{text}");
    assert!(
        vision::load(&tuned, &candle_core::Device::Cpu).is_ok(),
        "{text}"
    );
    // ...options that describe it are accepted, another network or a resume as well refused
    let (ok, text) = run(&[&fine_tune[..], &["--widths", "4,8", "--input", "32"]].concat());
    assert!(ok, "{text}");
    let (ok, text) = run(&[&fine_tune[..], &["--widths", "4,4", "--input", "32"]].concat());
    assert!(!ok && text.contains("cannot start from"), "{text}");
    let (ok, text) = run(&[&fine_tune[..], &["--resume"]].concat());
    assert!(!ok && text.contains("cannot be used with"), "{text}");
    // ...and the input normalisation comes from the file as well (a model exported with its
    // own normalisation fine-tunes with it)
    let mut spec = vision::load(&avg, &candle_core::Device::Cpu)
        .expect("load the average")
        .spec()
        .clone();
    spec.normalisation = vision::Normalisation {
        mean: [0.5; 3],
        std: [0.25; 3],
    };
    let own_norm = dir.path().join("own-norm.safetensors");
    vision::LocNet::new(spec.clone(), &candle_core::Device::Cpu, 7)
        .and_then(|net| net.save(&own_norm))
        .expect("write a model with its own normalisation");
    let (ok, text) = run(&[
        "train",
        "--data",
        d,
        "--out",
        t,
        "--epochs",
        "1",
        "--init",
        own_norm.to_str().expect("utf-8 path"),
    ]);
    assert!(ok, "{text}");
    let tuned_spec = vision::load(&tuned, &candle_core::Device::Cpu)
        .expect("load the tuned model")
        .spec()
        .clone();
    assert_eq!(tuned_spec.normalisation, spec.normalisation, "{text}");
    // A resume, too, takes the network from the checkpoint
    let (ok, text) = run(&[
        "train", "--data", d, "--out", t, "--epochs", "2", "--resume",
    ]);
    assert!(ok && text.contains("epoch 2/2"), "{text}");
    // One input only, or the output among the inputs: refused.
    let (ok, text) = run(&["average", "--out", m, m]);
    assert!(!ok, "{text}");
    let (ok, text) = run(&[
        "average",
        "--out",
        m,
        m,
        kept[0].to_str().expect("utf-8 path"),
    ]);
    assert!(!ok && text.contains("is one of the inputs"), "{text}");
}

#[test]
fn a_bad_signing_key_file_stops_every_command_before_it_starts_and_names_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let not_hex = dir.path().join("passphrase.key");
    std::fs::write(&not_hex, "correct horse battery staple\n").expect("write");
    let missing = dir.path().join("missing.key");
    let config = dir.path().join("blimp.toml");
    std::fs::write(
        &config,
        format!("[security]\nsigning_key_file = {:?}\n", not_hex),
    )
    .expect("write");
    let state = dir.path().join("state");
    let sim = |extra: &[&std::ffi::OsStr]| {
        let mut c = blimp();
        c.args([
            "sim",
            "--serve",
            "--no-mavlink",
            "--no-zenoh",
            "--state-dir",
        ])
        .arg(&state)
        .args(extra);
        c
    };
    let mut with_config = blimp();
    with_config
        .arg("--config")
        .arg(&config)
        .args(["serve", "--no-mavlink", "--no-zenoh", "--state-dir"])
        .arg(&state);
    let mut gondola = blimp();
    gondola
        .args(["gondola", "--link", "udpin:127.0.0.1:0", "--signing-key"])
        .arg(&missing);
    let cases = [
        (
            sim(&["--signing-key".as_ref(), not_hex.as_os_str()]),
            &not_hex,
            "64 hex characters",
        ),
        (with_config, &not_hex, "64 hex characters"),
        (gondola, &missing, "cannot read signing key file"),
    ];
    for (mut cmd, path, reason) in cases {
        let out = cmd.output().expect("run");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{cmd:?}: {stderr}");
        assert!(
            stderr.contains(&path.display().to_string()) && stderr.contains(reason),
            "{cmd:?}: {stderr}"
        );
    }
}
