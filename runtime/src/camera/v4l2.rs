//! Live capture from a V4L2 device (`v4l2:/dev/videoN`): the paper's wireless receiver, a USB
//! grabber or a webcam. Pure Rust ioctls through the `linuxvideo` crate (no libv4l, no system
//! libraries), Linux only.
//!
//! Format negotiation: the first of RGB3, BGR3, YUYV, MJPG, JPEG the device offers, at the
//! requested size (default 640x480; the driver may choose another, which is then used), 30
//! frames/s where the driver allows setting it. Frames are timestamped with Unix time when
//! they are dequeued. A frame that cannot be decoded (a corrupt MJPEG from a glitchy receiver)
//! or that the driver flags as erroneous is dropped and counted in
//! [`GlitchStats::corrupt`](super::GlitchStats::corrupt); the next frame is returned instead.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use image::RgbImage;
use linuxvideo::format::{PixFormat, PixelFormat};
use linuxvideo::stream::ReadStream;
use linuxvideo::{BufType, CapabilityFlags, Device, Fract};

use super::{Camera, Frame, GlitchDetector, GlitchStats, unix_now_s};

/// Pixel formats we decode, in order of preference.
const PREFERRED: [PixelFormat; 5] = [
    PixelFormat::RGB3,
    PixelFormat::BGR3,
    PixelFormat::YUYV,
    PixelFormat::MJPG,
    PixelFormat::JPEG,
];

/// Consecutive undecodable frames after which capture fails rather than retrying.
const MAX_CONSECUTIVE_CORRUPT: u32 = 30;

/// A streaming V4L2 capture device.
pub struct V4l2Camera {
    path: PathBuf,
    stream: ReadStream,
    format: Geometry,
    detector: GlitchDetector,
    corrupt: u64,
}

impl V4l2Camera {
    /// Opens `path`, negotiates a format near `size_px` (width, height) and starts streaming.
    pub fn open(path: &Path, size_px: Option<(u32, u32)>) -> anyhow::Result<Self> {
        let name = format!("camera v4l2:{}", path.display());
        let device = Device::open(path).map_err(|e| {
            // ENOTTY: the file exists but does not answer V4L2 ioctls.
            const ENOTTY: i32 = 25;
            if e.raw_os_error() == Some(ENOTTY) {
                return anyhow::anyhow!("{name}: not a V4L2 device ({e})");
            }
            let hint = if e.kind() == std::io::ErrorKind::NotFound {
                " (is the receiver plugged in? `ls /dev/video*` lists the devices)"
            } else if e.kind() == std::io::ErrorKind::PermissionDenied {
                " (add yourself to the `video` group)"
            } else {
                ""
            };
            anyhow::anyhow!("{name}: cannot open: {e}{hint}")
        })?;
        let caps = device
            .capabilities()
            .with_context(|| format!("{name}: not a V4L2 device"))?;
        if !caps
            .device_capabilities()
            .contains(CapabilityFlags::VIDEO_CAPTURE)
        {
            bail!(
                "{name}: {} ({}) is not a video capture device",
                caps.card(),
                caps.driver()
            );
        }
        let offered: Vec<PixelFormat> = device
            .formats(BufType::VIDEO_CAPTURE)
            .filter_map(|f| f.ok().map(|f| f.pixel_format()))
            .collect();
        let Some(pixel_format) = PREFERRED.into_iter().find(|p| offered.contains(p)) else {
            bail!(
                "{name}: none of the pixel formats it offers ({}) can be decoded (RGB3, BGR3, YUYV, MJPG, JPEG)",
                offered
                    .iter()
                    .map(|p| p.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        };
        let (w, h) = size_px.unwrap_or((640, 480));
        let capture = device
            .video_capture(PixFormat::new(w, h, pixel_format))
            .with_context(|| format!("{name}: setting the capture format"))?;
        let f = capture.format();
        let format = Geometry {
            width: f.width(),
            height: f.height(),
            bytes_per_line: f.bytes_per_line() as usize,
            pixel_format: f.pixel_format(),
        };
        if !PREFERRED.contains(&format.pixel_format) {
            bail!(
                "{name}: the driver chose pixel format {} instead of {pixel_format}",
                format.pixel_format
            );
        }
        if let Err(e) = capture.set_frame_interval(Fract::new(1, 30)) {
            tracing::info!("{name}: frame interval not set ({e}); using the driver's");
        }
        let stream = capture
            .into_stream()
            .with_context(|| format!("{name}: starting the stream"))?;
        tracing::info!(
            "{name}: {}x{} {}",
            format.width,
            format.height,
            format.pixel_format
        );
        Ok(Self {
            path: path.to_path_buf(),
            stream,
            format,
            detector: GlitchDetector::default(),
            corrupt: 0,
        })
    }

    /// The negotiated frame size, pixels (width, height).
    pub fn size_px(&self) -> (u32, u32) {
        (self.format.width, self.format.height)
    }
}

impl Camera for V4l2Camera {
    fn next_frame(&mut self) -> anyhow::Result<Option<Frame>> {
        let format = self.format;
        for _ in 0..MAX_CONSECUTIVE_CORRUPT {
            let decoded = self
                .stream
                .dequeue(|buf| Ok((!buf.is_error()).then(|| decode(&format, &buf))))
                .with_context(|| format!("camera v4l2:{}: reading a frame", self.path.display()))?;
            match decoded {
                Some(Ok(image)) => {
                    let timestamp_s = unix_now_s();
                    self.detector.observe(&image);
                    return Ok(Some(Frame {
                        timestamp_s,
                        image,
                        known_glitch: None,
                    }));
                }
                Some(Err(e)) => {
                    tracing::debug!("camera v4l2:{}: frame dropped: {e}", self.path.display());
                    self.corrupt += 1;
                }
                None => self.corrupt += 1,
            }
        }
        bail!(
            "camera v4l2:{}: {MAX_CONSECUTIVE_CORRUPT} corrupt frames in a row",
            self.path.display()
        )
    }

    fn glitch_stats(&self) -> GlitchStats {
        GlitchStats {
            corrupt: self.corrupt,
            ..self.detector.stats()
        }
    }

    fn describe(&self) -> String {
        format!("v4l2:{}", self.path.display())
    }
}

/// The negotiated frame layout.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    width: u32,
    height: u32,
    bytes_per_line: usize,
    pixel_format: PixelFormat,
}

/// One buffer in `format` -> RGB.
fn decode(format: &Geometry, data: &[u8]) -> anyhow::Result<RgbImage> {
    let (w, h) = (format.width, format.height);
    let stride = format.bytes_per_line;
    let p = format.pixel_format;
    if p == PixelFormat::MJPG || p == PixelFormat::JPEG {
        let img = image::load_from_memory_with_format(data, image::ImageFormat::Jpeg)
            .context("corrupt JPEG")?;
        return Ok(img.to_rgb8());
    }
    if p == PixelFormat::YUYV {
        return yuyv_to_rgb(data, w, h, stride);
    }
    packed_rgb(data, w, h, stride, p == PixelFormat::BGR3)
}

fn check_len(data: &[u8], h: u32, stride: usize, row_bytes: usize) -> anyhow::Result<()> {
    let need = stride * (h as usize).saturating_sub(1) + row_bytes;
    if stride < row_bytes || data.len() < need {
        bail!(
            "short frame: {} bytes, {need} needed (stride {stride})",
            data.len()
        );
    }
    Ok(())
}

/// Packed 24-bit RGB or BGR rows of `stride` bytes (0: tightly packed) -> RGB.
pub fn packed_rgb(
    data: &[u8],
    w: u32,
    h: u32,
    stride: usize,
    bgr: bool,
) -> anyhow::Result<RgbImage> {
    let row = 3 * w as usize;
    let stride = if stride == 0 { row } else { stride };
    check_len(data, h, stride, row)?;
    let mut out = RgbImage::new(w, h);
    for (y, dst) in out.chunks_exact_mut(row).enumerate() {
        let src = &data[y * stride..y * stride + row];
        if bgr {
            for (d, s) in dst.chunks_exact_mut(3).zip(src.chunks_exact(3)) {
                d.copy_from_slice(&[s[2], s[1], s[0]]);
            }
        } else {
            dst.copy_from_slice(src);
        }
    }
    Ok(out)
}

/// YUYV 4:2:2 (Y0 U Y1 V per two pixels, BT.601 limited range) rows of `stride` bytes
/// (0: tightly packed) -> RGB.
pub fn yuyv_to_rgb(data: &[u8], w: u32, h: u32, stride: usize) -> anyhow::Result<RgbImage> {
    if !w.is_multiple_of(2) {
        bail!("YUYV frame of odd width {w}");
    }
    let row = 2 * w as usize;
    let stride = if stride == 0 { row } else { stride };
    check_len(data, h, stride, row)?;
    let mut out = RgbImage::new(w, h);
    let px = |y: u8, u: u8, v: u8| -> [u8; 3] {
        let c = 1.164 * (f32::from(y) - 16.0);
        let d = f32::from(u) - 128.0;
        let e = f32::from(v) - 128.0;
        let q = |x: f32| x.round().clamp(0.0, 255.0) as u8;
        [
            q(c + 1.596 * e),
            q(c - 0.392 * d - 0.813 * e),
            q(c + 2.017 * d),
        ]
    };
    for (y, dst) in out.chunks_exact_mut(3 * w as usize).enumerate() {
        let src = &data[y * stride..y * stride + row];
        for (d, s) in dst.chunks_exact_mut(6).zip(src.chunks_exact(4)) {
            d[..3].copy_from_slice(&px(s[0], s[1], s[3]));
            d[3..].copy_from_slice(&px(s[2], s[1], s[3]));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yuyv_decodes_grey_and_primaries() {
        // Two pixels per 4 bytes: black/white grey pair, then a red pair (BT.601).
        let data = [16, 128, 235, 128, 81, 90, 81, 240];
        let img = yuyv_to_rgb(&data, 2, 2, 4).expect("decodes");
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(1, 0).0, [255, 255, 255]);
        let red = img.get_pixel(0, 1).0;
        assert!(red[0] > 240 && red[1] < 15 && red[2] < 15, "{red:?}");
    }

    #[test]
    fn packed_rows_honour_stride_and_channel_order() {
        // 1x2 BGR with 2 bytes of padding per row.
        let data = [1, 2, 3, 0, 0, 4, 5, 6, 0, 0];
        let img = packed_rgb(&data, 1, 2, 5, true).expect("decodes");
        assert_eq!(img.get_pixel(0, 0).0, [3, 2, 1]);
        assert_eq!(img.get_pixel(0, 1).0, [6, 5, 4]);
        let rgb = packed_rgb(&data, 1, 2, 5, false).expect("decodes");
        assert_eq!(rgb.get_pixel(0, 1).0, [4, 5, 6]);
    }

    #[test]
    fn short_or_odd_frames_are_errors() {
        let e = yuyv_to_rgb(&[0; 7], 2, 2, 0)
            .expect_err("short")
            .to_string();
        assert!(e.contains("short frame"), "{e}");
        assert!(yuyv_to_rgb(&[0; 12], 3, 1, 0).is_err());
        assert!(packed_rgb(&[0; 5], 1, 2, 3, false).is_err());
    }

    #[test]
    fn missing_and_non_video_devices_are_refused_clearly() {
        let e = V4l2Camera::open(Path::new("/dev/video-does-not-exist"), None)
            .err()
            .expect("a missing device is an error")
            .to_string();
        assert!(e.contains("cannot open") && e.contains("plugged in"), "{e}");
        let e = V4l2Camera::open(Path::new("/dev/null"), None)
            .err()
            .expect("/dev/null is not a camera");
        let msg = format!("{e:#}");
        assert!(msg.contains("not a V4L2 device"), "{msg}");
    }
}
