//! Host sides of the VGG kernels in `glsl/vgg/`: each records one dispatch over planar NCHW f32
//! buffers. `vgg::net::Network` chains them; the tests call them one by one.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernel::KernelBindings;
use crate::gpu::kernels::{
    self, conv3x3, maxpool2x2_bwd, maxpool2x2_fwd, relu_bwd, vgg_preprocess_bwd,
    vgg_preprocess_fwd, winograd_gemm, winograd_input, winograd_output,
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

/// Which kernel runs a 3×3 convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvKernel {
    /// The direct convolution, `conv3x3.comp` ([`VggKernels::conv3x3`]).
    Direct,
    /// The Winograd convolution F(`tile`×`tile`, 3×3), tile 2 or 4
    /// ([`VggKernels::conv3x3_winograd`]).
    Winograd(u32),
}

impl ConvKernel {
    /// The name a tuning cache keeps: `direct`, `winograd2` or `winograd4` (for a tile other
    /// than 2 or 4, which no kernel has, `winograd`).
    pub fn name(self) -> &'static str {
        match self {
            ConvKernel::Direct => "direct",
            ConvKernel::Winograd(2) => "winograd2",
            ConvKernel::Winograd(4) => "winograd4",
            ConvKernel::Winograd(_) => "winograd",
        }
    }

    /// The kernel [`ConvKernel::name`] names.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "direct" => Ok(ConvKernel::Direct),
            "winograd2" => Ok(ConvKernel::Winograd(2)),
            "winograd4" => Ok(ConvKernel::Winograd(4)),
            _ => Err(Error::InvalidInput(format!(
                "no convolution kernel {name:?}: direct, winograd2 or winograd4"
            ))),
        }
    }
}

/// Floats of a convolution's weights packed for `kernel` ([`pack_conv_weights`],
/// [`pack_winograd_weights`]).
pub fn conv_weight_floats(cin: usize, cout: usize, kernel: ConvKernel) -> usize {
    match kernel {
        ConvKernel::Direct => cout.div_ceil(CONV_CHANNEL_BLOCK) * CONV_CHANNEL_BLOCK * cin * 9,
        ConvKernel::Winograd(t) => {
            winograd_xis(t) as usize * cin * winograd_padded(cout as u32) as usize
        }
    }
}

/// Re-lays `weight` `[cout][cin][3][3]` as the kernel reads it: `[cout_padded/4][cin][9]` vec4s,
/// zero-padded to whole channel blocks.
pub fn pack_conv_weights(weight: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let mut out = vec![0.0; conv_weight_floats(cin, cout, ConvKernel::Direct)];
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
    pack_conv_weights(&input_grad_weights(weight, cin, cout), cout, cin)
}

/// `W'[ci][co][ky][kx] = W[co][ci][2−ky][2−kx]`, `[cin][cout][3][3]`: the weights of the
/// convolution that maps dL/dy to dL/dx.
fn input_grad_weights(weight: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let mut flipped = vec![0.0; weight.len()];
    for co in 0..cout {
        for ci in 0..cin {
            for k in 0..9 {
                flipped[(ci * cout + co) * 9 + (8 - k)] = weight[(co * cin + ci) * 9 + k];
            }
        }
    }
    flipped
}

/// Output channels per invocation of `winograd_gemm.comp` (its `R`, one per lane of a subgroup
/// octet); the Winograd weights and products are padded to a multiple.
pub const WINOGRAD_CHANNEL_BLOCK: usize = 8;

/// `channels` rounded up to whole [`WINOGRAD_CHANNEL_BLOCK`]s.
fn winograd_padded(channels: u32) -> u64 {
    (channels as u64).next_multiple_of(WINOGRAD_CHANNEL_BLOCK as u64)
}

/// Tiles per invocation of `winograd_gemm.comp`, and input channels per accumulator update
/// (the Winograd convolution takes inputs with a multiple of this many channels). Measured on
/// lavapipe (2026-12-25, a scratch harness timing the three kernels of one 128→128 convolution
/// at 128², each setting run three times alternated, the fastest kept): 8 tiles and 4 channels
/// 65 ms for the products, 8 and 1 83 ms, 16 and 1 74 ms, 4 and 4 76 ms.
const WINOGRAD_TILES: u32 = 8;
const WINOGRAD_KU: u32 = 4;
/// Scratch per Winograd buffer (transformed tiles, products) at most: larger layers run in
/// chunks of tiles.
pub const WINOGRAD_SCRATCH_BYTES: u64 = 32 << 20;

/// Which output tiles a Winograd pass covers: `tile`×`tile` pixels each (F(2×2, 3×3) or
/// F(4×4, 3×3)), `count` tiles from tile `first` of the batch (tiles counted image by image, row
/// by row, ⌈width/tile⌉ a row), and how its scratch rows are laid out: `stride` (≥ `count`, a
/// multiple of 8 for the products) tiles a row.
#[derive(Clone, Copy, Debug)]
pub struct Chunk {
    /// Output pixels along each side of a tile: 2 or 4.
    pub tile: u32,
    /// First tile of the chunk, counted over the whole batch.
    pub first: usize,
    /// Tiles in the chunk.
    pub count: usize,
    /// Tiles per scratch row.
    pub stride: usize,
}

/// Errors unless `chunk` is a non-empty run of the tiles of `shape` no wider than its stride.
fn check_chunk(shape: Shape, chunk: Chunk) -> Result<()> {
    check_tile(chunk.tile)?;
    let total = winograd_tiles(shape, chunk.tile);
    if shape.is_empty()
        || chunk.count == 0
        || chunk.count > chunk.stride
        || (chunk.first + chunk.count) as u64 > total
        || chunk.stride > u32::MAX as usize
    {
        return Err(Error::InvalidInput(format!(
            "Winograd chunk {chunk:?} of {shape:?} ({total} tiles)"
        )));
    }
    Ok(())
}

/// Errors unless `tile` is 2 or 4, the two Winograd convolutions the kernels have.
fn check_tile(tile: u32) -> Result<()> {
    if tile == 2 || tile == 4 {
        Ok(())
    } else {
        Err(Error::InvalidInput(format!(
            "F({tile}x{tile}, 3x3): the Winograd kernels have tiles of 2 and 4"
        )))
    }
}

/// Where a checked tile's pipelines and weights sit in the pairs kept per tile: 0 for 2, 1 for 4.
pub(crate) fn tile_slot(tile: u32) -> usize {
    tile as usize / 4
}

/// Frequencies (values per transformed tile) of F(`tile`×`tile`, 3×3): (tile + 2)².
pub fn winograd_xis(tile: u32) -> u32 {
    (tile + 2) * (tile + 2)
}

/// `weight` `[cout][cin][3][3]` as `winograd_gemm.comp` reads it for F(`tile`×`tile`, 3×3):
/// `G g Gᵀ` per channel pair, with Lavin and Gray's G (for tile 2 [[1, 0, 0], [½, ½, ½],
/// [½, −½, ½], [0, 0, 1]]), laid out `[ξ][cin][cout_padded]` with ξ = (tile + 2)·row + column of
/// the result, the output channels zero-padded to whole blocks. Errors unless `tile` is 2 or 4.
pub fn pack_winograd_weights(
    weight: &[f32],
    cin: usize,
    cout: usize,
    tile: u32,
) -> Result<Vec<f32>> {
    check_tile(tile)?;
    const G2: [[f32; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    const G4: [[f32; 3]; 6] = [
        [0.25, 0.0, 0.0],
        [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
        [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
        [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
        [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
        [0.0, 0.0, 1.0],
    ];
    let g: &[[f32; 3]] = if tile == 4 { &G4 } else { &G2 };
    let p = g.len();
    let padded = winograd_padded(cout as u32) as usize;
    let mut out = vec![0.0; conv_weight_floats(cin, cout, ConvKernel::Winograd(tile))];
    for co in 0..cout {
        for ci in 0..cin {
            let w = &weight[(co * cin + ci) * 9..][..9];
            // G w, p×3, then (G w) Gᵀ, p×p.
            let gw: Vec<[f32; 3]> = g
                .iter()
                .map(|ga| std::array::from_fn(|kx| (0..3).map(|ky| ga[ky] * w[ky * 3 + kx]).sum()))
                .collect();
            for (a, row) in gw.iter().enumerate() {
                for (b, gb) in g.iter().enumerate() {
                    let v: f32 = (0..3).map(|kx| row[kx] * gb[kx]).sum();
                    out[((a * p + b) * cin + ci) * padded + co] = v;
                }
            }
        }
    }
    Ok(out)
}

/// The input-gradient convolution's weights (see [`pack_conv_input_grad`]) for the Winograd
/// kernels.
pub fn pack_winograd_input_grad(
    weight: &[f32],
    cin: usize,
    cout: usize,
    tile: u32,
) -> Result<Vec<f32>> {
    pack_winograd_weights(&input_grad_weights(weight, cin, cout), cout, cin, tile)
}

/// The output tiles of a batch at `tile`: `images` × ⌈width/tile⌉ × ⌈height/tile⌉.
pub fn winograd_tiles(shape: Shape, tile: u32) -> u64 {
    shape.images as u64 * shape.width.div_ceil(tile) as u64 * shape.height.div_ceil(tile) as u64
}

/// Bytes of the two scratch buffers (transformed tiles, products) a Winograd convolution of
/// `input` to `cout` channels at `tile` would fill unchunked, each capped at
/// [`WINOGRAD_SCRATCH_BYTES`].
pub fn winograd_scratch_bytes(input: Shape, cout: u32, tile: u32) -> (u64, u64) {
    let stride = winograd_tiles(input, tile).next_multiple_of(WINOGRAD_TILES as u64);
    let per = |channels: u64| (tile_bytes(tile, channels) * stride).min(WINOGRAD_SCRATCH_BYTES);
    (per(input.channels as u64), per(winograd_padded(cout)))
}

/// Bytes one tile takes in a scratch buffer of `channels` rows per ξ (`[ξ][channels][stride]`,
/// f32) at `tile`: the scratch of `stride` tiles is `stride` times this.
fn tile_bytes(tile: u32, channels: u64) -> u64 {
    4 * winograd_xis(tile) as u64 * channels
}

/// The buffers of one Winograd convolution: `weights` from [`pack_winograd_weights`] (or
/// [`pack_winograd_input_grad`]), one bias per output channel, and the two scratch buffers,
/// sized by [`winograd_scratch_bytes`] or smaller (the tiles then go in more chunks).
#[derive(Clone, Copy)]
pub struct WinogradBindings<'a> {
    /// The input, planar NCHW.
    pub src: Binding<'a>,
    /// The transformed weights.
    pub weights: Binding<'a>,
    /// One bias per output channel.
    pub bias: Binding<'a>,
    /// The output, planar NCHW.
    pub dst: Binding<'a>,
    /// Scratch for the transformed input tiles.
    pub tiles: Binding<'a>,
    /// Scratch for the products.
    pub products: Binding<'a>,
}

/// The Winograd pipelines, the transforms by tile ([`tile_slot`]).
struct WinogradKernels {
    input: [Pipeline; 2],
    gemm: Pipeline,
    output_relu: [Pipeline; 2],
    output_linear: [Pipeline; 2],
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
    winograd: Option<WinogradKernels>,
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

impl WinogradKernels {
    fn new(ctx: &Arc<Context>) -> Result<Self> {
        let input =
            |tile| Pipeline::compute(ctx, &kernels::WINOGRAD_INPUT, &[Spec::u32("TILE", tile)]);
        let output = |tile, relu| {
            let spec = [Spec::u32("TILE", tile), Spec::bool("RELU", relu)];
            Pipeline::compute(ctx, &kernels::WINOGRAD_OUTPUT, &spec)
        };
        Ok(WinogradKernels {
            input: [input(2)?, input(4)?],
            gemm: Pipeline::compute(
                ctx,
                &kernels::WINOGRAD_GEMM,
                &[
                    // One subgroup per workgroup: the broadcasts need whole octets, and small
                    // layers then still spread over both threads.
                    Spec::u32("local_size_x", ctx.info().subgroup_size.max(8)),
                    Spec::u32("NP", WINOGRAD_TILES),
                    Spec::u32("KU", WINOGRAD_KU),
                ],
            )?,
            output_relu: [output(2, true)?, output(4, true)?],
            output_linear: [output(2, false)?, output(4, false)?],
        })
    }
}

impl VggKernels {
    /// Builds the pipelines of every VGG kernel: the conv with and without ReLU, the max-pool
    /// forward and backward, the ReLU backward and the two preprocesses. The convolutions share
    /// their weight loads across subgroups where that is faster
    /// ([`Context::prefers_shared_loads`]). The Winograd kernels are built too (see
    /// [`VggKernels::winograd`]) on a device with subgroup broadcast and buffer device
    /// addresses, where the loads are shared or the context measures its kernel choices
    /// ([`Context::tuning`]): on a GPU, they run only where measured faster.
    pub fn new(ctx: &Arc<Context>) -> Result<Self> {
        let shared = ctx.prefers_shared_loads();
        let f = ctx.features();
        let winograd = f.subgroup_broadcast && f.buffer_device_address;
        if winograd && shared {
            return Self::with_winograd(ctx);
        }
        let mut k = Self::with_shared_weights(ctx, shared)?;
        if winograd && ctx.tuning().is_some() {
            // Built only to be measured: a driver that cannot build them loses nothing it ran.
            match WinogradKernels::new(ctx) {
                Ok(w) => k.winograd = Some(w),
                Err(e) => log::warn!("{e}: the convolutions run the direct kernel"),
            }
        }
        Ok(k)
    }

    /// [`VggKernels::new`] with the Winograd kernels whatever the device (refused by name where
    /// it lacks subgroup broadcast or buffer device addresses).
    pub fn with_winograd(ctx: &Arc<Context>) -> Result<Self> {
        let mut k = Self::with_shared_weights(ctx, ctx.prefers_shared_loads())?;
        k.winograd = Some(WinogradKernels::new(ctx)?);
        Ok(k)
    }

    /// Whether a convolution of `cin` to `cout` channels runs as a Winograd convolution
    /// ([`VggKernels::conv3x3_winograd`]) rather than a direct one ([`VggKernels::conv3x3`]):
    /// where the Winograd kernels are built, `cin` is a multiple of 4 and there are at least 8
    /// outputs (all of VGG-19's but the first layer's, both ways).
    pub fn winograd(&self, cin: u32, cout: u32) -> bool {
        self.winograd.is_some()
            && cin.is_multiple_of(WINOGRAD_KU)
            && cout as usize >= WINOGRAD_CHANNEL_BLOCK
    }

    /// The kernels that can run a convolution of `cin` to `cout` channels: the direct one,
    /// and where [`VggKernels::winograd`] both Winograd tiles.
    pub fn candidates(&self, cin: u32, cout: u32) -> Vec<ConvKernel> {
        let mut all = vec![ConvKernel::Direct];
        if self.winograd(cin, cout) {
            all.extend([ConvKernel::Winograd(2), ConvKernel::Winograd(4)]);
        }
        all
    }

    /// A checksum of the convolution pipelines' builds ([`Pipeline::build_sum`]) and of the
    /// host's chunking, which a measured choice of kernel is cached with: a rebuilt kernel is
    /// measured again.
    pub fn version(&self) -> u32 {
        let mut sum = crc32fast::Hasher::new();
        let mut pipes = vec![&self.conv_relu, &self.conv_linear];
        if let Some(w) = &self.winograd {
            pipes.extend(w.input.iter().chain([&w.gemm]));
            pipes.extend(w.output_relu.iter().chain(&w.output_linear));
        }
        for p in pipes {
            sum.update(&p.build_sum().to_le_bytes());
        }
        sum.update(&WINOGRAD_SCRATCH_BYTES.to_le_bytes());
        sum.finalize()
    }

    /// The tile of a Winograd convolution of `input`: F(4×4, 3×3), 36 multiply-adds per 16
    /// outputs and channel pair, where that makes at least 64 tiles (what one GEMM workgroup
    /// takes on lavapipe's subgroups of 8), else F(2×2, 3×3), 16 per 4. Measured on lavapipe
    /// (2026-12-25, a scratch harness, not kept, timing the three kernels alone, the fastest of
    /// two alternated runs): F(4×4) took
    /// 102, 49, 35 and 45 ms for 64→64 at 256², 128→128 at 128², 256→256 at 64² and 512→512 at
    /// 32², F(2×2) 190, 78, 65 and 56 ms; at 16² (16 tiles of 4×4) 39 against 13 ms, most of
    /// the GEMM's lanes idle.
    pub fn winograd_tile(input: Shape) -> u32 {
        if winograd_tiles(input, 4) >= 64 {
            4
        } else {
            2
        }
    }

    /// [`VggKernels::new`] with the convolution chosen: the `SHARED_WEIGHTS` variant when
    /// `shared_weights`, which fails on a device without subgroup broadcast, else the plain one;
    /// no Winograd kernels.
    pub fn with_shared_weights(ctx: &Arc<Context>, shared_weights: bool) -> Result<Self> {
        let direct = if shared_weights {
            &kernels::CONV3X3_SHARED_WEIGHTS
        } else {
            &kernels::CONV3X3
        };
        let conv = |relu| {
            Pipeline::compute(
                ctx,
                direct,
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
            winograd: None,
        })
    }

    /// `dst` (+)= conv3x3(`src`) + bias, ReLU'd when `relu`, as a Winograd F(`tile`×`tile`,
    /// 3×3) convolution: per chunk of output tiles, the input transform into `b.tiles`, the
    /// products into `b.products`, the output transform into `b.dst`. `input` must have a
    /// multiple of 4 channels, `b.weights` be packed for `tile`; the scratch buffers decide the
    /// chunks.
    #[allow(clippy::too_many_arguments)]
    pub fn conv3x3_winograd(
        &self,
        rec: &mut Recorder<'_>,
        b: &WinogradBindings<'_>,
        input: Shape,
        cout: u32,
        tile: u32,
        (relu, accumulate): (bool, bool),
    ) -> Result<()> {
        self.winograd_kernels()?;
        check_tile(tile)?;
        if input.is_empty() || cout == 0 {
            return Err(Error::InvalidInput(format!(
                "conv3x3 of {input:?} to {cout} channels: nothing to compute"
            )));
        }
        if !input.channels.is_multiple_of(WINOGRAD_KU) {
            return Err(Error::InvalidInput(format!(
                "a Winograd convolution takes a multiple of {WINOGRAD_KU} input channels, got {}",
                input.channels
            )));
        }
        let output = Shape {
            channels: cout,
            ..input
        };
        let padded = winograd_padded(cout);
        let cin = input.channels as u64;
        let (in_tile, out_tile) = (tile_bytes(tile, cin), tile_bytes(tile, padded));
        // The three kernels' calls check the bindings' sizes. The largest chunk both scratch
        // buffers hold, in whole GEMM invocations:
        let total = winograd_tiles(input, tile);
        let fits = (b.tiles.range() / in_tile).min(b.products.range() / out_tile);
        let step = WINOGRAD_TILES as u64;
        let chunk = (fits / step * step).min(total.next_multiple_of(step));
        if chunk == 0 {
            return Err(Error::InvalidInput(format!(
                "Winograd scratch of {} and {} bytes holds no chunk of {step} tiles of {cin} \
                 and {padded} channels",
                b.tiles.range(),
                b.products.range()
            )));
        }
        let mut first = 0;
        while first < total {
            let count = (total - first).min(chunk);
            let chunk = Chunk {
                tile,
                first: first as usize,
                count: count as usize,
                stride: count.next_multiple_of(step) as usize,
            };
            let tiles = b.tiles.prefix(in_tile * chunk.stride as u64)?;
            let products = b.products.prefix(out_tile * chunk.stride as u64)?;
            self.winograd_input(
                rec,
                &winograd_input::Bindings { src: b.src, tiles },
                input,
                chunk,
            )?;
            let gemm = winograd_gemm::Bindings {
                tiles,
                weights: b.weights,
                products,
            };
            let dims = [
                winograd_xis(tile),
                input.channels,
                padded as u32,
                chunk.stride as u32,
            ];
            self.winograd_gemm(rec, &gemm, dims)?;
            let out = winograd_output::Bindings {
                products,
                bias: b.bias,
                dst: b.dst,
            };
            self.winograd_output(rec, &out, output, chunk, (relu, accumulate))?;
            first += count;
        }
        Ok(())
    }

    fn winograd_kernels(&self) -> Result<&WinogradKernels> {
        self.winograd.as_ref().ok_or_else(|| {
            Error::Unsupported(
                "the Winograd convolution was not built: it needs subgroup broadcast and buffer \
                 device addresses, and a CPU device or measured kernel choices"
                    .into(),
            )
        })
    }

    /// `winograd_input.comp` over `chunk` of the tiles of `input`: `b.tiles` gets
    /// `[ξ][channels][chunk.stride]`, [`winograd_xis`] values of ξ.
    pub fn winograd_input(
        &self,
        rec: &mut Recorder<'_>,
        b: &winograd_input::Bindings<'_>,
        input: Shape,
        chunk: Chunk,
    ) -> Result<()> {
        let k = self.winograd_kernels()?;
        check_chunk(input, chunk)?;
        need("Winograd input", b.src, input.bytes())?;
        let tiles = tile_bytes(chunk.tile, input.channels as u64) * chunk.stride as u64;
        need("Winograd tiles", b.tiles, tiles)?;
        rec.run_threads(
            &k.input[tile_slot(chunk.tile)],
            b,
            &winograd_input::Push {
                src_address: b.src.address()?,
                tiles_address: b.tiles.address()?,
                channels: input.channels,
                width: input.width,
                height: input.height,
                first: chunk.first as u32,
                count: chunk.count as u32,
                stride: chunk.stride as u32,
            },
            [chunk.stride as u32, input.channels, 1],
        )
    }

    /// `winograd_gemm.comp` with `[xis, channels, out_padded, stride]`: `b.products`
    /// `[xis][out_padded][stride]` from `b.tiles` `[xis][channels][stride]` and `b.weights`
    /// `[xis][channels][out_padded]`. `channels` must be a multiple of 4, `out_padded` of 8 and
    /// `stride` of 8.
    pub fn winograd_gemm(
        &self,
        rec: &mut Recorder<'_>,
        b: &winograd_gemm::Bindings<'_>,
        [xis, channels, out_padded, stride]: [u32; 4],
    ) -> Result<()> {
        let k = self.winograd_kernels()?;
        let block = WINOGRAD_CHANNEL_BLOCK as u32;
        if channels == 0
            || !channels.is_multiple_of(WINOGRAD_KU)
            || out_padded == 0
            || !out_padded.is_multiple_of(block)
            || stride == 0
            || !stride.is_multiple_of(WINOGRAD_TILES)
            || xis == 0
        {
            return Err(Error::InvalidInput(format!(
                "Winograd products of {channels} channels (a multiple of {WINOGRAD_KU}) to \
                 {out_padded} (of {block}) over {stride} tiles (of {WINOGRAD_TILES}) and {xis} \
                 frequencies"
            )));
        }
        let per = 4 * xis as u64;
        let (c, o, s) = (channels as u64, out_padded as u64, stride as u64);
        need("Winograd tiles", b.tiles, per * c * s)?;
        need("Winograd weights", b.weights, per * c * o)?;
        need("Winograd products", b.products, per * o * s)?;
        rec.run(
            &k.gemm,
            b,
            &winograd_gemm::Push {
                tiles_address: b.tiles.address()?,
                weights_address: b.weights.address()?,
                products_address: b.products.address()?,
                channels,
                out_padded,
                stride,
            },
            [
                out_padded / block,
                (stride / WINOGRAD_TILES).div_ceil(k.gemm.workgroup_size()[0]),
                xis,
            ],
        )
    }

    /// `winograd_output.comp` over `chunk` of the tiles of `output`, whose channels are the
    /// products' first: `b.dst` (+)= the pixels of each tile plus `b.bias`, ReLU'd when `relu`.
    pub fn winograd_output(
        &self,
        rec: &mut Recorder<'_>,
        b: &winograd_output::Bindings<'_>,
        output: Shape,
        chunk: Chunk,
        (relu, accumulate): (bool, bool),
    ) -> Result<()> {
        let k = self.winograd_kernels()?;
        check_chunk(output, chunk)?;
        let padded = winograd_padded(output.channels);
        let products = tile_bytes(chunk.tile, padded) * chunk.stride as u64;
        need("Winograd products", b.products, products)?;
        need("Winograd bias", b.bias, output.channels as u64 * 4)?;
        need("Winograd output", b.dst, output.bytes())?;
        let pipelines = if relu {
            &k.output_relu
        } else {
            &k.output_linear
        };
        rec.run_threads(
            &pipelines[tile_slot(chunk.tile)],
            b,
            &winograd_output::Push {
                products_address: b.products.address()?,
                dst_address: b.dst.address()?,
                channels: output.channels,
                out_padded: padded as u32,
                width: output.width,
                height: output.height,
                first: chunk.first as u32,
                count: chunk.count as u32,
                stride: chunk.stride as u32,
                accumulate: accumulate as u32,
            },
            [chunk.count as u32, output.channels, 1],
        )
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
