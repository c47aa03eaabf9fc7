//! The on-disk format: file names, the info file, one pose row per frame.

use crate::*; // the crate's imports and shared types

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
pub struct PoseRow {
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

impl PoseRow {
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

pub(crate) fn check_file_name(name: &str) -> Result<(), String> {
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
