//! Perceptual losses on VGG-19 features (paper §3.3): the content term and the global style
//! term, evaluated with their gradient with respect to the image.
//!
//! The convention: the paper's sums over taps (and classes) stay sums, and each of its squared
//! norms becomes a mean over the vector's entries (what PyTorch's `mse_loss` gives), so that
//! the paper's weights (λ_c = 10, λ_gs = 1, λ_ls = 0.1) weigh terms of one scale whatever the
//! tap widths and the image size; features are measured per unit of the 0-1 image
//! ([`feature_unit2`]: the Oxford weights take 0-255, so their squared differences are divided
//! by 255²):
//! - content: `content_weight · mean((F(z) − F(c))²)` over the C·H·W elements of the content
//!   tap (relu4_2 by default, the paper's l_c = {4});
//! - style (mean/std): `style_weight · Σ_l mean_c (μ_c(F_l(z)) − μ_c(F_l(ŝ)))² +
//!   (σ_c(F_l(z)) − σ_c(F_l(ŝ)))²` over relu2_1, relu3_1, relu4_1 by default: the paper's squared
//!   norms of the per-channel mean and standard-deviation vectors, divided by the channel count
//!   (means and σ = sqrt(var + 1e-5) over the pixels).
//!   The style image may have any size: only its statistics are compared;
//! - style (Gram, the option): `style_weight · Σ_l mean((G_l(z) − G_l(ŝ))²)` over the C_l²
//!   entries, with `G = F·Fᵀ / (H·W)`.
//!
//! A sum over channels instead (the paper's norms read literally) makes the style term 128 to
//! 512 times the content term at equal per-element error: on the demo city the style gradient
//! was then 340 times the content gradient at the first step, and the views lost half their
//! contrast within a level (README, "The loss convention").
//!
//! A mask ([`PerceptualLoss::eval`] with one; paper §3.3: the sky and background stay out of the
//! losses) is a per-pixel foreground weight m ∈ [0,1]. The mask goes down the network
//! by the same 2×2 pooling as the features, as an average, and with the max-pool's floor for odd
//! sizes (a last row or column that the pool drops is dropped from the mask too): every feature
//! position p of a tap gets a weight w_p ([`pool_mask2x2`]). Then, with Σw over that tap's positions:
//! - content: `content_weight · Σ_{c,p} w_p (F(z) − F(c))² / (C · Σw)`;
//! - style (mean/std): the same mean of (μ_c − μ̂_c)² + (σ_c − σ̂_c)² with weighted statistics of z,
//!   `μ_c = Σ_p w_p F / Σw`, `σ_c = sqrt(Σ_p w_p (F − μ_c)² / Σw + 1e-5)`, and their exact
//!   gradients (dμ/dF = w/Σw, dσ/dF = w(F−μ)/(σΣw));
//! - style (Gram): the same mean over the C² entries with `G = F·diag(w)·Fᵀ / Σw`.
//!
//! Only z is masked by that mask: the content image's features are the unmasked targets.
//! Without a mask every position weighs 1 (Σw = H·W), which gives the unmasked figures above;
//! the kernels then read no weight (their `MASKED` specialization constant).
//!
//! Labels ([`PerceptualLoss::style_targets`] and [`PerceptualLoss::eval`] with class ids, see
//! [`crate::labels`]) add the local semantic style term, `semantic_weight` (λ_ls, 0.1 as in the
//! paper) times the class-wise mean/std distance of [`semantic`] (a sum over the view's classes
//! and the taps where each has a term, each a mean over the channels), on the same
//! weighted-moment kernels. With style labels the global term's style statistics leave out the style image's
//! sky, as z's leave out the scene's (paper §3.3). Both take the mean/std statistic.

pub mod kernels;
pub mod matting;
pub mod seam;
pub mod semantic;

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernels::{content_mse, gram_diff, mask_features, matmul_tiled, style_meanstd_bwd};
use crate::gpu::ops::{MatmulTiled, Moments};
use crate::gpu::{Buffer, BufferDesc, Context, Recorder};
use crate::labels::Class;
use crate::vgg::net::{Activations, Network, Tap};
use crate::vgg::weights::VggWeights;
use kernels::LossKernels;

/// Added to each channel's variance before the square root, so that flat channels (σ = 0, e.g.
/// a ReLU that never fires) have a finite gradient.
pub const STD_EPS: f32 = 1e-5;

/// Which style statistic is matched.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StyleKind {
    /// Per-channel mean and standard deviation (the paper's global style loss).
    MeanStd,
    /// Gram matrices of the channels (Gatys et al.).
    Gram,
}

#[derive(Clone, Debug, PartialEq)]
pub struct LossConfig {
    pub content_weight: f32,
    pub style_weight: f32,
    /// λ_ls, the weight of the local semantic style term (used when labels are given).
    pub semantic_weight: f32,
    pub style: StyleKind,
    pub content_tap: Tap,
    pub style_taps: Vec<Tap>,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            content_weight: 10.0,
            style_weight: 1.0,
            semantic_weight: 0.1,
            style: StyleKind::MeanStd,
            content_tap: Tap::Relu4_2,
            style_taps: vec![Tap::Relu2_1, Tap::Relu3_1, Tap::Relu4_1],
        }
    }
}

/// One style tap's target statistics, on the device and on the host: [C][mean, std] for
/// [`StyleKind::MeanStd`], the [C][C] Gram matrix for [`StyleKind::Gram`].
pub struct StyleLayer {
    pub tap: Tap,
    pub kind: StyleKind,
    pub target: Vec<f32>,
    buffer: Buffer,
}

/// The style image's statistics at every style tap (without its sky when it has labels), and
/// each labelled class's mean/std statistics.
pub struct StyleTargets {
    pub layers: Vec<StyleLayer>,
    pub classes: Vec<ClassTargets>,
}

/// One class of the style image: its mean/std statistics at every style tap.
pub struct ClassTargets {
    pub class: Class,
    pub layers: Vec<StyleLayer>,
}

impl StyleTargets {
    /// The statistics that the view's `class` is matched to: its own, an ancestor's
    /// ([`Class::rematch`]), or the whole image's.
    pub fn matched(&self, class: Class) -> &[StyleLayer] {
        let find = |c: Class| self.classes.iter().find(|t| t.class == c);
        class
            .rematch(|c| find(c).is_some())
            .and_then(find)
            .map_or(&self.layers, |t| &t.layers)
    }
}

/// The content image's features at the content tap, on the device.
pub struct ContentTargets {
    pub tap: Tap,
    features: Buffer,
}

/// The loss terms (weights applied) and dL/dz, interleaved H×W×3 like z.
#[derive(Clone, Debug)]
pub struct LossValue {
    pub content: f32,
    pub style: f32,
    pub semantic: f32,
    pub total: f32,
    pub grad: Vec<f32>,
}

/// Content + style loss of images of one size through a frozen VGG-19 on the GPU.
pub struct PerceptualLoss {
    ctx: Arc<Context>,
    net: Network,
    kernels: LossKernels,
    cfg: LossConfig,
    /// [`feature_unit2`] of the weights.
    unit2: f64,
    width: u32,
    height: u32,
    acts: Activations,
    squares: Buffer,
    /// F·Fᵀ and d·F for the Gram option.
    gram: MatmulTiled,
    gram_grad: MatmulTiled,
    /// Per style tap, for the Gram option.
    gram_scratch: Vec<Option<GramScratch>>,
}

/// One style tap's Gram work space: F·diag(w)·Fᵀ, the scaled difference, its squares, F·diag(w).
struct GramScratch {
    raw: Buffer,
    diff: Buffer,
    sq: Buffer,
    fw: Buffer,
}

impl PerceptualLoss {
    pub fn new(
        ctx: &Arc<Context>,
        weights: &VggWeights,
        width: u32,
        height: u32,
        cfg: LossConfig,
    ) -> Result<Self> {
        if cfg.style_taps.is_empty() {
            return Err(Error::InvalidInput(
                "the style loss needs at least one tap".into(),
            ));
        }
        let terms = [cfg.content_weight, cfg.style_weight, cfg.semantic_weight];
        if !terms.iter().all(|w| w.is_finite()) {
            return Err(Error::InvalidInput("loss weights must be finite".into()));
        }
        let net = Network::new(ctx, weights)?;
        let taps = [cfg.style_taps.as_slice(), &[cfg.content_tap]].concat();
        let acts = Activations::new(&net, 1, width, height, &taps, true)?;
        let content_bytes = acts.shape(cfg.content_tap)?.bytes();
        let mut gram_scratch = Vec::new();
        for &tap in &cfg.style_taps {
            let s = acts.shape(tap)?;
            let c = s.channels as u64;
            let make = |bytes| Buffer::new(ctx, "gram scratch", BufferDesc::storage(bytes));
            gram_scratch.push(match cfg.style {
                StyleKind::MeanStd => None,
                StyleKind::Gram => Some(GramScratch {
                    raw: make(c * c * 4)?,
                    diff: make(c * c * 4)?,
                    sq: make(c * c * 4)?,
                    fw: make(s.bytes())?,
                }),
            });
        }
        Ok(PerceptualLoss {
            gram: MatmulTiled::new(ctx, false, true)?,
            gram_grad: MatmulTiled::new(ctx, false, false)?,
            gram_scratch,
            ctx: ctx.clone(),
            kernels: LossKernels::new(ctx)?,
            squares: Buffer::new(ctx, "content squares", BufferDesc::storage(content_bytes))?,
            unit2: feature_unit2(weights),
            net,
            cfg,
            width,
            height,
            acts,
        })
    }

    fn check_rgb(rgb: &[f32], width: u32, height: u32) -> Result<()> {
        let want = width as usize * height as usize * 3;
        let bad = rgb.iter().filter(|v| !v.is_finite()).count();
        if rgb.len() != want || bad > 0 {
            return Err(Error::InvalidInput(format!(
                "an RGB image of {width}x{height} is {want} finite floats; got {}, {bad} not finite",
                rgb.len()
            )));
        }
        Ok(())
    }

    /// Style statistics of an image of any size (RGB f32 0-1, interleaved H×W×3, row-major),
    /// with its class ids (width×height, [`crate::labels::Class`]) if it has labels: then the
    /// global statistics leave out its sky, and every class with enough pixels at every style
    /// tap ([`semantic::present`]) gets its own.
    pub fn style_targets(
        &mut self,
        rgb: &[f32],
        width: u32,
        height: u32,
        labels: Option<&[u8]>,
    ) -> Result<StyleTargets> {
        Self::check_rgb(rgb, width, height)?;
        let (taps, kind) = (&self.cfg.style_taps, self.cfg.style);
        let (w, h) = (width as usize, height as usize);
        let pools = taps.iter().map(|t| t.pools()).max().unwrap_or(0);
        // Per weighted set (the image less its sky, then each class): its weights at each tap.
        let mut sets: Vec<(Option<Class>, Vec<Buffer>)> = Vec::new();
        if let Some(labels) = labels {
            semantic::check_labels(labels, w * h, "the style labels")
                .map_err(Error::InvalidInput)?;
            if kind != StyleKind::MeanStd {
                return Err(Error::InvalidInput(
                    "style labels need the mean/std style statistic (the paper's), not Gram".into(),
                ));
            }
            let whole = semantic::without_sky(labels, w, h, pools);
            if let Some(t) = taps
                .iter()
                .find(|t| whole[t.pools() as usize].1 < semantic::MIN_CLASS_WEIGHT)
            {
                return Err(Error::InvalidInput(format!(
                    "the style labels leave too little that is not sky for {t}: is the label map the style image's?"
                )));
            }
            let classes = semantic::class_masks(labels, None, w, h, pools);
            let present = semantic::present(&classes, taps);
            let upload = |levels: &[(Vec<f32>, f64)]| -> Result<Vec<Buffer>> {
                taps.iter()
                    .map(|t| {
                        self.ctx
                            .buffer_from("style weight", &levels[t.pools() as usize].0)
                    })
                    .collect()
            };
            sets.push((None, upload(&whole)?));
            for m in classes.iter().filter(|m| present.contains(&m.class)) {
                sets.push((Some(m.class), upload(&m.levels)?));
            }
        }
        let acts = Activations::new(&self.net, 1, width, height, taps, false)?;
        self.ctx.upload(acts.rgb(), 0, rgb)?;
        // Per tap: the (Σw, mean, M2) triplets, or the raw Gram product F·Fᵀ; then the
        // classes' triplets, class by class.
        let (stats, class_stats) = self.ctx.submit(|rec| {
            self.net.forward(rec, &acts)?;
            let mut stats = Vec::new();
            for (i, &tap) in taps.iter().enumerate() {
                let s = acts.shape(tap)?;
                let (c, pixels, feat) = (s.channels, s.width * s.height, acts.tap(tap)?);
                let whole = sets.first().map(|(_, w)| &w[i]);
                stats.push(match kind {
                    StyleKind::MeanStd => self.kernels.moments(rec, feat, whole, c, pixels)?,
                    StyleKind::Gram => {
                        let bytes = c as u64 * c as u64 * 4;
                        let raw =
                            Buffer::new(rec.context(), "style gram", BufferDesc::storage(bytes))?;
                        let f = feat.bind_range(0, s.bytes());
                        let bindings = matmul_tiled::Bindings {
                            a: f,
                            b: f,
                            c: raw.bind(),
                        };
                        self.gram.run(rec, &bindings, &gram_push(c, pixels))?;
                        raw
                    }
                });
            }
            let mut class_stats = Vec::new();
            for (_, weights) in sets.iter().skip(1) {
                for (&tap, weight) in taps.iter().zip(weights) {
                    let s = acts.shape(tap)?;
                    let (c, pixels, feat) = (s.channels, s.width * s.height, acts.tap(tap)?);
                    class_stats.push(self.kernels.moments(rec, feat, Some(weight), c, pixels)?);
                }
            }
            Ok((stats, class_stats))
        })?;
        let mean_std_layer = |tap: Tap, buffer: &Buffer| -> Result<StyleLayer> {
            let c = acts.shape(tap)?.channels as usize;
            let target = mean_std(&self.ctx.readback(buffer, 0, c * 3)?);
            Ok(StyleLayer {
                tap,
                kind: StyleKind::MeanStd,
                buffer: self.ctx.buffer_from("style target", &target)?,
                target,
            })
        };
        let mut layers = Vec::new();
        for (&tap, buffer) in taps.iter().zip(&stats) {
            layers.push(match kind {
                StyleKind::MeanStd => mean_std_layer(tap, buffer)?,
                StyleKind::Gram => {
                    let s = acts.shape(tap)?;
                    let c = s.channels as usize;
                    let inv = 1.0 / (s.width * s.height) as f32;
                    let raw: Vec<f32> = self.ctx.readback(buffer, 0, c * c)?;
                    let target: Vec<f32> = raw.iter().map(|v| v * inv).collect();
                    StyleLayer {
                        tap,
                        kind,
                        buffer: self.ctx.buffer_from("style target", &target)?,
                        target,
                    }
                }
            });
        }
        let mut classes = Vec::new();
        let class_ids = sets.iter().filter_map(|(c, _)| *c);
        for (class, stats) in class_ids.zip(class_stats.chunks(taps.len().max(1))) {
            let layers = taps
                .iter()
                .zip(stats)
                .map(|(&tap, b)| mean_std_layer(tap, b))
                .collect::<Result<_>>()?;
            classes.push(ClassTargets { class, layers });
        }
        Ok(StyleTargets { layers, classes })
    }

    /// Content features of an image of the loss's own width×height.
    pub fn content_targets(&mut self, rgb: &[f32]) -> Result<ContentTargets> {
        Self::check_rgb(rgb, self.width, self.height)?;
        let tap = self.cfg.content_tap;
        let bytes = self.acts.shape(tap)?.bytes();
        let features = Buffer::new(&self.ctx, "content target", BufferDesc::storage(bytes))?;
        self.ctx.upload(self.acts.rgb(), 0, rgb)?;
        self.ctx.submit(|rec| {
            self.net.forward(rec, &self.acts)?;
            rec.copy_buffer(self.acts.tap(tap)?, 0, &features, 0, bytes)
        })?;
        Ok(ContentTargets { tap, features })
    }

    /// Checks that `z` and the targets fit this loss.
    fn check_eval(&self, z: &[f32], content: &ContentTargets, style: &StyleTargets) -> Result<()> {
        Self::check_rgb(z, self.width, self.height)?;
        let cfg = &self.cfg;
        let len = content.features.size() / 4;
        if content.tap != cfg.content_tap || len != self.acts.shape(cfg.content_tap)?.len() as u64 {
            return Err(Error::InvalidInput(format!(
                "content targets are for {} with {len} features; this loss wants {} of a {}x{} image",
                content.tap, cfg.content_tap, self.width, self.height
            )));
        }
        let style_taps: Vec<Tap> = style.layers.iter().map(|l| l.tap).collect();
        if style_taps != cfg.style_taps || style.layers.iter().any(|l| l.kind != cfg.style) {
            return Err(Error::InvalidInput(format!(
                "style targets are {:?} statistics of taps {style_taps:?}; this loss uses {:?} of {:?}",
                style.layers.first().map(|l| l.kind),
                cfg.style,
                cfg.style_taps
            )));
        }
        Ok(())
    }

    /// `mask` pooled once per 2×2 pool of the network down to the deepest tap, on the device,
    /// with each level's sum Σw.
    fn pooled_masks(&self, mask: &[f32]) -> Result<Vec<(Buffer, f32)>> {
        let (mut w, mut h) = (self.width as usize, self.height as usize);
        let outside = mask.iter().filter(|m| !(0.0..=1.0).contains(*m)).count();
        if mask.len() != w * h || outside > 0 {
            return Err(Error::InvalidInput(format!(
                "a mask of {w}x{h} is {} weights in [0, 1]; got {} floats, {outside} outside",
                w * h,
                mask.len()
            )));
        }
        let cfg = &self.cfg;
        let deepest = cfg
            .style_taps
            .iter()
            .chain([&cfg.content_tap])
            .map(|t| t.pools());
        let mut m = mask.to_vec();
        let mut levels = Vec::new();
        for pools in 0..=deepest.max().unwrap_or(0) {
            if pools > 0 {
                (m, w, h) = pool_mask2x2(&m, w, h);
            }
            // A level that covers nothing leaves every deeper one empty too.
            let sum: f64 = m.iter().map(|&v| v as f64).sum();
            if sum <= 0.0 {
                return Err(Error::InvalidInput(format!(
                    "the mask covers nothing after {pools} pools ({w}x{h} positions): nothing is visible to the loss"
                )));
            }
            levels.push((self.ctx.buffer_from("loss mask", &m)?, sum as f32));
        }
        Ok(levels)
    }

    /// The loss terms of `z` and dL/dz (same layout as z: interleaved H×W×3 f32). `mask`, when
    /// given, is a per-pixel foreground weight in [0,1] (width×height, row-major; e.g. a pixel's
    /// coverage), normalised as the module documentation says; without one every pixel weighs 1.
    /// dL/dF is zero at feature positions of weight zero; dL/dz reaches a pixel of mask zero only
    /// through the receptive field of weighted positions, never from the masked-out region
    /// alone. Errors if a tap has no weight at all (nothing visible). `labels`, when given, are
    /// the view's class ids (width×height): they add the local semantic style term against
    /// `style`'s classes ([`semantic`]).
    pub fn eval(
        &mut self,
        z: &[f32],
        mask: Option<&[f32]>,
        labels: Option<&[u8]>,
        content: &ContentTargets,
        style: &StyleTargets,
    ) -> Result<LossValue> {
        self.check_eval(z, content, style)?;
        let masks = mask.map(|m| self.pooled_masks(m)).transpose()?;
        // Per class of the view: its weights at each style tap where it has enough of them.
        let mut class_weights: Vec<(Class, Vec<Option<Buffer>>)> = Vec::new();
        if let Some(labels) = labels {
            let (w, h) = (self.width as usize, self.height as usize);
            semantic::check_labels(labels, w * h, "the view's labels")
                .map_err(Error::InvalidInput)?;
            if self.cfg.style != StyleKind::MeanStd {
                return Err(Error::InvalidInput(
                    "the semantic style term needs the mean/std style statistic, not Gram".into(),
                ));
            }
            let pools = self
                .cfg
                .style_taps
                .iter()
                .map(|t| t.pools())
                .max()
                .unwrap_or(0);
            for m in semantic::class_masks(labels, mask, w, h, pools) {
                let weights = self.cfg.style_taps.iter().map(|&t| {
                    m.at(t)
                        .map(|w| self.ctx.buffer_from("class weight", w))
                        .transpose()
                });
                class_weights.push((m.class, weights.collect::<Result<_>>()?));
            }
        }
        // A tap's pooled mask and Σw; without a mask every position weighs 1.
        let weight_of = |tap: Tap, positions: u32| match &masks {
            Some(levels) => {
                let (mask, sum) = &levels[tap.pools() as usize];
                (Some(mask), *sum)
            }
            None => (None, positions as f32),
        };
        let (cfg, acts, k) = (&self.cfg, &self.acts, &self.kernels);
        let unit2 = self.unit2;
        self.ctx.upload(acts.rgb(), 0, z)?;
        let (content_moments, style_moments, class_moments) = self.ctx.submit(|rec| {
            self.net.forward(rec, acts)?;
            let tap = cfg.content_tap;
            let s = acts.shape(tap)?;
            let (c, positions) = (s.channels, s.width * s.height);
            let (mask, sum_w) = weight_of(tap, positions);
            let (feat, grad) = (acts.tap(tap)?, acts.grad(tap)?);
            let scale =
                (2.0 * cfg.content_weight as f64 / (c as f64 * sum_w as f64 * unit2)) as f32;
            let (n, bytes) = (c * positions, s.bytes());
            let bindings = content_mse::Bindings {
                feat: feat.bind_range(0, bytes),
                target: content.features.bind_range(0, bytes),
                weight: k.weight(mask, positions),
                grad: grad.bind_range(0, bytes),
                sq: self.squares.bind_range(0, bytes),
            };
            let push = content_mse::Push {
                n,
                positions,
                scale,
                accumulate: 0,
            };
            k.content_mse(rec, &bindings, &push, mask.is_some())?;
            let content_moments = k.moments(rec, &self.squares, mask, c, positions)?;
            let mut seeded = vec![tap];
            let mut style_moments = Vec::new();
            for (layer, scratch) in style.layers.iter().zip(&self.gram_scratch) {
                let s = acts.shape(layer.tap)?;
                let (c, pixels) = (s.channels, s.width * s.height);
                let (feat, grad) = (acts.tap(layer.tap)?, acts.grad(layer.tap)?);
                let accumulate = seeded.contains(&layer.tap);
                let (mask, sum_w) = weight_of(layer.tap, pixels);
                let target = &layer.buffer;
                style_moments.push(match scratch {
                    None => {
                        let term = MeanStdTerm {
                            feat,
                            grad,
                            bytes: s.bytes(),
                            channels: c,
                            pixels,
                            target,
                            scale: (2.0 * cfg.style_weight as f64 / (c as f64 * unit2)) as f32,
                            accumulate,
                        };
                        meanstd_term(k, rec, &term, mask)?
                    }
                    Some(GramScratch { raw, diff, sq, fw }) => {
                        // G = F·diag(w)·Fᵀ / Σw is symmetric, and dL/dF = D·F·diag(w).
                        let f = feat.bind_range(0, s.bytes());
                        let fw = match mask {
                            Some(mask) => {
                                let fw = fw.bind_range(0, s.bytes());
                                let bindings = mask_features::Bindings {
                                    feat: f,
                                    weight: mask.bind_range(0, pixels as u64 * 4),
                                    out: fw,
                                };
                                let push = mask_features::Push {
                                    n: c * pixels,
                                    positions: pixels,
                                };
                                k.mask_features(rec, &bindings, &push)?;
                                fw
                            }
                            None => f,
                        };
                        let n = c * c;
                        let bindings = matmul_tiled::Bindings {
                            a: fw,
                            b: f,
                            c: raw.bind(),
                        };
                        self.gram.run(rec, &bindings, &gram_push(c, pixels))?;
                        let norm = n as f64 * sum_w as f64 * unit2 * unit2;
                        let scale = (4.0 * cfg.style_weight as f64 / norm) as f32;
                        let bindings = gram_diff::Bindings {
                            gram: raw.bind(),
                            target: target.bind(),
                            diff: diff.bind(),
                            sq: sq.bind(),
                        };
                        let push = gram_diff::Push {
                            n,
                            inv_sum_w: 1.0 / sum_w,
                            scale,
                        };
                        k.gram_diff(rec, &bindings, &push)?;
                        let bindings = matmul_tiled::Bindings {
                            a: diff.bind(),
                            b: fw,
                            c: grad.bind_range(0, s.bytes()),
                        };
                        let push = matmul_tiled::Push {
                            m: c,
                            n: pixels,
                            k: c,
                            accumulate: accumulate as u32,
                        };
                        self.gram_grad.run(rec, &bindings, &push)?;
                        k.moments(rec, sq, None, 1, n)?
                    }
                });
                seeded.push(layer.tap);
            }
            // The semantic term adds to the style taps' gradients, which the loop above seeded.
            let mut class_moments = Vec::new();
            for (class, weights) in &class_weights {
                let targets = style.matched(*class);
                for ((&tap, target), weight) in cfg.style_taps.iter().zip(targets).zip(weights) {
                    let Some(weight) = weight else { continue };
                    let s = acts.shape(tap)?;
                    let (c, pixels) = (s.channels, s.width * s.height);
                    let norm = c as f64 * unit2;
                    let (feat, grad) = (acts.tap(tap)?, acts.grad(tap)?);
                    let term = MeanStdTerm {
                        feat,
                        grad,
                        bytes: s.bytes(),
                        channels: c,
                        pixels,
                        target: &target.buffer,
                        scale: (2.0 * cfg.semantic_weight as f64 / norm) as f32,
                        accumulate: true,
                    };
                    let m = meanstd_term(k, rec, &term, Some(weight))?;
                    class_moments.push((m, target, norm));
                }
            }
            self.net.backward(rec, acts, &seeded)?;
            Ok((content_moments, style_moments, class_moments))
        })?;
        // Every channel's (weighted) mean of d² has the same Σw: their mean is Σ w·d² / (C·Σw).
        let c = acts.shape(cfg.content_tap)?.channels as usize;
        let rows: Vec<f32> = self.ctx.readback(&content_moments, 0, c * 3)?;
        let mse = rows.chunks_exact(3).map(|t| t[1] as f64).sum::<f64>() / c as f64;
        let content_loss = cfg.content_weight as f64 * mse / unit2;
        let mut style_loss = 0.0;
        for (layer, m) in style.layers.iter().zip(&style_moments) {
            style_loss += cfg.style_weight as f64
                * match layer.kind {
                    StyleKind::MeanStd => {
                        let c = layer.target.len() / 2;
                        let stats = mean_std(&self.ctx.readback(m, 0, c * 3)?);
                        style_term(&stats, &layer.target) / (c as f64 * unit2)
                    }
                    StyleKind::Gram => {
                        let mean = Moments::from_partials(&self.ctx.readback(m, 0, 3)?)[0].mean;
                        mean / (unit2 * unit2)
                    }
                };
        }
        let mut semantic_loss = 0.0;
        for (m, target, norm) in &class_moments {
            let c = target.target.len() / 2;
            let stats = mean_std(&self.ctx.readback(m, 0, c * 3)?);
            semantic_loss += cfg.semantic_weight as f64 * style_term(&stats, &target.target) / norm;
        }
        let grad = self.ctx.readback(acts.grad_rgb(), 0, z.len())?;
        Ok(LossValue {
            content: content_loss as f32,
            style: style_loss as f32,
            semantic: semantic_loss as f32,
            total: (content_loss + style_loss + semantic_loss) as f32,
            grad,
        })
    }
}

/// The push block of the raw Gram product F·Fᵀ of `channels` rows of `pixels` features.
pub(crate) fn gram_push(channels: u32, pixels: u32) -> matmul_tiled::Push {
    matmul_tiled::Push {
        m: channels,
        n: channels,
        k: pixels,
        accumulate: 0,
    }
}

/// One 2×2 average pooling of a width×height mask (row-major), flooring odd sizes like the
/// network's max-pool: returns the pooled mask and its size.
pub fn pool_mask2x2(mask: &[f32], width: usize, height: usize) -> (Vec<f32>, usize, usize) {
    let (ow, oh) = (width / 2, height / 2);
    let mut out = Vec::with_capacity(ow * oh);
    for y in 0..oh {
        for x in 0..ow {
            let at = 2 * y * width + 2 * x;
            out.push(0.25 * (mask[at] + mask[at + 1] + mask[at + width] + mask[at + width + 1]));
        }
    }
    (out, ow, oh)
}

/// The squared size of one unit of the 0-1 image at the network's input: 255² for the Oxford
/// weights' 0-255 input, about 1/0.226² for torchvision's standardised one. Every term divides
/// its squared feature differences by it (Gram entries, quadratic in the features, by its
/// square), so that features are measured per unit of the 0-1 image whatever input range the
/// weights were trained on.
pub fn feature_unit2(weights: &VggWeights) -> f64 {
    let scale = weights.preprocess().affine().scale;
    let unit = scale.iter().map(|&s| s as f64).sum::<f64>() / 3.0;
    unit * unit
}

/// The flat [C][mean, std] of (Σw, mean, M2) triplets: σ = sqrt(M2 / Σw + eps), in f64.
fn mean_std(triplets: &[f32]) -> Vec<f32> {
    let std = |t: &[f32]| (t[2] as f64 / t[0] as f64 + STD_EPS as f64).sqrt() as f32;
    triplets
        .chunks_exact(3)
        .flat_map(|t| [t[1], std(t)])
        .collect()
}

/// The mean/std style term of one tap from flat [C][mean, std] statistics and target:
/// Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)², in f64.
pub fn style_term(stats: &[f32], target: &[f32]) -> f64 {
    let square = |(&s, &t): (&f32, &f32)| (s as f64 - t as f64).powi(2);
    stats.iter().zip(target).map(square).sum()
}

/// One mean/std style term at a tap: its `feat` features (`bytes` of [channels][pixels]), their
/// gradient `grad`, the [C][mean, std] `target` and its weight `scale`.
struct MeanStdTerm<'a> {
    feat: &'a Buffer,
    grad: &'a Buffer,
    bytes: u64,
    channels: u32,
    pixels: u32,
    target: &'a Buffer,
    scale: f32,
    accumulate: bool,
}

/// Records the term's moments under `weight` (every pixel 1 without one) and adds its gradient;
/// returns the moments. The global term and each class of the semantic term are this.
fn meanstd_term(
    k: &LossKernels,
    rec: &mut Recorder<'_>,
    t: &MeanStdTerm<'_>,
    weight: Option<&Buffer>,
) -> Result<Buffer> {
    let m = k.moments(rec, t.feat, weight, t.channels, t.pixels)?;
    let bindings = style_meanstd_bwd::Bindings {
        feat: t.feat.bind_range(0, t.bytes),
        weight: k.weight(weight, t.pixels),
        moments: m.bind(),
        target: t.target.bind(),
        grad: t.grad.bind_range(0, t.bytes),
    };
    let push = style_meanstd_bwd::Push {
        channels: t.channels,
        pixels: t.pixels,
        scale: t.scale,
        eps: STD_EPS,
        accumulate: t.accumulate as u32,
    };
    k.style_meanstd_bwd(rec, &bindings, &push, weight.is_some())?;
    Ok(m)
}
