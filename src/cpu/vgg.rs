//! References of the VGG kernels in `glsl/vgg/`, planar NCHW f32, and of the whole forward and
//! input-gradient chain the network runs (`vgg::net`).

use crate::vgg::net::{Stage, STAGES};
use crate::vgg::weights::{ChannelAffine, Conv3x3};

/// The shape of a 3×3 convolution: `images` planar NCHW images of `cin` channels in, `cout`
/// out, `width`×`height` both.
#[derive(Clone, Copy, Debug)]
pub struct ConvShape {
    /// Number of images in the batch.
    pub images: usize,
    /// Input channels per image.
    pub cin: usize,
    /// Output channels per image.
    pub cout: usize,
    /// Width in pixels, the same in and out.
    pub width: usize,
    /// Height in pixels, the same in and out.
    pub height: usize,
}

/// What the forward convolution does with its sums, as the kernel's push flags say.
#[derive(Clone, Copy, Debug)]
pub struct ConvOut {
    /// Clamp the sums (bias included) at 0.
    pub relu: bool,
    /// Add into `dst` rather than overwrite it.
    pub accumulate: bool,
}

/// `conv3x3.comp` forward: zero padding 1, `weight` `[cout][cin][3][3]`, optional bias and ReLU.
pub fn conv3x3(
    src: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    dst: &mut [f32],
    shape: ConvShape,
    out: ConvOut,
) {
    let ConvShape {
        images,
        cin,
        cout,
        width,
        height,
    } = shape;
    let ConvOut { relu, accumulate } = out;
    let plane = width * height;
    for img in 0..images {
        for co in 0..cout {
            for y in 0..height {
                for x in 0..width {
                    let mut acc = 0.0f32;
                    for ci in 0..cin {
                        let chan = &src[(img * cin + ci) * plane..][..plane];
                        for ky in 0..3 {
                            let yy = y as isize + ky as isize - 1;
                            if yy < 0 || yy >= height as isize {
                                continue;
                            }
                            for kx in 0..3 {
                                let xx = x as isize + kx as isize - 1;
                                if xx < 0 || xx >= width as isize {
                                    continue;
                                }
                                acc += chan[yy as usize * width + xx as usize]
                                    * weight[((co * cin + ci) * 3 + ky) * 3 + kx];
                            }
                        }
                    }
                    let mut v = acc + bias.map_or(0.0, |b| b[co]);
                    if relu {
                        v = v.max(0.0);
                    }
                    let o = ((img * cout + co) * height + y) * width + x;
                    dst[o] = if accumulate { dst[o] + v } else { v };
                }
            }
        }
    }
}

/// dL/dx of a (linear) 3×3 convolution from dL/dy, written as the scatter of the forward sum (not
/// as the flipped-weight convolution the GPU runs), so that the test compares two derivations.
pub fn conv3x3_input_grad(grad_out: &[f32], weight: &[f32], grad_in: &mut [f32], shape: ConvShape) {
    let ConvShape {
        images,
        cin,
        cout,
        width,
        height,
    } = shape;
    let plane = width * height;
    grad_in.fill(0.0);
    for img in 0..images {
        for co in 0..cout {
            for y in 0..height {
                for x in 0..width {
                    let g = grad_out[((img * cout + co) * height + y) * width + x];
                    for ci in 0..cin {
                        for ky in 0..3 {
                            let yy = y as isize + ky as isize - 1;
                            if yy < 0 || yy >= height as isize {
                                continue;
                            }
                            for kx in 0..3 {
                                let xx = x as isize + kx as isize - 1;
                                if xx < 0 || xx >= width as isize {
                                    continue;
                                }
                                grad_in[(img * cin + ci) * plane
                                    + yy as usize * width
                                    + xx as usize] +=
                                    g * weight[((co * cin + ci) * 3 + ky) * 3 + kx];
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The shape of one image's convolution.
fn one(cin: usize, cout: usize, width: usize, height: usize) -> ConvShape {
    ConvShape {
        images: 1,
        cin,
        cout,
        width,
        height,
    }
}

/// The network's convolutions: ReLU, written over `dst`.
const RELU: ConvOut = ConvOut {
    relu: true,
    accumulate: false,
};

/// `maxpool2x2_fwd.comp`: floor(h/2) × floor(w/2) outputs per plane.
pub fn maxpool2x2_fwd(src: &[f32], dst: &mut [f32], planes: usize, width: usize, height: usize) {
    let (ow, oh) = (width / 2, height / 2);
    for plane in 0..planes {
        for y in 0..oh {
            for x in 0..ow {
                let at = (plane * height + 2 * y) * width + 2 * x;
                dst[(plane * oh + y) * ow + x] = src[at]
                    .max(src[at + 1])
                    .max(src[at + width].max(src[at + width + 1]));
            }
        }
    }
}

/// `maxpool2x2_bwd.comp`: the gradient goes to the first maximum in scan order.
pub fn maxpool2x2_bwd(
    src: &[f32],
    grad_out: &[f32],
    grad_in: &mut [f32],
    planes: usize,
    width: usize,
    height: usize,
    accumulate: bool,
) {
    let (ow, oh) = (width / 2, height / 2);
    if !accumulate {
        grad_in.fill(0.0);
    }
    for plane in 0..planes {
        for y in 0..oh {
            for x in 0..ow {
                let at = (plane * height + 2 * y) * width + 2 * x;
                let mut best = at;
                for cand in [at + 1, at + width, at + width + 1] {
                    if src[cand] > src[best] {
                        best = cand;
                    }
                }
                grad_in[best] += grad_out[(plane * oh + y) * ow + x];
            }
        }
    }
}

/// `relu_bwd.comp`.
pub fn relu_bwd(act: &[f32], grad: &mut [f32]) {
    for (g, &a) in grad.iter_mut().zip(act) {
        if a <= 0.0 {
            *g = 0.0;
        }
    }
}

/// `vgg_preprocess_fwd.comp`: interleaved RGB `[images][pixels][3]` to planar
/// `[images][3][pixels]`.
pub fn vgg_preprocess_fwd(
    rgb: &[f32],
    dst: &mut [f32],
    pixels: usize,
    images: usize,
    a: &ChannelAffine,
) {
    for img in 0..images {
        for p in 0..pixels {
            let i = img * pixels + p;
            for c in 0..3 {
                dst[(img * 3 + c) * pixels + p] =
                    rgb[i * 3 + a.source[c]] * a.scale[c] + a.offset[c];
            }
        }
    }
}

/// `vgg_preprocess_bwd.comp`.
pub fn vgg_preprocess_bwd(
    grad: &[f32],
    grad_rgb: &mut [f32],
    pixels: usize,
    images: usize,
    a: &ChannelAffine,
) {
    for img in 0..images {
        for p in 0..pixels {
            let i = img * pixels + p;
            for c in 0..3 {
                grad_rgb[i * 3 + a.source[c]] = grad[(img * 3 + c) * pixels + p] * a.scale[c];
            }
        }
    }
}

/// The outputs of every stage of the network on one image, as `vgg::net::Network` keeps them:
/// `outputs[s]` is stage `s`'s output with its (channels, width, height).
pub struct Trace {
    /// Preprocessed network input (ImageNet-normalised BGR or RGB, as the weights want), planar
    /// `[3][height][width]`.
    pub input: Vec<f32>,
    /// Each stage's output, planar `[channels][height][width]`, with (channels, width, height).
    pub outputs: Vec<(Vec<f32>, usize, usize, usize)>,
}

/// Runs the first `stages` stages of VGG-19 on one interleaved RGB image.
pub fn forward(
    convs: &[Conv3x3],
    affine: &ChannelAffine,
    rgb: &[f32],
    width: usize,
    height: usize,
    stages: usize,
) -> Trace {
    let mut input = vec![0.0; width * height * 3];
    vgg_preprocess_fwd(rgb, &mut input, width * height, 1, affine);
    let mut outputs: Vec<(Vec<f32>, usize, usize, usize)> = Vec::new();
    for stage in &STAGES[..stages] {
        let (src, c, w, h) = match outputs.last() {
            Some((v, c, w, h)) => (v.as_slice(), *c, *w, *h),
            None => (input.as_slice(), 3, width, height),
        };
        let out = match *stage {
            Stage::Conv(k) => {
                let conv = &convs[k];
                let co = conv.spec.out_channels;
                let mut dst = vec![0.0; co * w * h];
                conv3x3(
                    src,
                    &conv.weight,
                    Some(&conv.bias),
                    &mut dst,
                    one(c, co, w, h),
                    RELU,
                );
                (dst, co, w, h)
            }
            Stage::Pool => {
                let mut dst = vec![0.0; c * (w / 2) * (h / 2)];
                maxpool2x2_fwd(src, &mut dst, c, w, h);
                (dst, c, w / 2, h / 2)
            }
        };
        outputs.push(out);
    }
    Trace { input, outputs }
}

/// dL/dRGB from dL/d(stage outputs) (`grads[s]`, empty where a stage has no loss term) and
/// dL/d(network input) (`grad_input`, the input tap's; empty without one), back through the
/// stages `trace` ran, in the order the GPU does.
pub fn backward(
    convs: &[Conv3x3],
    affine: &ChannelAffine,
    trace: &Trace,
    mut grads: Vec<Vec<f32>>,
    mut grad_input: Vec<f32>,
    width: usize,
    height: usize,
) -> Vec<f32> {
    let stages = trace.outputs.len();
    for (g, (out, ..)) in grads.iter_mut().zip(&trace.outputs) {
        if g.is_empty() {
            *g = vec![0.0; out.len()];
        }
    }
    if grad_input.is_empty() {
        grad_input = vec![0.0; width * height * 3];
    }
    for s in (0..stages).rev() {
        let (src, c, w, h) = if s == 0 {
            (trace.input.as_slice(), 3, width, height)
        } else {
            let (v, c, w, h) = &trace.outputs[s - 1];
            (v.as_slice(), *c, *w, *h)
        };
        let mut g = std::mem::take(&mut grads[s]);
        let mut below = vec![0.0; src.len()];
        match STAGES[s] {
            Stage::Conv(k) => {
                relu_bwd(&trace.outputs[s].0, &mut g);
                let co = convs[k].spec.out_channels;
                conv3x3_input_grad(&g, &convs[k].weight, &mut below, one(c, co, w, h));
            }
            Stage::Pool => maxpool2x2_bwd(src, &g, &mut below, c, w, h, false),
        }
        let into = if s == 0 {
            &mut grad_input
        } else {
            &mut grads[s - 1]
        };
        for (a, b) in into.iter_mut().zip(&below) {
            *a += b;
        }
    }
    let mut grad_rgb = vec![0.0; width * height * 3];
    vgg_preprocess_bwd(&grad_input, &mut grad_rgb, width * height, 1, affine);
    grad_rgb
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: u64, n: usize, scale: f32) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
            })
            .collect()
    }

    /// conv → ReLU → pool → conv on a tiny odd-sized image: the reference backward chain against
    /// central differences of the reference forward, in f64 accumulation of the loss.
    #[test]
    fn reference_backward_matches_finite_differences() {
        let (cin, cmid, cout, w, h) = (2usize, 3usize, 2usize, 5usize, 7usize);
        let w1 = lcg(1, cmid * cin * 9, 0.5);
        let b1 = lcg(2, cmid, 0.3);
        let w2 = lcg(3, cout * cmid * 9, 0.5);
        let up = lcg(4, cout * (w / 2) * (h / 2), 1.0);
        let x = lcg(5, cin * w * h, 1.0);
        let run = |x: &[f32]| {
            let mut a = vec![0.0; cmid * w * h];
            conv3x3(x, &w1, Some(&b1), &mut a, one(cin, cmid, w, h), RELU);
            let mut p = vec![0.0; cmid * (w / 2) * (h / 2)];
            maxpool2x2_fwd(&a, &mut p, cmid, w, h);
            let mut o = vec![0.0; up.len()];
            let linear = ConvOut {
                relu: false,
                accumulate: false,
            };
            conv3x3(&p, &w2, None, &mut o, one(cmid, cout, w / 2, h / 2), linear);
            let loss: f64 = o.iter().zip(&up).map(|(&o, &u)| o as f64 * u as f64).sum();
            (loss, a, p)
        };
        let (_, a, p) = run(&x);
        let mut gp = vec![0.0; p.len()];
        conv3x3_input_grad(&up, &w2, &mut gp, one(cmid, cout, w / 2, h / 2));
        let mut ga = vec![0.0; a.len()];
        maxpool2x2_bwd(&a, &gp, &mut ga, cmid, w, h, false);
        relu_bwd(&a, &mut ga);
        let mut gx = vec![0.0; x.len()];
        conv3x3_input_grad(&ga, &w1, &mut gx, one(cin, cmid, w, h));
        let hstep = 1e-3f32;
        for i in 0..x.len() {
            let mut xp = x.clone();
            xp[i] += hstep;
            let mut xm = x.clone();
            xm[i] -= hstep;
            let fd = (run(&xp).0 - run(&xm).0) / (2.0 * hstep as f64);
            assert!(
                (fd - gx[i] as f64).abs() < 2e-3 + 1e-2 * fd.abs(),
                "x[{i}]: finite difference {fd}, analytic {}",
                gx[i]
            );
        }
    }
}
