//! Camera effects applied after rendering: exposure, blur, sensor noise, and the glitches of an
//! analogue wireless camera (the paper's Fig. 4): horizontal tearing, colour bands, rolled frames
//! and frozen frames.

use image::RgbImage;
use serde::{Deserialize, Serialize};

/// Camera effects. [`Effects::default`] is a clean camera; [`Effects::wireless`] is the paper's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Effects {
    /// Exposure gain (linear, 1 = nominal).
    pub exposure: f32,
    /// Per-frame random exposure change, a fraction: the gain is `exposure * (1 + U(-j, j))`.
    pub exposure_jitter: f32,
    /// Standard deviation of per-pixel sensor noise, in 8-bit levels.
    pub noise_std: f32,
    /// Box-blur radius, px (0 = sharp).
    pub blur_px: u32,
    /// Probability that a frame is glitched, in [0, 1].
    pub glitch_rate: f64,
    /// Relative frequency of each glitch kind.
    pub glitch_weights: GlitchWeights,
}

/// Relative frequency of each glitch kind (need not sum to 1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GlitchWeights {
    /// Horizontal tearing.
    pub tear: f64,
    /// Colour bands.
    pub bands: f64,
    /// Rolled frame.
    pub roll: f64,
    /// Frozen frame.
    pub frozen: f64,
}

impl Default for GlitchWeights {
    fn default() -> Self {
        Self {
            tear: 1.0,
            bands: 1.0,
            roll: 1.0,
            frozen: 1.0,
        }
    }
}

impl Default for Effects {
    fn default() -> Self {
        Self {
            exposure: 1.0,
            exposure_jitter: 0.0,
            noise_std: 0.0,
            blur_px: 0,
            glitch_rate: 0.0,
            glitch_weights: GlitchWeights::default(),
        }
    }
}

impl Effects {
    /// An analogue wireless FPV camera: some noise, slight blur, exposure changes and 3% glitched
    /// frames.
    pub fn wireless() -> Self {
        Self {
            exposure: 1.0,
            exposure_jitter: 0.15,
            noise_std: 4.0,
            blur_px: 1,
            glitch_rate: 0.03,
            glitch_weights: GlitchWeights::default(),
        }
    }
}

/// A wireless-camera glitch, with its parameters.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Glitch {
    /// Rows from `row` down are shifted right by `shift_px` (wrapping), with a noisy seam.
    Tear {
        /// First shifted row.
        row: u32,
        /// Shift, px.
        shift_px: u32,
    },
    /// `count` horizontal bands `height_px` high starting at `row`, every `period_px`, tinted
    /// with a saturated colour.
    Bands {
        /// First band's top row.
        row: u32,
        /// Band height, px.
        height_px: u32,
        /// Distance between band tops, px.
        period_px: u32,
        /// Number of bands.
        count: u32,
        /// Tint (8-bit RGB).
        colour: [u8; 3],
    },
    /// The frame is rolled down by `rows` (wrapping), with a dark sync bar at the seam.
    Roll {
        /// Rows rolled.
        rows: u32,
    },
    /// The previous frame is shown again.
    Frozen,
}

impl Glitch {
    /// Short name: `tear`, `bands`, `roll`, `frozen`.
    pub fn name(&self) -> &'static str {
        match self {
            Glitch::Tear { .. } => "tear",
            Glitch::Bands { .. } => "bands",
            Glitch::Roll { .. } => "roll",
            Glitch::Frozen => "frozen",
        }
    }
}

/// A small seeded generator (SplitMix64) for per-pixel noise: fast and reproducible.
#[derive(Clone, Debug)]
pub struct SplitMix(u64);

impl SplitMix {
    /// A generator whose whole sequence is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform integer in `[lo, hi]`.
    pub fn range(&mut self, lo: u32, hi: u32) -> u32 {
        lo + (self.next_u64() % u64::from(hi - lo + 1)) as u32
    }
}

/// Draws this frame's glitch (or none) for an image `height` rows high.
pub fn draw_glitch(
    effects: &Effects,
    width: u32,
    height: u32,
    rng: &mut SplitMix,
) -> Option<Glitch> {
    let w = &effects.glitch_weights;
    let total = w.tear.max(0.0) + w.bands.max(0.0) + w.roll.max(0.0) + w.frozen.max(0.0);
    // Draw both numbers always, so the rate does not shift the rest of the stream.
    let (p, pick) = (rng.unit(), rng.unit() * total);
    if p >= effects.glitch_rate || total <= 0.0 || height < 4 {
        return None;
    }
    let hm = height - 1;
    if pick < w.tear.max(0.0) {
        Some(Glitch::Tear {
            row: rng.range(hm / 5, hm * 4 / 5),
            shift_px: rng.range(width / 10, width / 2).max(1),
        })
    } else if pick < w.tear.max(0.0) + w.bands.max(0.0) {
        let palette = [
            [255, 0, 255],
            [0, 255, 80],
            [255, 255, 0],
            [0, 200, 255],
            [255, 255, 255],
        ];
        let colour = palette[rng.range(0, palette.len() as u32 - 1) as usize];
        Some(Glitch::Bands {
            row: rng.range(0, hm / 2),
            height_px: rng.range(1, (height / 20).max(1)),
            period_px: rng.range((height / 10).max(2), (height / 4).max(3)),
            count: rng.range(2, 6),
            colour,
        })
    } else if pick < total - w.frozen.max(0.0) {
        Some(Glitch::Roll {
            rows: rng.range(height / 8, height * 7 / 8).max(1),
        })
    } else {
        Some(Glitch::Frozen)
    }
}

/// Applies a glitch in place. [`Glitch::Frozen`] replaces the image with `previous` (unchanged
/// without one).
pub fn apply_glitch(
    img: &mut RgbImage,
    glitch: &Glitch,
    previous: Option<&RgbImage>,
    rng: &mut SplitMix,
) {
    let (w, h) = img.dimensions();
    let stride = w as usize * 3;
    match *glitch {
        Glitch::Tear { row, shift_px } => {
            let buf: &mut [u8] = img;
            for y in row.min(h)..h {
                let line = &mut buf[y as usize * stride..(y as usize + 1) * stride];
                line.rotate_right((shift_px % w.max(1)) as usize * 3);
            }
            // A seam of noise two rows high.
            for y in row.min(h)..(row + 2).min(h) {
                for b in &mut buf[y as usize * stride..(y as usize + 1) * stride] {
                    *b = (rng.next_u64() & 0xff) as u8;
                }
            }
        }
        Glitch::Bands {
            row,
            height_px,
            period_px,
            count,
            colour,
        } => {
            for k in 0..count {
                let top = row + k * period_px;
                for y in top..(top + height_px).min(h) {
                    for x in 0..w {
                        let p = img.get_pixel_mut(x, y);
                        for (v, t) in p.0.iter_mut().zip(colour) {
                            *v = ((u16::from(*v) + 3 * u16::from(t)) / 4) as u8;
                        }
                    }
                }
            }
        }
        Glitch::Roll { rows } => {
            let buf: &mut [u8] = img;
            buf.rotate_right((rows % h.max(1)) as usize * stride);
            let bar = (h / 24).max(1);
            for y in rows.min(h)..(rows + bar).min(h) {
                for b in &mut buf[y as usize * stride..(y as usize + 1) * stride] {
                    *b /= 6;
                }
            }
        }
        Glitch::Frozen => {
            if let Some(prev) = previous
                && prev.dimensions() == img.dimensions()
            {
                img.copy_from_slice(prev);
            }
        }
    }
}

/// Box blur of radius `r` px (separable running sums, edges clamped).
pub fn box_blur(img: &mut RgbImage, r: u32) {
    if r == 0 {
        return;
    }
    let (w, h) = (img.width() as usize, img.height() as usize);
    let r = (r as usize).min(60);
    let n = (2 * r + 1) as u32;
    let buf: &mut [u8] = img;
    // Division by n as a multiply: exact for flat regions (sum = n v, v <= 255, n < 128).
    let inv = 65536u32.div_ceil(n);
    let mut line = vec![0u8; (w.max(h) + 2 * r) * 3];
    // One pass over `len` pixels starting at `start`, `step` bytes apart; the line is padded
    // with copies of its end pixels.
    let mut pass = |buf: &mut [u8], start: usize, step: usize, len: usize| {
        for i in 0..len + 2 * r {
            let src = start + (i as isize - r as isize).clamp(0, len as isize - 1) as usize * step;
            line[i * 3..i * 3 + 3].copy_from_slice(&buf[src..src + 3]);
        }
        for c in 0..3 {
            let mut sum: u32 = (0..n as usize).map(|k| u32::from(line[k * 3 + c])).sum();
            for i in 0..len {
                buf[start + i * step + c] = ((sum * inv + 32768) >> 16) as u8;
                if i + 1 < len {
                    sum += u32::from(line[(i + n as usize) * 3 + c]);
                    sum -= u32::from(line[i * 3 + c]);
                }
            }
        }
    };
    for y in 0..h {
        pass(buf, y * w * 3, 3, w);
    }
    for x in 0..w {
        pass(buf, x * 3, w * 3, h);
    }
}

/// 4096 standard normal samples (a fixed table: per-pixel noise picks from it).
fn normal_table() -> &'static [f32; 4096] {
    static TABLE: std::sync::OnceLock<[f32; 4096]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut rng = SplitMix::new(0x6e6f_6973_6500_0001);
        let mut t = [0f32; 4096];
        for pair in t.chunks_exact_mut(2) {
            let (u1, u2) = (rng.unit().max(1e-12), rng.unit());
            let m = (-2.0 * u1.ln()).sqrt();
            let a = std::f64::consts::TAU * u2;
            pair[0] = (m * a.cos()) as f32;
            pair[1] = (m * a.sin()) as f32;
        }
        t
    })
}

/// Adds Gaussian noise of standard deviation `std` levels to every channel.
pub fn add_noise(img: &mut RgbImage, std: f32, rng: &mut SplitMix) {
    if std <= 0.0 {
        return;
    }
    let table = normal_table();
    for chunk in img.chunks_mut(5) {
        // One 64-bit draw picks five 12-bit table entries.
        let mut r = rng.next_u64();
        for b in chunk {
            let g = table[(r & 0xfff) as usize];
            r >>= 12;
            // +0.5 then truncation rounds (f32::round is a libm call on baseline x86-64).
            *b = (f32::from(*b) + g * std + 0.5).clamp(0.0, 255.0) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_averages_and_keeps_flat_images() {
        let mut flat = RgbImage::from_pixel(9, 7, image::Rgb([10, 100, 200]));
        box_blur(&mut flat, 2);
        assert!(flat.pixels().all(|p| p.0 == [10, 100, 200]));
        let mut dot = RgbImage::new(9, 9);
        dot.put_pixel(4, 4, image::Rgb([90, 0, 0]));
        box_blur(&mut dot, 1);
        assert_eq!(dot.get_pixel(4, 4).0[0], 10);
        assert_eq!(dot.get_pixel(3, 5).0[0], 10);
        assert_eq!(dot.get_pixel(2, 4).0[0], 0);
    }

    #[test]
    fn noise_has_the_requested_spread() {
        let mut img = RgbImage::from_pixel(64, 64, image::Rgb([128, 128, 128]));
        add_noise(&mut img, 4.0, &mut SplitMix::new(1));
        let n = img.len() as f64;
        let mean = img.iter().map(|v| f64::from(*v)).sum::<f64>() / n;
        let var = img
            .iter()
            .map(|v| (f64::from(*v) - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!(
            (mean - 128.0).abs() < 0.3 && (var.sqrt() - 4.0).abs() < 0.3,
            "{mean} {}",
            var.sqrt()
        );
    }
}
