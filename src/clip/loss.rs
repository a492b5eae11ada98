//! The paper's text-guided style losses (§3.3) as GPU functions of a rendered view: the global
//! loss 1 - cos(E_I(view), E_T(prompt)) and the directional one 1 - cos(E_I(view) -
//! E_I(content), E_T(prompt) - E_T(source prompt)), each with the view's gradient. CLIP's
//! preprocessing, the image tower forward and backward and `cosine_loss.comp` run in the
//! caller's submission; the text embeddings and the content's image embedding are constants,
//! made once.

use std::sync::Arc;

use crate::clip::preprocess::Preprocess;
use crate::clip::vision::VisionTower;
use crate::clip::weights::ClipWeights;
use crate::error::{Error, Result};
use crate::gpu::kernels::{self, cosine_loss};
use crate::gpu::{Binding, Buffer, BufferDesc, Context, Pipeline, Recorder};
use crate::vgg::ops::need;

/// What a [`ClipLoss`] compares the view's image embedding with.
#[derive(Clone, Debug)]
pub enum Guidance {
    /// The prompt's text embedding.
    Global { text: Vec<f32> },
    /// The content's image embedding, and the prompt's and the source prompt's text embeddings.
    Directional {
        content: Vec<f32>,
        text: Vec<f32>,
        source: Vec<f32>,
    },
}

/// A CLIP loss of `width`×`height` views (interleaved RGB 0-1, as the rest of the loss path
/// takes them), its constants uploaded once.
pub struct ClipLoss {
    preprocess: Preprocess,
    vision: VisionTower,
    cosine: Pipeline,
    embed: usize,
    input: Buffer,
    embedding: Buffer,
    d_embedding: Buffer,
    d_input: Buffer,
    base: Buffer,
    target: Buffer,
    loss: Buffer,
}

impl ClipLoss {
    pub fn new(
        ctx: &Arc<Context>,
        w: &ClipWeights,
        width: usize,
        height: usize,
        guidance: &Guidance,
    ) -> Result<Self> {
        let embed = w.config.embed;
        let (base, target) = match guidance {
            Guidance::Global { text } => (vec![0.0; embed], text.clone()),
            Guidance::Directional {
                content,
                text,
                source,
            } => {
                if content.len() != embed || source.len() != embed {
                    return Err(Error::InvalidInput(format!(
                        "directional CLIP loss: content and source embeddings of {} and {} \
                         values, the model's are {embed}",
                        content.len(),
                        source.len()
                    )));
                }
                let dir = text.iter().zip(source).map(|(t, s)| t - s).collect();
                (content.clone(), dir)
            }
        };
        if target.len() != embed {
            return Err(Error::InvalidInput(format!(
                "CLIP loss: a text embedding of {} values, the model's are {embed}",
                target.len()
            )));
        }
        let s = w.config.image_size;
        let buf = |name: &str, n: usize| Buffer::new(ctx, name, BufferDesc::storage(4 * n as u64));
        Ok(ClipLoss {
            preprocess: Preprocess::new(ctx, width, height, s)?,
            vision: VisionTower::new(ctx, w)?,
            cosine: Pipeline::compute(ctx, &kernels::COSINE_LOSS, &[])?,
            embed,
            input: buf("clip input", 3 * s * s)?,
            embedding: buf("clip image embedding", embed)?,
            d_embedding: buf("clip d embedding", embed)?,
            d_input: buf("clip d input", 3 * s * s)?,
            base: ctx.buffer_from("clip loss base", &base)?,
            target: ctx.buffer_from("clip loss target", &target)?,
            loss: buf("clip loss", 1)?,
        })
    }

    /// Records E_I(`rgb`) into [`ClipLoss::embedding`] (the forward alone: a content's
    /// embedding for [`Guidance::Directional`], or a CLIP score).
    pub fn record_embedding(&self, rec: &mut Recorder<'_>, rgb: Binding<'_>) -> Result<()> {
        self.preprocess.forward(rec, rgb, self.input.bind())?;
        self.vision
            .forward(rec, self.input.bind(), self.embedding.bind())
    }

    /// Records the loss of `rgb` into [`ClipLoss::loss`] and writes (not adds) its gradient in
    /// the view to `d_rgb`.
    pub fn record(
        &self,
        rec: &mut Recorder<'_>,
        rgb: Binding<'_>,
        d_rgb: Binding<'_>,
    ) -> Result<()> {
        need("clip loss d rgb", d_rgb, rgb.range())?;
        self.record_embedding(rec, rgb)?;
        let b = cosine_loss::Bindings {
            x: self.embedding.bind(),
            base: self.base.bind(),
            target: self.target.bind(),
            loss: self.loss.bind(),
            dx: self.d_embedding.bind(),
        };
        let push = cosine_loss::Push {
            n: self.embed as u32,
        };
        rec.run(&self.cosine, &b, &push, [1, 1, 1])?;
        self.vision
            .backward(rec, self.d_embedding.bind(), self.d_input.bind())?;
        self.preprocess.backward(rec, self.d_input.bind(), d_rgb)
    }

    /// The last recorded loss, one float.
    pub fn loss(&self) -> &Buffer {
        &self.loss
    }

    /// The last recorded image embedding, `[embed]`.
    pub fn embedding(&self) -> &Buffer {
        &self.embedding
    }
}
