//! GPU residency for store tiles: a page table (one entry per tile of every level) and a physical
//! cache of tile slots in one storage buffer, filled least-recently-used through a fixed staging
//! buffer, all inside a byte budget. `glsl/atlas/atlas_sample.comp` samples from it.
//!
//! A batch of UVs is sorted by the tile each sample reads and cut into groups that fit the cache;
//! each group is made resident, then sampled, so a batch of any size works with any budget that
//! holds at least one tile. The colours come back in the batch's order.

use std::sync::Arc;

use crate::atlas::format::TexelFormat;
use crate::atlas::store::Atlas;
use crate::error::{Error, Result};
use crate::gpu::kernels::{self, atlas_sample};
use crate::gpu::{Buffer, BufferDesc, Context, Pipeline, Spec};

/// One sample as the kernel reads it.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct SamplePoint {
    /// Texture coordinate to sample, in \[0, 1\]² of the level (clamped to the edge).
    pub uv: [f32; 2],
    /// Index of the tile among all tiles of the store.
    pub page: u32,
    /// Where the colour goes in the output.
    pub dst: u32,
}

const WORKGROUP: u32 = 64;
/// Grid-stride loops let a bounded grid cover any batch.
const MAX_GROUPS: u32 = 4096;
/// The kernel relies on two border texels (see the shader).
const MIN_BORDER: u32 = 2;

/// What the cache did so far, and what it holds.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct CacheStats {
    /// Tiles a group needed that were already resident (counted once per tile per group).
    pub hits: u64,
    /// Tiles a group needed that had to be uploaded into a slot, evicting the least recently used.
    pub misses: u64,
    /// Bytes copied from staging into tile slots so far (whole slots, border included).
    pub uploaded_bytes: u64,
    /// Tile slots in the physical cache: how many distinct tiles one group may touch.
    pub slots: usize,
    /// Device-memory budget the cache was created with (`--memory-budget`), in bytes.
    pub budget_bytes: u64,
    /// Device memory the cache holds: tile slots, page table and staging.
    pub used_bytes: u64,
}

/// Parses a byte size such as `2GiB`, `512MiB`, `64M` or `1000000`.
pub fn parse_byte_size(text: &str) -> Result<u64> {
    let t = text.trim();
    let split = t.find(|c: char| !c.is_ascii_digit()).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let unit = unit.trim().to_ascii_lowercase();
    let scale: u64 = match unit.as_str() {
        "" | "b" => 1,
        "k" | "kib" | "kb" => 1 << 10,
        "m" | "mib" | "mb" => 1 << 20,
        "g" | "gib" | "gb" => 1 << 30,
        _ => 0,
    };
    num.parse::<u64>()
        .ok()
        .filter(|_| scale > 0)
        .and_then(|n| n.checked_mul(scale))
        .ok_or_else(|| {
            Error::InvalidInput(format!(
                "{text:?} is not a byte size (write e.g. 2GiB, 512MiB or 1048576)"
            ))
        })
}

/// uint words per texel in the physical cache.
fn words_per_texel(format: TexelFormat) -> usize {
    match format {
        TexelFormat::Rgba16f => 2,
        TexelFormat::Rgba8 | TexelFormat::Rgb8 => 1,
    }
}

/// The cache's form of one stored tile: RGBA8 packed in a uint (RGB8 gains alpha 255), or
/// RGBA16F as two uints of two halves; little-endian, as `unpackUnorm4x8`/`unpackHalf2x16` read.
pub fn gpu_texels(atlas: &Atlas, level: u32, tx: u32, ty: u32, out: &mut Vec<u32>) -> Result<()> {
    let tile = atlas.tile(level, tx, ty)?;
    out.clear();
    let word = |b: &[u8]| u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    match atlas.format() {
        TexelFormat::Rgb8 => out.extend(
            tile.chunks_exact(3)
                .map(|t| u32::from_le_bytes([t[0], t[1], t[2], 255])),
        ),
        TexelFormat::Rgba8 | TexelFormat::Rgba16f => out.extend(tile.chunks_exact(4).map(word)),
    }
    Ok(())
}

/// The tile each UV's bilinear footprint is read from, and the kernel's view of the level.
pub fn plan(
    atlas: &Atlas,
    level: u32,
    uvs: &[[f32; 2]],
) -> Result<(Vec<SamplePoint>, atlas_sample::Push)> {
    let l = *atlas.level(level)?;
    let h = atlas.header();
    let n = u32::try_from(uvs.len())
        .map_err(|_| Error::InvalidInput(format!("{} samples in one batch", uvs.len())))?;
    let t = h.tile as i64;
    let points = uvs
        .iter()
        .enumerate()
        .map(|(i, uv)| {
            let texel = |c: f32, size: u32| {
                let p = c.clamp(0.0, 1.0) * size as f32 - 0.5;
                (p.floor() as i64).clamp(0, size as i64 - 1)
            };
            let tx = texel(uv[0], l.width) / t;
            let ty = texel(uv[1], l.height) / t;
            SamplePoint {
                uv: *uv,
                page: (l.first_tile + ty as u64 * l.tiles_x as u64 + tx as u64) as u32,
                dst: i as u32,
            }
        })
        .collect();
    let push = atlas_sample::Push {
        first: 0,
        count: n,
        width: l.width,
        height: l.height,
        tile: h.tile,
        border: h.border,
        pitch: atlas.layout().pitch,
        tiles_x: l.tiles_x,
        first_page: l.first_tile as u32,
    };
    Ok((points, push))
}

/// GPU-resident part of one [`Atlas`]: a page table and LRU tile slots within a byte budget,
/// sampled bilinearly by `atlas_sample.comp` (see the module doc).
pub struct AtlasCache {
    ctx: Arc<Context>,
    atlas: Atlas,
    pipeline: Pipeline,
    texels: Buffer,
    page_table: Buffer,
    staging: Buffer,
    /// Host copy of the page table: slot + 1, or 0 when not resident.
    table: Vec<u32>,
    table_dirty: bool,
    /// Page held by each slot.
    slot_page: Vec<Option<u32>>,
    last_used: Vec<u64>,
    tick: u64,
    slot_bytes: u64,
    staging_slots: usize,
    stats: CacheStats,
}

impl AtlasCache {
    /// A cache for `atlas` that keeps its slots, page table and staging within `budget_bytes`
    /// of device memory. The slot buffer is one binding, so it is also capped by the device's
    /// `maxStorageBufferRange` (128 MiB on lavapipe); per-batch sample and colour buffers are
    /// the caller's, sized by the batch.
    pub fn new(ctx: &Arc<Context>, atlas: Atlas, budget_bytes: u64) -> Result<AtlasCache> {
        let h = *atlas.header();
        if h.border < MIN_BORDER {
            return Err(Error::InvalidInput(format!(
                "{}: tile border {} is too thin for GPU sampling; ingest with a border of at least {MIN_BORDER}",
                atlas.path().display(),
                h.border
            )));
        }
        let layout = atlas.layout();
        let pitch = layout.pitch as u64;
        let slot_bytes = pitch * pitch * 4 * words_per_texel(h.format) as u64;
        let pages = u32::try_from(layout.total_tiles).map_err(|_| {
            Error::InvalidInput(format!(
                "{} tiles exceed a 32-bit page table",
                layout.total_tiles
            ))
        })?;
        let table_bytes = pages as u64 * 4;
        let minimum = table_bytes + 2 * slot_bytes;
        if budget_bytes < minimum {
            return Err(Error::InvalidInput(format!(
                "a GPU budget of {budget_bytes} bytes cannot hold this store's page table and one \
                 tile slot; it needs at least {minimum} bytes (--memory-budget)"
            )));
        }
        let staging_slots = (budget_bytes / 8 / slot_bytes).clamp(1, 16);
        let range_slots = ctx.info().max_storage_buffer_range / slot_bytes;
        let slots = ((budget_bytes - table_bytes - staging_slots * slot_bytes) / slot_bytes)
            .min(range_slots)
            .min(pages as u64)
            .max(1);
        let half = h.format == TexelFormat::Rgba16f;
        let pipeline = Pipeline::compute(
            ctx,
            &kernels::ATLAS_SAMPLE,
            &[
                Spec::u32("local_size_x", WORKGROUP),
                Spec::bool("HALF", half),
            ],
        )?;
        let texels = Buffer::new(
            ctx,
            "atlas tile slots",
            BufferDesc::storage(slots * slot_bytes),
        )?;
        let page_table = Buffer::new(ctx, "atlas page table", BufferDesc::storage(table_bytes))?;
        let staging = Buffer::new(
            ctx,
            "atlas staging",
            BufferDesc::staging(staging_slots * slot_bytes),
        )?;
        let used_bytes = texels.size() + page_table.size() + staging.size();
        let table = vec![0u32; pages as usize];
        ctx.upload(&page_table, 0, &table)?;
        Ok(AtlasCache {
            ctx: ctx.clone(),
            atlas,
            pipeline,
            texels,
            page_table,
            staging,
            table,
            table_dirty: false,
            slot_page: vec![None; slots as usize],
            last_used: vec![0; slots as usize],
            tick: 0,
            slot_bytes,
            staging_slots: staging_slots as usize,
            stats: CacheStats {
                slots: slots as usize,
                budget_bytes,
                used_bytes,
                ..CacheStats::default()
            },
        })
    }

    /// The store this cache streams tiles from.
    pub fn atlas(&self) -> &Atlas {
        &self.atlas
    }

    /// Hit, miss and upload counts so far, with the slot count and memory held.
    pub fn stats(&self) -> CacheStats {
        self.stats
    }

    /// Bilinear RGBA colours (clamp to edge, texel centres at (i+0.5)/size) of `level` at each
    /// UV in \[0,1\]², as a storage buffer of `uvs.len()` vec4s in the same order. Batches whose
    /// tiles fit the cache are cheapest: every group of a batch uploads the tiles it misses.
    pub fn sample(&mut self, level: u32, uvs: &[[f32; 2]]) -> Result<Buffer> {
        if uvs.is_empty() {
            return Err(Error::InvalidInput("sampling an empty batch of UVs".into()));
        }
        let max_samples = self.ctx.info().max_storage_buffer_range / 16;
        if uvs.len() as u64 > max_samples {
            return Err(Error::InvalidInput(format!(
                "a batch of {} UVs exceeds the {max_samples} one storage binding holds; split it",
                uvs.len()
            )));
        }
        let (points, push) = plan(&self.atlas, level, uvs)?;
        let mut sorted = points;
        sorted.sort_by_key(|p| p.page);
        let n = sorted.len() as u64;
        let samples = self.ctx.buffer_from("atlas samples", &sorted)?;
        let colors = Buffer::new(&self.ctx, "atlas colours", BufferDesc::storage(n * 16))?;
        let capacity = self.slot_page.len();
        let mut start = 0usize;
        while start < sorted.len() {
            // The longest run of samples whose distinct tiles fit the cache.
            let mut pages: Vec<u32> = Vec::new();
            let mut end = start;
            while end < sorted.len() {
                let page = sorted[end].page;
                if pages.last() != Some(&page) {
                    if pages.len() == capacity {
                        break;
                    }
                    pages.push(page);
                }
                end += 1;
            }
            self.make_resident(&pages)?;
            if self.table_dirty {
                self.ctx.upload(&self.page_table, 0, &self.table)?;
                self.table_dirty = false;
            }
            let group = atlas_sample::Push {
                first: start as u32,
                count: (end - start) as u32,
                ..push
            };
            let groups = group.count.div_ceil(WORKGROUP).min(MAX_GROUPS);
            self.ctx.submit(|rec| {
                rec.run(
                    &self.pipeline,
                    &atlas_sample::Bindings {
                        page_table: self.page_table.bind(),
                        texels: self.texels.bind(),
                        samples: samples.bind(),
                        colors: colors.bind(),
                    },
                    &group,
                    [groups, 1, 1],
                )
            })?;
            start = end;
        }
        Ok(colors)
    }

    /// Gives each page a slot, evicting the least recently used pages outside `pages`, and
    /// uploads the missing tiles through the staging buffer.
    fn make_resident(&mut self, pages: &[u32]) -> Result<()> {
        self.tick += 1;
        let tick = self.tick;
        let mut missing = Vec::new();
        for &page in pages {
            match self.table[page as usize] {
                0 => missing.push(page),
                slot => {
                    self.last_used[slot as usize - 1] = tick;
                    self.stats.hits += 1;
                }
            }
        }
        let mut fills = Vec::with_capacity(missing.len());
        for &page in &missing {
            let slot = (0..self.slot_page.len())
                .filter(|&s| self.last_used[s] < tick)
                .min_by_key(|&s| (self.slot_page[s].is_some(), self.last_used[s]))
                .ok_or_else(|| {
                    Error::InvalidInput("a group needs more tiles than the cache holds".into())
                })?;
            if let Some(old) = self.slot_page[slot] {
                self.table[old as usize] = 0;
            }
            self.slot_page[slot] = Some(page);
            self.last_used[slot] = tick;
            self.table[page as usize] = slot as u32 + 1;
            fills.push((page, slot));
            self.stats.misses += 1;
        }
        if !fills.is_empty() {
            self.table_dirty = true;
        }
        let mut words = Vec::new();
        for chunk in fills.chunks(self.staging_slots) {
            for (k, &(page, _)) in chunk.iter().enumerate() {
                let (level, tx, ty) = self.page_coords(page);
                gpu_texels(&self.atlas, level, tx, ty, &mut words)?;
                self.ctx
                    .upload(&self.staging, k as u64 * self.slot_bytes, &words)?;
                self.atlas.release_tile(level, tx, ty)?;
            }
            self.ctx.submit(|rec| {
                for (k, &(_, slot)) in chunk.iter().enumerate() {
                    rec.copy_buffer(
                        &self.staging,
                        k as u64 * self.slot_bytes,
                        &self.texels,
                        slot as u64 * self.slot_bytes,
                        self.slot_bytes,
                    )?;
                }
                Ok(())
            })?;
            self.stats.uploaded_bytes += chunk.len() as u64 * self.slot_bytes;
        }
        Ok(())
    }

    /// (level, tx, ty) of a page.
    fn page_coords(&self, page: u32) -> (u32, u32, u32) {
        let levels = self.atlas.levels();
        let level = levels
            .iter()
            .rposition(|l| l.first_tile <= page as u64)
            .unwrap_or(0);
        let l = &levels[level];
        let local = (page as u64 - l.first_tile) as u32;
        (level as u32, local % l.tiles_x, local / l.tiles_x)
    }
}
