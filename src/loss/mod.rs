//! Perceptual losses on VGG-19 features (paper §3.3): the content term and the global style
//! term, evaluated with their gradient with respect to the image.
//!
//! Normalisation (so that the weights mean the same at every image size):
//! - content: `content_weight · mean((F(z) − F(c))²)` over the C·H·W elements of the content
//!   tap (relu4_2 by default, the paper's l_c = {4});
//! - style (mean/std): `style_weight · Σ_l (1/C_l) Σ_c (μ_c(F_l(z)) − μ_c(F_l(ŝ)))² +
//!   (σ_c(F_l(z)) − σ_c(F_l(ŝ)))²` over relu2_1, relu3_1, relu4_1 by default, with per-channel
//!   means and standard deviations over the pixels (σ = sqrt(var + 1e-5)). The style image may
//!   have any size: only its statistics are compared.

pub mod kernels;

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::ops::{Moments, ReduceMoments};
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

/// One style tap's target statistics: [C][mean, std] on the device and on the host.
pub struct StyleLayer {
    pub tap: Tap,
    pub stats: Vec<[f32; 2]>,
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
            return Err(Error::InvalidInput("the style loss needs at least one tap".into()));
        }
        if !(cfg.content_weight.is_finite() && cfg.style_weight.is_finite()) {
            return Err(Error::InvalidInput("loss weights must be finite".into()));
        }
        let net = Network::new(ctx, weights)?;
        let acts = Activations::new(&net, 1, width, height, &taps_of(&cfg), true)?;
        let content_len = acts.shape(cfg.content_tap)?.len();
        Ok(PerceptualLoss {
            ctx: ctx.clone(),
            kernels: LossKernels::new(ctx)?,
            moments: ReduceMoments::new(ctx)?,
            squares: Buffer::new(ctx, "content squares", BufferDesc::storage(content_len as u64 * 4))?,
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
            return Err(Error::InvalidInput("the image has non-finite pixels".into()));
        }
        Ok(())
    }

    /// Style statistics of an image of any size (RGB f32 0-1, interleaved H×W×3, row-major).
    pub fn style_targets(&mut self, rgb: &[f32], width: u32, height: u32) -> Result<StyleTargets> {
        Self::check_rgb(rgb, width, height)?;
        let taps = self.cfg.style_taps.clone();
        let acts = Activations::new(&self.net, 1, width, height, &taps, false)?;
        self.ctx.upload(acts.rgb(), 0, rgb)?;
        let partials = self.ctx.submit(|rec| {
            self.net.forward(rec, &acts)?;
            taps.iter()
                .map(|&t| {
                    let s = acts.shape(t)?;
                    self.moments
                        .record(rec, acts.tap(t)?, 0, s.channels, s.width * s.height)
                })
                .collect::<Result<Vec<_>>>()
        })?;
        let mut layers = Vec::new();
        for (&tap, buffer) in taps.iter().zip(&partials) {
            let s = acts.shape(tap)?;
            let stats = mean_std(&self.ctx.readback(buffer, 0, s.channels as usize * 3)?);
            let flat: Vec<f32> = stats.iter().flatten().copied().collect();
            layers.push(StyleLayer {
                tap,
                buffer: self.ctx.buffer_from("style target", &flat)?,
                stats,
            });
        }
        Ok(StyleTargets { layers })
    }

    /// Content features of an image of the loss's own width×height.
    pub fn content_targets(&mut self, rgb: &[f32]) -> Result<ContentTargets> {
        Self::check_rgb(rgb, self.width, self.height)?;
        let tap = self.cfg.content_tap;
        let len = self.acts.shape(tap)?.len();
        let features = Buffer::new(&self.ctx, "content target", BufferDesc::storage(len as u64 * 4))?;
        self.ctx.upload(self.acts.rgb(), 0, rgb)?;
        self.ctx.submit(|rec| {
            self.net.forward(rec, &self.acts)?;
            rec.copy_buffer(self.acts.tap(tap)?, 0, &features, 0, len as u64 * 4)
        })?;
        Ok(ContentTargets { tap, features, len })
    }

    /// The loss terms of `z` and dL/dz (same layout as z: interleaved H×W×3 f32).
    pub fn eval(
        &mut self,
        z: &[f32],
        content: &ContentTargets,
        style: &StyleTargets,
    ) -> Result<LossValue> {
        Self::check_rgb(z, self.width, self.height)?;
        let cfg = &self.cfg;
        if content.tap != cfg.content_tap || content.len != self.acts.shape(cfg.content_tap)?.len() {
            return Err(Error::InvalidInput(format!(
                "content targets are for {} with {} features; this loss wants {} of a {}x{} image",
                content.tap, content.len, cfg.content_tap, self.width, self.height
            )));
        }
        let style_taps: Vec<Tap> = style.layers.iter().map(|l| l.tap).collect();
        if style_taps != cfg.style_taps {
            return Err(Error::InvalidInput(format!(
                "style targets are for taps {style_taps:?}, this loss uses {:?}",
                cfg.style_taps
            )));
        }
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
            let content_moments = self.moments.record(rec, &self.squares, 0, 1, content.len as u32)?;
            let mut style_moments = Vec::new();
            for layer in &style.layers {
                let s = acts.shape(layer.tap)?;
                let pixels = s.width * s.height;
                let feat = acts.tap(layer.tap)?;
                let m = self.moments.record(rec, feat, 0, s.channels, pixels)?;
                self.kernels.style_meanstd_bwd(
                    rec,
                    feat,
                    &m,
                    &layer.buffer,
                    acts.grad(layer.tap)?,
                    s.channels,
                    pixels,
                    2.0 * cfg.style_weight / s.channels as f32,
                    STD_EPS,
                    seeded.contains(&layer.tap),
                )?;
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
            let stats = mean_std(&self.ctx.readback(m, 0, layer.stats.len() * 3)?);
            style_loss += cfg.style_weight as f64 * style_term(&stats, &layer.stats);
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

/// [C][mean, std] from the (count, mean, M2) triplets of `ReduceMoments`.
fn mean_std(partials: &[f32]) -> Vec<[f32; 2]> {
    Moments::from_partials(partials)
        .iter()
        .map(|m| [m.mean as f32, (m.variance + STD_EPS as f64).sqrt() as f32])
        .collect()
}

/// (1/C) Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)², in f64.
fn style_term(stats: &[[f32; 2]], target: &[[f32; 2]]) -> f64 {
    let sum: f64 = stats
        .iter()
        .zip(target)
        .map(|(s, t)| (s[0] as f64 - t[0] as f64).powi(2) + (s[1] as f64 - t[1] as f64).powi(2))
        .sum();
    sum / stats.len() as f64
}
