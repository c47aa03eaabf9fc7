//! Loading a dataset, checked: every pose row, every file name, optionally every image.

use crate::*; // the crate's imports and shared types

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
    pub samples: Vec<PoseRow>,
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

/// Reads `root/dataset.toml` as it is (the twin of [`write_info`](crate::write_info)), without
/// the checks [`load`] makes of it and of the splits.
pub fn read_info(root: &Path) -> Result<DatasetInfo, DatasetError> {
    let info_path = root.join(INFO_FILE);
    let text = fs::read_to_string(&info_path).map_err(io(&info_path))?;
    toml::from_str(&text).map_err(|source| DatasetError::Info {
        path: info_path,
        source,
    })
}

/// [`load`] with a choice of image checks.
pub fn load_with(root: &Path, check: ImageCheck) -> Result<Dataset, DatasetError> {
    let info_path = root.join(INFO_FILE);
    let info = read_info(root)?;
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
pub fn read_poses(path: &Path) -> Result<Vec<PoseRow>, DatasetError> {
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
        let s = PoseRow::parse_row(&line).map_err(|m| row_err(n, m))?;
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
