//! CLIP's multi-head self-attention on the GPU, forward and input gradient, composed from the
//! batched tiled matmul, the heads permutation and the softmax (the reference is
//! `cpu::clip::self_attention`). The weights are frozen, so only the input's gradient is formed.

use std::sync::Arc;

use crate::clip::ops::{operands, product, Linear, LinearView, Softmax};
use crate::error::{Error, Result};
use crate::gpu::kernels::{self, attention_heads, softmax_bwd, softmax_fwd};
use crate::gpu::ops::MatmulTiled;
use crate::gpu::{Binding, Buffer, BufferDesc, Context, Pipeline, Recorder, Spec};
use crate::vgg::ops::elementwise;

/// The pipelines of attention, built once and shared by every block.
pub struct Attention {
    linear: Linear,
    /// Aᵀ·B: the gradients of V and K.
    tn: MatmulTiled,
    split: Pipeline,
    merge: Pipeline,
    softmax: Softmax,
}

/// One attention sublayer's projections: `in_proj` `[3·width, width]` (Q, K, V stacked) and
/// `out_proj` `[width, width]`.
#[derive(Clone, Copy)]
pub struct AttentionWeights<'a> {
    /// Q, K and V projections stacked: weight `[3·width, width]`, bias `[3·width]`.
    pub in_proj: LinearView<'a>,
    /// Output projection: weight `[width, width]`, bias `[width]`.
    pub out_proj: LinearView<'a>,
}

/// One attention sublayer's shape and its activations: what the forward leaves for the
/// backward (the heads of Q, K and V and the probabilities) and the backward's own scratch.
pub struct AttentionState {
    tokens: usize,
    width: usize,
    heads: usize,
    causal: bool,
    qkv: Buffer,
    /// Q, K and V, each [heads][tokens][head width].
    q: Buffer,
    k: Buffer,
    v: Buffer,
    scores: Buffer,
    probs: Buffer,
    o_heads: Buffer,
    o: Buffer,
    d_o: Buffer,
    d_o_heads: Buffer,
    d_probs: Buffer,
    d_scores: Buffer,
    dq: Buffer,
    dk: Buffer,
    dv: Buffer,
    d_qkv: Buffer,
}

impl AttentionState {
    /// Buffers for `tokens` tokens of `width` in `heads` heads; with `causal`, each token
    /// attends to itself and the tokens before it (the text tower).
    pub fn new(
        ctx: &Arc<Context>,
        tokens: usize,
        width: usize,
        heads: usize,
        causal: bool,
    ) -> Result<Self> {
        if tokens == 0 || heads == 0 || width == 0 || !width.is_multiple_of(heads) {
            return Err(Error::InvalidInput(format!(
                "attention over {tokens} tokens of width {width} in {heads} heads: needs at least \
                 one token and one head, and the width in whole heads"
            )));
        }
        let buf = |name: &str, n: usize| Buffer::new(ctx, name, BufferDesc::storage(4 * n as u64));
        let (tw, tt) = (tokens * width, heads * tokens * tokens);
        Ok(AttentionState {
            tokens,
            width,
            heads,
            causal,
            qkv: buf("attention qkv", 3 * tw)?,
            q: buf("attention q", tw)?,
            k: buf("attention k", tw)?,
            v: buf("attention v", tw)?,
            scores: buf("attention scores", tt)?,
            probs: buf("attention probs", tt)?,
            o_heads: buf("attention o heads", tw)?,
            o: buf("attention o", tw)?,
            d_o: buf("attention d_o", tw)?,
            d_o_heads: buf("attention d_o heads", tw)?,
            d_probs: buf("attention d_probs", tt)?,
            d_scores: buf("attention d_scores", tt)?,
            dq: buf("attention dq", tw)?,
            dk: buf("attention dk", tw)?,
            dv: buf("attention dv", tw)?,
            d_qkv: buf("attention d_qkv", 3 * tw)?,
        })
    }

    fn head_width(&self) -> usize {
        self.width / self.heads
    }
}

impl Attention {
    /// Builds the pipelines: the linear layers, the Aᵀ·B matmul, the heads split and merge
    /// and the softmax.
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        let heads = |merge| {
            Pipeline::compute(
                ctx,
                &kernels::ATTENTION_HEADS,
                &[Spec::bool("MERGE", merge)],
            )
        };
        Ok(Attention {
            linear: Linear::new(ctx)?,
            tn: MatmulTiled::new(ctx, true, false)?,
            split: heads(false)?,
            merge: heads(true)?,
            softmax: Softmax::new(ctx)?,
        })
    }

    /// Records y = out_proj(attention(in_proj(x))) for `s`'s shape, x and y `[tokens, width]`,
    /// keeping in `s` what [`Attention::backward`] needs.
    pub fn forward(
        &self,
        rec: &mut Recorder<'_>,
        w: &AttentionWeights<'_>,
        x: Binding<'_>,
        y: Binding<'_>,
        s: &AttentionState,
    ) -> Result<()> {
        check(w, s)?;
        let (t, width, heads, hw) = (s.tokens, s.width, s.heads, s.head_width());
        let size = 4 * (t * width) as u64;
        need("attention x", x, size)?;
        need("attention y", y, size)?;
        self.linear.forward(rec, &w.in_proj, x, s.qkv.bind(), t)?;
        for (part, dst) in [&s.q, &s.k, &s.v].into_iter().enumerate() {
            let push = heads_push(t, heads, hw, 3 * width, part * width);
            self.heads(rec, false, s.qkv.bind(), dst.bind(), &push)?;
        }
        let bh = heads as u32;
        let scores = operands(s.q.bind(), s.k.bind(), s.scores.bind());
        self.linear
            .nt
            .run_batched(rec, &scores, &product(t, t, hw), bh)?;
        let push = softmax_fwd::Push {
            rows: (heads * t) as u32,
            width: t as u32,
            scale: scale(hw),
            causal: s.causal as u32,
        };
        let b = softmax_fwd::Bindings {
            x: s.scores.bind(),
            y: s.probs.bind(),
        };
        self.softmax.forward(rec, &b, &push)?;
        let pv = operands(s.probs.bind(), s.v.bind(), s.o_heads.bind());
        self.linear
            .nn
            .run_batched(rec, &pv, &product(t, hw, t), bh)?;
        let push = heads_push(t, heads, hw, width, 0);
        self.heads(rec, true, s.o_heads.bind(), s.o.bind(), &push)?;
        self.linear.forward(rec, &w.out_proj, s.o.bind(), y, t)
    }

    /// Records dx from dy through the activations the last [`Attention::forward`] left in `s`.
    pub fn backward(
        &self,
        rec: &mut Recorder<'_>,
        w: &AttentionWeights<'_>,
        dy: Binding<'_>,
        dx: Binding<'_>,
        s: &AttentionState,
    ) -> Result<()> {
        check(w, s)?;
        let (t, width, heads, hw) = (s.tokens, s.width, s.heads, s.head_width());
        let size = 4 * (t * width) as u64;
        need("attention dy", dy, size)?;
        need("attention dx", dx, size)?;
        self.linear
            .backward(rec, &w.out_proj, dy, s.d_o.bind(), t)?;
        let push = heads_push(t, heads, hw, width, 0);
        self.heads(rec, false, s.d_o.bind(), s.d_o_heads.bind(), &push)?;
        let bh = heads as u32;
        // dP = dO Vᵀ and dV = Pᵀ dO.
        let d_probs = operands(s.d_o_heads.bind(), s.v.bind(), s.d_probs.bind());
        self.linear
            .nt
            .run_batched(rec, &d_probs, &product(t, t, hw), bh)?;
        let dv = operands(s.probs.bind(), s.d_o_heads.bind(), s.dv.bind());
        self.tn.run_batched(rec, &dv, &product(t, hw, t), bh)?;
        let push = softmax_bwd::Push {
            rows: (heads * t) as u32,
            width: t as u32,
            scale: scale(hw),
        };
        let b = softmax_bwd::Bindings {
            y: s.probs.bind(),
            dy: s.d_probs.bind(),
            dx: s.d_scores.bind(),
        };
        self.softmax.backward(rec, &b, &push)?;
        // dQ = dS K and dK = dSᵀ Q.
        let dq = operands(s.d_scores.bind(), s.k.bind(), s.dq.bind());
        self.linear
            .nn
            .run_batched(rec, &dq, &product(t, hw, t), bh)?;
        let dk = operands(s.d_scores.bind(), s.q.bind(), s.dk.bind());
        self.tn.run_batched(rec, &dk, &product(t, hw, t), bh)?;
        for (part, src) in [&s.dq, &s.dk, &s.dv].into_iter().enumerate() {
            let push = heads_push(t, heads, hw, 3 * width, part * width);
            self.heads(rec, true, src.bind(), s.d_qkv.bind(), &push)?;
        }
        self.linear.backward(rec, &w.in_proj, s.d_qkv.bind(), dx, t)
    }

    fn heads(
        &self,
        rec: &mut Recorder<'_>,
        merge: bool,
        src: Binding<'_>,
        dst: Binding<'_>,
        push: &attention_heads::Push,
    ) -> Result<()> {
        let pipeline = if merge { &self.merge } else { &self.split };
        let n = (push.tokens * push.heads * push.head_width) as usize;
        let b = attention_heads::Bindings { src, dst };
        elementwise(rec, pipeline, &b, push, n)
    }
}

/// The push block of `attention_heads.comp` for `heads` heads of `head_width` at column `offset`
/// of `[tokens][stride]` rows.
pub fn heads_push(
    tokens: usize,
    heads: usize,
    head_width: usize,
    stride: usize,
    offset: usize,
) -> attention_heads::Push {
    attention_heads::Push {
        tokens: tokens as u32,
        heads: heads as u32,
        head_width: head_width as u32,
        stride: stride as u32,
        offset: offset as u32,
    }
}

/// Attention's 1/sqrt(head width), folded into the softmax.
pub fn scale(head_width: usize) -> f32 {
    (head_width as f32).powf(-0.5)
}

/// Refuses projections that do not fit the state's width.
fn check(w: &AttentionWeights<'_>, s: &AttentionState) -> Result<()> {
    let shape = |l: &LinearView<'_>| (l.outputs, l.inputs);
    let width = s.width;
    if shape(&w.in_proj) != (3 * width, width) || shape(&w.out_proj) != (width, width) {
        return Err(Error::InvalidInput(format!(
            "attention of width {width}: in_proj is {:?} and out_proj {:?} (outputs, inputs), \
             needs ({}, {width}) and ({width}, {width})",
            shape(&w.in_proj),
            shape(&w.out_proj),
            3 * width
        )));
    }
    Ok(())
}

fn need(what: &str, binding: Binding<'_>, bytes: u64) -> Result<()> {
    crate::vgg::ops::need(what, binding, bytes)
}
