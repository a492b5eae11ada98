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
//! losses) is a per-pixel foreground weight m ∈ \[0,1\]. The mask goes down the network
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
//! sky, as z's leave out the scene's (paper §3.3). The semantic term always matches mean/std: a
//! class's share of a view is too few positions for a C×C Gram matrix at the deep taps. With the
//! Gram option the global term matches Gram matrices beside it, and a view class that no style
//! class matches is held to the whole image's mean/std ([`StyleTargets::unmatched`]).
//!
//! The colour term (not the paper's: its VGG taps barely move mean colour, README "Where the
//! colours are held back") is the same mean/std distance at [`Tap::Input`], the network's
//! preprocessed input, so its 3 "channels" are the image's colours per unit of the 0-1 image:
//! `colour_weight · mean_ch (Δμ_ch² + Δσ_ch²)` per view class against its matched style class,
//! summed over the classes like the semantic term, or once over the whole (masked) view
//! without labels. Its gradient is added into the input gradient ([`Network::backward`]).

pub mod kernels;
pub mod matting;
pub mod seam;
pub mod semantic;

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::cpu::loss::mean_std;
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

/// λ_col's default, chosen by measurement (README, "Where the colours are held back").
pub const COLOUR_WEIGHT: f32 = 100.0;

/// Which style statistic is matched.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum StyleKind {
    /// Per-channel mean and standard deviation (the paper's global style loss).
    MeanStd,
    /// Gram matrices of the channels (Gatys et al.).
    Gram,
}

/// Weights and VGG-19 taps of the perceptual loss (paper §3.3); the defaults are the paper's.
#[derive(Clone, Debug, PartialEq)]
pub struct LossConfig {
    /// λ_c, the weight of the content term (10 by default).
    pub content_weight: f32,
    /// λ_gs, the weight of the global style term (1 by default).
    pub style_weight: f32,
    /// λ_ls, the weight of the local semantic style term (used when labels are given).
    pub semantic_weight: f32,
    /// λ_col, the weight of the colour term: mean/std at [`Tap::Input`], per class with labels
    /// as the semantic term is, over the whole view without (0 leaves it out).
    pub colour_weight: f32,
    /// Statistic the global style term matches: mean/std (the paper's) or Gram; the semantic
    /// and colour terms match mean/std either way.
    pub style: StyleKind,
    /// Tap of the content term, relu4_2 by default (the paper's l_c = {4}).
    pub content_tap: Tap,
    /// Taps of the global and semantic style terms, relu2_1, relu3_1, relu4_1 by default (the
    /// paper's l_s = {2, 3, 4}); at least one, and never [`Tap::Input`].
    pub style_taps: Vec<Tap>,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            content_weight: 10.0,
            style_weight: 1.0,
            semantic_weight: 0.1,
            colour_weight: COLOUR_WEIGHT,
            style: StyleKind::MeanStd,
            content_tap: Tap::Relu4_2,
            style_taps: vec![Tap::Relu2_1, Tap::Relu3_1, Tap::Relu4_1],
        }
    }
}

/// One style tap's target statistics, on the device and on the host: \[C\]\[mean, std\] for
/// [`StyleKind::MeanStd`], the \[C\]\[C\] Gram matrix for [`StyleKind::Gram`].
pub struct StyleLayer {
    /// Tap the statistics were taken at.
    pub tap: Tap,
    /// Which statistic `target` holds.
    pub kind: StyleKind,
    /// Target statistics in VGG feature units, laid out as the struct doc says (also uploaded to
    /// the device buffer).
    pub target: Vec<f32>,
    buffer: Buffer,
}

/// The style image's statistics at every style tap (without its sky when it has labels), and
/// each labelled class's mean/std statistics.
pub struct StyleTargets {
    /// Whole-image statistics, one per statistics tap (the style taps, then [`Tap::Input`] when
    /// the colour term is on), of the configured statistic ([`LossConfig::style`]).
    pub layers: Vec<StyleLayer>,
    /// Each class present in the style labels at every style tap; empty without labels.
    pub classes: Vec<ClassTargets>,
    /// With labels and Gram `layers`: the whole image's mean/std statistics, which a view class
    /// that matches no style class is held to (the semantic term matches mean/std). `None`
    /// where `layers` serve.
    pub unmatched: Option<Vec<StyleLayer>>,
}

/// One class of the style image: its mean/std statistics at every style tap.
pub struct ClassTargets {
    /// Style-image class these statistics are of.
    pub class: Class,
    /// Its mean/std statistics, one per statistics tap, in the order of [`StyleTargets::layers`].
    pub layers: Vec<StyleLayer>,
}

impl StyleTargets {
    /// The mean/std statistics that the view's `class` is matched to: its own, an ancestor's
    /// ([`Class::rematch`]), or the whole image's.
    pub fn matched(&self, class: Class) -> &[StyleLayer] {
        let find = |c: Class| self.classes.iter().find(|t| t.class == c);
        let whole = self.unmatched.as_deref().unwrap_or(&self.layers);
        class
            .rematch(|c| find(c).is_some())
            .and_then(find)
            .map_or(whole, |t| &t.layers)
    }
}

/// One style tap's target statistics on the host alone: a [`StyleLayer`] without its buffer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayerStats {
    /// Tap the statistics were taken at.
    pub tap: Tap,
    /// Which statistic `target` holds.
    pub kind: StyleKind,
    /// \[C\]\[mean, std\] for [`StyleKind::MeanStd`], the \[C\]\[C\] Gram matrix for
    /// [`StyleKind::Gram`].
    pub target: Vec<f32>,
}

/// [`StyleTargets`] on the host alone, which a render-farm job stores once for all its shards
/// (`stylize::patches::StoredTargets`): the whole image's layers, then each class's, by class
/// id ([`Class`]), in the order [`PerceptualLoss::style_targets`] gives them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StyleStats {
    /// The whole image's (without its sky when it has labels), one per statistics tap.
    pub layers: Vec<LayerStats>,
    /// Each class present in the labels: its id and its layers.
    pub classes: Vec<(u8, Vec<LayerStats>)>,
    /// [`StyleTargets::unmatched`]: with labels and Gram `layers`, the whole image's mean/std.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unmatched: Option<Vec<LayerStats>>,
}

impl StyleTargets {
    /// The statistics without their device buffers.
    pub fn stats(&self) -> StyleStats {
        let host = |layers: &[StyleLayer]| -> Vec<LayerStats> {
            (layers.iter())
                .map(|l| LayerStats {
                    tap: l.tap,
                    kind: l.kind,
                    target: l.target.clone(),
                })
                .collect()
        };
        StyleStats {
            layers: host(&self.layers),
            classes: (self.classes.iter())
                .map(|c| (c.class as u8, host(&c.layers)))
                .collect(),
            unmatched: self.unmatched.as_deref().map(host),
        }
    }
}

/// The content image's features at the content tap, on the device.
pub struct ContentTargets {
    /// Tap the features were taken at (the loss's `content_tap`).
    pub tap: Tap,
    features: Buffer,
}

/// The loss terms (weights applied) and dL/dz, interleaved H×W×3 like z.
#[derive(Clone, Debug)]
pub struct LossValue {
    /// Content term, λ_c times the (masked) mean squared feature difference.
    pub content: f32,
    /// Global style term, λ_gs times the sum over style taps.
    pub style: f32,
    /// Local semantic style term (λ_ls); 0 without labels.
    pub semantic: f32,
    /// Colour term (λ_col) at the network input; 0 when `colour_weight` is 0.
    pub colour: f32,
    /// Sum of the four terms above.
    pub total: f32,
    /// dL_total/dz, interleaved H×W×3 f32 like z.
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
    /// F·Fᵀ and d·F for the Gram option.
    gram: MatmulTiled,
    gram_grad: MatmulTiled,
    /// Images run through VGG-19 for style targets so far ([`PerceptualLoss::style_passes`]).
    style_passes: u64,
}

/// One style term of an evaluation: z's statistics at `layer`'s tap under `weight` (every
/// position 1 without one; Σw `sum_w`) against `layer`, weighed by `lambda`, counted in
/// `term`. The global term has one per style tap, the semantic term one per class and tap,
/// the colour term one per class (or one for the view without labels) at [`Tap::Input`].
struct StyleTerm<'a> {
    layer: &'a StyleLayer,
    weight: Option<&'a Buffer>,
    sum_w: f32,
    lambda: f32,
    term: Term,
}

/// Which of [`LossValue`]'s figures a style term adds to.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Term {
    Style,
    Semantic,
    Colour,
}

/// A tap's features in `acts`, [channels][positions], with those two sizes.
fn features(acts: &Activations, tap: Tap) -> Result<(&Buffer, u32, u32)> {
    let s = acts.shape(tap)?;
    Ok((acts.tap(tap)?, s.channels, s.width * s.height))
}

impl PerceptualLoss {
    /// The loss for `width`×`height` views through the VGG-19 `weights`; refuses no style tap, a
    /// weight that is not finite, or [`Tap::Input`] as a content or style tap.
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
        let terms = [
            cfg.content_weight,
            cfg.style_weight,
            cfg.semantic_weight,
            cfg.colour_weight,
        ];
        if !terms.iter().all(|w| w.is_finite()) {
            return Err(Error::InvalidInput("loss weights must be finite".into()));
        }
        if cfg.content_tap == Tap::Input || cfg.style_taps.contains(&Tap::Input) {
            return Err(Error::InvalidInput(
                "the input is the colour term's tap (colour_weight), not a content or style tap"
                    .into(),
            ));
        }
        let net = Network::new(ctx, weights)?;
        let taps = [cfg.style_taps.as_slice(), &[cfg.content_tap]].concat();
        let acts = Activations::new(&net, 1, width, height, &taps, true)?;
        Ok(PerceptualLoss {
            gram: MatmulTiled::new(ctx, false, true)?,
            gram_grad: MatmulTiled::new(ctx, false, false)?,
            ctx: ctx.clone(),
            kernels: LossKernels::new(ctx)?,
            unit2: feature_unit2(weights),
            net,
            cfg,
            width,
            height,
            acts,
            style_passes: 0,
        })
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
        check_rgb("an RGB image", rgb, width, height)?;
        let taps = &self.statistics_taps();
        let (w, h) = (width as usize, height as usize);
        // The weights at every tap of the whole image (less its sky with labels; every pixel 1
        // without), with their sums, and of each class.
        let mut whole: Vec<Option<Buffer>> = taps.iter().map(|_| None).collect();
        let positions = |t: &Tap| ((w >> t.pools()) * (h >> t.pools())) as f64;
        let mut whole_sum: Vec<f64> = taps.iter().map(positions).collect();
        let mut classes = Vec::new();
        if let Some(labels) = labels {
            let pools = self.check_labels(labels, w * h, "the style labels")?;
            let ground = semantic::without_sky(labels, w, h, pools);
            if let Some(t) = taps
                .iter()
                .find(|t| ground[t.pools() as usize].1 < semantic::MIN_CLASS_WEIGHT)
            {
                return Err(Error::InvalidInput(format!(
                    "the style labels leave too little that is not sky for {t}: is the label map the style image's?"
                )));
            }
            let masks = semantic::class_masks(labels, None, w, h, pools);
            let present = semantic::present(&masks, taps);
            let upload = |levels: &[(Vec<f32>, f64)]| -> Result<Vec<Option<Buffer>>> {
                let level = |t: &Tap| &levels[t.pools() as usize].0;
                let buffer = |t| self.ctx.buffer_from("style weight", level(t)).map(Some);
                taps.iter().map(buffer).collect()
            };
            whole = upload(&ground)?;
            whole_sum = taps.iter().map(|t| ground[t.pools() as usize].1).collect();
            for m in masks.iter().filter(|m| present.contains(&m.class)) {
                classes.push((m.class, upload(&m.levels)?));
            }
        }
        // The sets of statistics: the whole image's of the configured kind; with labels, the
        // whole image's mean/std too when that kind is Gram (what the semantic term holds a
        // class without a match to); each class's mean/std.
        let global = self.cfg.style;
        let unmatched = labels.is_some() && global != StyleKind::MeanStd;
        let mut sets = vec![(&whole, global)];
        sets.extend(unmatched.then_some((&whole, StyleKind::MeanStd)));
        sets.extend(classes.iter().map(|(_, w)| (w, StyleKind::MeanStd)));
        let acts = Activations::new(&self.net, 1, width, height, taps, false)?;
        self.ctx.upload(acts.rgb(), 0, rgb)?;
        // Per set and tap: the (Σw, mean, M2) triplets, or the raw Gram product F·diag(w)·Fᵀ.
        let stats = self.ctx.submit(|rec| {
            self.net.forward(rec, &acts)?;
            let mut stats = Vec::new();
            for (weights, kind) in &sets {
                for (&tap, weight) in taps.iter().zip(*weights) {
                    let (feat, c, pixels) = features(&acts, tap)?;
                    stats.push(match stat_at(tap, *kind) {
                        StyleKind::MeanStd => {
                            self.kernels
                                .moments(rec, feat, weight.as_ref(), c, pixels)?
                        }
                        StyleKind::Gram => {
                            self.gram_product(rec, feat, weight.as_ref(), c, pixels)?.0
                        }
                    });
                }
            }
            Ok(stats)
        })?;
        self.style_passes += 1;
        let mut read = Vec::new();
        for ((_, kind), stats) in sets.iter().zip(stats.chunks(taps.len())) {
            let mut layers = Vec::new();
            for ((&tap, stat), sum_w) in taps.iter().zip(stats).zip(&whole_sum) {
                let (_, c, _) = features(&acts, tap)?;
                let kind = stat_at(tap, *kind);
                let target = match kind {
                    StyleKind::MeanStd => self.read_mean_std(stat, c)?,
                    StyleKind::Gram => {
                        // Only the whole image's set is Gram: G = F·diag(w)·Fᵀ / Σw.
                        let inv = (1.0 / sum_w) as f32;
                        let raw: Vec<f32> = self.ctx.readback(stat, 0, (c * c) as usize)?;
                        raw.iter().map(|v| v * inv).collect()
                    }
                };
                layers.push(LayerStats { tap, kind, target });
            }
            read.push(layers);
        }
        // The whole image's set comes first, then its mean/std when asked, the classes' in
        // their order.
        let classes = (classes.iter().zip(read.split_off(1 + unmatched as usize)))
            .map(|((class, _), layers)| (*class as u8, layers))
            .collect();
        let unmatched = unmatched.then(|| read.remove(1));
        let layers = read.remove(0);
        self.upload_style_targets(&StyleStats {
            layers,
            classes,
            unmatched,
        })
    }

    /// How many images [`PerceptualLoss::style_targets`] has run through VGG-19.
    pub fn style_passes(&self) -> u64 {
        self.style_passes
    }

    /// Style targets from statistics on the host, computed by [`PerceptualLoss::style_targets`]
    /// (of this loss or of one configured alike), onto the device. Statistics of other taps or
    /// another statistic than this loss's, or of the wrong sizes, are refused.
    pub fn upload_style_targets(&self, stats: &StyleStats) -> Result<StyleTargets> {
        let taps = self.statistics_taps();
        let upload = |layers: &[LayerStats], kind: StyleKind| -> Result<Vec<StyleLayer>> {
            let got: Vec<(Tap, StyleKind)> = layers.iter().map(|l| (l.tap, l.kind)).collect();
            let want: Vec<(Tap, StyleKind)> = taps.iter().map(|&t| (t, stat_at(t, kind))).collect();
            if got != want {
                return Err(Error::InvalidInput(format!(
                    "style statistics of {got:?}; this loss uses {want:?}"
                )));
            }
            let mut out = Vec::with_capacity(layers.len());
            for l in layers {
                let c = self.acts.shape(l.tap)?.channels as usize;
                let len = match l.kind {
                    StyleKind::MeanStd => 2 * c,
                    StyleKind::Gram => c * c,
                };
                if l.target.len() != len || l.target.iter().any(|v| !v.is_finite()) {
                    return Err(Error::InvalidInput(format!(
                        "the {:?} style statistics of {} are {len} finite floats; got {}",
                        l.kind,
                        l.tap,
                        l.target.len()
                    )));
                }
                out.push(StyleLayer {
                    tap: l.tap,
                    kind: l.kind,
                    target: l.target.clone(),
                    buffer: self.ctx.buffer_from("style target", &l.target)?,
                });
            }
            Ok(out)
        };
        let mut classes = Vec::with_capacity(stats.classes.len());
        for (id, layers) in &stats.classes {
            let class = Class::from_id(*id).ok_or_else(|| {
                Error::InvalidInput(format!("style statistics of class id {id}, not a class"))
            })?;
            classes.push(ClassTargets {
                class,
                layers: upload(layers, StyleKind::MeanStd)?,
            });
        }
        let gram = self.cfg.style != StyleKind::MeanStd;
        if stats.unmatched.is_some() && !gram {
            return Err(Error::InvalidInput(
                "style statistics with a separate mean/std set for unmatched classes; this loss \
                 matches mean/std throughout"
                    .into(),
            ));
        }
        let unmatched = (stats.unmatched.as_deref())
            .map(|l| upload(l, StyleKind::MeanStd))
            .transpose()?;
        Ok(StyleTargets {
            layers: upload(&stats.layers, self.cfg.style)?,
            classes,
            unmatched,
        })
    }

    /// Content features of an image of the loss's own width×height.
    pub fn content_targets(&mut self, rgb: &[f32]) -> Result<ContentTargets> {
        check_rgb("an RGB image", rgb, self.width, self.height)?;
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

    /// Checks that `z`, with `labels` or not, and the targets fit this loss.
    fn check_eval(
        &self,
        z: &[f32],
        labels: bool,
        content: &ContentTargets,
        style: &StyleTargets,
    ) -> Result<()> {
        check_rgb("an RGB image", z, self.width, self.height)?;
        let cfg = &self.cfg;
        let len = content.features.size() / 4;
        if content.tap != cfg.content_tap || len != self.acts.shape(cfg.content_tap)?.len() as u64 {
            return Err(Error::InvalidInput(format!(
                "content targets are for {} with {len} features; this loss wants {} of a {}x{} image",
                content.tap, cfg.content_tap, self.width, self.height
            )));
        }
        let style_taps: Vec<Tap> = style.layers.iter().map(|l| l.tap).collect();
        let want = self.statistics_taps();
        let kind_differs = |l: &StyleLayer| l.kind != stat_at(l.tap, cfg.style);
        if style_taps != want || style.layers.iter().any(kind_differs) {
            return Err(Error::InvalidInput(format!(
                "style targets are {:?} statistics of taps {style_taps:?}; this loss uses {:?} of {want:?}",
                style.layers.first().map(|l| l.kind),
                cfg.style,
            )));
        }
        if labels && cfg.style != StyleKind::MeanStd && style.unmatched.is_none() {
            return Err(Error::InvalidInput(
                "the view has labels but the Gram style targets were made without the style's: \
                 make them with its labels"
                    .into(),
            ));
        }
        Ok(())
    }

    /// The taps whose statistics the style targets hold: the style taps, then the input when
    /// the colour term is on.
    fn statistics_taps(&self) -> Vec<Tap> {
        let colour = (self.cfg.colour_weight != 0.0).then_some(Tap::Input);
        self.cfg.style_taps.iter().copied().chain(colour).collect()
    }

    /// Checks `len` class ids (`what`) for the semantic term; returns how many pools reach the
    /// deepest style tap.
    fn check_labels(&self, labels: &[u8], len: usize, what: &str) -> Result<u32> {
        semantic::check_labels(labels, len, what).map_err(Error::InvalidInput)?;
        Ok(self
            .cfg
            .style_taps
            .iter()
            .map(|t| t.pools())
            .max()
            .unwrap_or(0))
    }

    /// `mask` pooled once per 2×2 pool of the network down to the deepest tap, on the device,
    /// with each level's sum Σw.
    fn pooled_masks(&self, mask: &[f32]) -> Result<Vec<(Buffer, f32)>> {
        let (w, h) = (self.width as usize, self.height as usize);
        let outside = mask.iter().filter(|m| !(0.0..=1.0).contains(*m)).count();
        if mask.len() != w * h || outside > 0 {
            return Err(Error::InvalidInput(format!(
                "a mask of {w}x{h} is {} weights in [0, 1]; got {} floats, {outside} outside",
                w * h,
                mask.len()
            )));
        }
        let cfg = &self.cfg;
        let taps = cfg.style_taps.iter().chain([&cfg.content_tap]);
        let deepest = taps.map(|t| t.pools()).max().unwrap_or(0);
        let levels = semantic::pooled(mask.to_vec(), w, h, deepest);
        let upload = |(pools, (m, sum)): (usize, &(Vec<f32>, f64))| {
            // A level that covers nothing leaves every deeper one empty too.
            if *sum <= 0.0 {
                let (w, h) = (w >> pools, h >> pools);
                return Err(Error::InvalidInput(format!(
                    "the mask covers nothing after {pools} pools ({w}x{h} positions): nothing is visible to the loss"
                )));
            }
            Ok((self.ctx.buffer_from("loss mask", m)?, *sum as f32))
        };
        levels.iter().enumerate().map(upload).collect()
    }

    /// The loss terms of `z` and dL/dz (same layout as z: interleaved H×W×3 f32). `mask`, when
    /// given, is a per-pixel foreground weight in \[0,1\] (width×height, row-major; e.g. a pixel's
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
        self.check_eval(z, labels.is_some(), content, style)?;
        let (cfg, acts, k, unit2) = (&self.cfg, &self.acts, &self.kernels, self.unit2);
        let masks = mask.map(|m| self.pooled_masks(m)).transpose()?;
        // A tap's pooled mask and Σw; without a mask every position weighs 1.
        let weight_of = |tap: Tap| -> Result<(Option<&Buffer>, f32)> {
            Ok(match &masks {
                Some(levels) => {
                    let (mask, sum) = &levels[tap.pools() as usize];
                    (Some(mask), *sum)
                }
                None => (None, features(acts, tap)?.2 as f32),
            })
        };
        // A class's terms are the semantic term at the style taps and, at the input, the
        // colour term; without labels the colour term is the view's, as the global term is.
        let class_term = |tap: Tap| match tap {
            Tap::Input => (Term::Colour, cfg.colour_weight),
            _ => (Term::Semantic, cfg.semantic_weight),
        };
        // Per class of the view: its weights at each tap where it has enough of them, against
        // the statistics of the class it is matched to.
        let mut class_weights = Vec::new();
        if let Some(labels) = labels {
            let (w, h) = (self.width as usize, self.height as usize);
            let pools = self.check_labels(labels, w * h, "the view's labels")?;
            for m in semantic::class_masks(labels, mask, w, h, pools) {
                for layer in style.matched(m.class) {
                    let on = class_term(layer.tap).1 != 0.0;
                    if let Some(weight) = m.at(layer.tap).filter(|_| on) {
                        let sum_w = m.levels[layer.tap.pools() as usize].1 as f32;
                        let buffer = self.ctx.buffer_from("class weight", weight)?;
                        class_weights.push((layer, buffer, sum_w));
                    }
                }
            }
        }
        // The global style term at each style tap (and the colour term without labels), then
        // the classes'.
        let mut terms = Vec::new();
        for layer in &style.layers {
            let (term, lambda) = match layer.tap {
                Tap::Input if labels.is_some() => continue,
                Tap::Input => (Term::Colour, cfg.colour_weight),
                _ => (Term::Style, cfg.style_weight),
            };
            let (weight, sum_w) = weight_of(layer.tap)?;
            terms.push(StyleTerm {
                layer,
                weight,
                sum_w,
                lambda,
                term,
            });
        }
        for (layer, weight, sum_w) in &class_weights {
            let (term, lambda) = class_term(layer.tap);
            terms.push(StyleTerm {
                layer,
                weight: Some(weight),
                sum_w: *sum_w,
                lambda,
                term,
            });
        }
        self.ctx.upload(acts.rgb(), 0, z)?;
        let (content_moments, style_moments) = self.ctx.submit(|rec| {
            self.net.forward(rec, acts)?;
            let tap = cfg.content_tap;
            let (feat, c, positions) = features(acts, tap)?;
            let (mask, sum_w) = weight_of(tap)?;
            let scale =
                (2.0 * cfg.content_weight as f64 / (c as f64 * sum_w as f64 * unit2)) as f32;
            let (n, bytes, grad) = (
                c * positions,
                c as u64 * positions as u64 * 4,
                acts.grad(tap)?,
            );
            let squares =
                Buffer::new(rec.context(), "content squares", BufferDesc::storage(bytes))?;
            let bindings = content_mse::Bindings {
                feat: feat.bind_range(0, bytes),
                target: content.features.bind_range(0, bytes),
                weight: k.weight(mask, positions),
                grad: grad.bind_range(0, bytes),
                sq: squares.bind(),
            };
            let push = content_mse::Push {
                n,
                positions,
                scale,
                accumulate: 0,
            };
            k.content_mse(rec, &bindings, &push, mask.is_some())?;
            let content_moments = k.moments(rec, &squares, mask, c, positions)?;
            // A tap's first term writes its gradient, the others add to it.
            let mut seeded = vec![tap];
            let mut style_moments = Vec::new();
            for term in &terms {
                let accumulate = seeded.contains(&term.layer.tap);
                style_moments.push(self.record_style_term(rec, term, accumulate)?);
                seeded.push(term.layer.tap);
            }
            self.net.backward(rec, acts, &seeded)?;
            Ok((content_moments, style_moments))
        })?;
        // Every channel's (weighted) mean of d² has the same Σw: their mean is Σ w·d² / (C·Σw).
        let c = acts.shape(cfg.content_tap)?.channels as usize;
        let rows: Vec<f32> = self.ctx.readback(&content_moments, 0, c * 3)?;
        let mse = rows.chunks_exact(3).map(|t| t[1] as f64).sum::<f64>() / c as f64;
        let content_loss = cfg.content_weight as f64 * mse / unit2;
        let mut values = Vec::new();
        for (term, m) in terms.iter().zip(&style_moments) {
            let layer = term.layer;
            values.push((
                term.term,
                term.lambda as f64
                    * match layer.kind {
                        StyleKind::MeanStd => {
                            let c = layer.target.len() / 2;
                            let stats = self.read_mean_std(m, c as u32)?;
                            style_term(&stats, &layer.target) / (c as f64 * unit2)
                        }
                        StyleKind::Gram => {
                            let partials = self.ctx.readback(m, 0, 3)?;
                            Moments::from_partials(&partials)[0].mean / (unit2 * unit2)
                        }
                    },
            ));
        }
        // Folded from +0: an empty sum (no labels) is 0, where `sum` gives -0.
        let sum = |of: Term| {
            let values = values.iter().filter(|(t, _)| *t == of);
            values.fold(0.0, |s, (_, v)| s + v)
        };
        let (style_loss, semantic_loss) = (sum(Term::Style), sum(Term::Semantic));
        let colour_loss = sum(Term::Colour);
        let grad = self.ctx.readback(acts.grad_rgb(), 0, z.len())?;
        Ok(LossValue {
            content: content_loss as f32,
            style: style_loss as f32,
            semantic: semantic_loss as f32,
            colour: colour_loss as f32,
            total: (content_loss + style_loss + semantic_loss + colour_loss) as f32,
            grad,
        })
    }

    /// Records one style term: z's statistics at its tap under its weight, and their gradient,
    /// written to the tap's (added, when `accumulate`). Returns the moments that give the term's
    /// value: per channel for mean/std, of the squared Gram differences for Gram.
    fn record_style_term(
        &self,
        rec: &mut Recorder<'_>,
        t: &StyleTerm<'_>,
        accumulate: bool,
    ) -> Result<Buffer> {
        let (k, tap, target) = (&self.kernels, t.layer.tap, &t.layer.buffer);
        let (feat, c, pixels) = features(&self.acts, tap)?;
        let (grad, bytes) = (self.acts.grad(tap)?, c as u64 * pixels as u64 * 4);
        if t.layer.kind == StyleKind::MeanStd {
            let m = k.moments(rec, feat, t.weight, c, pixels)?;
            let bindings = style_meanstd_bwd::Bindings {
                feat: feat.bind_range(0, bytes),
                weight: k.weight(t.weight, pixels),
                moments: m.bind(),
                target: target.bind(),
                grad: grad.bind_range(0, bytes),
            };
            let push = style_meanstd_bwd::Push {
                channels: c,
                pixels,
                scale: (2.0 * t.lambda as f64 / (c as f64 * self.unit2)) as f32,
                eps: STD_EPS,
                accumulate: accumulate as u32,
            };
            k.style_meanstd_bwd(rec, &bindings, &push, t.weight.is_some())?;
            return Ok(m);
        }
        // G = F·diag(w)·Fᵀ / Σw is symmetric, and dL/dF = D·F·diag(w).
        let (raw, fw) = self.gram_product(rec, feat, t.weight, c, pixels)?;
        let n = c * c;
        let scratch = |name| Buffer::new(rec.context(), name, BufferDesc::storage(n as u64 * 4));
        let (diff, sq) = (scratch("gram difference")?, scratch("gram squares")?);
        let norm = n as f64 * t.sum_w as f64 * self.unit2 * self.unit2;
        let bindings = gram_diff::Bindings {
            gram: raw.bind(),
            target: target.bind(),
            diff: diff.bind(),
            sq: sq.bind(),
        };
        let push = gram_diff::Push {
            n,
            inv_sum_w: 1.0 / t.sum_w,
            scale: (4.0 * t.lambda as f64 / norm) as f32,
        };
        k.gram_diff(rec, &bindings, &push)?;
        let bindings = matmul_tiled::Bindings {
            a: diff.bind(),
            b: fw.as_ref().unwrap_or(feat).bind_range(0, bytes),
            c: grad.bind_range(0, bytes),
        };
        let push = matmul_tiled::Push {
            m: c,
            n: pixels,
            k: c,
            accumulate: accumulate as u32,
        };
        self.gram_grad.run(rec, &bindings, &push)?;
        k.moments(rec, &sq, None, 1, n)
    }

    /// Records the raw Gram product F·diag(w)·Fᵀ of `feat` ([channels][pixels]) under `weight`
    /// (F·Fᵀ without one); returns it, with F·diag(w) when there is a weight.
    fn gram_product(
        &self,
        rec: &mut Recorder<'_>,
        feat: &Buffer,
        weight: Option<&Buffer>,
        channels: u32,
        pixels: u32,
    ) -> Result<(Buffer, Option<Buffer>)> {
        let bytes = channels as u64 * pixels as u64 * 4;
        let f = feat.bind_range(0, bytes);
        let fw = match weight {
            Some(weight) => {
                let fw = Buffer::new(rec.context(), "gram fw", BufferDesc::storage(bytes))?;
                let bindings = mask_features::Bindings {
                    feat: f,
                    weight: weight.bind_range(0, pixels as u64 * 4),
                    out: fw.bind(),
                };
                let push = mask_features::Push {
                    n: channels * pixels,
                    positions: pixels,
                };
                self.kernels.mask_features(rec, &bindings, &push)?;
                Some(fw)
            }
            None => None,
        };
        let gram = Buffer::new(
            rec.context(),
            "gram",
            BufferDesc::storage(channels as u64 * channels as u64 * 4),
        )?;
        let bindings = matmul_tiled::Bindings {
            a: fw.as_ref().map_or(f, |fw| fw.bind()),
            b: f,
            c: gram.bind(),
        };
        self.gram
            .run(rec, &bindings, &gram_push(channels, pixels))?;
        Ok((gram, fw))
    }

    /// The [C][mean, std] statistics of `channels` (Σw, mean, M2) triplets on the device.
    fn read_mean_std(&self, moments: &Buffer, channels: u32) -> Result<Vec<f32>> {
        let triplets: Vec<[f32; 3]> = self.ctx.readback(moments, 0, channels as usize)?;
        Ok(mean_std(&triplets))
    }
}

/// The statistic a set of `kind` matches at `tap`: `kind`, but always mean/std for the colour
/// term (a 3×3 Gram matrix of colours would mix the channels' means into their spread).
fn stat_at(tap: Tap, kind: StyleKind) -> StyleKind {
    match tap {
        Tap::Input => StyleKind::MeanStd,
        _ => kind,
    }
}

/// Errors unless `rgb` is a finite RGB image of width×height (`what` names it).
pub(crate) fn check_rgb(what: &str, rgb: &[f32], width: u32, height: u32) -> Result<()> {
    let want = width as usize * height as usize * 3;
    let bad = rgb.iter().filter(|v| !v.is_finite()).count();
    if rgb.len() != want || bad > 0 {
        return Err(Error::InvalidInput(format!(
            "{what} of {width}x{height} is {want} finite floats; got {}, {bad} not finite",
            rgb.len()
        )));
    }
    Ok(())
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

/// The mean/std style term of one tap from flat [C][mean, std] statistics and target:
/// Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)², in f64.
pub fn style_term(stats: &[f32], target: &[f32]) -> f64 {
    let square = |(&s, &t): (&f32, &f32)| (s as f64 - t as f64).powi(2);
    stats.iter().zip(target).map(square).sum()
}
