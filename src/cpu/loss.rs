//! References of the loss kernels in `glsl/loss/`.

/// `content_mse.comp`: grad = scale·(feat − target), sq = (feat − target)².
pub fn content_mse(
    feat: &[f32],
    target: &[f32],
    grad: &mut [f32],
    sq: &mut [f32],
    scale: f32,
    accumulate: bool,
) {
    for i in 0..feat.len() {
        let d = feat[i] - target[i];
        grad[i] = if accumulate { grad[i] } else { 0.0 } + scale * d;
        sq[i] = d * d;
    }
}

/// Per-channel mean and σ = sqrt(var + eps) of [channels][pixels] features, in f64.
pub fn mean_std(feat: &[f32], channels: usize, pixels: usize, eps: f32) -> Vec<[f32; 2]> {
    (0..channels)
        .map(|c| {
            let xs = &feat[c * pixels..(c + 1) * pixels];
            let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / pixels as f64;
            let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / pixels as f64;
            [mean as f32, (var + eps as f64).sqrt() as f32]
        })
        .collect()
}

/// `style_meanstd_bwd.comp`, with the moments computed here rather than by the reduction.
#[allow(clippy::too_many_arguments)]
pub fn style_meanstd_bwd(
    feat: &[f32],
    target: &[[f32; 2]],
    grad: &mut [f32],
    channels: usize,
    pixels: usize,
    scale: f32,
    eps: f32,
    accumulate: bool,
) {
    let stats = mean_std(feat, channels, pixels, eps);
    let inv_n = 1.0 / pixels as f32;
    for c in 0..channels {
        let [mean, sigma] = stats[c];
        for p in 0..pixels {
            let i = c * pixels + p;
            let g = scale
                * inv_n
                * ((mean - target[c][0]) + (sigma - target[c][1]) * (feat[i] - mean) / sigma);
            grad[i] = if accumulate { grad[i] } else { 0.0 } + g;
        }
    }
}

/// The mean/std style term of one tap: Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)².
pub fn style_meanstd(stats: &[[f32; 2]], target: &[[f32; 2]]) -> f64 {
    let sum: f64 = stats
        .iter()
        .zip(target)
        .map(|(s, t)| (s[0] as f64 - t[0] as f64).powi(2) + (s[1] as f64 - t[1] as f64).powi(2))
        .sum();
    sum
}

/// G = F·Fᵀ / pixels of [channels][pixels] features, accumulated in f64.
pub fn gram(feat: &[f32], channels: usize, pixels: usize) -> Vec<f32> {
    let mut g = vec![0.0; channels * channels];
    for i in 0..channels {
        for j in 0..channels {
            let (a, b) = (&feat[i * pixels..][..pixels], &feat[j * pixels..][..pixels]);
            let dot: f64 = a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum();
            g[i * channels + j] = (dot / pixels as f64) as f32;
        }
    }
    g
}

/// `gram_diff.comp`: diff = scale·(raw·inv_pixels − target), sq = (raw·inv_pixels − target)².
pub fn gram_diff(
    raw: &[f32],
    target: &[f32],
    diff: &mut [f32],
    sq: &mut [f32],
    inv_pixels: f32,
    scale: f32,
) {
    for i in 0..raw.len() {
        let d = raw[i] * inv_pixels - target[i];
        diff[i] = scale * d;
        sq[i] = d * d;
    }
}

/// `masked_moments.comp`: (Σw, mean, M2) of each row of [rows][n] values with column weights,
/// two-pass in f64.
pub fn masked_moments(src: &[f32], weight: &[f32], rows: usize, n: usize) -> Vec<[f32; 3]> {
    (0..rows)
        .map(|r| {
            let xs = &src[r * n..(r + 1) * n];
            let sum_w: f64 = weight.iter().map(|&w| w as f64).sum();
            if sum_w == 0.0 {
                return [0.0; 3];
            }
            let mean = xs
                .iter()
                .zip(weight)
                .map(|(&x, &w)| w as f64 * x as f64)
                .sum::<f64>()
                / sum_w;
            let m2: f64 = xs
                .iter()
                .zip(weight)
                .map(|(&x, &w)| w as f64 * (x as f64 - mean).powi(2))
                .sum();
            [sum_w as f32, mean as f32, m2 as f32]
        })
        .collect()
}

/// Per-channel weighted mean and σ = sqrt(weighted var + eps) of [channels][pixels] features.
pub fn mean_std_masked(
    feat: &[f32],
    weight: &[f32],
    channels: usize,
    pixels: usize,
    eps: f32,
) -> Vec<[f32; 2]> {
    masked_moments(feat, weight, channels, pixels)
        .iter()
        .map(|&[sum_w, mean, m2]| {
            [
                mean,
                ((m2 as f64 / sum_w as f64) + eps as f64).sqrt() as f32,
            ]
        })
        .collect()
}

/// `content_mse_masked.comp`: grad = scale·w[p]·(feat − target), sq = (feat − target)² over
/// [channels][positions] features.
pub fn content_mse_masked(
    feat: &[f32],
    target: &[f32],
    weight: &[f32],
    grad: &mut [f32],
    sq: &mut [f32],
    scale: f32,
    accumulate: bool,
) {
    let positions = weight.len();
    for i in 0..feat.len() {
        let d = feat[i] - target[i];
        grad[i] = if accumulate { grad[i] } else { 0.0 } + scale * weight[i % positions] * d;
        sq[i] = d * d;
    }
}

/// `style_meanstd_masked_bwd.comp`, with the weighted moments computed here.
#[allow(clippy::too_many_arguments)]
pub fn style_meanstd_masked_bwd(
    feat: &[f32],
    weight: &[f32],
    target: &[[f32; 2]],
    grad: &mut [f32],
    channels: usize,
    pixels: usize,
    scale: f32,
    eps: f32,
    accumulate: bool,
) {
    let moments = masked_moments(feat, weight, channels, pixels);
    for c in 0..channels {
        let [sum_w, mean, m2] = moments[c];
        let sigma = (m2 / sum_w + eps).sqrt();
        for (p, &w) in weight.iter().enumerate().take(pixels) {
            let i = c * pixels + p;
            let g = scale * w / sum_w
                * ((mean - target[c][0]) + (sigma - target[c][1]) * (feat[i] - mean) / sigma);
            grad[i] = if accumulate { grad[i] } else { 0.0 } + g;
        }
    }
}

/// `mask_features.comp`: out = feat · w[p] over [channels][positions] features.
pub fn mask_features(feat: &[f32], weight: &[f32], out: &mut [f32]) {
    for i in 0..feat.len() {
        out[i] = feat[i] * weight[i % weight.len()];
    }
}
