//! Reference of `glsl/field/field_fwd.comp` and of the shared `hash_grid.glsl` and
//! `field_mlp.glsl`.

use crate::field::{FieldConfig, Layout, Level};

/// Entries and bilinear weights of the 4 vertices around `uv` at level `lv`, the vertices at
/// the level's cell centres.
pub fn grid_corners(lv: &Level, uv: [f32; 2]) -> ([u32; 4], [f32; 4]) {
    debug_assert!(
        lv.cells.iter().all(|&c| c >= 2),
        "a bilinear cell needs 2 vertices a side"
    );
    let res = lv.cells.map(f32::from);
    let pos: [f32; 2] =
        std::array::from_fn(|a| (uv[a].clamp(0.0, 1.0) * res[a] - 0.5).clamp(0.0, res[a] - 1.0));
    let cell: [f32; 2] = std::array::from_fn(|a| pos[a].floor().min(res[a] - 2.0));
    let f = [pos[0] - cell[0], pos[1] - cell[1]];
    let c = [cell[0] as u32, cell[1] as u32];
    let mut entry = [0u32; 4];
    let mut weight = [0f32; 4];
    for k in 0..4u32 {
        let p = [c[0] + (k & 1), c[1] + (k >> 1)];
        let e = if lv.dense != 0 {
            p[1] * lv.cells[0] as u32 + p[0]
        } else {
            (p[0] ^ p[1].wrapping_mul(2654435761)) & (lv.size - 1)
        };
        entry[k as usize] = lv.offset + e;
        let wx = if k & 1 != 0 { f[0] } else { 1.0 - f[0] };
        let wy = if k >> 1 != 0 { f[1] } else { 1.0 - f[1] };
        weight[k as usize] = wx * wy;
    }
    (entry, weight)
}

/// The encoding at `uv` on one region's grid: `levels` is its slice of the levels table.
pub fn encode(cfg: &FieldConfig, levels: &[Level], params: &[f32], uv: [f32; 2]) -> Vec<f32> {
    let feats = cfg.features as usize;
    let mut x = vec![0.0; cfg.input_dim() as usize];
    for (l, lv) in levels.iter().enumerate() {
        let (entry, weight) = grid_corners(lv, uv);
        for f in 0..feats {
            let mut acc = 0.0;
            for k in 0..4 {
                acc += weight[k] * params[entry[k] as usize * feats + f];
            }
            x[l * feats + f] = acc;
        }
    }
    x
}

/// Returns the output logits and fills `h` with the HIDDEN*WIDTH hidden activations.
pub fn mlp_forward(
    cfg: &FieldConfig,
    params: &[f32],
    base: usize,
    x: &[f32],
    h: &mut [f32],
) -> [f32; 3] {
    let w = cfg.width as usize;
    let input = x.len();
    let mut at = base;
    for o in 0..w {
        let mut acc = 0.0;
        for i in 0..input {
            acc += params[at + o * input + i] * x[i];
        }
        h[o] = acc.max(0.0);
    }
    at += w * input;
    for layer in 1..cfg.hidden_layers as usize {
        for o in 0..w {
            let mut acc = 0.0;
            for i in 0..w {
                acc += params[at + o * w + i] * h[(layer - 1) * w + i];
            }
            h[layer * w + o] = acc.max(0.0);
        }
        at += w * w;
    }
    let last = (cfg.hidden_layers as usize - 1) * w;
    let mut z = [0.0f32; 3];
    for i in 0..w {
        for (c, zc) in z.iter_mut().enumerate() {
            *zc += params[at + c * w + i] * h[last + i];
        }
    }
    z
}

/// Logistic sigmoid, `1 / (1 + e^−z)`: maps the MLP's output logits to RGB in (0, 1).
pub fn sigmoid(z: f32) -> f32 {
    1.0 / (1.0 + (-z).exp())
}

/// RGB of each sample, as the kernel computes it.
pub fn field_fwd(
    cfg: &FieldConfig,
    layout: &Layout,
    params: &[f32],
    uv: &[[f32; 2]],
    region: &[u32],
) -> Vec<[f32; 3]> {
    let levels = cfg.grid_levels();
    let per_region = cfg.levels as usize;
    let mut h = vec![0.0; (cfg.hidden_layers * cfg.width) as usize];
    uv.iter()
        .zip(region)
        .map(|(&p, &r)| {
            let r_levels = &levels[r as usize * per_region..][..per_region];
            let x = encode(cfg, r_levels, params, p);
            let base = layout.mlp_offset as usize + r as usize * layout.mlp_stride as usize;
            mlp_forward(cfg, params, base, &x, &mut h).map(sigmoid)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One cell per texel puts the vertices on the texel centres, along both axes of a
    /// non-square texture too: a centre takes one vertex whole, a point between four centres a
    /// quarter of each, and the border clamps to the outer vertices.
    #[test]
    fn the_finest_levels_vertices_are_the_texel_centres() {
        for (w, h) in [(8u32, 8u32), (8, 4), (4, 8)] {
            let lv = Level {
                cells: [w as u16, h as u16],
                offset: 5,
                size: w * h,
                dense: 1,
            };
            let at = |x: u32, y: u32| [(x as f32 + 0.5) / w as f32, (y as f32 + 0.5) / h as f32];
            for (x, y) in [(0, 0), (2, 1), (w - 1, h - 1), (w - 1, 0), (0, h - 1)] {
                let (entry, weight) = grid_corners(&lv, at(x, y));
                let whole: Vec<u32> = (0..4)
                    .filter(|&k| weight[k] == 1.0)
                    .map(|k| entry[k])
                    .collect();
                assert_eq!(
                    whole,
                    [5 + y * w + x],
                    "{w}x{h}, texel ({x}, {y}): {entry:?} {weight:?}"
                );
            }
            let between = [(2.0 / w as f32), (2.0 / h as f32)];
            let (entry, weight) = grid_corners(&lv, between);
            assert_eq!(weight, [0.25; 4], "{w}x{h}");
            assert_eq!(entry.map(|e| e - 5), [w + 1, w + 2, 2 * w + 1, 2 * w + 2]);
            for corner in [[0.0, 0.0], [0.03, 0.01]] {
                let (entry, weight) = grid_corners(&lv, corner);
                assert_eq!((entry[0], weight[0]), (5, 1.0), "{w}x{h} {corner:?}");
            }
        }
    }
}
