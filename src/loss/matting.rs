//! The photorealism term L_pht (paper §3.3, after Luan et al. 2017): the matting Laplacian L of
//! the content view c (Levin et al. 2008, 3×3 windows, ε = 1e-7) applied to each channel of the
//! stylized view z, `weight · Σ_ch z_chᵀ L z_ch`, with gradient `2·weight·L z_ch`. L is never
//! formed: each window's mean of c and the whitening M (MᵀM = (Σ + ε/9·I)⁻¹, from a Cholesky
//! factor, stable in f32 where an explicit inverse of a flat or two-coloured window is not) are
//! computed once per content view ([`MattingLoss::stats`]) and every evaluation applies L from
//! them.
//!
//! L is zero on every image that is, in each window, an affine function of c's colours (a
//! constant, c itself, any per-channel gain and offset), so the term lets a restyle recolour
//! freely and charges only for structure that c does not have: new edges, blur across c's edges.
//! Every window's block of L has eigenvalues in [0, 1], so the term is at most 9·3 per pixel
//! times the squared range of z. It is a sum over pixels, not a mean: its scale grows with the
//! view's area, like the paper's.

use std::sync::Arc;

pub use crate::cpu::matting::LzWrite;
use crate::error::{Error, Result};
use crate::gpu::kernels::{self, matting_lz, matting_stats};
use crate::gpu::ops::{Moments, ReduceMoments};
use crate::gpu::{Buffer, BufferDesc, Context, Pipeline, Recorder};
use crate::vgg::ops::elementwise;

/// Levin et al.'s regulariser, added to each window's covariance as ε/9.
pub const MATTING_EPS: f32 = 1e-7;

/// A content view and its per-window statistics, on the device.
pub struct MattingStats {
    content: Buffer,
    stats: Buffer,
}

/// The term (weight applied) and its gradient, interleaved H×W×3 like z.
#[derive(Clone, Debug)]
pub struct MattingValue {
    /// `weight · Σ_ch z_chᵀ L z_ch`, summed over the pixels (not a mean).
    pub loss: f32,
    /// dL_pht/dz, `2·weight·L z_ch`, interleaved H×W×3 f32 like z.
    pub grad: Vec<f32>,
}

/// `weight · Σ_ch z_chᵀ L z_ch` for views of one size.
pub struct MattingLoss {
    ctx: Arc<Context>,
    stats: Pipeline,
    lz: Pipeline,
    moments: ReduceMoments,
    weight: f32,
    width: u32,
    height: u32,
    z: Buffer,
    grad: Buffer,
    terms: Buffer,
}

impl MattingLoss {
    /// The term for `width`×`height` views, weighed by `weight` (λ_pht; the paper's 1e-3); errors
    /// on an empty view or a weight that is not finite.
    pub fn new(ctx: &Arc<Context>, width: u32, height: u32, weight: f32) -> Result<Self> {
        if width == 0 || height == 0 || !weight.is_finite() {
            return Err(Error::InvalidInput(format!(
                "the matting term needs a non-empty view and a finite weight; got {width}x{height}, weight {weight}"
            )));
        }
        let bytes = width as u64 * height as u64 * 12;
        let make = |name| Buffer::new(ctx, name, BufferDesc::storage(bytes));
        Ok(MattingLoss {
            ctx: ctx.clone(),
            stats: Pipeline::compute(ctx, &kernels::MATTING_STATS, &[])?,
            lz: Pipeline::compute(ctx, &kernels::MATTING_LZ, &[])?,
            moments: ReduceMoments::new(ctx)?,
            weight,
            width,
            height,
            z: make("matting z")?,
            grad: make("matting grad")?,
            terms: make("matting terms")?,
        })
    }

    /// λ_pht, the weight the term is multiplied by.
    pub fn weight(&self) -> f32 {
        self.weight
    }

    fn check_rgb(&self, what: &str, rgb: &[f32]) -> Result<()> {
        super::check_rgb(what, rgb, self.width, self.height)
    }

    /// Uploads a content view (RGB f32 0-1, interleaved H×W×3) and computes its window statistics.
    pub fn stats(&self, content: &[f32]) -> Result<MattingStats> {
        self.check_rgb("the matting term's content view", content)?;
        let content = self.ctx.buffer_from("matting content", content)?;
        let pixels = self.width as u64 * self.height as u64;
        let stats = Buffer::new(&self.ctx, "matting stats", BufferDesc::storage(pixels * 36))?;
        self.ctx
            .submit(|rec| self.record_stats(rec, &content, &stats))?;
        Ok(MattingStats { content, stats })
    }

    /// Records `matting_stats.comp`: `stats` (\[H\]\[W\]\[9\]) of the interleaved RGB `content`.
    pub fn record_stats(
        &self,
        rec: &mut Recorder<'_>,
        content: &Buffer,
        stats: &Buffer,
    ) -> Result<()> {
        let pixels = self.width * self.height;
        elementwise(
            rec,
            &self.stats,
            &matting_stats::Bindings {
                content: content.bind_range(0, pixels as u64 * 12),
                stats: stats.bind_range(0, pixels as u64 * 36),
            },
            &matting_stats::Push {
                width: self.width,
                height: self.height,
                eps: MATTING_EPS,
            },
            pixels as usize,
        )
    }

    /// Records `matting_lz.comp`: `grad` (+)= scale·(L z) and `terms` = z·(L z), all
    /// interleaved H×W×3, with L from `content` and its `stats`.
    pub fn record_lz(
        &self,
        rec: &mut Recorder<'_>,
        (content, stats, z): (&Buffer, &Buffer, &Buffer),
        (grad, terms): (&Buffer, &Buffer),
        LzWrite { scale, accumulate }: LzWrite,
    ) -> Result<()> {
        let pixels = self.width * self.height;
        let rgb = pixels as u64 * 12;
        elementwise(
            rec,
            &self.lz,
            &matting_lz::Bindings {
                content: content.bind_range(0, rgb),
                stats: stats.bind_range(0, pixels as u64 * 36),
                z: z.bind_range(0, rgb),
                grad: grad.bind_range(0, rgb),
                terms: terms.bind_range(0, rgb),
            },
            &matting_lz::Push {
                width: self.width,
                height: self.height,
                scale,
                accumulate: accumulate as u32,
            },
            pixels as usize,
        )
    }

    /// The term of `z` (RGB f32, interleaved H×W×3) against the content view of `stats`, and
    /// its gradient.
    pub fn eval(&self, z: &[f32], stats: &MattingStats) -> Result<MattingValue> {
        self.check_rgb("the matting term's stylized view", z)?;
        let n = z.len();
        if stats.content.size() < n as u64 * 4 || stats.stats.size() < n as u64 * 12 {
            return Err(Error::InvalidInput(format!(
                "matting statistics are for a smaller view than {}x{}",
                self.width, self.height
            )));
        }
        self.ctx.upload(&self.z, 0, z)?;
        let scale = 2.0 * self.weight;
        let sums = self.ctx.submit(|rec| {
            let write = LzWrite {
                scale,
                accumulate: false,
            };
            let inputs = (&stats.content, &stats.stats, &self.z);
            self.record_lz(rec, inputs, (&self.grad, &self.terms), write)?;
            self.moments.record(rec, &self.terms, 0, 1, n as u32)
        })?;
        let sum = Moments::from_partials(&self.ctx.readback(&sums, 0, 3)?)[0].sum();
        Ok(MattingValue {
            loss: (self.weight as f64 * sum) as f32,
            grad: self.ctx.readback(&self.grad, 0, n)?,
        })
    }
}
