//! Host sides of CLIP's kernels (`glsl/clip/`), recorded into a caller's submission.

use std::sync::Arc;

use crate::clip::weights;
use crate::error::{Error, Result};
use crate::gpu::kernels::{
    self, add_bias, layer_norm_bwd, layer_norm_fwd, matmul_tiled, quick_gelu_bwd, quick_gelu_fwd,
    softmax_bwd, softmax_fwd,
};
use crate::gpu::ops::MatmulTiled;
use crate::gpu::{Binding, Buffer, Context, Pipeline, Recorder};
use crate::vgg::ops::{elementwise, need};

/// Layer norm, forward and input gradient: one workgroup per row.
pub struct LayerNorm {
    fwd: Pipeline,
    bwd: Pipeline,
}

impl LayerNorm {
    /// Builds the forward and backward pipelines.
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
        rec.run(
            &self.fwd,
            b,
            &push,
            [groups(rec, "layer norm", rows)?, 1, 1],
        )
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
        rec.run(
            &self.bwd,
            b,
            &push,
            [groups(rec, "layer norm", rows)?, 1, 1],
        )
    }
}

/// CLIP's activation, forward and input gradient, elementwise.
pub struct QuickGelu {
    fwd: Pipeline,
    bwd: Pipeline,
}

impl QuickGelu {
    /// Builds the forward and backward pipelines.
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

/// A linear layer's weights on the GPU as torch stores them, `weight` `[outputs, inputs]` and
/// `bias` `[outputs]`: windows of whatever buffer holds the model.
#[derive(Clone, Copy)]
pub struct LinearView<'a> {
    /// `[outputs, inputs]` f32 words, row-major: row o holds output o's weights.
    pub weight: Binding<'a>,
    /// `[outputs]` f32 words.
    pub bias: Binding<'a>,
    /// Features in an input row (the width of x and of dx).
    pub inputs: usize,
    /// Features in an output row (the width of y and of dy).
    pub outputs: usize,
}

/// A linear layer's weights uploaded, a buffer a tensor.
pub struct LinearBuffers {
    weight: Buffer,
    bias: Buffer,
    inputs: usize,
    outputs: usize,
}

impl LinearBuffers {
    /// Uploads a host-side layer into two new buffers, named `"{name} weight"` and
    /// `"{name} bias"`.
    pub fn upload(ctx: &Arc<Context>, name: &str, l: &weights::Linear) -> Result<Self> {
        Ok(LinearBuffers {
            weight: ctx.buffer_from(&format!("{name} weight"), &l.weight)?,
            bias: ctx.buffer_from(&format!("{name} bias"), &l.bias)?,
            inputs: l.inputs,
            outputs: l.outputs,
        })
    }

    /// Borrows the buffers as the [`LinearView`] that [`Linear`] records with.
    pub fn view(&self) -> LinearView<'_> {
        LinearView {
            weight: self.weight.bind(),
            bias: self.bias.bind(),
            inputs: self.inputs,
            outputs: self.outputs,
        }
    }
}

/// y = x Wᵀ + b over rows, and its input gradient dx = dy W: the tiled matmul and a bias add.
pub struct Linear {
    /// x Wᵀ, W as stored; also attention's Q Kᵀ.
    pub(crate) nt: MatmulTiled,
    /// dy W; also attention's P V.
    pub(crate) nn: MatmulTiled,
    bias: Pipeline,
}

impl Linear {
    /// Builds the two tiled matmuls (x Wᵀ and dy W) and the bias add.
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Ok(Linear {
            nt: MatmulTiled::new(ctx, false, true)?,
            nn: MatmulTiled::new(ctx, false, false)?,
            bias: Pipeline::compute(ctx, &kernels::ADD_BIAS, &[])?,
        })
    }

    /// Records y = x Wᵀ + b for `rows` rows of x.
    pub fn forward(
        &self,
        rec: &mut Recorder<'_>,
        l: &LinearView<'_>,
        x: Binding<'_>,
        y: Binding<'_>,
        rows: usize,
    ) -> Result<()> {
        need("linear weight", l.weight, 4 * (l.inputs * l.outputs) as u64)?;
        need("linear bias", l.bias, 4 * l.outputs as u64)?;
        let b = operands(x, l.weight, y);
        self.nt.run(rec, &b, &product(rows, l.outputs, l.inputs))?;
        let n = rows * l.outputs;
        let push = add_bias::Push {
            n: n as u32,
            width: l.outputs as u32,
        };
        let b = add_bias::Bindings { bias: l.bias, y };
        elementwise(rec, &self.bias, &b, &push, n)
    }

    /// Records dx = dy W for `rows` rows of dy (the weights are frozen: no weight gradient).
    pub fn backward(
        &self,
        rec: &mut Recorder<'_>,
        l: &LinearView<'_>,
        dy: Binding<'_>,
        dx: Binding<'_>,
        rows: usize,
    ) -> Result<()> {
        let b = operands(dy, l.weight, dx);
        self.nn.run(rec, &b, &product(rows, l.inputs, l.outputs))
    }
}

/// The push block of `C[m,n] = A[m,k]·B[k,n]` (operands transposed as the pipeline says).
pub fn product(m: usize, n: usize, k: usize) -> matmul_tiled::Push {
    matmul_tiled::Push {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        accumulate: 0,
    }
}

/// Three bindings as a product's A, B and C.
pub(crate) fn operands<'a>(
    a: Binding<'a>,
    b: Binding<'a>,
    c: Binding<'a>,
) -> matmul_tiled::Bindings<'a> {
    matmul_tiled::Bindings { a, b, c }
}

/// Attention's softmax over rows, `scale` folded in and optionally causal, forward and input
/// gradient: one workgroup per row.
pub struct Softmax {
    fwd: Pipeline,
    bwd: Pipeline,
}

impl Softmax {
    /// Builds the forward and backward pipelines.
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Ok(Softmax {
            fwd: Pipeline::compute(ctx, &kernels::SOFTMAX_FWD, &[])?,
            bwd: Pipeline::compute(ctx, &kernels::SOFTMAX_BWD, &[])?,
        })
    }

    /// Records y = softmax(scale·x) over each of `push.rows` rows of `push.width`; with
    /// `push.causal`, row r sees columns 0..=r mod width (see `cpu::softmax::seen`).
    pub fn forward(
        &self,
        rec: &mut Recorder<'_>,
        b: &softmax_fwd::Bindings<'_>,
        push: &softmax_fwd::Push,
    ) -> Result<()> {
        let bytes = 4 * push.rows as u64 * push.width as u64;
        need("softmax x", b.x, bytes)?;
        need("softmax y", b.y, bytes)?;
        let rows = softmax_rows(rec, push.rows, push.width)?;
        rec.run(&self.fwd, b, push, [rows, 1, 1])
    }

    /// Records dx from dy through the forward's output y.
    pub fn backward(
        &self,
        rec: &mut Recorder<'_>,
        b: &softmax_bwd::Bindings<'_>,
        push: &softmax_bwd::Push,
    ) -> Result<()> {
        let bytes = 4 * push.rows as u64 * push.width as u64;
        for (what, binding) in [("y", b.y), ("dy", b.dy), ("dx", b.dx)] {
            need(&format!("softmax {what}"), binding, bytes)?;
        }
        let rows = softmax_rows(rec, push.rows, push.width)?;
        rec.run(&self.bwd, b, push, [rows, 1, 1])
    }
}

/// The softmax's workgroups, one a row; rows of no columns have no softmax.
fn softmax_rows(rec: &Recorder<'_>, rows: u32, width: u32) -> Result<u32> {
    if width == 0 {
        return Err(Error::InvalidInput(format!(
            "softmax of {rows} rows of width 0: a row needs at least one column"
        )));
    }
    groups(rec, "softmax", rows as usize)
}

/// One workgroup per row, within the device's limit (65,535 at least; CLIP has at most a few
/// thousand rows a batch).
fn groups(rec: &Recorder<'_>, what: &str, rows: usize) -> Result<u32> {
    let limit = rec.context().info().max_workgroup_count[0] as usize;
    if rows == 0 || rows > limit {
        return Err(Error::InvalidInput(format!(
            "{what} of {rows} rows: one workgroup a row, and the device allows 1 to {limit}"
        )));
    }
    Ok(rows as u32)
}
