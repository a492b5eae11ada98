//! Reference of `glsl/clip/attention_heads.comp`.

use crate::gpu::kernels::attention_heads::Push;

/// `attention_heads.comp`: with `merge` false, `dst` (`[heads][tokens][head_width]`) gets the
/// heads out of `src`'s token-major rows (`[tokens][stride]`, head h at columns
/// `offset + h·head_width`); with `merge`, `dst`'s rows get them back from `src`, their other
/// columns untouched.
pub fn attention_heads(src: &[f32], dst: &mut [f32], push: &Push, merge: bool) {
    let (tokens, hw) = (push.tokens as usize, push.head_width as usize);
    let (stride, offset) = (push.stride as usize, push.offset as usize);
    for i in 0..tokens * push.heads as usize * hw {
        let (d, t, h) = (i % hw, (i / hw) % tokens, i / (hw * tokens));
        let at = t * stride + offset + h * hw + d;
        if merge {
            dst[at] = src[i];
        } else {
            dst[i] = src[at];
        }
    }
}
