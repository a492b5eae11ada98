//! CLIP's image tower on the GPU, forward and input gradient, held to `cpu::clip::encode_image`:
//! patch embedding (patchify and a matmul), class token, positions, ln_pre, the pre-LN blocks,
//! ln_post on the class token and the projection.

use std::sync::Arc;

use crate::clip::block::{BlockBuffers, BlockKernels, BlockState, NormBuffers};
use crate::clip::ops::{operands, product};
use crate::clip::weights::{ClipWeights, HEAD_WIDTH};
use crate::cpu::clip::LN_EPS;
use crate::error::Result;
use crate::gpu::kernels::{self, layer_norm_bwd, layer_norm_fwd, patchify};
use crate::gpu::{Binding, Buffer, BufferDesc, Context, Pipeline, Recorder, Spec};
use crate::vgg::ops::{elementwise, need};

/// The image tower's weights, uploaded once, and its activations for one image: a forward
/// leaves what the backward needs.
pub struct VisionTower {
    kernels: BlockKernels,
    patchify: Pipeline,
    unpatchify: Pipeline,
    size: usize,
    patch: usize,
    width: usize,
    tokens: usize,
    embed: usize,
    /// `[width, 3·p·p]`: the convolution's kernel as the patches' linear map.
    conv1: Buffer,
    class: Buffer,
    positions: Buffer,
    ln_pre: NormBuffers,
    blocks: Vec<BlockBuffers>,
    ln_post: NormBuffers,
    /// `[width, embed]`.
    proj: Buffer,
    patches: Buffer,
    embedded: Buffer,
    stats_pre: Buffer,
    /// Each block's input, and the last one's output.
    xs: Vec<Buffer>,
    states: Vec<BlockState>,
    class_normed: Buffer,
    stats_post: Buffer,
    d_class: Buffer,
    /// The backward's residual stream, two buffers in turn.
    d_stream: [Buffer; 2],
    d_embedded: Buffer,
    d_patches: Buffer,
}

impl VisionTower {
    /// Builds the pipelines, uploads `w`'s image tower and allocates the activations of one
    /// `image_size`² image, forward and backward.
    pub fn new(ctx: &Arc<Context>, w: &ClipWeights) -> Result<Self> {
        let c = &w.config;
        let (width, tokens, p) = (c.vision_width, c.image_tokens(), c.patch);
        let cols = 3 * p * p;
        let buf = |name: &str, n: usize| Buffer::new(ctx, name, BufferDesc::storage(4 * n as u64));
        let v = &w.vision;
        let pipeline = |backward| {
            Pipeline::compute(ctx, &kernels::PATCHIFY, &[Spec::bool("BACKWARD", backward)])
        };
        let blocks = v
            .blocks
            .iter()
            .map(|b| BlockBuffers::upload(ctx, b))
            .collect::<Result<_>>()?;
        let states = v
            .blocks
            .iter()
            .map(|_| BlockState::new(ctx, tokens, width, width / HEAD_WIDTH, false))
            .collect::<Result<_>>()?;
        let xs = (0..=v.blocks.len())
            .map(|i| buf(&format!("vision x{i}"), tokens * width))
            .collect::<Result<_>>()?;
        Ok(VisionTower {
            kernels: BlockKernels::new(ctx)?,
            patchify: pipeline(false)?,
            unpatchify: pipeline(true)?,
            size: c.image_size,
            patch: p,
            width,
            tokens,
            embed: c.embed,
            conv1: ctx.buffer_from("conv1", &v.conv1)?,
            class: ctx.buffer_from("class embedding", &v.class_embedding)?,
            positions: ctx.buffer_from("positional embedding", &v.positional_embedding)?,
            ln_pre: NormBuffers::upload(ctx, "ln_pre", &v.ln_pre)?,
            blocks,
            ln_post: NormBuffers::upload(ctx, "ln_post", &v.ln_post)?,
            proj: ctx.buffer_from("proj", &v.proj)?,
            patches: buf("patches", tokens * cols)?,
            embedded: buf("embedded", tokens * width)?,
            stats_pre: buf("ln_pre stats", 2 * tokens)?,
            xs,
            states,
            class_normed: buf("class normed", width)?,
            stats_post: buf("ln_post stats", 2)?,
            d_class: buf("d class", width)?,
            d_stream: [
                buf("d stream 0", tokens * width)?,
                buf("d stream 1", tokens * width)?,
            ],
            d_embedded: buf("d embedded", tokens * width)?,
            d_patches: buf("d patches", tokens * cols)?,
        })
    }

    fn patch_push(&self) -> patchify::Push {
        patchify::Push {
            size: self.size as u32,
            patch_size: self.patch as u32,
        }
    }

    /// Records the (unnormalised) embedding `[embed]` of `image`, CLIP's preprocessed
    /// `[3, size, size]` planar input.
    pub fn forward(
        &self,
        rec: &mut Recorder<'_>,
        image: Binding<'_>,
        embedding: Binding<'_>,
    ) -> Result<()> {
        let (t, width, k) = (self.tokens, self.width, &self.kernels);
        need(
            "vision image",
            image,
            4 * (3 * self.size * self.size) as u64,
        )?;
        need("vision embedding", embedding, 4 * self.embed as u64)?;
        let cols = 3 * self.patch * self.patch;
        let b = patchify::Bindings {
            src: image,
            dst: self.patches.bind(),
        };
        elementwise(rec, &self.patchify, &b, &self.patch_push(), t * cols)?;
        let b = operands(self.patches.bind(), self.conv1.bind(), self.embedded.bind());
        k.linear.nt.run(rec, &b, &product(t, width, cols))?;
        k.residual(rec, self.positions.bind(), self.embedded.bind(), t * width)?;
        k.residual(rec, self.class.bind(), self.embedded.bind(), width)?;
        let ln = self.ln_pre.view();
        let b = layer_norm_fwd::Bindings {
            x: self.embedded.bind(),
            weight: ln.weight,
            bias: ln.bias,
            y: self.xs[0].bind(),
            stats: self.stats_pre.bind(),
        };
        k.norm.forward(rec, &b, t, width, LN_EPS)?;
        for (i, (w, s)) in self.blocks.iter().zip(&self.states).enumerate() {
            k.forward(rec, &w.view(), self.xs[i].bind(), self.xs[i + 1].bind(), s)?;
        }
        // The class token, row 0, carries the image.
        let ln = self.ln_post.view();
        let b = layer_norm_fwd::Bindings {
            x: self.last().bind_range(0, 4 * width as u64),
            weight: ln.weight,
            bias: ln.bias,
            y: self.class_normed.bind(),
            stats: self.stats_post.bind(),
        };
        k.norm.forward(rec, &b, 1, width, LN_EPS)?;
        let b = operands(self.class_normed.bind(), self.proj.bind(), embedding);
        k.linear.nn.run(rec, &b, &product(1, self.embed, width))
    }

    /// Records the image's gradient from the embedding's, through what the last
    /// [`VisionTower::forward`] left.
    pub fn backward(
        &self,
        rec: &mut Recorder<'_>,
        d_embedding: Binding<'_>,
        d_image: Binding<'_>,
    ) -> Result<()> {
        let (t, width, k) = (self.tokens, self.width, &self.kernels);
        need("vision d embedding", d_embedding, 4 * self.embed as u64)?;
        need(
            "vision d image",
            d_image,
            4 * (3 * self.size * self.size) as u64,
        )?;
        let b = operands(d_embedding, self.proj.bind(), self.d_class.bind());
        k.linear.nt.run(rec, &b, &product(1, width, self.embed))?;
        // Only the class token reaches the embedding: the other rows' gradient is zero.
        let mut stream = 0;
        let row = 4 * width as u64;
        let d_last = &self.d_stream[stream];
        rec.fill_buffer(d_last, row, 4 * (t * width) as u64 - row, 0)?;
        let b = layer_norm_bwd::Bindings {
            x: self.last().bind_range(0, row),
            weight: self.ln_post.view().weight,
            stats: self.stats_post.bind(),
            dy: self.d_class.bind(),
            dx: d_last.bind_range(0, row),
        };
        k.norm.backward(rec, &b, 1, width)?;
        for (i, (w, s)) in self.blocks.iter().zip(&self.states).enumerate().rev() {
            let (dy, dx) = (&self.d_stream[stream], &self.d_stream[1 - stream]);
            k.backward(rec, &w.view(), self.xs[i].bind(), dy.bind(), dx.bind(), s)?;
            stream = 1 - stream;
        }
        let b = layer_norm_bwd::Bindings {
            x: self.embedded.bind(),
            weight: self.ln_pre.view().weight,
            stats: self.stats_pre.bind(),
            dy: self.d_stream[stream].bind(),
            dx: self.d_embedded.bind(),
        };
        k.norm.backward(rec, &b, t, width)?;
        let cols = 3 * self.patch * self.patch;
        let b = operands(
            self.d_embedded.bind(),
            self.conv1.bind(),
            self.d_patches.bind(),
        );
        k.linear.nn.run(rec, &b, &product(t, cols, width))?;
        let b = patchify::Bindings {
            src: self.d_patches.bind(),
            dst: d_image,
        };
        let n = 3 * self.size * self.size;
        elementwise(rec, &self.unpatchify, &b, &self.patch_push(), n)
    }

    fn last(&self) -> &Buffer {
        self.xs.last().expect("xs holds ln_pre's output at least")
    }
}
