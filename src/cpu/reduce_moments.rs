//! Reference of `glsl/reduce/reduce_moments.comp` and of the multi-pass scheme its host side runs.

use crate::gpu::kernels::reduce_moments::Push;

/// One running (count, mean, M2) triplet, M2 the sum of squared deviations from the mean.
pub type Partial = [f32; 3];

fn push(m: Partial, x: f32) -> Partial {
    let count = m[0] + 1.0;
    let delta = x - m[1];
    let mean = m[1] + delta / count;
    [count, mean, m[2] + delta * (x - mean)]
}

fn combine(a: Partial, b: Partial) -> Partial {
    let count = a[0] + b[0];
    if count == 0.0 {
        return [0.0; 3];
    }
    let delta = b[1] - a[1];
    let f = b[0] / count;
    [
        count,
        a[1] + delta * f,
        a[2] + b[2] + delta * delta * a[0] * f,
    ]
}

/// One dispatch of `reduce_moments.comp` with its push block `pc`: `groups` workgroups of `wg`
/// threads over each of `rows` rows of `pc.n` items. `src` holds floats, or (count, mean, M2)
/// triplets when `input_partials`.
pub fn reduce_moments(
    src: &[f32],
    dst: &mut [Partial],
    pc: &Push,
    rows: usize,
    wg: usize,
    items: usize,
    input_partials: bool,
) {
    let n = pc.n as usize;
    let (src_first, src_row_stride) = (pc.src_first as usize, pc.src_row_stride as usize);
    let (dst_first, dst_row_stride) = (pc.dst_first as usize, pc.dst_row_stride as usize);
    let groups = n.div_ceil(wg * items);
    for row in 0..rows {
        for group in 0..groups {
            let base = group * wg * items;
            let mut part = vec![[0.0f32; 3]; wg];
            for (lid, slot) in part.iter_mut().enumerate() {
                let mut m = [0.0f32; 3];
                for k in 0..items {
                    let i = base + k * wg + lid;
                    if i < n {
                        m = if input_partials {
                            let at = src_first + (row * src_row_stride + i) * 3;
                            combine(m, [src[at], src[at + 1], src[at + 2]])
                        } else {
                            push(m, src[src_first + row * src_row_stride + i])
                        };
                    }
                }
                *slot = m;
            }
            let mut s = wg / 2;
            while s > 0 {
                for lid in 0..s {
                    part[lid] = combine(part[lid], part[lid + s]);
                }
                s /= 2;
            }
            dst[dst_first + row * dst_row_stride + group] = part[0];
        }
    }
}

/// The push block of a pass over packed rows of `n` items into packed rows of `chunks` partials.
fn rows_of(n: usize, chunks: usize) -> Push {
    Push {
        n: n as u32,
        src_first: 0,
        src_row_stride: n as u32,
        dst_first: 0,
        dst_row_stride: chunks as u32,
    }
}

/// Per-row (count, mean, M2) of `data` viewed as `[rows][n]`, by the passes the GPU runs.
pub fn moments(data: &[f32], rows: usize, n: usize, wg: usize, items: usize) -> Vec<Partial> {
    let mut count = n.div_ceil(wg * items);
    let mut cur = vec![[0.0f32; 3]; rows * count];
    reduce_moments(data, &mut cur, &rows_of(n, count), rows, wg, items, false);
    while count > 1 {
        let next_count = count.div_ceil(wg * items);
        let mut next = vec![[0.0f32; 3]; rows * next_count];
        let flat: Vec<f32> = cur.iter().flatten().copied().collect();
        let pc = rows_of(count, next_count);
        reduce_moments(&flat, &mut next, &pc, rows, wg, items, true);
        cur = next;
        count = next_count;
    }
    cur
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_match_f64_two_pass() {
        let n = 5000;
        let data: Vec<f32> = (0..2 * n)
            .map(|i| ((i * 7919) % 1000) as f32 * 0.01 + 1000.0)
            .collect();
        let got = moments(&data, 2, n, 8, 4);
        for (row, g) in got.iter().enumerate() {
            let xs = &data[row * n..(row + 1) * n];
            let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
            let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
            assert_eq!(g[0], n as f32);
            assert!(
                (g[1] as f64 - mean).abs() < 1e-4 * mean,
                "{} vs {mean}",
                g[1]
            );
            let gv = g[2] as f64 / n as f64;
            assert!((gv - var).abs() < 1e-3 * var, "{gv} vs {var}");
        }
    }
}
