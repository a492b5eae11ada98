//! CLIP's preprocessing on the GPU, differentiable: a view (interleaved RGB 0-1, sRGB-encoded,
//! as `loss::PerceptualLoss` is given it) of any size to CLIP's planar `[3][size][size]` input.
//!
//! OpenAI's `clip._transform` resizes the short side to `size` with PIL's bicubic, centre-crops
//! `size`², and normalises by CLIP's mean and deviation. Here the resize is PIL's own resample
//! (`ImagingResample`: the cubic with a = -0.5, its support widened by the reduction factor when
//! shrinking, so it antialiases, each output's taps renormalised to sum to one, the window cut at
//! the edges), but in f32 without PIL's rounding to 8 bits between its two passes. The resize is
//! linear, so the crop folds into its taps and the whole map is one separable sum per output,
//! `clip_preprocess.comp`; its backward is the same kernel over the transposed taps, the adjoint.
//! A [`Window`] of the view (the text loss's random crops) folds into the taps the same way: the
//! transform runs on the window as if it were the image, reading the view in place.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernels::{self, clip_preprocess};
use crate::gpu::{Binding, Buffer, Context, Pipeline, Recorder, Spec};
use crate::vgg::ops::{elementwise, need};

/// A rectangle of a view, in pixels from its top-left corner.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// Left edge, in pixels from the view's left.
    pub x: usize,
    /// Top edge, in pixels from the view's top.
    pub y: usize,
    /// Width in pixels; at least 1, and `x + width` within the view.
    pub width: usize,
    /// Height in pixels; at least 1, and `y + height` within the view.
    pub height: usize,
}

impl Window {
    /// The whole of a `width`×`height` view.
    pub fn whole(width: usize, height: usize) -> Self {
        Window {
            x: 0,
            y: 0,
            width,
            height,
        }
    }
}

/// CLIP's per-channel mean and deviation of its training images (RGB, 0-1), from OpenAI's
/// `clip/clip.py` (`_transform`'s `Normalize`), github.com/openai/CLIP; f64 to keep its digits.
pub const CLIP_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
/// CLIP's per-channel standard deviation, RGB, 0-1, from the same `Normalize`.
pub const CLIP_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];

/// PIL's bicubic (`Resample.c`, `bicubic_filter`, a = -0.5), support 2.
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// One axis of a separable linear map: output row `o` sums `weight[t] · src[index[t]]` over
/// `t` in `offsets[o]..offsets[o + 1]`.
#[derive(Clone, Debug, PartialEq)]
pub struct AxisTaps {
    /// Where each output's taps start in `index` and `weight`: one entry per output plus a last
    /// one, the total (compressed-row layout).
    pub offsets: Vec<u32>,
    /// Source position of each tap, in pixels along the source axis (for a window, along the
    /// whole view's).
    pub index: Vec<u32>,
    /// Weight of each tap (from [`AxisTaps::resize_crop`], an output's weights sum to one).
    pub weight: Vec<f32>,
}

impl AxisTaps {
    /// `out` outputs of a `src`-long axis resized to `resized` (PIL's `precompute_coeffs`, in
    /// f64) and cropped from `start`. Zero weights are left out.
    pub fn resize_crop(src: usize, resized: usize, start: usize, out: usize) -> Self {
        let scale = src as f64 / resized as f64;
        let filter_scale = scale.max(1.0);
        let support = 2.0 * filter_scale;
        let mut taps = AxisTaps {
            offsets: vec![0],
            index: Vec::new(),
            weight: Vec::new(),
        };
        for o in start..start + out {
            let centre = (o as f64 + 0.5) * scale;
            // C's truncating casts, as PIL's.
            let lo = ((centre - support + 0.5) as i64).max(0) as usize;
            let hi = ((centre + support + 0.5) as i64).min(src as i64) as usize;
            let w: Vec<f64> = (lo..hi)
                .map(|i| bicubic((i as f64 - centre + 0.5) / filter_scale))
                .collect();
            let sum: f64 = w.iter().sum();
            for (i, w) in (lo..hi).zip(w) {
                let w = if sum != 0.0 { w / sum } else { w };
                if w != 0.0 {
                    taps.index.push(i as u32);
                    taps.weight.push(w as f32);
                }
            }
            taps.offsets.push(taps.index.len() as u32);
        }
        taps
    }

    /// The same taps reading from `origin` on: a window's axis within the view's.
    fn shifted(mut self, origin: usize) -> Self {
        self.index.iter_mut().for_each(|i| *i += origin as u32);
        self
    }

    /// The adjoint's taps: for each of `src` source positions, the outputs it feeds.
    pub fn transpose(&self, src: usize) -> Self {
        let mut rows: Vec<Vec<(u32, f32)>> = vec![Vec::new(); src];
        for o in 0..self.offsets.len() - 1 {
            for t in self.offsets[o] as usize..self.offsets[o + 1] as usize {
                rows[self.index[t] as usize].push((o as u32, self.weight[t]));
            }
        }
        let mut taps = AxisTaps {
            offsets: vec![0],
            index: Vec::new(),
            weight: Vec::new(),
        };
        for row in rows {
            for (o, w) in row {
                taps.index.push(o);
                taps.weight.push(w);
            }
            taps.offsets.push(taps.index.len() as u32);
        }
        taps
    }
}

/// torchvision's `Resize(size)` on a `width`×`height` image: the short side to `size`, the long
/// one to `size · long / short`, truncated.
pub fn resized(width: usize, height: usize, size: usize) -> (usize, usize) {
    if width <= height {
        (size, size * height / width)
    } else {
        (size * width / height, size)
    }
}

/// torchvision's `CenterCrop`: the crop's first index, `round((len - size) / 2)` with Python's
/// round half to even.
pub fn crop_start(len: usize, size: usize) -> usize {
    let d = len - size;
    let half = d / 2;
    if d.is_multiple_of(2) || half.is_multiple_of(2) {
        half
    } else {
        half + 1
    }
}

/// Both axes' taps packed as the kernel binds them: `rows` holds the y rows' offsets, then
/// from `x_rows` the x rows'; `index` and `weight` the y taps, then the x taps.
#[derive(Clone, Debug)]
pub struct Taps {
    /// The y axis's row offsets (one per output row, plus the end), then from `x_rows` on the x
    /// axis's, those shifted past the y taps so that they index the same arrays.
    pub rows: Vec<u32>,
    /// Source position of each tap: the y taps, then the x taps.
    pub index: Vec<u32>,
    /// Weight of each tap, in the same order as `index`.
    pub weight: Vec<f32>,
    /// Index in `rows` where the x axis's offsets begin.
    pub x_rows: u32,
}

impl Taps {
    fn pack(y: &AxisTaps, x: &AxisTaps) -> Self {
        let base = y.index.len() as u32;
        let mut rows = y.offsets.clone();
        let x_rows = rows.len() as u32;
        rows.extend(x.offsets.iter().map(|o| o + base));
        Taps {
            rows,
            index: [&y.index[..], &x.index[..]].concat(),
            weight: [&y.weight[..], &x.weight[..]].concat(),
            x_rows,
        }
    }
}

/// The geometry of one view's preprocessing: its taps both ways and the kernel's push blocks.
#[derive(Clone, Debug)]
pub struct PreprocessPlan {
    /// View width in pixels.
    pub width: usize,
    /// View height in pixels.
    pub height: usize,
    /// Side of CLIP's square input in pixels (the model's `image_size`, 224 for ViT-B/32).
    pub size: usize,
    /// Taps from the view (or its window) to the input.
    pub forward: Taps,
    /// The adjoint's taps, from the input's gradient back to the whole view's.
    pub backward: Taps,
}

impl PreprocessPlan {
    /// Errors unless a `width`×`height` view and a `size`² input are both non-empty.
    pub fn new(width: usize, height: usize, size: usize) -> Result<Self> {
        PreprocessPlan::window(width, height, Window::whole(width, height), size)
    }

    /// CLIP's transform of `window` of a `width`×`height` view, as if the window were the
    /// image; its adjoint spreads the gradient over the whole view (zero outside the window).
    /// Errors unless the window is non-empty and inside the view.
    pub fn window(width: usize, height: usize, window: Window, size: usize) -> Result<Self> {
        if width == 0 || height == 0 || size == 0 {
            return Err(Error::InvalidInput(format!(
                "CLIP preprocessing of a {width}×{height} view to {size}²: every side must be \
                 at least 1"
            )));
        }
        let Window {
            x: x0,
            y: y0,
            width: ww,
            height: wh,
        } = window;
        if ww == 0 || wh == 0 || x0 + ww > width || y0 + wh > height {
            return Err(Error::InvalidInput(format!(
                "CLIP preprocessing window {ww}×{wh} at ({x0}, {y0}): it must be non-empty and \
                 inside the {width}×{height} view"
            )));
        }
        let (rw, rh) = resized(ww, wh, size);
        let y = AxisTaps::resize_crop(wh, rh, crop_start(rh, size), size).shifted(y0);
        let x = AxisTaps::resize_crop(ww, rw, crop_start(rw, size), size).shifted(x0);
        Ok(PreprocessPlan {
            width,
            height,
            size,
            forward: Taps::pack(&y, &x),
            backward: Taps::pack(&y.transpose(height), &x.transpose(width)),
        })
    }

    /// The push block of the forward (view to input) or the backward (input's gradient to the
    /// view's).
    pub fn push(&self, backward: bool) -> clip_preprocess::Push {
        let (src, dst) = if backward {
            ((self.size, self.size), (self.width, self.height))
        } else {
            ((self.width, self.height), (self.size, self.size))
        };
        let taps = if backward {
            &self.backward
        } else {
            &self.forward
        };
        clip_preprocess::Push {
            src_width: src.0 as u32,
            src_height: src.1 as u32,
            dst_width: dst.0 as u32,
            dst_height: dst.1 as u32,
            x_rows: taps.x_rows,
            mean0: CLIP_MEAN[0] as f32,
            mean1: CLIP_MEAN[1] as f32,
            mean2: CLIP_MEAN[2] as f32,
            inv_std0: (1.0 / CLIP_STD[0]) as f32,
            inv_std1: (1.0 / CLIP_STD[1]) as f32,
            inv_std2: (1.0 / CLIP_STD[2]) as f32,
        }
    }
}

/// One direction's taps on the GPU.
struct TapBuffers {
    rows: Buffer,
    index: Buffer,
    weight: Buffer,
}

impl TapBuffers {
    fn upload(ctx: &Arc<Context>, what: &str, t: &Taps) -> Result<Self> {
        Ok(TapBuffers {
            rows: ctx.buffer_from(&format!("{what} rows"), &t.rows)?,
            index: ctx.buffer_from(&format!("{what} tap index"), &t.index)?,
            weight: ctx.buffer_from(&format!("{what} tap weight"), &t.weight)?,
        })
    }

    /// Writes `t` over these buffers, making one anew only where `t` outgrows it: a crop's
    /// taps change every step, and their buffers are made once.
    fn rewrite(&mut self, ctx: &Arc<Context>, what: &str, t: &Taps) -> Result<()> {
        fn put<T: bytemuck::NoUninit>(
            ctx: &Arc<Context>,
            buffer: &mut Buffer,
            name: String,
            data: &[T],
        ) -> Result<()> {
            if std::mem::size_of_val(data) as u64 > buffer.size() {
                *buffer = ctx.buffer_from(&name, data)?;
                Ok(())
            } else {
                ctx.upload(buffer, 0, data)
            }
        }
        put(ctx, &mut self.rows, format!("{what} rows"), &t.rows)?;
        put(ctx, &mut self.index, format!("{what} tap index"), &t.index)?;
        put(
            ctx,
            &mut self.weight,
            format!("{what} tap weight"),
            &t.weight,
        )
    }
}

/// CLIP's preprocessing of `width`×`height` views, its taps uploaded once.
pub struct Preprocess {
    plan: PreprocessPlan,
    /// The forward and the backward kernel, shared by the windows made from this one.
    kernels: Arc<[Pipeline; 2]>,
    forward_taps: TapBuffers,
    backward_taps: TapBuffers,
}

impl Preprocess {
    /// Builds the forward and backward kernels and uploads the taps of the whole
    /// `width`×`height` view to a `size`² input.
    pub fn new(ctx: &Arc<Context>, width: usize, height: usize, size: usize) -> Result<Self> {
        let pipeline = |backward| {
            Pipeline::compute(
                ctx,
                &kernels::CLIP_PREPROCESS,
                &[Spec::bool("BACKWARD", backward)],
            )
        };
        let kernels = Arc::new([pipeline(false)?, pipeline(true)?]);
        Preprocess::with_plan(ctx, PreprocessPlan::new(width, height, size)?, kernels)
    }

    /// The preprocessing of `window` of the same view, on the same kernels: only its taps are
    /// built and uploaded.
    pub fn window(&self, ctx: &Arc<Context>, window: Window) -> Result<Preprocess> {
        Preprocess::with_plan(ctx, self.plan_window(window)?, self.kernels.clone())
    }

    /// The geometry of `window` of this view (errors unless it is non-empty and inside it).
    pub fn plan_window(&self, window: Window) -> Result<PreprocessPlan> {
        let p = &self.plan;
        PreprocessPlan::window(p.width, p.height, window, p.size)
    }

    /// Moves these taps to `plan`, another window of the same view ([`Preprocess::plan_window`]),
    /// over the same buffers (made anew only where the new taps outgrow them).
    pub fn set_plan(&mut self, ctx: &Arc<Context>, plan: PreprocessPlan) -> Result<()> {
        let p = &self.plan;
        if (plan.width, plan.height, plan.size) != (p.width, p.height, p.size) {
            return Err(Error::InvalidInput(format!(
                "a CLIP preprocessing of a {}×{} view to {}² cannot take the taps of a {}×{} \
                 view to {}²",
                p.width, p.height, p.size, plan.width, plan.height, plan.size
            )));
        }
        self.forward_taps
            .rewrite(ctx, "clip preprocess", &plan.forward)?;
        self.backward_taps
            .rewrite(ctx, "clip preprocess adjoint", &plan.backward)?;
        self.plan = plan;
        Ok(())
    }

    fn with_plan(
        ctx: &Arc<Context>,
        plan: PreprocessPlan,
        kernels: Arc<[Pipeline; 2]>,
    ) -> Result<Self> {
        Ok(Preprocess {
            kernels,
            forward_taps: TapBuffers::upload(ctx, "clip preprocess", &plan.forward)?,
            backward_taps: TapBuffers::upload(ctx, "clip preprocess adjoint", &plan.backward)?,
            plan,
        })
    }

    /// The geometry these taps were built from.
    pub fn plan(&self) -> &PreprocessPlan {
        &self.plan
    }

    /// Records CLIP's input `[3][size][size]` from `rgb`, the interleaved view.
    pub fn forward(
        &self,
        rec: &mut Recorder<'_>,
        rgb: Binding<'_>,
        input: Binding<'_>,
    ) -> Result<()> {
        self.run(rec, false, rgb, input)
    }

    /// Records the view's gradient (interleaved) from the input's (planar).
    pub fn backward(
        &self,
        rec: &mut Recorder<'_>,
        d_input: Binding<'_>,
        d_rgb: Binding<'_>,
    ) -> Result<()> {
        self.run(rec, true, d_input, d_rgb)
    }

    fn run(
        &self,
        rec: &mut Recorder<'_>,
        backward: bool,
        src: Binding<'_>,
        dst: Binding<'_>,
    ) -> Result<()> {
        let view = 4 * (3 * self.plan.width * self.plan.height) as u64;
        let input = 4 * (3 * self.plan.size * self.plan.size) as u64;
        let (src_bytes, dst_bytes) = if backward {
            (input, view)
        } else {
            (view, input)
        };
        need("clip preprocess source", src, src_bytes)?;
        need("clip preprocess destination", dst, dst_bytes)?;
        let [fwd, bwd] = &*self.kernels;
        let (pipeline, taps) = if backward {
            (bwd, &self.backward_taps)
        } else {
            (fwd, &self.forward_taps)
        };
        let b = clip_preprocess::Bindings {
            src,
            rows: taps.rows.bind(),
            tap_index: taps.index.bind(),
            tap_weight: taps.weight.bind(),
            dst,
        };
        elementwise(
            rec,
            pipeline,
            &b,
            &self.plan.push(backward),
            dst_bytes as usize / 4,
        )
    }
}
