//! Reference of `glsl/clip/cosine_loss.comp`.

use crate::gpu::kernels::cosine_loss::Push;

const EPS: f32 = 1e-8;

/// `cosine_loss.comp`: adds `scale · (1 - cos(x - base, target))` to `loss[0]` and its
/// gradient in x to `dx`, the norms held at least 1e-8.
pub fn cosine_loss(
    x: &[f32],
    base: &[f32],
    target: &[f32],
    loss: &mut [f32],
    dx: &mut [f32],
    push: &Push,
) {
    let n = push.n as usize;
    let (mut aa, mut at, mut tt) = (0.0f32, 0.0f32, 0.0f32);
    for i in 0..n {
        let a = x[i] - base[i];
        aa += a * a;
        at += a * target[i];
        tt += target[i] * target[i];
    }
    let (na, nt) = (aa.sqrt().max(EPS), tt.sqrt().max(EPS));
    let cosine = at / (na * nt);
    let l = push.scale * (1.0 - cosine);
    loss[0] += l;
    for i in 0..n {
        let a = x[i] - base[i];
        let d = -push.scale * (target[i] / (na * nt) - cosine * a / (na * na));
        dx[i] += d;
    }
}
