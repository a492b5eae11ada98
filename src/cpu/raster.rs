//! Plain-Rust reference of the G-buffer pipeline (`glsl/raster/gbuffer.{vert,frag}` and the
//! fixed-function rasteriser around them), one sample per pixel.
//!
//! It follows the Vulkan rules the GPU applies: vertices snapped to 1/256 pixel (the 8 sub-pixel
//! bits lavapipe and most GPUs use) for coverage while attributes are interpolated from the
//! exact positions (as lavapipe does), samples at pixel centres, the top-left fill rule,
//! perspective-correct UVs, depth interpolated linearly in screen space, a less-than depth test
//! in draw order, and the first vertex's semantic class (the provoking vertex). Triangles with
//! a vertex at or behind the eye plane (w ≤ 0) are skipped instead of clipped, so compare only
//! scenes in front of the camera; fragments outside depth [0, 1] are dropped as clipping would.

use glam::{DVec2, Mat4, Vec4};

use crate::render::gbuffer::{GBuffer, BACKGROUND};
use crate::scene::Chunk;

const SUBPIXEL: f64 = 256.0;

/// Rasterises `chunks` in order with `view_proj` into a `width` × `height` G-buffer.
pub fn raster(chunks: &[Chunk], view_proj: Mat4, width: u32, height: u32) -> GBuffer {
    let n = (width * height) as usize;
    let mut g = GBuffer {
        width,
        height,
        samples: 1,
        uv: vec![[0.0; 2]; n],
        region: vec![BACKGROUND; n],
        triangle: vec![BACKGROUND; n],
        semantic: vec![0; n],
        depth: vec![1.0; n],
    };
    for chunk in chunks {
        for (t, tri) in chunk.indices.chunks_exact(3).enumerate() {
            let v: [_; 3] = std::array::from_fn(|k| chunk.vertices[tri[k] as usize]);
            let clip: [Vec4; 3] = v.map(|v| view_proj * glam::Vec3::from(v.position).extend(1.0));
            if clip.iter().any(|c| c.w <= 0.0) {
                continue;
            }
            // Viewport transform, then the snap to the sub-pixel grid.
            let exact = clip.map(|c| {
                DVec2::new(
                    (c.x / c.w + 1.0) as f64 * 0.5 * width as f64,
                    (c.y / c.w + 1.0) as f64 * 0.5 * height as f64,
                )
            });
            let screen = exact.map(|p| (p * SUBPIXEL).round() / SUBPIXEL);
            let z = clip.map(|c| (c.z / c.w) as f64);
            let inv_w = clip.map(|c| 1.0 / c.w as f64);
            let edge = |a: DVec2, b: DVec2, p: DVec2| {
                (b.x - a.x) * (p.y - a.y) - (b.y - a.y) * (p.x - a.x)
            };
            let mut order = [0usize, 1, 2];
            let area = edge(screen[0], screen[1], screen[2]);
            if area == 0.0 {
                continue;
            }
            // Make the winding positive so that one fill rule serves both facings.
            if area < 0.0 {
                order.swap(1, 2);
            }
            let p = order.map(|i| screen[i]);
            let q = order.map(|i| exact[i]);
            let exact_area = edge(q[0], q[1], q[2]);
            if exact_area == 0.0 {
                continue;
            }
            // In y-down framebuffer coordinates with positive winding, an edge a → b is a left
            // edge when it goes up (dy < 0) and a top edge when it is horizontal going right.
            let top_left = |a: DVec2, b: DVec2| {
                let d = b - a;
                d.y < 0.0 || (d.y == 0.0 && d.x > 0.0)
            };
            let edges = [(1, 2), (2, 0), (0, 1)].map(|(a, b)| (p[a], p[b], top_left(p[a], p[b])));
            let lo = p[0].min(p[1]).min(p[2]);
            let hi = p[0].max(p[1]).max(p[2]);
            let x0 = (lo.x - 0.5).ceil().max(0.0) as u32;
            let y0 = (lo.y - 0.5).ceil().max(0.0) as u32;
            let x1 = ((hi.x - 0.5).floor() as i64).min(width as i64 - 1);
            let y1 = ((hi.y - 0.5).floor() as i64).min(height as i64 - 1);
            for y in y0 as i64..=y1 {
                for x in x0 as i64..=x1 {
                    let c = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
                    let inside = edges.iter().all(|(a, e, tl)| {
                        let w = edge(*a, *e, c);
                        w > 0.0 || (w == 0.0 && *tl)
                    });
                    if !inside {
                        continue;
                    }
                    // Coverage uses the snapped vertices, interpolation the exact ones.
                    let b = [(1, 2), (2, 0), (0, 1)].map(|(a, e)| edge(q[a], q[e], c) / exact_area);
                    // b[k] weighs the vertex opposite edge k, which is order[k].
                    let bw =
                        |f: &dyn Fn(usize) -> f64| (0..3).map(|k| b[k] * f(order[k])).sum::<f64>();
                    let depth = bw(&|i| z[i]);
                    let px = (y as u32 * width + x as u32) as usize;
                    if !(0.0..=1.0).contains(&depth) || depth as f32 >= g.depth[px] {
                        continue;
                    }
                    let norm = bw(&|i| inv_w[i]);
                    let u = bw(&|i| v[i].uv[0] as f64 * inv_w[i]) / norm;
                    let vv = bw(&|i| v[i].uv[1] as f64 * inv_w[i]) / norm;
                    g.depth[px] = depth as f32;
                    g.uv[px] = [u as f32, vv as f32];
                    g.region[px] = chunk.region;
                    g.triangle[px] = chunk.triangle_base + t as u32;
                    g.semantic[px] = v[0].semantic as u8;
                }
            }
        }
    }
    g
}
