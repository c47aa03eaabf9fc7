//! Convolution with the kernel in PyTorch's `[Cout, Cin, K, K]` layout (as the model's
//! variables store it), for training.
//!
//! [`super::conv2d_nhwc`] takes the kernel as `[K, K, Cin, Cout]`, so a model that keeps
//! PyTorch's layout feeds it `w.permute((2, 3, 1, 0)).contiguous()`: every step a strided,
//! single-threaded copy of every kernel (for VGG-16's 14.7 M weights about 90 ms of a training
//! step on this machine's cores, BENCHMARKS.md), and in the backward pass two more gradient
//! entries per kernel in Candle's store (the copy's and the permute's, each a zero fill and an
//! add over the kernel). [`conv2d_nhwc_oihw`] takes the variable as it is: the op packs it
//! itself (a blocked transpose on all threads), keeps the packing for its backward pass, and
//! hands back the kernel gradient already in `[Cout, Cin, K, K]`, so the store sees it once, at
//! the variable. The products, and so the numbers, are those of [`super::conv2d_nhwc`].

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor, bail};
use rayon::prelude::*;

use super::{
    ConvBwd, ConvSpec, KernelLayout, View, contiguous, conv_args, conv_forward, conv2d_geom,
    conv2d_nhwc, device_is_cpu, f32_slice, geom,
};

/// Kernel rows (`ci`) per task of [`pack_oihw`] and output channels per task of
/// [`unpack_to_oihw`]: small enough that a task's working set stays in L1.
const BLOCK: usize = 16;

/// `conv(relu?(x))` as [`super::conv2d_nhwc`], with `w` in PyTorch's layout.
///
/// * `x`: `[B, H, W, Cin]`, f32, any strides;
/// * `w`: `[Cout, Cin, K, K]` (square kernel);
/// * `b`: `[Cout]`.
///
/// Returns `[B, Ho, Wo, Cout]`, contiguous; the same numbers as `conv2d_nhwc` with the kernel
/// permuted (tested bit for bit). Differentiable in all three arguments; the op keeps a packed
/// copy of the kernel (its size) until the graph is dropped.
pub fn conv2d_nhwc_oihw(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    spec: ConvSpec,
) -> candle_core::Result<Tensor> {
    let (k, _) = conv_args("conv2d_nhwc_oihw", x, w, b, KernelLayout::Oihw)?;
    if !device_is_cpu(x) {
        return conv2d_nhwc(x, &w.permute((2, 3, 1, 0))?, b, spec);
    }
    x.apply_op3(
        &w.contiguous()?,
        &b.contiguous()?,
        ConvFwdOihw {
            spec,
            k,
            packed: Mutex::new(None),
        },
    )
}

/// `[Cout, Cin, KK]` -> `[KK, Cin, Cout]` (`kk` = kernel taps), on rayon's threads.
pub(crate) fn pack_oihw(w: &[f32], cout: usize, cin: usize, kk: usize) -> Vec<f32> {
    let mut out = vec![0f32; w.len()];
    if out.is_empty() {
        return out;
    }
    // Task j writes rows (t, ci) for ci in block j and every tap t: one slice per tap.
    let mut tasks: Vec<Vec<&mut [f32]>> = (0..cin.div_ceil(BLOCK)).map(|_| Vec::new()).collect();
    for tap in out.chunks_exact_mut(cin * cout) {
        for (j, s) in tap.chunks_mut(BLOCK * cout).enumerate() {
            tasks[j].push(s);
        }
    }
    tasks.into_par_iter().enumerate().for_each(|(j, mut taps)| {
        let ci0 = j * BLOCK;
        let nci = taps[0].len() / cout;
        for co in 0..cout {
            let src = &w[(co * cin + ci0) * kk..][..nci * kk];
            for (ci, s) in src.chunks_exact(kk).enumerate() {
                for (t, &v) in s.iter().enumerate() {
                    taps[t][ci * cout + co] = v;
                }
            }
        }
    });
    out
}

/// The inverse of [`pack_oihw`]: `[KK, Cin, Cout]` -> `[Cout, Cin, KK]`, into `out`.
pub(crate) fn unpack_to_oihw(g: &[f32], cout: usize, cin: usize, kk: usize, out: &mut [f32]) {
    if out.is_empty() {
        return;
    }
    out.par_chunks_mut(BLOCK * cin * kk)
        .enumerate()
        .for_each(|(j, o)| {
            let co0 = j * BLOCK;
            let nco = o.len() / (cin * kk);
            for ci in 0..cin {
                for t in 0..kk {
                    let src = &g[(t * cin + ci) * cout + co0..][..nco];
                    for (c, &v) in src.iter().enumerate() {
                        o[(c * cin + ci) * kk + t] = v;
                    }
                }
            }
        });
}

/// Forward op: (x, w `[Cout,Cin,K,K]`, b) -> y.
struct ConvFwdOihw {
    spec: ConvSpec,
    k: usize,
    /// The kernel as `[K, K, Cin, Cout]`, packed by the forward pass for the backward pass.
    packed: Mutex<Option<Arc<Vec<f32>>>>,
}

impl CustomOp3 for ConvFwdOihw {
    fn name(&self) -> &'static str {
        "blimp-conv2d-nhwc-oihw"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, "conv2d x")?;
        let v = View::of(l1)?;
        let w = contiguous(s2, l2, "conv2d w")?;
        let bias = contiguous(s3, l3, "conv2d b")?;
        let (cout, cin) = (l2.dims()[0], l2.dims()[1]);
        let g = conv2d_geom(l1.dims(), self.k, self.spec)?;
        let packed = pack_oihw(w, cout, cin, self.k * self.k);
        let out = conv_forward(x, v, &g, self.spec.relu_input, &packed, bias);
        *self.packed.lock().unwrap_or_else(|e| e.into_inner()) = Some(Arc::new(packed));
        Ok((CpuStorage::F32(out), Shape::from((g.b, g.ho, g.wo, cout))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let Some(packed) = self
            .packed
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
        else {
            bail!("conv2d_nhwc_oihw: backward pass without a forward pass");
        };
        let (b, h, wd, cin) = x.dims4()?;
        let cout = w.dim(0)?;
        let need_gx = x.track_op();
        let flat = x.apply_op3_no_bwd(
            w,
            &grad.contiguous()?,
            &ConvBwdOihw {
                bwd: ConvBwd {
                    k: self.k,
                    stride: self.spec.stride,
                    pad: self.spec.pad,
                    relu_input: self.spec.relu_input,
                    need_gx,
                },
                packed,
            },
        )?;
        let nx = if need_gx { b * h * wd * cin } else { 0 };
        let nw = self.k * self.k * cin * cout;
        let gx = if need_gx {
            Some(flat.narrow(0, 0, nx)?.reshape((b, h, wd, cin))?)
        } else {
            None
        };
        let gw = flat
            .narrow(0, nx, nw)?
            .reshape((cout, cin, self.k, self.k))?;
        let gb = flat.narrow(0, nx + nw, cout)?;
        Ok((gx, Some(gw), Some(gb)))
    }
}

/// Backward op: (x, w, g) -> flat `[gx (if need_gx) | gw ([Cout,Cin,K,K]) | gb]`.
struct ConvBwdOihw {
    bwd: ConvBwd,
    packed: Arc<Vec<f32>>,
}

impl CustomOp3 for ConvBwdOihw {
    fn name(&self) -> &'static str {
        "blimp-conv2d-nhwc-oihw-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        _s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, "conv2d x")?;
        let v = View::of(l1)?;
        let gy = contiguous(s3, l3, "conv2d grad")?;
        let (cout, cin) = (l2.dims()[0], l2.dims()[1]);
        let k = self.bwd.k;
        let g = geom(l1.dims(), k, self.bwd.stride, self.bwd.pad);
        if l3.dims() != [g.b, g.ho, g.wo, cout] {
            bail!("conv2d backward: grad {:?} does not fit {:?}", l3.dims(), g);
        }
        let mut out = self.bwd.run(x, v, &self.packed, gy, &g, cout);
        let nx = if self.bwd.need_gx {
            g.b * g.h * g.w * cin
        } else {
            0
        };
        let gw = &mut out[nx..nx + k * k * cin * cout];
        let packed_gw = gw.to_vec();
        unpack_to_oihw(&packed_gw, cout, cin, k * k, gw);
        let n = out.len();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_and_unpack_are_the_permutation_and_its_inverse() {
        for (cout, cin, kk) in [(3, 5, 9), (17, 33, 9), (40, 16, 1), (1, 1, 25)] {
            let w: Vec<f32> = (0..cout * cin * kk).map(|i| i as f32).collect();
            let p = pack_oihw(&w, cout, cin, kk);
            for co in 0..cout {
                for ci in 0..cin {
                    for t in 0..kk {
                        assert_eq!(p[(t * cin + ci) * cout + co], w[(co * cin + ci) * kk + t]);
                    }
                }
            }
            let mut back = vec![0f32; w.len()];
            unpack_to_oihw(&p, cout, cin, kk, &mut back);
            assert_eq!(back, w, "{cout}x{cin}x{kk}");
        }
    }
}
