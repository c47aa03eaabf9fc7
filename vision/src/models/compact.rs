//! `compact`: the real-time localization network (the default architecture).
//!
//! 3x3 convolutions with padding 1 (by default six, all stride 2; `strides` can make some
//! stride 1 for depth), each followed by ReLU, then one fully
//! connected layer from the flattened last feature map (NCHW order, as PyTorch's `flatten`) to
//! the 4 outputs `(x, y, cos psi, sin psi)`. No pooling and no batch norm: the stride does the
//! down-sampling, and keeping the 4x4 spatial map (rather than global pooling) keeps the
//! *where* information that position regression needs. An optional hidden FC layer (with ReLU)
//! can be put before the output.
//!
//! Default (`widths = [16, 32, 64, 64, 128, 128]`, 224x224 input, no hidden layer):
//!
//! | layer | in -> out ch | output | params | MACs |
//! |---|---|---|---|---|
//! | convs.0 | 3 -> 16 | 112x112 | 448 | 5.42 M |
//! | convs.1 | 16 -> 32 | 56x56 | 4,640 | 14.45 M |
//! | convs.2 | 32 -> 64 | 28x28 | 18,496 | 14.45 M |
//! | convs.3 | 64 -> 64 | 14x14 | 36,928 | 7.23 M |
//! | convs.4 | 64 -> 128 | 7x7 | 73,856 | 3.61 M |
//! | convs.5 | 128 -> 128 | 4x4 | 147,584 | 2.36 M |
//! | head | 2048 -> 4 | 4 | 8,196 | 0.01 M |
//! | **total** | | | **290,148** | **47.53 M (95.1 MFLOP)** |
//!
//! (VGG-16 is 15.35 G MACs, 323x more.) The numbers are checked by a unit test against
//! [`Compact::macs`] and [`Compact::params`]. Tensor names: `convs.{i}.weight`
//! `[Cout, Cin, 3, 3]`, `convs.{i}.bias`, optional `hidden.{weight,bias}`, `head.{weight,bias}`;
//! `vision/bench/pytorch_compact.py` builds the same module with the same names.

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::conv::{Conv, ConvBackend};
use crate::kernels::{
    InferLayer, StackConv, View, conv_chain_relu, conv_out_size, conv_stack_nhwc, linear,
    with_cpu_f32,
};

/// Configuration of [`Compact`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompactConfig {
    /// Output channels of each stride-2 convolution. Default `[16, 32, 64, 64, 128, 128]`.
    pub widths: Vec<usize>,
    /// Stride of each convolution (1 or 2), as many as `widths`; `None` (the default, and
    /// what model files written before this field load as): every convolution has stride 2.
    /// Stride-1 layers add depth at a resolution without shrinking the map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strides: Option<Vec<usize>>,
    /// Width of an optional hidden fully connected layer before the output; 0 = none (default).
    #[serde(default)]
    pub hidden: usize,
    /// Input `[height, width]` in pixels. Default `[224, 224]`.
    pub input_hw: [usize; 2],
    /// Convolution implementation (a runtime choice, not stored in model files).
    #[serde(skip)]
    pub backend: ConvBackend,
}

impl Default for CompactConfig {
    fn default() -> Self {
        Self {
            widths: vec![16, 32, 64, 64, 128, 128],
            strides: None,
            hidden: 0,
            input_hw: [224, 224],
            backend: ConvBackend::Fast,
        }
    }
}

impl CompactConfig {
    /// Stride of convolution `i` (2 unless `strides` says otherwise).
    pub fn stride(&self, i: usize) -> usize {
        self.strides
            .as_ref()
            .and_then(|s| s.get(i).copied())
            .unwrap_or(2)
    }

    /// Spatial size after each convolution.
    pub fn feature_sizes(&self) -> Vec<(usize, usize)> {
        let (mut h, mut w) = (self.input_hw[0], self.input_hw[1]);
        (0..self.widths.len())
            .map(|i| {
                h = conv_out_size(h, 3, self.stride(i), 1);
                w = conv_out_size(w, 3, self.stride(i), 1);
                (h, w)
            })
            .collect()
    }

    /// Length of the flattened feature vector fed to the fully connected part.
    pub fn flat_features(&self) -> usize {
        let (h, w) = self
            .feature_sizes()
            .last()
            .copied()
            .unwrap_or((self.input_hw[0], self.input_hw[1]));
        h * w * self.widths.last().copied().unwrap_or(3)
    }
}

/// The compact network. See the module docs for its layout and cost.
#[derive(Debug, Clone)]
pub struct Compact {
    convs: Vec<Conv>,
    hidden: Option<Linear>,
    head: Linear,
    config: CompactConfig,
}

impl Compact {
    /// Builds the network, creating or loading its tensors through `vb`.
    pub fn new(vb: VarBuilder, config: CompactConfig) -> Result<Self> {
        if config.widths.is_empty() {
            candle_core::bail!("compact: `widths` must not be empty");
        }
        if let Some(s) = &config.strides {
            if s.len() != config.widths.len() {
                candle_core::bail!(
                    "compact: {} strides for {} convolutions",
                    s.len(),
                    config.widths.len()
                );
            }
            if let Some(bad) = s.iter().find(|&&s| !(1..=2).contains(&s)) {
                candle_core::bail!("compact: stride {bad} (must be 1 or 2)");
            }
        }
        let mut convs = Vec::with_capacity(config.widths.len());
        let mut cin = 3;
        for (i, &cout) in config.widths.iter().enumerate() {
            let stride = config.stride(i);
            convs.push(Conv::new(
                vb.pp(format!("convs.{i}")),
                cin,
                cout,
                3,
                stride,
                1,
            )?);
            cin = cout;
        }
        let flat = config.flat_features();
        let (hidden, head_in) = if config.hidden > 0 {
            (
                Some(candle_nn::linear(flat, config.hidden, vb.pp("hidden"))?),
                config.hidden,
            )
        } else {
            (None, flat)
        };
        let head = candle_nn::linear(head_in, 4, vb.pp("head"))?;
        Ok(Self {
            convs,
            hidden,
            head,
            config,
        })
    }

    /// Freezes every layer none of whose tensors `trained` selects (given a tensor name such as
    /// `convs.3.weight`): its weights become constants of the graph, so training computes no
    /// gradient for them, and none below the lowest trained convolution (the frozen first
    /// convolutions run outside the graph). Same numbers either way.
    pub(crate) fn freeze(&mut self, trained: impl Fn(&str) -> bool) {
        let kept = |layer: &str| {
            ["weight", "bias"]
                .iter()
                .any(|t| trained(&format!("{layer}.{t}")))
        };
        for (i, c) in self.convs.iter_mut().enumerate() {
            if !kept(&format!("convs.{i}")) {
                c.freeze();
            }
        }
        let freeze_linear =
            |l: &Linear| Linear::new(l.weight().detach(), l.bias().map(Tensor::detach));
        if let Some(h) = &mut self.hidden
            && !kept("hidden")
        {
            *h = freeze_linear(h);
        }
        if !kept("head") {
            self.head = freeze_linear(&self.head);
        }
    }

    /// `[B, 3, H, W]` (normalised) -> `[B, F]`, what the head sees: the flattened last
    /// feature map, through the hidden layer and its ReLU when there is one. With gradients.
    pub fn features(&self, xs: &Tensor) -> Result<Tensor> {
        let feats = match self.config.backend {
            ConvBackend::Fast => {
                // NHWC view, no copy. Each ReLU is fused into the next convolution's input;
                // the last one runs on the small final map. Training runs the whole chain as
                // one op (see `kernels::conv_stack_nhwc`).
                let stack: Vec<StackConv> = self.convs.iter().map(Conv::stack_conv).collect();
                // Frozen first layers (see `Compact::freeze`) run as a chain of their own,
                // outside the graph: the backward pass stops above them.
                let frozen = if xs.track_op() {
                    0
                } else {
                    self.convs.iter().take_while(|c| c.is_frozen()).count()
                };
                let x = xs.permute((0, 2, 3, 1))?;
                let y = if frozen == 0 || frozen == stack.len() {
                    conv_stack_nhwc(&x, &stack)?
                } else {
                    let below = conv_stack_nhwc(&x, &stack[..frozen])?.relu()?;
                    conv_stack_nhwc(&below, &stack[frozen..])?
                };
                y.relu()?.permute((0, 3, 1, 2))?
            }
            ConvBackend::Candle => {
                let mut x = xs.clone();
                for c in &self.convs {
                    x = c.forward_nchw(&x, true)?;
                }
                x
            }
        };
        let mut x = feats.flatten_from(1)?;
        if let Some(h) = &self.hidden {
            x = h.forward(&x)?.relu()?;
        }
        Ok(x)
    }

    /// `[B, 3, H, W]` (normalised) -> `[B, 4]` = `(x, y, cos psi, sin psi)`.
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.head.forward(&self.features(xs)?)
    }

    /// `[B, 3, H, W]` (normalised) -> `[B, 4]`, for inference only: the same numbers as
    /// [`Compact::forward`] (tested bit for bit), without an autograd graph. On the CPU with
    /// the `Fast` backend it runs on plain buffers ([`crate::kernels`]' inference chain: no
    /// Candle op per layer, activations in a reused per-thread arena, batch 1 split across
    /// the threads); otherwise it is `forward`.
    pub fn infer(&self, xs: &Tensor) -> Result<Tensor> {
        self.infer_packed(xs, None)
    }

    /// The convolution kernels in the layout [`Compact::infer_packed`] wants (CPU tensors).
    pub(crate) fn pack_weights(&self) -> Result<Vec<Vec<f32>>> {
        self.convs.iter().map(Conv::packed_nhwc).collect()
    }

    /// [`Compact::infer`] with the kernels already packed by [`Compact::pack_weights`] (from
    /// the current weights: the caller sees to that), or packed for this call when `None`.
    pub(crate) fn infer_packed(&self, xs: &Tensor, packed: Option<&[Vec<f32>]>) -> Result<Tensor> {
        if self.config.backend != ConvBackend::Fast || !matches!(xs.device(), Device::Cpu) {
            return self.forward(xs);
        }
        let xs = xs.contiguous()?;
        let (b, c, h, w) = xs.dims4()?;
        if c != 3 {
            candle_core::bail!("compact: expected 3 input channels, got {c}");
        }
        let fresh;
        let packed = match packed {
            Some(p) if p.len() == self.convs.len() => p,
            _ => {
                fresh = self.pack_weights()?;
                &fresh[..]
            }
        };
        let fcs: Vec<&Linear> = self.hidden.iter().chain([&self.head]).collect();
        let mut ts: Vec<&Tensor> = vec![&xs];
        ts.extend(self.convs.iter().map(Conv::bias));
        for l in &fcs {
            ts.push(l.weight());
            match l.bias() {
                Some(b) => ts.push(b),
                None => candle_core::bail!("compact: a linear layer without a bias"),
            }
        }
        let nconv = self.convs.len();
        let out = with_cpu_f32(&ts, |s| {
            let layers: Vec<InferLayer> = self
                .convs
                .iter()
                .zip(packed)
                .zip(&s[1..1 + nconv])
                .map(|((conv, w), b)| InferLayer::Conv(conv.infer_conv(w, b)))
                .collect();
            // The NCHW input seen as NHWC through its strides (no copy).
            let plane = h * w;
            let view = View {
                off: 0,
                sb: 3 * plane,
                sh: w,
                sw: 1,
                sc: plane,
            };
            conv_chain_relu(s[0], view, [b, h, w, 3], &layers, |feat, (fh, fw, fc)| {
                // Flatten in NCHW order, as `forward` (and PyTorch) do.
                let (px, flat) = (fh * fw, fh * fw * fc);
                let mut x = vec![0f32; b * flat];
                for (xb, fb) in x.chunks_exact_mut(flat).zip(feat.chunks_exact(flat)) {
                    for (p, row) in fb.chunks_exact(fc).enumerate() {
                        for (ch, v) in row.iter().enumerate() {
                            xb[ch * px + p] = *v;
                        }
                    }
                }
                for (i, wb) in s[1 + nconv..].chunks_exact(2).enumerate() {
                    let mut y = vec![0f32; b * wb[1].len()];
                    linear(&x, b, wb[0], wb[1], i + 1 < fcs.len(), &mut y);
                    x = y;
                }
                x
            })
        })?;
        Tensor::from_vec(out, (b, 4), xs.device())
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &CompactConfig {
        &self.config
    }

    /// Switches the convolution implementation.
    pub fn set_backend(&mut self, backend: ConvBackend) {
        self.config.backend = backend;
    }

    /// Multiply-accumulates of one forward pass of one image.
    pub fn macs(&self) -> usize {
        let conv: usize = self
            .convs
            .iter()
            .zip(self.config.feature_sizes())
            .map(|(c, (h, w))| c.macs(h, w))
            .sum();
        let fc = self
            .hidden
            .iter()
            .chain([&self.head])
            .map(|l| l.weight().elem_count())
            .sum::<usize>();
        conv + fc
    }

    /// Number of trainable parameters.
    pub fn params(&self) -> usize {
        let conv: usize = self.convs.iter().map(Conv::params).sum();
        let fc: usize = self
            .hidden
            .iter()
            .chain([&self.head])
            .map(|l| l.weight().elem_count() + l.bias().map_or(0, Tensor::elem_count))
            .sum();
        conv + fc
    }
}
