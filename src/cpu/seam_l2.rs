//! Reference of `glsl/loss/seam_l2.comp`.

use crate::gpu::kernels::seam_l2::Push;

/// The buffers of `seam_l2.comp`: `rgb` and `grad` are `[2n][3]` (the pairs' first sides, then
/// their second sides), `sq` is `[n]`.
pub struct SeamL2<'a> {
    /// Field RGB at both sides of every seam pair, `[2n][3]`: all first sides, then all second
    /// sides.
    pub rgb: &'a [f32],
    /// Gradient of the seam term with respect to `rgb` (±`scale`·d), same layout, overwritten.
    pub grad: &'a mut [f32],
    /// Squared colour distance of each pair, `[n]`.
    pub sq: &'a mut [f32],
}

/// `seam_l2.comp`: d = a − b per pair; grad_a = scale·d, grad_b = −scale·d, sq = ‖d‖².
pub fn seam_l2(b: SeamL2<'_>, push: &Push) {
    let n = push.n as usize;
    for i in 0..n {
        let mut s = 0.0f32;
        for c in 0..3 {
            let d = b.rgb[i * 3 + c] - b.rgb[(n + i) * 3 + c];
            b.grad[i * 3 + c] = push.scale * d;
            b.grad[(n + i) * 3 + c] = -push.scale * d;
            s += d * d;
        }
        b.sq[i] = s;
    }
}
