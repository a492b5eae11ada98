//! The G-buffer pipeline against the CPU reference rasteriser, golden pixels of a quad,
//! supersampling layout, chunk streaming and real scene files.

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stylecity::cpu::raster::raster;
use stylecity::render::preview::{self, RegionTextures, TextureSampler};
use stylecity::render::{Camera, GBuffer, GBufferRenderer, BACKGROUND};
use stylecity::scene::{Aabb, Chunk, RasterVertex, RenderScene};

use crate::common::{check_golden_image, gpu};

fn chunk(vertices: Vec<RasterVertex>, indices: Vec<u32>, region: u32) -> Chunk {
    Chunk {
        vertices,
        indices,
        region,
        triangle_base: 0,
        bounds: Aabb::EMPTY,
    }
}

fn vertex(p: [f32; 3], uv: [f32; 2], semantic: u32) -> RasterVertex {
    RasterVertex {
        position: p,
        uv,
        semantic,
    }
}

/// Seeded random triangles in [−1, 1]³ over three chunks and two regions, each with its own
/// semantic class; all well in front of a camera at z = 4.
fn random_scene(seed: u64, triangles: usize) -> RenderScene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut chunks = Vec::new();
    for c in 0..3u32 {
        let mut vertices = Vec::new();
        for _ in 0..triangles {
            let centre = Vec3::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            );
            let semantic = rng.gen_range(0..200);
            for _ in 0..3 {
                let d = Vec3::new(
                    rng.gen_range(-0.6..0.6),
                    rng.gen_range(-0.6..0.6),
                    rng.gen_range(-0.6..0.6),
                );
                vertices.push(vertex(
                    (centre + d).to_array(),
                    [rng.gen(), rng.gen()],
                    semantic,
                ));
            }
        }
        let indices = (0..vertices.len() as u32).collect();
        chunks.push(chunk(vertices, indices, c % 2));
    }
    RenderScene::from_chunks(chunks, vec![image::RgbaImage::new(2, 2); 2]).expect("scene")
}

fn camera(scene: &RenderScene, aspect: f32) -> Camera {
    Camera::look_at(
        Vec3::new(0.3, 0.2, 4.0),
        Vec3::ZERO,
        Vec3::Y,
        60f32.to_radians(),
        aspect,
        &scene.bounds,
    )
}

/// Pixels whose ids differ, and the worst UV and depth error where they agree.
fn compare(gpu: &GBuffer, cpu: &GBuffer) -> (usize, f32, f32) {
    let mut mismatched = 0;
    let (mut uv_err, mut depth_err) = (0.0f32, 0.0f32);
    for i in 0..gpu.region.len() {
        if gpu.triangle[i] != cpu.triangle[i]
            || gpu.region[i] != cpu.region[i]
            || gpu.semantic[i] != cpu.semantic[i]
        {
            mismatched += 1;
            continue;
        }
        if gpu.triangle[i] != BACKGROUND {
            for k in 0..2 {
                uv_err = uv_err.max((gpu.uv[i][k] - cpu.uv[i][k]).abs());
            }
            depth_err = depth_err.max((gpu.depth[i] - cpu.depth[i]).abs());
        }
    }
    (mismatched, uv_err, depth_err)
}

#[test]
fn gbuffer_matches_cpu() {
    let g = gpu();
    for (w, h, tris) in [(37u32, 29u32, 15usize), (64, 48, 40)] {
        let scene = random_scene(w as u64, tris);
        let cam = camera(&scene, w as f32 / h as f32);
        let mut r = GBufferRenderer::new(&g, &scene, w, h, 1).expect("renderer");
        let gpu_buf = r.render(&cam).expect("render");
        let cpu_buf = raster(&scene.chunks, cam.view_proj(), w, h);
        let covered = cpu_buf
            .triangle
            .iter()
            .filter(|&&t| t != BACKGROUND)
            .count();
        assert!(
            covered > (w * h) as usize / 20,
            "the scene should fill part of the view"
        );
        let (mismatched, uv_err, depth_err) = compare(&gpu_buf, &cpu_buf);
        // Ids can differ only where two surfaces are within rounding of each other: a pixel
        // centre within rounding of an edge (a GPU with other than 8 sub-pixel bits snaps
        // differently), or where triangles intersect and the depth test may pick either. On
        // lavapipe no pixel differs; allow 1% for other drivers.
        assert!(
            mismatched * 100 <= (w * h) as usize,
            "{mismatched} of {} pixels differ",
            w * h
        );
        assert!(uv_err < 1e-4, "uv error {uv_err}");
        assert!(depth_err < 1e-5, "depth error {depth_err}");
        let stats = r.last_stats();
        assert_eq!(stats.visible_chunks, 3);
        assert_eq!(stats.uploaded_chunks, 3);
    }
}

/// A camera at z = 2 with a 90° FoV on a 8 × 8 image: the plane z = 0 spans x, y ∈ [−2, 2]
/// across the view, half a unit per pixel.
fn golden_setup() -> (RenderScene, Camera) {
    // x, y ∈ [−1, 1] → NDC [−0.5, 0.5] → pixels 2..6 in both directions. UV (0,0) at the
    // top-left corner (x = −1, y = +1), so that the image shows the texture upright.
    let vertices = vec![
        vertex([-1.0, 1.0, 0.0], [0.0, 0.0], 7),
        vertex([1.0, 1.0, 0.0], [1.0, 0.0], 7),
        vertex([1.0, -1.0, 0.0], [1.0, 1.0], 7),
        vertex([-1.0, -1.0, 0.0], [0.0, 1.0], 7),
    ];
    let scene = RenderScene::from_chunks(
        vec![chunk(vertices, vec![0, 1, 2, 0, 2, 3], 0)],
        vec![image::RgbaImage::new(2, 2)],
    )
    .expect("scene");
    let cam = Camera::look_at(
        Vec3::new(0.0, 0.0, 2.0),
        Vec3::ZERO,
        Vec3::Y,
        90f32.to_radians(),
        1.0,
        &scene.bounds,
    );
    (scene, cam)
}

fn check_golden(what: &str, g: &GBuffer) {
    for y in 0..8 {
        for x in 0..8 {
            let i = y * 8 + x;
            let inside = (2..6).contains(&x) && (2..6).contains(&y);
            if !inside {
                assert_eq!(
                    g.region[i], BACKGROUND,
                    "{what}: pixel {x},{y} should be sky"
                );
                assert_eq!(g.triangle[i], BACKGROUND);
                assert_eq!(g.depth[i], 1.0);
                continue;
            }
            assert_eq!(g.region[i], 0, "{what}: pixel {x},{y}");
            assert_eq!(g.semantic[i], 7);
            // The diagonal from (2,2) to (6,6) splits the quad; pixel centres on it (x == y)
            // belong to the triangle for which it is a left edge: the upper-right one (0).
            let expected_tri = if x >= y { 0 } else { 1 };
            assert_eq!(g.triangle[i], expected_tri, "{what}: pixel {x},{y}");
            let u = (x as f32 + 0.5 - 2.0) / 4.0;
            let v = (y as f32 + 0.5 - 2.0) / 4.0;
            assert!(
                (g.uv[i][0] - u).abs() < 1e-5 && (g.uv[i][1] - v).abs() < 1e-5,
                "{what}: uv {:?} at {x},{y}",
                g.uv[i]
            );
        }
    }
}

#[test]
fn gbuffer_golden_quad_covers_exact_pixels() {
    let g = gpu();
    let (scene, cam) = golden_setup();
    let mut r = GBufferRenderer::new(&g, &scene, 8, 8, 1).expect("renderer");
    check_golden("gpu", &r.render(&cam).expect("render"));
    check_golden("cpu", &raster(&scene.chunks, cam.view_proj(), 8, 8));
}

#[test]
fn gbuffer_supersampling_is_a_finer_grid() {
    let g = gpu();
    let scene = random_scene(3, 10);
    let (w, h) = (13u32, 11u32);
    let cam = camera(&scene, w as f32 / h as f32);
    let ss = GBufferRenderer::new(&g, &scene, w, h, 4)
        .expect("renderer")
        .render(&cam)
        .expect("render");
    let fine = GBufferRenderer::new(&g, &scene, 2 * w, 2 * h, 1)
        .expect("renderer")
        .render(&cam)
        .expect("render");
    assert_eq!(ss.region.len(), (w * h * 4) as usize);
    for y in 0..h as usize {
        for x in 0..w as usize {
            for s in 0..4 {
                let (sx, sy) = (s % 2, s / 2);
                let fi = (2 * y + sy) * 2 * w as usize + 2 * x + sx;
                let si = (y * w as usize + x) * 4 + s;
                assert_eq!(ss.triangle[si], fine.triangle[fi]);
                assert_eq!(ss.uv[si], fine.uv[fi]);
            }
        }
    }
    let cov = ss.coverage();
    assert!(
        cov.iter().any(|&c| c > 0.0 && c < 1.0),
        "some pixels should be partly covered"
    );
    assert!(GBufferRenderer::new(&g, &scene, w, h, 3).is_err());
}

#[test]
fn gbuffer_streams_chunks_under_a_budget() {
    let g = gpu();
    // Four unit quads far apart along x; a narrow camera sees one at a time.
    let chunks: Vec<Chunk> = (0..4)
        .map(|i| {
            let x = i as f32 * 100.0;
            chunk(
                vec![
                    vertex([x - 1.0, -1.0, 0.0], [0.0, 0.0], 0),
                    vertex([x + 1.0, -1.0, 0.0], [1.0, 0.0], 0),
                    vertex([x, 1.0, 0.0], [0.5, 1.0], 0),
                ],
                vec![0, 1, 2],
                0,
            )
        })
        .collect();
    let scene = RenderScene::from_chunks(chunks, vec![image::RgbaImage::new(1, 1)]).expect("scene");
    let one = scene.chunks[0].gpu_bytes();
    let look = |i: usize| {
        let x = i as f32 * 100.0;
        Camera::look_at(
            Vec3::new(x, 0.0, 5.0),
            Vec3::new(x, 0.0, 0.0),
            Vec3::Y,
            0.8,
            1.0,
            &scene.bounds,
        )
    };
    let mut r = GBufferRenderer::new(&g, &scene, 16, 16, 1).expect("renderer");
    r.set_memory_budget(2 * one);
    let mut uploads = Vec::new();
    for i in [0, 0, 1, 0, 2, 1, 3, 3] {
        let gb = r.render(&look(i)).expect("render");
        let s = r.last_stats();
        assert_eq!(s.visible_chunks, 1, "view of chunk {i}");
        assert!(s.resident_bytes <= 2 * one);
        assert!(gb.triangle.contains(&(i as u32)));
        uploads.push(s.uploaded_chunks);
    }
    // LRU with room for two: 0 in, hit, 1 in, hit on 0, 2 evicts 1, 1 evicts 0, 3 evicts 2, hit.
    assert_eq!(uploads, vec![1, 0, 1, 0, 1, 1, 1, 0]);
    r.set_memory_budget(one / 2);
    let err = r.render(&look(0)).expect_err("over budget").to_string();
    assert!(err.contains("budget"), "{err}");
}

fn fixture(rel: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tiles/tests/fixtures")
        .join(rel)
}

/// Renders BoxTextured (a Khronos sample) from its +Z side: that face shows the Cesium logo
/// upright. The texture's colours must appear, the view must match the CPU reference, and the
/// same box as a 3D Tiles set (Z-up, turned by the tileset rules) must look the same from the
/// matching side.
#[test]
fn gbuffer_renders_real_files_upright() {
    let g = gpu();
    let glb = RenderScene::open(&fixture("box_meshopt.glb")).expect("open glb");
    assert_eq!(glb.regions().len(), 1);
    assert_eq!(glb.up, Vec3::Y);
    let textures = RegionTextures::load(&glb).expect("textures");
    let (w, h) = (48u32, 48u32);
    let front = |s: &RenderScene, dir: Vec3, up: Vec3| {
        let c = s.bounds.center();
        Camera::look_at(c + dir * 3.0, c, up, 40f32.to_radians(), 1.0, &s.bounds)
    };
    let cam = front(&glb, Vec3::Z, Vec3::Y);
    let mut r = GBufferRenderer::new(&g, &glb, w, h, 1).expect("renderer");
    let gb = r.render(&cam).expect("render");
    let cpu_buf = raster(&glb.chunks, cam.view_proj(), w, h);
    let (mismatched, uv_err, _) = compare(&gb, &cpu_buf);
    assert!(
        mismatched * 100 <= (w * h) as usize && uv_err < 1e-4,
        "{mismatched} {uv_err}"
    );
    let px = preview::shade(&gb, &textures, &preview::Backdrop::Colour([0.0, 0.0, 1.0]));
    // The centre of the face samples the texture at the UV the G-buffer gives.
    let centre = (h / 2 * w + w / 2) as usize;
    assert_ne!(gb.region[centre], BACKGROUND);
    let expected = textures.sample(0, gb.uv[centre]);
    assert!(px[centre]
        .iter()
        .zip(expected)
        .all(|(a, b)| (a - b).abs() < 1e-6));

    // The same box as a 3D Tiles 1.1 set (b3dm, glb and i3dm tiles, all at the origin): glTF
    // content is Y-up and the tileset turns it Z-up, so glTF's +Z side is the set's −Y side.
    let set = RenderScene::open(&fixture("ctt/set/tileset.json")).expect("open tileset");
    assert_eq!(set.up, Vec3::Z);
    let set_textures = RegionTextures::load(&set).expect("textures");
    let set_cam = front(&set, -Vec3::Y, Vec3::Z);
    let mut rs = GBufferRenderer::new(&g, &set, w, h, 1).expect("renderer");
    let sgb = rs.render(&set_cam).expect("render");
    let (mismatched, _, _) = compare(&sgb, &raster(&set.chunks, set_cam.view_proj(), w, h));
    assert!(mismatched * 100 <= (w * h) as usize);
    let spx = preview::shade(
        &sgb,
        &set_textures,
        &preview::Backdrop::Colour([0.0, 0.0, 1.0]),
    );
    let diff: f32 = px
        .iter()
        .zip(&spx)
        .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).abs()).sum::<f32>() / 3.0)
        .sum::<f32>()
        / px.len() as f32;
    assert!(
        diff < 0.01,
        "the tileset view differs from the glTF view by {diff} on average"
    );
}

/// Quad `a b c d` (counter-clockwise seen from the front) as one chunk.
fn quad(p: [[f32; 3]; 4]) -> Chunk {
    let uv = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
    chunk(
        (0..4).map(|i| vertex(p[i], uv[i], 0)).collect(),
        vec![0, 1, 2, 0, 2, 3],
        0,
    )
}

/// A 10 × 10 ground with a closed 2 × 2 × 4 tower on it, and a 1 × 1 floor plate inside the
/// tower: pivots (all outside) see everything but the plate, so the pivot views cover exactly
/// 136 of the 137 m², and all of the visible surface.
#[test]
fn plan_coverage_on_a_known_scene() {
    use stylecity::render::plan::{plan, reference_cameras, CoverageTracker, PlanConfig};
    let g = gpu();
    let (a, b) = (-1.0, 1.0);
    let chunks = vec![
        quad([
            [-5.0, 0.0, -5.0],
            [5.0, 0.0, -5.0],
            [5.0, 0.0, 5.0],
            [-5.0, 0.0, 5.0],
        ]),
        quad([
            [-0.5, 2.0, -0.5],
            [0.5, 2.0, -0.5],
            [0.5, 2.0, 0.5],
            [-0.5, 2.0, 0.5],
        ]),
        quad([[a, 4.0, a], [b, 4.0, a], [b, 4.0, b], [a, 4.0, b]]),
        quad([[a, 0.0, b], [b, 0.0, b], [b, 4.0, b], [a, 4.0, b]]),
        quad([[a, 0.0, a], [b, 0.0, a], [b, 4.0, a], [a, 4.0, a]]),
        quad([[a, 0.0, a], [a, 0.0, b], [a, 4.0, b], [a, 4.0, a]]),
        quad([[b, 0.0, a], [b, 0.0, b], [b, 4.0, b], [b, 4.0, a]]),
    ];
    let scene = RenderScene::from_chunks(chunks, vec![image::RgbaImage::new(2, 2)]).expect("scene");
    let cfg = PlanConfig {
        pivots: 12,
        regions: 2,
        levels: 1,
        resolution: 48,
        ..PlanConfig::default()
    };
    let p = plan(&scene, &cfg).expect("plan");
    let mut r = GBufferRenderer::new(&g, &scene, 48, 48, 1).expect("renderer");
    let mut pivots = CoverageTracker::new(&scene);
    let mut visible = CoverageTracker::new(&scene);
    for v in p.pivot_views() {
        let tri = r.render(&v.camera()).expect("render").triangle;
        pivots.add(&tri);
        visible.add(&tri);
    }
    for cam in reference_cameras(&scene, 16) {
        visible.add(&r.render(&cam).expect("render").triangle);
    }
    let c = pivots.coverage();
    assert!(
        (c.area - 136.0 / 137.0).abs() < 1e-5,
        "surface coverage {}",
        c.area
    );
    assert!((pivots.coverage_of_visible(&visible) - 1.0).abs() < 1e-6);
}

/// BoxTextured seen from +Z, +X and above, 4 samples per pixel, against golden colours.
#[test]
fn preview_box_matches_golden() {
    let g = gpu();
    let scene = RenderScene::open(&fixture("box_meshopt.glb")).expect("open glb");
    let textures = RegionTextures::load(&scene).expect("textures");
    let mut r = GBufferRenderer::new(&g, &scene, 40, 40, 4).expect("renderer");
    let c = scene.bounds.center();
    let mut views = Vec::new();
    for (dir, up) in [
        (Vec3::Z, Vec3::Y),
        (Vec3::X, Vec3::Y),
        (Vec3::new(0.6, 1.0, 0.8), Vec3::Y),
    ] {
        let cam = Camera::look_at(
            c + dir.normalize() * 2.6,
            c,
            up,
            45f32.to_radians(),
            1.0,
            &scene.bounds,
        );
        let gb = r.render(&cam).expect("render");
        let px = preview::shade(&gb, &textures, &preview::Backdrop::Colour([0.3, 0.5, 0.8]));
        views.push(preview::to_srgb8(&px, 40, 40));
    }
    let mut strip = image::RgbImage::new(120, 40);
    for (i, v) in views.iter().enumerate() {
        image::imageops::replace(&mut strip, v, i as i64 * 40, 0);
    }
    check_golden_image("box_views", &strip);
}

/// A StyleCity-style OBJ sample (one atlas plus `seg_texture_index.png`) gets its semantic
/// classes from the label texture, upright like the colours: OBJ's V runs bottom-up.
#[test]
fn gbuffer_semantic_from_label_texture() {
    let g = gpu();
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("quad.obj"),
        "mtllib quad.mtl\nv -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\n\
         vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3 4/4\n",
    )
    .expect("write obj");
    std::fs::write(dir.path().join("quad.mtl"), "newmtl m\nmap_Kd atlas.png\n").expect("write mtl");
    image::RgbaImage::from_pixel(4, 4, image::Rgba([200, 100, 50, 255]))
        .save(dir.path().join("atlas.png"))
        .expect("write atlas");
    // Row 0 is the top: classes 3 5 over 7 9.
    let labels = image::GrayImage::from_raw(2, 2, vec![3, 5, 7, 9]).expect("labels");
    labels
        .save(dir.path().join("seg_texture_index.png"))
        .expect("write labels");
    let scene = RenderScene::open(&dir.path().join("quad.obj")).expect("open obj");
    assert!(scene.semantic_maps[0].is_some());
    let cam = Camera::look_at(
        Vec3::new(0.0, 0.0, 2.0),
        Vec3::ZERO,
        Vec3::Y,
        90f32.to_radians(),
        1.0,
        &scene.bounds,
    );
    let gb = GBufferRenderer::new(&g, &scene, 8, 8, 1)
        .expect("renderer")
        .render(&cam)
        .expect("render");
    let at = |x: usize, y: usize| gb.semantic[y * 8 + x];
    assert_eq!([at(2, 2), at(5, 2), at(2, 5), at(5, 5)], [3, 5, 7, 9]);
    assert_eq!(at(0, 0), 0);
}

/// Graphics and compute pipelines are not interchangeable, and draws are checked against the
/// pipeline's attachment formats and push-constant size before anything is recorded.
#[test]
fn draw_and_graphics_pipelines_refuse_misuse() {
    use ash::vk;
    use stylecity::gpu::{
        kernels, Attachment, GraphicsDesc, Image, ImageDesc, Pipeline, VertexAttribute,
    };
    let g = gpu();
    let attribute = |location, format, offset| VertexAttribute {
        location,
        format,
        offset,
    };
    let desc = GraphicsDesc {
        vertex_stride: 24,
        attributes: &[
            attribute(0, vk::Format::R32G32B32_SFLOAT, 0),
            attribute(1, vk::Format::R32G32_SFLOAT, 12),
            attribute(2, vk::Format::R32_UINT, 20),
        ],
        color_formats: &[
            vk::Format::R32G32_SFLOAT,
            vk::Format::R32_UINT,
            vk::Format::R32_UINT,
            vk::Format::R8_UINT,
        ],
        depth_format: None,
    };
    assert!(Pipeline::graphics(&g, &kernels::COPY, &kernels::GBUFFER_FRAG, &desc).is_err());
    let gfx = Pipeline::graphics(&g, &kernels::GBUFFER_VERT, &kernels::GBUFFER_FRAG, &desc)
        .expect("pipeline");
    let compute = Pipeline::compute(&g, &kernels::COPY, &[]).expect("pipeline");
    let wrong = Image::new(
        &g,
        "rgba target",
        ImageDesc::render_target(4, 4, vk::Format::R8G8B8A8_UNORM),
    )
    .expect("image");
    let clear = vk::ClearValue::default();
    let err = g
        .submit(|rec| {
            rec.draw(
                &gfx,
                &[Attachment {
                    image: &wrong,
                    clear,
                }],
                None,
                &[],
            )
        })
        .expect_err("format mismatch")
        .to_string();
    assert!(err.contains("differ"), "{err}");
    let err = g
        .submit(|rec| rec.draw(&compute, &[], None, &[]))
        .expect_err("compute draw")
        .to_string();
    assert!(err.contains("compute"), "{err}");
    let err = g
        .submit(|rec| rec.dispatch(&gfx, &[], &0u32, [1, 1, 1]))
        .expect_err("graphics dispatch")
        .to_string();
    assert!(err.contains("drawn"), "{err}");
}
