//! Host sides of the loss kernels in `glsl/loss/`. A masked form is the same shader with its
//! `MASKED` specialization constant set; unmasked, a one-float placeholder that it never reads
//! fills the weight binding ([`LossKernels::weight`]). Each dispatch checks that its bindings
//! cover what the kernel touches, and names a binding that is too small.

use std::sync::Arc;

use crate::error::Result;
use crate::gpu::kernel::KernelInfo;
use crate::gpu::kernels::{
    self, content_mse, gram_diff, mask_features, masked_moments, style_meanstd_bwd,
};
use crate::gpu::ops::ReduceMoments;
use crate::gpu::{Binding, Buffer, BufferDesc, Context, Pipeline, Recorder, Spec};
use crate::vgg::ops::{elementwise, need};

/// A shader built [unmasked, masked].
fn masked(ctx: &Arc<Context>, info: &'static KernelInfo) -> Result<[Pipeline; 2]> {
    let make = |masked| Pipeline::compute(ctx, info, &[Spec::bool("MASKED", masked)]);
    Ok([make(false)?, make(true)?])
}

/// The loss shaders of `glsl/loss/`, built once per context (each masked one in both forms),
/// with the one-float placeholder that stands in for an absent weight binding.
pub struct LossKernels {
    content_mse: [Pipeline; 2],
    style_meanstd_bwd: [Pipeline; 2],
    gram_diff: Pipeline,
    masked_moments: Pipeline,
    mask_features: Pipeline,
    moments: ReduceMoments,
    no_mask: Buffer,
}

impl LossKernels {
    /// Builds every loss pipeline on `ctx`.
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Ok(LossKernels {
            content_mse: masked(ctx, &kernels::CONTENT_MSE)?,
            style_meanstd_bwd: masked(ctx, &kernels::STYLE_MEANSTD_BWD)?,
            gram_diff: Pipeline::compute(ctx, &kernels::GRAM_DIFF, &[])?,
            masked_moments: Pipeline::compute(ctx, &kernels::MASKED_MOMENTS, &[])?,
            mask_features: Pipeline::compute(ctx, &kernels::MASK_FEATURES, &[])?,
            moments: ReduceMoments::new(ctx)?,
            no_mask: ctx.buffer_from("no mask", &[1.0f32])?,
        })
    }

    /// The binding of `weight` over `len` positions for a kernel with a `MASKED` form, or the
    /// placeholder without one.
    pub fn weight<'a>(&'a self, weight: Option<&'a Buffer>, len: u32) -> Binding<'a> {
        weight.map_or(self.no_mask.bind(), |w| w.bind_range(0, len as u64 * 4))
    }

    /// `grad` (+)= scale·w\[p\]·(feat − target) and `sq` = (feat − target)² over
    /// \[n / positions\]\[positions\] features, with one weight per position when `masked` (1
    /// otherwise: bind [`Self::weight`] of `None`).
    pub fn content_mse(
        &self,
        rec: &mut Recorder<'_>,
        b: &content_mse::Bindings<'_>,
        push: &content_mse::Push,
        masked: bool,
    ) -> Result<()> {
        let bytes = push.n as u64 * 4;
        need("content features", b.feat, bytes)?;
        need("content target", b.target, bytes)?;
        if masked {
            need("content weight", b.weight, push.positions as u64 * 4)?;
        }
        need("content gradient", b.grad, bytes)?;
        need("content squares", b.sq, bytes)?;
        elementwise(
            rec,
            &self.content_mse[masked as usize],
            b,
            push,
            push.n as usize,
        )
    }

    /// `grad` (+)= d/dF of scale/2 · Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)² for \[channels\]\[pixels\]
    /// features under per-pixel weights when `masked` (1 otherwise: bind [`Self::weight`] of
    /// `None`), given their (Σw, mean, M2) `moments` from [`Self::moments`] and the
    /// \[C\]\[mean, std\] `target`.
    pub fn style_meanstd_bwd(
        &self,
        rec: &mut Recorder<'_>,
        b: &style_meanstd_bwd::Bindings<'_>,
        push: &style_meanstd_bwd::Push,
        masked: bool,
    ) -> Result<()> {
        let (channels, pixels) = (push.channels as u64, push.pixels as u64);
        let bytes = channels * pixels * 4;
        need("style features", b.feat, bytes)?;
        if masked {
            need("style weight", b.weight, pixels * 4)?;
        }
        need("style moments", b.moments, channels * 12)?;
        need("style target", b.target, channels * 8)?;
        need("style gradient", b.grad, bytes)?;
        let n = (channels * pixels) as usize;
        elementwise(rec, &self.style_meanstd_bwd[masked as usize], b, push, n)
    }

    /// `diff` = scale·(gram·inv_sum_w − target), `sq` = (gram·inv_sum_w − target)² over `n`.
    pub fn gram_diff(
        &self,
        rec: &mut Recorder<'_>,
        b: &gram_diff::Bindings<'_>,
        push: &gram_diff::Push,
    ) -> Result<()> {
        let bytes = push.n as u64 * 4;
        need("raw Gram matrix", b.gram, bytes)?;
        need("Gram target", b.target, bytes)?;
        need("Gram difference", b.diff, bytes)?;
        need("Gram squares", b.sq, bytes)?;
        elementwise(rec, &self.gram_diff, b, push, push.n as usize)
    }

    /// Records the moments of each of `rows` rows of `n` floats of `src`, with the weight
    /// `weight[i]` for column i (1 without `weight`: then `reduce_moments`, which also serves
    /// rows longer than one workgroup should take). Returns a buffer of `rows` (Σw, mean, M2)
    /// triplets; a row whose weights are all zero gives (0, 0, 0).
    pub fn moments(
        &self,
        rec: &mut Recorder<'_>,
        src: &Buffer,
        weight: Option<&Buffer>,
        rows: u32,
        n: u32,
    ) -> Result<Buffer> {
        let Some(weight) = weight else {
            return self.moments.record(rec, src, 0, rows, n);
        };
        let bytes = BufferDesc::storage(rows as u64 * 12);
        let dst = Buffer::new(rec.context(), "masked moments", bytes)?;
        rec.run(
            &self.masked_moments,
            &masked_moments::Bindings {
                src: src.bind_range(0, rows as u64 * n as u64 * 4),
                weight: weight.bind_range(0, n as u64 * 4),
                dst: dst.bind(),
            },
            &masked_moments::Push { n },
            [rows, 1, 1],
        )?;
        Ok(dst)
    }

    /// `out` = `feat`·w\[p\] over \[n / positions\]\[positions\] features.
    pub fn mask_features(
        &self,
        rec: &mut Recorder<'_>,
        b: &mask_features::Bindings<'_>,
        push: &mask_features::Push,
    ) -> Result<()> {
        let bytes = push.n as u64 * 4;
        need("features to mask", b.feat, bytes)?;
        need("feature weight", b.weight, push.positions as u64 * 4)?;
        need("masked features", b.out, bytes)?;
        elementwise(rec, &self.mask_features, b, push, push.n as usize)
    }
}
