//! `stylecity clip score`: the cosine similarity of an image's and a prompt's CLIP embeddings
//! (the paper's CLIP score of one view is its max(cos, 0)), the one path `eval --text` scores its
//! views by too, and where the CLIP weights come from for every command that takes them.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde_json::{json, Map};
use stylecity::clip::preprocess::Preprocess;
use stylecity::clip::text::embed_texts;
use stylecity::clip::vision::VisionTower;
use stylecity::clip::weights::{ClipConfig, ClipWeights};
use stylecity::cpu::clip::cosine;
use stylecity::gpu::{Buffer, BufferDesc, Context};

use super::{summary, Global};

/// The variable that names the CLIP weights when no flag does.
pub const WEIGHTS_VAR: &str = "STYLECITY_CLIP_WEIGHTS";

#[derive(clap::Subcommand)]
pub enum ClipCommand {
    /// Cosine similarity of an image's CLIP embedding and a prompt's (the CLIP score), after
    /// CLIP's own preprocessing (short side to 224 by bicubic, centre crop, its normalisation).
    Score {
        /// CLIP ViT weights (else $STYLECITY_CLIP_WEIGHTS): OpenAI's ViT-B-32.pt, open_clip's
        /// safetensors or .bin, or a Hugging Face CLIPModel model.safetensors.
        #[arg(long)]
        weights: Option<PathBuf>,
        #[arg(long)]
        image: PathBuf,
        #[arg(long)]
        text: String,
    },
}

/// The CLIP weights' path from `flag` (spelt `flag_name` on this command), else from
/// $STYLECITY_CLIP_WEIGHTS; without either, an error that says both ways and where the weights
/// are had.
pub fn weights_path(flag: Option<&Path>, flag_name: &str, why: &str) -> anyhow::Result<PathBuf> {
    if let Some(p) = flag {
        return Ok(p.to_path_buf());
    }
    match std::env::var_os(WEIGHTS_VAR) {
        Some(p) if !p.is_empty() => Ok(PathBuf::from(p)),
        _ => anyhow::bail!(
            "{why} needs CLIP ViT weights, and none are given: pass {flag_name} PATH or set \
             ${WEIGHTS_VAR}. Any of these layouts is read: OpenAI's ViT-B-32.pt (the download \
             of github.com/openai/CLIP), open_clip's ViT-B-32 `openai` weights \
             (open_clip_model.safetensors or open_clip_pytorch_model.bin), or Hugging Face's \
             openai/clip-vit-base-patch32 model.safetensors"
        ),
    }
}

/// A prompt's CLIP embedding, computed once on the GPU, and the cosine of image files' embeddings
/// with it: what `clip score` prints and `eval --text` averages.
pub struct ClipScorer {
    ctx: Arc<Context>,
    config: ClipConfig,
    vision: VisionTower,
    text: Vec<f32>,
    /// Where the weights were read from.
    pub path: PathBuf,
}

impl ClipScorer {
    pub fn new(ctx: &Arc<Context>, path: &Path, text: &str) -> anyhow::Result<ClipScorer> {
        let w = ClipWeights::load(path)?;
        // The prompt first: one that does not tokenize is refused before any image's work.
        let text = embed_texts(ctx, &w, &[text])?.remove(0);
        Ok(ClipScorer {
            ctx: ctx.clone(),
            config: w.config,
            vision: VisionTower::new(ctx, &w)?,
            text,
            path: path.to_path_buf(),
        })
    }

    /// The cosine of `image`'s CLIP embedding, after CLIP's own preprocessing, and the prompt's.
    pub fn cosine(&self, image: &Path) -> anyhow::Result<f32> {
        let (rgb, width, height) = super::vgg::load_rgb(image)?;
        let ctx = &self.ctx;
        let s = self.config.image_size;
        let pre = Preprocess::new(ctx, width as usize, height as usize, s)?;
        let buf = |name: &str, n: usize| Buffer::new(ctx, name, BufferDesc::storage(4 * n as u64));
        let view = ctx.buffer_from("view", &rgb)?;
        let input = buf("clip input", 3 * s * s)?;
        let emb = buf("image embedding", self.config.embed)?;
        ctx.submit(|rec| {
            pre.forward(rec, view.bind(), input.bind())?;
            self.vision.forward(rec, input.bind(), emb.bind())
        })?;
        let a: Vec<f32> = ctx.readback(&emb, 0, self.config.embed)?;
        Ok(cosine(&a, &self.text))
    }
}

/// The CLIP score of a set of views, as the paper reports it (its comparison and ablation tables,
/// after Hessel et al.'s CLIPScore): the mean over the views of max(cos, 0), that is CLIP-S with
/// w = 1 where Hessel et al. take w = 2.5 (and torchmetrics 100): the paper's figures, 0.186 to
/// 0.309, are on this scale.
pub fn clip_score(cosines: &[f32]) -> f64 {
    cosines.iter().map(|&c| c.max(0.0) as f64).sum::<f64>() / cosines.len().max(1) as f64
}

pub fn run(global: &Global, cmd: &ClipCommand) -> anyhow::Result<()> {
    let ClipCommand::Score {
        weights,
        image,
        text,
    } = cmd;
    let path = weights_path(weights.as_deref(), "--weights", "`clip score`")?;
    let scorer = ClipScorer::new(&global.context()?, &path, text)?;
    let mut m = Map::new();
    m.insert("cosine".into(), json!(scorer.cosine(image)?));
    m.insert("image".into(), json!(image.display().to_string()));
    m.insert("text".into(), json!(text));
    m.insert("weights".into(), json!(path.display().to_string()));
    summary(global, &m);
    Ok(())
}
