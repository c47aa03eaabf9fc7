//! The localization networks and [`LocNet`], a built network plus everything needed to use it
//! (input size, normalisation, provenance, its weights).

pub mod compact;
pub mod conv;
pub mod vgg;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use geometry::wrap_pi_f32;
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, VisionError};
pub use compact::{Compact, CompactConfig};
pub use conv::ConvBackend;
pub use vgg::{Vgg16, Vgg16Config, VggHead, adaptive_avg_pool2d};

/// A network architecture and its configuration.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Architecture {
    /// The real-time network ([`Compact`]), the default.
    Compact(CompactConfig),
    /// The paper's VGG-16 ([`Vgg16`]).
    Vgg16(Vgg16Config),
}

impl Default for Architecture {
    fn default() -> Self {
        Self::Compact(CompactConfig::default())
    }
}

impl Architecture {
    /// `"compact"` or `"vgg16"`, as stored in model files.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Compact(_) => "compact",
            Self::Vgg16(_) => "vgg16",
        }
    }
    /// Input `[height, width]`.
    pub fn input_hw(&self) -> [usize; 2] {
        match self {
            Self::Compact(c) => c.input_hw,
            Self::Vgg16(c) => c.input_hw,
        }
    }
    /// Sets the input `[height, width]`.
    pub fn set_input_hw(&mut self, hw: [usize; 2]) {
        match self {
            Self::Compact(c) => c.input_hw = hw,
            Self::Vgg16(c) => c.input_hw = hw,
        }
    }
    /// Sets the convolution implementation.
    pub fn set_backend(&mut self, backend: ConvBackend) {
        match self {
            Self::Compact(c) => c.backend = backend,
            Self::Vgg16(c) => c.backend = backend,
        }
    }
}

/// Per-channel input normalisation: `(pixel / 255 - mean) / std`, RGB order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalisation {
    /// Channel means (of pixel / 255).
    pub mean: [f32; 3],
    /// Channel standard deviations.
    pub std: [f32; 3],
}

impl Default for Normalisation {
    /// ImageNet's statistics, as torchvision (and the paper's VGG-16 fine-tune) use.
    fn default() -> Self {
        Self {
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        }
    }
}

/// Where a model came from; stored in the model file. Empty strings mean "unknown".
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// The dataset it was trained on (a path or a name).
    pub dataset: String,
    /// The room (scene) of that dataset.
    pub room: String,
    /// Training settings, as JSON (see [`crate::TrainConfig`]).
    pub training: String,
}

/// Everything about a model except its weights.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModelSpec {
    /// Architecture and configuration (includes the input size).
    pub architecture: Architecture,
    /// Input normalisation.
    pub normalisation: Normalisation,
    /// Where the weights came from (dataset, room, recipe, training time), for the model file's
    /// metadata.
    pub provenance: Provenance,
}

impl ModelSpec {
    /// What keeps the weights of `self` and `other` from being interchangeable:
    /// `"architecture"` (which includes its configuration and input size) or `"normalisation"`;
    /// `None` when both are the same network. Provenance does not count.
    pub(crate) fn network_difference(&self, other: &ModelSpec) -> Option<&'static str> {
        if self.architecture != other.architecture {
            Some("architecture")
        } else if self.normalisation != other.normalisation {
            Some("normalisation")
        } else {
            None
        }
    }
}

/// A horizontal pose: what the CNN estimates.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2 {
    /// x (north) in metres, room frame.
    pub x_m: f32,
    /// y (east) in metres, room frame.
    pub y_m: f32,
    /// Heading (yaw, NED), radians in (-pi, pi].
    pub yaw_rad: f32,
}

impl Pose2 {
    /// The regression target `(x, y, cos psi, sin psi)`.
    pub fn to_target(self) -> [f32; 4] {
        [self.x_m, self.y_m, self.yaw_rad.cos(), self.yaw_rad.sin()]
    }
    /// Decodes a network output; the heading is `atan2` of the normalised `(cos, sin)` vector.
    /// Also returns the norm of that vector (a crude confidence: ~1 for in-distribution inputs).
    pub fn from_output(o: [f32; 4]) -> (Self, f32) {
        let norm = (o[2] * o[2] + o[3] * o[3]).sqrt();
        let yaw = if norm > 0.0 {
            (o[3] / norm).atan2(o[2] / norm)
        } else {
            0.0
        };
        (
            Self {
                x_m: o[0],
                y_m: o[1],
                yaw_rad: wrap_pi_f32(yaw),
            },
            norm,
        )
    }
}

#[derive(Debug, Clone)]
enum Net {
    Compact(Compact),
    Vgg16(Vgg16),
}

/// A localization network with its weights, input size, normalisation and provenance.
///
/// ```no_run
/// # fn main() -> vision::Result<()> {
/// let dev = candle_core::Device::Cpu;
/// let net = vision::LocNet::load(std::path::Path::new("model.safetensors"), &dev)?;
/// let img = image::RgbImage::new(224, 224);
/// let pose = net.predict(&[img])?[0];
/// println!("x {} m, y {} m, yaw {} rad", pose.x_m, pose.y_m, pose.yaw_rad);
/// # Ok(()) }
/// ```
pub struct LocNet {
    net: Net,
    spec: ModelSpec,
    varmap: VarMap,
    device: Device,
    packed: PackCache,
    /// Test-time turns applied by [`LocNet::infer_images`] (and so by the predictions).
    turns: Option<crate::views::TestTimeTurns>,
    /// Whether [`LocNet::infer_images`] repairs glitched frames first ([`crate::glitch`]).
    repair_glitches: bool,
}

/// The compact network's kernels packed for [`LocNet::infer`], once. Sound because the only
/// ways to change the weights from outside are the `Var` handles of [`LocNet::varmap`] and
/// [`LocNet::named_vars`]: the first call of either switches the cache off for good (every
/// `infer` then packs from the current weights, as it would without a cache). So a network
/// loaded for flying packs once; one being trained never uses a stale packing.
#[derive(Default)]
struct PackCache {
    vars_shared: std::sync::atomic::AtomicBool,
    packed: std::sync::OnceLock<Vec<Vec<f32>>>,
}

impl PackCache {
    fn share(&self) {
        self.vars_shared
            .store(true, std::sync::atomic::Ordering::SeqCst);
    }
    fn get(&self, pack: impl FnOnce() -> Result<Vec<Vec<f32>>>) -> Result<Option<&[Vec<f32>]>> {
        if self.vars_shared.load(std::sync::atomic::Ordering::SeqCst) {
            return Ok(None);
        }
        if let Some(p) = self.packed.get() {
            return Ok(Some(p));
        }
        let p = pack()?;
        Ok(Some(self.packed.get_or_init(|| p)))
    }
}

impl std::fmt::Debug for LocNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LocNet")
            .field("spec", &self.spec)
            .field("device", &self.device)
            .finish()
    }
}

impl LocNet {
    /// A freshly initialised network (PyTorch-like initialisation from `seed`: Kaiming-normal
    /// convolution kernels, uniform(±1/sqrt(fan_in)) linear weights and biases).
    pub fn new(spec: ModelSpec, device: &Device, seed: u64) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let net = match &spec.architecture {
            Architecture::Compact(c) => Net::Compact(Compact::new(vb, c.clone())?),
            Architecture::Vgg16(c) => Net::Vgg16(Vgg16::new(vb, c.clone())?),
        };
        seeded_init(&varmap, seed)?;
        Ok(Self {
            net,
            spec,
            varmap,
            device: device.clone(),
            packed: PackCache::default(),
            turns: None,
            repair_glitches: false,
        })
    }

    /// Freezes the layers that none of `prefixes` (as [`crate::TrainConfig::train_only`];
    /// empty: every layer is trained) selects, so that training computes no gradient for
    /// them: a `compact` network then skips the backward pass below its lowest trained
    /// layer. A VGG-16 is left as it is (its frozen layers' gradients are computed, unused).
    pub fn freeze_untrained(&mut self, prefixes: &[String]) {
        if prefixes.is_empty() {
            return;
        }
        if let Net::Compact(c) = &mut self.net {
            c.freeze(|name| crate::train::trains(prefixes, name));
        }
    }

    /// The test-time turns the predictions are averaged over, if any.
    pub fn turns(&self) -> Option<&crate::views::TestTimeTurns> {
        self.turns.as_ref()
    }

    /// Sets (or, with `None`, clears) the test-time turns; refuses ones out of range. Saved
    /// with the model.
    pub fn set_turns(&mut self, turns: Option<crate::views::TestTimeTurns>) -> Result<()> {
        if let Some(t) = &turns {
            t.validate().map_err(VisionError::Config)?;
        }
        self.turns = turns;
        Ok(())
    }

    /// Whether the predictions repair glitched frames first.
    pub fn repairs_glitches(&self) -> bool {
        self.repair_glitches
    }

    /// Sets whether [`LocNet::infer_images`] (and so the predictions) undoes the wireless
    /// camera's tears, rolls and colour bands ([`crate::glitch::repair`]) before the network
    /// sees a frame. Saved with the model.
    pub fn set_repair_glitches(&mut self, on: bool) {
        self.repair_glitches = on;
    }

    /// Images -> `[B, 4]` raw outputs, as [`LocNet::infer`] of the preprocessed images, or
    /// with test-time turns the average over each image's turned views (on the CPU); glitched
    /// frames repaired first if [`LocNet::repairs_glitches`].
    pub fn infer_images(&self, images: &[RgbImage]) -> Result<Tensor> {
        let repaired: Vec<RgbImage>;
        let images = if self.repair_glitches {
            repaired = images
                .par_iter()
                .map(|im| {
                    let mut im = im.clone();
                    crate::glitch::repair(&mut im);
                    im
                })
                .collect();
            &repaired[..]
        } else {
            images
        };
        let Some(turns) = &self.turns else {
            return self.infer(&self.preprocess(images)?);
        };
        let views: Vec<RgbImage> = images
            .par_iter()
            .flat_map_iter(|im| turns.views(im))
            .collect();
        let rows = self
            .infer(&self.preprocess(&views)?)?
            .to_dtype(DType::F32)?
            .to_vec2::<f32>()?;
        let k = turns.turns_deg.len();
        let out: Vec<f32> = rows
            .chunks(k)
            .flat_map(|views| {
                let v: Vec<[f32; 4]> = views.iter().map(|r| [r[0], r[1], r[2], r[3]]).collect();
                turns.combine(&v)
            })
            .collect();
        Ok(Tensor::from_vec(out, (images.len(), 4), &Device::Cpu)?)
    }

    /// The model's description.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// Sets the provenance stored with the weights.
    pub fn set_provenance(&mut self, p: Provenance) {
        self.spec.provenance = p;
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The trainable variables, by name. (Handing them out switches off the packed-weight
    /// cache of [`LocNet::infer`]: the caller may change them.)
    pub fn varmap(&self) -> &VarMap {
        self.packed.share();
        &self.varmap
    }

    /// Named variables sorted by name (a stable order for optimisers and checkpoints). (Handing
    /// them out switches off the packed-weight cache of [`LocNet::infer`].)
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        self.packed.share();
        self.vars_unshared()
    }

    /// [`LocNet::named_vars`] for this crate's own use, where the handles are only read, or
    /// written before the network's first `infer` (loading): keeps the cache on.
    pub(crate) fn vars_unshared(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Switches the convolution implementation (both give the same numbers).
    pub fn set_backend(&mut self, backend: ConvBackend) {
        self.spec.architecture.set_backend(backend);
        match &mut self.net {
            Net::Compact(n) => n.set_backend(backend),
            Net::Vgg16(n) => n.set_backend(backend),
        }
    }

    /// Input `[height, width]`.
    pub fn input_hw(&self) -> [usize; 2] {
        self.spec.architecture.input_hw()
    }

    /// `[B, 3, H, W]` normalised images -> `[B, 4]` raw outputs `(x, y, cos psi, sin psi)`.
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.forward_t(xs, false)
    }

    /// Forward pass in training (`train = true`, enables dropout where the net has any) or
    /// inference mode.
    pub fn forward_t(&self, xs: &Tensor, train: bool) -> Result<Tensor> {
        let (_, c, h, w) = xs.dims4()?;
        let [eh, ew] = self.input_hw();
        if c != 3 || h != eh || w != ew {
            return Err(VisionError::WrongInputSize {
                expected_h: eh,
                expected_w: ew,
                got_h: h,
                got_w: w,
            });
        }
        Ok(match &self.net {
            Net::Compact(n) => n.forward(xs)?,
            Net::Vgg16(n) => n.forward_t(xs, train)?,
        })
    }

    /// `[B, 3, H, W]` normalised images -> `[B, F]`, the features the output layer (`head`)
    /// sees, with gradients: `compact` only (per-session heads in pretraining).
    pub fn features_t(&self, xs: &Tensor) -> Result<Tensor> {
        match &self.net {
            Net::Compact(n) => Ok(n.features(xs)?),
            Net::Vgg16(_) => Err(VisionError::Config(
                "per-session heads need the compact architecture".into(),
            )),
        }
    }

    /// `[B, 3, H, W]` normalised images -> `[B, 4]` raw outputs, for inference only (no
    /// gradients flow back through the result): the same numbers as [`LocNet::forward`], faster
    /// on the CPU (see [`Compact::infer`]; VGG-16 the same way). The convolution kernels are
    /// packed into the kernels' layout once, on the first call, unless the weights were handed
    /// out ([`LocNet::varmap`], [`LocNet::named_vars`]: then on every call).
    pub fn infer(&self, xs: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = xs.dims4()?;
        let [eh, ew] = self.input_hw();
        if c != 3 || h != eh || w != ew {
            return Err(VisionError::WrongInputSize {
                expected_h: eh,
                expected_w: ew,
                got_h: h,
                got_w: w,
            });
        }
        Ok(match &self.net {
            Net::Compact(n) => {
                let packed = if matches!(self.device, Device::Cpu) {
                    self.packed.get(|| Ok(n.pack_weights()?))?
                } else {
                    None
                };
                n.infer_packed(xs, packed)?
            }
            Net::Vgg16(n) => {
                let packed = if matches!(self.device, Device::Cpu) {
                    self.packed.get(|| Ok(n.pack_weights()?))?
                } else {
                    None
                };
                n.infer_packed(xs, packed)?
            }
        })
    }

    /// Converts images to a normalised `[B, 3, H, W]` tensor on the model's device, resizing
    /// (bilinear) any that are not the model's input size.
    pub fn preprocess(&self, images: &[RgbImage]) -> Result<Tensor> {
        images_to_tensor(
            images,
            self.input_hw(),
            &self.spec.normalisation,
            &self.device,
        )
    }

    /// Estimates the pose in each image.
    pub fn predict(&self, images: &[RgbImage]) -> Result<Vec<Pose2>> {
        Ok(self
            .predict_with_norm(images)?
            .into_iter()
            .map(|(p, _)| p)
            .collect())
    }

    /// Estimates the pose in each image, with the norm of the predicted `(cos, sin)` vector.
    pub fn predict_with_norm(&self, images: &[RgbImage]) -> Result<Vec<(Pose2, f32)>> {
        outputs_to_poses(&self.infer_images(images)?)
    }

    /// Multiply-accumulates per image.
    pub fn macs(&self) -> usize {
        match &self.net {
            Net::Compact(n) => n.macs(),
            Net::Vgg16(n) => n.macs(),
        }
    }

    /// Number of parameters.
    pub fn params(&self) -> usize {
        match &self.net {
            Net::Compact(n) => n.params(),
            Net::Vgg16(n) => n.params(),
        }
    }
}

/// `[B, 4]` outputs -> poses (with the `(cos, sin)` norm).
pub fn outputs_to_poses(out: &Tensor) -> Result<Vec<(Pose2, f32)>> {
    let rows = out.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    Ok(rows
        .into_iter()
        .map(|r| Pose2::from_output([r[0], r[1], r[2], r[3]]))
        .collect())
}

/// Images -> normalised NCHW f32 tensor, resized to `hw` where needed.
pub fn images_to_tensor(
    images: &[RgbImage],
    hw: [usize; 2],
    norm: &Normalisation,
    device: &Device,
) -> Result<Tensor> {
    let [h, w] = hw;
    let data = normalised(images, hw, norm, |i, c| c * h * w + i);
    Ok(Tensor::from_vec(data, (images.len(), 3, h, w), device)?)
}

/// [`images_to_tensor`]'s numbers, stored pixel-major: a `[B, 3, H, W]` view of a contiguous
/// `[B, H, W, 3]` tensor. The CPU networks run NHWC, so they read it without the gather a
/// planar tensor needs (the training pipeline builds its batches so, on its own thread).
pub(crate) fn images_to_tensor_nhwc(
    images: &[RgbImage],
    hw: [usize; 2],
    norm: &Normalisation,
    device: &Device,
) -> Result<Tensor> {
    let [h, w] = hw;
    let data = normalised(images, hw, norm, |i, c| i * 3 + c);
    Ok(Tensor::from_vec(data, (images.len(), h, w, 3), device)?.permute((0, 3, 1, 2))?)
}

/// The images resized to `hw` and normalised, image after image, pixel `i` channel `c` of
/// each at `at(i, c)` within its `3 H W` values.
fn normalised(
    images: &[RgbImage],
    hw: [usize; 2],
    norm: &Normalisation,
    at: impl Fn(usize, usize) -> usize + Sync,
) -> Vec<f32> {
    let [h, w] = hw;
    let plane = h * w;
    let mut data = vec![0f32; images.len() * 3 * plane];
    data.par_chunks_mut(3 * plane)
        .zip(images.par_iter())
        .for_each(|(dst, img)| {
            let resized;
            let img = if img.width() as usize == w && img.height() as usize == h {
                img
            } else {
                resized = image::imageops::resize(
                    img,
                    w as u32,
                    h as u32,
                    image::imageops::FilterType::Triangle,
                );
                &resized
            };
            let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * norm.std[c]));
            let shift: [f32; 3] = std::array::from_fn(|c| norm.mean[c] / norm.std[c]);
            for (i, px) in img.pixels().enumerate() {
                for c in 0..3 {
                    dst[at(i, c)] = px.0[c] as f32 * scale[c] - shift[c];
                }
            }
        });
    data
}

/// Re-initialises every variable from `seed` (Candle's CPU RNG cannot be seeded).
fn seeded_init(varmap: &VarMap, seed: u64) -> Result<()> {
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n = var.elem_count();
        let (prefix, leaf) = name.rsplit_once('.').unwrap_or(("", name.as_str()));
        let values: Vec<f32> = if leaf == "weight" && dims.len() == 4 {
            let fan_in: usize = dims[1..].iter().product();
            let normal = Normal::new(0.0f32, (2.0 / fan_in as f32).sqrt())
                .map_err(|e| VisionError::Config(format!("init {name}: {e}")))?;
            (0..n).map(|_| normal.sample(&mut rng)).collect()
        } else {
            // Linear weights and all biases: U(±1/sqrt(fan_in)) of the layer's weight.
            let wname = format!("{prefix}.weight");
            let fan_in: usize = data
                .get(&wname)
                .map(|w| w.dims()[1..].iter().product())
                .unwrap_or(dims.iter().skip(1).product::<usize>().max(1));
            let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
            (0..n).map(|_| rng.gen_range(-bound..=bound)).collect()
        };
        var.set(&Tensor::from_vec(values, dims, var.device())?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pixel_major_batch_holds_the_planar_batchs_numbers() -> Result<()> {
        let norm = Normalisation::default();
        let images: Vec<RgbImage> = (0..3u8)
            .map(|k| {
                RgbImage::from_fn(7, 5, |x, y| {
                    image::Rgb([k * 40 + x as u8, 200 - y as u8 * 9, (x * y) as u8 + k])
                })
            })
            .collect();
        // One image of another size, resized in both.
        let mut images = images;
        images.push(RgbImage::from_pixel(9, 4, image::Rgb([10, 20, 30])));
        let planar = images_to_tensor(&images, [5, 7], &norm, &Device::Cpu)?;
        let nhwc = images_to_tensor_nhwc(&images, [5, 7], &norm, &Device::Cpu)?;
        assert_eq!(nhwc.dims(), planar.dims());
        assert!(!nhwc.is_contiguous(), "a view of pixel-major storage");
        let (a, b) = (
            planar.flatten_all()?.to_vec1::<f32>()?,
            nhwc.flatten_all()?.to_vec1::<f32>()?,
        );
        assert_eq!(a, b);
        assert!(
            nhwc.permute((0, 2, 3, 1))?.is_contiguous(),
            "NHWC as the convolutions read it, without a copy"
        );
        Ok(())
    }
}
