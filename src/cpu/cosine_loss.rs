//! Reference of `glsl/clip/cosine_loss.comp`.

use crate::gpu::kernels::cosine_loss::Push;

const EPS: f32 = 1e-8;

/// `cosine_loss.comp`: returns 1 - cos(x - base, target) and writes its gradient in x to `dx`,
/// the norms held at least 1e-8.
pub fn cosine_loss(x: &[f32], base: &[f32], target: &[f32], dx: &mut [f32], push: &Push) -> f32 {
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
    for i in 0..n {
        let a = x[i] - base[i];
        dx[i] = -(target[i] / (na * nt) - cosine * a / (na * na));
    }
    1.0 - cosine
}
