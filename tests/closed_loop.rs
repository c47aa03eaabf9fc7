//! Closed-loop flights of the simulated blimp through the real bridge (gondola protocol,
//! estimator, vehicle services): the paper's square completes within a bounded simulated time,
//! and the same seed flies the same flight.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use runtime::config::Config;
use runtime::experiment::{self, ExperimentOptions, paper_mission};
use runtime::sitl::SitlOptions;

fn options(seed: u64, laps: u32, out: &std::path::Path) -> ExperimentOptions {
    ExperimentOptions {
        sitl: SitlOptions::offline(
            Config::default(),
            seed,
            runtime::localization::LocalizationMode::Truth,
        ),
        laps,
        out_dir: out.to_path_buf(),
        max_sim_time_s: 150.0 * f64::from(laps) + 60.0,
        progress: false,
    }
}

#[test]
fn the_paper_square_completes_in_bounded_time() {
    let dir = tempfile::tempdir().expect("tempdir");
    let stop = Arc::new(AtomicBool::new(false));
    let report = experiment::run(&options(7, 2, dir.path()), &stop).expect("run");
    assert!(report.success, "{:?}", report.failure);
    // GIVEN two laps WHEN flown THEN every item is reached in mission order.
    let (items, _) = paper_mission(2, 1.8);
    let reached: Vec<u16> = report.arrivals.iter().map(|(s, _)| *s).collect();
    assert_eq!(
        reached,
        vec![0, 1, 2, 3, 4, 1, 2, 3, 4, 6, 7],
        "items {}",
        items.len()
    );
    assert_eq!(report.lap_times_s.len(), 2);
    for lap in &report.lap_times_s {
        assert!((20.0..120.0).contains(lap), "lap time {lap} s");
    }
    // Truth localization with 4 cm noise, filtered: well inside the paper's 17.8 cm.
    assert!(
        report.table_ii.horizontal_m.mean < 0.05,
        "{:?}",
        report.table_ii
    );
    assert!(
        report.table_ii.heading_deg.mean < 2.0,
        "{:?}",
        report.table_ii
    );
    for f in ["report.md", "report.json", "trajectory.png", "flight.csv"] {
        let meta = std::fs::metadata(dir.path().join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(meta.len() > 100, "{f} is nearly empty");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("report.json")).expect("read"))
            .expect("json");
    assert_eq!(json["success"], serde_json::Value::Bool(true));
}

#[test]
fn the_same_seed_flies_the_same_flight() {
    let stop = Arc::new(AtomicBool::new(false));
    let run = |seed: u64| {
        let dir = tempfile::tempdir().expect("tempdir");
        let r = experiment::run(&options(seed, 1, dir.path()), &stop).expect("run");
        let csv = std::fs::read_to_string(dir.path().join("flight.csv")).expect("csv");
        (r.arrivals, csv)
    };
    let (a1, c1) = run(3);
    let (a2, c2) = run(3);
    assert_eq!(a1, a2);
    assert_eq!(c1, c2, "flight logs differ for the same seed");
    let (_, c3) = run(4);
    assert_ne!(c1, c3, "a different seed should give a different flight");
}

#[test]
fn the_cnn_localized_blimp_completes_the_square() {
    // The shipped model on rendered frames of an unseen scene variation, filtered; the fix of
    // each frame comes from the render + CNN worker thread one camera period later.
    let dir = tempfile::tempdir().expect("tempdir");
    let stop = Arc::new(AtomicBool::new(false));
    let mut opts = options(11, 1, dir.path());
    opts.sitl.localization = runtime::localization::LocalizationMode::Cnn;
    let report = experiment::run(&opts, &stop).expect("run");
    assert!(report.success, "{:?}", report.failure);
    assert_eq!(report.localization, "cnn");
    assert!(report.localizer.frames > 1000, "{:?}", report.localizer);
    // Loose bounds: the claim here is that CNN localization closes the loop, not its accuracy
    // (BENCHMARKS.md and the report carry the figures).
    assert!(
        report.table_ii.horizontal_m.mean < 0.6,
        "{:?}",
        report.table_ii
    );
    assert!(
        report.table_ii.heading_deg.mean < 15.0,
        "{:?}",
        report.table_ii
    );
}
