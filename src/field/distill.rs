//! Distillation (the paper's L_tex): the field learns to reproduce textures. `stylize` distils
//! every region of a scene over its UV charts; `field fit` is the one-region case over a whole
//! image or atlas store. Both run [`distill`] and measure [`psnr`].

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::field::{Batch, Trainer};
use crate::render::sampler::{ColourSpace, Texels};
use crate::scene::Wrap;

/// One texel distillation can draw: its region, column and row, and its texture's size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Texel {
    /// Region (texture) the texel belongs to.
    pub region: u32,
    /// Column, in texels from the texture's left edge.
    pub x: u32,
    /// Row, in texels from the texture's first stored row (v = 0).
    pub y: u32,
    /// Width of the region's texture in texels.
    pub width: u32,
    /// Height of the region's texture in texels.
    pub height: u32,
}

impl Texel {
    /// Texel `k` of one `width`×`height` image numbered row after row, as region 0.
    pub fn row_major(k: u64, width: u32, height: u32) -> Texel {
        Texel {
            region: 0,
            x: (k % width as u64) as u32,
            y: (k / width as u64) as u32,
            width,
            height,
        }
    }

    /// The UV of the texel's centre.
    pub fn centre(&self) -> [f32; 2] {
        [
            (self.x as f32 + 0.5) / self.width as f32,
            (self.y as f32 + 0.5) / self.height as f32,
        ]
    }
}

/// What a field is distilled from: a numbered set of texels over one or more regions, numbered
/// region after region (so that a run of regions is a run of texels).
pub trait DistillSource {
    /// How many texels there are, over every region.
    fn texel_count(&self) -> u64;

    /// Texel `k` of `0..texel_count()`.
    fn texel(&self, k: u64) -> Texel;

    /// The filtered texture colours at each (uv, region): what a step trains towards.
    fn targets(&mut self, uv: &[[f32; 2]], region: &[u32], out: &mut [[f32; 3]]) -> Result<()>;

    /// The stored colours of texels `ks`, in that order: what [`psnr`] compares against.
    fn stored(&mut self, ks: &[u64]) -> Result<Vec<[f32; 3]>>;

    /// Which texels [`psnr`] measures on, in order: every one up to `max`, else about `max`
    /// of them, one drawn (seeded) from each run of as many texels: as even as a fixed stride,
    /// which read the demo city's atlases 0.5 dB above a million of their texels, and without
    /// its bias. A source whose texels are costly to reach out of order picks others.
    fn psnr_texels(&self, max: usize, seed: u64) -> Vec<u64> {
        let n = self.texel_count();
        let run = n.div_ceil(max.max(1) as u64).max(1);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        (0..n)
            .step_by(run as usize)
            .map(|k| k + rng.gen_range(0..run.min(n - k)))
            .collect()
    }
}

/// Every texel of one image in memory, filtered under `wrap` in stored values: the one-region
/// source of `field fit`.
pub struct ImageTexels {
    /// The image's texels, row-major, as stored (an sRGB-encoded image stays encoded).
    pub texels: Texels,
    /// Wrap modes along u and v, folding a bilinear lookup's neighbours back across an edge.
    pub wrap: [Wrap; 2],
}

impl DistillSource for ImageTexels {
    fn texel_count(&self) -> u64 {
        self.texels.rgb.len() as u64
    }

    fn texel(&self, k: u64) -> Texel {
        Texel::row_major(k, self.texels.width, self.texels.height)
    }

    fn targets(&mut self, uv: &[[f32; 2]], _region: &[u32], out: &mut [[f32; 3]]) -> Result<()> {
        for (o, &p) in out.iter_mut().zip(uv) {
            *o = self.texels.sample(p, self.wrap, ColourSpace::Stored);
        }
        Ok(())
    }

    fn stored(&mut self, ks: &[u64]) -> Result<Vec<[f32; 3]>> {
        Ok(ks.iter().map(|&k| self.texels.rgb[k as usize]).collect())
    }
}

/// How long a distillation runs and when it stops early.
#[derive(Clone, Copy, Debug)]
pub struct DistillConfig {
    /// The step budget; a run resumed at step `s` takes the steps `s..steps`.
    pub steps: u32,
    /// Stop once the PSNR reaches this many dB, measured every `check_every` steps and at the
    /// last on `check_texels` texels; `None` takes every step.
    pub psnr_target: Option<f64>,
    /// Steps between PSNR checks (0 counts as 1); unused when `psnr_target` is `None`.
    pub check_every: u32,
    /// About how many texels each PSNR check measures on (see [`DistillSource::psnr_texels`]).
    pub check_texels: usize,
    /// Seeds each step's sample draw (with the step) and the choice of PSNR texels.
    pub seed: u64,
}

/// Where a distillation stands after a step.
#[derive(Clone, Copy, Debug)]
pub struct DistillStep {
    /// Steps done so far (1 after the first).
    pub step: u32,
    /// The PSNR measured after this step, if one was.
    pub psnr_db: Option<f64>,
}

/// Runs distillation steps `from..cfg.steps` on `trainer`'s batch size, and after each one calls
/// `after` (progress, checkpoints). Each step's samples are seeded by the step, so that a resumed
/// run draws what an uninterrupted one would have. Returns the steps done.
pub fn distill(
    trainer: &mut Trainer,
    source: &mut dyn DistillSource,
    cfg: &DistillConfig,
    from: u32,
    after: &mut dyn FnMut(&mut Trainer, DistillStep) -> Result<()>,
) -> Result<u32> {
    let total = source.texel_count();
    if total == 0 {
        return Err(Error::InvalidInput(
            "nothing to distil: the UV charts cover no texel of any texture".into(),
        ));
    }
    let n = trainer.batch_size() as usize;
    // A field larger than the GPU holds is distilled one group of regions per step, the groups
    // in turn, so that a step never pages; a field that fits draws from every texel.
    let groups: Vec<std::ops::Range<u64>> = if trainer.holds_all() {
        std::iter::once(0..total).collect()
    } else {
        let first = |region: u32| first_texel(source, region);
        trainer
            .region_groups()
            .into_iter()
            .map(|g| first(g.start)..first(g.end))
            .filter(|texels| !texels.is_empty())
            .collect()
    };
    let (mut uv, mut region, mut target) = (vec![[0.0; 2]; n], vec![0u32; n], vec![[0.0; 3]; n]);
    let mut step = from;
    while step < cfg.steps {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ (0xd157 << 32) ^ step as u64);
        let texels = groups[step as usize % groups.len()].clone();
        for (p, r) in uv.iter_mut().zip(region.iter_mut()) {
            // Every texel is equally likely, whatever its texture's size, and so is every point
            // inside it: the field learns between texel centres too.
            let t = source.texel(rng.gen_range(texels.clone()));
            *p = [
                (t.x as f32 + rng.gen::<f32>()) / t.width as f32,
                (t.y as f32 + rng.gen::<f32>()) / t.height as f32,
            ];
            *r = t.region;
        }
        source.targets(&uv, &region, &mut target)?;
        trainer.step(&Batch {
            uv: &uv,
            region: &region,
            target: &target,
            ranges: &[],
        })?;
        step += 1;
        let check = cfg.psnr_target.is_some()
            && (step == cfg.steps || step.is_multiple_of(cfg.check_every.max(1)));
        let psnr_db = if check {
            Some(psnr(trainer, source, cfg.check_texels, cfg.seed)?.db)
        } else {
            None
        };
        after(trainer, DistillStep { step, psnr_db })?;
        if let (Some(db), Some(target)) = (psnr_db, cfg.psnr_target) {
            if db >= target {
                break;
            }
        }
    }
    Ok(step)
}

/// The first texel of `region` or a later one (the source numbers texels region after region).
fn first_texel(source: &dyn DistillSource, region: u32) -> u64 {
    let (mut lo, mut hi) = (0, source.texel_count());
    while lo < hi {
        let mid = lo + (hi - lo) / 2;
        if source.texel(mid).region < region {
            lo = mid + 1;
        } else {
            hi = mid;
        }
    }
    lo
}

/// A PSNR and the texels it was measured on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Psnr {
    /// Peak signal-to-noise ratio in dB, over the three channels (peak 1; at most 120).
    pub db: f64,
    /// Texels it was measured on.
    pub texels: usize,
}

/// The field's PSNR against the stored colours at the centres of [`DistillSource::psnr_texels`]
/// (at most about `max` of them), with colours in [0, 1] (peak 1).
pub fn psnr(
    trainer: &mut Trainer,
    source: &mut dyn DistillSource,
    max: usize,
    seed: u64,
) -> Result<Psnr> {
    let ks = source.psnr_texels(max, seed);
    let want = source.stored(&ks)?;
    let chunk = trainer.batch_size() as usize;
    let mut se = 0f64;
    for (ks, want) in ks.chunks(chunk).zip(want.chunks(chunk)) {
        let texels: Vec<Texel> = ks.iter().map(|&k| source.texel(k)).collect();
        let uv: Vec<[f32; 2]> = texels.iter().map(Texel::centre).collect();
        let region: Vec<u32> = texels.iter().map(|t| t.region).collect();
        let got = trainer.forward(&uv, &region)?;
        for (g, w) in got.iter().zip(want) {
            se += (0..3)
                .map(|c| (g[c] as f64 - w[c] as f64).powi(2))
                .sum::<f64>();
        }
    }
    Ok(Psnr {
        db: psnr_db(se / (3 * ks.len()).max(1) as f64),
        texels: ks.len(),
    })
}

/// PSNR in dB of a mean squared error on colours in [0, 1]; a perfect match reads 120 dB.
pub fn psnr_db(mse: f64) -> f64 {
    10.0 * (1.0 / mse.max(1e-12)).log10()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two regions of 3×1 and 2×2 texels, numbered region after region.
    struct Two;

    impl DistillSource for Two {
        fn texel_count(&self) -> u64 {
            7
        }
        fn texel(&self, k: u64) -> Texel {
            let (region, i, width, height) = if k < 3 {
                (0, k, 3, 1)
            } else {
                (1, k - 3, 2, 2)
            };
            Texel {
                region,
                x: (i % width as u64) as u32,
                y: (i / width as u64) as u32,
                width,
                height,
            }
        }
        fn targets(&mut self, _: &[[f32; 2]], region: &[u32], out: &mut [[f32; 3]]) -> Result<()> {
            for (o, &r) in out.iter_mut().zip(region) {
                *o = [r as f32; 3];
            }
            Ok(())
        }
        fn stored(&mut self, ks: &[u64]) -> Result<Vec<[f32; 3]>> {
            Ok(ks.iter().map(|&k| [k as f32; 3]).collect())
        }
    }

    #[test]
    fn psnr_texels_spread_evenly_over_every_region() {
        assert_eq!(Two.psnr_texels(100, 0), (0..7).collect::<Vec<_>>());
        let drawn: Vec<Vec<u64>> = (0..20).map(|seed| Two.psnr_texels(3, seed)).collect();
        for ks in &drawn {
            assert!(
                ks.len() == 3 && ks[0] < 3 && (3..6).contains(&ks[1]) && ks[2] == 6,
                "{ks:?}"
            );
        }
        assert_eq!(drawn[4], Two.psnr_texels(3, 4));
        assert!(drawn.iter().any(|ks| ks != &drawn[0]), "the seed draws");
        let t = Two.texel(6);
        assert_eq!((t.region, t.x, t.y), (1, 1, 1));
        assert_eq!(t.centre(), [0.75, 0.75]);
        assert_eq!(Two.texel(2).centre(), [2.5 / 3.0, 0.5]);
    }

    #[test]
    fn first_texel_finds_each_region_start() {
        assert_eq!(first_texel(&Two, 0), 0);
        assert_eq!(first_texel(&Two, 1), 3);
        assert_eq!(first_texel(&Two, 2), 7);
    }

    #[test]
    fn targets_and_stored_follow_the_source() {
        let mut out = [[0.0; 3]; 2];
        Two.targets(&[[0.5; 2]; 2], &[0, 1], &mut out).unwrap();
        assert_eq!(out, [[0.0; 3], [1.0; 3]]);
        assert_eq!(Two.stored(&[4]).unwrap(), vec![[4.0; 3]]);
    }

    #[test]
    fn image_texels_run_row_after_row() {
        let texels = Texels {
            width: 3,
            height: 2,
            rgb: (0..6).map(|i| [i as f32; 3]).collect(),
        };
        let mut s = ImageTexels {
            texels,
            wrap: [Wrap::ClampToEdge; 2],
        };
        assert_eq!(s.texel_count(), 6);
        assert_eq!(s.texel(4), Texel::row_major(4, 3, 2));
        assert_eq!((s.texel(4).x, s.texel(4).y), (1, 1));
        assert_eq!(s.stored(&[5, 0]).unwrap(), vec![[5.0; 3], [0.0; 3]]);
        let mut out = [[0.0; 3]];
        s.targets(&[s.texel(4).centre()], &[0], &mut out).unwrap();
        assert_eq!(out, [[4.0; 3]]);
    }

    #[test]
    fn psnr_db_of_known_errors() {
        assert!((psnr_db(0.01) - 20.0).abs() < 1e-12);
        assert!((psnr_db(1e-4) - 40.0).abs() < 1e-12);
        assert_eq!(psnr_db(0.0), 120.0);
    }
}
