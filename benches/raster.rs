//! G-buffer throughput on a generated city of boxes (about 1M triangles by default).
//!
//! `cargo bench --bench raster [-- --boxes-side 289 --size 512 --views 8]`. The boxes sit on a
//! grid, 12 triangles each, grouped into chunks of 16 × 16 boxes. The camera orbits the grid at
//! an oblique angle; the first view uploads every chunk it sees, later views reuse the cache
//! and upload only chunks that come into view. Prints `key=value` figures.

use std::time::Instant;

use glam::Vec3;
use stylecity::gpu::Context;
use stylecity::render::{Camera, GBufferRenderer, BACKGROUND};
use stylecity::scene::{Chunk, RasterVertex, RenderScene};

fn arg(name: &str, default: u32) -> u32 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Eight corners and twelve triangles of an axis-aligned box.
fn push_box(min: Vec3, max: Vec3, chunk: &mut Chunk) {
    let base = chunk.vertices.len() as u32;
    for i in 0..8u32 {
        let p = Vec3::new(
            if i & 1 == 0 { min.x } else { max.x },
            if i & 2 == 0 { min.y } else { max.y },
            if i & 4 == 0 { min.z } else { max.z },
        );
        chunk.vertices.push(RasterVertex {
            position: p.to_array(),
            uv: [(i & 1) as f32, ((i >> 1) & 1) as f32],
            semantic: 0,
        });
    }
    const FACES: [[u32; 4]; 6] = [
        [0, 1, 3, 2],
        [4, 6, 7, 5],
        [0, 4, 5, 1],
        [2, 3, 7, 6],
        [0, 2, 6, 4],
        [1, 5, 7, 3],
    ];
    for f in FACES {
        chunk
            .indices
            .extend([f[0], f[1], f[2], f[0], f[2], f[3]].map(|i| base + i));
    }
}

fn main() -> anyhow::Result<()> {
    let side = arg("--boxes-side", 289);
    let size = arg("--size", 512);
    let views = arg("--views", 8).max(1);
    let per_chunk: u32 = 16;
    let mut chunks = Vec::new();
    for cy in (0..side).step_by(per_chunk as usize) {
        for cx in (0..side).step_by(per_chunk as usize) {
            let mut chunk = Chunk {
                vertices: Vec::new(),
                indices: Vec::new(),
                region: 0,
                triangle_base: 0,
                bounds: stylecity::scene::Aabb::EMPTY,
            };
            for y in cy..(cy + per_chunk).min(side) {
                for x in cx..(cx + per_chunk).min(side) {
                    let h = 1.0 + ((x * 7 + y * 13) % 10) as f32;
                    let min = Vec3::new(x as f32 * 2.0, 0.0, y as f32 * 2.0);
                    push_box(min, min + Vec3::new(1.4, h, 1.4), &mut chunk);
                }
            }
            chunks.push(chunk);
        }
    }
    let scene = RenderScene::from_chunks(chunks, vec![image::RgbaImage::new(4, 4)])?;
    let ctx = Context::new()?;
    let mut renderer = GBufferRenderer::new(&ctx, &scene, size, size, 1)?;
    let centre = scene.bounds.center();
    let radius = scene.bounds.size().length() * 0.5;
    let camera = |i: u32| {
        let a = i as f32 / views as f32 * std::f32::consts::TAU * 0.25;
        let eye = centre + Vec3::new(a.cos() * radius, radius * 0.6, a.sin() * radius);
        Camera::look_at(eye, centre, Vec3::Y, 50f32.to_radians(), 1.0, &scene.bounds)
    };
    // Warm-up: compiles the pipeline's shaders and fills the cache for view 0.
    let first = renderer.render(&camera(0))?;
    let first_stats = renderer.last_stats();
    let mut hits = first.region.iter().filter(|&&r| r != BACKGROUND).count();
    let started = Instant::now();
    let mut uploaded = 0;
    let mut drawn = 0;
    for i in 1..=views {
        let g = renderer.render(&camera(i))?;
        hits += g.region.iter().filter(|&&r| r != BACKGROUND).count();
        uploaded += renderer.last_stats().uploaded_chunks;
        drawn += renderer.last_stats().triangles_drawn;
    }
    let secs = started.elapsed().as_secs_f64();
    println!(
        "device={} triangles={} chunks={} size={size} frames_per_s={:.3} ms_per_frame={:.1} \
         triangles_drawn_per_view={} chunks_uploaded_first_view={} chunks_visible_first_view={} \
         chunks_uploaded_per_later_view={:.2} covered_samples={hits}",
        ctx.info().name.replace(' ', "_"),
        scene.triangle_count(),
        scene.chunks.len(),
        views as f64 / secs,
        secs * 1000.0 / views as f64,
        drawn / views as u64,
        first_stats.uploaded_chunks,
        first_stats.visible_chunks,
        uploaded as f64 / views as f64,
    );
    Ok(())
}
