//! The paper's text-guided style loss (§3.3, Eq. clip_loss) as a GPU function of a rendered
//! view: L_clip = L_glb + L_dir with the global loss 1 - cos(E_I(view), E_T(prompt)) and the
//! directional one 1 - cos(E_I(view) - E_I(content), E_T(prompt) - E_T(source prompt)),
//! averaged over windows of the view (the random crops CLIPstyler augments with), with the
//! view's gradient. Per window, CLIP's preprocessing of the window, one image-tower forward, the
//! two terms' `cosine_loss.comp` summed into one embedding gradient, and one backward run in
//! the caller's submission; the text embeddings are constants, made once, and the content's
//! image embedding is the caller's, made once per view ([`ClipLoss::record_embedding`]).

use std::sync::Arc;

use crate::clip::preprocess::{Preprocess, Window};
use crate::clip::vision::VisionTower;
use crate::clip::weights::ClipWeights;
use crate::error::{Error, Result};
use crate::gpu::kernels::{self, add_bias, cosine_loss};
use crate::gpu::{Binding, Buffer, BufferDesc, Context, Pipeline, Recorder};
use crate::vgg::ops::{elementwise, need};

/// The text side of the guidance: the prompt's and the source prompt's text embeddings.
#[derive(Clone, Debug)]
pub struct Guidance {
    /// E_T of the style prompt s_t, `[embed]`, unnormalised (cosines need no normalising).
    pub text: Vec<f32>,
    /// E_T of the source prompt c_t, `[embed]`, unnormalised: L_dir's ΔT is `text - source`.
    pub source: Vec<f32>,
}

/// L_clip of one view, read back: the loss and its gradient in the view (interleaved RGB).
#[derive(Clone, Debug)]
pub struct ClipValue {
    /// L_glb + L_dir, the mean over the windows; unweighted (λ_ts is the caller's).
    pub loss: f32,
    /// dL/d(view), `[height][width][3]` like the view, the sum over the windows' gradients.
    pub grad: Vec<f32>,
}

/// The CLIP loss of `width`×`height` views (interleaved RGB 0-1, as the rest of the loss path
/// takes them), its constants uploaded once.
pub struct ClipLoss {
    ctx: Arc<Context>,
    /// The whole view as CLIP's own transform takes it (short side, centre crop).
    whole: Preprocess,
    /// The windows the loss averages over; the whole view until [`ClipLoss::set_windows`].
    windows: Vec<Preprocess>,
    vision: VisionTower,
    cosine: Pipeline,
    add: Pipeline,
    embed: usize,
    view_len: usize,
    view: Buffer,
    content: Buffer,
    input: Buffer,
    embedding: Buffer,
    d_embedding: Buffer,
    d_input: Buffer,
    /// One window's gradient in the view, before it is added to the sum.
    d_window: Buffer,
    d_rgb: Buffer,
    zero: Buffer,
    text: Buffer,
    direction: Buffer,
    loss: Buffer,
}

impl ClipLoss {
    /// Builds the pipelines and buffers for `width`×`height` views and uploads the text side of
    /// `guidance`; each embedding must have the model's `embed` values.
    pub fn new(
        ctx: &Arc<Context>,
        w: &ClipWeights,
        width: usize,
        height: usize,
        guidance: &Guidance,
    ) -> Result<Self> {
        let embed = w.config.embed;
        for (what, v) in [
            ("prompt", &guidance.text),
            ("source prompt", &guidance.source),
        ] {
            if v.len() != embed {
                return Err(Error::InvalidInput(format!(
                    "CLIP loss: a {what} text embedding of {} values, the model's are {embed}",
                    v.len()
                )));
            }
        }
        let direction: Vec<f32> = (guidance.text.iter().zip(&guidance.source))
            .map(|(t, s)| t - s)
            .collect();
        let s = w.config.image_size;
        let view_len = 3 * width * height;
        let buf = |name: &str, n: usize| Buffer::new(ctx, name, BufferDesc::storage(4 * n as u64));
        let whole = Preprocess::new(ctx, width, height, s)?;
        let windows = vec![whole.window(ctx, Window::whole(width, height))?];
        Ok(ClipLoss {
            ctx: ctx.clone(),
            whole,
            windows,
            vision: VisionTower::new(ctx, w)?,
            cosine: Pipeline::compute(ctx, &kernels::COSINE_LOSS, &[])?,
            add: Pipeline::compute(ctx, &kernels::ADD_BIAS, &[])?,
            embed,
            view_len,
            view: buf("clip view", view_len)?,
            content: buf("clip content embedding", embed)?,
            input: buf("clip input", 3 * s * s)?,
            embedding: buf("clip image embedding", embed)?,
            d_embedding: buf("clip d embedding", embed)?,
            d_input: buf("clip d input", 3 * s * s)?,
            d_window: buf("clip d window", view_len)?,
            d_rgb: buf("clip d view", view_len)?,
            zero: ctx.buffer_from("clip zero embedding", &vec![0.0f32; embed])?,
            text: ctx.buffer_from("clip prompt embedding", &guidance.text)?,
            direction: ctx.buffer_from("clip text direction", &direction)?,
            loss: buf("clip loss", 1)?,
        })
    }

    /// The windows the next losses average over (at least one), each through CLIP's transform
    /// as if it were the image; their taps are uploaded here, over the buffers of the windows
    /// before them, and the kernels are kept. All are checked first: a bad one changes nothing.
    pub fn set_windows(&mut self, windows: &[Window]) -> Result<()> {
        if windows.is_empty() {
            return Err(Error::InvalidInput(
                "the CLIP loss needs at least one window of the view".into(),
            ));
        }
        let plans = (windows.iter())
            .map(|&w| self.whole.plan_window(w))
            .collect::<Result<Vec<_>>>()?;
        self.windows.truncate(plans.len());
        for (k, (plan, &window)) in plans.into_iter().zip(windows).enumerate() {
            match self.windows.get_mut(k) {
                Some(taps) => taps.set_plan(&self.ctx, plan)?,
                None => self.windows.push(self.whole.window(&self.ctx, window)?),
            }
        }
        Ok(())
    }

    /// Records E_I(`rgb`) of the whole view, by CLIP's own transform, into `embedding` (the
    /// forward alone: a content's embedding, or a CLIP score).
    pub fn record_embedding(
        &self,
        rec: &mut Recorder<'_>,
        rgb: Binding<'_>,
        embedding: Binding<'_>,
    ) -> Result<()> {
        self.whole.forward(rec, rgb, self.input.bind())?;
        self.vision.forward(rec, self.input.bind(), embedding)
    }

    /// Records L_clip of `rgb` against `content`, the content's image embedding, into
    /// [`ClipLoss::loss`] and writes (not adds) its gradient in the view to `d_rgb`: the mean
    /// over the windows of L_glb + L_dir.
    pub fn record(
        &self,
        rec: &mut Recorder<'_>,
        rgb: Binding<'_>,
        content: Binding<'_>,
        d_rgb: Binding<'_>,
    ) -> Result<()> {
        need("clip loss d rgb", d_rgb, rgb.range())?;
        need("clip loss content", content, 4 * self.embed as u64)?;
        let scale = 1.0 / self.windows.len() as f32;
        // `cosine_loss.comp` adds: the loss sums over the windows and their two terms, each
        // window's embedding gradient over its two terms.
        rec.fill_buffer(&self.loss, 0, 4, 0)?;
        for (k, window) in self.windows.iter().enumerate() {
            window.forward(rec, rgb, self.input.bind())?;
            self.vision
                .forward(rec, self.input.bind(), self.embedding.bind())?;
            rec.fill_buffer(&self.d_embedding, 0, 4 * self.embed as u64, 0)?;
            // L_glb, then L_dir.
            for (base, target) in [(self.zero.bind(), &self.text), (content, &self.direction)] {
                let b = cosine_loss::Bindings {
                    x: self.embedding.bind(),
                    base,
                    target: target.bind(),
                    loss: self.loss.bind(),
                    dx: self.d_embedding.bind(),
                };
                let push = cosine_loss::Push {
                    n: self.embed as u32,
                    scale,
                };
                rec.run(&self.cosine, &b, &push, [1, 1, 1])?;
            }
            self.vision
                .backward(rec, self.d_embedding.bind(), self.d_input.bind())?;
            if k == 0 {
                window.backward(rec, self.d_input.bind(), d_rgb)?;
            } else {
                window.backward(rec, self.d_input.bind(), self.d_window.bind())?;
                let push = add_bias::Push {
                    n: self.view_len as u32,
                    width: self.view_len as u32,
                };
                let b = add_bias::Bindings {
                    bias: self.d_window.bind(),
                    y: d_rgb,
                };
                elementwise(rec, &self.add, &b, &push, self.view_len)?;
            }
        }
        Ok(())
    }

    /// The last recorded loss, one float.
    pub fn loss(&self) -> &Buffer {
        &self.loss
    }

    /// E_I of a whole view, read back (an explicit transfer each way).
    pub fn embed(&self, rgb: &[f32]) -> Result<Vec<f32>> {
        self.check_view(rgb)?;
        self.ctx.upload(&self.view, 0, rgb)?;
        self.ctx
            .submit(|rec| self.record_embedding(rec, self.view.bind(), self.embedding.bind()))?;
        self.ctx.readback(&self.embedding, 0, self.embed)
    }

    /// L_clip of a view against its content's embedding (from [`ClipLoss::embed`]), and its
    /// gradient, read back: the rest of the step's terms meet on the host.
    pub fn eval(&self, rgb: &[f32], content: &[f32]) -> Result<ClipValue> {
        self.check_view(rgb)?;
        if content.len() != self.embed {
            return Err(Error::InvalidInput(format!(
                "CLIP loss: a content embedding of {} values, the model's are {}",
                content.len(),
                self.embed
            )));
        }
        self.ctx.upload(&self.view, 0, rgb)?;
        self.ctx.upload(&self.content, 0, content)?;
        self.ctx.submit(|rec| {
            self.record(
                rec,
                self.view.bind(),
                self.content.bind(),
                self.d_rgb.bind(),
            )
        })?;
        Ok(ClipValue {
            loss: self.ctx.readback(&self.loss, 0, 1)?[0],
            grad: self.ctx.readback(&self.d_rgb, 0, self.view_len)?,
        })
    }

    fn check_view(&self, rgb: &[f32]) -> Result<()> {
        if rgb.len() != self.view_len {
            return Err(Error::InvalidInput(format!(
                "CLIP loss: a view of {} values, where its {}×{} views have {}",
                rgb.len(),
                self.whole.plan().width,
                self.whole.plan().height,
                self.view_len
            )));
        }
        Ok(())
    }
}
