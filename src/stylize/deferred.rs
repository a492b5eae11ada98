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

impl ViewSamples {
    /// The samples of the (sorted) `regions`, and their indices here: the part of a view a
    /// step trains when its regions do not all fit on the GPU.
    pub(super) fn part(&self, regions: &[u32]) -> (ViewSamples, Vec<usize>) {
        let index: Vec<usize> = (0..self.region.len())
            .filter(|&i| regions.binary_search(&self.region[i]).is_ok())
            .collect();
        let part = ViewSamples {
            pixel: index.iter().map(|&i| self.pixel[i]).collect(),
            uv: index.iter().map(|&i| self.uv[i]).collect(),
            region: index.iter().map(|&i| self.region[i]).collect(),
        };
        (part, index)
    }
}

/// Sets the `offsets` entry of each region evaluated at the samples `index` of `s` (to
/// `evaluated`; `content` holds every sample's original colour): the mean of field minus
/// original over its samples there.
pub(super) fn learn_offsets(
    s: &ViewSamples,
    index: &[usize],
    evaluated: &[[f32; 3]],
    content: &[[f32; 3]],
    offsets: &mut [[f32; 3]],
) {
    let mut sums: std::collections::BTreeMap<u32, ([f64; 3], u32)> = Default::default();
    for (&i, z) in index.iter().zip(evaluated) {
        let (sum, n) = sums.entry(s.region[i]).or_default();
        (0..3).for_each(|c| sum[c] += (z[c] - content[i][c]) as f64);
        *n += 1;
    }
    for (r, (sum, n)) in sums {
        offsets[r as usize] = sum.map(|v| (v / n as f64) as f32);
    }
}

/// Every sample's colour for a view of which only the samples at `index` were evaluated, to
/// `evaluated`: the others are their original colour (`content`) shifted by their region's
/// entry of `offsets` (first updated by [`learn_offsets`]), where it stood when a step last
/// evaluated it. A region a wide view leaves out covers a few pixels, where a tint is what
/// shows of its style.
pub(super) fn fill_in(
    s: &ViewSamples,
    index: &[usize],
    evaluated: &[[f32; 3]],
    content: &[[f32; 3]],
    offsets: &mut [[f32; 3]],
) -> Vec<[f32; 3]> {
    learn_offsets(s, index, evaluated, content, offsets);
    let mut out: Vec<[f32; 3]> = (content.iter().zip(&s.region))
        .map(|(c, &r)| std::array::from_fn(|k| (c[k] + offsets[r as usize][k]).clamp(0.0, 1.0)))
        .collect();
    for (&i, z) in index.iter().zip(evaluated) {
        out[i] = *z;
    }
    out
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
/// weighs 1/k in its pixel, and padding samples carry no gradient, so they change nothing. They
/// repeat the first sample, so that they bring no region into the batch that it did not have.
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
    uv.resize(n, s.uv.first().copied().unwrap_or_default());
    region.resize(n, s.region.first().copied().unwrap_or_default());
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
    fn a_part_of_a_view_is_evaluated_and_the_rest_tinted_by_its_last_offset() {
        let s = ViewSamples {
            pixel: vec![0, 1, 2, 3],
            uv: vec![[0.1, 0.1], [0.2, 0.2], [0.3, 0.3], [0.4, 0.4]],
            region: vec![2, 0, 2, 1],
        };
        let (part, index) = s.part(&[0, 2]);
        assert_eq!(index, vec![0, 1, 2]);
        assert_eq!(part.region, vec![2, 0, 2]);
        assert_eq!(part.pixel, vec![0, 1, 2]);
        let content = [[0.5; 3], [0.2; 3], [0.3; 3], [0.9; 3]];
        let evaluated = [[0.6, 0.5, 0.5], [0.1, 0.2, 0.2], [0.4, 0.3, 0.3]];
        let mut offsets = vec![[0.0; 3], [0.25, 0.0, -0.5], [9.0; 3]];
        let out = fill_in(&s, &index, &evaluated, &content, &mut offsets);
        // The evaluated samples keep their colours; region 1's sample is its content shifted
        // by its offset, clamped to [0, 1].
        assert_eq!(&out[..3], &evaluated[..]);
        for (got, want) in out[3].iter().zip([1.0, 0.9, 0.4]) {
            assert!((got - want).abs() < 1e-6, "{:?}", out[3]);
        }
        // Region 2's offset is the mean of (0.1, 0, 0) and (0.1, 0, 0); region 0's, (-0.1, 0, 0).
        for (got, want) in offsets[2].iter().zip([0.1, 0.0, 0.0]) {
            assert!((got - want).abs() < 1e-6, "{:?}", offsets[2]);
        }
        assert!((offsets[0][0] + 0.1).abs() < 1e-6);
        assert_eq!(offsets[1], [0.25, 0.0, -0.5]);
    }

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
