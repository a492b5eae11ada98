//! Host sides of the loss kernels in `glsl/loss/`.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{kernels, Buffer, BufferDesc, Context, Pipeline, Recorder};
use crate::vgg::ops::elementwise_groups;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ContentPush {
    n: u32,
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
    inv_pixels: f32,
    scale: f32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ContentMaskedPush {
    n: u32,
    positions: u32,
    scale: f32,
    accumulate: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MaskPush {
    n: u32,
    positions: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MomentsPush {
    n: u32,
}

pub struct LossKernels {
    content_mse: Pipeline,
    style_meanstd_bwd: Pipeline,
    gram_diff: Pipeline,
    content_mse_masked: Pipeline,
    style_meanstd_masked_bwd: Pipeline,
    masked_moments: Pipeline,
    mask_features: Pipeline,
}

fn covers(what: &str, buffer: &Buffer, bytes: u64) -> Result<()> {
    if buffer.size() < bytes {
        return Err(Error::InvalidInput(format!(
            "{what}: buffer {} holds {} bytes, needs {bytes}",
            buffer.name(),
            buffer.size()
        )));
    }
    Ok(())
}

impl LossKernels {
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Ok(LossKernels {
            content_mse: Pipeline::compute(ctx, &kernels::CONTENT_MSE, &[])?,
            style_meanstd_bwd: Pipeline::compute(ctx, &kernels::STYLE_MEANSTD_BWD, &[])?,
            gram_diff: Pipeline::compute(ctx, &kernels::GRAM_DIFF, &[])?,
            content_mse_masked: Pipeline::compute(ctx, &kernels::CONTENT_MSE_MASKED, &[])?,
            style_meanstd_masked_bwd: Pipeline::compute(
                ctx,
                &kernels::STYLE_MEANSTD_MASKED_BWD,
                &[],
            )?,
            masked_moments: Pipeline::compute(ctx, &kernels::MASKED_MOMENTS, &[])?,
            mask_features: Pipeline::compute(ctx, &kernels::MASK_FEATURES, &[])?,
        })
    }

    /// `grad` (+)= scale·(feat − target) and `sq` = (feat − target)² over `n` floats.
    #[allow(clippy::too_many_arguments)]
    pub fn content_mse(
        &self,
        rec: &mut Recorder<'_>,
        feat: &Buffer,
        target: &Buffer,
        grad: &Buffer,
        sq: &Buffer,
        n: usize,
        scale: f32,
        accumulate: bool,
    ) -> Result<()> {
        let bytes = n as u64 * 4;
        for (what, b) in [
            ("features", feat),
            ("target", target),
            ("gradient", grad),
            ("squares", sq),
        ] {
            covers(what, b, bytes)?;
        }
        rec.dispatch(
            &self.content_mse,
            &[
                feat.bind_range(0, bytes),
                target.bind_range(0, bytes),
                grad.bind_range(0, bytes),
                sq.bind_range(0, bytes),
            ],
            &ContentPush {
                n: n as u32,
                scale,
                accumulate: accumulate as u32,
            },
            [elementwise_groups(rec.context(), n), 1, 1],
        )
    }

    /// `grad` (+)= d/dF of scale/2 · Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)² for [channels][pixels]
    /// features, given their (count, mean, M2) `moments` and the [C][mean, std] `target`.
    #[allow(clippy::too_many_arguments)]
    pub fn style_meanstd_bwd(
        &self,
        rec: &mut Recorder<'_>,
        feat: &Buffer,
        moments: &Buffer,
        target: &Buffer,
        grad: &Buffer,
        channels: u32,
        pixels: u32,
        scale: f32,
        eps: f32,
        accumulate: bool,
    ) -> Result<()> {
        let n = channels as usize * pixels as usize;
        let bytes = n as u64 * 4;
        covers("features", feat, bytes)?;
        covers("gradient", grad, bytes)?;
        covers("moments", moments, channels as u64 * 12)?;
        covers("target", target, channels as u64 * 8)?;
        rec.dispatch(
            &self.style_meanstd_bwd,
            &[
                feat.bind_range(0, bytes),
                moments.bind_range(0, channels as u64 * 12),
                target.bind_range(0, channels as u64 * 8),
                grad.bind_range(0, bytes),
            ],
            &StylePush {
                channels,
                pixels,
                scale,
                eps,
                accumulate: accumulate as u32,
            },
            [elementwise_groups(rec.context(), n), 1, 1],
        )
    }

    /// `diff` = scale·(raw·inv_pixels − target), `sq` = (raw·inv_pixels − target)² over `n`.
    #[allow(clippy::too_many_arguments)]
    pub fn gram_diff(
        &self,
        rec: &mut Recorder<'_>,
        raw: &Buffer,
        target: &Buffer,
        diff: &Buffer,
        sq: &Buffer,
        n: usize,
        inv_pixels: f32,
        scale: f32,
    ) -> Result<()> {
        let bytes = n as u64 * 4;
        for (what, b) in [
            ("gram", raw),
            ("target", target),
            ("diff", diff),
            ("squares", sq),
        ] {
            covers(what, b, bytes)?;
        }
        rec.dispatch(
            &self.gram_diff,
            &[
                raw.bind_range(0, bytes),
                target.bind_range(0, bytes),
                diff.bind_range(0, bytes),
                sq.bind_range(0, bytes),
            ],
            &GramPush {
                n: n as u32,
                inv_pixels,
                scale,
            },
            [elementwise_groups(rec.context(), n), 1, 1],
        )
    }

    /// `grad` (+)= scale·w[p]·(feat − target) and `sq` = (feat − target)² over [channels][positions]
    /// features, with one weight per position.
    #[allow(clippy::too_many_arguments)]
    pub fn content_mse_masked(
        &self,
        rec: &mut Recorder<'_>,
        feat: &Buffer,
        target: &Buffer,
        weight: &Buffer,
        grad: &Buffer,
        sq: &Buffer,
        channels: u32,
        positions: u32,
        scale: f32,
        accumulate: bool,
    ) -> Result<()> {
        let n = channels as usize * positions as usize;
        let bytes = n as u64 * 4;
        for (what, b) in [
            ("features", feat),
            ("target", target),
            ("gradient", grad),
            ("squares", sq),
        ] {
            covers(what, b, bytes)?;
        }
        covers("weights", weight, positions as u64 * 4)?;
        rec.dispatch(
            &self.content_mse_masked,
            &[
                feat.bind_range(0, bytes),
                target.bind_range(0, bytes),
                weight.bind_range(0, positions as u64 * 4),
                grad.bind_range(0, bytes),
                sq.bind_range(0, bytes),
            ],
            &ContentMaskedPush {
                n: n as u32,
                positions,
                scale,
                accumulate: accumulate as u32,
            },
            [elementwise_groups(rec.context(), n), 1, 1],
        )
    }

    /// `grad` (+)= d/dF of scale/2 · Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)² for [channels][pixels]
    /// features under per-pixel weights, given their (Σw, mean, M2) `moments` from
    /// [`Self::masked_moments`] and the [C][mean, std] `target`.
    #[allow(clippy::too_many_arguments)]
    pub fn style_meanstd_masked_bwd(
        &self,
        rec: &mut Recorder<'_>,
        feat: &Buffer,
        weight: &Buffer,
        moments: &Buffer,
        target: &Buffer,
        grad: &Buffer,
        channels: u32,
        pixels: u32,
        scale: f32,
        eps: f32,
        accumulate: bool,
    ) -> Result<()> {
        let n = channels as usize * pixels as usize;
        let bytes = n as u64 * 4;
        covers("features", feat, bytes)?;
        covers("gradient", grad, bytes)?;
        covers("weights", weight, pixels as u64 * 4)?;
        covers("moments", moments, channels as u64 * 12)?;
        covers("target", target, channels as u64 * 8)?;
        rec.dispatch(
            &self.style_meanstd_masked_bwd,
            &[
                feat.bind_range(0, bytes),
                weight.bind_range(0, pixels as u64 * 4),
                moments.bind_range(0, channels as u64 * 12),
                target.bind_range(0, channels as u64 * 8),
                grad.bind_range(0, bytes),
            ],
            &StylePush {
                channels,
                pixels,
                scale,
                eps,
                accumulate: accumulate as u32,
            },
            [elementwise_groups(rec.context(), n), 1, 1],
        )
    }

    /// Records the weighted moments of each of `rows` rows of `n` floats of `src`, with the
    /// weight `weight[i]` for column i. Returns a buffer of `rows` (Σw, mean, M2) triplets; a row
    /// whose weights are all zero gives (0, 0, 0).
    pub fn masked_moments(
        &self,
        rec: &mut Recorder<'_>,
        src: &Buffer,
        weight: &Buffer,
        rows: u32,
        n: u32,
    ) -> Result<Buffer> {
        let max_rows = rec.context().info().max_workgroup_count[0];
        if rows == 0 || n == 0 || rows > max_rows {
            return Err(Error::InvalidInput(format!(
                "masked moments of {rows}x{n} floats: need 1..={max_rows} rows and n >= 1"
            )));
        }
        let bytes = rows as u64 * n as u64 * 4;
        covers("values", src, bytes)?;
        covers("weights", weight, n as u64 * 4)?;
        let dst = Buffer::new(
            rec.context(),
            "masked moments",
            BufferDesc::storage(rows as u64 * 12),
        )?;
        rec.dispatch(
            &self.masked_moments,
            &[
                src.bind_range(0, bytes),
                weight.bind_range(0, n as u64 * 4),
                dst.bind(),
            ],
            &MomentsPush { n },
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
        let n = channels as usize * positions as usize;
        let bytes = n as u64 * 4;
        covers("features", feat, bytes)?;
        covers("output", out, bytes)?;
        covers("weights", weight, positions as u64 * 4)?;
        rec.dispatch(
            &self.mask_features,
            &[
                feat.bind_range(0, bytes),
                weight.bind_range(0, positions as u64 * 4),
                out.bind_range(0, bytes),
            ],
            &MaskPush {
                n: n as u32,
                positions,
            },
            [elementwise_groups(rec.context(), n), 1, 1],
        )
    }
}
