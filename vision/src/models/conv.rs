//! A 2-D convolution layer with PyTorch's weight layout and two interchangeable backends.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::kernels::{ChainConv, InferConv, StackConv};

/// Which convolution implementation a model uses. Both give the same numbers (tested); they
/// differ in speed and in activation layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConvBackend {
    /// This crate's NHWC im2col + `gemm` custom ops ([`crate::kernels`]); on a non-CPU device
    /// they fall back to Candle's convolution.
    #[default]
    Fast,
    /// Candle's stock NCHW `conv2d` (and its backward). Kept for comparison and benchmarks.
    Candle,
}

/// `weight` `[Cout, Cin, K, K]`, `bias` `[Cout]`, square kernel, zero padding.
#[derive(Debug, Clone)]
pub(crate) struct Conv {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    pad: usize,
}

impl Conv {
    pub(crate) fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (cout, cin, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bound = 1.0 / ((cin * k * k) as f64).sqrt();
        let bias = vb.get_with_hints(
            cout,
            "bias",
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        Ok(Self {
            weight,
            bias,
            stride,
            pad,
        })
    }

    /// Makes the kernel and bias constants of the autograd graph (a frozen layer): they share
    /// the variables' storage, but no gradient is computed for them.
    pub(crate) fn freeze(&mut self) {
        self.weight = self.weight.detach();
        self.bias = self.bias.detach();
    }

    /// Whether neither the kernel nor the bias takes a gradient (see [`Conv::freeze`]).
    pub(crate) fn is_frozen(&self) -> bool {
        !self.weight.track_op() && !self.bias.track_op()
    }

    /// The kernel packed into the custom ops' `[K, K, Cin, Cout]` layout, as a plain vector
    /// (CPU tensors only).
    pub(crate) fn packed_nhwc(&self) -> Result<Vec<f32>> {
        let (cout, cin, k, _) = self.weight.dims4()?;
        crate::kernels::with_cpu_f32(&[&self.weight], |s| {
            let src = s[0];
            let mut dst = vec![0f32; src.len()];
            for co in 0..cout {
                for ci in 0..cin {
                    for t in 0..k * k {
                        dst[(t * cin + ci) * cout + co] = src[(co * cin + ci) * k * k + t];
                    }
                }
            }
            dst
        })
    }

    /// The bias, `[Cout]`.
    pub(crate) fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// Whether the inference chain may compute this layer by Winograd (`InferConv::winograd`,
    /// with the kernel from [`crate::kernels::winograd_kernel`]): kernel 3, stride 1,
    /// padding 1, enough input channels.
    pub(crate) fn winograd_fits(&self) -> bool {
        let (_, cin, k, _) = self.weight.dims4().unwrap_or((0, 0, 0, 0));
        crate::kernels::winograd_fits(k, self.stride, self.pad, cin)
    }

    /// The kernel in Winograd's form, `[16, Cin, Cout]` ([`crate::kernels::winograd_kernel`]
    /// of [`Conv::packed_nhwc`]); for a layer that [`Conv::winograd_fits`].
    pub(crate) fn packed_winograd(&self) -> Result<Vec<f32>> {
        let (cout, cin, _, _) = self.weight.dims4()?;
        Ok(crate::kernels::winograd_kernel(
            &self.packed_nhwc()?,
            cin,
            cout,
        ))
    }

    /// This layer in the inference chain, with kernel `w` from [`Conv::packed_nhwc`] and
    /// bias `b` (this layer's, as a slice).
    pub(crate) fn infer_conv<'a>(&self, w: &'a [f32], b: &'a [f32]) -> InferConv<'a> {
        InferConv {
            w,
            b,
            k: self.weight.dim(3).unwrap_or(1),
            stride: self.stride,
            pad: self.pad,
            winograd: false,
        }
    }

    /// This layer in a [`crate::kernels::conv_stack_nhwc`] (the kernel in its own layout).
    pub(crate) fn stack_conv(&self) -> StackConv<'_> {
        StackConv {
            w: &self.weight,
            b: &self.bias,
            stride: self.stride,
            pad: self.pad,
        }
    }

    /// This layer in a [`crate::kernels::conv_pool_chain_nhwc`] (the kernel in its own
    /// layout), followed there by a 2x2 max-pool if `pool`.
    pub(crate) fn chain_conv(&self, pool: bool) -> ChainConv<'_> {
        ChainConv {
            w: &self.weight,
            b: &self.bias,
            stride: self.stride,
            pad: self.pad,
            pool,
        }
    }

    /// NCHW in, NCHW out, via Candle's `conv2d`.
    pub(crate) fn forward_nchw(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let cout = self.bias.dim(0)?;
        let y = x
            .conv2d(&self.weight, self.pad, self.stride, 1, 1)?
            .broadcast_add(&self.bias.reshape((1, cout, 1, 1))?)?;
        if relu { y.relu() } else { Ok(y) }
    }

    /// Multiply-accumulates for one image producing an `ho x wo` output.
    pub(crate) fn macs(&self, ho: usize, wo: usize) -> usize {
        self.weight.elem_count() * ho * wo
    }

    pub(crate) fn params(&self) -> usize {
        self.weight.elem_count() + self.bias.elem_count()
    }
}
