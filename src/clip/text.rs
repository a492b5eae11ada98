//! CLIP's text tower on the GPU, forward only (a prompt's embedding is a constant of the
//! guidance), held to `cpu::clip::encode_text`: token and positional embedding, the causal
//! pre-LN blocks, ln_final at the end-of-text token and the projection.

use std::sync::Arc;

use crate::clip::block::{BlockBuffers, BlockKernels, BlockState, NormBuffers};
use crate::clip::ops::{operands, product};
use crate::clip::tokenizer::{Tokenizer, Tokens, CONTEXT};
use crate::clip::weights::{ClipWeights, HEAD_WIDTH};
use crate::cpu::clip::{end_token, LN_EPS};
use crate::error::{Error, Result};
use crate::gpu::kernels::{self, embed_tokens, layer_norm_fwd};
use crate::gpu::{Binding, Buffer, BufferDesc, Context, Pipeline, Recorder};
use crate::vgg::ops::{elementwise, need};

/// The text tower's weights, uploaded once, and its activations.
pub struct TextTower {
    kernels: BlockKernels,
    embed: Pipeline,
    vocab: usize,
    width: usize,
    tokens: usize,
    embed_dim: usize,
    token_embedding: Buffer,
    positions: Buffer,
    blocks: Vec<BlockBuffers>,
    ln_final: NormBuffers,
    /// `[width, embed]`.
    projection: Buffer,
    /// The residual stream, two buffers in turn: without a backward, one block's activations
    /// serve every block.
    stream: [Buffer; 2],
    state: BlockState,
    pooled: Buffer,
    stats: Buffer,
}

/// A tokenized prompt on the GPU, checked against the tower's vocabulary.
pub struct Prompt {
    ids: Buffer,
    end: usize,
}

impl TextTower {
    /// Builds the pipelines, uploads `w`'s text tower and allocates the activations for CLIP's
    /// `context` tokens; one tower embeds any number of prompts in turn.
    pub fn new(ctx: &Arc<Context>, w: &ClipWeights) -> Result<Self> {
        let c = &w.config;
        let (width, tokens) = (c.text_width, c.context);
        let buf = |name: &str, n: usize| Buffer::new(ctx, name, BufferDesc::storage(4 * n as u64));
        let t = &w.text;
        let blocks = t
            .blocks
            .iter()
            .map(|b| BlockBuffers::upload(ctx, b))
            .collect::<Result<_>>()?;
        Ok(TextTower {
            kernels: BlockKernels::new(ctx)?,
            embed: Pipeline::compute(ctx, &kernels::EMBED_TOKENS, &[])?,
            vocab: c.vocab,
            width,
            tokens,
            embed_dim: c.embed,
            token_embedding: ctx.buffer_from("token embedding", &t.token_embedding)?,
            positions: ctx.buffer_from("text positional embedding", &t.positional_embedding)?,
            blocks,
            ln_final: NormBuffers::upload(ctx, "ln_final", &t.ln_final)?,
            projection: ctx.buffer_from("text projection", &t.projection)?,
            stream: [
                buf("text stream 0", tokens * width)?,
                buf("text stream 1", tokens * width)?,
            ],
            state: BlockState::new(ctx, tokens, width, width / HEAD_WIDTH, true)?,
            pooled: buf("text pooled", width)?,
            stats: buf("ln_final stats", 2)?,
        })
    }

    /// Uploads `tokens` (an explicit transfer), refusing ids outside the vocabulary.
    pub fn prompt(&self, ctx: &Arc<Context>, tokens: &Tokens) -> Result<Prompt> {
        if let Some(&id) = tokens.iter().find(|&&id| id as usize >= self.vocab) {
            return Err(Error::InvalidInput(format!(
                "token id {id} is outside the text tower's vocabulary of {}",
                self.vocab
            )));
        }
        Ok(Prompt {
            ids: ctx.buffer_from("prompt ids", tokens)?,
            end: end_token(tokens),
        })
    }

    /// Records the (unnormalised) embedding `[embed]` of `prompt`.
    pub fn forward(
        &self,
        rec: &mut Recorder<'_>,
        prompt: &Prompt,
        embedding: Binding<'_>,
    ) -> Result<()> {
        let (t, width, k) = (self.tokens, self.width, &self.kernels);
        need("text embedding", embedding, 4 * self.embed_dim as u64)?;
        let b = embed_tokens::Bindings {
            ids: prompt.ids.bind(),
            table: self.token_embedding.bind(),
            positions: self.positions.bind(),
            x: self.stream[0].bind(),
        };
        let push = embed_tokens::Push {
            tokens: t as u32,
            width: width as u32,
        };
        elementwise(rec, &self.embed, &b, &push, t * width)?;
        let mut at = 0;
        for w in &self.blocks {
            let (x, y) = (&self.stream[at], &self.stream[1 - at]);
            k.forward(rec, &w.view(), x.bind(), y.bind(), &self.state)?;
            at = 1 - at;
        }
        // Only the end token's row is pooled, so only it is normed. Rows are whole heads of 64
        // floats (256 bytes), so the row's window meets any device's offset alignment.
        let row = 4 * width as u64;
        let ln = self.ln_final.view();
        let b = layer_norm_fwd::Bindings {
            x: self.stream[at].bind_range(prompt.end as u64 * row, row),
            weight: ln.weight,
            bias: ln.bias,
            y: self.pooled.bind(),
            stats: self.stats.bind(),
        };
        k.norm.forward(rec, &b, 1, width, LN_EPS)?;
        let b = operands(self.pooled.bind(), self.projection.bind(), embedding);
        k.linear.nn.run(rec, &b, &product(1, self.embed_dim, width))
    }
}

/// Errors unless `w`'s text tower takes the context CLIP's tokenizer makes.
pub fn check_context(w: &ClipWeights) -> Result<()> {
    if w.config.context != CONTEXT {
        return Err(Error::InvalidInput(format!(
            "the CLIP weights have a text context of {} tokens, where CLIP's tokenizer makes \
             {CONTEXT}",
            w.config.context
        )));
    }
    Ok(())
}

/// The (unnormalised) embeddings of `texts`, each tokenized by CLIP's own tokenizer, through one
/// tower on the GPU, read back: a prompt's embedding is a constant of the guidance.
pub fn embed_texts(ctx: &Arc<Context>, w: &ClipWeights, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
    check_context(w)?;
    let tokenizer = Tokenizer::bundled()?;
    let tower = TextTower::new(ctx, w)?;
    let embedding = Buffer::new(
        ctx,
        "text embedding",
        BufferDesc::storage(4 * w.config.embed as u64),
    )?;
    texts
        .iter()
        .map(|text| {
            let prompt = tower.prompt(ctx, &tokenizer.tokenize(text)?)?;
            ctx.submit(|rec| tower.forward(rec, &prompt, embedding.bind()))?;
            ctx.readback(&embedding, 0, w.config.embed)
        })
        .collect()
}
