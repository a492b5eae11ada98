//! References of the Winograd convolution kernels F(2×2, 3×3) and F(4×4, 3×3)
//! (`glsl/vgg/winograd_*.comp`), with their layouts: a [`Chunk`] of output tiles, and scratch
//! rows `[ξ][channel]` of `chunk.stride` tiles.

pub use crate::vgg::ops::Chunk;

/// A planar batch's size.
#[derive(Clone, Copy, Debug)]
pub struct Planes {
    /// Channels per image.
    pub channels: usize,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
}

/// Bᵀ of F(2×2, 3×3) and of F(4×4, 3×3) (Lavin and Gray), row-major.
const BT2: [f32; 16] = [
    1., 0., -1., 0., 0., 1., 1., 0., 0., -1., 1., 0., 0., 1., 0., -1.,
];
const BT4: [f32; 36] = [
    4., 0., -5., 0., 1., 0., 0., -4., -4., 1., 1., 0., 0., 4., -4., -1., 1., 0., 0., -2., -1., 2.,
    1., 0., 0., 2., -1., -2., 1., 0., 0., 4., 0., -5., 0., 1.,
];
/// Aᵀ of the same, `tile` rows of `tile + 2`.
const AT2: [f32; 8] = [1., 1., 1., 0., 0., 1., -1., -1.];
const AT4: [f32; 24] = [
    1., 1., 1., 1., 1., 0., 0., 1., -1., 2., -2., 0., 0., 1., 1., 4., 4., 0., 0., 1., -1., 8., -8.,
    1.,
];

/// Bᵀ and Aᵀ of F(`tile`×`tile`, 3×3).
fn matrices(tile: usize) -> (&'static [f32], &'static [f32]) {
    match tile {
        2 => (&BT2, &AT2),
        4 => (&BT4, &AT4),
        _ => panic!("F({tile}x{tile}, 3x3) is not a Winograd convolution here (2 or 4)"),
    }
}

/// A chunk's tile `m` and patch side `m + 2`, and `origin(t)`: the image of the chunk's tile
/// `t` and the top-left pixel of its output tile, tiles counted image by image, row by row.
fn tiling(planes: Planes, chunk: Chunk) -> (usize, usize, impl Fn(usize) -> (usize, usize, usize)) {
    let m = chunk.tile as usize;
    let tiles_x = planes.width.div_ceil(m);
    let per_image = tiles_x * planes.height.div_ceil(m);
    let origin = move |t: usize| {
        let n = chunk.first + t;
        let tile = n % per_image;
        (n / per_image, (tile / tiles_x) * m, (tile % tiles_x) * m)
    };
    (m, m + 2, origin)
}

/// `winograd_input.comp`: `tiles[ξ][c][t]` = element ξ of Bᵀ d B, d the zero-padded
/// (m+2)×(m+2) patch (m = `chunk.tile`) whose output tile is `first + t`; zeros from `count` to
/// `stride`.
pub fn winograd_input(src: &[f32], planes: Planes, chunk: Chunk) -> Vec<f32> {
    let Planes {
        channels,
        width,
        height,
    } = planes;
    let (m, p, origin) = tiling(planes, chunk);
    let (bt, _) = matrices(m);
    let mut out = vec![0.0; p * p * channels * chunk.stride];
    for t in 0..chunk.count {
        // The patch starts one pixel above and left of the output tile (the zero padding).
        let (image, y0, x0) = origin(t);
        let (y0, x0) = (y0 as isize - 1, x0 as isize - 1);
        for c in 0..channels {
            let plane = &src[(image * channels + c) * width * height..][..width * height];
            let d = |r: usize, k: usize| {
                let (y, x) = (y0 + r as isize, x0 + k as isize);
                if y < 0 || x < 0 || y >= height as isize || x >= width as isize {
                    0.0
                } else {
                    plane[y as usize * width + x as usize]
                }
            };
            // q = Bᵀ d, then q B.
            let mut q = vec![0.0f32; p * p];
            for i in 0..p {
                for k in 0..p {
                    q[i * p + k] = (0..p).map(|j| bt[i * p + j] * d(j, k)).sum();
                }
            }
            for i in 0..p {
                for k in 0..p {
                    let v = (0..p).map(|j| q[i * p + j] * bt[k * p + j]).sum();
                    out[((i * p + k) * channels + c) * chunk.stride + t] = v;
                }
            }
        }
    }
    out
}

/// `winograd_gemm.comp`: `products[ξ][o][t] = Σ_c weights[ξ][c][o] · tiles[ξ][c][t]` for `xis`
/// frequencies, `out_padded` outputs and `stride` tiles.
pub fn winograd_gemm(
    tiles: &[f32],
    weights: &[f32],
    xis: usize,
    channels: usize,
    out_padded: usize,
    stride: usize,
) -> Vec<f32> {
    let mut out = vec![0.0; xis * out_padded * stride];
    for xi in 0..xis {
        for o in 0..out_padded {
            for t in 0..stride {
                out[(xi * out_padded + o) * stride + t] = (0..channels)
                    .map(|c| {
                        weights[(xi * channels + c) * out_padded + o]
                            * tiles[(xi * channels + c) * stride + t]
                    })
                    .sum();
            }
        }
    }
    out
}

/// `winograd_output.comp`: each tile's Aᵀ M A plus `bias[o]`, ReLU'd when `relu`, stored into
/// (or added to, with `accumulate`) `dst`, planar with `planes.channels` outputs, where the
/// pixels lie inside the image.
pub fn winograd_output(
    products: &[f32],
    bias: &[f32],
    dst: &mut [f32],
    planes: Planes,
    out_padded: usize,
    chunk: Chunk,
    (relu, accumulate): (bool, bool),
) {
    let Planes {
        channels,
        width,
        height,
    } = planes;
    let (m, p, origin) = tiling(planes, chunk);
    let (_, at) = matrices(m);
    for t in 0..chunk.count {
        let (image, y0, x0) = origin(t);
        for o in 0..channels {
            let mm = |xi: usize| products[(xi * out_padded + o) * chunk.stride + t];
            // s = Aᵀ M, then s A.
            let mut s = vec![0.0f32; m * p];
            for i in 0..m {
                for k in 0..p {
                    s[i * p + k] = (0..p).map(|j| at[i * p + j] * mm(j * p + k)).sum();
                }
            }
            for i in 0..m {
                for k in 0..m {
                    let (y, x) = (y0 + i, x0 + k);
                    if y >= height || x >= width {
                        continue;
                    }
                    let mut v = bias[o] + (0..p).map(|j| s[i * p + j] * at[k * p + j]).sum::<f32>();
                    if relu {
                        v = v.max(0.0);
                    }
                    let idx = ((image * channels + o) * height + y) * width + x;
                    dst[idx] = if accumulate { dst[idx] + v } else { v };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::vgg::{conv3x3, conv3x3_input_grad, ConvOut, ConvShape};
    use crate::vgg::ops::{pack_winograd_input_grad, pack_winograd_weights, winograd_xis};

    fn values(seed: u32, n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32)
            .map(|v| v / (1u32 << 24) as f32 * 2.0 - 1.0)
            .collect()
    }

    /// The three references at `tile`, in chunks of `chunk` tiles (rows wider than the chunk).
    #[allow(clippy::too_many_arguments)]
    fn winograd_conv(
        src: &[f32],
        u: &[f32],
        bias: &[f32],
        dst: &mut [f32],
        shape: ConvShape,
        tile: u32,
        chunk: usize,
        out: ConvOut,
    ) {
        let planes = Planes {
            channels: shape.cin,
            width: shape.width,
            height: shape.height,
        };
        let padded = shape.cout.next_multiple_of(8);
        let m = tile as usize;
        let total = shape.images * shape.width.div_ceil(m) * shape.height.div_ceil(m);
        let mut first = 0;
        while first < total {
            let count = chunk.min(total - first);
            let c = Chunk {
                tile,
                first,
                count,
                stride: count.next_multiple_of(8) + 8,
            };
            let tiles = winograd_input(src, planes, c);
            let xis = winograd_xis(tile) as usize;
            let products = winograd_gemm(&tiles, u, xis, shape.cin, padded, c.stride);
            let outs = Planes {
                channels: shape.cout,
                ..planes
            };
            winograd_output(
                &products,
                bias,
                dst,
                outs,
                padded,
                c,
                (out.relu, out.accumulate),
            );
            first += count;
        }
    }

    /// Winograd's algebra, both tiles: the references make the direct convolution, forward and
    /// as the input gradient, on odd sizes, padded outputs and partial last chunks.
    #[test]
    fn winograd_references_make_the_direct_convolution() {
        for tile in [2, 4] {
            for (i, &(images, cin, cout, width, height, chunk)) in [
                (1usize, 4usize, 5usize, 7usize, 5usize, 3usize),
                (2, 8, 9, 1, 1, 1),
                (1, 4, 16, 13, 9, 100),
                (2, 12, 3, 6, 4, 5),
            ]
            .iter()
            .enumerate()
            {
                let shape = ConvShape {
                    images,
                    cin,
                    cout,
                    width,
                    height,
                };
                let seed = 10 * i as u32 + tile;
                let x = values(seed, images * cin * width * height);
                let weight: Vec<f32> = values(seed + 1, cout * cin * 9);
                let bias = values(seed + 2, cout.next_multiple_of(8));
                let prior = values(seed + 3, images * cout * width * height);
                let out = ConvOut {
                    relu: true,
                    accumulate: true,
                };
                let mut want = prior.clone();
                conv3x3(&x, &weight, Some(&bias), &mut want, shape, out);
                let mut got = prior.clone();
                let u = pack_winograd_weights(&weight, cin, cout, tile).unwrap();
                winograd_conv(&x, &u, &bias, &mut got, shape, tile, chunk, out);
                for (j, (g, w)) in got.iter().zip(&want).enumerate() {
                    let what = format!("tile {tile} {shape:?} [{j}]");
                    assert!((g - w).abs() < 1e-4 * (1.0 + w.abs()), "{what}: {g} vs {w}");
                }
                let gy = values(seed + 4, images * cout * width * height);
                let mut want = vec![0.0; x.len()];
                conv3x3_input_grad(&gy, &weight, &mut want, shape);
                let back = ConvShape {
                    cin: cout,
                    cout: cin,
                    ..shape
                };
                let mut got = vec![0.0; x.len()];
                let u = pack_winograd_input_grad(&weight, cin, cout, tile).unwrap();
                let linear = ConvOut {
                    relu: false,
                    accumulate: false,
                };
                let zero = vec![0.0; cin.next_multiple_of(8)];
                winograd_conv(&gy, &u, &zero, &mut got, back, tile, chunk, linear);
                for (j, (g, w)) in got.iter().zip(&want).enumerate() {
                    let what = format!("grad tile {tile} {shape:?} [{j}]");
                    assert!((g - w).abs() < 1e-4 * (1.0 + w.abs()), "{what}: {g} vs {w}");
                }
            }
        }
    }
}
