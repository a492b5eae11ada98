//! Structure-matched, scale-adaptive style patches (paper §3.3, Eq. 3).
//!
//! The bank: the whole style image and random crops of it of varied sizes (each side drawn
//! between the smaller of 256 px and the image's side, and the image's side, so that the long
//! side is at least 256 px or the image's), cut at the image's native resolution and then each
//! resized so that its long side is the views' ([`Patch::scaled`]): the paper renders at 512²
//! against crops of at least 256 px, so its whole style image is about a view and a crop a
//! zoom of up to 2× or more. Kept at their native size against the 96-128² views of a small
//! run, every patch would be a zoom-out of 3-5×, whose VGG activations are about half a view's
//! at every style tap (README, "The loss convention"): the style term would then mostly lower
//! the views' contrast instead of moving their colours. Each patch
//! carries a self-similarity descriptor D = sim(F, Fᵀ): the cosine similarity between every pair
//! of cells of its VGG-19 relu3_1 features, the features first averaged over a fixed
//! [`GRID`]×[`GRID`] grid of cells so that patches and views of any size compare. The bank and
//! its descriptors are computed once per run; per view, [`nearest_patch`] picks the patch whose
//! descriptor is nearest the content view's (Eq. 3, in squared distance).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::imageops::FilterType;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gpu::Context;
use crate::loss::{PerceptualLoss, StyleStats, StyleTargets};
use crate::vgg::net::{Network, Tap};
use crate::vgg::weights::VggWeights;

use super::style::Rgb;

/// The shortest long side a style patch has (paper §3.3), unless the image itself is smaller.
pub const MIN_PATCH: u32 = 256;

/// Cells per side of the grid the descriptor's features are averaged over.
pub const GRID: usize = 8;

/// The tap the descriptor reads (the paper's l_d = 3).
const TAP: Tap = Tap::Relu3_1;

/// One style patch, with the class id of each of its pixels when the style image has labels.
#[derive(Clone, Debug, PartialEq)]
pub struct Patch {
    /// The patch's colours, RGB 0-1 as the image stores them (sRGB-encoded).
    pub rgb: Rgb,
    /// Class id of each pixel, row-major at the patch's size; `None` without style labels.
    pub labels: Option<Vec<u8>>,
}

/// A crop of the style image in pixels: column, row, width, height.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Crop {
    /// First column, counted from the left edge.
    pub x: u32,
    /// First row, counted from the top edge.
    pub y: u32,
    /// Columns it spans; `x + width` stays within what it crops.
    pub width: u32,
    /// Rows it spans; `y + height` stays within what it crops.
    pub height: u32,
}

/// The bank's crops of a `width`×`height` image: the whole image, then `count` random crops
/// whose sides lie between min(256, side) and the side. Seeded by `seed`, so that a resumed run
/// cuts the same bank.
pub fn crops(width: u32, height: u32, count: u32, seed: u64) -> Vec<Crop> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5717_1e00);
    let whole = Crop {
        x: 0,
        y: 0,
        width,
        height,
    };
    let mut out = vec![whole];
    for _ in 0..count {
        let cw = rng.gen_range(MIN_PATCH.min(width)..=width);
        let ch = rng.gen_range(MIN_PATCH.min(height)..=height);
        out.push(Crop {
            x: rng.gen_range(0..=width - cw),
            y: rng.gen_range(0..=height - ch),
            width: cw,
            height: ch,
        });
    }
    out
}

/// The patch `crop` of `style`, with the same crop of its `labels` (the image's size).
pub fn cut(style: &image::RgbImage, labels: Option<&image::GrayImage>, crop: Crop) -> Patch {
    let Crop {
        x,
        y,
        width,
        height,
    } = crop;
    let rgb = Rgb::from_image(&image::imageops::crop_imm(style, x, y, width, height).to_image());
    let labels = labels.map(|l| {
        image::imageops::crop_imm(l, x, y, width, height)
            .to_image()
            .into_raw()
    });
    Patch { rgb, labels }
}

impl Patch {
    /// The patch resized so that its long side is `long` pixels (its short side at least 16,
    /// what VGG-19's pools need): colours with a triangle filter, which widens with the
    /// reduction so that a downscale averages, labels by nearest pixel.
    pub fn scaled(&self, long: u32) -> Patch {
        let (w, h) = (self.rgb.width, self.rgb.height);
        let k = long as f64 / w.max(h) as f64;
        let side = |s: u32| ((s as f64 * k).round() as u32).max(16);
        let (nw, nh) = (side(w), side(h));
        use image::imageops::resize;
        let rgb = resize(&self.rgb.to_image(), nw, nh, FilterType::Triangle);
        let labels = self.labels.as_ref().map(|l| {
            let img = image::GrayImage::from_raw(w, h, l.clone()).expect("one label per pixel");
            resize(&img, nw, nh, FilterType::Nearest).into_raw()
        });
        Patch {
            rgb: Rgb::from_image(&rgb),
            labels,
        }
    }
}

/// The self-similarity descriptor of the `window` (in feature cells) of planar `[C][H][W]`
/// features `features` of `channels`×`height`×`width`: the window averaged over a `grid`×`grid`
/// grid of cells (a window narrower than the grid repeats its columns or rows), each cell's
/// feature vector normalised, and the grid²×grid² matrix of their dot products, row-major. A
/// cell whose features are all zero is similar to nothing (its row and column are 0).
pub fn self_similarity(
    features: &[f32],
    channels: usize,
    width: usize,
    height: usize,
    window: Crop,
    grid: usize,
) -> Vec<f32> {
    let (x0, y0) = (window.x as usize, window.y as usize);
    let (ww, wh) = (window.width as usize, window.height as usize);
    // The cell `i` of `n` over `len` features: [⌊i·len/n⌋, ⌊(i+1)·len/n⌋), never empty.
    let span = |i: usize, len: usize| {
        let a = i * len / grid;
        (a, ((i + 1) * len / grid).max(a + 1))
    };
    let mut cells = vec![0f32; grid * grid * channels];
    for gy in 0..grid {
        let (ya, yb) = span(gy, wh);
        for gx in 0..grid {
            let (xa, xb) = span(gx, ww);
            let cell = &mut cells[(gy * grid + gx) * channels..][..channels];
            for (c, v) in cell.iter_mut().enumerate() {
                let plane = &features[c * width * height..][..width * height];
                let mut sum = 0f64;
                for y in ya..yb {
                    let row = &plane[(y0 + y) * width + x0..][..ww];
                    sum += row[xa..xb].iter().map(|&f| f as f64).sum::<f64>();
                }
                *v = (sum / ((yb - ya) * (xb - xa)) as f64) as f32;
            }
            let norm = cell.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm > 0.0 {
                cell.iter_mut().for_each(|v| *v /= norm);
            }
        }
    }
    let n = grid * grid;
    let mut d = vec![0f32; n * n];
    for i in 0..n {
        for j in 0..n {
            let (a, b) = (
                &cells[i * channels..][..channels],
                &cells[j * channels..][..channels],
            );
            d[i * n + j] = a.iter().zip(b).map(|(p, q)| p * q).sum();
        }
    }
    d
}

/// The style image's part of a patch bank: its crops and their descriptors, the one pass of
/// VGG-19 over the whole style image at its native size that a bank costs (on lavapipe the
/// bulk of a short run's style set-up). A render-farm job makes it once (`job plan`, into
/// `JOB/style_bank.json`) and its shards load it ([`PatchBank::new`]) instead of each running
/// that pass again.
///
/// The file is JSON: `version` ([`StyleBank::VERSION`]), what it was made from (`style_crc`,
/// the CRC-32 of the style image's decoded RGB bytes, its `width` and `height`, the crop
/// `count` beside the whole image and the `seed`), then `crops` (`x`, `y`, `width`, `height`
/// in pixels, the whole image first) and `descriptors` (per crop, [`GRID`]⁴ floats, row-major,
/// as [`self_similarity`] gives them; JSON keeps every f32 exactly).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StyleBank {
    /// Format version, [`StyleBank::VERSION`] when written.
    pub version: u32,
    /// CRC-32 of the style image's decoded RGB bytes.
    pub style_crc: u32,
    /// Style image width in pixels.
    pub width: u32,
    /// Style image height in pixels.
    pub height: u32,
    /// Random crops beside the whole image.
    pub count: u32,
    /// Seed the crops were drawn with ([`crops`]).
    pub seed: u64,
    /// The whole image, then the `count` random crops, in style-image pixels.
    pub crops: Vec<Crop>,
    /// One self-similarity descriptor per crop, in `crops`' order: [`GRID`]⁴ floats each.
    pub descriptors: Vec<Vec<f32>>,
}

impl StyleBank {
    /// The bank file format this build writes and reads.
    pub const VERSION: u32 = 1;

    /// The crops of `style` (`count` beside the whole image, seeded by `seed`) and their
    /// descriptors: one relu3_1 pass over the whole image gives every crop's descriptor from
    /// its window of the features (cosine similarities of cells of a fixed grid, which the
    /// patches' resize leaves nearly as they are).
    pub fn describe(
        net: &Network,
        style: &image::RgbImage,
        count: u32,
        seed: u64,
    ) -> Result<StyleBank> {
        let (w, h) = style.dimensions();
        let rgb = Rgb::from_image(style);
        let (_, shape, features) = net
            .features(&rgb.data, w, h, &[TAP])?
            .pop()
            .ok_or_else(|| Error::InvalidInput("VGG returned no relu3_1 features".into()))?;
        let (fw, fh) = (shape.width, shape.height);
        let scale = 1u32 << TAP.pools();
        let crops = crops(w, h, count, seed);
        let descriptors = crops
            .iter()
            .map(|c| {
                // The crop's window of the features: what pooling floors, the window floors too.
                let (x, y) = ((c.x / scale).min(fw - 1), (c.y / scale).min(fh - 1));
                let window = Crop {
                    x,
                    y,
                    width: (c.width / scale).clamp(1, fw - x),
                    height: (c.height / scale).clamp(1, fh - y),
                };
                self_similarity(
                    &features,
                    shape.channels as usize,
                    fw as usize,
                    fh as usize,
                    window,
                    GRID,
                )
            })
            .collect();
        Ok(StyleBank {
            version: Self::VERSION,
            style_crc: crc32fast::hash(style.as_raw()),
            width: w,
            height: h,
            count,
            seed,
            crops,
            descriptors,
        })
    }

    /// Writes the bank as JSON, atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_vec(self).map_err(|e| Error::format(path, e.to_string()))?;
        crate::io::write_atomic(path, |w| std::io::Write::write_all(w, &json))
    }

    /// Reads a bank [`StyleBank::save`] wrote.
    pub fn load(path: &Path) -> Result<StyleBank> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let bank: StyleBank = serde_json::from_slice(&bytes)
            .map_err(|e| Error::format(path, format!("not a style bank: {e}")))?;
        if bank.version != Self::VERSION {
            return Err(Error::format(
                path,
                format!(
                    "style bank version {} but this build reads {}: plan the job again",
                    bank.version,
                    Self::VERSION
                ),
            ));
        }
        let cells = GRID.pow(4);
        if bank.crops.len() != bank.count as usize + 1
            || bank.descriptors.len() != bank.crops.len()
            || bank.descriptors.iter().any(|d| d.len() != cells)
        {
            return Err(Error::format(
                path,
                format!(
                    "a style bank of {} crops must hold {} crops and as many descriptors of \
                     {cells} floats",
                    bank.count,
                    bank.count + 1
                ),
            ));
        }
        Ok(bank)
    }

    /// Whether the bank was made from `style`.
    fn made_from(&self, style: &image::RgbImage) -> bool {
        (self.width, self.height) == style.dimensions()
            && self.style_crc == crc32fast::hash(style.as_raw())
    }
}

/// What the style statistics of a bank's patches depend on beside the loss's taps and
/// statistic (which [`PerceptualLoss::upload_style_targets`] checks): a shard recomputes it
/// from its own inputs and refuses stored statistics made from others.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TargetsKey {
    /// The CRC-32 of the style image's decoded RGB bytes, and its size.
    pub style_crc: u32,
    /// Style image width in pixels.
    pub width: u32,
    /// Style image height in pixels.
    pub height: u32,
    /// The CRC-32 of the style's class ids (one per pixel), if it has labels.
    pub labels_crc: Option<u32>,
    /// The bank's crops: `count` beside the whole image, seeded by `seed`.
    pub count: u32,
    /// Seed of the crops.
    pub seed: u64,
    /// The long side the patches are resized to: the views' (`--resolution`).
    pub view_long: u32,
    /// [`VggWeights::fingerprint`].
    pub weights: u32,
}

impl TargetsKey {
    /// The key of `bank`'s patches of `style` (with `labels`) resized to `view_long`, through
    /// `weights`.
    pub fn of(
        style: &image::RgbImage,
        labels: Option<&image::GrayImage>,
        bank: &StyleBank,
        view_long: u32,
        weights: &VggWeights,
    ) -> TargetsKey {
        TargetsKey {
            style_crc: crc32fast::hash(style.as_raw()),
            width: style.width(),
            height: style.height(),
            labels_crc: labels.map(|l| crc32fast::hash(l.as_raw())),
            count: bank.count,
            seed: bank.seed,
            view_long,
            weights: weights.fingerprint(),
        }
    }
}

/// The style statistics of every patch of a bank ([`PatchBank::style_targets`]), computed once
/// by a render-farm job's plan (`JOB/style_targets.json`) so that its shards run no VGG-19
/// pass over the patches and all use bit-identical statistics.
///
/// The file is JSON: `version` ([`StoredTargets::VERSION`]), `key` ([`TargetsKey`]: what they
/// were computed from), `crc` (the CRC-32 of the statistics, [`StoredTargets::checksum`], so
/// that a damaged number is caught, not trained on) and `patches`, one [`StyleStats`] per patch
/// in the bank's order (JSON keeps every f32 exactly). It is written atomically.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StoredTargets {
    /// [`StoredTargets::VERSION`] when written.
    pub version: u32,
    /// What the statistics were computed from.
    pub key: TargetsKey,
    /// [`StoredTargets::checksum`] of `patches`.
    pub crc: u32,
    /// One patch's statistics each, in the bank's order.
    pub patches: Vec<StyleStats>,
    /// Where it was read from, for the errors that name it.
    #[serde(skip)]
    path: PathBuf,
}

impl StoredTargets {
    /// The statistics file format this build writes and reads.
    pub const VERSION: u32 = 1;

    /// The statistics `targets` of a bank's patches (in its order), computed from `key`'s inputs.
    pub fn new(key: TargetsKey, targets: &[StyleTargets]) -> StoredTargets {
        let patches: Vec<StyleStats> = targets.iter().map(StyleTargets::stats).collect();
        StoredTargets {
            version: Self::VERSION,
            key,
            crc: Self::checksum(&patches),
            patches,
            path: PathBuf::new(),
        }
    }

    /// The CRC-32 of the statistics: per patch, its whole image's layers (marked 0xff), each
    /// class's (marked by its id), then the whole image's mean/std if it has them (0xfe), each
    /// layer its tap's name and its floats' little-endian bytes.
    pub fn checksum(patches: &[StyleStats]) -> u32 {
        let mut h = crc32fast::Hasher::new();
        for p in patches {
            let sets = std::iter::once((0xff, &p.layers))
                .chain(p.classes.iter().map(|(id, l)| (*id, l)))
                .chain(p.unmatched.iter().map(|l| (0xfe, l)));
            for (id, layers) in sets {
                h.update(&[id]);
                for l in layers {
                    h.update(l.tap.name().as_bytes());
                    h.update(bytemuck::cast_slice(&l.target));
                }
            }
        }
        h.finalize()
    }

    /// Writes the statistics as JSON, atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_vec(self).map_err(|e| Error::format(path, e.to_string()))?;
        crate::io::write_atomic(path, |w| std::io::Write::write_all(w, &json))
    }

    /// Reads statistics [`StoredTargets::save`] wrote, refusing a file of another version or
    /// one whose statistics do not match their checksum (damaged or truncated).
    pub fn load(path: &Path) -> Result<StoredTargets> {
        let again = "plan the job again (`stylecity job plan`)";
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let mut stored: StoredTargets = serde_json::from_slice(&bytes).map_err(|e| {
            Error::format(
                path,
                format!(
                    "not readable as stored style statistics, damaged or truncated ({e}): {again}"
                ),
            )
        })?;
        if stored.version != Self::VERSION {
            return Err(Error::format(
                path,
                format!(
                    "style statistics version {} but this build reads {}: {again}",
                    stored.version,
                    Self::VERSION
                ),
            ));
        }
        let crc = Self::checksum(&stored.patches);
        if crc != stored.crc {
            return Err(Error::format(
                path,
                format!(
                    "damaged: the statistics sum to CRC-32 {crc:08x}, the file records {:08x}: \
                     {again}",
                    stored.crc
                ),
            ));
        }
        stored.path = path.to_path_buf();
        Ok(stored)
    }

    /// Refuses statistics computed from other inputs than `want`'s, naming what differs.
    pub fn check(&self, want: &TargetsKey) -> Result<()> {
        let (k, w) = (&self.key, want);
        let differs = [
            (
                "style image",
                (k.style_crc, k.width, k.height) != (w.style_crc, w.width, w.height),
            ),
            ("style labels", k.labels_crc != w.labels_crc),
            (
                "style patch count or seed",
                (k.count, k.seed) != (w.count, w.seed),
            ),
            ("--resolution", k.view_long != w.view_long),
            ("VGG-19 weights", k.weights != w.weights),
        ];
        let names: Vec<&str> = differs
            .iter()
            .filter(|(_, d)| *d)
            .map(|(n, _)| *n)
            .collect();
        if names.is_empty() {
            return Ok(());
        }
        Err(Error::format(
            &self.path,
            format!(
                "stale: computed for another {} than this job's: plan the job again \
                 (`stylecity job plan`)",
                names.join(", ")
            ),
        ))
    }
}

/// Where a patch bank's crops and their descriptors come from.
#[derive(Clone, Copy, Debug)]
pub enum Crops<'a> {
    /// `count` random crops beside the whole image, seeded by `seed`, described by a pass over
    /// the style image ([`StyleBank::describe`]).
    Random {
        /// Random crops beside the whole image (`--style-patches`).
        count: u32,
        /// Seed of the crops' sizes and positions.
        seed: u64,
    },
    /// A bank made earlier from the same style image (a render-farm job's).
    Stored(&'a StyleBank),
}

/// The style patches with their descriptors, and the network that describes views.
pub struct PatchBank {
    /// The patches, in `crops`' order, each resized to the views' long side.
    pub patches: Vec<Patch>,
    /// Where each patch was cut from the style image, the whole image first.
    pub crops: Vec<Crop>,
    /// Each patch's self-similarity descriptor ([`GRID`]⁴ floats), in the same order.
    pub descriptors: Vec<Vec<f32>>,
    net: Network,
}

impl PatchBank {
    /// Cuts the bank from `style` (and the same crops of its `labels`, of the image's size): the
    /// whole image and its `crops`, each resized to a long side of `view_long`, the views'
    /// ([`Patch::scaled`]).
    pub fn new(
        ctx: &Arc<Context>,
        weights: &VggWeights,
        style: &image::RgbImage,
        labels: Option<&image::GrayImage>,
        crops: Crops<'_>,
        view_long: u32,
    ) -> Result<PatchBank> {
        let net = Network::new(ctx, weights)?;
        let described =
            match crops {
                Crops::Stored(bank) if bank.made_from(style) => bank.clone(),
                Crops::Stored(_) => return Err(Error::InvalidInput(
                    "the stored style bank was made from another style image: plan the job again"
                        .into(),
                )),
                Crops::Random { count, seed } => StyleBank::describe(&net, style, count, seed)?,
            };
        let patches = (described.crops.iter())
            .map(|c| cut(style, labels, *c).scaled(view_long))
            .collect();
        Ok(PatchBank {
            patches,
            crops: described.crops,
            descriptors: described.descriptors,
            net,
        })
    }

    /// The style statistics of every patch ([`PerceptualLoss::style_targets`], one VGG-19 pass
    /// each), or, with `stored`, the statistics a job's plan computed for these patches,
    /// uploaded without a pass.
    pub fn style_targets(
        &self,
        loss: &mut PerceptualLoss,
        stored: Option<&StoredTargets>,
    ) -> Result<Vec<StyleTargets>> {
        let Some(stored) = stored else {
            return (self.patches.iter())
                .map(|p| {
                    let (rgb, labels) = (&p.rgb, p.labels.as_deref());
                    loss.style_targets(&rgb.data, rgb.width, rgb.height, labels)
                })
                .collect();
        };
        if stored.patches.len() != self.patches.len() {
            return Err(Error::format(
                &stored.path,
                format!(
                    "statistics of {} patches for a bank of {}: plan the job again",
                    stored.patches.len(),
                    self.patches.len()
                ),
            ));
        }
        (stored.patches.iter())
            .map(|p| {
                loss.upload_style_targets(p)
                    .map_err(|e| Error::format(&stored.path, format!("{e}: plan the job again")))
            })
            .collect()
    }

    /// The descriptor of a view (or any image).
    pub fn descriptor(&self, view: &Rgb) -> Result<Vec<f32>> {
        let (_, shape, features) = self
            .net
            .features(&view.data, view.width, view.height, &[TAP])?
            .pop()
            .ok_or_else(|| Error::InvalidInput("VGG returned no relu3_1 features".into()))?;
        let whole = Crop {
            x: 0,
            y: 0,
            width: shape.width,
            height: shape.height,
        };
        Ok(self_similarity(
            &features,
            shape.channels as usize,
            shape.width as usize,
            shape.height as usize,
            whole,
            GRID,
        ))
    }
}

/// The patch of `bank` whose descriptor is nearest `view_descriptor` (Eq. 3); ties go to the
/// first, the whole image.
pub fn nearest_patch(view_descriptor: &[f32], bank: &PatchBank) -> usize {
    nearest(view_descriptor, &bank.descriptors)
}

fn nearest(view: &[f32], descriptors: &[Vec<f32>]) -> usize {
    let distance = |d: &[f32]| -> f64 {
        d.iter()
            .zip(view)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum()
    };
    let mut best = (0, f64::INFINITY);
    for (i, d) in descriptors.iter().enumerate() {
        let e = distance(d);
        if e < best.1 {
            best = (i, e);
        }
    }
    best.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crops_start_with_the_image_and_keep_a_long_side_of_256() {
        let c = crops(512, 384, 20, 3);
        assert_eq!(c.len(), 21);
        assert_eq!((c[0].width, c[0].height), (512, 384));
        for k in &c {
            assert!(k.width.max(k.height) >= MIN_PATCH);
            assert!(k.x + k.width <= 512 && k.y + k.height <= 384);
        }
        // Varied sizes, reproducible per seed.
        let sizes: std::collections::HashSet<(u32, u32)> =
            c.iter().map(|k| (k.width, k.height)).collect();
        assert!(sizes.len() > 10);
        assert_eq!(c, crops(512, 384, 20, 3));
        assert_ne!(c, crops(512, 384, 20, 4));
        // An image smaller than 256 px is its own only size.
        assert!(crops(100, 60, 3, 0)
            .iter()
            .all(|k| (k.width, k.height) == (100, 60)));
    }

    #[test]
    fn labels_follow_their_patch() {
        // Red is half the column and the label the column's eighth, so that a patch's labels
        // can be checked against its colours.
        let s = image::RgbImage::from_fn(512, 384, |x, y| image::Rgb([(x / 2) as u8, y as u8, 0]));
        let labels = image::GrayImage::from_fn(512, 384, |x, _| image::Luma([(x / 64) as u8]));
        for c in crops(512, 384, 4, 3) {
            let p = cut(&s, Some(&labels), c);
            assert_eq!((p.rgb.width, p.rgb.height), (c.width, c.height));
            let l = p.labels.unwrap();
            assert_eq!(l.len(), (c.width * c.height) as usize);
            for (i, &class) in l.iter().enumerate().step_by(97) {
                let red = (p.rgb.data[3 * i] * 255.0).round() as u32;
                assert_eq!(class as u32, red / 32, "{c:?} pixel {i}");
            }
        }
        assert_eq!(cut(&s, None, crops(512, 384, 0, 0)[0]).labels, None);
    }

    #[test]
    fn scaled_patches_average_colours_and_keep_labels() {
        // 512×384 of 2×2 black and white checks, labelled by column (left half 1, right 3):
        // at 96 px each output pixel averages many checks, so the colour is mid-grey, and every
        // label is still its column's.
        let s = image::RgbImage::from_fn(512, 384, |x, y| {
            image::Rgb([if (x / 2 + y / 2) % 2 == 0 { 0 } else { 255 }; 3])
        });
        let labels =
            image::GrayImage::from_fn(512, 384, |x, _| image::Luma([1 + 2 * (x / 256) as u8]));
        let p = cut(&s, Some(&labels), crops(512, 384, 0, 0)[0]).scaled(96);
        assert_eq!((p.rgb.width, p.rgb.height), (96, 72));
        assert!(
            p.rgb.data.iter().all(|&v| (v - 0.5).abs() < 0.1),
            "not averaged"
        );
        let l = p.labels.unwrap();
        for (i, &class) in l.iter().enumerate() {
            let x = i % 96;
            let want = if x < 47 {
                1
            } else if x > 48 {
                3
            } else {
                class
            };
            assert_eq!(class, want, "pixel {i}");
        }
        // An elongated crop keeps a short side VGG-19 can pool.
        let thin = cut(
            &s,
            None,
            Crop {
                x: 0,
                y: 0,
                width: 512,
                height: 20,
            },
        )
        .scaled(96);
        assert_eq!((thin.rgb.width, thin.rgb.height), (96, 16));
    }

    /// Two channels over a 6×4 map: channel 0 on the left half, channel 1 on the right.
    fn halves(scale_right: f32) -> Vec<f32> {
        let (w, h) = (6, 4);
        let mut f = vec![0f32; 2 * w * h];
        for y in 0..h {
            for x in 0..w {
                if x < w / 2 {
                    f[y * w + x] = 1.0 + y as f32;
                } else {
                    f[w * h + y * w + x] = scale_right;
                }
            }
        }
        f
    }

    #[test]
    fn self_similarity_of_two_halves_is_a_block_matrix() {
        let whole = Crop {
            x: 0,
            y: 0,
            width: 6,
            height: 4,
        };
        let d = self_similarity(&halves(2.0), 2, 6, 4, whole, 2);
        // Cells 0, 2 are left, 1, 3 right: similar within a half, orthogonal across.
        let want = [
            1.0, 0.0, 1.0, 0.0, //
            0.0, 1.0, 0.0, 1.0, //
            1.0, 0.0, 1.0, 0.0, //
            0.0, 1.0, 0.0, 1.0,
        ];
        for (a, b) in d.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{d:?}");
        }
        // Cosine similarity ignores how strong a feature is.
        assert_eq!(d, self_similarity(&halves(7.0), 2, 6, 4, whole, 2));
        // A window on the left half alone is one structure: all ones, on a grid finer than it.
        let left = Crop {
            x: 0,
            y: 0,
            width: 3,
            height: 4,
        };
        let d = self_similarity(&halves(2.0), 2, 6, 4, left, 4);
        assert_eq!(d.len(), 256);
        assert!(d.iter().all(|&v| (v - 1.0).abs() < 1e-6));
    }

    #[test]
    fn self_similarity_matches_a_cell_by_cell_reference() {
        // Random features on an awkward size and window; the reference averages every cell
        // from its own bounds and takes cosines directly.
        let (c, w, h) = (5, 13, 11);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let f: Vec<f32> = (0..c * w * h).map(|_| rng.gen_range(0.0..1.0)).collect();
        let window = Crop {
            x: 2,
            y: 1,
            width: 10,
            height: 7,
        };
        let grid = 3;
        let d = self_similarity(&f, c, w, h, window, grid);
        let cell = |g: usize| -> Vec<f64> {
            let (gx, gy) = (g % grid, g / grid);
            let (xa, xb) = (gx * 10 / grid, (gx + 1) * 10 / grid);
            let (ya, yb) = (gy * 7 / grid, (gy + 1) * 7 / grid);
            (0..c)
                .map(|ch| {
                    let mut s = 0.0;
                    for y in ya..yb {
                        for x in xa..xb {
                            s += f[ch * w * h + (1 + y) * w + 2 + x] as f64;
                        }
                    }
                    s / ((yb - ya) * (xb - xa)) as f64
                })
                .collect()
        };
        for i in 0..grid * grid {
            for j in 0..grid * grid {
                let (a, b) = (cell(i), cell(j));
                let dot: f64 = a.iter().zip(&b).map(|(p, q)| p * q).sum();
                let norm = |v: &[f64]| v.iter().map(|p| p * p).sum::<f64>().sqrt();
                let want = dot / (norm(&a) * norm(&b));
                let got = d[i * grid * grid + j] as f64;
                assert!(
                    (got - want).abs() < 1e-5,
                    "({i}, {j}): {got} against {want}"
                );
            }
        }
    }

    /// Statistics of two patches with a class each, as a plan stores them; the second has the
    /// whole image's mean/std beside its Gram layers too.
    fn stored() -> StoredTargets {
        use crate::loss::{LayerStats, StyleKind};
        let layer = |tap, n: usize, base: f32| LayerStats {
            tap,
            kind: StyleKind::MeanStd,
            target: (0..n).map(|i| base + i as f32 / 7.0).collect(),
        };
        let patch = |base| StyleStats {
            layers: vec![
                layer(Tap::Relu2_1, 6, base),
                layer(Tap::Input, 6, base + 1.0),
            ],
            classes: vec![(1, vec![layer(Tap::Relu2_1, 6, base + 2.0)])],
            unmatched: (base > 0.2).then(|| vec![layer(Tap::Relu2_1, 6, base + 3.0)]),
        };
        let key = TargetsKey {
            style_crc: 1,
            width: 300,
            height: 200,
            labels_crc: Some(2),
            count: 1,
            seed: 3,
            view_long: 64,
            weights: 4,
        };
        let patches = vec![patch(0.1), patch(0.3)];
        StoredTargets {
            version: StoredTargets::VERSION,
            key,
            crc: StoredTargets::checksum(&patches),
            patches,
            path: PathBuf::new(),
        }
    }

    #[test]
    fn stored_targets_round_trip_and_damage_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("style_targets.json");
        let made = stored();
        made.save(&path).unwrap();
        let loaded = StoredTargets::load(&path).unwrap();
        assert_eq!(loaded.patches, made.patches, "JSON keeps every float");
        assert_eq!(loaded.key, made.key);
        loaded.check(&made.key).unwrap();

        // Truncated, as a copy cut short leaves it.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let err = StoredTargets::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("style_targets.json") && err.contains("truncated"),
            "{err}"
        );
        assert!(err.contains("plan the job again"), "{err}");

        // One number changed: still JSON, but not the statistics recorded.
        let mut json: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
        json["patches"][1]["classes"][0][1][0]["target"][3] = serde_json::json!(0.5);
        std::fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
        let err = StoredTargets::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("style_targets.json") && err.contains("damaged"),
            "{err}"
        );
        json = serde_json::from_slice(&bytes).unwrap();
        json["patches"][1]["unmatched"][0]["target"][0] = serde_json::json!(0.5);
        std::fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
        let err = StoredTargets::load(&path).unwrap_err().to_string();
        assert!(err.contains("damaged"), "{err}");

        // Another version.
        json = serde_json::from_slice(&bytes).unwrap();
        json["version"] = serde_json::json!(StoredTargets::VERSION + 1);
        std::fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
        let err = StoredTargets::load(&path).unwrap_err().to_string();
        assert!(err.contains("version"), "{err}");

        // Stale: made for another resolution and other weights.
        std::fs::write(&path, &bytes).unwrap();
        let loaded = StoredTargets::load(&path).unwrap();
        let want = TargetsKey {
            view_long: 96,
            weights: 5,
            ..made.key.clone()
        };
        let err = loaded.check(&want).unwrap_err().to_string();
        assert!(
            err.contains("style_targets.json")
                && err.contains("stale")
                && err.contains("--resolution, VGG-19 weights"),
            "{err}"
        );
    }

    #[test]
    fn nearest_descriptor_wins() {
        let descriptors = vec![vec![0.0, 0.0], vec![1.0, 1.0], vec![1.0, 0.9]];
        assert_eq!(nearest(&[0.9, 0.95], &descriptors), 1);
        assert_eq!(nearest(&[1.0, 0.8], &descriptors), 2);
        assert_eq!(nearest(&[-1.0, 0.0], &descriptors), 0);
    }
}
