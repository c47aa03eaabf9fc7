//! `vgg16`: the paper's network, VGG-16 (Simonyan & Zisserman, "Very Deep Convolutional
//! Networks for Large-Scale Image Recognition", ICLR 2015) with torchvision's exact layout, so
//! weights exported from `torchvision.models.vgg16` with `safetensors.torch.save_file` load
//! unchanged.
//!
//! * `features.{0,2,5,7,10,12,14,17,19,21,24,26,28}.{weight,bias}`: 3x3 convolutions, padding 1,
//!   each followed by ReLU; 2x2/2 max-pool at indices 4, 9, 16, 23, 30 (cfg "D").
//! * `AdaptiveAvgPool2d((7, 7))` (identity at 224x224), flatten in NCHW order.
//! * The head, in one of the two layouts that "classifier replaced by a 4-output FC" can mean
//!   ([`VggHead`]): `classifier.{weight,bias}` = `Linear(25088, 4)` (`model.classifier =
//!   nn.Linear(25088, 4)`, the default), or torchvision's full classifier with its last layer
//!   replaced, `classifier.{0,3,6}` = `Linear(25088, 4096), ReLU, Dropout, Linear(4096, 4096),
//!   ReLU, Dropout, Linear(4096, 4)` (`model.classifier[6] = nn.Linear(4096, 4)`).
//!   [`crate::load_torchvision_vgg16`] detects the layout from the tensor names.
//!
//! Cost at 224x224: 15.35 G MACs in the convolutions, 134.3 M parameters with the full classifier
//! (14.8 M with the `Linear(25088, 4)` head). `width_div` divides every channel count (and the
//! 4096 hidden width) for small tests; 1 is the real network.
//!
//! Known limitation: dropout (full-classifier layout, training only) uses Candle's unseeded RNG.

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::conv::{Conv, ConvBackend};
use crate::kernels::{
    ChainConv, InferConv, InferLayer, View, conv_chain_relu, conv_pool_chain_nhwc, with_cpu_f32,
};

/// torchvision cfg "D": channel counts, 0 = max-pool.
const CFG_D: [usize; 18] = [
    64, 64, 0, 128, 128, 0, 256, 256, 256, 0, 512, 512, 512, 0, 512, 512, 512, 0,
];

/// Which classifier layout the 4 outputs use (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VggHead {
    /// `classifier.{weight,bias}`: `Linear(512*7*7, 4)`.
    #[default]
    Linear,
    /// `classifier.{0,3,6}`: torchvision's classifier with `classifier.6 = Linear(4096, 4)`.
    Classifier,
}

/// Configuration of [`Vgg16`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vgg16Config {
    /// Divides every channel count and the classifier's hidden width; 1 = torchvision's VGG-16.
    pub width_div: usize,
    /// Head layout.
    pub head: VggHead,
    /// Input `[height, width]` in pixels (at least 32x32). Default `[224, 224]`.
    pub input_hw: [usize; 2],
    /// Convolution implementation (a runtime choice, not stored in model files).
    #[serde(skip)]
    pub backend: ConvBackend,
}

impl Default for Vgg16Config {
    fn default() -> Self {
        Self {
            width_div: 1,
            head: VggHead::Linear,
            input_hw: [224, 224],
            backend: ConvBackend::Fast,
        }
    }
}

#[derive(Debug, Clone)]
enum Layer {
    Conv(Conv),
    Pool,
}

/// VGG-16 with a 4-output head.
#[derive(Debug, Clone)]
pub struct Vgg16 {
    features: Vec<Layer>,
    classifier: Vec<Linear>,
    config: Vgg16Config,
}

impl Vgg16 {
    /// Builds the network, creating or loading its tensors through `vb`.
    pub fn new(vb: VarBuilder, config: Vgg16Config) -> Result<Self> {
        if config.width_div == 0 || 64 % config.width_div != 0 {
            candle_core::bail!("vgg16: width_div must divide 64, got {}", config.width_div);
        }
        if config.input_hw[0] < 32 || config.input_hw[1] < 32 {
            candle_core::bail!(
                "vgg16: input must be at least 32x32, got {:?}",
                config.input_hw
            );
        }
        let div = config.width_div;
        let mut features = Vec::new();
        let (mut idx, mut cin) = (0, 3);
        for &c in &CFG_D {
            if c == 0 {
                features.push(Layer::Pool);
                idx += 1;
            } else {
                let cout = c / div;
                features.push(Layer::Conv(Conv::new(
                    vb.pp(format!("features.{idx}")),
                    cin,
                    cout,
                    3,
                    1,
                    1,
                )?));
                cin = cout;
                idx += 2; // conv, ReLU
            }
        }
        let flat = cin * 49;
        let vbc = vb.pp("classifier");
        let classifier = match config.head {
            VggHead::Linear => vec![candle_nn::linear(flat, 4, vbc)?],
            VggHead::Classifier => {
                let hid = 4096 / div;
                vec![
                    candle_nn::linear(flat, hid, vbc.pp("0"))?,
                    candle_nn::linear(hid, hid, vbc.pp("3"))?,
                    candle_nn::linear(hid, 4, vbc.pp("6"))?,
                ]
            }
        };
        Ok(Self {
            features,
            classifier,
            config,
        })
    }

    /// `[B, 3, H, W]` (normalised) -> `[B, 4]`, inference mode.
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.forward_t(xs, false)
    }

    /// Forward pass; `train` enables the classifier's dropout (full-classifier layout only).
    pub fn forward_t(&self, xs: &Tensor, train: bool) -> Result<Tensor> {
        let feats = match self.config.backend {
            ConvBackend::Fast => {
                // One chain op per convolution, the max-pools inside them, the activations
                // outside Candle's gradient store (`conv_pool_chain_nhwc`). ReLU is fused into
                // the next convolution's input (it commutes with max-pool: relu(pool(y)) =
                // pool(relu(y))); the last one runs on the final map.
                let mut chain: Vec<ChainConv> = Vec::with_capacity(self.features.len());
                for l in &self.features {
                    match (l, chain.last_mut()) {
                        (Layer::Conv(c), _) => chain.push(c.chain_conv(false)),
                        (Layer::Pool, Some(prev)) if !prev.pool => prev.pool = true,
                        (Layer::Pool, _) => {
                            candle_core::bail!("vgg16: a max-pool that follows no convolution")
                        }
                    }
                }
                conv_pool_chain_nhwc(&xs.permute((0, 2, 3, 1))?, &chain)?
                    .relu()?
                    .permute((0, 3, 1, 2))?
            }
            ConvBackend::Candle => {
                let mut x = xs.clone();
                for l in &self.features {
                    x = match l {
                        Layer::Conv(c) => c.forward_nchw(&x, true)?,
                        Layer::Pool => max_pool2x2_nchw(&x)?,
                    };
                }
                x
            }
        };
        self.head(&feats, train)
    }

    /// The convolution kernels packed for [`Vgg16::infer_packed`] (CPU tensors): every layer
    /// but the first in Winograd's form ([`Vgg16::winograd_layer`]), the first as
    /// `[K, K, Cin, Cout]`.
    pub(crate) fn pack_weights(&self) -> Result<Vec<Vec<f32>>> {
        self.convs()
            .enumerate()
            .map(|(i, c)| {
                if Self::winograd_layer(i, c) {
                    c.packed_winograd()
                } else {
                    c.packed_nhwc()
                }
            })
            .collect()
    }

    /// Whether convolution `i` (from 0) runs by Winograd in [`Vgg16::infer_packed`]: as in the
    /// training chain ([`conv_pool_chain_nhwc`]), every 3x3 layer with enough input channels,
    /// so that both give the same numbers; the first layer's 3 channels never do.
    fn winograd_layer(i: usize, c: &Conv) -> bool {
        i > 0 && c.winograd_fits()
    }

    fn convs(&self) -> impl Iterator<Item = &Conv> {
        self.features.iter().filter_map(|l| match l {
            Layer::Conv(c) => Some(c),
            Layer::Pool => None,
        })
    }

    /// `[B, 3, H, W]` -> `[B, 4]` for inference only: the numbers of [`Vgg16::forward`]
    /// (tested bit for bit), the features computed by the inference chain of
    /// [`crate::kernels`] on the CPU with the `Fast` backend (kernels `packed` by
    /// [`Vgg16::pack_weights`] from the current weights, or packed for this call when `None`).
    pub(crate) fn infer_packed(&self, xs: &Tensor, packed: Option<&[Vec<f32>]>) -> Result<Tensor> {
        if self.config.backend != ConvBackend::Fast || !matches!(xs.device(), Device::Cpu) {
            return self.forward(xs);
        }
        let xs = xs.contiguous()?;
        let (b, c, h, w) = xs.dims4()?;
        if c != 3 {
            candle_core::bail!("vgg16: expected 3 input channels, got {c}");
        }
        let convs: Vec<&Conv> = self
            .features
            .iter()
            .filter_map(|l| match l {
                Layer::Conv(c) => Some(c),
                Layer::Pool => None,
            })
            .collect();
        let fresh;
        let packed = match packed {
            Some(p) if p.len() == convs.len() => p,
            _ => {
                fresh = self.pack_weights()?;
                &fresh[..]
            }
        };
        let mut ts: Vec<&Tensor> = vec![&xs];
        ts.extend(convs.iter().map(|c| c.bias()));
        let (data, (fh, fw, fc)) = with_cpu_f32(&ts, |s| {
            let mut i = 0;
            let layers: Vec<InferLayer> = self
                .features
                .iter()
                .map(|l| match l {
                    Layer::Conv(c) => {
                        i += 1;
                        InferLayer::Conv(InferConv {
                            winograd: Self::winograd_layer(i - 1, c),
                            ..c.infer_conv(&packed[i - 1], s[i])
                        })
                    }
                    Layer::Pool => InferLayer::Pool,
                })
                .collect();
            let plane = h * w;
            let view = View {
                off: 0,
                sb: 3 * plane,
                sh: w,
                sw: 1,
                sc: plane,
            };
            conv_chain_relu(s[0], view, [b, h, w, 3], &layers, |f, d| (f.to_vec(), d))
        })?;
        let feats = Tensor::from_vec(data, (b, fh, fw, fc), xs.device())?.permute((0, 3, 1, 2))?;
        self.head(&feats, false)
    }

    /// Average pool to 7x7, flatten, classifier (dropout when `train`, full classifier only).
    fn head(&self, feats: &Tensor, train: bool) -> Result<Tensor> {
        let x = adaptive_avg_pool2d(feats, 7, 7)?.flatten_from(1)?;
        match self.classifier.as_slice() {
            [fc] => fc.forward(&x),
            [fc0, fc3, fc6] => {
                let mut x = fc0.forward(&x)?.relu()?;
                if train {
                    x = candle_nn::ops::dropout(&x, 0.5)?;
                }
                x = fc3.forward(&x)?.relu()?;
                if train {
                    x = candle_nn::ops::dropout(&x, 0.5)?;
                }
                fc6.forward(&x)
            }
            _ => candle_core::bail!("vgg16: bad classifier"),
        }
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &Vgg16Config {
        &self.config
    }

    /// Switches the convolution implementation.
    pub fn set_backend(&mut self, backend: ConvBackend) {
        self.config.backend = backend;
    }

    /// Multiply-accumulates of one forward pass of one image (convolutions + FC).
    pub fn macs(&self) -> usize {
        let (mut h, mut w) = (self.config.input_hw[0], self.config.input_hw[1]);
        let mut total = 0;
        for l in &self.features {
            match l {
                Layer::Conv(c) => total += c.macs(h, w),
                Layer::Pool => (h, w) = (h / 2, w / 2),
            }
        }
        total
            + self
                .classifier
                .iter()
                .map(|l| l.weight().elem_count())
                .sum::<usize>()
    }

    /// Number of trainable parameters.
    pub fn params(&self) -> usize {
        let conv: usize = self
            .features
            .iter()
            .map(|l| {
                if let Layer::Conv(c) = l {
                    c.params()
                } else {
                    0
                }
            })
            .sum();
        conv + self
            .classifier
            .iter()
            .map(|l| l.weight().elem_count() + l.bias().map_or(0, Tensor::elem_count))
            .sum::<usize>()
    }
}

/// 2x2 max-pool with stride 2 on NCHW (floor) from Candle's reshape and `max`, whose
/// backward pass is right: Candle 0.11's own `max_pool2d` scales its gradient by 1/4 (it
/// divides by the window's size where it means the number of maxima), so VGG-16's five pools
/// would shrink the gradient of the first layers 1024-fold. An exact tie of maxima gives each
/// of them the whole gradient (PyTorch: the first one only); with the ReLU before the pool
/// only ties at zero are likely, and those get no gradient through the ReLU either way.
fn max_pool2x2_nchw(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (ho, wo) = (h / 2, w / 2);
    x.narrow(2, 0, 2 * ho)?
        .narrow(3, 0, 2 * wo)?
        .reshape((b, c, ho, 2, wo, 2))?
        .max(5)?
        .max(3)
}

/// PyTorch's `AdaptiveAvgPool2d((oh, ow))` on NCHW: output cell `i` averages input rows
/// `floor(i*H/oh) .. ceil((i+1)*H/oh)`. Written as two matrix products so it is
/// differentiable; the identity when the input is already `oh x ow`.
pub fn adaptive_avg_pool2d(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if h == oh && w == ow {
        return Ok(x.clone());
    }
    let pool_matrix = |out: usize, inp: usize| -> Result<Tensor> {
        let mut m = vec![0f32; out * inp];
        for i in 0..out {
            let start = i * inp / out;
            let end = ((i + 1) * inp).div_ceil(out);
            for j in start..end {
                m[i * inp + j] = 1.0 / (end - start) as f32;
            }
        }
        Tensor::from_vec(m, (out, inp), x.device())
    };
    let ah = pool_matrix(oh, h)?; // [oh, H]
    let aw = pool_matrix(ow, w)?.t()?; // [W, ow]
    let x = x.contiguous()?;
    ah.broadcast_matmul(&x)?.broadcast_matmul(&aw)
}
