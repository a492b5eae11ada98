//! A region's original texture out of core, sampled under its own wrap modes, and the texels its
//! UV charts use (what distillation samples and its PSNR is measured on).

use std::fs::File;
use std::io::Write;
use std::path::Path;

use memmap2::Mmap;

use crate::bake::charts::{chart_mask, UvTriangle};
use crate::error::{Error, Result};
use crate::field::{DistillSource, Texel};
use crate::render::sampler::{bilinear, ColourSpace};
use crate::scene::Wrap;

/// One region's original texture in a memory-mapped cache file: its 8-bit RGBA texels and its
/// chart texels, sampled as the scene's sampler would.
pub struct RegionTexture {
    /// Width in texels.
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// The sampler's wrap modes in u and v.
    pub wrap: [Wrap; 2],
    /// The texels as stored (8-bit RGBA, row-major), then the indices of the texels whose
    /// centres lie in some UV triangle of this region (u32), in a cache file the OS pages in
    /// and out: a scene's textures are never all decoded in memory at once.
    map: Mmap,
    charts: usize,
}

impl RegionTexture {
    /// Writes `img` and its chart texels to the cache file `cache` (created or replaced) and
    /// maps it.
    pub fn new(
        img: &image::RgbaImage,
        wrap: [Wrap; 2],
        triangles: &[UvTriangle],
        cache: &Path,
    ) -> Result<RegionTexture> {
        let (width, height) = img.dimensions();
        let mask = chart_mask(triangles, width, height);
        let charts: Vec<u32> = (0..mask.len() as u32)
            .filter(|&i| mask[i as usize])
            .collect();
        crate::io::write_atomic(cache, |f| {
            f.write_all(img.as_raw())?;
            f.write_all(bytemuck::cast_slice(&charts))
        })?;
        let file = File::open(cache).map_err(|e| Error::io(cache, e))?;
        // SAFETY: the cache file is this texture's own, written above and never changed while
        // mapped (a later run replaces it by a rename, which leaves this mapping intact).
        let map = unsafe { Mmap::map(&file) }.map_err(|e| Error::io(cache, e))?;
        Ok(RegionTexture {
            width,
            height,
            wrap,
            map,
            charts: charts.len(),
        })
    }

    fn texels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Texel `i`'s RGB in \[0,1\], as stored (sRGB-encoded values; nothing is linearised, so the
    /// field, the losses and the baked texture all see the same numbers).
    pub fn rgb(&self, i: usize) -> [f32; 3] {
        let p = &self.map[i * 4..i * 4 + 3];
        [0, 1, 2].map(|c| p[c] as f32 / 255.0)
    }

    /// Texel `i`'s alpha as stored, carried over to the baked texture unchanged.
    pub fn alpha(&self, i: usize) -> u8 {
        self.map[i * 4 + 3]
    }

    /// Texels whose centres lie in some UV triangle of this region, in increasing order.
    pub fn charts(&self) -> &[u32] {
        let at = self.texels() * 4;
        bytemuck::cast_slice(&self.map[at..at + self.charts * 4])
    }

    /// Drops this texture's pages from the process once a pass over it is done: they stay in
    /// the cache file (and the OS's page cache) and fault back in when next read, so the
    /// process's resident memory holds the textures one pass touches, not every texture it
    /// has ever read.
    pub fn release(&self) {
        // SAFETY: the map is a read-only mapping of a file nothing writes while it is mapped
        // (see `new`), so dropped pages refill with the same bytes and no slice borrowed from
        // the map sees a change. A failure only leaves the pages resident.
        let _ = unsafe {
            self.map
                .unchecked_advise(memmap2::UncheckedAdvice::DontNeed)
        };
    }

    /// The chart texels as a mask over the texture, as [`chart_mask`] made it.
    pub fn chart_mask(&self) -> Vec<bool> {
        let mut mask = vec![false; self.texels()];
        for &i in self.charts() {
            mask[i as usize] = true;
        }
        mask
    }

    /// The UV folded into \[0,1\]² as the sampler folds it: the point the field is asked about.
    pub fn fold(&self, uv: [f32; 2]) -> [f32; 2] {
        [self.wrap[0].fold_uv(uv[0]), self.wrap[1].fold_uv(uv[1])]
    }

    /// The bilinear colour at `uv` under the texture's wrap modes, in stored values: the
    /// numbers the field learns and the losses compare.
    pub fn sample(&self, uv: [f32; 2]) -> [f32; 3] {
        self.sample_in(uv, ColourSpace::Stored)
    }

    /// The bilinear colour at `uv` under the texture's wrap modes, filtered in `space` (the
    /// previews filter in linear light, as `stylecity render` does).
    pub fn sample_in(&self, uv: [f32; 2], space: ColourSpace) -> [f32; 3] {
        bilinear(
            |i| self.rgb(i),
            [self.width, self.height],
            uv,
            self.wrap,
            space,
        )
    }
}

/// Releases ([`RegionTexture::release`]) each of `textures` that `regions` names, once: what a
/// batch read, so that a pass over a large scene keeps only one batch's pages.
pub fn release(textures: &[RegionTexture], regions: impl Iterator<Item = usize>) {
    let mut done = vec![false; textures.len()];
    for r in regions {
        if !std::mem::replace(&mut done[r], true) {
            textures[r].release();
        }
    }
}

/// The chart texels of every region, numbered region after region: what `stylize` distils from.
pub struct ChartTexels<'a> {
    textures: &'a [RegionTexture],
    /// Chart texels in the regions up to and including each one.
    cumulative: Vec<u64>,
}

impl<'a> ChartTexels<'a> {
    /// Numbers the chart texels of `textures`, region 0's first.
    pub fn new(textures: &'a [RegionTexture]) -> Self {
        let cumulative = textures
            .iter()
            .scan(0u64, |total, t| {
                *total += t.charts().len() as u64;
                Some(*total)
            })
            .collect();
        ChartTexels {
            textures,
            cumulative,
        }
    }

    /// The region of texel `k` and the index of its texel in that region's texture.
    fn locate(&self, k: u64) -> (usize, u32) {
        let r = self.cumulative.partition_point(|&c| c <= k);
        let before = if r == 0 { 0 } else { self.cumulative[r - 1] };
        (r, self.textures[r].charts()[(k - before) as usize])
    }
}

impl DistillSource for ChartTexels<'_> {
    fn texel_count(&self) -> u64 {
        self.cumulative.last().copied().unwrap_or(0)
    }

    fn texel(&self, k: u64) -> Texel {
        let (r, i) = self.locate(k);
        let t = &self.textures[r];
        Texel {
            region: r as u32,
            x: i % t.width,
            y: i / t.width,
            width: t.width,
            height: t.height,
        }
    }

    fn targets(&mut self, uv: &[[f32; 2]], region: &[u32], out: &mut [[f32; 3]]) -> Result<()> {
        for ((o, &p), &r) in out.iter_mut().zip(uv).zip(region) {
            *o = self.textures[r as usize].sample(p);
        }
        release(self.textures, region.iter().map(|&r| r as usize));
        Ok(())
    }

    fn stored(&mut self, ks: &[u64]) -> Result<Vec<[f32; 3]>> {
        let mut regions = Vec::with_capacity(ks.len());
        let rgb = ks
            .iter()
            .map(|&k| {
                let (r, i) = self.locate(k);
                regions.push(r);
                self.textures[r].rgb(i as usize)
            })
            .collect();
        release(self.textures, regions.into_iter());
        Ok(rgb)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2×2 checker whose charts are `triangle`, cached in `dir`.
    fn checker_with(dir: &Path, triangle: UvTriangle) -> RegionTexture {
        let img = image::RgbaImage::from_fn(2, 2, |x, y| {
            let v = if (x + y) % 2 == 0 { 255 } else { 0 };
            image::Rgba([v, v, v, 7])
        });
        let cache = dir.join(format!("{}.tex", dir.read_dir().unwrap().count()));
        RegionTexture::new(&img, [Wrap::Repeat; 2], &[triangle], &cache).unwrap()
    }

    fn checker(dir: &Path) -> RegionTexture {
        checker_with(dir, [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    }

    #[test]
    fn keeps_alpha_and_chart_texels() {
        let dir = tempfile::tempdir().unwrap();
        let t = checker(dir.path());
        assert_eq!((0..4).map(|i| t.alpha(i)).collect::<Vec<_>>(), vec![7; 4]);
        // The triangle's hypotenuse passes through the centres of texels 1 and 2.
        assert_eq!(t.charts(), &[0, 1, 2]);
        assert_eq!(t.chart_mask(), vec![true, true, true, false]);
        assert_eq!(t.sample([0.75, 0.75]), [1.0; 3]);
        let texels: Vec<_> = (0..4).map(|i| t.rgb(i)).collect();
        assert_eq!(texels, vec![[1.0; 3], [0.0; 3], [0.0; 3], [1.0; 3]]);
        // Released pages read back the same.
        t.release();
        assert_eq!(t.sample([0.75, 0.75]), [1.0; 3]);
        assert_eq!(t.alpha(3), 7);
    }

    #[test]
    fn samples_and_folds_under_its_own_wrap_modes() {
        let dir = tempfile::tempdir().unwrap();
        let mut t = checker(dir.path());
        // Halfway across the repeat seam: the mean of the two edge texels.
        assert_eq!(t.sample([0.0, 0.25]), [0.5; 3]);
        assert_eq!(t.fold([1.25, -0.25]), [0.25, 0.75]);
        assert!(t.fold([-1e-9, 0.0])[0] < 1.0);
        t.wrap = [Wrap::ClampToEdge; 2];
        // At the left edge a clamped sampler reads only the edge texel.
        assert_eq!(t.sample([0.0, 0.25]), [1.0; 3]);
        assert_eq!(t.fold([1.5, -0.5]), [1.0, 0.0]);
        t.wrap = [Wrap::MirroredRepeat; 2];
        assert_eq!(t.fold([1.25, -0.25]), [0.75, 0.25]);
    }

    #[test]
    fn chart_texels_number_every_region_in_turn() {
        let dir = tempfile::tempdir().unwrap();
        let a = checker(dir.path());
        // A small triangle around texel 3's centre.
        let b = checker_with(dir.path(), [[0.7, 0.7], [0.8, 0.7], [0.75, 0.8]]);
        assert_eq!(b.charts(), &[3]);
        let textures = [a, b];
        let mut s = ChartTexels::new(&textures);
        assert_eq!(s.texel_count(), 4);
        let t = s.texel(3);
        assert_eq!((t.region, t.x, t.y, t.width, t.height), (1, 1, 1, 2, 2));
        assert_eq!(s.texel(1).x, 1);
        assert_eq!(
            s.stored(&[0, 1, 3]).unwrap(),
            vec![[1.0; 3], [0.0; 3], [1.0; 3]]
        );
        let mut out = [[0.5; 3]];
        s.targets(&[t.centre()], &[1], &mut out).unwrap();
        assert_eq!(out, [[1.0; 3]]);
        assert_eq!(ChartTexels::new(&[]).texel_count(), 0);
    }
}
