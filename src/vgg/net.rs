//! The VGG-19 feature network on the GPU: the 16 convolutions (+ReLU) and 4 max-pools up to
//! relu5_1, the named feature taps the losses read, and the input-gradient backward pass.
//!
//! A [`Network`] holds the weights (forward and input-gradient layouts) on the device; an
//! [`Activations`] holds one batch's buffers for one image size, forward outputs of every stage
//! up to the deepest tap it was made for (the backward pass needs them all) and their gradients.

use std::sync::{Arc, OnceLock};

use crate::error::{Error, Result};
use crate::gpu::kernels::{
    conv3x3, maxpool2x2_bwd, maxpool2x2_fwd, relu_bwd, vgg_preprocess_bwd, vgg_preprocess_fwd,
};
use crate::gpu::{tuning, Buffer, BufferDesc, Context, Recorder};
use crate::vgg::ops::{self, ConvKernel, Shape, VggKernels};
use crate::vgg::weights::{ChannelAffine, VggWeights};

/// One step of the network: a conv (index into `VggWeights::convs`) with its ReLU, or a pool.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// A 3×3 convolution, index into `VggWeights::convs`, followed by its ReLU.
    Conv(usize),
    /// A 2×2 stride-2 max-pool, halving width and height (odd rows and columns dropped).
    Pool,
}

/// VGG-19's stages up to conv5_1, the deepest tap (the rest of block 5 feeds no loss).
pub const STAGES: [Stage; 17] = [
    Stage::Conv(0),
    Stage::Conv(1),
    Stage::Pool,
    Stage::Conv(2),
    Stage::Conv(3),
    Stage::Pool,
    Stage::Conv(4),
    Stage::Conv(5),
    Stage::Conv(6),
    Stage::Conv(7),
    Stage::Pool,
    Stage::Conv(8),
    Stage::Conv(9),
    Stage::Conv(10),
    Stage::Conv(11),
    Stage::Pool,
    Stage::Conv(12),
];

/// A feature tap: the output of a conv's ReLU, or the network's input.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
pub enum Tap {
    /// The preprocessed image that the first conv reads (3 channels at full resolution, in the
    /// weights' input space, planar like the other taps): the colour term's "features". No
    /// stage outputs it, so it is not among [`Tap::ALL`], the taps a user names.
    Input,
    /// `relu1_1`: 64 channels at full resolution.
    Relu1_1,
    /// `relu2_1`: 128 channels at 1/2 resolution.
    Relu2_1,
    /// `relu3_1`: 256 channels at 1/4 resolution.
    Relu3_1,
    /// `relu4_1`: 512 channels at 1/8 resolution.
    Relu4_1,
    /// `relu5_1`: 512 channels at 1/16 resolution.
    Relu5_1,
    /// `relu4_2`: 512 channels at 1/8 resolution; the default content tap (the paper's l_c).
    Relu4_2,
}

impl Tap {
    /// The taps a user can name, in this order; [`Tap::Input`] is not among them.
    pub const ALL: [Tap; 6] = [
        Tap::Relu1_1,
        Tap::Relu2_1,
        Tap::Relu3_1,
        Tap::Relu4_1,
        Tap::Relu5_1,
        Tap::Relu4_2,
    ];

    /// Lower-case name as users write it (`relu4_2`), or `input` for [`Tap::Input`].
    pub fn name(self) -> &'static str {
        match self {
            Tap::Input => "input",
            Tap::Relu1_1 => "relu1_1",
            Tap::Relu2_1 => "relu2_1",
            Tap::Relu3_1 => "relu3_1",
            Tap::Relu4_1 => "relu4_1",
            Tap::Relu5_1 => "relu5_1",
            Tap::Relu4_2 => "relu4_2",
        }
    }

    /// Parses a tap name such as `relu4_2`.
    pub fn parse(name: &str) -> Result<Tap> {
        Tap::ALL
            .into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| {
                let names: Vec<&str> = Tap::ALL.iter().map(|t| t.name()).collect();
                Error::InvalidInput(format!(
                    "unknown VGG tap '{name}': choose from {}",
                    names.join(", ")
                ))
            })
    }

    /// Parses a comma-separated list of tap names.
    pub fn parse_list(names: &str) -> Result<Vec<Tap>> {
        names
            .split(',')
            .map(str::trim)
            .filter(|n| !n.is_empty())
            .map(Tap::parse)
            .collect()
    }

    /// The index into [`STAGES`] of the stage whose output this tap is; `None` for the input.
    pub fn stage(self) -> Option<usize> {
        match self {
            Tap::Input => None,
            Tap::Relu1_1 => Some(0),
            Tap::Relu2_1 => Some(3),
            Tap::Relu3_1 => Some(6),
            Tap::Relu4_1 => Some(11),
            Tap::Relu4_2 => Some(12),
            Tap::Relu5_1 => Some(16),
        }
    }

    /// How many stages run before the tap is there: its stage and those before it.
    pub fn stages(self) -> usize {
        self.stage().map_or(0, |s| s + 1)
    }

    /// How many pools lie before the tap: its resolution is the input's halved this often.
    pub fn pools(self) -> u32 {
        STAGES[..self.stage().unwrap_or(0)]
            .iter()
            .filter(|s| **s == Stage::Pool)
            .count() as u32
    }
}

impl std::fmt::Display for Tap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One convolution's weights on the device, each direction packed for the kernel that runs it
/// ([`Network::conv_kernel`]) when activations first need it: which kernel follows the image
/// size. Where the direct kernel is a direction's only one, its weights are packed at once.
struct GpuConv {
    cin: u32,
    cout: u32,
    /// `[cout][cin][3][3]`, kept to pack from (empty where both passes have one kernel, packed
    /// at once).
    weight: Vec<f32>,
    /// Forward and input-gradient weights for the direct kernel.
    direct: [OnceLock<Buffer>; 2],
    /// Forward and input-gradient weights for the Winograd kernels, by tile (`ops::tile_slot`).
    winograd: [[OnceLock<Buffer>; 2]; 2],
    bias: Buffer,
}

impl GpuConv {
    /// Input and output channels of the forward (`backward` false) or input-gradient pass.
    fn channels(&self, backward: bool) -> (u32, u32) {
        if backward {
            (self.cout, self.cin)
        } else {
            (self.cin, self.cout)
        }
    }
}

/// The frozen VGG-19 on the device.
pub struct Network {
    ctx: Arc<Context>,
    kernels: VggKernels,
    convs: Vec<GpuConv>,
    zero_bias: Buffer,
    affine: ChannelAffine,
}

/// FLOPs (2 per multiply-add) of the convolutions up to and including stage `stages - 1`, per
/// image of `width`×`height`; the backward input gradient costs the same again (plus the first
/// conv's, computed to three channels).
pub fn conv_flops(weights: &VggWeights, width: u32, height: u32, stages: usize) -> f64 {
    let (mut w, mut h) = (width as f64, height as f64);
    let mut flops = 0.0;
    for stage in &STAGES[..stages] {
        match *stage {
            Stage::Conv(k) => {
                let s = weights.convs()[k].spec;
                flops += 2.0 * 9.0 * (s.in_channels * s.out_channels) as f64 * w * h;
            }
            Stage::Pool => {
                w = (w / 2.0).floor();
                h = (h / 2.0).floor();
            }
        }
    }
    flops
}

impl Network {
    /// Uploads the first 13 convolutions of `weights` (up to conv5_1) in the kernels' packed
    /// layouts: forward, flipped for the input gradient, and padded biases.
    pub fn new(ctx: &Arc<Context>, weights: &VggWeights) -> Result<Self> {
        let kernels = VggKernels::new(ctx)?;
        let mut convs = Vec::new();
        let mut widest = 0;
        for conv in &weights.convs()[..13] {
            let (cin, cout) = (conv.spec.in_channels, conv.spec.out_channels);
            widest = widest.max(cin).max(cout);
            let name = conv.spec.name;
            let winograd = [
                kernels.winograd(cin as u32, cout as u32),
                kernels.winograd(cout as u32, cin as u32),
            ];
            let direct: [OnceLock<Buffer>; 2] = Default::default();
            for (back, slot) in [false, true].into_iter().zip(&direct) {
                if !winograd[back as usize] {
                    let packed = packed(&conv.weight, cin, cout, ConvKernel::Direct, back)?;
                    let _ = slot.set(ctx.buffer_from(name, &packed)?);
                }
            }
            convs.push(GpuConv {
                cin: cin as u32,
                cout: cout as u32,
                weight: if winograd.contains(&true) {
                    conv.weight.clone()
                } else {
                    Vec::new()
                },
                direct,
                winograd: Default::default(),
                bias: ctx.buffer_from(name, &ops::pack_bias(&conv.bias))?,
            });
        }
        Ok(Network {
            ctx: ctx.clone(),
            kernels,
            convs,
            zero_bias: ctx.buffer_from("zero bias", &ops::pack_bias(&vec![0.0; widest]))?,
            affine: weights.preprocess().affine(),
        })
    }

    /// Context whose device holds the weights.
    pub fn context(&self) -> &Arc<Context> {
        &self.ctx
    }

    /// The kernel of conv `c`'s forward (or, with `backward`, input-gradient) pass on `input`
    /// (its channels are the pass's). Where more than one can run it
    /// ([`VggKernels::candidates`]) and the context measures its choices ([`Context::tuning`]),
    /// the fastest as measured on this device, once per power of two of the pass's pixels
    /// (images × width × height) at the first such size met; else by rule
    /// (F(4×4) or F(2×2) by [`VggKernels::winograd_tile`] on CPU devices, the direct kernel on
    /// GPUs), also where measuring fails (say, out of memory at a large size), which is warned
    /// about once. Not while recording: measuring submits.
    pub fn conv_kernel(&self, c: usize, backward: bool, input: Shape) -> Result<ConvKernel> {
        let conv = self.convs.get(c).ok_or_else(|| {
            Error::InvalidInput(format!("conv {c}: the network has {}", self.convs.len()))
        })?;
        let (cin, cout) = conv.channels(backward);
        if input.channels != cin {
            return Err(Error::InvalidInput(format!(
                "conv {c} (backward {backward}) takes {cin} channels, not {}",
                input.channels
            )));
        }
        let candidates = self.kernels.candidates(cin, cout);
        if candidates.len() == 1 {
            return Ok(ConvKernel::Direct);
        }
        // The rule, where nothing is measured or measuring fails: the Winograd kernels where
        // they are built unmeasured (CPU devices), else the direct one.
        let rule = if self.ctx.prefers_shared_loads() {
            ConvKernel::Winograd(VggKernels::winograd_tile(input))
        } else {
            ConvKernel::Direct
        };
        let Some(tuning) = self.ctx.tuning() else {
            return Ok(rule);
        };
        let pixels = input.images as f64 * input.width as f64 * input.height as f64;
        let key = format!("vgg conv3x3 {cin}>{cout} 2^{} px", pixels.log2().round());
        let build = format!("{:08x}", self.kernels.version());
        let names: Vec<&str> = candidates.iter().map(|k| k.name()).collect();
        let chosen = tuning.choose(&key, &build, &names, rule.name(), |name| {
            self.time_conv(input, cout, ConvKernel::parse(name)?)
        })?;
        ConvKernel::parse(&chosen)
    }

    /// Milliseconds one convolution of `input` to `cout` channels takes by `kernel`
    /// ([`tuning::time_submission`]), on zeros: the kernels' time does not depend on the
    /// values. With the forward's ReLU and no accumulation whichever the pass: the input
    /// gradient's differ by one read or none per output, the same for every kernel.
    fn time_conv(&self, input: Shape, cout: u32, kernel: ConvKernel) -> Result<f64> {
        let ctx = &self.ctx;
        let buf = |name: &str, bytes: u64| Buffer::new(ctx, name, BufferDesc::storage(bytes));
        let output = Shape {
            channels: cout,
            ..input
        };
        let floats = ops::conv_weight_floats(input.channels as usize, cout as usize, kernel);
        let (src, dst) = (
            buf("tuning input", input.bytes())?,
            buf("tuning output", output.bytes())?,
        );
        let weights = buf("tuning weights", floats as u64 * 4)?;
        let scratch = match kernel {
            ConvKernel::Direct => None,
            ConvKernel::Winograd(t) => {
                let (a, b) = ops::winograd_scratch_bytes(input, cout, t);
                Some((buf("tuning tiles", a)?, buf("tuning products", b)?))
            }
        };
        // The zeroing stays out of the profile too.
        ctx.profiler().paused(|| {
            ctx.submit(|rec| {
                for b in [&src, &dst, &weights] {
                    rec.fill_buffer(b, 0, b.size(), 0)?;
                }
                Ok(())
            })
        })?;
        tuning::time_submission(ctx, |rec| {
            let b = ConvBuffers {
                src: &src,
                weights: &weights,
                bias: &self.zero_bias,
                dst: &dst,
            };
            record_conv(
                &self.kernels,
                rec,
                b,
                scratch.as_ref(),
                kernel,
                input,
                cout,
                (true, false),
            )
        })
    }

    /// The weights of conv `c`'s pass for `kernel`, once [`Network::pack`] made them
    /// (activations do, for their sizes).
    fn conv_weights(&self, c: usize, backward: bool, kernel: ConvKernel) -> Result<&Buffer> {
        self.weight_slot(c, backward, kernel).get().ok_or_else(|| {
            Error::InvalidInput(format!(
                "conv {c}: no weights for {}: activations of another network",
                kernel.name()
            ))
        })
    }

    fn weight_slot(&self, c: usize, backward: bool, kernel: ConvKernel) -> &OnceLock<Buffer> {
        let conv = &self.convs[c];
        let dir = backward as usize;
        match kernel {
            ConvKernel::Direct => &conv.direct[dir],
            ConvKernel::Winograd(t) => &conv.winograd[dir][ops::tile_slot(t)],
        }
    }

    /// Packs and uploads conv `c`'s weights for `kernel` unless they are there. Not while
    /// recording: it submits the upload.
    fn pack(&self, c: usize, backward: bool, kernel: ConvKernel) -> Result<()> {
        let slot = self.weight_slot(c, backward, kernel);
        if slot.get().is_some() {
            return Ok(());
        }
        let conv = &self.convs[c];
        let (cin, cout) = (conv.cin as usize, conv.cout as usize);
        let packed = packed(&conv.weight, cin, cout, kernel, backward)?;
        // Two activations made at once may both pack; the first one set is kept.
        let _ = slot.set(self.ctx.buffer_from("vgg conv weights", &packed)?);
        Ok(())
    }

    /// Runs one interleaved RGB (0-1) image of `width`×`height` as given and reads back the
    /// requested taps, planar `[C][H][W]`, in the order asked.
    pub fn features(
        &self,
        rgb: &[f32],
        width: u32,
        height: u32,
        taps: &[Tap],
    ) -> Result<Vec<(Tap, Shape, Vec<f32>)>> {
        if rgb.len() != width as usize * height as usize * 3 {
            return Err(Error::InvalidInput(format!(
                "an RGB image of {width}x{height} has {} floats, got {}",
                width as usize * height as usize * 3,
                rgb.len()
            )));
        }
        let acts = Activations::new(self, 1, width, height, taps, false)?;
        self.ctx.upload(&acts.rgb, 0, rgb)?;
        self.ctx.submit(|rec| self.forward(rec, &acts))?;
        taps.iter()
            .map(|&t| {
                let s = acts.shape(t)?;
                Ok((t, s, self.ctx.readback(acts.tap(t)?, 0, s.len())?))
            })
            .collect()
    }

    /// Records the forward pass of `acts.rgb` through every stage `acts` keeps.
    pub fn forward(&self, rec: &mut Recorder<'_>, acts: &Activations) -> Result<()> {
        let k = &self.kernels;
        let pixels = acts.width * acts.height;
        k.preprocess_fwd(
            rec,
            &vgg_preprocess_fwd::Bindings {
                rgb: acts.rgb.bind(),
                dst: acts.input.bind(),
            },
            pixels,
            acts.images,
            &self.affine,
        )?;
        for (s, stage) in STAGES[..acts.outputs.len()].iter().enumerate() {
            let (src, shape) = acts.stage_input(s);
            match *stage {
                Stage::Conv(c) => {
                    let conv = &self.convs[c];
                    let kernel = acts.kernels[s][0];
                    let b = ConvBuffers {
                        src,
                        weights: self.conv_weights(c, false, kernel)?,
                        bias: &conv.bias,
                        dst: &acts.outputs[s],
                    };
                    let scratch = acts.winograd.as_ref();
                    record_conv(k, rec, b, scratch, kernel, shape, conv.cout, (true, false))?
                }
                Stage::Pool => k.maxpool_fwd(
                    rec,
                    &maxpool2x2_fwd::Bindings {
                        src: src.bind(),
                        dst: acts.outputs[s].bind(),
                    },
                    shape,
                )?,
            }
        }
        Ok(())
    }

    /// Records the input-gradient pass: from the tap gradients written into
    /// `acts.grad(tap)` (the taps named in `seeded`; other stages start from zero) back to
    /// `acts.grad_rgb()`. Overwrites the stage gradients on the way; a seeded [`Tap::Input`]'s
    /// gradient is added to, so that its term reaches the pixels with the others'.
    pub fn backward(
        &self,
        rec: &mut Recorder<'_>,
        acts: &Activations,
        seeded: &[Tap],
    ) -> Result<()> {
        let k = &self.kernels;
        let stages = acts.outputs.len();
        let needed = seeded
            .iter()
            .map(|t| t.stages())
            .max()
            .ok_or_else(|| Error::InvalidInput("backward with no tap gradient".into()))?;
        if needed > stages {
            return Err(Error::InvalidInput(format!(
                "a gradient at a tap deeper than the activations kept ({} stages)",
                stages
            )));
        }
        let mut has_grad = vec![false; stages];
        seeded
            .iter()
            .filter_map(|t| t.stage())
            .for_each(|s| has_grad[s] = true);
        let input_seeded = seeded.contains(&Tap::Input);
        for s in (0..needed).rev() {
            if !has_grad[s] {
                // Nothing deeper reaches this stage: no loss term depends on it.
                continue;
            }
            let g = &acts.grads[s];
            let (src, shape) = acts.stage_input(s);
            let below = if s == 0 {
                &acts.grad_input
            } else {
                &acts.grads[s - 1]
            };
            let accumulate = if s == 0 {
                input_seeded
            } else {
                has_grad[s - 1]
            };
            match STAGES[s] {
                Stage::Conv(c) => {
                    let conv = &self.convs[c];
                    let out = acts.shapes[s];
                    k.relu_bwd(
                        rec,
                        &relu_bwd::Bindings {
                            act: acts.outputs[s].bind(),
                            grad: g.bind(),
                        },
                        out.len(),
                    )?;
                    let kernel = acts.kernels[s][1];
                    let b = ConvBuffers {
                        src: g,
                        weights: self.conv_weights(c, true, kernel)?,
                        bias: &self.zero_bias,
                        dst: below,
                    };
                    let (scratch, flags) = (acts.winograd.as_ref(), (false, accumulate));
                    record_conv(k, rec, b, scratch, kernel, out, conv.cin, flags)?;
                }
                Stage::Pool => k.maxpool_bwd(
                    rec,
                    &maxpool2x2_bwd::Bindings {
                        src: src.bind(),
                        grad_out: g.bind(),
                        grad_in: below.bind(),
                    },
                    shape,
                    accumulate,
                )?,
            }
            if s > 0 {
                has_grad[s - 1] = true;
            }
        }
        let pixels = acts.width * acts.height;
        k.preprocess_bwd(
            rec,
            &vgg_preprocess_bwd::Bindings {
                grad: acts.grad_input.bind(),
                grad_rgb: acts.grad_rgb.bind(),
            },
            pixels,
            acts.images,
            &self.affine,
        )
    }
}

/// One batch's device buffers for the network at one image size.
pub struct Activations {
    /// Number of images in the batch.
    pub images: u32,
    /// Width of each input image in pixels.
    pub width: u32,
    /// Height of each input image in pixels.
    pub height: u32,
    rgb: Buffer,
    input: Buffer,
    outputs: Vec<Buffer>,
    shapes: Vec<Shape>,
    grads: Vec<Buffer>,
    grad_input: Buffer,
    grad_rgb: Buffer,
    /// Whether the gradient buffers exist.
    backward: bool,
    /// Scratch of the Winograd convolutions (transformed tiles, products), when any runs.
    winograd: Option<(Buffer, Buffer)>,
    /// Per stage, the kernel of its convolution's forward and input-gradient passes (unused
    /// for a pool, and the second without gradients).
    kernels: Vec<[ConvKernel; 2]>,
}

/// `weight` `[cout][cin][3][3]` packed for `kernel`'s forward (or, with `backward`,
/// input-gradient) pass.
fn packed(
    weight: &[f32],
    cin: usize,
    cout: usize,
    kernel: ConvKernel,
    backward: bool,
) -> Result<Vec<f32>> {
    Ok(match (kernel, backward) {
        (ConvKernel::Direct, false) => ops::pack_conv_weights(weight, cin, cout),
        (ConvKernel::Direct, true) => ops::pack_conv_input_grad(weight, cin, cout),
        (ConvKernel::Winograd(t), false) => ops::pack_winograd_weights(weight, cin, cout, t)?,
        (ConvKernel::Winograd(t), true) => ops::pack_winograd_input_grad(weight, cin, cout, t)?,
    })
}

/// The buffers of one convolution, whichever kernel runs it.
struct ConvBuffers<'a> {
    src: &'a Buffer,
    weights: &'a Buffer,
    bias: &'a Buffer,
    dst: &'a Buffer,
}

/// Records `b.dst` (+)= conv3x3(`b.src`) of shape `input` to `cout` channels, with
/// `(relu, accumulate)`, by `kernel`; a Winograd one in `scratch` (transformed tiles, products).
#[allow(clippy::too_many_arguments)]
fn record_conv(
    k: &VggKernels,
    rec: &mut Recorder<'_>,
    b: ConvBuffers<'_>,
    scratch: Option<&(Buffer, Buffer)>,
    kernel: ConvKernel,
    input: Shape,
    cout: u32,
    (relu, accumulate): (bool, bool),
) -> Result<()> {
    let ConvKernel::Winograd(tile) = kernel else {
        let bindings = conv3x3::Bindings {
            src: b.src.bind(),
            weights: b.weights.bind(),
            bias: b.bias.bind(),
            dst: b.dst.bind(),
        };
        return k.conv3x3(rec, &bindings, input, cout, relu, accumulate);
    };
    let (tiles, products) = scratch
        .ok_or_else(|| Error::InvalidInput("a Winograd convolution without scratch".into()))?;
    let bindings = ops::WinogradBindings {
        src: b.src.bind(),
        weights: b.weights.bind(),
        bias: b.bias.bind(),
        dst: b.dst.bind(),
        tiles: tiles.bind(),
        products: products.bind(),
    };
    k.conv3x3_winograd(rec, &bindings, input, cout, tile, (relu, accumulate))
}

impl Activations {
    /// Buffers for `images` images of `width`×`height` up to the deepest of `taps`, with
    /// gradients when `backward`. Refuses sizes that pool to nothing before the deepest tap, and
    /// stages larger than one storage binding.
    pub fn new(
        net: &Network,
        images: u32,
        width: u32,
        height: u32,
        taps: &[Tap],
        backward: bool,
    ) -> Result<Self> {
        let ctx = &net.ctx;
        let deepest = taps
            .iter()
            .copied()
            .max_by_key(|t| t.stages())
            .ok_or_else(|| Error::InvalidInput("no VGG tap requested".into()))?;
        let min = 1u32 << deepest.pools();
        if images == 0 || width < min || height < min {
            return Err(Error::InvalidInput(format!(
                "{images} image(s) of {width}x{height}: tap {deepest} needs at least one image of \
                 {min}x{min} pixels ({} 2x2 pools before it)",
                deepest.pools()
            )));
        }
        let stages = deepest.stages();
        let mut shapes = Vec::with_capacity(stages);
        let mut cur = Shape {
            images,
            channels: 3,
            width,
            height,
        };
        for stage in &STAGES[..stages] {
            cur = match *stage {
                Stage::Conv(c) => Shape {
                    channels: net.convs[c].cout,
                    ..cur
                },
                Stage::Pool => ops::pooled(cur)?,
            };
            shapes.push(cur);
        }
        let max = ctx.info().max_storage_buffer_range;
        if let Some(big) = shapes.iter().find(|s| s.bytes() > max) {
            return Err(Error::InvalidInput(format!(
                "VGG activations of {big:?} take {} MiB, more than one storage binding ({} MiB): \
                 use fewer images per batch or a smaller size",
                big.bytes() >> 20,
                max >> 20
            )));
        }
        // Each convolution's kernel at this size, its weights packed for it, and scratch for
        // the largest Winograd convolution these activations run, either way; measured (where
        // the context measures) before the activations take their memory.
        let mut scratch = (0, 0);
        let mut kernels = vec![[ConvKernel::Direct; 2]; stages];
        for (s, stage) in STAGES[..stages].iter().enumerate() {
            if let Stage::Conv(c) = *stage {
                for (dir, back) in [false, true].into_iter().enumerate() {
                    if back && !backward {
                        continue;
                    }
                    let (cin, cout) = net.convs[c].channels(back);
                    let input = Shape {
                        channels: cin,
                        ..shapes[s]
                    };
                    let kernel = net.conv_kernel(c, back, input)?;
                    net.pack(c, back, kernel)?;
                    if let ConvKernel::Winograd(t) = kernel {
                        let (a, b) = ops::winograd_scratch_bytes(input, cout, t);
                        scratch = (scratch.0.max(a), scratch.1.max(b));
                    }
                    kernels[s][dir] = kernel;
                }
            }
        }
        let buf =
            |name: &str, bytes: u64| Buffer::new(ctx, name, BufferDesc::storage(bytes.max(4)));
        let rgb_bytes = images as u64 * width as u64 * height as u64 * 12;
        let outputs = shapes
            .iter()
            .map(|s| buf("vgg activation", s.bytes()))
            .collect::<Result<Vec<_>>>()?;
        let grads = if backward {
            shapes
                .iter()
                .map(|s| buf("vgg gradient", s.bytes()))
                .collect::<Result<Vec<_>>>()?
        } else {
            Vec::new()
        };
        let grad_bytes = if backward { rgb_bytes } else { 4 };
        let winograd = if scratch.0 > 0 {
            Some((
                buf("vgg winograd tiles", scratch.0)?,
                buf("vgg winograd products", scratch.1)?,
            ))
        } else {
            None
        };
        Ok(Activations {
            images,
            width,
            height,
            rgb: buf("vgg rgb", rgb_bytes)?,
            input: buf("vgg input", rgb_bytes)?,
            outputs,
            shapes,
            grads,
            grad_input: buf("vgg input gradient", grad_bytes)?,
            grad_rgb: buf("vgg rgb gradient", grad_bytes)?,
            backward,
            winograd,
            kernels,
        })
    }

    /// The kernel that runs conv `conv`'s forward (or, with `backward`, input-gradient) pass
    /// in these activations; `None` where they do not run that pass.
    pub fn conv_kernel(&self, conv: usize, backward: bool) -> Option<ConvKernel> {
        if backward && !self.backward {
            return None;
        }
        let s = STAGES[..self.outputs.len()]
            .iter()
            .position(|s| *s == Stage::Conv(conv))?;
        Some(self.kernels[s][backward as usize])
    }

    fn stage_input(&self, s: usize) -> (&Buffer, Shape) {
        if s == 0 {
            (
                &self.input,
                Shape {
                    images: self.images,
                    channels: 3,
                    width: self.width,
                    height: self.height,
                },
            )
        } else {
            (&self.outputs[s - 1], self.shapes[s - 1])
        }
    }

    /// The interleaved RGB (0-1) input, `[images][height][width][3]`.
    pub fn rgb(&self) -> &Buffer {
        &self.rgb
    }

    /// dL/dRGB after [`Network::backward`], laid out as [`Activations::rgb`].
    pub fn grad_rgb(&self) -> &Buffer {
        &self.grad_rgb
    }

    /// The stage whose output `tap` is (`None` for the input), if these activations keep it.
    fn check_tap(&self, tap: Tap) -> Result<Option<usize>> {
        if tap.stages() > self.outputs.len() {
            return Err(Error::InvalidInput(format!(
                "tap {tap} is deeper than these activations keep"
            )));
        }
        Ok(tap.stage())
    }

    /// A tap's features, planar `[images][C][H][W]`.
    pub fn tap(&self, tap: Tap) -> Result<&Buffer> {
        Ok(match self.check_tap(tap)? {
            Some(s) => &self.outputs[s],
            None => &self.input,
        })
    }

    /// The gradient buffer of a tap, which a loss writes before [`Network::backward`].
    pub fn grad(&self, tap: Tap) -> Result<&Buffer> {
        let s = self.check_tap(tap)?;
        if !self.backward {
            return Err(Error::InvalidInput(
                "these activations were made without gradients".into(),
            ));
        }
        Ok(s.map_or(&self.grad_input, |s| &self.grads[s]))
    }

    /// Shape of a tap's features in these activations (3 channels at full size for the input).
    pub fn shape(&self, tap: Tap) -> Result<Shape> {
        Ok(match self.check_tap(tap)? {
            Some(s) => self.shapes[s],
            None => self.stage_input(0).1,
        })
    }
}
