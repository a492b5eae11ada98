//! References of the matting Laplacian kernels, `glsl/loss/matting_stats.comp` and
//! `glsl/loss/matting_lz.comp`, with their loop structure. Images are interleaved `[H][W][3]`.

/// `matting_stats.comp`: per window centre, the mean of `content` and the inverse M of the
/// Cholesky factor of its covariance plus `eps`/9, as `[H][W][μ 3, M (00, 10, 11, 20, 21, 22)]`;
/// zeros where the 3×3 window leaves the image.
pub fn matting_stats(content: &[f32], width: usize, height: usize, eps: f32) -> Vec<f32> {
    let colour = |x: usize, y: usize| -> [f32; 3] {
        let i = (y * width + x) * 3;
        [content[i], content[i + 1], content[i + 2]]
    };
    let mut stats = vec![0.0; width * height * 9];
    for p in 0..width * height {
        let (x, y) = (p % width, p / width);
        if !(x >= 1 && y >= 1 && x + 1 < width && y + 1 < height) {
            continue;
        }
        let mut mean = [0.0f32; 3];
        for j in 0..9 {
            let c = colour(x + j % 3 - 1, y + j / 3 - 1);
            (0..3).for_each(|k| mean[k] += c[k]);
        }
        mean = mean.map(|m| m / 9.0);
        let (mut diag, mut off) = ([0.0f32; 3], [0.0f32; 3]);
        for j in 0..9 {
            let c = colour(x + j % 3 - 1, y + j / 3 - 1);
            let d: [f32; 3] = std::array::from_fn(|k| c[k] - mean[k]);
            (0..3).for_each(|k| diag[k] += d[k] * d[k]);
            off[0] += d[0] * d[1];
            off[1] += d[0] * d[2];
            off[2] += d[1] * d[2];
        }
        let reg = eps / 9.0;
        let (a, b, c) = (diag[0] / 9.0 + reg, off[0] / 9.0, off[1] / 9.0);
        let (d, e, f) = (diag[1] / 9.0 + reg, off[2] / 9.0, diag[2] / 9.0 + reg);
        // Cholesky factor G, pivots clamped to ε/9, and M = G⁻¹.
        let g00 = a.sqrt();
        let (g10, g20) = (b / g00, c / g00);
        let g11 = (d - g10 * g10).max(reg).sqrt();
        let g21 = (e - g10 * g20) / g11;
        let g22 = (f - g20 * g20 - g21 * g21).max(reg).sqrt();
        let (m00, m11, m22) = (1.0 / g00, 1.0 / g11, 1.0 / g22);
        let m10 = -g10 * m00 * m11;
        let m21 = -g21 * m11 * m22;
        let m20 = -(g20 * m00 + g21 * m10) * m22;
        let s = [mean[0], mean[1], mean[2], m00, m10, m11, m20, m21, m22];
        stats[p * 9..][..9].copy_from_slice(&s);
    }
    stats
}

/// How `matting_lz` writes its gradient: `scale`·(L z), added to what is there with
/// `accumulate` (the kernel's push constants).
#[derive(Clone, Copy, Debug)]
pub struct LzWrite {
    /// Factor on `L z` in the written gradient: 2·weight for the term weight·zᵀLz.
    pub scale: f32,
    /// Add to `grad`'s current contents instead of overwriting them.
    pub accumulate: bool,
}

/// `matting_lz.comp`: grad (+)= scale·(L z) and terms = z·(L z) per pixel and channel, from the
/// `width`×`height` content image and its [`matting_stats`].
pub fn matting_lz(
    (content, stats, z): (&[f32], &[f32], &[f32]),
    grad: &mut [f32],
    terms: &mut [f32],
    [width, height]: [usize; 2],
    LzWrite { scale, accumulate }: LzWrite,
) {
    let load3 = |img: &[f32], x: usize, y: usize| -> [f32; 3] {
        let i = (y * width + x) * 3;
        [img[i], img[i + 1], img[i + 2]]
    };
    for p in 0..width * height {
        let (x, y) = (p % width, p / width);
        let (ci, zi) = (load3(content, x, y), load3(z, x, y));
        let mut lz = [0.0f32; 3];
        for k in 0..9 {
            let cx = x as i64 + (k % 3) as i64 - 1;
            let cy = y as i64 + (k / 3) as i64 - 1;
            if cx < 1 || cy < 1 || cx + 1 >= width as i64 || cy + 1 >= height as i64 {
                continue;
            }
            let (cx, cy) = (cx as usize, cy as usize);
            let s = &stats[(cy * width + cx) * 9..][..9];
            let mean = [s[0], s[1], s[2]];
            let whiten = |c: [f32; 3]| -> [f32; 3] {
                let d: [f32; 3] = std::array::from_fn(|r| c[r] - mean[r]);
                [
                    s[3] * d[0],
                    s[4] * d[0] + s[5] * d[1],
                    s[6] * d[0] + s[7] * d[1] + s[8] * d[2],
                ]
            };
            let wi = whiten(ci);
            let mut z_mean = [0.0f32; 3];
            // v[ch][row]: Σ_j w_j[row] z_j[ch].
            let mut v = [[0.0f32; 3]; 3];
            for j in 0..9 {
                let (jx, jy) = (cx + j % 3 - 1, cy + j / 3 - 1);
                let zj = load3(z, jx, jy);
                let wj = whiten(load3(content, jx, jy));
                for ch in 0..3 {
                    z_mean[ch] += zj[ch];
                    (0..3).for_each(|r| v[ch][r] += wj[r] * zj[ch]);
                }
            }
            for ch in 0..3 {
                let proj: f32 = (0..3).map(|r| wi[r] * v[ch][r]).sum();
                lz[ch] += zi[ch] - z_mean[ch] / 9.0 - proj / 9.0;
            }
        }
        for ch in 0..3 {
            let i = p * 3 + ch;
            let g = scale * lz[ch];
            grad[i] = if accumulate { grad[i] } else { 0.0 } + g;
            terms[i] = zi[ch] * lz[ch];
        }
    }
}
