//! Data sources and augmentation.
//!
//! Training and evaluation read samples through the small [`Samples`] trait, so any source can
//! plug in: the `dataset` crate's on-disk format, a renderer drawing fresh images, or an
//! in-memory list ([`InMemorySamples`]) in tests.

use image::RgbImage;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::models::Pose2;

/// One labelled image.
#[derive(Debug, Clone)]
pub struct LabelledImage {
    /// The camera image (any size; it is resized to the model's input size).
    pub image: RgbImage,
    /// The true pose (from motion capture or the simulator).
    pub pose: Pose2,
    /// The recording session it belongs to (for per-session error breakdowns).
    pub session: String,
}

/// An indexed source of labelled images. `get` must be deterministic for a given index.
pub trait Samples: Sync {
    /// Number of samples.
    fn len(&self) -> usize;
    /// True when there are no samples.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The sample at `index` (< `len()`). Errors are reported as
    /// [`crate::VisionError::Sample`].
    fn get(&self, index: usize) -> Result<LabelledImage>;
}

/// Samples held in memory.
#[derive(Debug, Clone, Default)]
pub struct InMemorySamples(pub Vec<LabelledImage>);

impl Samples for InMemorySamples {
    fn len(&self) -> usize {
        self.0.len()
    }
    fn get(&self, index: usize) -> Result<LabelledImage> {
        self.0
            .get(index)
            .cloned()
            .ok_or_else(|| crate::VisionError::Sample {
                index,
                source: format!("index out of range (len {})", self.0.len()).into(),
            })
    }
}

/// Colour jitter, as torchvision's `ColorJitter(brightness, contrast, saturation)`: each factor
/// is drawn uniformly from `[1 - a, 1 + a]`. Zero disables that part.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColourJitter {
    /// Brightness amplitude.
    pub brightness: f32,
    /// Contrast amplitude.
    pub contrast: f32,
    /// Saturation amplitude.
    pub saturation: f32,
}

impl Default for ColourJitter {
    fn default() -> Self {
        Self {
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
        }
    }
}

impl ColourJitter {
    /// Applies the jitter in place (brightness, then contrast, then saturation).
    pub fn apply(&self, img: &mut RgbImage, rng: &mut ChaCha8Rng) {
        let mut draw = |a: f32| {
            if a > 0.0 {
                rng.gen_range(1.0 - a..=1.0 + a)
            } else {
                1.0
            }
        };
        let (b, c, s) = (
            draw(self.brightness),
            draw(self.contrast),
            draw(self.saturation),
        );
        let n = (img.width() * img.height()).max(1) as f32;
        let gray = |p: &[u8]| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32;
        let mean_gray = img.pixels().map(|p| gray(&p.0)).sum::<f32>() / n * b;
        for p in img.pixels_mut() {
            let mut v = [p.0[0] as f32 * b, p.0[1] as f32 * b, p.0[2] as f32 * b];
            for x in &mut v {
                *x = (*x - mean_gray) * c + mean_gray;
            }
            let g = 0.299 * v[0] + 0.587 * v[1] + 0.114 * v[2];
            for (i, x) in v.iter().enumerate() {
                p.0[i] = round_to_u8_f32((x - g) * s + g);
            }
        }
    }
}

/// `x.round().clamp(0.0, 255.0) as u8` (rounding half away from zero; NaN is 0), without
/// the call to `roundf` that baseline x86-64 makes of it. (An `f32` widens to `f64` exactly,
/// and both round the same value.)
#[inline]
pub(crate) fn round_to_u8_f32(x: f32) -> u8 {
    round_to_u8_f64(f64::from(x))
}

/// [`round_to_u8_f32`] for an `f64`.
#[inline]
pub(crate) fn round_to_u8_f64(x: f64) -> u8 {
    if x.is_nan() || x <= 0.0 {
        0
    } else if x >= 255.0 {
        255
    } else {
        let t = x as u32; // the truncation; `x - t` is exact below 2^52
        (t + u32::from(x - f64::from(t) >= 0.5)) as u8
    }
}

/// An extra augmentation (e.g. the wireless-camera glitches of the paper's data), applied after
/// colour jitter with a per-sample seeded generator.
pub type AugmentFn = dyn Fn(&mut RgbImage, &mut ChaCha8Rng) + Sync;
