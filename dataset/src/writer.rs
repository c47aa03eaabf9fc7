//! Writing a split: encoded frames, `poses.csv` and the info file.

use crate::*; // the crate's imports and shared types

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
    /// Refuse to write over an existing frame (when adding to a split).
    keep_existing: bool,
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
            keep_existing: false,
        })
    }

    /// Opens `root/split/` to add frames after the rows its `poses.csv` holds (another
    /// recording session into the same split), or creates it as [`create`](Self::create) does
    /// when it has no `poses.csv`. The existing rows are read and checked first (a damaged
    /// file is an error, and nothing is written); new frames are numbered after them, and one
    /// whose file already exists is an error rather than written over. The caller checks that
    /// the frames' size and format are the split's (`dataset.toml`).
    pub fn append(root: &Path, split: &str, image: &ImageInfo) -> Result<Self, DatasetError> {
        let dir = root.join(split);
        let csv_path = dir.join(POSES_FILE);
        if !csv_path.exists() {
            return Self::create(root, split, image);
        }
        let rows = crate::read_poses(&csv_path)?;
        let ends_a_line = fs::read(&csv_path)
            .map_err(io(&csv_path))?
            .last()
            .is_none_or(|&b| b == b'\n');
        let file = fs::OpenOptions::new()
            .append(true)
            .open(&csv_path)
            .map_err(io(&csv_path))?;
        let mut csv = BufWriter::new(file);
        if !ends_a_line {
            writeln!(csv).map_err(io(&csv_path))?;
        }
        Ok(Self {
            dir,
            image: *image,
            csv,
            csv_path,
            count: rows.len(),
            sessions: rows.iter().map(|r| r.session).collect(),
            keep_existing: true,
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
        sample: PoseRow,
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
            PoseRow {
                file: name.clone(),
                ..sample
            },
            &bytes,
        )?;
        Ok(name)
    }

    /// Writes an already encoded frame under `sample.file` and appends its row.
    pub fn write_encoded(&mut self, sample: PoseRow, bytes: &[u8]) -> Result<(), DatasetError> {
        check_file_name(&sample.file).map_err(|message| DatasetError::Invalid {
            path: self.csv_path.clone(),
            message,
        })?;
        let path = self.dir.join(&sample.file);
        if self.keep_existing && path.exists() {
            return Err(DatasetError::Invalid {
                path,
                message: "already exists; a frame added to a split never replaces one".into(),
            });
        }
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
