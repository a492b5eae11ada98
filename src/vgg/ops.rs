//! Host sides of the VGG kernels in `glsl/vgg/`: each records one dispatch over planar NCHW f32
//! buffers. `vgg::net::Network` chains them; the tests call them one by one.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernel::KernelBindings;
use crate::gpu::kernels::{
    self, conv3x3, maxpool2x2_bwd, maxpool2x2_fwd, relu_bwd, vgg_preprocess_bwd, vgg_preprocess_fwd,
};
use ash::vk;

use crate::gpu::{Binding, Buffer, BufferDesc, Context, Pipeline, Recorder, Spec};
use crate::vgg::weights::ChannelAffine;

/// Pixels along x per conv invocation and vec4 groups of output channels per invocation (and, in
/// `CONV_CHUNK`, input channels per dispatch). CPU seconds inside the kernels (`perf record` on
/// `stylecity vgg features`, 256², forward to relu5_1, lavapipe, other jobs running): 4 px × 2
/// groups × 8 channels 7.2 s; 2×2×8 7.3 s; 8×1×16 8.8 s; 4×1×16 9.9 s; 4×2×16 10.5 s; 8×2×8
/// 10.8 s; 4×4×4 13.3 s; 2×4×4 14.9 s (more accumulators spill; smaller chunks mean more
/// dispatches). A repeat of the first varied by up to 1.7× under that load.
pub const CONV_PX: u32 = 4;
pub const CONV_OCV: u32 = 2;
/// Input channels one conv dispatch covers (the kernel unrolls them; see `conv3x3.comp` for why
/// they are not a loop).
const CONV_CHUNK: u32 = 8;
/// Bytes of packed weights one conv dispatch reads: a multiple of 256, the strictest uniform
/// buffer offset alignment Vulkan allows.
pub const CONV_WINDOW: u64 = (CONV_OCV * CONV_CHUNK * 9 * 16) as u64;
const _: () = assert!(CONV_WINDOW.is_multiple_of(256));
/// Output channels one conv workgroup covers; weights and biases are padded to a multiple.
pub const CONV_CHANNEL_BLOCK: usize = 4 * CONV_OCV as usize;
const CONV_WORKGROUP: u32 = 64;
const ELEMENTWISE_WORKGROUP: u32 = 256;

/// Re-lays `weight` [cout][cin][3][3] as the kernel reads it: per block of
/// [`CONV_CHANNEL_BLOCK`] output channels and per chunk of `CONV_CHUNK` input channels, one
/// window of [`CONV_WINDOW`] bytes, `[group][channel][ky * 3 + kx]` vec4s (4 output channels per
/// vec4), zero-padded to whole blocks and chunks. A dispatch binds one window as a uniform block.
pub fn pack_conv_weights(weight: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let (ocv, chunk) = (CONV_OCV as usize, CONV_CHUNK as usize);
    let blocks = cout.div_ceil(CONV_CHANNEL_BLOCK);
    let chunks = cin.div_ceil(chunk);
    let mut out = vec![0.0; blocks * chunks * CONV_WINDOW as usize / 4];
    for co in 0..cout {
        let (block, group, lane) = (co / CONV_CHANNEL_BLOCK, (co / 4) % ocv, co % 4);
        for ci in 0..cin {
            let window = block * chunks + ci / chunk;
            for k in 0..9 {
                let v = ((window * ocv + group) * chunk + ci % chunk) * 9 + k;
                out[v * 4 + lane] = weight[(co * cin + ci) * 9 + k];
            }
        }
    }
    out
}

/// A buffer of packed conv weights, bound window by window as a uniform block.
pub fn conv_weights_buffer(ctx: &Arc<Context>, name: &str, packed: &[f32]) -> Result<Buffer> {
    let bytes = std::mem::size_of_val(packed) as u64;
    let desc = BufferDesc::storage(bytes.max(4)).with_usage(vk::BufferUsageFlags::UNIFORM_BUFFER);
    let buffer = Buffer::new(ctx, name, desc)?;
    ctx.upload(&buffer, 0, packed)?;
    Ok(buffer)
}

/// The weights of the input-gradient convolution: dL/dx = conv(dL/dy, W') with
/// W'[ci][co][ky][kx] = W[co][ci][2−ky][2−kx] (transposed channels, flipped taps), packed.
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
    pub images: u32,
    pub channels: u32,
    pub width: u32,
    pub height: u32,
}

impl Shape {
    pub fn len(&self) -> usize {
        self.images as usize * self.channels as usize * self.width as usize * self.height as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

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
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        let conv = |relu| {
            Pipeline::compute(
                ctx,
                &kernels::CONV3X3,
                &[
                    Spec::u32("local_size_x", CONV_WORKGROUP),
                    Spec::u32("PX", CONV_PX),
                    Spec::u32("OCV", CONV_OCV),
                    Spec::bool("RELU", relu),
                    Spec::u32("CHUNK", CONV_CHUNK),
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
            blocks * input.channels.div_ceil(CONV_CHUNK) as u64 * CONV_WINDOW,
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
        if relu && accumulate {
            return Err(Error::InvalidInput(
                "conv3x3: a ReLU'd convolution cannot add into its output".into(),
            ));
        }
        let pixel_blocks = input.width.div_ceil(CONV_PX) * input.height;
        let pipe = if relu {
            &self.conv_relu
        } else {
            &self.conv_linear
        };
        let chunks = input.channels.div_ceil(CONV_CHUNK);
        for chunk in 0..chunks {
            let mode = (chunk == 0) as u32
                | ((chunk + 1 == chunks) as u32) << 1
                | (accumulate as u32) << 2;
            for block in 0..blocks as u32 {
                let window = (block as u64 * chunks as u64 + chunk as u64) * CONV_WINDOW;
                rec.run(
                    pipe,
                    &conv3x3::Bindings {
                        weights: b.weights.window(window, CONV_WINDOW)?,
                        ..*b
                    },
                    &conv3x3::Push {
                        cin: input.channels,
                        cout,
                        width: input.width,
                        height: input.height,
                        ci0: chunk * CONV_CHUNK,
                        group0: block * CONV_OCV,
                        mode,
                    },
                    [pixel_blocks.div_ceil(CONV_WORKGROUP), 1, input.images],
                )?;
            }
        }
        Ok(())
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

    /// Interleaved RGB 0-1 [images][pixels][3] → planar network input [images][3][pixels].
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
