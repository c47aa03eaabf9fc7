//! The blimp's dataset format: camera images paired with poses, written by `blimp dataset`
//! (rendered) and `blimp record` (real camera + motion capture), read by training and
//! evaluation.
//!
//! # Layout
//!
//! ```text
//! DIR/
//!   dataset.toml        format version, image size and format, camera, room, generator settings
//!   train/
//!     poses.csv         one row per frame
//!     000000.jpg ...    the frames (JPEG or PNG, RGB, all the same size)
//!   test/
//!     poses.csv
//!     000000.jpg ...
//! ```
//!
//! `poses.csv` starts with the header `file,timestamp,x,y,z,yaw,roll,pitch,session`; each row is
//! one frame: the image's file name (relative to the split folder), its timestamp in seconds
//! (rendered: time within the session; recorded: Unix time), the camera carrier's position in
//! the room's local NED frame in metres (origin on the floor at the centre of the flight area, x
//! north, y east, z down, so height is `-z`), yaw, roll and pitch in radians (yaw 0 along +x,
//! positive clockwise seen from above, in (-pi, pi]; roll positive right side down; pitch positive
//! nose up) and the recording session, a non-negative integer. Sessions never span splits.
//!
//! `dataset.toml` holds `format_version` ([`FORMAT_VERSION`]), `source` (`rendered` or
//! `recorded`), `[image]` (`width_px`, `height_px`, `format` = `jpeg` or `png`), free-form
//! `[camera]`, `[room]` and `[generator]` tables (the settings that made the data, so it can be
//! made again), and `[splits.NAME]` with the `count` of rows and the `sessions` in each split.
//!
//! # Loading checks it
//!
//! [`load`] reads `dataset.toml` and every split's `poses.csv` and checks that each row parses,
//! names an image that exists and has the declared size, that counts and sessions agree, and that
//! no session is in two splits. Every error names the file and, for a row, the line
//! ([`DatasetError`]).
//!
//! # Sizes
//!
//! The paper used 150,000 training and 14,000 test images; `blimp dataset` defaults to 15,000 /
//! 1,400 (the same ratio, a tenth of the size), which a 2-core machine renders in minutes and a CPU
//! can train on. [`coverage`] summarises where a split's poses are.
//!
//! ```
//! use dataset::{ImageFormat, ImageInfo, PoseRow, SplitWriter};
//! let dir = tempfile::tempdir().unwrap();
//! let image = ImageInfo { width_px: 8, height_px: 8, format: ImageFormat::Png };
//! let mut w = SplitWriter::create(dir.path(), "train", &image).unwrap();
//! let pose = PoseRow { file: String::new(), timestamp_s: 0.0, position_ned_m: [0.0, 0.0, -1.5], yaw_rad: 0.0, roll_rad: 0.0, pitch_rad: 0.0, session: 0 };
//! w.write_image(pose, &image::RgbImage::new(8, 8)).unwrap();
//! let split = w.finish().unwrap();
//! let mut info = dataset::DatasetInfo::new(image, "rendered");
//! info.splits.insert("train".into(), split);
//! dataset::write_info(dir.path(), &info).unwrap();
//! let ds = dataset::load(dir.path()).unwrap();
//! assert_eq!(ds.split("train").unwrap().samples.len(), 1);
//! ```
#![warn(missing_docs)]

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::fs::{self, File};
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use image::{ImageEncoder, RgbImage};
use serde::{Deserialize, Serialize};

mod coverage;
mod error;
mod format;
mod reader;
mod writer;

pub use coverage::{Coverage, coverage};
pub use error::DatasetError;
use error::io;
use format::check_file_name;
pub use format::{
    DatasetInfo, FORMAT_VERSION, INFO_FILE, ImageFormat, ImageInfo, POSES_FILE, POSES_HEADER,
    PoseRow, SplitInfo,
};
pub use reader::{Dataset, ImageCheck, Split, load, load_with, read_info, read_poses};
pub use writer::{SplitWriter, encode, write_info};

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: usize, session: u32) -> PoseRow {
        PoseRow {
            file: String::new(),
            timestamp_s: i as f64 * 0.1,
            position_ned_m: [0.1 * i as f64 - 1.0, -0.05 * i as f64, -1.5],
            yaw_rad: 0.3 * i as f64 - 3.0,
            roll_rad: 0.01,
            pitch_rad: -0.02,
            session,
        }
    }

    fn write_small(root: &Path, format: ImageFormat) -> DatasetInfo {
        let image = ImageInfo {
            width_px: 16,
            height_px: 12,
            format,
        };
        let mut info = DatasetInfo::new(image, "rendered");
        for (split, sessions) in [("train", [0u32, 1]), ("test", [2, 3])] {
            let mut w = SplitWriter::create(root, split, &image).expect("create");
            for i in 0..6 {
                let img = RgbImage::from_fn(16, 12, |x, y| {
                    image::Rgb([(x * 15) as u8, (y * 20) as u8, i as u8 * 40])
                });
                w.write_image(sample(i, sessions[i / 3]), &img)
                    .expect("write");
            }
            info.splits
                .insert(split.into(), w.finish().expect("finish"));
        }
        info.generator
            .insert("seed".into(), toml::Value::Integer(7));
        write_info(root, &info).expect("info");
        info
    }

    #[test]
    fn round_trip_png_and_jpeg() {
        for format in [ImageFormat::Png, ImageFormat::Jpeg] {
            let dir = tempfile::tempdir().expect("tempdir");
            let info = write_small(dir.path(), format);
            let ds = load(dir.path()).expect("load");
            assert_eq!(ds.info, info);
            let train = ds.split("train").expect("train");
            assert_eq!(train.samples.len(), 6);
            for (i, s) in train.samples.iter().enumerate() {
                let want = sample(i, [0, 1][i / 3]);
                assert_eq!(s.session, want.session);
                assert!(
                    (s.position_ned_m[0] - want.position_ned_m[0]).abs() < 1e-5
                        && (s.yaw_rad - want.yaw_rad).abs() < 1e-6
                );
                assert_eq!(s.file, format!("{i:06}.{}", format.extension()));
            }
            let img = train.load_image(5).expect("image");
            assert_eq!(img.dimensions(), (16, 12));
            if format == ImageFormat::Png {
                assert_eq!(img.get_pixel(3, 4).0, [45, 80, 200]);
            }
        }
    }

    #[test]
    fn a_session_appended_to_a_split_follows_its_rows_and_replaces_no_frame() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut info = write_small(dir.path(), ImageFormat::Png);
        let image = info.image;
        let img = RgbImage::from_pixel(16, 12, image::Rgb([9, 9, 9]));
        let mut w = SplitWriter::append(dir.path(), "train", &image).expect("append");
        for i in 6..9 {
            w.write_image(sample(i, 5), &img).expect("write");
        }
        let split = w.finish().expect("finish");
        assert_eq!(split.count, 9);
        assert_eq!(split.sessions, [0, 1, 5]);
        info.splits.insert("train".into(), split);
        write_info(dir.path(), &info).expect("info");
        let ds = load(dir.path()).expect("load");
        let train = ds.split("train").expect("train");
        let files: Vec<_> = train.samples.iter().map(|s| s.file.as_str()).collect();
        assert_eq!(
            files[5..],
            ["000005.png", "000006.png", "000007.png", "000008.png"]
        );
        assert_eq!(
            train.load_image(2).expect("old frame").get_pixel(3, 4).0,
            [45, 80, 80]
        );
        assert_eq!(
            train.load_image(8).expect("new frame").get_pixel(3, 4).0,
            [9, 9, 9]
        );

        // A frame in the way of the next name is an error, not written over.
        let stray = dir.path().join("train").join("000009.png");
        std::fs::write(&stray, b"not ours").expect("stray");
        let mut w = SplitWriter::append(dir.path(), "train", &image).expect("append");
        let e = w.write_image(sample(9, 6), &img).expect_err("in the way");
        assert!(e.to_string().contains("never replaces"), "{e}");
        assert_eq!(std::fs::read(&stray).expect("stray"), b"not ours");

        // A damaged poses.csv is refused before anything is added.
        let csv = dir.path().join("test").join(POSES_FILE);
        let mut text = std::fs::read_to_string(&csv).expect("csv");
        text.push_str("000006.png,oops\n");
        std::fs::write(&csv, &text).expect("damage");
        SplitWriter::append(dir.path(), "test", &image).expect_err("damaged");
        assert_eq!(std::fs::read_to_string(&csv).expect("csv"), text);
    }

    fn expect_err(root: &Path) -> String {
        match load(root) {
            Ok(_) => panic!("loaded a bad dataset"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn bad_files_name_the_file_and_line() {
        let dir = tempfile::tempdir().expect("tempdir");
        write_small(dir.path(), ImageFormat::Png);
        let csv = dir.path().join("train").join(POSES_FILE);
        let good = fs::read_to_string(&csv).expect("read");

        // A missing image.
        fs::remove_file(dir.path().join("train/000003.png")).expect("rm");
        let e = expect_err(dir.path());
        assert!(
            e.contains("train/poses.csv:5:") && e.contains("000003.png does not exist"),
            "{e}"
        );
        write_small(dir.path(), ImageFormat::Png);

        // A bad row.
        let bad = good.replacen("0.000000,-1.00000", "0.000000,one", 1);
        fs::write(&csv, bad).expect("write");
        let e = expect_err(dir.path());
        assert!(
            e.contains("train/poses.csv:2: x `one` is not a number"),
            "{e}"
        );
        let short: String = good
            .lines()
            .take(3)
            .map(|l| format!("{l}\n"))
            .collect::<String>()
            + "000003.png,1.0,2.0\n";
        fs::write(&csv, short).expect("write");
        let e = expect_err(dir.path());
        assert!(
            e.contains("train/poses.csv:4: expected 9 comma-separated fields"),
            "{e}"
        );
        fs::write(&csv, good.replacen(POSES_HEADER, "file,t,x", 1)).expect("write");
        assert!(expect_err(dir.path()).contains("poses.csv:1: header"));
        fs::write(&csv, &good).expect("write");

        // A wrong image size.
        RgbImage::new(10, 10)
            .save(dir.path().join("test/000004.png"))
            .expect("save");
        let e = expect_err(dir.path());
        assert!(
            e.contains("test/poses.csv:6: image") && e.contains("is 10x10, expected 16x12"),
            "{e}"
        );
        write_small(dir.path(), ImageFormat::Png);

        // Count and session mismatches, a missing dataset.toml, another version.
        fs::write(
            &csv,
            good.lines()
                .take(4)
                .map(|l| format!("{l}\n"))
                .collect::<String>(),
        )
        .expect("write");
        assert!(expect_err(dir.path()).contains("3 rows, but dataset.toml declares count = 6"));
        fs::write(&csv, &good).expect("write");
        let info_path = dir.path().join(INFO_FILE);
        let info = fs::read_to_string(&info_path).expect("read");
        fs::write(
            &info_path,
            info.replace("format_version = 1", "format_version = 9"),
        )
        .expect("write");
        assert!(expect_err(dir.path()).contains("format_version 9 is not supported"));
        fs::remove_file(&info_path).expect("rm");
        assert!(expect_err(dir.path()).contains("dataset.toml"));
        // A session in both splits.
        let test_csv = dir.path().join("test").join(POSES_FILE);
        write_small(dir.path(), ImageFormat::Png);
        let t = fs::read_to_string(&test_csv).expect("read");
        fs::write(&test_csv, t.replace(",2\n", ",1\n")).expect("write");
        let e = expect_err(dir.path());
        assert!(e.contains("sessions"), "{e}");
    }

    #[test]
    fn duplicate_and_escaping_file_names_are_rejected() {
        assert!(PoseRow::parse_row("../x.png,0,0,0,0,0,0,0,1").is_err());
        assert!(PoseRow::parse_row("/x.png,0,0,0,0,0,0,0,1").is_err());
        assert!(PoseRow::parse_row("x.png,0,0,0,NaN,0,0,0,1").is_err());
        assert!(PoseRow::parse_row("x.png,0,0,0,0,0,0,0,-1").is_err());
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join(POSES_FILE);
        fs::write(
            &p,
            format!("{POSES_HEADER}\na.png,0,0,0,0,0,0,0,1\na.png,0,0,0,0,0,0,0,1\n"),
        )
        .expect("write");
        let e = read_poses(&p).expect_err("duplicate").to_string();
        assert!(
            e.contains(":3: file `a.png` is already named on line 2"),
            "{e}"
        );
    }

    #[test]
    fn coverage_counts_cells_and_headings() {
        let samples: Vec<PoseRow> = (0..20).map(|i| sample(i, (i / 10) as u32)).collect();
        let c = coverage(&samples, 3.0, 0.5);
        assert_eq!(c.count, 20);
        assert_eq!(c.sessions, 2);
        assert_eq!(c.cells_total, 36);
        assert!(c.cells_covered > 3 && c.cells_covered <= 20);
        assert_eq!(c.heading_histogram.iter().sum::<usize>(), 20);
        assert!(c.heading_bins_covered >= 18);
        assert!(c.to_string().contains("20 frames, 2 sessions"));
        assert_eq!(coverage(&[], 3.0, 0.5).to_string(), "0 frames");
    }
}
