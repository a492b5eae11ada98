//! The text-guided style term of the style step (paper §3.3): λ_ts·L_clip of the stylized view
//! z, composited over the sky as the VGG terms see it (the paper: the sky helps the text loss),
//! on random crops of z, against the content view c's image embedding.

use std::path::Path;
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::clip::loss::{ClipLoss, ClipValue, Guidance};
use crate::clip::preprocess::Window;
use crate::clip::text::{check_context, embed_texts};
use crate::clip::tokenizer::Tokenizer;
use crate::clip::weights::ClipWeights;
use crate::error::{Error, Result};
use crate::gpu::Context;

/// λ_ts, the paper's weight of the text term.
pub const TEXT_WEIGHT: f32 = 5.0;

/// The source prompt L_dir measures the prompt's direction from, after the paper's templates
/// ("a photo in the day").
pub const SOURCE_TEXT: &str = "a photo of a city";

/// Random crops of z the text term averages over each step, and the least side of one as a
/// fraction of the view's: CLIPstyler's patch augmentation (its crops, without its random
/// perspective), few because each crop is one CLIP forward and backward.
pub const CROPS: usize = 4;
/// Least side of a crop, as a fraction of the view's side.
pub const CROP_MIN: f64 = 0.5;

/// What steers the style by text: the prompt, the source prompt, λ_ts and the CLIP weights,
/// read once for the run.
#[derive(Clone)]
pub struct TextGuidance {
    /// The style prompt s_t (`--text`).
    pub prompt: String,
    /// The source prompt c_t (`--source-text`), [`SOURCE_TEXT`] by default.
    pub source: String,
    /// λ_ts (`--text-weight`), [`TEXT_WEIGHT`] by default; 0 turns the term off.
    pub weight: f32,
    /// The CLIP weights, shared with the run's text term.
    pub clip: Arc<ClipWeights>,
    /// CRC-32 of the weights file: the run's fingerprint names the weights by their contents,
    /// as it names the other files the settings name.
    pub weights_crc: u32,
}

/// The settings' part of the run's fingerprint (`Debug` of the config): the weights by their
/// checksum, not their hundreds of megabytes of values.
impl std::fmt::Debug for TextGuidance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TextGuidance")
            .field("prompt", &self.prompt)
            .field("source", &self.source)
            .field("weight", &self.weight)
            .field("weights_crc", &format_args!("{:08x}", self.weights_crc))
            .finish()
    }
}

impl TextGuidance {
    /// `prompt` with the source prompt and λ_ts by default, and the CLIP weights read from
    /// `path` (any layout [`ClipWeights::load`] reads).
    pub fn load(path: &Path, prompt: &str) -> Result<TextGuidance> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Ok(TextGuidance {
            prompt: prompt.to_string(),
            source: SOURCE_TEXT.to_string(),
            weight: TEXT_WEIGHT,
            weights_crc: crc32fast::hash(&bytes),
            clip: Arc::new(ClipWeights::from_bytes(&bytes, path)?),
        })
    }

    /// Errors unless the weight is usable, both prompts tokenize and the weights take CLIP's
    /// context: checked before any work.
    pub fn validate(&self) -> Result<()> {
        if !self.weight.is_finite() || self.weight < 0.0 {
            return Err(Error::InvalidInput(
                "--text-weight must be a finite non-negative number".into(),
            ));
        }
        let tokenizer = Tokenizer::bundled()?;
        tokenizer.tokenize(&self.prompt)?;
        tokenizer.tokenize(&self.source)?;
        check_context(&self.clip)
    }
}

/// The crops of step `step` of a `res`² view: [`CROPS`] squares of a side uniform in
/// [`CROP_MIN`]·res..=res at a uniform position, drawn from (seed, step), so that a resumed
/// run draws the same.
pub fn crops(seed: u64, step: u64, res: usize) -> Vec<Window> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xc11b_0000_0000 ^ step);
    let least = ((CROP_MIN * res as f64).ceil() as usize).clamp(1, res);
    (0..CROPS)
        .map(|_| {
            let side = rng.gen_range(least..=res);
            Window {
                x: rng.gen_range(0..=res - side),
                y: rng.gen_range(0..=res - side),
                width: side,
                height: side,
            }
        })
        .collect()
}

/// The text term of a run's style steps: the prompts' embeddings made once, one CLIP loss of
/// the view size.
pub(super) struct TextTerm {
    loss: ClipLoss,
    weight: f32,
    res: usize,
    seed: u64,
}

impl TextTerm {
    pub fn new(ctx: &Arc<Context>, g: &TextGuidance, res: usize, seed: u64) -> Result<Self> {
        let mut texts = embed_texts(ctx, &g.clip, &[&g.prompt, &g.source])?.into_iter();
        let (text, source) = (texts.next(), texts.next());
        let guidance = Guidance {
            text: text.expect("two prompts embedded"),
            source: source.expect("two prompts embedded"),
        };
        Ok(TextTerm {
            loss: ClipLoss::new(ctx, &g.clip, res, res, &guidance)?,
            weight: g.weight,
            res,
            seed,
        })
    }

    /// E_I(c) of a content view, once per view.
    pub fn content(&self, c: &[f32]) -> Result<Vec<f32>> {
        self.loss.embed(c)
    }

    /// λ_ts·L_clip of `z` on style step `step`'s crops, and its gradient in the view.
    pub fn eval(&mut self, z: &[f32], content: &[f32], step: u64) -> Result<ClipValue> {
        self.loss.set_windows(&crops(self.seed, step, self.res))?;
        let mut v = self.loss.eval(z, content)?;
        v.loss *= self.weight;
        v.grad.iter_mut().for_each(|g| *g *= self.weight);
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crops_are_seeded_and_inside_the_view() {
        for res in [1usize, 7, 64, 255] {
            let a = crops(3, 10, res);
            assert_eq!(
                a,
                crops(3, 10, res),
                "the same (seed, step), the same crops"
            );
            assert_eq!(a.len(), CROPS);
            for w in &a {
                assert!(
                    w.width == w.height && 2 * w.width >= res && w.width <= res,
                    "{w:?}"
                );
                assert!(w.x + w.width <= res && w.y + w.height <= res, "{w:?}");
            }
        }
        assert_ne!(crops(3, 10, 64), crops(3, 11, 64));
        assert_ne!(crops(3, 10, 64), crops(4, 10, 64));
    }
}
