//! Triangle meshes handed to renderers, and the small amount of 4×4 matrix math they need.

use serde::Serialize;

/// A column-major 4×4 matrix, as glTF and 3D Tiles store them. f64 because 3D Tiles transforms
/// carry Earth-centred coordinates that f32 cannot hold to the centimetre.
pub type Mat4 = [f64; 16];

pub const IDENTITY: Mat4 = [
    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

/// glTF is Y-up and 3D Tiles is Z-up: the 3D Tiles spec has every glTF tile content rotated by
/// +90° about X before the tile transform.
pub const Y_UP_TO_Z_UP: Mat4 = [
    1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

/// `a * b` (apply `b` first).
pub fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut m = [0.0; 16];
    for c in 0..4 {
        for r in 0..4 {
            m[c * 4 + r] = (0..4).map(|k| a[k * 4 + r] * b[c * 4 + k]).sum();
        }
    }
    m
}

pub fn translation(t: [f64; 3]) -> Mat4 {
    let mut m = IDENTITY;
    m[12] = t[0];
    m[13] = t[1];
    m[14] = t[2];
    m
}

/// Translation × rotation (unit quaternion x, y, z, w) × scale.
pub fn trs(t: [f64; 3], q: [f64; 4], s: [f64; 3]) -> Mat4 {
    let [x, y, z, w] = q;
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y + z * w),
            2.0 * (x * z - y * w),
        ],
        [
            2.0 * (x * y - z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z + x * w),
        ],
        [
            2.0 * (x * z + y * w),
            2.0 * (y * z - x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    let mut m = IDENTITY;
    for (c, col) in r.iter().enumerate() {
        for (row, v) in col.iter().enumerate() {
            m[c * 4 + row] = v * s[c];
        }
    }
    m[12] = t[0];
    m[13] = t[1];
    m[14] = t[2];
    m
}

pub fn transform_point(m: &Mat4, p: [f64; 3]) -> [f64; 3] {
    let mut out = [0.0; 3];
    for (r, o) in out.iter_mut().enumerate() {
        *o = m[r] * p[0] + m[4 + r] * p[1] + m[8 + r] * p[2] + m[12 + r];
    }
    out
}

/// One glTF primitive (or one OBJ material group) as an indexed triangle list.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TriangleMesh {
    /// The mesh's name where the file gives one.
    pub name: Option<String>,
    /// Model → world. For tiles this chains tile transforms, RTC centres and the Y-up → Z-up turn.
    pub transform: Mat4,
    pub positions: Vec<[f32; 3]>,
    pub normals: Option<Vec<[f32; 3]>>,
    /// The base-colour texture coordinates, with `KHR_texture_transform` already applied.
    pub uvs: Option<Vec<[f32; 2]>>,
    /// Three per triangle, whatever the primitive mode was.
    pub indices: Vec<u32>,
    /// Index into the source's materials.
    pub material: Option<usize>,
    /// Index into the source's images for the base-colour texture (see `GltfAsset::decode_image`).
    pub base_color_image: Option<usize>,
}

impl TriangleMesh {
    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }
}

/// Turns a list of vertex indices in primitive `mode` (glTF numbering: 4 triangles, 5 strip,
/// 6 fan) into a triangle list. Strips alternate winding so that every triangle faces the same way.
pub fn triangulate(mode: u32, idx: &[u32]) -> Vec<u32> {
    match mode {
        5 if idx.len() >= 3 => (0..idx.len() - 2)
            .flat_map(|i| {
                if i % 2 == 0 {
                    [idx[i], idx[i + 1], idx[i + 2]]
                } else {
                    [idx[i], idx[i + 2], idx[i + 1]]
                }
            })
            .collect(),
        6 if idx.len() >= 3 => (1..idx.len() - 1)
            .flat_map(|i| [idx[i], idx[i + 1], idx[0]])
            .collect(),
        4 => idx[..idx.len() - idx.len() % 3].to_vec(),
        _ => Vec::new(),
    }
}

/// How many triangles `count` vertices make in `mode`, without reading them.
pub fn triangles_in(mode: u32, count: u64) -> u64 {
    match mode {
        4 => count / 3,
        5 | 6 => count.saturating_sub(2),
        _ => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_and_fans_keep_winding() {
        assert_eq!(triangulate(5, &[0, 1, 2, 3]), vec![0, 1, 2, 1, 3, 2]);
        assert_eq!(triangulate(6, &[0, 1, 2, 3]), vec![1, 2, 0, 2, 3, 0]);
        assert_eq!(triangulate(4, &[0, 1, 2, 3]), vec![0, 1, 2]);
        assert!(triangulate(1, &[0, 1, 2]).is_empty());
        assert!(triangulate(5, &[0, 1]).is_empty());
    }

    #[test]
    fn trs_matches_parts() {
        let half = std::f64::consts::FRAC_1_SQRT_2;
        // 90° about X turns +Y into +Z, exactly what Y_UP_TO_Z_UP does.
        let m = trs([0.0; 3], [half, 0.0, 0.0, half], [1.0; 3]);
        for (a, b) in m.iter().zip(Y_UP_TO_Z_UP.iter()) {
            assert!((a - b).abs() < 1e-12);
        }
        let p = transform_point(&mul(&translation([1.0, 2.0, 3.0]), &m), [0.0, 1.0, 0.0]);
        assert!(
            (p[0] - 1.0).abs() < 1e-12 && (p[1] - 2.0).abs() < 1e-12 && (p[2] - 4.0).abs() < 1e-12
        );
    }
}
