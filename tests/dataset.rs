//! `blimp dataset` end to end through the library: generate a small rendered dataset, load it
//! back with the `dataset` crate, check sessions, scene variations and coverage, determinism,
//! and the loader's errors on a damaged copy.

use std::path::Path;

use blimp::cmd::dataset::{DatasetArgs, generate, inspect};
use dataset::ImageFormat;

/// A camera file next to the dataset: 32x32, a little tilted up.
fn camera_file(out: &Path) -> std::path::PathBuf {
    let path = out.join("camera.toml");
    std::fs::write(&path, "height_px = 32\nhfov_deg = 90.0\ntilt_deg = 5.0\n")
        .expect("camera file");
    path
}

fn args(out: &Path) -> DatasetArgs {
    DatasetArgs {
        out: Some(out.to_path_buf()),
        train: 24,
        test: 8,
        seed: 5,
        train_sessions: 3,
        test_sessions: 2,
        width: Some(32),
        height: None,
        camera: Some(camera_file(out)),
        format: ImageFormat::Png,
        room: None,
        random_rooms: None,
        room_family: None,
        glitch_rate: 0.2,
        clean: false,
        frame_interval: 0.2,
        threads: Some(2),
        inspect: None,
        plot: None,
        quiet: true,
    }
}

#[test]
fn generated_dataset_loads_with_disjoint_sessions_and_unseen_test_scenes() {
    let dir = tempfile::tempdir().expect("tempdir");
    generate(&args(dir.path()), dir.path()).expect("generate");
    let ds = dataset::load(dir.path()).expect("load");
    let (train, test) = (
        ds.split("train").expect("train"),
        ds.split("test").expect("test"),
    );
    assert_eq!((train.samples.len(), test.samples.len()), (24, 8));
    assert_eq!(ds.info.splits["train"].sessions, vec![0, 1, 2]);
    assert_eq!(ds.info.splits["test"].sessions, vec![3, 4]);
    for s in train.samples.iter().chain(&test.samples) {
        assert!(s.position_ned_m[0].abs() <= 1.5 && s.position_ned_m[1].abs() <= 1.5);
        assert!((1.0..=2.5).contains(&s.height_m()));
        assert!(s.roll_rad.abs() < 0.11 && s.pitch_rad.abs() < 0.11);
    }
    assert_eq!(train.load_image(3).expect("image").dimensions(), (32, 32));
    // Every session's scene variation is recorded, and no test scene equals a training one.
    let sessions = ds.info.generator["sessions"]
        .as_table()
        .expect("sessions table");
    assert_eq!(sessions.len(), 5);
    for t in ["3", "4"] {
        for s in ["0", "1", "2"] {
            assert_ne!(sessions[t], sessions[s]);
        }
    }
    assert_eq!(ds.info.camera["width_px"].as_integer(), Some(32));
    assert_eq!(ds.info.camera["height_px"].as_integer(), Some(32));
    assert_eq!(ds.info.camera["tilt_deg"].as_float(), Some(5.0));
    assert_eq!(ds.info.room["flight_area_m"].as_float(), Some(3.0));

    let report = inspect(dir.path(), None).expect("inspect");
    assert!(
        report.contains("train: 24 frames, 3 sessions")
            && report.contains("test: 8 frames, 2 sessions"),
        "{report}"
    );
    assert!(
        dir.path()
            .join("coverage.png")
            .metadata()
            .expect("plot")
            .len()
            > 1000
    );
}

#[test]
fn the_same_seed_gives_the_same_bytes() {
    let (a, b) = (
        tempfile::tempdir().expect("tempdir"),
        tempfile::tempdir().expect("tempdir"),
    );
    let mut small = args(a.path());
    (small.train, small.test) = (6, 3);
    generate(&small, a.path()).expect("generate a");
    small.threads = Some(1);
    generate(&small, b.path()).expect("generate b");
    for f in [
        "train/poses.csv",
        "test/poses.csv",
        "train/000000.png",
        "train/000005.png",
        "test/000002.png",
        "dataset.toml",
    ] {
        assert_eq!(
            std::fs::read(a.path().join(f)).expect("a"),
            std::fs::read(b.path().join(f)).expect("b"),
            "{f}"
        );
    }
    small.seed = 6;
    generate(&small, b.path()).expect("generate c");
    assert_ne!(
        std::fs::read(a.path().join("train/poses.csv")).expect("a"),
        std::fs::read(b.path().join("train/poses.csv")).expect("c")
    );
}

#[test]
fn a_damaged_dataset_is_reported_with_file_and_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut small = args(dir.path());
    (small.train, small.test) = (4, 2);
    generate(&small, dir.path()).expect("generate");
    let csv = dir.path().join("test/poses.csv");
    let text = std::fs::read_to_string(&csv).expect("read");
    std::fs::write(&csv, text.replacen(",3\n", ",three\n", 1)).expect("write");
    let e = dataset::load(dir.path()).expect_err("bad row").to_string();
    assert!(e.contains("test/poses.csv:2: session `three`"), "{e}");
    std::fs::write(&csv, text).expect("write");
    std::fs::remove_file(dir.path().join("train/000002.png")).expect("rm");
    let e = inspect(dir.path(), None)
        .expect_err("missing image")
        .to_string();
    assert!(
        e.contains("train/poses.csv:4: image") && e.contains("does not exist"),
        "{e}"
    );
}

#[test]
fn random_rooms_give_every_session_its_own_room_and_test_rooms_are_unseen() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = DatasetArgs {
        random_rooms: Some(4),
        train: 16,
        ..args(dir.path())
    };
    generate(&a, dir.path()).expect("generate");
    let ds = dataset::load(dir.path()).expect("load");
    assert_eq!(
        ds.info.splits["train"].sessions,
        vec![0, 1, 2, 3],
        "one session per room"
    );
    assert_eq!(ds.info.splits["test"].sessions, vec![4, 5]);
    let rooms: Vec<sim::render::Room> = (0..6)
        .map(|s| {
            let path = dir
                .path()
                .join("rooms")
                .join(format!("session-{s:04}.toml"));
            blimp::cmd::dataset::read_room(&path).expect("a session's room file")
        })
        .collect();
    for (i, r) in rooms.iter().enumerate() {
        for other in &rooms[i + 1..] {
            assert_ne!(r, other, "every session has its own room");
        }
    }
    assert_eq!(ds.info.room["flight_area_m"].as_float(), Some(3.0));
    // The same seed renders the same rooms and images.
    let again = tempfile::tempdir().expect("tempdir");
    generate(&a, again.path()).expect("generate again");
    for s in 0..6 {
        let f = format!("rooms/session-{s:04}.toml");
        assert_eq!(
            std::fs::read(dir.path().join(&f)).expect("room"),
            std::fs::read(again.path().join(&f)).expect("room again")
        );
    }
    let (one, two) = (
        dataset::load(dir.path()).expect("load"),
        dataset::load(again.path()).expect("load"),
    );
    let (x, y) = (
        one.split("test").expect("test"),
        two.split("test").expect("test"),
    );
    assert_eq!(
        x.load_image(3).expect("image"),
        y.load_image(3).expect("image")
    );
    // A room family the flight area does not fit in is refused, naming the problem.
    let family = dir.path().join("family.toml");
    std::fs::write(&family, "width_m = [2.0, 3.0]\nlength_m = [2.0, 3.0]\n").expect("family");
    let bad = DatasetArgs {
        room_family: Some(family),
        ..a.clone()
    };
    let e = format!("{:#}", generate(&bad, again.path()).expect_err("too small"));
    assert!(e.contains("flight area"), "{e}");
}
