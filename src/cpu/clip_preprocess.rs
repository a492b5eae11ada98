//! Reference of `glsl/clip/clip_preprocess.comp`.

use crate::gpu::kernels::clip_preprocess::Push;

/// `clip_preprocess.comp`: forward, `dst[c][y][x] = (Σ wy·wx·src[iy][ix][c] - mean[c]) ·
/// inv_std[c]` over the taps of `clip::preprocess::Taps`; with `backward`, the transposed taps
/// from the planar `src` to the interleaved `dst`, without the mean.
pub fn clip_preprocess(
    backward: bool,
    src: &[f32],
    rows: &[u32],
    tap_index: &[u32],
    tap_weight: &[f32],
    dst: &mut [f32],
    push: &Push,
) {
    let (dw, dh, sw, sh) = (
        push.dst_width as usize,
        push.dst_height as usize,
        push.src_width as usize,
        push.src_height as usize,
    );
    let x_rows = push.x_rows as usize;
    let mean = if backward {
        [0.0; 3]
    } else {
        [push.mean0, push.mean1, push.mean2]
    };
    let inv_std = [push.inv_std0, push.inv_std1, push.inv_std2];
    for (i, out) in dst[..3 * dw * dh].iter_mut().enumerate() {
        let (c, y, x) = if backward {
            (i % 3, i / (3 * dw), (i / 3) % dw)
        } else {
            (i / (dw * dh), (i / dw) % dh, i % dw)
        };
        let mut acc = 0.0f32;
        for ty in rows[y] as usize..rows[y + 1] as usize {
            let sy = tap_index[ty] as usize;
            let mut row = 0.0f32;
            for tx in rows[x_rows + x] as usize..rows[x_rows + x + 1] as usize {
                let sx = tap_index[tx] as usize;
                let s = if backward {
                    (c * sh + sy) * sw + sx
                } else {
                    (sy * sw + sx) * 3 + c
                };
                row += tap_weight[tx] * src[s];
            }
            acc += tap_weight[ty] * row;
        }
        *out = (acc - mean[c]) * inv_std[c];
    }
}
