//! Host sides of the loss kernels in `glsl/loss/`. A masked form is the same shader with its
//! `MASKED` specialization constant set; unmasked, a one-float placeholder that it never reads
//! fills the weight binding. Each binding covers exactly what the kernel touches, so that the
//! recorder's range check names a buffer that is too small.

use std::sync::Arc;

use crate::error::Result;
use crate::gpu::kernel::KernelInfo;
use crate::gpu::ops::ReduceMoments;
use crate::gpu::{kernels, Binding, Buffer, BufferDesc, Context, Pipeline, Recorder, Spec};
use crate::vgg::ops::elementwise_groups;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ContentPush {
    n: u32,
    positions: u32,
    scale: f32,
    accumulate: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct StylePush {
    channels: u32,
    pixels: u32,
    scale: f32,
    eps: f32,
    accumulate: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GramPush {
    n: u32,
    inv_sum_w: f32,
    scale: f32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MaskPush {
    n: u32,
    positions: u32,
}

/// A shader built [unmasked, masked].
fn masked(ctx: &Arc<Context>, info: &'static KernelInfo) -> Result<[Pipeline; 2]> {
    let make = |masked| Pipeline::compute(ctx, info, &[Spec::bool("MASKED", masked)]);
    Ok([make(false)?, make(true)?])
}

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

    /// The binding of `weight` over `len` positions, or the placeholder without one.
    fn weight<'a>(&'a self, weight: Option<&'a Buffer>, len: u32) -> Binding<'a> {
        weight.map_or(self.no_mask.bind(), |w| w.bind_range(0, len as u64 * 4))
    }

    /// `grad` (+)= scale·w[p]·(feat − target) and `sq` = (feat − target)² over [channels][positions]
    /// features, with one weight per position (1 without `weight`).
    #[allow(clippy::too_many_arguments)]
    pub fn content_mse(
        &self,
        rec: &mut Recorder<'_>,
        feat: &Buffer,
        target: &Buffer,
        weight: Option<&Buffer>,
        grad: &Buffer,
        sq: &Buffer,
        channels: u32,
        positions: u32,
        scale: f32,
        accumulate: bool,
    ) -> Result<()> {
        let n = channels * positions;
        let bytes = n as u64 * 4;
        rec.dispatch(
            &self.content_mse[weight.is_some() as usize],
            &[
                feat.bind_range(0, bytes),
                target.bind_range(0, bytes),
                self.weight(weight, positions),
                grad.bind_range(0, bytes),
                sq.bind_range(0, bytes),
            ],
            &ContentPush {
                n,
                positions,
                scale,
                accumulate: accumulate as u32,
            },
            [elementwise_groups(rec.context(), n as usize), 1, 1],
        )
    }

    /// `grad` (+)= d/dF of scale/2 · Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)² for [channels][pixels]
    /// features under per-pixel weights (1 without `weight`), given their (Σw, mean, M2)
    /// `moments` from [`Self::moments`] and the [C][mean, std] `target`.
    #[allow(clippy::too_many_arguments)]
    pub fn style_meanstd_bwd(
        &self,
        rec: &mut Recorder<'_>,
        feat: &Buffer,
        weight: Option<&Buffer>,
        moments: &Buffer,
        target: &Buffer,
        grad: &Buffer,
        channels: u32,
        pixels: u32,
        scale: f32,
        accumulate: bool,
    ) -> Result<()> {
        let n = channels * pixels;
        let bytes = n as u64 * 4;
        rec.dispatch(
            &self.style_meanstd_bwd[weight.is_some() as usize],
            &[
                feat.bind_range(0, bytes),
                self.weight(weight, pixels),
                moments.bind_range(0, channels as u64 * 12),
                target.bind_range(0, channels as u64 * 8),
                grad.bind_range(0, bytes),
            ],
            &StylePush {
                channels,
                pixels,
                scale,
                eps: super::STD_EPS,
                accumulate: accumulate as u32,
            },
            [elementwise_groups(rec.context(), n as usize), 1, 1],
        )
    }

    /// `diff` = scale·(raw·inv_sum_w − target), `sq` = (raw·inv_sum_w − target)² over `n`.
    #[allow(clippy::too_many_arguments)]
    pub fn gram_diff(
        &self,
        rec: &mut Recorder<'_>,
        raw: &Buffer,
        target: &Buffer,
        diff: &Buffer,
        sq: &Buffer,
        n: u32,
        inv_sum_w: f32,
        scale: f32,
    ) -> Result<()> {
        let bytes = n as u64 * 4;
        rec.dispatch(
            &self.gram_diff,
            &[
                raw.bind_range(0, bytes),
                target.bind_range(0, bytes),
                diff.bind_range(0, bytes),
                sq.bind_range(0, bytes),
            ],
            &GramPush {
                n,
                inv_sum_w,
                scale,
            },
            [elementwise_groups(rec.context(), n as usize), 1, 1],
        )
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
        rec.dispatch(
            &self.masked_moments,
            &[
                src.bind_range(0, rows as u64 * n as u64 * 4),
                weight.bind_range(0, n as u64 * 4),
                dst.bind(),
            ],
            &n,
            [rows, 1, 1],
        )?;
        Ok(dst)
    }

    /// `out` = `feat`·w[p] over [channels][positions] features.
    pub fn mask_features(
        &self,
        rec: &mut Recorder<'_>,
        feat: &Buffer,
        weight: &Buffer,
        out: &Buffer,
        channels: u32,
        positions: u32,
    ) -> Result<()> {
        let n = channels * positions;
        let bytes = n as u64 * 4;
        rec.dispatch(
            &self.mask_features,
            &[
                feat.bind_range(0, bytes),
                weight.bind_range(0, positions as u64 * 4),
                out.bind_range(0, bytes),
            ],
            &MaskPush { n, positions },
            [elementwise_groups(rec.context(), n as usize), 1, 1],
        )
    }
}
