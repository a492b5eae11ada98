//! Deferred back-propagation (paper §3.2): a view is rendered once as a G-buffer, its foreground
//! samples query the field, the colours are composited over the sky into the image the losses
//! see, and the losses' per-pixel gradient is scattered back to the samples.

use crate::render::gbuffer::{GBuffer, BACKGROUND};
use crate::scene::texture::{release, RegionTexture};

use super::style::Rgb;

/// One foreground sample of a view: its pixel and the field query it makes.
pub(super) struct ViewSamples {
    pub pixel: Vec<u32>,
    pub uv: Vec<[f32; 2]>,
    pub region: Vec<u32>,
}

/// The foreground samples of a G-buffer, UVs wrapped as the sampler wraps them.
pub(super) fn view_samples(g: &GBuffer, textures: &[RegionTexture]) -> ViewSamples {
    let k = g.samples as usize;
    let mut s = ViewSamples {
        pixel: Vec::new(),
        uv: Vec::new(),
        region: Vec::new(),
    };
    for (i, (&r, &uv)) in g.region.iter().zip(&g.uv).enumerate() {
        if r != BACKGROUND {
            s.pixel.push((i / k) as u32);
            s.uv.push(textures[r as usize].fold(uv));
            s.region.push(r);
        }
    }
    s
}

/// A view image from per-sample colours: each pixel the mean of its k samples, the background
/// samples sky-coloured.
pub(super) fn compose(g: &GBuffer, s: &ViewSamples, colours: &[[f32; 3]], sky: [f32; 3]) -> Rgb {
    let (w, h, k) = (g.width, g.height, g.samples as f32);
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for _ in 0..w * h {
        data.extend_from_slice(&sky);
    }
    let mut fg = vec![0u32; (w * h) as usize];
    for &p in &s.pixel {
        fg[p as usize] += 1;
    }
    for (p, n) in fg.iter().enumerate() {
        if *n > 0 {
            let bg = (k - *n as f32) / k;
            for c in 0..3 {
                data[p * 3 + c] = sky[c] * bg;
            }
        }
    }
    for (&p, c) in s.pixel.iter().zip(colours) {
        for ch in 0..3 {
            data[p as usize * 3 + ch] += c[ch] / k;
        }
    }
    Rgb {
        width: w,
        height: h,
        data,
    }
}

/// The original textures' colour at each sample (`uv` of `region`), whose pages are released
/// after, so that views over a large scene keep one view's pages at a time.
pub(super) fn content_colours(
    uv: &[[f32; 2]],
    region: &[u32],
    textures: &[RegionTexture],
) -> Vec<[f32; 3]> {
    let colours = (uv.iter().zip(region))
        .map(|(&uv, &r)| textures[r as usize].sample(uv))
        .collect();
    release(textures, region.iter().map(|&r| r as usize));
    colours
}

/// dL/dz per pixel to dL/dcolour per sample, padded to a multiple of 4 samples: each sample
/// weighs 1/k in its pixel, and padding samples carry no gradient, so they change nothing.
pub(super) fn scatter(
    g: &GBuffer,
    s: &ViewSamples,
    pixel_grad: &[f32],
) -> (Vec<[f32; 2]>, Vec<u32>, Vec<[f32; 3]>) {
    let k = g.samples as f32;
    let n = s.pixel.len().div_ceil(4) * 4;
    let mut grad = vec![[0.0f32; 3]; n];
    for (gs, &p) in grad.iter_mut().zip(&s.pixel) {
        *gs = std::array::from_fn(|c| pixel_grad[p as usize * 3 + c] / k);
    }
    let (mut uv, mut region) = (s.uv.clone(), s.region.clone());
    uv.resize(n, [0.0, 0.0]);
    region.resize(n, 0);
    (uv, region, grad)
}

/// Whether any of a `width`×`height` coverage `mask` is left after `pools` 2×2 poolings that
/// floor odd sizes as VGG's do: foreground only in a row or column they drop is invisible to
/// a loss at that depth.
pub(super) fn survives_pooling(mask: &[f32], width: u32, height: u32, pools: u32) -> bool {
    let (mut m, mut w, mut h) = (mask.to_vec(), width as usize, height as usize);
    for _ in 0..pools {
        (m, w, h) = crate::loss::pool_mask2x2(&m, w, h);
    }
    m.iter().any(|&v| v > 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn foreground_in_dropped_rows_does_not_survive_pooling() {
        // 100 → 50 → 25 → 12: the third pooling drops row 24, which holds rows 96..99.
        let (w, h) = (100u32, 100u32);
        let mut mask = vec![0.0f32; (w * h) as usize];
        for x in 0..w as usize {
            mask[97 * w as usize + x] = 1.0;
        }
        assert!(survives_pooling(&mask, w, h, 2));
        assert!(!survives_pooling(&mask, w, h, 3));
        mask[95 * w as usize + 3] = 1.0;
        assert!(survives_pooling(&mask, w, h, 3));
        assert!(!survives_pooling(&[0.0; 16], 4, 4, 0));
    }
}
