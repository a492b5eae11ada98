//! Perceptual losses on VGG-19 features (paper §3.3): the content term and the global style
//! term, evaluated with their gradient with respect to the image.
//!
//! Normalisation (so that the weights mean the same at every image size):
//! - content: `content_weight · mean((F(z) − F(c))²)` over the C·H·W elements of the content
//!   tap (relu4_2 by default, the paper's l_c = {4});
//! - style (mean/std): `style_weight · Σ_l Σ_c (μ_c(F_l(z)) − μ_c(F_l(ŝ)))² +
//!   (σ_c(F_l(z)) − σ_c(F_l(ŝ)))²` over relu2_1, relu3_1, relu4_1 by default: the paper's squared
//!   norms of the per-channel mean and standard-deviation vectors (means and σ = sqrt(var + 1e-5)
//!   over the pixels). The style image may have any size: only its statistics are compared.
//!   Summed over channels but averaged over content elements, the defaults (10, 1) weigh the
//!   two terms so that `style2d` visibly moves a photo's palette while keeping its structure;
//! - style (Gram, the option): `style_weight · Σ_l mean((G_l(z) − G_l(ŝ))²)` over the C_l²
//!   entries, with `G = F·Fᵀ / (H·W)`.
//!
//! Masked evaluation ([`PerceptualLoss::eval_masked`], paper §3.3: the sky and background stay out
//! of the losses) takes a per-pixel foreground weight m ∈ [0,1]. The mask goes down the network
//! by the same 2×2 pooling as the features, as an average, and with the max-pool's floor for odd
//! sizes (a last row or column that the pool drops is dropped from the mask too): every feature
//! position p of a tap gets a weight w_p ([`pool_mask2x2`]). Then, with Σw over that tap's positions:
//! - content: `content_weight · Σ_{c,p} w_p (F(z) − F(c))² / (C · Σw)`;
//! - style (mean/std): the same Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)² with weighted statistics of z,
//!   `μ_c = Σ_p w_p F / Σw`, `σ_c = sqrt(Σ_p w_p (F − μ_c)² / Σw + 1e-5)`, and their exact
//!   gradients (dμ/dF = w/Σw, dσ/dF = w(F−μ)/(σΣw));
//! - style (Gram): the same mean over the C² entries with `G = F·diag(w)·Fᵀ / Σw`.
//!
//! Only z is masked: the style image's statistics and the content image's features are the
//! unmasked targets. An all-ones mask gives the unmasked loss (up to rounding: Σw = H·W).

pub mod kernels;

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::ops::{MatmulTiled, Moments, ReduceMoments};
use crate::gpu::{Buffer, BufferDesc, Context};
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
    pub style: StyleKind,
    pub content_tap: Tap,
    pub style_taps: Vec<Tap>,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            content_weight: 10.0,
            style_weight: 1.0,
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

/// The style image's statistics at every style tap.
pub struct StyleTargets {
    pub layers: Vec<StyleLayer>,
}

/// The content image's features at the content tap, on the device.
pub struct ContentTargets {
    pub tap: Tap,
    features: Buffer,
    len: usize,
}

impl ContentTargets {
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn features(&self) -> &Buffer {
        &self.features
    }
}

/// The loss terms (weights applied) and dL/dz, interleaved H×W×3 like z.
#[derive(Clone, Debug)]
pub struct LossValue {
    pub content: f32,
    pub style: f32,
    pub total: f32,
    pub grad: Vec<f32>,
}

/// Content + style loss of images of one size through a frozen VGG-19 on the GPU.
pub struct PerceptualLoss {
    ctx: Arc<Context>,
    net: Network,
    kernels: LossKernels,
    moments: ReduceMoments,
    cfg: LossConfig,
    width: u32,
    height: u32,
    acts: Activations,
    squares: Buffer,
    /// F·Fᵀ and d·F for the Gram option.
    gram: MatmulTiled,
    gram_grad: MatmulTiled,
    /// Per style tap (Gram only): the raw product, the scaled difference and its squares.
    gram_scratch: Vec<[Buffer; 3]>,
}

fn taps_of(cfg: &LossConfig) -> Vec<Tap> {
    let mut taps = cfg.style_taps.clone();
    taps.push(cfg.content_tap);
    taps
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
        if !(cfg.content_weight.is_finite() && cfg.style_weight.is_finite()) {
            return Err(Error::InvalidInput("loss weights must be finite".into()));
        }
        let net = Network::new(ctx, weights)?;
        let acts = Activations::new(&net, 1, width, height, &taps_of(&cfg), true)?;
        let content_len = acts.shape(cfg.content_tap)?.len();
        let mut gram_scratch = Vec::new();
        if cfg.style == StyleKind::Gram {
            for &tap in &cfg.style_taps {
                let c = acts.shape(tap)?.channels as u64;
                let make = || Buffer::new(ctx, "gram scratch", BufferDesc::storage(c * c * 4));
                gram_scratch.push([make()?, make()?, make()?]);
            }
        }
        Ok(PerceptualLoss {
            gram: MatmulTiled::new(ctx, false, true)?,
            gram_grad: MatmulTiled::new(ctx, false, false)?,
            gram_scratch,
            ctx: ctx.clone(),
            kernels: LossKernels::new(ctx)?,
            moments: ReduceMoments::new(ctx)?,
            squares: Buffer::new(
                ctx,
                "content squares",
                BufferDesc::storage(content_len as u64 * 4),
            )?,
            net,
            cfg,
            width,
            height,
            acts,
        })
    }

    pub fn config(&self) -> &LossConfig {
        &self.cfg
    }

    pub fn network(&self) -> &Network {
        &self.net
    }

    fn check_rgb(rgb: &[f32], width: u32, height: u32) -> Result<()> {
        let want = width as usize * height as usize * 3;
        if rgb.len() != want {
            return Err(Error::InvalidInput(format!(
                "an RGB image of {width}x{height} has {want} floats, got {}",
                rgb.len()
            )));
        }
        if !rgb.iter().all(|v| v.is_finite()) {
            return Err(Error::InvalidInput(
                "the image has non-finite pixels".into(),
            ));
        }
        Ok(())
    }

    /// Style statistics of an image of any size (RGB f32 0-1, interleaved H×W×3, row-major).
    pub fn style_targets(&mut self, rgb: &[f32], width: u32, height: u32) -> Result<StyleTargets> {
        Self::check_rgb(rgb, width, height)?;
        let taps = self.cfg.style_taps.clone();
        let kind = self.cfg.style;
        let acts = Activations::new(&self.net, 1, width, height, &taps, false)?;
        self.ctx.upload(acts.rgb(), 0, rgb)?;
        let stats = self.ctx.submit(|rec| {
            self.net.forward(rec, &acts)?;
            taps.iter()
                .map(|&t| {
                    let s = acts.shape(t)?;
                    let feat = acts.tap(t)?;
                    match kind {
                        StyleKind::MeanStd => {
                            self.moments
                                .record(rec, feat, 0, s.channels, s.width * s.height)
                        }
                        StyleKind::Gram => {
                            let c = s.channels;
                            let raw = Buffer::new(
                                rec.context(),
                                "style gram",
                                BufferDesc::storage(c as u64 * c as u64 * 4),
                            )?;
                            let f = feat.bind_range(0, s.bytes());
                            self.gram.record(
                                rec,
                                f,
                                f,
                                raw.bind(),
                                c,
                                c,
                                s.width * s.height,
                                false,
                            )?;
                            Ok(raw)
                        }
                    }
                })
                .collect::<Result<Vec<_>>>()
        })?;
        let mut layers = Vec::new();
        for (&tap, buffer) in taps.iter().zip(&stats) {
            let s = acts.shape(tap)?;
            let c = s.channels as usize;
            let target: Vec<f32> = match kind {
                StyleKind::MeanStd => mean_std(&self.ctx.readback(buffer, 0, c * 3)?)
                    .into_iter()
                    .flatten()
                    .collect(),
                StyleKind::Gram => {
                    let inv = 1.0 / (s.width * s.height) as f32;
                    let raw: Vec<f32> = self.ctx.readback(buffer, 0, c * c)?;
                    raw.iter().map(|v| v * inv).collect()
                }
            };
            layers.push(StyleLayer {
                tap,
                kind,
                buffer: self.ctx.buffer_from("style target", &target)?,
                target,
            });
        }
        Ok(StyleTargets { layers })
    }

    /// Content features of an image of the loss's own width×height.
    pub fn content_targets(&mut self, rgb: &[f32]) -> Result<ContentTargets> {
        Self::check_rgb(rgb, self.width, self.height)?;
        let tap = self.cfg.content_tap;
        let len = self.acts.shape(tap)?.len();
        let features = Buffer::new(
            &self.ctx,
            "content target",
            BufferDesc::storage(len as u64 * 4),
        )?;
        self.ctx.upload(self.acts.rgb(), 0, rgb)?;
        self.ctx.submit(|rec| {
            self.net.forward(rec, &self.acts)?;
            rec.copy_buffer(self.acts.tap(tap)?, 0, &features, 0, len as u64 * 4)
        })?;
        Ok(ContentTargets { tap, features, len })
    }

    /// Checks that `z` and the targets fit this loss.
    fn check_eval(&self, z: &[f32], content: &ContentTargets, style: &StyleTargets) -> Result<()> {
        Self::check_rgb(z, self.width, self.height)?;
        let cfg = &self.cfg;
        if content.tap != cfg.content_tap || content.len != self.acts.shape(cfg.content_tap)?.len()
        {
            return Err(Error::InvalidInput(format!(
                "content targets are for {} with {} features; this loss wants {} of a {}x{} image",
                content.tap, content.len, cfg.content_tap, self.width, self.height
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

    /// The loss terms of `z` and dL/dz (same layout as z: interleaved H×W×3 f32).
    pub fn eval(
        &mut self,
        z: &[f32],
        content: &ContentTargets,
        style: &StyleTargets,
    ) -> Result<LossValue> {
        self.check_eval(z, content, style)?;
        let cfg = &self.cfg;
        let acts = &self.acts;
        self.ctx.upload(acts.rgb(), 0, z)?;
        let (content_moments, style_moments) = self.ctx.submit(|rec| {
            self.net.forward(rec, acts)?;
            let mut seeded = Vec::new();
            let tap = cfg.content_tap;
            self.kernels.content_mse(
                rec,
                acts.tap(tap)?,
                &content.features,
                acts.grad(tap)?,
                &self.squares,
                content.len,
                2.0 * cfg.content_weight / content.len as f32,
                false,
            )?;
            seeded.push(tap);
            let content_moments =
                self.moments
                    .record(rec, &self.squares, 0, 1, content.len as u32)?;
            let mut style_moments = Vec::new();
            for (i, layer) in style.layers.iter().enumerate() {
                let s = acts.shape(layer.tap)?;
                let (c, pixels) = (s.channels, s.width * s.height);
                let feat = acts.tap(layer.tap)?;
                let grad = acts.grad(layer.tap)?;
                let accumulate = seeded.contains(&layer.tap);
                let m = match cfg.style {
                    StyleKind::MeanStd => {
                        let m = self.moments.record(rec, feat, 0, c, pixels)?;
                        self.kernels.style_meanstd_bwd(
                            rec,
                            feat,
                            &m,
                            &layer.buffer,
                            grad,
                            c,
                            pixels,
                            2.0 * cfg.style_weight,
                            STD_EPS,
                            accumulate,
                        )?;
                        m
                    }
                    StyleKind::Gram => {
                        let [raw, diff, sq] = &self.gram_scratch[i];
                        let f = feat.bind_range(0, s.bytes());
                        let n = c as usize * c as usize;
                        self.gram
                            .record(rec, f, f, raw.bind(), c, c, pixels, false)?;
                        self.kernels.gram_diff(
                            rec,
                            raw,
                            &layer.buffer,
                            diff,
                            sq,
                            n,
                            1.0 / pixels as f32,
                            4.0 * cfg.style_weight / (n as f32 * pixels as f32),
                        )?;
                        self.gram_grad.record(
                            rec,
                            diff.bind(),
                            f,
                            grad.bind_range(0, s.bytes()),
                            c,
                            pixels,
                            c,
                            accumulate,
                        )?;
                        self.moments.record(rec, sq, 0, 1, n as u32)?
                    }
                };
                seeded.push(layer.tap);
                style_moments.push(m);
            }
            self.net.backward(rec, acts, &seeded)?;
            Ok((content_moments, style_moments))
        })?;
        let mse = Moments::from_partials(&self.ctx.readback(&content_moments, 0, 3)?)[0].mean;
        let content_loss = cfg.content_weight as f64 * mse;
        let mut style_loss = 0.0;
        for (layer, m) in style.layers.iter().zip(&style_moments) {
            style_loss += cfg.style_weight as f64
                * match layer.kind {
                    StyleKind::MeanStd => {
                        let c = layer.target.len() / 2;
                        let stats = mean_std(&self.ctx.readback(m, 0, c * 3)?);
                        let target: Vec<[f32; 2]> =
                            layer.target.chunks_exact(2).map(|t| [t[0], t[1]]).collect();
                        style_term(&stats, &target)
                    }
                    StyleKind::Gram => Moments::from_partials(&self.ctx.readback(m, 0, 3)?)[0].mean,
                };
        }
        let grad = self.ctx.readback(acts.grad_rgb(), 0, z.len())?;
        Ok(LossValue {
            content: content_loss as f32,
            style: style_loss as f32,
            total: (content_loss + style_loss) as f32,
            grad,
        })
    }

    /// As [`Self::eval`], with a per-pixel foreground weight in [0,1] (`mask`: width×height,
    /// row-major; e.g. a pixel's coverage). See the module documentation for the normalisation:
    /// the content term averages only over weighted feature positions and z's style statistics
    /// are weighted means and standard deviations over them. dL/dF is zero at feature positions
    /// of weight zero; dL/dz reaches a pixel of mask zero only through the receptive field of
    /// weighted positions (pixels near the foreground), never from the masked-out region alone.
    /// Errors if a tap has no weight at all (nothing visible).
    pub fn eval_masked(
        &mut self,
        z: &[f32],
        mask: &[f32],
        content: &ContentTargets,
        style: &StyleTargets,
    ) -> Result<LossValue> {
        self.check_eval(z, content, style)?;
        let cfg = &self.cfg;
        let (width, height) = (self.width as usize, self.height as usize);
        if mask.len() != width * height {
            return Err(Error::InvalidInput(format!(
                "a mask of {width}x{height} has {} floats, got {}",
                width * height,
                mask.len()
            )));
        }
        if !mask.iter().all(|m| (0.0..=1.0).contains(m)) {
            return Err(Error::InvalidInput(
                "mask weights must lie in [0, 1]".into(),
            ));
        }
        // One pooled mask per tap (content and style taps may share one).
        let mut levels = vec![(mask.to_vec(), width, height)];
        let mut weights: Vec<(Tap, Buffer, f32)> = Vec::new();
        for tap in taps_of(cfg) {
            if weights.iter().any(|(t, ..)| *t == tap) {
                continue;
            }
            while levels.len() <= tap.pools() as usize {
                let (m, w, h) = levels.last().unwrap();
                levels.push(pool_mask2x2(m, *w, *h));
            }
            let (m, w, h) = &levels[tap.pools() as usize];
            let s = self.acts.shape(tap)?;
            if (s.width as usize, s.height as usize) != (*w, *h) {
                return Err(Error::InvalidInput(format!(
                    "the mask pooled to {tap} is {w}x{h}, its features are {}x{}",
                    s.width, s.height
                )));
            }
            let sum: f64 = m.iter().map(|&v| v as f64).sum();
            if sum <= 0.0 {
                return Err(Error::InvalidInput(format!(
                    "the mask covers nothing at {tap} ({w}x{h} positions): nothing is visible to the loss"
                )));
            }
            weights.push((tap, self.ctx.buffer_from("loss mask", m)?, sum as f32));
        }
        let weight_of = |tap: Tap| {
            let (_, buffer, sum) = weights
                .iter()
                .find(|(t, ..)| *t == tap)
                .expect("every tap of the loss has its mask");
            (buffer, *sum)
        };
        let acts = &self.acts;
        self.ctx.upload(acts.rgb(), 0, z)?;
        let (content_moments, style_moments) = self.ctx.submit(|rec| {
            self.net.forward(rec, acts)?;
            let tap = cfg.content_tap;
            let s = acts.shape(tap)?;
            let (c, positions) = (s.channels, s.width * s.height);
            let (weight, sum_w) = weight_of(tap);
            self.kernels.content_mse_masked(
                rec,
                acts.tap(tap)?,
                &content.features,
                weight,
                acts.grad(tap)?,
                &self.squares,
                c,
                positions,
                2.0 * cfg.content_weight / (c as f32 * sum_w),
                false,
            )?;
            let mut seeded = vec![tap];
            let content_moments =
                self.kernels
                    .masked_moments(rec, &self.squares, weight, c, positions)?;
            let mut style_moments = Vec::new();
            for (i, layer) in style.layers.iter().enumerate() {
                let s = acts.shape(layer.tap)?;
                let (c, pixels) = (s.channels, s.width * s.height);
                let feat = acts.tap(layer.tap)?;
                let grad = acts.grad(layer.tap)?;
                let accumulate = seeded.contains(&layer.tap);
                let (weight, sum_w) = weight_of(layer.tap);
                let m = match cfg.style {
                    StyleKind::MeanStd => {
                        let m = self.kernels.masked_moments(rec, feat, weight, c, pixels)?;
                        self.kernels.style_meanstd_masked_bwd(
                            rec,
                            feat,
                            weight,
                            &m,
                            &layer.buffer,
                            grad,
                            c,
                            pixels,
                            2.0 * cfg.style_weight,
                            STD_EPS,
                            accumulate,
                        )?;
                        m
                    }
                    StyleKind::Gram => {
                        // G = F·diag(w)·Fᵀ / Σw is symmetric, and dL/dF = D·F·diag(w).
                        let [raw, diff, sq] = &self.gram_scratch[i];
                        let weighted = Buffer::new(
                            rec.context(),
                            "masked features",
                            BufferDesc::storage(s.bytes()),
                        )?;
                        self.kernels
                            .mask_features(rec, feat, weight, &weighted, c, pixels)?;
                        let n = c as usize * c as usize;
                        self.gram.record(
                            rec,
                            weighted.bind(),
                            feat.bind_range(0, s.bytes()),
                            raw.bind(),
                            c,
                            c,
                            pixels,
                            false,
                        )?;
                        self.kernels.gram_diff(
                            rec,
                            raw,
                            &layer.buffer,
                            diff,
                            sq,
                            n,
                            1.0 / sum_w,
                            4.0 * cfg.style_weight / (n as f32 * sum_w),
                        )?;
                        self.gram_grad.record(
                            rec,
                            diff.bind(),
                            weighted.bind(),
                            grad.bind_range(0, s.bytes()),
                            c,
                            pixels,
                            c,
                            accumulate,
                        )?;
                        self.moments.record(rec, sq, 0, 1, n as u32)?
                    }
                };
                seeded.push(layer.tap);
                style_moments.push(m);
            }
            self.net.backward(rec, acts, &seeded)?;
            Ok((content_moments, style_moments))
        })?;
        // Every channel's weighted mean of d² has the same Σw: their mean is Σ w·d² / (C·Σw).
        let rows: Vec<f32> = self.ctx.readback(
            &content_moments,
            0,
            acts.shape(cfg.content_tap)?.channels as usize * 3,
        )?;
        let mse = rows.chunks_exact(3).map(|t| t[1] as f64).sum::<f64>() / (rows.len() / 3) as f64;
        let content_loss = cfg.content_weight as f64 * mse;
        let mut style_loss = 0.0;
        for (layer, m) in style.layers.iter().zip(&style_moments) {
            style_loss += cfg.style_weight as f64
                * match layer.kind {
                    StyleKind::MeanStd => {
                        let c = layer.target.len() / 2;
                        let stats: Vec<[f32; 2]> = self
                            .ctx
                            .readback::<f32>(m, 0, c * 3)?
                            .chunks_exact(3)
                            .map(|t| {
                                let var = t[2] as f64 / t[0] as f64;
                                [t[1], (var + STD_EPS as f64).sqrt() as f32]
                            })
                            .collect();
                        let target: Vec<[f32; 2]> =
                            layer.target.chunks_exact(2).map(|t| [t[0], t[1]]).collect();
                        style_term(&stats, &target)
                    }
                    StyleKind::Gram => Moments::from_partials(&self.ctx.readback(m, 0, 3)?)[0].mean,
                };
        }
        let grad = self.ctx.readback(acts.grad_rgb(), 0, z.len())?;
        Ok(LossValue {
            content: content_loss as f32,
            style: style_loss as f32,
            total: (content_loss + style_loss) as f32,
            grad,
        })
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

/// [C][mean, std] from the (count, mean, M2) triplets of `ReduceMoments`.
fn mean_std(partials: &[f32]) -> Vec<[f32; 2]> {
    Moments::from_partials(partials)
        .iter()
        .map(|m| [m.mean as f32, (m.variance + STD_EPS as f64).sqrt() as f32])
        .collect()
}

/// Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)², in f64.
fn style_term(stats: &[[f32; 2]], target: &[[f32; 2]]) -> f64 {
    let sum: f64 = stats
        .iter()
        .zip(target)
        .map(|(s, t)| (s[0] as f64 - t[0] as f64).powi(2) + (s[1] as f64 - t[1] as f64).powi(2))
        .sum();
    sum
}
