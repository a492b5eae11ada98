//! Reference of CLIP's two towers (OpenAI's ViT image encoder and causal text encoder), in the
//! layout the Vulkan kernels take: activations are `[tokens, width]` row-major, weights as torch
//! stores them (`[out, in]`). Each operation (`layer_norm`, `linear`, `attention`,
//! `self_attention`, `block`, `quick_gelu`) composes the kernels' own references in the order
//! `src/clip/` runs the kernels, so that each GPU test holds its reference beside it.

use super::attention_heads::attention_heads;
use super::embed_tokens::EmbedTokens;
use super::layer_norm::LayerNormFwd;
use super::matmul_tiled::matmul_tiled_batched;
use super::quick_gelu::QuickGeluFwd;
use super::softmax::SoftmaxFwd;
use crate::clip::attention::{heads_push, scale};
use crate::clip::ops::product;
use crate::clip::tokenizer::Tokens;
use crate::clip::weights::{Block, ClipWeights, Linear, Norm, HEAD_WIDTH};
use crate::gpu::kernels::{
    add_bias, embed_tokens, layer_norm_fwd, patchify, quick_gelu_fwd, softmax_fwd,
};

/// CLIP's layer norm epsilon (torch's default).
pub const LN_EPS: f32 = 1e-5;

/// Layer norm over each row of `x` (`[rows, width]`), in place, as `layer_norm_fwd.comp` does it.
pub fn layer_norm(x: &mut [f32], norm: &Norm) {
    let width = norm.weight.len();
    let rows = x.len() / width;
    let (mut y, mut stats) = (vec![0.0; x.len()], vec![0.0; 2 * rows]);
    let push = layer_norm_fwd::Push {
        rows: rows as u32,
        width: width as u32,
        eps: LN_EPS,
    };
    let b = LayerNormFwd {
        x,
        weight: &norm.weight,
        bias: &norm.bias,
        y: &mut y,
        stats: &mut stats,
    };
    super::layer_norm::layer_norm_fwd(b, &push);
    x.copy_from_slice(&y);
}

/// `x Wᵀ + b` for every row of `x` (`[rows, inputs]` → `[rows, outputs]`): the tiled matmul
/// with W as stored (`[outputs, inputs]`, so transposed), then the bias, as on the GPU.
pub fn linear(x: &[f32], l: &Linear) -> Vec<f32> {
    let rows = x.len() / l.inputs;
    let mut y = vec![0.0; rows * l.outputs];
    let push = product(rows, l.outputs, l.inputs);
    super::matmul_tiled::matmul_tiled(x, &l.weight, &mut y, &push, false, true);
    let push = add_bias::Push {
        n: y.len() as u32,
        width: l.outputs as u32,
    };
    super::add_bias::add_bias(&l.bias, &mut y, &push);
    y
}

/// CLIP's activation, `x · sigmoid(1.702 x)`, in place, as `quick_gelu_fwd.comp` does it.
pub fn quick_gelu(x: &mut [f32]) {
    let mut y = vec![0.0; x.len()];
    let push = quick_gelu_fwd::Push { n: x.len() as u32 };
    super::quick_gelu::quick_gelu_fwd(QuickGeluFwd { x, y: &mut y }, &push);
    x.copy_from_slice(&y);
}

/// Multi-head scaled dot-product attention of stacked `qkv` (`[tokens, 3·width]`, Q then K then
/// V, as `in_proj` lays them out) into `[tokens, width]`, in `heads` heads of `width / heads`;
/// with `causal`, token i attends to tokens 0..=i only (the text tower's mask). Composed as the
/// GPU composes it: the heads split out, every head's scores `[heads, tokens, tokens]` in one
/// batched matmul, their softmax (the 1/sqrt(head width) scale folded in), the probabilities
/// times V, and the heads merged back.
pub fn attention(qkv: &[f32], tokens: usize, width: usize, heads: usize, causal: bool) -> Vec<f32> {
    let hw = width / heads;
    let split = |part: usize| {
        let mut h = vec![0.0; tokens * width];
        let push = heads_push(tokens, heads, hw, 3 * width, part * width);
        attention_heads(qkv, &mut h, &push, false);
        h
    };
    let (q, k, v) = (split(0), split(1), split(2));
    let mut scores = vec![0.0; heads * tokens * tokens];
    let push = product(tokens, tokens, hw);
    matmul_tiled_batched(&q, &k, &mut scores, &push, heads, false, true);
    let mut probs = vec![0.0; scores.len()];
    let push = softmax_fwd::Push {
        rows: (heads * tokens) as u32,
        width: tokens as u32,
        scale: scale(hw),
        causal: causal as u32,
    };
    super::softmax::softmax_fwd(
        SoftmaxFwd {
            x: &scores,
            y: &mut probs,
        },
        &push,
    );
    let mut o = vec![0.0; tokens * width];
    let push = product(tokens, hw, tokens);
    matmul_tiled_batched(&probs, &v, &mut o, &push, heads, false, false);
    let mut out = vec![0.0; tokens * width];
    attention_heads(&o, &mut out, &heads_push(tokens, heads, hw, width, 0), true);
    out
}

/// The attention sublayer of a block over its normed input `x` (`[tokens, width]`): the QKV
/// projection, [`attention`] and the output projection.
pub fn self_attention(
    x: &[f32],
    in_proj: &Linear,
    out_proj: &Linear,
    tokens: usize,
    heads: usize,
    causal: bool,
) -> Vec<f32> {
    let width = out_proj.outputs;
    linear(
        &attention(&linear(x, in_proj), tokens, width, heads, causal),
        out_proj,
    )
}

/// One residual block over `x` (`[tokens, width]`), in place.
pub fn block(x: &mut [f32], b: &Block, tokens: usize, causal: bool) {
    let width = b.ln_1.weight.len();
    let mut h = x.to_vec();
    layer_norm(&mut h, &b.ln_1);
    let attended = self_attention(
        &h,
        &b.in_proj,
        &b.out_proj,
        tokens,
        width / HEAD_WIDTH,
        causal,
    );
    for (v, a) in x.iter_mut().zip(&attended) {
        *v += a;
    }
    let mut h = x.to_vec();
    layer_norm(&mut h, &b.ln_2);
    let mut hidden = linear(&h, &b.fc);
    quick_gelu(&mut hidden);
    for (v, m) in x.iter_mut().zip(&linear(&hidden, &b.proj)) {
        *v += m;
    }
}

/// Row `row` of `x` (`[_, width]`) times `proj` (`[width, embed]`), the tiled matmul of one row.
fn project(x: &[f32], row: usize, proj: &[f32], width: usize) -> Vec<f32> {
    let embed = proj.len() / width;
    let mut out = vec![0.0; embed];
    let push = product(1, embed, width);
    super::matmul_tiled::matmul_tiled(
        &x[row * width..][..width],
        proj,
        &mut out,
        &push,
        false,
        false,
    );
    out
}

/// The image tower: `image` is CLIP's preprocessed input, `[3, size, size]` planar RGB, already
/// normalised by CLIP's mean and deviation. Returns the (unnormalised) image embedding.
pub fn encode_image(w: &ClipWeights, image: &[f32]) -> Vec<f32> {
    let c = &w.config;
    let (size, p, width) = (c.image_size, c.patch, c.vision_width);
    assert_eq!(image.len(), 3 * size * size, "a [3, {size}, {size}] image");
    let tokens = c.image_tokens();
    // The patch embedding, a stride-p convolution, as the GPU runs it: the patches as rows (the
    // class token's zero), times the kernel's `[width, 3·p·p]`.
    let cols = 3 * p * p;
    let mut patches = vec![0.0; tokens * cols];
    let push = patchify::Push {
        size: size as u32,
        patch_size: p as u32,
    };
    super::patchify::patchify_fwd(image, &mut patches, &push);
    let mut x = vec![0.0; tokens * width];
    let push = product(tokens, width, cols);
    super::matmul_tiled::matmul_tiled(&patches, &w.vision.conv1, &mut x, &push, false, true);
    let whole = |n: usize| add_bias::Push {
        n: n as u32,
        width: n as u32,
    };
    super::add_bias::add_bias(
        &w.vision.positional_embedding,
        &mut x,
        &whole(tokens * width),
    );
    super::add_bias::add_bias(&w.vision.class_embedding, &mut x, &whole(width));
    layer_norm(&mut x, &w.vision.ln_pre);
    for b in &w.vision.blocks {
        block(&mut x, b, tokens, false);
    }
    // The class token carries the image.
    let mut class = x[..width].to_vec();
    layer_norm(&mut class, &w.vision.ln_post);
    project(&class, 0, &w.vision.proj, width)
}

/// The text tower over a tokenized prompt. Returns the (unnormalised) text embedding, taken at
/// the end-of-text token, which CLIP finds as the largest id.
pub fn encode_text(w: &ClipWeights, tokens: &Tokens) -> Vec<f32> {
    let c = &w.config;
    let (n, width) = (c.context, c.text_width);
    assert_eq!(n, tokens.len(), "CLIP's context is the tokenizer's");
    let mut x = vec![0.0; n * width];
    let b = EmbedTokens {
        ids: tokens,
        table: &w.text.token_embedding,
        positions: &w.text.positional_embedding,
        x: &mut x,
    };
    let push = embed_tokens::Push {
        tokens: n as u32,
        width: width as u32,
    };
    super::embed_tokens::embed_tokens(b, &push);
    for b in &w.text.blocks {
        block(&mut x, b, n, true);
    }
    layer_norm(&mut x, &w.text.ln_final);
    project(&x, end_token(tokens), &w.text.projection, width)
}

/// The end-of-text token's position, where the text tower is pooled: CLIP finds it as the
/// first largest id (torch's `argmax`, which OpenAI's and Hugging Face's models both call), so
/// a context padded with the end-of-text id itself, as Hugging Face's tokenizer pads, pools at
/// the same token as one padded with zeros.
pub fn end_token(tokens: &Tokens) -> usize {
    // `max_by_key` keeps the last of equal maxima: search from the end to get the first.
    (0..tokens.len())
        .rev()
        .max_by_key(|&t| tokens[t])
        .unwrap_or(0)
}

/// Cosine similarity of two embeddings.
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (norm(a) * norm(b))
}
