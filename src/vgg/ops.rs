//! Host sides of the VGG kernels in `glsl/vgg/`: each records one dispatch over planar NCHW f32
//! buffers. `vgg::net::Network` chains them; the tests call them one by one.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernel::KernelBindings;
use crate::gpu::kernels::{
    self, conv3x3, maxpool2x2_bwd, maxpool2x2_fwd, relu_bwd, vgg_preprocess_bwd, vgg_preprocess_fwd,
};
use crate::gpu::{Binding, Context, Pipeline, Recorder, Spec};
use crate::vgg::weights::ChannelAffine;

/// Pixels along x per conv invocation and vec4 groups of output channels per invocation. With
/// `stylecity --profile vgg features` on a 256² image under lavapipe, with shared weight loads,
/// 4 px × 8 channels took 2.9 s of conv time; 8×8 2.9 s, 8×4 4.5 s, 4×16 6.4 s and 2×16 8.9 s
/// (larger blocks spill; before the weights were shared, 4×8 was also the fastest).
pub const CONV_PX: u32 = 4;
/// Vec4 groups of output channels per conv invocation: 2, so 8 channels (see [`CONV_PX`]).
pub const CONV_OCV: u32 = 2;
/// Output channels one conv workgroup covers; weights and biases are padded to a multiple.
pub const CONV_CHANNEL_BLOCK: usize = 4 * CONV_OCV as usize;
const CONV_WORKGROUP: u32 = 64;
const ELEMENTWISE_WORKGROUP: u32 = 256;

/// Re-lays `weight` `[cout][cin][3][3]` as the kernel reads it: `[cout_padded/4][cin][9]` vec4s,
/// zero-padded to whole channel blocks.
pub fn pack_conv_weights(weight: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let padded = cout.div_ceil(CONV_CHANNEL_BLOCK) * CONV_CHANNEL_BLOCK;
    let mut out = vec![0.0; padded * cin * 9];
    for co in 0..cout {
        for ci in 0..cin {
            for k in 0..9 {
                out[(((co / 4) * cin + ci) * 9 + k) * 4 + co % 4] = weight[(co * cin + ci) * 9 + k];
            }
        }
    }
    out
}

/// The weights of the input-gradient convolution: dL/dx = conv(dL/dy, W') with
/// `W'[ci][co][ky][kx] = W[co][ci][2−ky][2−kx]` (transposed channels, flipped taps), packed.
pub fn pack_conv_input_grad(weight: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let mut flipped = vec![0.0; weight.len()];
    for co in 0..cout {
        for ci in 0..cin {
            for k in 0..9 {
                flipped[(ci * cout + co) * 9 + (8 - k)] = weight[(co * cin + ci) * 9 + k];
            }
        }
    }
    pack_conv_weights(&flipped, cout, cin)
}

/// Bias padded to whole channel blocks.
pub fn pack_bias(bias: &[f32]) -> Vec<f32> {
    let mut out = bias.to_vec();
    out.resize(
        bias.len().div_ceil(CONV_CHANNEL_BLOCK) * CONV_CHANNEL_BLOCK,
        0.0,
    );
    out
}

/// The shape of one planar batch: `images` × `channels` × `height` × `width`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    /// Images in the batch.
    pub images: u32,
    /// Channels per image.
    pub channels: u32,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

impl Shape {
    /// Number of f32 values in the batch.
    pub fn len(&self) -> usize {
        self.images as usize * self.channels as usize * self.width as usize * self.height as usize
    }

    /// Whether the batch holds no values (some dimension is 0).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Size of the batch in bytes (4 per f32).
    pub fn bytes(&self) -> u64 {
        self.len() as u64 * 4
    }
}

/// The push block both preprocess kernels declare (the backward one ignores the offsets), as
/// either kernel's generated type.
macro_rules! preprocess_push {
    ($push:path, $pixels:expr, $images:expr, $affine:expr) => {{
        let [source0, source1, source2] = $affine.source.map(|s| s as u32);
        let [scale0, scale1, scale2] = $affine.scale;
        let [offset0, offset1, offset2] = $affine.offset;
        $push {
            pixels: $pixels,
            images: $images,
            source0,
            source1,
            source2,
            scale0,
            scale1,
            scale2,
            offset0,
            offset1,
            offset2,
        }
    }};
}

/// The pipelines of every VGG kernel.
pub struct VggKernels {
    conv_relu: Pipeline,
    conv_linear: Pipeline,
    pool_fwd: Pipeline,
    pool_bwd: Pipeline,
    relu_bwd: Pipeline,
    preprocess_fwd: Pipeline,
    preprocess_bwd: Pipeline,
}

/// Records an elementwise kernel over `n` items: grid-stride, with the workgroup count kept
/// within the device's limit.
pub(crate) fn elementwise<'b, B: KernelBindings<'b>>(
    rec: &mut Recorder<'_>,
    pipeline: &Pipeline,
    bindings: &B,
    push: &B::Push,
    n: usize,
) -> Result<()> {
    let groups = n.div_ceil(ELEMENTWISE_WORKGROUP as usize).max(1);
    let groups = groups.min(rec.context().info().max_workgroup_count[0] as usize) as u32;
    rec.run(pipeline, bindings, push, [groups, 1, 1])
}

/// Errors, naming `what`, unless `binding` covers `bytes`.
pub(crate) fn need(what: &str, binding: Binding<'_>, bytes: u64) -> Result<()> {
    if binding.range() < bytes {
        return Err(Error::InvalidInput(format!(
            "{what}: {} bytes bound, needs {bytes}",
            binding.range()
        )));
    }
    Ok(())
}

impl VggKernels {
    /// Builds the pipelines of every VGG kernel: the conv with and without ReLU, the max-pool
    /// forward and backward, the ReLU backward and the two preprocesses. The convolutions share
    /// their weight loads across subgroups where that is faster
    /// ([`Context::prefers_shared_loads`]).
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        Self::with_shared_weights(ctx, ctx.prefers_shared_loads())
    }

    /// [`VggKernels::new`] with the convolution chosen: the `SHARED_WEIGHTS` variant when
    /// `shared_weights`, which fails on a device without subgroup broadcast, else the plain one.
    pub fn with_shared_weights(ctx: &Arc<Context>, shared_weights: bool) -> Result<Self> {
        let conv = |relu| {
            Pipeline::compute(
                ctx,
                if shared_weights {
                    &kernels::CONV3X3_SHARED_WEIGHTS
                } else {
                    &kernels::CONV3X3
                },
                &[
                    Spec::u32("local_size_x", CONV_WORKGROUP),
                    Spec::u32("PX", CONV_PX),
                    Spec::u32("OCV", CONV_OCV),
                    Spec::bool("RELU", relu),
                ],
            )
        };
        let plain = |k| Pipeline::compute(ctx, k, &[]);
        Ok(VggKernels {
            conv_relu: conv(true)?,
            conv_linear: conv(false)?,
            pool_fwd: plain(&kernels::MAXPOOL2X2_FWD)?,
            pool_bwd: plain(&kernels::MAXPOOL2X2_BWD)?,
            relu_bwd: plain(&kernels::RELU_BWD)?,
            preprocess_fwd: plain(&kernels::VGG_PREPROCESS_FWD)?,
            preprocess_bwd: plain(&kernels::VGG_PREPROCESS_BWD)?,
        })
    }

    /// `dst` (+)= conv3x3(`src`) + bias, ReLU'd when `relu`. `src` has shape `input`, `dst`
    /// `input` with `cout` channels; `weights`/`bias` come from [`pack_conv_weights`] (or
    /// [`pack_conv_input_grad`] with a zero bias for the input gradient) and [`pack_bias`].
    pub fn conv3x3(
        &self,
        rec: &mut Recorder<'_>,
        b: &conv3x3::Bindings<'_>,
        input: Shape,
        cout: u32,
        relu: bool,
        accumulate: bool,
    ) -> Result<()> {
        let output = Shape {
            channels: cout,
            ..input
        };
        let blocks = (cout as usize).div_ceil(CONV_CHANNEL_BLOCK) as u64;
        need("conv3x3 input", b.src, input.bytes())?;
        need("conv3x3 output", b.dst, output.bytes())?;
        need(
            "conv3x3 weights",
            b.weights,
            blocks * CONV_CHANNEL_BLOCK as u64 * input.channels as u64 * 36,
        )?;
        need(
            "conv3x3 bias",
            b.bias,
            blocks * CONV_CHANNEL_BLOCK as u64 * 4,
        )?;
        if input.is_empty() || cout == 0 {
            return Err(Error::InvalidInput(format!(
                "conv3x3 of {input:?} to {cout} channels: nothing to compute"
            )));
        }
        let pixel_blocks = input.width.div_ceil(CONV_PX) * input.height;
        let pipe = if relu {
            &self.conv_relu
        } else {
            &self.conv_linear
        };
        rec.run(
            pipe,
            b,
            &conv3x3::Push {
                cin: input.channels,
                cout,
                width: input.width,
                height: input.height,
                accumulate: accumulate as u32,
            },
            [
                pixel_blocks.div_ceil(CONV_WORKGROUP),
                blocks as u32,
                input.images,
            ],
        )
    }

    /// `dst` = 2×2 stride-2 max-pool of `src` (shape `input`; odd rows/columns dropped).
    pub fn maxpool_fwd(
        &self,
        rec: &mut Recorder<'_>,
        b: &maxpool2x2_fwd::Bindings<'_>,
        input: Shape,
    ) -> Result<()> {
        let out = pooled(input)?;
        need("maxpool input", b.src, input.bytes())?;
        need("maxpool output", b.dst, out.bytes())?;
        elementwise(
            rec,
            &self.pool_fwd,
            b,
            &maxpool2x2_fwd::Push {
                planes: input.images * input.channels,
                width: input.width,
                height: input.height,
            },
            out.len(),
        )
    }

    /// `grad_in` (+)= max-pool input gradient, routed to each window's first maximum.
    pub fn maxpool_bwd(
        &self,
        rec: &mut Recorder<'_>,
        b: &maxpool2x2_bwd::Bindings<'_>,
        input: Shape,
        accumulate: bool,
    ) -> Result<()> {
        let out = pooled(input)?;
        need("maxpool input", b.src, input.bytes())?;
        need("maxpool output gradient", b.grad_out, out.bytes())?;
        need("maxpool input gradient", b.grad_in, input.bytes())?;
        elementwise(
            rec,
            &self.pool_bwd,
            b,
            &maxpool2x2_bwd::Push {
                planes: input.images * input.channels,
                width: input.width,
                height: input.height,
                accumulate: accumulate as u32,
            },
            input.len(),
        )
    }

    /// `grad` *= (`act` > 0) over `n` floats.
    pub fn relu_bwd(
        &self,
        rec: &mut Recorder<'_>,
        b: &relu_bwd::Bindings<'_>,
        n: usize,
    ) -> Result<()> {
        let bytes = n as u64 * 4;
        need("relu activations", b.act, bytes)?;
        need("relu gradient", b.grad, bytes)?;
        elementwise(rec, &self.relu_bwd, b, &relu_bwd::Push { n: n as u32 }, n)
    }

    /// Interleaved RGB 0-1 `[images][pixels][3]` → planar network input `[images][3][pixels]`.
    pub fn preprocess_fwd(
        &self,
        rec: &mut Recorder<'_>,
        b: &vgg_preprocess_fwd::Bindings<'_>,
        pixels: u32,
        images: u32,
        affine: &ChannelAffine,
    ) -> Result<()> {
        let n = preprocess_len(b.rgb, b.dst, pixels, images)?;
        elementwise(
            rec,
            &self.preprocess_fwd,
            b,
            &preprocess_push!(vgg_preprocess_fwd::Push, pixels, images, affine),
            n,
        )
    }

    /// Planar dL/d(network input) → interleaved dL/dRGB.
    pub fn preprocess_bwd(
        &self,
        rec: &mut Recorder<'_>,
        b: &vgg_preprocess_bwd::Bindings<'_>,
        pixels: u32,
        images: u32,
        affine: &ChannelAffine,
    ) -> Result<()> {
        let n = preprocess_len(b.grad, b.grad_rgb, pixels, images)?;
        elementwise(
            rec,
            &self.preprocess_bwd,
            b,
            &preprocess_push!(vgg_preprocess_bwd::Push, pixels, images, affine),
            n,
        )
    }
}

/// The pixel count of a preprocess of `images` × `pixels` RGB triplets, once both bindings are
/// checked to hold them.
fn preprocess_len(src: Binding<'_>, dst: Binding<'_>, pixels: u32, images: u32) -> Result<usize> {
    let n = pixels as usize * images as usize;
    let bytes = n as u64 * 12;
    need("preprocess source", src, bytes)?;
    need("preprocess destination", dst, bytes)?;
    if n == 0 {
        return Err(Error::InvalidInput("preprocess of an empty image".into()));
    }
    Ok(n)
}

/// The output shape of a 2×2 pool, refusing inputs that pool to nothing.
pub fn pooled(input: Shape) -> Result<Shape> {
    if input.width < 2 || input.height < 2 || input.is_empty() {
        return Err(Error::InvalidInput(format!(
            "a 2x2 max-pool needs at least 2x2 pixels, got {}x{}",
            input.width, input.height
        )));
    }
    Ok(Shape {
        width: input.width / 2,
        height: input.height / 2,
        ..input
    })
}
