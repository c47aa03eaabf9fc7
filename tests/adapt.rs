//! `blimp adapt` end to end with the real binary: render a small dataset of a room the shipped
//! model has never seen, adapt to it in a few seconds, and check the model learned the room
//! (its test error falls well below the starting point's); and the refusals of a dataset too
//! small or too narrow.

use std::path::{Path, PathBuf};
use std::process::Command;

fn blimp() -> Command {
    Command::new(env!("CARGO_BIN_EXE_blimp"))
}

fn repainted_office() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("rooms/repainted-office.toml")
}

fn render(out: &Path, train: usize) {
    let status = blimp()
        .args(["dataset", "--quiet", "--width", "128", "--height", "128"])
        .args([
            "--train",
            &train.to_string(),
            "--test",
            "120",
            "--seed",
            "3",
        ])
        .args(["--train-sessions", "4"])
        .arg("--room")
        .arg(repainted_office())
        .arg("--out")
        .arg(out)
        .output()
        .expect("run blimp dataset");
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
}

/// `blimp adapt --minutes MINUTES --data DATA --out OUT`.
fn adapt(minutes: &str, data: &Path, out: &Path) -> std::process::Output {
    blimp()
        .arg("adapt")
        .arg(format!("--minutes={minutes}"))
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(out)
        .output()
        .expect("run blimp adapt")
}

/// Mean 2-D test error of a model on a dataset's test split, cm.
fn test_error_cm(model: &Path, data: &Path) -> f32 {
    let net = runtime::cnn::load_model(model).expect("model");
    let test = blimp::cmd::train::SplitSamples::load(data, "test").expect("test split");
    vision::evaluate(&net, &test, 16, false)
        .expect("evaluate")
        .pos_cm
        .mean
}

#[test]
fn adapting_to_a_new_room_learns_it_within_the_budget() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("room");
    render(&data, 900);
    let model = dir.path().join("adapted.safetensors");
    let out = blimp()
        .args(["adapt", "--minutes", "1", "--seed", "2"])
        .arg("--init")
        .arg(runtime::cnn::default_model_path())
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&model)
        .output()
        .expect("run blimp adapt");
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stderr.contains("plan:"), "{stderr}");
    assert!(
        stdout.contains("validation (held-out session)") && stdout.contains("test split of"),
        "the validation and test Table I: {stdout}"
    );
    assert!(
        stdout.contains("Adam lr 0.0005 cosine, every layer trained"),
        "{stdout}"
    );
    assert!(
        stderr.contains("synthetic views: 75%"),
        "a rendered dataset gives its lens: {stderr}"
    );
    // Rendered 0.2 s apart (`blimp dataset`'s default): the report says to spread them out.
    assert!(
        stdout.contains("note: the training frames are 0.20 s apart"),
        "{stdout}"
    );
    // The model is the best epoch or the last epochs' average, whichever validates better, and
    // the epochs kept for the average are gone.
    assert!(stdout.contains("model: the "), "{stdout}");
    // Glitch repair was tried on the validation session, and the model file keeps what the
    // report says.
    assert!(stderr.contains("repairing glitched frames"), "{stderr}");
    let repair_on = stdout.contains("glitch repair: on");
    assert!(
        repair_on || stdout.contains("glitch repair: off"),
        "{stdout}"
    );
    assert_eq!(
        runtime::cnn::load_model(&model)
            .expect("model")
            .repairs_glitches(),
        repair_on
    );
    // Test-time turns were tried on the validation session, and the model says which it kept.
    assert!(stdout.contains("test-time turns: "), "{stdout}");
    assert!(stderr.contains("with test-time turns"), "{stderr}");
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .expect("read dir")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".epoch"))
        .collect();
    assert!(left.is_empty(), "kept epochs left behind: {left:?}");
    for f in [
        "adapted.curve.png",
        "adapted.history.json",
        "adapted.adapt.md",
    ] {
        assert!(dir.path().join(f).exists(), "{f} written");
    }
    let before = test_error_cm(&runtime::cnn::default_model_path(), &data);
    let after = test_error_cm(&model, &data);
    eprintln!("test error: shipped {before:.1} cm, adapted {after:.1} cm");
    assert!(
        after < 0.8 * before,
        "adapted {after:.1} cm vs the shipped model's {before:.1} cm in the repainted room"
    );
}

#[test]
fn too_small_or_too_narrow_datasets_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().expect("tempdir");
    let small = dir.path().join("small");
    render(&small, 200);
    let out = adapt("1", &small, &dir.path().join("m.safetensors"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("200 training images") && stderr.contains("at least 500"),
        "{stderr}"
    );
    assert!(
        !dir.path().join("m.safetensors").exists(),
        "nothing written"
    );

    for bad in ["0", "-3", "nan", "1e9"] {
        let out = adapt(bad, &small, &dir.path().join("m.safetensors"));
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains("--minutes"),
            "{bad}: {stderr}"
        );
    }

    // A render count out of range is refused before anything is rendered.
    let out_model = dir.path().join("zero-shot.safetensors");
    for bad in ["10", "100001", "18446744073709551615"] {
        let out = blimp()
            .args(["adapt", "--minutes", "1", "--renders", bad, "--room"])
            .arg(repainted_office())
            .arg("--out")
            .arg(&out_model)
            .output()
            .expect("run blimp adapt");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains("--renders must be in 500..=100000"),
            "{bad}: {stderr}"
        );
        assert!(
            !out_model.exists() && !out_model.with_extension("renders").exists(),
            "{bad}: nothing written"
        );
    }
}
