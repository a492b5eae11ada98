//! The encoding: per-region multi-resolution hash grids (instant-ngp) and their level schedule.

use serde::{Deserialize, Serialize};

use super::{round4, FieldConfig};

/// The part of a hash grid's shape that may differ between regions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegionGrid {
    /// Cells of the finest level along u and v: a texture's width and height, one cell per
    /// texel, so that on a non-square texture both axes' vertices are its texel centres.
    pub finest: [u32; 2],
    /// log2 of the entries in each hashed level's table (4 to 24); coarse levels that fit
    /// densely take only their vertices.
    pub log2_table: u32,
}

impl RegionGrid {
    /// Cells along the longer side of the finest level a `width`×`height` texture gets: one per
    /// texel, at least `base` (the coarsest level's), at most [`MAX_CELLS`] (its hashed tables
    /// hold far fewer entries anyway).
    pub fn texel_side(width: u32, height: u32, base: u32) -> u32 {
        width.max(height).max(base).min(MAX_CELLS)
    }

    /// A grid of 2^`log2_table`-entry tables whose finest level has `long` cells along a
    /// `width`×`height` texture's longer side and the texture's aspect along the other
    /// (rounded up, at least 2): with `long` the longer side, one cell per texel.
    pub fn in_aspect(width: u32, height: u32, long: u32, log2_table: u32) -> RegionGrid {
        let side = width.max(height).max(1) as u64;
        let finest = [width, height].map(|n| (n as u64 * long as u64).div_ceil(side).max(2) as u32);
        RegionGrid { finest, log2_table }
    }
}

/// One grid level: cells along u and v, first entry, entry count, dense or hashed.
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Level {
    /// Cells along u and v (at least 2 each); the level has a vertex at each cell's centre,
    /// `cells[0] · cells[1]` in all. The kernels read the pair as one `uint`, u in its low
    /// half.
    pub cells: [u16; 2],
    /// First entry of the level's table, counted from the grid's first entry or, in
    /// [`FieldConfig::grid_levels`], from the parameter buffer's start (in entries, not floats).
    pub offset: u32,
    /// Entries in the level's table: every vertex when dense, else the hash table's size.
    pub size: u32,
    /// 1 when the level stores every vertex directly (it fits the table), 0 when it is hashed.
    pub dense: u32,
}

/// The table sizes the kernels take: a level's hash is masked with its power-of-two size.
pub(super) const LOG2_TABLE: std::ops::RangeInclusive<u32> = 4..=24;

/// The most cells a level has along an axis: [`Level::cells`] holds each in 16 bits.
pub const MAX_CELLS: u32 = u16::MAX as u32;

impl FieldConfig {
    /// Region `region`'s grid shape: its `region_grids` entry, or the shared one.
    pub fn region_grid(&self, region: u32) -> RegionGrid {
        self.region_grids
            .get(region as usize)
            .copied()
            .unwrap_or(RegionGrid {
                finest: [self.finest_resolution; 2],
                log2_table: self.log2_table,
            })
    }

    /// instant-ngp's level schedule for one grid: along the finest level's longer axis the
    /// resolutions grow geometrically from the base to the finest, and the shorter axis keeps
    /// the finest level's aspect, so that the finest level is one cell per texel along both;
    /// every axis has at least 2 cells, the fewest vertices a bilinear cell needs. Offsets
    /// count entries from the grid's first.
    pub(super) fn levels_of(&self, grid: RegionGrid) -> Vec<Level> {
        let long = grid.finest[0].max(grid.finest[1]) as f64;
        let scale = if self.levels > 1 {
            (long.ln() - (self.base_resolution as f64).ln()) / (self.levels - 1) as f64
        } else {
            0.0
        };
        let table = 1u64 << grid.log2_table;
        let mut offset = 0u64;
        (0..self.levels)
            .map(|l| {
                let res = ((self.base_resolution as f64) * (scale * l as f64).exp()).round();
                // At the finest level res is the longer side, and res · n / long is n exactly.
                let cells = grid
                    .finest
                    .map(|n| (res * n as f64 / long).round().max(2.0) as u64);
                let vertices = cells[0] * cells[1];
                let dense = vertices <= table;
                let size = if dense { vertices } else { table };
                let level = Level {
                    cells: cells.map(|c| c as u16),
                    offset: offset as u32,
                    size: size as u32,
                    dense: dense as u32,
                };
                offset += size;
                level
            })
            .collect()
    }

    /// Floats of one grid's tables, rounded up to 4 so that the next grid starts aligned.
    pub fn grid_floats(&self, grid: RegionGrid) -> u64 {
        let entries: u64 = self.levels_of(grid).iter().map(|l| l.size as u64).sum();
        round4(entries * self.features as u64)
    }

    /// Every region's levels, region after region: the table the kernels index with
    /// `region * levels + level`. Offsets count entries from the start of the parameter buffer.
    pub fn grid_levels(&self) -> Vec<Level> {
        let mut start = 0u64;
        let mut all = Vec::with_capacity((self.regions * self.levels) as usize);
        for r in 0..self.regions {
            let grid = self.region_grid(r);
            // Each grid's float count is a multiple of 4 and of `features` (1, 2, 4 or 8), so
            // every grid starts on a whole entry.
            let first = start / self.features as u64;
            all.extend(self.levels_of(grid).into_iter().map(|l| Level {
                offset: (first + l.offset as u64) as u32,
                ..l
            }));
            start += self.grid_floats(grid);
        }
        all
    }

    /// The grid a `width`×`height` texture gets when its tables may hold `budget` parameters
    /// per texel: the finest level makes one cell per texel ([`RegionGrid::texel_side`] along
    /// the longer side, the other in its aspect), and the table is the largest, up to
    /// 2^`log2_table`, whose grid stays within `budget`·width·height floats (2^4 if none does).
    /// Past the size at which every level is dense a larger table adds nothing, so the search
    /// stops there.
    pub fn grid_for_texels(&self, width: u32, height: u32, budget: f64) -> RegionGrid {
        let long = RegionGrid::texel_side(width, height, self.base_resolution);
        let limit = budget * width as f64 * height as f64;
        let mut grid = RegionGrid::in_aspect(width, height, long, *LOG2_TABLE.start());
        for log2_table in LOG2_TABLE.start() + 1..=self.log2_table.min(*LOG2_TABLE.end()) {
            let next = RegionGrid { log2_table, ..grid };
            let floats = self.grid_floats(next);
            if floats as f64 > limit || floats == self.grid_floats(grid) {
                break;
            }
            grid = next;
        }
        grid
    }
}
