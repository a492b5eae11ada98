//! `stylecity clip score`: the cosine similarity of an image's and a prompt's CLIP embeddings
//! (the paper's CLIP score), and where the CLIP weights come from for every command that takes
//! them.

use std::path::{Path, PathBuf};

use serde_json::{json, Map};
use stylecity::clip::preprocess::Preprocess;
use stylecity::clip::text::TextTower;
use stylecity::clip::tokenizer::Tokenizer;
use stylecity::clip::vision::VisionTower;
use stylecity::clip::weights::ClipWeights;
use stylecity::cpu::clip::cosine;
use stylecity::gpu::{Buffer, BufferDesc};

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

pub fn run(global: &Global, cmd: &ClipCommand) -> anyhow::Result<()> {
    let ClipCommand::Score {
        weights,
        image,
        text,
    } = cmd;
    let path = weights_path(weights.as_deref(), "--weights", "`clip score`")?;
    let w = ClipWeights::load(&path)?;
    let tokens = Tokenizer::bundled()?.tokenize(text)?;
    anyhow::ensure!(
        w.config.context == tokens.len(),
        "{}: a text context of {} tokens, where CLIP's tokenizer makes {}",
        path.display(),
        w.config.context,
        tokens.len()
    );
    let (rgb, width, height) = super::vgg::load_rgb(image)?;
    let ctx = global.context()?;
    let pre = Preprocess::new(&ctx, width as usize, height as usize, w.config.image_size)?;
    let vision = VisionTower::new(&ctx, &w)?;
    let text_tower = TextTower::new(&ctx, &w)?;
    let prompt = text_tower.prompt(&ctx, &tokens)?;
    let s = w.config.image_size;
    let buf = |name: &str, n: usize| Buffer::new(&ctx, name, BufferDesc::storage(4 * n as u64));
    let view = ctx.buffer_from("view", &rgb)?;
    let input = buf("clip input", 3 * s * s)?;
    let (image_emb, text_emb) = (
        buf("image embedding", w.config.embed)?,
        buf("text embedding", w.config.embed)?,
    );
    ctx.submit(|rec| {
        pre.forward(rec, view.bind(), input.bind())?;
        vision.forward(rec, input.bind(), image_emb.bind())?;
        text_tower.forward(rec, &prompt, text_emb.bind())
    })?;
    let a: Vec<f32> = ctx.readback(&image_emb, 0, w.config.embed)?;
    let b: Vec<f32> = ctx.readback(&text_emb, 0, w.config.embed)?;
    let mut m = Map::new();
    m.insert("cosine".into(), json!(cosine(&a, &b)));
    m.insert("image".into(), json!(image.display().to_string()));
    m.insert("text".into(), json!(text));
    m.insert("weights".into(), json!(path.display().to_string()));
    summary(global, &m);
    Ok(())
}
