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
//! use dataset::{ImageFormat, ImageInfo, Sample, SplitWriter};
//! let dir = tempfile::tempdir().unwrap();
//! let image = ImageInfo { width_px: 8, height_px: 8, format: ImageFormat::Png };
//! let mut w = SplitWriter::create(dir.path(), "train", &image).unwrap();
//! let pose = Sample { file: String::new(), timestamp_s: 0.0, position_ned_m: [0.0, 0.0, -1.5], yaw_rad: 0.0, roll_rad: 0.0, pitch_rad: 0.0, session: 0 };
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

/// The format version this crate writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// The first line of every `poses.csv`.
pub const POSES_HEADER: &str = "file,timestamp,x,y,z,yaw,roll,pitch,session";
/// The dataset description's file name.
pub const INFO_FILE: &str = "dataset.toml";
/// A split's pose table's file name.
pub const POSES_FILE: &str = "poses.csv";

/// The frames' file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    /// JPEG (quality 90), about a tenth of the PNG size.
    Jpeg,
    /// PNG, lossless.
    Png,
}

impl ImageFormat {
    /// The file extension (`jpg`, `png`).
    pub fn extension(self) -> &'static str {
        match self {
            ImageFormat::Jpeg => "jpg",
            ImageFormat::Png => "png",
        }
    }
}

impl std::str::FromStr for ImageFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "jpeg" | "jpg" => Ok(ImageFormat::Jpeg),
            "png" => Ok(ImageFormat::Png),
            _ => Err(format!("unknown image format `{s}` (expected jpeg or png)")),
        }
    }
}

/// The frames' size and format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageInfo {
    /// Width, px.
    pub width_px: u32,
    /// Height, px.
    pub height_px: u32,
    /// File format.
    pub format: ImageFormat,
}

/// One split's summary in `dataset.toml`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitInfo {
    /// Rows in `poses.csv`.
    pub count: usize,
    /// The sessions in the split, ascending.
    pub sessions: Vec<u32>,
}

/// `dataset.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetInfo {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// `rendered` or `recorded`.
    pub source: String,
    /// Frame size and format.
    pub image: ImageInfo,
    /// Camera settings (free-form; the renderer's camera model for rendered data).
    #[serde(default)]
    pub camera: toml::Table,
    /// Room settings (free-form; the room file for rendered data).
    #[serde(default)]
    pub room: toml::Table,
    /// Generator or recorder settings (free-form).
    #[serde(default)]
    pub generator: toml::Table,
    /// The splits by name.
    #[serde(default)]
    pub splits: BTreeMap<String, SplitInfo>,
}

impl DatasetInfo {
    /// An empty description for frames of `image`.
    pub fn new(image: ImageInfo, source: &str) -> Self {
        Self {
            format_version: FORMAT_VERSION,
            source: source.into(),
            image,
            camera: toml::Table::new(),
            room: toml::Table::new(),
            generator: toml::Table::new(),
            splits: BTreeMap::new(),
        }
    }
}

/// One frame's row in `poses.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Image file name, relative to the split folder.
    pub file: String,
    /// Timestamp, s.
    pub timestamp_s: f64,
    /// Position, local NED, m.
    pub position_ned_m: [f64; 3],
    /// Yaw, rad.
    pub yaw_rad: f64,
    /// Roll, rad.
    pub roll_rad: f64,
    /// Pitch, rad.
    pub pitch_rad: f64,
    /// Recording session.
    pub session: u32,
}

impl Sample {
    /// The row as written in `poses.csv` (no newline).
    pub fn to_row(&self) -> String {
        let p = self.position_ned_m;
        format!(
            "{},{:.6},{:.5},{:.5},{:.5},{:.6},{:.6},{:.6},{}",
            self.file,
            self.timestamp_s,
            p[0],
            p[1],
            p[2],
            self.yaw_rad,
            self.roll_rad,
            self.pitch_rad,
            self.session
        )
    }

    /// Parses a row (without its newline).
    pub fn parse_row(row: &str) -> Result<Self, String> {
        let f: Vec<&str> = row.split(',').map(str::trim).collect();
        if f.len() != 9 {
            return Err(format!(
                "expected 9 comma-separated fields ({POSES_HEADER}), found {}",
                f.len()
            ));
        }
        check_file_name(f[0])?;
        let num = |i: usize, name: &str| -> Result<f64, String> {
            let v: f64 = f[i]
                .parse()
                .map_err(|_| format!("{name} `{}` is not a number", f[i]))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(format!("{name} `{}` is not finite", f[i]))
            }
        };
        let session = f[8]
            .parse()
            .map_err(|_| format!("session `{}` is not a non-negative integer", f[8]))?;
        Ok(Self {
            file: f[0].into(),
            timestamp_s: num(1, "timestamp")?,
            position_ned_m: [num(2, "x")?, num(3, "y")?, num(4, "z")?],
            yaw_rad: num(5, "yaw")?,
            roll_rad: num(6, "roll")?,
            pitch_rad: num(7, "pitch")?,
            session,
        })
    }

    /// Height above the floor, m.
    pub fn height_m(&self) -> f64 {
        -self.position_ned_m[2]
    }
}

fn check_file_name(name: &str) -> Result<(), String> {
    if name.is_empty() {
        return Err("empty file name".into());
    }
    if name.starts_with('/')
        || name.split(['/', '\\']).any(|c| c == ".." || c.is_empty())
        || name.contains('"')
    {
        return Err(format!(
            "file name `{name}` must be a relative path inside the split folder"
        ));
    }
    Ok(())
}

/// What went wrong reading or writing a dataset; every variant names the file (and the line).
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// `dataset.toml` is not valid.
    #[error("{}: {source}", path.display())]
    Info {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: toml::de::Error,
    },
    /// `dataset.toml` has another format version, or is inconsistent.
    #[error("{}: {message}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A bad row (or header) in `poses.csv`.
    #[error("{}:{line}: {message}", path.display())]
    Row {
        /// The `poses.csv`.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A row names an image that does not exist.
    #[error("{}:{line}: image {} does not exist", path.display(), image.display())]
    MissingImage {
        /// The `poses.csv`.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The image.
        image: PathBuf,
    },
    /// An image is not the size `dataset.toml` declares.
    #[error("{}:{line}: image {} is {}x{}, expected {}x{} (dataset.toml)", path.display(), image.display(), found.0, found.1, expected.0, expected.1)]
    ImageSize {
        /// The `poses.csv`.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The image.
        image: PathBuf,
        /// Declared size.
        expected: (u32, u32),
        /// Actual size.
        found: (u32, u32),
    },
    /// An image cannot be decoded (or encoded).
    #[error("{}: {source}", image.display())]
    Image {
        /// The image.
        image: PathBuf,
        /// The cause.
        #[source]
        source: image::ImageError,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Encodes an image as `format` (JPEG quality 90).
pub fn encode(image: &RgbImage, format: ImageFormat) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::new();
    match format {
        ImageFormat::Png => image::codecs::png::PngEncoder::new(&mut out).write_image(
            image.as_raw(),
            image.width(),
            image.height(),
            image::ColorType::Rgb8,
        )?,
        ImageFormat::Jpeg => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .write_image(
                image.as_raw(),
                image.width(),
                image.height(),
                image::ColorType::Rgb8,
            )?,
    }
    Ok(out)
}

/// Writes one split: frames and `poses.csv`, row by row (a crash leaves the rows written so far).
#[derive(Debug)]
pub struct SplitWriter {
    dir: PathBuf,
    image: ImageInfo,
    csv: BufWriter<File>,
    csv_path: PathBuf,
    count: usize,
    sessions: BTreeSet<u32>,
}

impl SplitWriter {
    /// Creates `root/split/` and its `poses.csv` (replacing an existing one).
    pub fn create(root: &Path, split: &str, image: &ImageInfo) -> Result<Self, DatasetError> {
        let dir = root.join(split);
        fs::create_dir_all(&dir).map_err(io(&dir))?;
        let csv_path = dir.join(POSES_FILE);
        let mut csv = BufWriter::new(File::create(&csv_path).map_err(io(&csv_path))?);
        writeln!(csv, "{POSES_HEADER}").map_err(io(&csv_path))?;
        Ok(Self {
            dir,
            image: *image,
            csv,
            csv_path,
            count: 0,
            sessions: BTreeSet::new(),
        })
    }

    /// The split folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file name the next frame gets (`000042.jpg`).
    pub fn next_file_name(&self) -> String {
        format!("{:06}.{}", self.count, self.image.format.extension())
    }

    /// Encodes and writes the next frame, naming it [`next_file_name`](Self::next_file_name)
    /// (the sample's `file` is replaced); returns the name.
    pub fn write_image(
        &mut self,
        sample: Sample,
        image: &RgbImage,
    ) -> Result<String, DatasetError> {
        let name = self.next_file_name();
        if image.dimensions() != (self.image.width_px, self.image.height_px) {
            return Err(DatasetError::Invalid {
                path: self.dir.join(&name),
                message: format!(
                    "frame is {}x{}, the split is {}x{}",
                    image.width(),
                    image.height(),
                    self.image.width_px,
                    self.image.height_px
                ),
            });
        }
        let bytes = encode(image, self.image.format).map_err(|source| DatasetError::Image {
            image: self.dir.join(&name),
            source,
        })?;
        self.write_encoded(
            Sample {
                file: name.clone(),
                ..sample
            },
            &bytes,
        )?;
        Ok(name)
    }

    /// Writes an already encoded frame under `sample.file` and appends its row.
    pub fn write_encoded(&mut self, sample: Sample, bytes: &[u8]) -> Result<(), DatasetError> {
        check_file_name(&sample.file).map_err(|message| DatasetError::Invalid {
            path: self.csv_path.clone(),
            message,
        })?;
        let path = self.dir.join(&sample.file);
        fs::write(&path, bytes).map_err(io(&path))?;
        writeln!(self.csv, "{}", sample.to_row()).map_err(io(&self.csv_path))?;
        self.count += 1;
        self.sessions.insert(sample.session);
        Ok(())
    }

    /// Rows written so far.
    pub fn count(&self) -> usize {
        self.count
    }

    /// Flushes `poses.csv`; returns the split's summary for `dataset.toml`.
    pub fn finish(mut self) -> Result<SplitInfo, DatasetError> {
        self.csv.flush().map_err(io(&self.csv_path))?;
        self.csv.get_ref().sync_all().map_err(io(&self.csv_path))?;
        Ok(SplitInfo {
            count: self.count,
            sessions: self.sessions.into_iter().collect(),
        })
    }
}

/// Writes `root/dataset.toml` (atomically: a temporary file renamed into place).
pub fn write_info(root: &Path, info: &DatasetInfo) -> Result<(), DatasetError> {
    let path = root.join(INFO_FILE);
    let text = toml::to_string(info).map_err(|e| DatasetError::Invalid {
        path: path.clone(),
        message: e.to_string(),
    })?;
    let tmp = root.join(format!(".{INFO_FILE}.tmp"));
    fs::write(&tmp, text).map_err(io(&tmp))?;
    fs::rename(&tmp, &path).map_err(io(&path))
}

/// A loaded dataset.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// The dataset folder.
    pub root: PathBuf,
    /// `dataset.toml`.
    pub info: DatasetInfo,
    /// The splits by name.
    pub splits: BTreeMap<String, Split>,
}

impl Dataset {
    /// A split by name.
    pub fn split(&self, name: &str) -> Option<&Split> {
        self.splits.get(name)
    }
}

/// One split: its folder and rows.
#[derive(Clone, Debug)]
pub struct Split {
    /// The split's name (`train`, `test`).
    pub name: String,
    /// Its folder.
    pub dir: PathBuf,
    /// The rows of `poses.csv`, in order.
    pub samples: Vec<Sample>,
    /// The declared frame size and format.
    pub image: ImageInfo,
}

impl Split {
    /// The path of sample `index`'s image.
    pub fn image_path(&self, index: usize) -> Option<PathBuf> {
        self.samples.get(index).map(|s| self.dir.join(&s.file))
    }

    /// Decodes sample `index`'s image and checks its size (errors name `poses.csv` and the line).
    pub fn load_image(&self, index: usize) -> Result<RgbImage, DatasetError> {
        let csv = self.dir.join(POSES_FILE);
        let Some(sample) = self.samples.get(index) else {
            return Err(DatasetError::Invalid {
                path: csv,
                message: format!("no sample {index} (the split has {})", self.samples.len()),
            });
        };
        let path = self.dir.join(&sample.file);
        let line = index + 2;
        if !path.is_file() {
            return Err(DatasetError::MissingImage {
                path: csv,
                line,
                image: path,
            });
        }
        let img = image::open(&path)
            .map_err(|source| DatasetError::Image {
                image: path.clone(),
                source,
            })?
            .to_rgb8();
        let expected = (self.image.width_px, self.image.height_px);
        if img.dimensions() != expected {
            return Err(DatasetError::ImageSize {
                path: csv,
                line,
                image: path,
                expected,
                found: img.dimensions(),
            });
        }
        Ok(img)
    }
}

/// How thoroughly [`load_with`] checks the images.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageCheck {
    /// Every image exists and its header declares the right size (the default; reads a few
    /// bytes per image).
    Header,
    /// Every image exists.
    Exists,
    /// Rows only.
    None,
}

/// Loads and checks a dataset (rows, images exist with the declared size, counts, sessions).
pub fn load(root: &Path) -> Result<Dataset, DatasetError> {
    load_with(root, ImageCheck::Header)
}

/// [`load`] with a choice of image checks.
pub fn load_with(root: &Path, check: ImageCheck) -> Result<Dataset, DatasetError> {
    let info_path = root.join(INFO_FILE);
    let text = fs::read_to_string(&info_path).map_err(io(&info_path))?;
    let info: DatasetInfo = toml::from_str(&text).map_err(|source| DatasetError::Info {
        path: info_path.clone(),
        source,
    })?;
    let invalid = |message: String| DatasetError::Invalid {
        path: info_path.clone(),
        message,
    };
    if info.format_version != FORMAT_VERSION {
        return Err(invalid(format!(
            "format_version {} is not supported (this build reads {FORMAT_VERSION})",
            info.format_version
        )));
    }
    if info.image.width_px == 0 || info.image.height_px == 0 {
        return Err(invalid("image size must be at least 1x1".into()));
    }
    let mut splits = BTreeMap::new();
    let mut owner: BTreeMap<u32, String> = BTreeMap::new();
    for (name, declared) in &info.splits {
        if check_file_name(name).is_err() || name.contains('/') {
            return Err(invalid(format!(
                "split name `{name}` must be a plain folder name"
            )));
        }
        let dir = root.join(name);
        let csv = dir.join(POSES_FILE);
        let samples = read_poses(&csv)?;
        if samples.len() != declared.count {
            return Err(DatasetError::Invalid {
                path: csv,
                message: format!(
                    "{} rows, but dataset.toml declares count = {}",
                    samples.len(),
                    declared.count
                ),
            });
        }
        let sessions: BTreeSet<u32> = samples.iter().map(|s| s.session).collect();
        let declared_sessions: BTreeSet<u32> = declared.sessions.iter().copied().collect();
        if sessions != declared_sessions {
            return Err(DatasetError::Invalid {
                path: csv,
                message: format!(
                    "sessions {sessions:?} differ from dataset.toml's {declared_sessions:?}"
                ),
            });
        }
        for s in sessions {
            if let Some(other) = owner.insert(s, name.clone()) {
                return Err(invalid(format!(
                    "session {s} is in both splits `{other}` and `{name}`"
                )));
            }
        }
        if check != ImageCheck::None {
            for (i, s) in samples.iter().enumerate() {
                let image = dir.join(&s.file);
                let line = i + 2;
                if !image.is_file() {
                    return Err(DatasetError::MissingImage {
                        path: csv,
                        line,
                        image,
                    });
                }
                if check == ImageCheck::Header {
                    let found =
                        image::image_dimensions(&image).map_err(|source| DatasetError::Image {
                            image: image.clone(),
                            source,
                        })?;
                    let expected = (info.image.width_px, info.image.height_px);
                    if found != expected {
                        return Err(DatasetError::ImageSize {
                            path: csv,
                            line,
                            image,
                            expected,
                            found,
                        });
                    }
                }
            }
        }
        splits.insert(
            name.clone(),
            Split {
                name: name.clone(),
                dir,
                samples,
                image: info.image,
            },
        );
    }
    Ok(Dataset {
        root: root.to_path_buf(),
        info,
        splits,
    })
}

/// Reads and checks a `poses.csv`: the header, every row, no file named twice.
pub fn read_poses(path: &Path) -> Result<Vec<Sample>, DatasetError> {
    let file = File::open(path).map_err(io(path))?;
    let row_err = |line: usize, message: String| DatasetError::Row {
        path: path.to_path_buf(),
        line,
        message,
    };
    let mut lines = BufReader::new(file).lines();
    match lines.next() {
        Some(Ok(h)) if h.trim() == POSES_HEADER => {}
        Some(Ok(h)) => return Err(row_err(1, format!("header `{h}` is not `{POSES_HEADER}`"))),
        Some(Err(source)) => {
            return Err(DatasetError::Io {
                path: path.to_path_buf(),
                source,
            });
        }
        None => {
            return Err(row_err(
                1,
                format!("empty file, expected the header `{POSES_HEADER}`"),
            ));
        }
    }
    let mut samples = Vec::new();
    let mut names = BTreeMap::new();
    for (i, line) in lines.enumerate() {
        let n = i + 2;
        let line = line.map_err(io(path))?;
        if line.trim().is_empty() {
            continue;
        }
        let s = Sample::parse_row(&line).map_err(|m| row_err(n, m))?;
        if let Some(first) = names.insert(s.file.clone(), n) {
            return Err(row_err(
                n,
                format!("file `{}` is already named on line {first}", s.file),
            ));
        }
        samples.push(s);
    }
    Ok(samples)
}

/// Where a split's poses are: counts, ranges, and how much of the flight area and of the
/// headings they cover.
#[derive(Clone, Debug, PartialEq)]
pub struct Coverage {
    /// Rows.
    pub count: usize,
    /// Distinct sessions.
    pub sessions: usize,
    /// `[min, max]` of x, m.
    pub x_m: [f64; 2],
    /// `[min, max]` of y, m.
    pub y_m: [f64; 2],
    /// `[min, max]` of height, m.
    pub height_m: [f64; 2],
    /// Grid cells of the flight area (`cell_m` squares) holding at least one pose.
    pub cells_covered: usize,
    /// Grid cells in the flight area.
    pub cells_total: usize,
    /// Grid cell side, m.
    pub cell_m: f64,
    /// 10-degree heading bins holding at least one pose (of 36).
    pub heading_bins_covered: usize,
    /// Poses per 10-degree heading bin, bin 0 = [-180, -170) deg.
    pub heading_histogram: [usize; 36],
    /// Poses outside the flight area.
    pub outside_area: usize,
    /// Largest |roll|, deg.
    pub max_roll_deg: f64,
    /// Largest |pitch|, deg.
    pub max_pitch_deg: f64,
}

/// Coverage of `samples` over a square flight area of side `flight_area_m` centred on the
/// origin, on a grid of `cell_m` squares.
pub fn coverage(samples: &[Sample], flight_area_m: f64, cell_m: f64) -> Coverage {
    let n_side = (flight_area_m / cell_m).ceil().max(1.0) as usize;
    let mut cells = vec![false; n_side * n_side];
    let mut hist = [0usize; 36];
    let mut outside = 0;
    let range = |f: &dyn Fn(&Sample) -> f64| {
        samples
            .iter()
            .map(f)
            .fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], v| {
                [lo.min(v), hi.max(v)]
            })
    };
    let half = flight_area_m / 2.0;
    for s in samples {
        let [x, y, _] = s.position_ned_m;
        let (i, j) = (((x + half) / cell_m).floor(), ((y + half) / cell_m).floor());
        if i >= 0.0 && j >= 0.0 && (i as usize) < n_side && (j as usize) < n_side {
            cells[i as usize * n_side + j as usize] = true;
        } else {
            outside += 1;
        }
        let deg = s.yaw_rad.to_degrees().rem_euclid(360.0);
        let deg = if deg >= 180.0 { deg - 360.0 } else { deg };
        hist[(((deg + 180.0) / 10.0) as usize).min(35)] += 1;
    }
    let sessions: BTreeSet<u32> = samples.iter().map(|s| s.session).collect();
    Coverage {
        count: samples.len(),
        sessions: sessions.len(),
        x_m: range(&|s| s.position_ned_m[0]),
        y_m: range(&|s| s.position_ned_m[1]),
        height_m: range(&|s| s.height_m()),
        cells_covered: cells.iter().filter(|c| **c).count(),
        cells_total: cells.len(),
        cell_m,
        heading_bins_covered: hist.iter().filter(|c| **c > 0).count(),
        heading_histogram: hist,
        outside_area: outside,
        max_roll_deg: samples
            .iter()
            .map(|s| s.roll_rad.abs().to_degrees())
            .fold(0.0, f64::max),
        max_pitch_deg: samples
            .iter()
            .map(|s| s.pitch_rad.abs().to_degrees())
            .fold(0.0, f64::max),
    }
}

impl fmt::Display for Coverage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.count == 0 {
            return write!(f, "0 frames");
        }
        write!(
            f,
            "{} frames, {} sessions; x {:.2}..{:.2} m, y {:.2}..{:.2} m, height {:.2}..{:.2} m; flight area cells ({:.2} m) covered {}/{} ({:.0}%), outside {}; heading bins (10 deg) covered {}/36; |roll| <= {:.1} deg, |pitch| <= {:.1} deg",
            self.count,
            self.sessions,
            self.x_m[0],
            self.x_m[1],
            self.y_m[0],
            self.y_m[1],
            self.height_m[0],
            self.height_m[1],
            self.cell_m,
            self.cells_covered,
            self.cells_total,
            100.0 * self.cells_covered as f64 / self.cells_total.max(1) as f64,
            self.outside_area,
            self.heading_bins_covered,
            self.max_roll_deg,
            self.max_pitch_deg
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: usize, session: u32) -> Sample {
        Sample {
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
        assert!(Sample::parse_row("../x.png,0,0,0,0,0,0,0,1").is_err());
        assert!(Sample::parse_row("/x.png,0,0,0,0,0,0,0,1").is_err());
        assert!(Sample::parse_row("x.png,0,0,0,NaN,0,0,0,1").is_err());
        assert!(Sample::parse_row("x.png,0,0,0,0,0,0,0,-1").is_err());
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
        let samples: Vec<Sample> = (0..20).map(|i| sample(i, (i / 10) as u32)).collect();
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
