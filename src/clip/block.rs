//! One pre-LN residual block of CLIP on the GPU, forward and input gradient:
//! `x += attn(ln_1(x)); x += proj(quick_gelu(fc(ln_2(x))))`, held to `cpu::clip::block`.

use std::sync::Arc;

use crate::clip::attention::{Attention, AttentionState, AttentionWeights};
use crate::clip::ops::{LayerNorm, Linear, LinearBuffers, LinearView, QuickGelu};
use crate::clip::weights::{Block, Norm};
use crate::cpu::clip::LN_EPS;
use crate::error::Result;
use crate::gpu::kernels::quick_gelu_fwd;
use crate::gpu::kernels::{self, add_bias, layer_norm_bwd, layer_norm_fwd, quick_gelu_bwd};
use crate::gpu::{Binding, Buffer, BufferDesc, Context, Pipeline, Recorder};
use crate::vgg::ops::{elementwise, need};

/// A layer norm's scale and shift on the GPU, each `[width]`.
#[derive(Clone, Copy)]
pub struct NormView<'a> {
    /// Per-feature scale γ, `[width]` f32.
    pub weight: Binding<'a>,
    /// Per-feature shift β, `[width]` f32.
    pub bias: Binding<'a>,
}

/// One block's weights on the GPU, as `clip::weights::Block` holds them.
#[derive(Clone, Copy)]
pub struct BlockWeights<'a> {
    /// Layer norm before the attention half.
    pub ln_1: NormView<'a>,
    /// The attention sublayer's Q/K/V and output projections.
    pub attn: AttentionWeights<'a>,
    /// Layer norm before the MLP half.
    pub ln_2: NormView<'a>,
    /// `[4·width, width]`.
    pub fc: LinearView<'a>,
    /// `[width, 4·width]`.
    pub proj: LinearView<'a>,
}

/// A layer norm's weights uploaded.
pub struct NormBuffers {
    weight: Buffer,
    bias: Buffer,
}

impl NormBuffers {
    /// Uploads a host-side layer norm into two new buffers, `"{name} weight"` and
    /// `"{name} bias"`.
    pub fn upload(ctx: &Arc<Context>, name: &str, n: &Norm) -> Result<Self> {
        Ok(NormBuffers {
            weight: ctx.buffer_from(&format!("{name} weight"), &n.weight)?,
            bias: ctx.buffer_from(&format!("{name} bias"), &n.bias)?,
        })
    }

    /// Borrows the buffers as a [`NormView`].
    pub fn view(&self) -> NormView<'_> {
        NormView {
            weight: self.weight.bind(),
            bias: self.bias.bind(),
        }
    }
}

/// A block's weights uploaded, a buffer a tensor.
pub struct BlockBuffers {
    ln_1: NormBuffers,
    in_proj: LinearBuffers,
    out_proj: LinearBuffers,
    ln_2: NormBuffers,
    fc: LinearBuffers,
    proj: LinearBuffers,
}

impl BlockBuffers {
    /// Uploads every tensor of a host-side [`Block`] into its own buffer.
    pub fn upload(ctx: &Arc<Context>, b: &Block) -> Result<Self> {
        Ok(BlockBuffers {
            ln_1: NormBuffers::upload(ctx, "ln_1", &b.ln_1)?,
            in_proj: LinearBuffers::upload(ctx, "in_proj", &b.in_proj)?,
            out_proj: LinearBuffers::upload(ctx, "out_proj", &b.out_proj)?,
            ln_2: NormBuffers::upload(ctx, "ln_2", &b.ln_2)?,
            fc: LinearBuffers::upload(ctx, "fc", &b.fc)?,
            proj: LinearBuffers::upload(ctx, "proj", &b.proj)?,
        })
    }

    /// Borrows the buffers as the [`BlockWeights`] that [`BlockKernels`] records with.
    pub fn view(&self) -> BlockWeights<'_> {
        BlockWeights {
            ln_1: self.ln_1.view(),
            attn: AttentionWeights {
                in_proj: self.in_proj.view(),
                out_proj: self.out_proj.view(),
            },
            ln_2: self.ln_2.view(),
            fc: self.fc.view(),
            proj: self.proj.view(),
        }
    }
}

/// The pipelines of a block, built once and shared by every block of both towers.
pub struct BlockKernels {
    pub(crate) norm: LayerNorm,
    attention: Attention,
    pub(crate) linear: Linear,
    gelu: QuickGelu,
    add: Pipeline,
}

/// One block's activations for its shape: what the forward leaves for the backward (the norms'
/// inputs and statistics, the attention's state, the MLP's pre-activation) and the backward's
/// scratch.
pub struct BlockState {
    tokens: usize,
    width: usize,
    attention: AttentionState,
    h1: Buffer,
    stats1: Buffer,
    /// The residual stream between the two halves.
    x1: Buffer,
    h2: Buffer,
    stats2: Buffer,
    /// fc's output, QuickGELU's input.
    f: Buffer,
    g: Buffer,
    dg: Buffer,
    df: Buffer,
    dh2: Buffer,
    dx1: Buffer,
    dh1: Buffer,
}

impl BlockState {
    /// Buffers for `tokens` tokens of `width` in `heads` heads (`causal`: the text tower).
    pub fn new(
        ctx: &Arc<Context>,
        tokens: usize,
        width: usize,
        heads: usize,
        causal: bool,
    ) -> Result<Self> {
        let attention = AttentionState::new(ctx, tokens, width, heads, causal)?;
        let buf = |name: &str, n: usize| Buffer::new(ctx, name, BufferDesc::storage(4 * n as u64));
        let tw = tokens * width;
        Ok(BlockState {
            tokens,
            width,
            attention,
            h1: buf("block h1", tw)?,
            stats1: buf("block stats1", 2 * tokens)?,
            x1: buf("block x1", tw)?,
            h2: buf("block h2", tw)?,
            stats2: buf("block stats2", 2 * tokens)?,
            f: buf("block fc", 4 * tw)?,
            g: buf("block gelu", 4 * tw)?,
            dg: buf("block d gelu", 4 * tw)?,
            df: buf("block d fc", 4 * tw)?,
            dh2: buf("block dh2", tw)?,
            dx1: buf("block dx1", tw)?,
            dh1: buf("block dh1", tw)?,
        })
    }
}

impl BlockKernels {
    /// Builds the pipelines (layer norm, attention, linear layers, QuickGELU and the residual
    /// add) for any number of blocks to share.
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Ok(BlockKernels {
            norm: LayerNorm::new(ctx)?,
            attention: Attention::new(ctx)?,
            linear: Linear::new(ctx)?,
            gelu: QuickGelu::new(ctx)?,
            add: Pipeline::compute(ctx, &kernels::ADD_BIAS, &[])?,
        })
    }

    /// Records y = block(x), x and y `[tokens, width]` and distinct; x must stay as it is until
    /// [`BlockKernels::backward`] has run.
    pub fn forward(
        &self,
        rec: &mut Recorder<'_>,
        w: &BlockWeights<'_>,
        x: Binding<'_>,
        y: Binding<'_>,
        s: &BlockState,
    ) -> Result<()> {
        let (t, width) = (s.tokens, s.width);
        let size = 4 * (t * width) as u64;
        need("block x", x, size)?;
        need("block y", y, size)?;
        let b = norm_fwd(x, &w.ln_1, s.h1.bind(), s.stats1.bind());
        self.norm.forward(rec, &b, t, width, LN_EPS)?;
        self.attention
            .forward(rec, &w.attn, s.h1.bind(), s.x1.bind(), &s.attention)?;
        self.residual(rec, x, s.x1.bind(), t * width)?;
        let b = norm_fwd(s.x1.bind(), &w.ln_2, s.h2.bind(), s.stats2.bind());
        self.norm.forward(rec, &b, t, width, LN_EPS)?;
        self.linear
            .forward(rec, &w.fc, s.h2.bind(), s.f.bind(), t)?;
        let b = quick_gelu_fwd::Bindings {
            x: s.f.bind(),
            y: s.g.bind(),
        };
        self.gelu.forward(rec, &b, 4 * t * width)?;
        self.linear.forward(rec, &w.proj, s.g.bind(), y, t)?;
        self.residual(rec, s.x1.bind(), y, t * width)
    }

    /// Records dx from dy through the forward's input `x` and the activations it left in `s`.
    pub fn backward(
        &self,
        rec: &mut Recorder<'_>,
        w: &BlockWeights<'_>,
        x: Binding<'_>,
        dy: Binding<'_>,
        dx: Binding<'_>,
        s: &BlockState,
    ) -> Result<()> {
        let (t, width) = (s.tokens, s.width);
        let size = 4 * (t * width) as u64;
        need("block dy", dy, size)?;
        need("block dx", dx, size)?;
        self.linear.backward(rec, &w.proj, dy, s.dg.bind(), t)?;
        let b = quick_gelu_bwd::Bindings {
            x: s.f.bind(),
            dy: s.dg.bind(),
            dx: s.df.bind(),
        };
        self.gelu.backward(rec, &b, 4 * t * width)?;
        self.linear
            .backward(rec, &w.fc, s.df.bind(), s.dh2.bind(), t)?;
        let b = norm_bwd(
            s.x1.bind(),
            &w.ln_2,
            s.stats2.bind(),
            s.dh2.bind(),
            s.dx1.bind(),
        );
        self.norm.backward(rec, &b, t, width)?;
        self.residual(rec, dy, s.dx1.bind(), t * width)?;
        self.attention
            .backward(rec, &w.attn, s.dx1.bind(), s.dh1.bind(), &s.attention)?;
        let b = norm_bwd(x, &w.ln_1, s.stats1.bind(), s.dh1.bind(), dx);
        self.norm.backward(rec, &b, t, width)?;
        self.residual(rec, s.dx1.bind(), dx, t * width)
    }

    /// y += r over `n` values: `add_bias` with a "bias" as long as y.
    pub(crate) fn residual(
        &self,
        rec: &mut Recorder<'_>,
        r: Binding<'_>,
        y: Binding<'_>,
        n: usize,
    ) -> Result<()> {
        let push = add_bias::Push {
            n: n as u32,
            width: n as u32,
        };
        elementwise(rec, &self.add, &add_bias::Bindings { bias: r, y }, &push, n)
    }
}

fn norm_fwd<'a>(
    x: Binding<'a>,
    n: &NormView<'a>,
    y: Binding<'a>,
    stats: Binding<'a>,
) -> layer_norm_fwd::Bindings<'a> {
    layer_norm_fwd::Bindings {
        x,
        weight: n.weight,
        bias: n.bias,
        y,
        stats,
    }
}

fn norm_bwd<'a>(
    x: Binding<'a>,
    n: &NormView<'a>,
    stats: Binding<'a>,
    dy: Binding<'a>,
    dx: Binding<'a>,
) -> layer_norm_bwd::Bindings<'a> {
    layer_norm_bwd::Bindings {
        x,
        weight: n.weight,
        stats,
        dy,
        dx,
    }
}
