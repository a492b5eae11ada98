//! The G-buffer rasteriser: one graphics pipeline (`glsl/raster/gbuffer.{vert,frag}`) drawing
//! the chunks a view can see into UV, region, triangle, semantic and depth targets.
//!
//! Anti-aliasing is supersampling by rendering at s× the width and height (k = s² samples per
//! pixel) rather than MSAA: integer id targets cannot be resolved, and MSAA with sample shading
//! would give the same samples with more driver features to depend on. The samples come back
//! unresolved; the field stage averages colours.
//!
//! Geometry is streamed: each view uploads only the chunks whose bounds meet its frustum and
//! keeps uploaded chunks for later views, evicting the least recently used ones beyond a GPU
//! memory budget.

use std::collections::HashMap;
use std::sync::Arc;

use ash::vk;

use crate::error::{Error, Result};
use crate::gpu::{
    kernels::{self, gbuffer_frag, gbuffer_vert},
    Attachment, Buffer, BufferDesc, Context, DrawCall, GraphicsDesc, Image, ImageDesc, Pipeline,
    VertexAttribute,
};
use crate::render::camera::Camera;
use crate::scene::{RasterVertex, RenderScene};

/// The region and triangle id of a sample that hit nothing.
pub const BACKGROUND: u32 = u32::MAX;

/// Default GPU memory for cached chunk geometry.
pub const DEFAULT_BUDGET_BYTES: u64 = 512 << 20;

/// One rendered view, on the host. Every vector has `width × height × samples` entries, pixel
/// after pixel in row-major order (row 0 at the top), the `samples` of a pixel together: entry
/// `(y · width + x) · samples + sy · s + sx` is sub-sample (sx, sy) of the s × s grid of pixel
/// (x, y), where s² = samples.
#[derive(Clone, Debug, PartialEq)]
pub struct GBuffer {
    /// Width of the view in pixels (before supersampling).
    pub width: u32,
    /// Height of the view in pixels (before supersampling).
    pub height: u32,
    /// Samples per pixel, s² (1, 4, 9, 16).
    pub samples: u32,
    /// Texture coordinates (0 on background).
    pub uv: Vec<[f32; 2]>,
    /// Region id, [`BACKGROUND`] where no triangle was hit.
    pub region: Vec<u32>,
    /// Scene triangle id, [`BACKGROUND`] where no triangle was hit.
    pub triangle: Vec<u32>,
    /// Semantic class: the first vertex's class, or the region's label texture where it has one
    /// (`RenderScene::semantic_maps`); 0 on background and where the scene has none.
    pub semantic: Vec<u8>,
    /// Clip-space depth in [0, 1]; 1 on background.
    pub depth: Vec<f32>,
}

impl GBuffer {
    /// The fraction of each pixel's samples that hit geometry.
    pub fn coverage(&self) -> Vec<f32> {
        self.region
            .chunks(self.samples as usize)
            .map(|s| s.iter().filter(|&&r| r != BACKGROUND).count() as f32 / self.samples as f32)
            .collect()
    }
}

/// What one view cost in geometry traffic.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ViewStats {
    /// Chunks whose bounds meet the frustum (all drawn).
    pub visible_chunks: usize,
    /// Of those, chunks that had to be uploaded for this view.
    pub uploaded_chunks: usize,
    /// Resident chunks evicted (least recently used first) to make room for this view's.
    pub evicted_chunks: usize,
    /// Geometry bytes (vertices and indices) uploaded for this view.
    pub uploaded_bytes: u64,
    /// Geometry bytes resident on the GPU after this view's uploads, within the budget.
    pub resident_bytes: u64,
    /// Triangles of the visible chunks, all drawn.
    pub triangles_drawn: u64,
}

// Both stages declare one push block and the draw pushes the vertex shader's; a drift between
// the two declarations stops the build.
const _: () = {
    use gbuffer_frag::Push as Frag;
    use gbuffer_vert::Push as Vert;
    use std::mem::{offset_of, size_of};
    assert!(size_of::<Vert>() == size_of::<Frag>());
    assert!(offset_of!(Vert, view_proj) == offset_of!(Frag, view_proj));
    assert!(offset_of!(Vert, triangle_base) == offset_of!(Frag, triangle_base));
    assert!(offset_of!(Vert, region) == offset_of!(Frag, region));
};

struct Resident {
    vertices: Buffer,
    indices: Buffer,
    bytes: u64,
    last_used: u64,
}

/// Colour targets in attachment order, and the depth target.
struct Targets {
    uv: Image,
    region: Image,
    triangle: Image,
    semantic: Image,
    depth: Image,
    readback: [Buffer; 5],
}

const FORMATS: [vk::Format; 4] = [
    vk::Format::R32G32_SFLOAT,
    vk::Format::R32_UINT,
    vk::Format::R32_UINT,
    vk::Format::R8_UINT,
];

/// Renders G-buffers of one scene: the raster pipeline, its supersampled targets and readback
/// buffers, and an LRU cache of uploaded chunks within a GPU memory budget.
pub struct GBufferRenderer<'s> {
    ctx: Arc<Context>,
    scene: &'s RenderScene,
    pipeline: Pipeline,
    width: u32,
    height: u32,
    samples: u32,
    grid: u32,
    targets: Targets,
    cache: HashMap<usize, Resident>,
    budget: u64,
    clock: u64,
    last: ViewStats,
}

impl<'s> GBufferRenderer<'s> {
    /// A renderer of `scene` at `width` × `height` pixels with `samples` per pixel (1, 4, 9, 16:
    /// a square number, rendered as an s × s supersampled grid).
    pub fn new(
        ctx: &Arc<Context>,
        scene: &'s RenderScene,
        width: u32,
        height: u32,
        samples: u32,
    ) -> Result<Self> {
        let grid = (samples as f64).sqrt().round() as u32;
        if samples == 0 || grid * grid != samples {
            return Err(Error::InvalidInput(format!(
                "{samples} samples per pixel: supersampling takes a square number (1, 4, 9, 16)"
            )));
        }
        if width == 0 || height == 0 {
            return Err(Error::InvalidInput("G-buffer of zero size".into()));
        }
        let attributes = [
            VertexAttribute {
                location: 0,
                format: vk::Format::R32G32B32_SFLOAT,
                offset: 0,
            },
            VertexAttribute {
                location: 1,
                format: vk::Format::R32G32_SFLOAT,
                offset: 12,
            },
            VertexAttribute {
                location: 2,
                format: vk::Format::R32_UINT,
                offset: 20,
            },
        ];
        let pipeline = Pipeline::graphics(
            ctx,
            &kernels::GBUFFER_VERT,
            &kernels::GBUFFER_FRAG,
            &GraphicsDesc {
                vertex_stride: std::mem::size_of::<RasterVertex>() as u32,
                attributes: &attributes,
                color_formats: &FORMATS,
                depth_format: Some(vk::Format::D32_SFLOAT),
            },
        )?;
        let (w, h) = (width * grid, height * grid);
        let image = |name: &str, f| Image::new(ctx, name, ImageDesc::render_target(w, h, f));
        let uv = image("gbuffer uv", FORMATS[0])?;
        let region = image("gbuffer region", FORMATS[1])?;
        let triangle = image("gbuffer triangle", FORMATS[2])?;
        let semantic = image("gbuffer semantic", FORMATS[3])?;
        let depth = Image::new(
            ctx,
            "gbuffer depth",
            ImageDesc {
                width: w,
                height: h,
                format: vk::Format::D32_SFLOAT,
                usage: vk::ImageUsageFlags::DEPTH_STENCIL_ATTACHMENT
                    | vk::ImageUsageFlags::TRANSFER_SRC,
            },
        )?;
        let rb = |img: &Image| {
            Buffer::new(
                ctx,
                "gbuffer readback",
                BufferDesc::readback(img.byte_size()),
            )
        };
        let readback = [
            rb(&uv)?,
            rb(&region)?,
            rb(&triangle)?,
            rb(&semantic)?,
            rb(&depth)?,
        ];
        Ok(GBufferRenderer {
            ctx: ctx.clone(),
            scene,
            pipeline,
            width,
            height,
            samples,
            grid,
            targets: Targets {
                uv,
                region,
                triangle,
                semantic,
                depth,
                readback,
            },
            cache: HashMap::new(),
            budget: DEFAULT_BUDGET_BYTES,
            clock: 0,
            last: ViewStats::default(),
        })
    }

    /// Sets the GPU memory cached chunk geometry may use.
    pub fn set_memory_budget(&mut self, bytes: u64) {
        self.budget = bytes;
    }

    /// Geometry traffic of the last [`GBufferRenderer::render`].
    pub fn last_stats(&self) -> ViewStats {
        self.last
    }

    /// Makes every chunk in `visible` resident, evicting the least recently used others.
    fn stream(&mut self, visible: &[usize]) -> Result<ViewStats> {
        self.clock += 1;
        let mut stats = ViewStats {
            visible_chunks: visible.len(),
            ..ViewStats::default()
        };
        let needed: u64 = visible
            .iter()
            .map(|&c| self.scene.chunks[c].gpu_bytes())
            .sum();
        if needed > self.budget {
            return Err(Error::InvalidInput(format!(
                "the view needs {} MiB of geometry, over the GPU budget of {} MiB; raise the \
                 budget (--gpu-budget-mib) or split the scene into smaller tiles",
                needed >> 20,
                self.budget >> 20
            )));
        }
        for &c in visible {
            if let Some(r) = self.cache.get_mut(&c) {
                r.last_used = self.clock;
            }
        }
        let mut resident: u64 = self.cache.values().map(|r| r.bytes).sum();
        for &c in visible {
            if self.cache.contains_key(&c) {
                continue;
            }
            let chunk = &self.scene.chunks[c];
            let bytes = chunk.gpu_bytes();
            while resident + bytes > self.budget {
                let (&victim, _) = self
                    .cache
                    .iter()
                    .filter(|(_, r)| r.last_used != self.clock)
                    .min_by_key(|(_, r)| r.last_used)
                    .expect("the visible set fits the budget");
                resident -= self.cache.remove(&victim).map_or(0, |r| r.bytes);
                stats.evicted_chunks += 1;
            }
            let usage = vk::BufferUsageFlags::VERTEX_BUFFER | vk::BufferUsageFlags::INDEX_BUFFER;
            let vertices = Buffer::new(
                &self.ctx,
                "chunk vertices",
                BufferDesc::storage(std::mem::size_of_val(chunk.vertices.as_slice()) as u64)
                    .with_usage(usage),
            )?;
            self.ctx.upload(&vertices, 0, &chunk.vertices)?;
            let indices = Buffer::new(
                &self.ctx,
                "chunk indices",
                BufferDesc::storage(chunk.indices.len() as u64 * 4).with_usage(usage),
            )?;
            self.ctx.upload(&indices, 0, &chunk.indices)?;
            self.cache.insert(
                c,
                Resident {
                    vertices,
                    indices,
                    bytes,
                    last_used: self.clock,
                },
            );
            resident += bytes;
            stats.uploaded_chunks += 1;
            stats.uploaded_bytes += bytes;
        }
        stats.resident_bytes = resident;
        Ok(stats)
    }

    /// Renders `camera`'s view and reads it back (an explicit device → host transfer).
    pub fn render(&mut self, camera: &Camera) -> Result<GBuffer> {
        let scene = self.scene;
        let visible: Vec<usize> = (0..scene.chunks.len())
            .filter(|&c| {
                scene.chunks[c].triangle_count() > 0 && camera.sees(&scene.chunks[c].bounds)
            })
            .collect();
        let mut stats = self.stream(&visible)?;
        let view_proj = camera.view_proj().to_cols_array_2d();
        let pushes: Vec<gbuffer_vert::Push> = visible
            .iter()
            .map(|&c| gbuffer_vert::Push {
                view_proj,
                triangle_base: scene.chunks[c].triangle_base,
                region: scene.chunks[c].region,
            })
            .collect();
        let draws: Vec<DrawCall<'_>> = visible
            .iter()
            .zip(&pushes)
            .map(|(&c, push)| {
                let r = &self.cache[&c];
                DrawCall {
                    vertices: &r.vertices,
                    indices: &r.indices,
                    first_index: 0,
                    index_count: scene.chunks[c].indices.len() as u32,
                    push: bytemuck::bytes_of(push),
                }
            })
            .collect();
        stats.triangles_drawn = visible
            .iter()
            .map(|&c| scene.chunks[c].triangle_count() as u64)
            .sum();
        let t = &self.targets;
        let color = |image, clear| Attachment { image, clear };
        let uint_clear = vk::ClearValue {
            color: vk::ClearColorValue {
                uint32: [BACKGROUND; 4],
            },
        };
        let zero = vk::ClearValue {
            color: vk::ClearColorValue { uint32: [0; 4] },
        };
        let colors = [
            color(&t.uv, zero),
            color(&t.region, uint_clear),
            color(&t.triangle, uint_clear),
            color(&t.semantic, zero),
        ];
        let depth = Attachment {
            image: &t.depth,
            clear: vk::ClearValue {
                depth_stencil: vk::ClearDepthStencilValue {
                    depth: 1.0,
                    stencil: 0,
                },
            },
        };
        self.ctx.submit(|rec| {
            rec.draw(&self.pipeline, &colors, Some(depth), &draws)?;
            for (img, buf) in [&t.uv, &t.region, &t.triangle, &t.semantic, &t.depth]
                .into_iter()
                .zip(&t.readback)
            {
                rec.copy_image_to_buffer(img, buf)?;
            }
            Ok(())
        })?;
        drop(draws);
        let n = (self.width * self.height * self.samples) as usize;
        let uv: Vec<[f32; 2]> = self.ctx.readback(&t.readback[0], 0, n)?;
        let region: Vec<u32> = self.ctx.readback(&t.readback[1], 0, n)?;
        let triangle: Vec<u32> = self.ctx.readback(&t.readback[2], 0, n)?;
        let semantic: Vec<u8> = self.ctx.readback(&t.readback[3], 0, n)?;
        let depth: Vec<f32> = self.ctx.readback(&t.readback[4], 0, n)?;
        let mut gbuf = GBuffer {
            width: self.width,
            height: self.height,
            samples: self.samples,
            uv: self.to_sample_order(&uv),
            region: self.to_sample_order(&region),
            triangle: self.to_sample_order(&triangle),
            semantic: self.to_sample_order(&semantic),
            depth: self.to_sample_order(&depth),
        };
        scene.apply_semantic_maps(&mut gbuf);
        self.last = stats;
        Ok(gbuf)
    }

    /// Supersampled image rows → the pixel-major sample layout of [`GBuffer`].
    fn to_sample_order<T: Copy>(&self, image: &[T]) -> Vec<T> {
        if self.grid == 1 {
            return image.to_vec();
        }
        let (s, w) = (self.grid as usize, self.width as usize);
        let mut out = Vec::with_capacity(image.len());
        for y in 0..self.height as usize {
            for x in 0..w {
                for sy in 0..s {
                    for sx in 0..s {
                        out.push(image[(y * s + sy) * w * s + x * s + sx]);
                    }
                }
            }
        }
        out
    }
}
