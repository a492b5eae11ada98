//! Reference of `glsl/clip/embed_tokens.comp`.

use crate::gpu::kernels::embed_tokens::Push;

/// The buffers of `embed_tokens.comp`: `table` is `[vocab][width]`, `positions` and `x`
/// `[tokens][width]`.
pub struct EmbedTokens<'a> {
    /// Token ids into the vocabulary, one per token (at least `push.tokens`).
    pub ids: &'a [u32],
    /// Token embedding table, `[vocab][width]` row-major.
    pub table: &'a [f32],
    /// Positional embedding, `[tokens][width]`, added to each token's row.
    pub positions: &'a [f32],
    /// Output rows, `[tokens][width]`; only the first `push.tokens` rows are written.
    pub x: &'a mut [f32],
}

/// `embed_tokens.comp`: `x[t] = table[ids[t]] + positions[t]`.
pub fn embed_tokens(b: EmbedTokens<'_>, push: &Push) {
    let width = push.width as usize;
    for (i, v) in b.x[..push.tokens as usize * width].iter_mut().enumerate() {
        let t = i / width;
        *v = b.table[b.ids[t] as usize * width + i % width] + b.positions[i];
    }
}
