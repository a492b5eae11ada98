//! Host sides of CLIP's kernels (`glsl/clip/`), recorded into a caller's submission.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernels::{self, layer_norm_bwd, layer_norm_fwd, quick_gelu_bwd, quick_gelu_fwd};
use crate::gpu::{Context, Pipeline, Recorder};
use crate::vgg::ops::{elementwise, need};

/// Layer norm, forward and input gradient: one workgroup per row.
pub struct LayerNorm {
    fwd: Pipeline,
    bwd: Pipeline,
}

impl LayerNorm {
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Ok(LayerNorm {
            fwd: Pipeline::compute(ctx, &kernels::LAYER_NORM_FWD, &[])?,
            bwd: Pipeline::compute(ctx, &kernels::LAYER_NORM_BWD, &[])?,
        })
    }

    /// Records y = layer_norm(x) over `rows` rows of `width`, and each row's (mean, inv).
    pub fn forward(
        &self,
        rec: &mut Recorder<'_>,
        b: &layer_norm_fwd::Bindings<'_>,
        rows: usize,
        width: usize,
        eps: f32,
    ) -> Result<()> {
        let (bytes, row) = (4 * (rows * width) as u64, 4 * width as u64);
        need("layer norm x", b.x, bytes)?;
        need("layer norm y", b.y, bytes)?;
        need("layer norm weight", b.weight, row)?;
        need("layer norm bias", b.bias, row)?;
        need("layer norm stats", b.stats, 8 * rows as u64)?;
        let push = layer_norm_fwd::Push {
            rows: rows as u32,
            width: width as u32,
            eps,
        };
        rec.run(&self.fwd, b, &push, [groups(rec, rows)?, 1, 1])
    }

    /// Records dx from dy through the forward's x and stats.
    pub fn backward(
        &self,
        rec: &mut Recorder<'_>,
        b: &layer_norm_bwd::Bindings<'_>,
        rows: usize,
        width: usize,
    ) -> Result<()> {
        let bytes = 4 * (rows * width) as u64;
        need("layer norm x", b.x, bytes)?;
        need("layer norm dy", b.dy, bytes)?;
        need("layer norm dx", b.dx, bytes)?;
        need("layer norm weight", b.weight, 4 * width as u64)?;
        need("layer norm stats", b.stats, 8 * rows as u64)?;
        let push = layer_norm_bwd::Push {
            rows: rows as u32,
            width: width as u32,
        };
        rec.run(&self.bwd, b, &push, [groups(rec, rows)?, 1, 1])
    }
}

/// CLIP's activation, forward and input gradient, elementwise.
pub struct QuickGelu {
    fwd: Pipeline,
    bwd: Pipeline,
}

impl QuickGelu {
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Ok(QuickGelu {
            fwd: Pipeline::compute(ctx, &kernels::QUICK_GELU_FWD, &[])?,
            bwd: Pipeline::compute(ctx, &kernels::QUICK_GELU_BWD, &[])?,
        })
    }

    /// Records y = quick_gelu(x) over `n` values.
    pub fn forward(
        &self,
        rec: &mut Recorder<'_>,
        b: &quick_gelu_fwd::Bindings<'_>,
        n: usize,
    ) -> Result<()> {
        need("quick_gelu x", b.x, 4 * n as u64)?;
        need("quick_gelu y", b.y, 4 * n as u64)?;
        elementwise(rec, &self.fwd, b, &quick_gelu_fwd::Push { n: n as u32 }, n)
    }

    /// Records dx from dy at the forward's input x.
    pub fn backward(
        &self,
        rec: &mut Recorder<'_>,
        b: &quick_gelu_bwd::Bindings<'_>,
        n: usize,
    ) -> Result<()> {
        for (what, binding) in [("x", b.x), ("dy", b.dy), ("dx", b.dx)] {
            need(&format!("quick_gelu {what}"), binding, 4 * n as u64)?;
        }
        elementwise(rec, &self.bwd, b, &quick_gelu_bwd::Push { n: n as u32 }, n)
    }
}

/// One workgroup per row, within the device's limit (65,535 at least; CLIP has at most a few
/// thousand rows a batch).
fn groups(rec: &Recorder<'_>, rows: usize) -> Result<u32> {
    let limit = rec.context().info().max_workgroup_count[0] as usize;
    if rows == 0 || rows > limit {
        return Err(Error::InvalidInput(format!(
            "layer norm of {rows} rows: one workgroup a row, and the device allows 1 to {limit}"
        )));
    }
    Ok(rows as u32)
}
