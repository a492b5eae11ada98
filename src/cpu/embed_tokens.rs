//! Reference of `glsl/clip/embed_tokens.comp`.

use crate::gpu::kernels::embed_tokens::Push;

/// The buffers of `embed_tokens.comp`: `table` is `[vocab][width]`, `positions` and `x`
/// `[tokens][width]`.
pub struct EmbedTokens<'a> {
    pub ids: &'a [u32],
    pub table: &'a [f32],
    pub positions: &'a [f32],
    pub x: &'a mut [f32],
}

/// `embed_tokens.comp`: x[t] = table[ids[t]] + positions[t].
pub fn embed_tokens(b: EmbedTokens<'_>, push: &Push) {
    let width = push.width as usize;
    for (i, v) in b.x[..push.tokens as usize * width].iter_mut().enumerate() {
        let t = i / width;
        *v = b.table[b.ids[t] as usize * width + i % width] + b.positions[i];
    }
}
