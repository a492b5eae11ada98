//! Residency: which regions of a field are on the GPU. The whole field (parameters and, when
//! training, Adam's moments) lives in a memory-mapped store on the host; the GPU holds an arena
//! of region grids under a budget, least recently used out, like the G-buffer's chunk cache. A
//! batch's region ids are remapped to the slots their regions sit in, and the kernels' level
//! table points each slot's levels at its grid in the arena, so no buffer ever has to hold the
//! whole field.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use memmap2::MmapMut;

use super::file::Reader;
use super::{round4, Field, FieldConfig, InitValues, Layout, OptimizerState};
use crate::error::{Error, Result};
use crate::gpu::{Buffer, BufferDesc, Context};

/// Arena placements are whole multiples of this many floats: a grid entry is at most 8 floats.
const ALIGN: u64 = 8;

/// A step of a field the arena cannot hold whole loads at most this share of it
/// ([`Resident::choose`]): a wide view's step then costs about what a close view's does.
const LOADS_PER_STEP: u64 = 16;

/// How much of the GPU a field may take, and where its host copy lives.
#[derive(Clone, Debug, PartialEq)]
pub struct Paging {
    /// Bytes of GPU memory for the field's resident parameters, moments and gradients.
    pub gpu_budget: u64,
    /// The largest buffer to bind, in bytes: the device's `maxStorageBufferRange` unless a
    /// smaller one is asked for (tests force paging on small fields with it).
    pub max_binding: Option<u64>,
    /// The file that holds the whole field on the host (created, and truncated); `None` keeps
    /// it in anonymous memory.
    pub store: Option<PathBuf>,
}

impl Default for Paging {
    fn default() -> Self {
        Paging {
            gpu_budget: u64::MAX,
            max_binding: None,
            store: None,
        }
    }
}

/// Where a resident region sits, and what of it the arena holds.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Place {
    slot: u32,
    /// First float of its grid in the arena.
    offset: u64,
    last_used: u64,
    /// Whether its Adam moments are in the arena: a region admitted only to be evaluated
    /// comes without them, a third of the copying (see [`Residency::train`]).
    moments: bool,
    /// Whether the arena's copy has changed since it was loaded or last written back: only
    /// then does its eviction write it back.
    dirty: bool,
}

/// A region moving between the store and the arena: its parameters loaded, or, when `dirty`,
/// its parameters and moments written back (a clean eviction copies nothing). Within one
/// admission no region is loaded and then evicted, so its write-backs may all run before its
/// loads (which may reuse the evicted space).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Move {
    Evict {
        region: u32,
        slot: u32,
        offset: u64,
        dirty: bool,
    },
    Load {
        region: u32,
        slot: u32,
        offset: u64,
    },
}

/// The bookkeeping of an arena of `capacity` floats and `slots` slots: no GPU, so that the
/// policy is tested on its own.
#[derive(Clone, Debug)]
pub(super) struct Residency {
    /// Floats each region's grid takes in the arena.
    sizes: Vec<u64>,
    capacity: u64,
    slots: u32,
    placed: Vec<Option<Place>>,
    slot_free: Vec<bool>,
    tick: u64,
}

impl Residency {
    pub(super) fn new(sizes: Vec<u64>, capacity: u64, slots: u32) -> Self {
        let regions = sizes.len();
        Residency {
            sizes: sizes
                .into_iter()
                .map(|s| s.div_ceil(ALIGN) * ALIGN)
                .collect(),
            capacity,
            slots,
            placed: vec![None; regions],
            slot_free: vec![true; slots as usize],
            tick: 0,
        }
    }

    /// The slot of a resident region.
    pub(super) fn slot(&self, region: u32) -> Option<u32> {
        self.placed[region as usize].map(|p| p.slot)
    }

    /// Every resident region with its slot and arena offset.
    pub(super) fn resident(&self) -> impl Iterator<Item = (u32, u32, u64)> + '_ {
        self.placed
            .iter()
            .enumerate()
            .filter_map(|(r, p)| p.map(|p| (r as u32, p.slot, p.offset)))
    }

    /// Whether every region fits at once.
    pub(super) fn holds_all(&self) -> bool {
        self.sizes.len() <= self.slots as usize && self.sizes.iter().sum::<u64>() <= self.capacity
    }

    /// Consecutive runs of regions that fit the arena together, in region order: what a
    /// sampler that must not thrash draws from in turn.
    pub(super) fn groups(&self) -> Vec<std::ops::Range<u32>> {
        let mut groups = Vec::new();
        let (mut start, mut floats) = (0u32, 0u64);
        for (r, &size) in self.sizes.iter().enumerate() {
            let r = r as u32;
            if r > start && (floats + size > self.capacity || r - start >= self.slots) {
                groups.push(start..r);
                (start, floats) = (r, 0);
            }
            floats += size;
        }
        groups.push(start..self.sizes.len() as u32);
        groups
    }

    /// The samples of `regions` in parts whose regions fit the arena together: one part (every
    /// sample, in order) when they all do, else runs of consecutive region ids.
    pub(super) fn split(&self, regions: &[u32]) -> Vec<Vec<usize>> {
        let mut need: Vec<u32> = regions.to_vec();
        need.sort_unstable();
        need.dedup();
        let floats: u64 = need.iter().map(|&r| self.sizes[r as usize]).sum();
        if floats <= self.capacity && need.len() <= self.slots as usize {
            return vec![(0..regions.len()).collect()];
        }
        let mut part_of = vec![0usize; self.sizes.len()];
        let (mut parts, mut floats, mut count) = (0usize, 0u64, 0u32);
        for &r in &need {
            let size = self.sizes[r as usize];
            if count > 0 && (floats + size > self.capacity || count >= self.slots) {
                parts += 1;
                (floats, count) = (0, 0);
            }
            part_of[r as usize] = parts;
            floats += size;
            count += 1;
        }
        let mut out = vec![Vec::new(); parts + 1];
        for (i, &r) in regions.iter().enumerate() {
            out[part_of[r as usize]].push(i);
        }
        out
    }

    /// The regions of `regions` (one entry per sample) a step trains when the arena cannot hold
    /// the whole field and they do not fit it together, or would load more than `loads` floats
    /// of grids; `None` when they fit within that, or when none fits the arena at all (which
    /// [`Residency::admit`] then refuses, naming the flags). The most-sampled are taken first,
    /// each if it fits beside those taken, and one not resident only while the grids newly
    /// loaded stay within `loads` floats (the first is taken whatever it loads, so that a step
    /// always trains something); the result is in region order. Unless the arena has to be laid
    /// out afresh around its scattered residents (see [`Residency::admit`]), a wide view of a
    /// scene far larger than the arena so copies a bounded amount a step, however many regions
    /// it sees: the regions it leaves out cover few of its pixels each, and closer views train
    /// them.
    pub(super) fn choose(&self, regions: &[u32], loads: u64) -> Option<Vec<u32>> {
        if self.holds_all() {
            return None;
        }
        let mut sorted = regions.to_vec();
        sorted.sort_unstable();
        let mut counts: Vec<(u32, usize)> = Vec::new();
        for r in sorted {
            match counts.last_mut() {
                Some((last, n)) if *last == r => *n += 1,
                _ => counts.push((r, 1)),
            }
        }
        let floats: u64 = counts.iter().map(|&(r, _)| self.sizes[r as usize]).sum();
        let new: u64 = (counts.iter())
            .filter(|&&(r, _)| self.placed[r as usize].is_none())
            .map(|&(r, _)| self.sizes[r as usize])
            .sum();
        if floats <= self.capacity && counts.len() <= self.slots as usize && new <= loads {
            return None;
        }
        counts.sort_by_key(|&(r, n)| (std::cmp::Reverse(n), r));
        let (mut taken, mut used, mut loaded) = (Vec::new(), 0u64, 0u64);
        for (r, _) in counts {
            let size = self.sizes[r as usize];
            let load = if self.placed[r as usize].is_some() {
                0
            } else {
                size
            };
            if used + size <= self.capacity
                && taken.len() < self.slots as usize
                && (loaded + load <= loads || taken.is_empty())
            {
                taken.push(r);
                used += size;
                loaded += load;
            }
        }
        taken.sort_unstable();
        (!taken.is_empty()).then_some(taken)
    }

    /// Makes `regions` (any order, repeats allowed) resident and returns the moves that do it.
    pub(super) fn admit(&mut self, regions: &[u32]) -> Result<Vec<Move>> {
        self.tick += 1;
        let mut need: Vec<u32> = regions.to_vec();
        need.sort_unstable();
        need.dedup();
        let floats: u64 = need.iter().map(|&r| self.sizes[r as usize]).sum();
        if floats > self.capacity || need.len() > self.slots as usize {
            return Err(Error::Unsupported(format!(
                "one batch sees {} regions with {} MiB of grids, but the GPU holds {} regions \
                 and {} MiB of grids at once; lower --log2-table or --grid-levels, or (stylize) \
                 raise --gpu-budget-mib or lower --field-budget",
                need.len(),
                (floats * 4) >> 20,
                self.slots,
                (self.capacity * 4) >> 20
            )));
        }
        for &r in &need {
            if let Some(p) = &mut self.placed[r as usize] {
                p.last_used = self.tick;
            }
        }
        let mut moves = Vec::new();
        for &r in &need {
            if self.placed[r as usize].is_some() {
                continue;
            }
            loop {
                if let Some(place) = self.find_space(self.sizes[r as usize]) {
                    self.place(r, place, &mut moves);
                    break;
                }
                match self.least_recent() {
                    Some(victim) => self.evict(victim, &mut moves),
                    None => {
                        // The batch fits but not around its own scattered regions: write
                        // them all back and lay the batch out from the start. One this call
                        // placed holds nothing yet: its load is dropped, since writing back
                        // an arena its load has not filled would overwrite its store.
                        for &n in &need {
                            let Some(p) = self.placed[n as usize] else {
                                continue;
                            };
                            let here = (moves.iter()).position(
                                |m| matches!(*m, Move::Load { region, .. } if region == n),
                            );
                            match here {
                                Some(i) => {
                                    moves.remove(i);
                                    self.placed[n as usize] = None;
                                    self.slot_free[p.slot as usize] = true;
                                }
                                None => self.evict(n, &mut moves),
                            }
                        }
                        let mut offset = 0;
                        for (slot, &n) in need.iter().enumerate() {
                            let place = Place {
                                slot: slot as u32,
                                offset,
                                last_used: self.tick,
                                moments: false,
                                dirty: false,
                            };
                            offset += self.sizes[n as usize];
                            self.place(n, place, &mut moves);
                        }
                        return Ok(moves);
                    }
                }
            }
        }
        Ok(moves)
    }

    fn place(&mut self, region: u32, place: Place, moves: &mut Vec<Move>) {
        self.slot_free[place.slot as usize] = false;
        self.placed[region as usize] = Some(place);
        moves.push(Move::Load {
            region,
            slot: place.slot,
            offset: place.offset,
        });
    }

    fn evict(&mut self, region: u32, moves: &mut Vec<Move>) {
        let p = self.placed[region as usize]
            .take()
            .expect("only resident regions are evicted");
        self.slot_free[p.slot as usize] = true;
        moves.push(Move::Evict {
            region,
            slot: p.slot,
            offset: p.offset,
            dirty: p.dirty,
        });
    }

    /// Marks resident `regions` (any order, repeats allowed) as about to be trained: dirty
    /// from now until written back. Returns those whose moments are not in the arena yet,
    /// each once, with its slot and offset: the caller loads them.
    pub(super) fn train(&mut self, regions: &[u32]) -> Vec<(u32, u32, u64)> {
        let mut need = Vec::new();
        for &r in regions {
            let p = self.placed[r as usize]
                .as_mut()
                .expect("only resident regions are trained");
            if !p.moments {
                need.push((r, p.slot, p.offset));
            }
            (p.moments, p.dirty) = (true, true);
        }
        need
    }

    /// Every dirty resident region with its slot and arena offset: what a write-back that
    /// keeps them resident copies, before [`Residency::clean`].
    pub(super) fn dirty(&self) -> Vec<(u32, u32, u64)> {
        (self.placed.iter().enumerate())
            .filter_map(|(r, p)| p.filter(|p| p.dirty).map(|p| (r as u32, p.slot, p.offset)))
            .collect()
    }

    /// Marks every resident region clean, once their write-back has succeeded (a failed one
    /// leaves them dirty, so that nothing is evicted unwritten).
    pub(super) fn clean(&mut self) {
        self.placed
            .iter_mut()
            .flatten()
            .for_each(|p| p.dirty = false);
    }

    /// The resident region used longest ago, outside the batch being admitted.
    fn least_recent(&self) -> Option<u32> {
        self.placed
            .iter()
            .enumerate()
            .filter_map(|(r, p)| p.filter(|p| p.last_used < self.tick).map(|p| (p, r)))
            .min_by_key(|(p, _)| p.last_used)
            .map(|(_, r)| r as u32)
    }

    /// A free slot and the first gap of `size` floats in the arena, if both exist.
    fn find_space(&self, size: u64) -> Option<Place> {
        let slot = self.slot_free.iter().position(|&f| f)? as u32;
        let mut taken: Vec<(u64, u64)> = self
            .placed
            .iter()
            .enumerate()
            .filter_map(|(r, p)| p.map(|p| (p.offset, p.offset + self.sizes[r])))
            .collect();
        taken.sort_unstable();
        let mut at = 0;
        for (start, end) in taken {
            if start >= at + size {
                break;
            }
            at = at.max(end);
        }
        (at + size <= self.capacity).then_some(Place {
            slot,
            offset: at,
            last_used: self.tick,
            moments: false,
            dirty: false,
        })
    }
}

/// Which of Adam's moments a field read from a file trains with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Moments {
    /// None: the field is evaluated, not trained.
    None,
    /// The file's, or zero (a new optimizer's) if it has none.
    FromFile,
}

/// Floats a store fills before it drops their pages: 4 MiB.
const PIECE: usize = 1 << 20;

/// The host copy of a whole field: parameters, then Adam's m and v when training, in the
/// field's own layout, in a memory-mapped file (or anonymous memory) so that the OS pages it.
struct Store {
    map: MmapMut,
    n: usize,
    /// The file behind the map, if one backs it: then pages done with can leave the process
    /// (see [`Store::release`]), where anonymous pages would lose their contents, and paging
    /// reads and writes it directly ([`Store::read_at`]).
    file: Option<(std::fs::File, PathBuf)>,
}

impl Store {
    fn new(field: &Field, moments: bool, path: Option<&Path>) -> Result<Self> {
        let mut store = Store::zeros(field.params.len(), moments, path)?;
        store.array_mut(0).copy_from_slice(&field.params);
        if moments {
            if let Some(o) = &field.optimizer {
                store.array_mut(1).copy_from_slice(&o.m);
                store.array_mut(2).copy_from_slice(&o.v);
            }
        }
        store.release(0, store.map.len());
        Ok(store)
    }

    /// A store filled from a `.field` file a piece at a time, each piece's pages dropped once
    /// written, so that the host never holds the whole field. Moments the file has and the
    /// store does not take are read (for the checksum) and dropped; moments the file lacks
    /// start at zero, as a new optimizer's do.
    fn read(file: &mut Reader<'_>, moments: Moments, path: Option<&Path>) -> Result<Self> {
        let n = file.floats();
        let mut store = Store::zeros(n, moments != Moments::None, path)?;
        let in_file = if file.step().is_some() { 3 } else { 1 };
        let mut scratch = Vec::new();
        for i in 0..in_file {
            for at in (0..n).step_by(PIECE) {
                let len = PIECE.min(n - at);
                if i == 0 || moments == Moments::FromFile {
                    file.read(&mut store.array_mut(i)[at..at + len])?;
                    store.release((i * n + at) * 4, len * 4);
                } else {
                    scratch.resize(len, 0.0);
                    file.read(&mut scratch)?;
                }
            }
        }
        Ok(store)
    }

    /// A store holding a new field's initialisation ([`Field::init`]), made a piece at a time
    /// with each piece's pages dropped once written; its moments (when it has them) are zero.
    fn init(config: &FieldConfig, seed: u64, moments: bool, path: Option<&Path>) -> Result<Self> {
        let n = config.layout().total as usize;
        let mut store = Store::zeros(n, moments, path)?;
        let mut values = InitValues::new(config, seed);
        for at in (0..n).step_by(PIECE) {
            let len = PIECE.min(n - at);
            values.fill(&mut store.array_mut(0)[at..at + len]);
            store.release(at * 4, len * 4);
        }
        Ok(store)
    }

    /// A store of `n` floats an array, all zero.
    fn zeros(n: usize, moments: bool, path: Option<&Path>) -> Result<Self> {
        let arrays = if moments { 3 } else { 1 };
        let bytes = (n * arrays * 4).max(4);
        let (map, file) = match path {
            Some(path) => {
                let file = std::fs::OpenOptions::new()
                    .read(true)
                    .write(true)
                    .create(true)
                    .truncate(true)
                    .open(path)
                    .map_err(|e| Error::io(path, e))?;
                file.set_len(bytes as u64).map_err(|e| Error::io(path, e))?;
                // SAFETY: the file was just created for this store and nothing else maps it.
                let map = unsafe { MmapMut::map_mut(&file) }.map_err(|e| Error::io(path, e))?;
                (map, Some((file, path.to_path_buf())))
            }
            None => {
                let map = MmapMut::map_anon(bytes);
                (map.map_err(|e| Error::io(Path::new("<anon>"), e))?, None)
            }
        };
        Ok(Store { map, n, file })
    }

    /// Fills `out` from array `i`'s bytes from `at` on. Where a file backs the store it is
    /// read directly, not through the map: paging through the map faulted every page into the
    /// process (and dirtied it page by page on the way back), which `perf` put at most of the
    /// kernel's 17 % of a step that pages hundreds of regions (README, "Benchmarks"). Linux
    /// keeps the two coherent: the map and the file share the page cache.
    fn read_at(&self, i: usize, at: u64, out: &mut [u8]) -> Result<()> {
        let start = (i * self.n * 4) as u64 + at;
        match &self.file {
            Some((file, path)) => std::os::unix::fs::FileExt::read_exact_at(file, out, start)
                .map_err(|e| Error::io(path, e)),
            None => {
                out.copy_from_slice(&self.map[start as usize..start as usize + out.len()]);
                Ok(())
            }
        }
    }

    /// Writes `bytes` into array `i` from byte `at` on, through the file where one backs the
    /// store (see [`Store::read_at`]).
    fn write_at(&mut self, i: usize, at: u64, bytes: &[u8]) -> Result<()> {
        let start = (i * self.n * 4) as u64 + at;
        match &self.file {
            Some((file, path)) => std::os::unix::fs::FileExt::write_all_at(file, bytes, start)
                .map_err(|e| Error::io(path, e)),
            None => {
                self.map[start as usize..start as usize + bytes.len()].copy_from_slice(bytes);
                Ok(())
            }
        }
    }

    /// Drops the pages of bytes `at..at + len` from the process once a pass over the map
    /// (filling the store, saving or downloading it) is done with them: they stay in the file
    /// (and the page cache) and fault back in when next needed, so the host's resident memory
    /// does not grow with the field.
    fn release(&self, at: usize, len: usize) {
        const PAGE: usize = 4096;
        let start = at / PAGE * PAGE;
        let end = (at + len).div_ceil(PAGE) * PAGE;
        let end = end.min(self.map.len());
        if self.file.is_none() || start >= end {
            return;
        }
        // SAFETY: a shared file mapping refills dropped pages from the file, which holds
        // everything written so far, so no contents change, and a slice of the map borrowed
        // across this call (a checkpoint being written from it) reads the same values.
        // A failure only leaves the pages resident, so it is not an error.
        let _ = unsafe {
            self.map
                .unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, start, end - start)
        };
    }

    fn array(&self, i: usize) -> &[f32] {
        &bytemuck::cast_slice(&self.map[..])[i * self.n..(i + 1) * self.n]
    }

    fn array_mut(&mut self, i: usize) -> &mut [f32] {
        let n = self.n;
        &mut bytemuck::cast_slice_mut(&mut self.map[..])[i * n..(i + 1) * n]
    }
}

/// The GPU side of a paged field: the arena's parameters (and moments), its level table, and
/// the store behind them.
pub(super) struct Resident {
    ctx: Arc<Context>,
    pub(super) config: FieldConfig,
    /// The whole field's layout, as the store holds it.
    full: Layout,
    /// The arena's layout: grids up to `mlp_offset`, then the slots' MLPs. The kernels take it.
    pub(super) arena: Layout,
    /// First float of each region's grid in the store.
    grid_start: Vec<u64>,
    residency: Residency,
    store: Store,
    pub(super) levels: Buffer,
    pub(super) params: Buffer,
    /// Adam's m and v over the arena, when training.
    pub(super) moments: Option<(Buffer, Buffer)>,
}

impl Resident {
    /// Sizes the arena: the whole field if it fits, else the largest that `paging` allows.
    /// `per_float` is how many floats of GPU memory each arena parameter costs (itself, and a
    /// gradient and two moments when training).
    pub(super) fn new(
        ctx: &Arc<Context>,
        field: &Field,
        moments: bool,
        per_float: u64,
        paging: &Paging,
    ) -> Result<Self> {
        field.config.validate()?;
        let store = Store::new(field, moments, paging.store.as_deref())?;
        Resident::over(ctx, field.config.clone(), store, moments, per_float, paging)
    }

    /// Like [`Resident::new`], a new field initialised straight into the store
    /// ([`Field::init`]'s values).
    pub(super) fn init(
        ctx: &Arc<Context>,
        config: FieldConfig,
        seed: u64,
        moments: bool,
        per_float: u64,
        paging: &Paging,
    ) -> Result<Self> {
        config.validate()?;
        let store = Store::init(&config, seed, moments, paging.store.as_deref())?;
        Resident::over(ctx, config, store, moments, per_float, paging)
    }

    /// Like [`Resident::new`], the field read from a `.field` file straight into the store;
    /// returns Adam's step too (0 unless the file has moments and they are taken).
    pub(super) fn read(
        ctx: &Arc<Context>,
        path: &Path,
        moments: Moments,
        per_float: u64,
        paging: &Paging,
    ) -> Result<(Self, u64)> {
        let mut file = Reader::open(path)?;
        let config = file.config().clone();
        let step = match moments {
            Moments::FromFile => file.step().unwrap_or(0),
            Moments::None => 0,
        };
        let store = Store::read(&mut file, moments, paging.store.as_deref())?;
        file.finish()?;
        let train = moments != Moments::None;
        let resident = Resident::over(ctx, config, store, train, per_float, paging)?;
        Ok((resident, step))
    }

    /// The same field for inference: written back to its store, its GPU buffers freed, and a
    /// parameters-only arena sized under `paging` over the same store, so that no copy of the
    /// whole field is ever made on the host.
    pub(super) fn into_inference(mut self, paging: &Paging) -> Result<Resident> {
        self.write_back()?;
        let Resident {
            ctx,
            config,
            store,
            levels,
            params,
            moments,
            ..
        } = self;
        // Freed before the new arena is allocated: the GPU (on lavapipe, the process) never
        // holds both.
        drop((levels, params, moments));
        Resident::over(&ctx, config, store, false, 1, paging)
    }

    /// A resident view of `store` (see [`Resident::new`]).
    fn over(
        ctx: &Arc<Context>,
        config: FieldConfig,
        store: Store,
        moments: bool,
        per_float: u64,
        paging: &Paging,
    ) -> Result<Self> {
        let full = config.layout();
        let sizes: Vec<u64> = (0..config.regions)
            .map(|r| config.grid_floats(config.region_grid(r)))
            .collect();
        let grid_start: Vec<u64> = sizes
            .iter()
            .scan(0u64, |at, &s| {
                let start = *at;
                *at += s;
                Some(start)
            })
            .collect();
        let info = ctx.info();
        let max_binding = paging
            .max_binding
            .unwrap_or(info.max_storage_buffer_range)
            .min(info.max_storage_buffer_range);
        let fit = info.max_uniform_buffer_range / (full.mlp_size as u64 * 4);
        if fit == 0 {
            return Err(Error::Unsupported(format!(
                "one MLP takes {} KiB but {} holds at most {} KiB in a uniform block; use \
                 fewer --layers or a smaller --width",
                (full.mlp_size as u64 * 4).div_ceil(1024),
                info.name,
                info.max_uniform_buffer_range / 1024
            )));
        }
        // Per-region MLPs follow their regions into slots, all in one uniform block.
        let slots = if config.mlp_per_region {
            fit.min(config.regions as u64) as u32
        } else {
            config.regions
        };
        let mlp_sets = if config.mlp_per_region { slots } else { 1 } as u64;
        let mlp_floats = mlp_sets * full.mlp_size as u64;
        let limit = (max_binding / 4).min(paging.gpu_budget / (4 * per_float.max(1)));
        let all: u64 = sizes.iter().map(|s| s.div_ceil(ALIGN) * ALIGN).sum();
        let capacity = all.min(limit.saturating_sub(mlp_floats + 64) / 64 * 64);
        let mlp_offset = capacity.div_ceil(64) * 64;
        let arena = Layout {
            mlp_offset: mlp_offset as u32,
            mlp_size: full.mlp_size,
            mlp_stride: full.mlp_stride,
            total: round4(mlp_offset + mlp_floats) as u32,
        };
        let residency = Residency::new(sizes, capacity, slots);
        // Bound as storage (grids) and as a uniform block (MLPs).
        let desc = BufferDesc::storage(arena.total as u64 * 4)
            .with_usage(ash::vk::BufferUsageFlags::UNIFORM_BUFFER);
        let params = Buffer::new(ctx, "field params", desc)?;
        let moments = if moments {
            let zeros = vec![0.0f32; arena.total as usize];
            Some((
                ctx.buffer_from("adam m", &zeros)?,
                ctx.buffer_from("adam v", &zeros)?,
            ))
        } else {
            None
        };
        let levels = Buffer::new(
            ctx,
            "field levels",
            BufferDesc::storage(slots as u64 * config.levels as u64 * 16),
        )?;
        let mut resident = Resident {
            ctx: ctx.clone(),
            config,
            full,
            arena,
            grid_start,
            residency,
            store,
            levels,
            params,
            moments,
        };
        // The shared MLP is always resident.
        if !resident.config.mlp_per_region {
            let (at, len) = (full.mlp_offset as u64, full.mlp_size as u64);
            resident.transfer(Transfer::Load, Arrays::All, &[(at, mlp_offset, len)])?;
        }
        Ok(resident)
    }

    /// Whether the whole field is on the GPU once every region has been seen.
    pub(super) fn holds_all(&self) -> bool {
        self.residency.holds_all()
    }

    /// The samples of `regions` in parts that fit on the GPU one at a time.
    pub(super) fn split(&self, regions: &[u32]) -> Vec<Vec<usize>> {
        self.residency.split(regions)
    }

    /// The regions of a batch a step trains when they do not all fit on the GPU together
    /// ([`Residency::choose`]), with at most a sixteenth of the arena newly loaded a step.
    pub(super) fn choose(&self, regions: &[u32]) -> Option<Vec<u32>> {
        self.residency
            .choose(regions, self.residency.capacity / LOADS_PER_STEP)
    }

    /// Runs of consecutive regions that fit on the GPU together.
    pub(super) fn groups(&self) -> Vec<std::ops::Range<u32>> {
        self.residency.groups()
    }

    /// Makes `regions` resident (writing back what makes room and has changed) and returns
    /// each one's slot; with `train`, their moments too, and they count as changed from now.
    /// A region evaluated and evicted again, as most of a wide view's regions in a large scene
    /// are, so costs one copy of its parameters and none back.
    pub(super) fn admit(&mut self, regions: &[u32], train: bool) -> Result<Vec<u32>> {
        let moves = self.residency.admit(regions)?;
        // Write-backs first, as one batch: a load may reuse an evicted region's space.
        let (mut evicted, mut loaded) = (Vec::new(), Vec::new());
        for m in moves {
            match m {
                Move::Evict {
                    region,
                    slot,
                    offset,
                    dirty,
                } => {
                    if dirty {
                        evicted.push((region, slot, offset))
                    }
                }
                Move::Load {
                    region,
                    slot,
                    offset,
                } => loaded.push((region, slot, offset)),
            }
        }
        self.transfer(Transfer::WriteBack, Arrays::All, &self.spans(&evicted))?;
        self.transfer(Transfer::Load, Arrays::Params, &self.spans(&loaded))?;
        if train && self.moments.is_some() {
            let need = self.residency.train(regions);
            self.transfer(Transfer::Load, Arrays::Moments, &self.spans(&need))?;
        }
        let tables: Vec<(u64, Vec<_>)> = (loaded.iter())
            .map(|&(region, slot, offset)| {
                let first = offset / self.config.features as u64;
                let mut levels = self.config.levels_of(self.config.region_grid(region));
                for l in &mut levels {
                    l.offset = (first + l.offset as u64) as u32;
                }
                (slot as u64 * self.config.levels as u64 * 16, levels)
            })
            .collect();
        let parts: Vec<(u64, &[_])> = tables.iter().map(|(at, l)| (*at, &l[..])).collect();
        self.ctx.upload_parts(&self.levels, &parts)?;
        Ok(regions
            .iter()
            .map(|&r| self.residency.slot(r).expect("admitted above"))
            .collect())
    }

    /// What moving `(region, slot, arena offset)`s copies: `(store float, arena float,
    /// floats)` of each one's grid and, with per-region MLPs, its MLP.
    fn spans(&self, regions: &[(u32, u32, u64)]) -> Vec<(u64, u64, u64)> {
        let mlp = self.full.mlp_size as u64;
        let mut spans = Vec::new();
        for &(region, slot, offset) in regions {
            let size = self.config.grid_floats(self.config.region_grid(region));
            spans.push((self.grid_start[region as usize], offset, size));
            if self.config.mlp_per_region {
                spans.push((
                    self.full.mlp_offset as u64 + region as u64 * mlp,
                    self.arena.mlp_offset as u64 + slot as u64 * mlp,
                    mlp,
                ));
            }
        }
        spans
    }

    /// Copies every paged array's `(store float, arena float, floats)` spans between the
    /// store and the arena, straight between the store's file and the device's memory where
    /// both allow ([`Store::read_at`], [`Context::upload_with`]): one batch of copies per
    /// array, however many spans (each submission waits on a fence, and a step may page
    /// hundreds of regions).
    fn transfer(&mut self, how: Transfer, arrays: Arrays, spans: &[(u64, u64, u64)]) -> Result<()> {
        if spans.is_empty() {
            return Ok(());
        }
        let mut buffers = vec![(0, &self.params)];
        if let Some((m, v)) = &self.moments {
            buffers.extend([(1, m), (2, v)]);
        }
        buffers.retain(|&(i, _)| match arrays {
            Arrays::All => true,
            Arrays::Params => i == 0,
            Arrays::Moments => i > 0,
        });
        let arena: Vec<(u64, u64)> = (spans.iter())
            .map(|&(_, offset, len)| (offset * 4, len * 4))
            .collect();
        let store = &mut self.store;
        for (i, buffer) in buffers {
            let at = |k: usize, within: u64| spans[k].0 * 4 + within;
            match how {
                Transfer::Load => self.ctx.upload_with(buffer, &arena, |k, within, out| {
                    store.read_at(i, at(k, within), out)
                })?,
                Transfer::WriteBack => self.ctx.readback_with(buffer, &arena, |k, within, b| {
                    store.write_at(i, at(k, within), b)
                })?,
            }
        }
        Ok(())
    }

    /// Writes every resident region that has changed (and the shared MLP) back to the store,
    /// keeping them resident.
    fn write_back(&mut self) -> Result<()> {
        let changed = self.residency.dirty();
        let mut spans = self.spans(&changed);
        if !self.config.mlp_per_region {
            let (full, arena) = (self.full, self.arena);
            spans.push((
                full.mlp_offset as u64,
                arena.mlp_offset as u64,
                full.mlp_size as u64,
            ));
        }
        self.transfer(Transfer::WriteBack, Arrays::All, &spans)?;
        self.residency.clean();
        Ok(())
    }

    /// The whole field as it stands, with Adam's moments at step `step` when training.
    pub(super) fn download(&mut self, step: u64) -> Result<Field> {
        self.write_back()?;
        let optimizer = self.moments.is_some().then(|| OptimizerState {
            step,
            m: self.store.array(1).to_vec(),
            v: self.store.array(2).to_vec(),
        });
        let field = Field {
            config: self.config.clone(),
            params: self.store.array(0).to_vec(),
            optimizer,
        };
        self.store.release(0, self.store.map.len());
        Ok(field)
    }

    /// Writes the whole field as it stands, with Adam's moments at step `step` when it trains
    /// and `moments` asks for them, to a `.field` file straight from the store: no copy of the
    /// field is made, and the store's pages leave the process as they are written.
    pub(super) fn save(&mut self, step: u64, moments: bool, path: &Path) -> Result<()> {
        self.write_back()?;
        let moments = moments && self.moments.is_some();
        let arrays: Vec<&[f32]> = if moments {
            (0..3).map(|i| self.store.array(i)).collect()
        } else {
            vec![self.store.array(0)]
        };
        let step = moments.then_some(step);
        let (store, n) = (&self.store, self.store.n);
        super::file::save_arrays(&self.config, step, &arrays, path, &mut |i, floats| {
            store.release((i * n + floats.start) * 4, floats.len() * 4)
        })
    }

    /// An arena-sized array (gradients) in the whole field's layout: resident regions and
    /// MLPs carry their values, everything else is zero.
    pub(super) fn to_field_layout(&self, arena: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; self.full.total as usize];
        let mut copy = |at: u64, offset: u64, len: u64| {
            let (at, offset, len) = (at as usize, offset as usize, len as usize);
            out[at..at + len].copy_from_slice(&arena[offset..offset + len]);
        };
        let mlp = self.full.mlp_size as u64;
        for (region, slot, offset) in self.residency.resident() {
            let size = self.config.grid_floats(self.config.region_grid(region));
            copy(self.grid_start[region as usize], offset, size);
            if self.config.mlp_per_region {
                copy(
                    self.full.mlp_offset as u64 + region as u64 * mlp,
                    self.arena.mlp_offset as u64 + slot as u64 * mlp,
                    mlp,
                );
            }
        }
        if !self.config.mlp_per_region {
            copy(
                self.full.mlp_offset as u64,
                self.arena.mlp_offset as u64,
                mlp,
            );
        }
        out
    }
}

#[derive(Clone, Copy)]
enum Transfer {
    Load,
    WriteBack,
}

/// Which of the store's arrays a transfer copies: the parameters and, when training, Adam's
/// moments.
#[derive(Clone, Copy)]
enum Arrays {
    All,
    Params,
    Moments,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn loads(moves: &[Move]) -> Vec<u32> {
        moves
            .iter()
            .filter_map(|m| match *m {
                Move::Load { region, .. } => Some(region),
                Move::Evict { .. } => None,
            })
            .collect()
    }

    fn evictions(moves: &[Move]) -> Vec<u32> {
        moves
            .iter()
            .filter_map(|m| match *m {
                Move::Evict { region, .. } => Some(region),
                Move::Load { .. } => None,
            })
            .collect()
    }

    /// A field of a few more floats than a store's piece, so that filling crosses pieces.
    fn over_a_piece(seed: u64) -> Field {
        let config = FieldConfig {
            levels: 2,
            features: 2,
            log2_table: 18,
            base_resolution: 1024,
            finest_resolution: 2048,
            width: 16,
            hidden_layers: 1,
            ..FieldConfig::default()
        };
        let mut f = Field::init(config, seed).unwrap();
        assert!(f.params.len() > PIECE && !f.params.len().is_multiple_of(PIECE));
        let n = f.params.len();
        f.optimizer = Some(OptimizerState {
            step: 5,
            m: (0..n).map(|i| i as f32 * 1e-6).collect(),
            v: (0..n).map(|i| (n - i) as f32 * 1e-6).collect(),
        });
        f
    }

    #[test]
    fn stores_fill_across_pieces_from_a_file_and_from_the_initialisation() {
        let dir = tempfile::tempdir().unwrap();
        let f = over_a_piece(3);
        let file = dir.path().join("f.field");
        super::super::save(&f, &file).unwrap();
        let o = f.optimizer.as_ref().unwrap();
        let pages = dir.path().join("store");
        for moments in [Moments::None, Moments::FromFile] {
            let mut reader = Reader::open(&file).unwrap();
            let store = Store::read(&mut reader, moments, Some(&pages)).unwrap();
            reader.finish().unwrap();
            assert_eq!(store.array(0), &f.params[..]);
            if moments == Moments::FromFile {
                assert_eq!((store.array(1), store.array(2)), (&o.m[..], &o.v[..]));
            }
        }
        let store = Store::init(&f.config, 3, true, Some(&pages)).unwrap();
        assert_eq!(store.array(0), &f.params[..]);
        assert!(store
            .array(1)
            .iter()
            .chain(store.array(2))
            .all(|&x| x == 0.0));
    }

    #[test]
    fn residency_evicts_the_least_recently_used() {
        // Four regions of 16 floats in an arena of three.
        let mut r = Residency::new(vec![16; 4], 48, 4);
        assert!(!r.holds_all());
        assert_eq!(loads(&r.admit(&[0, 1, 1]).unwrap()), vec![0, 1]);
        assert_eq!(loads(&r.admit(&[2]).unwrap()), vec![2]);
        // 0 was used before 1 and 2 but is used again now, so 1 goes.
        let moves = r.admit(&[0, 3]).unwrap();
        assert_eq!(evictions(&moves), vec![1]);
        assert_eq!(loads(&moves), vec![3]);
        assert_eq!(r.slot(1), None);
        let resident: Vec<u32> = r.resident().map(|(region, ..)| region).collect();
        assert_eq!(resident, vec![0, 2, 3]);
        // Placements never overlap and stay in the arena.
        let mut spans: Vec<(u64, u64)> = r.resident().map(|(_, _, o)| (o, o + 16)).collect();
        spans.sort_unstable();
        assert!(spans.windows(2).all(|w| w[0].1 <= w[1].0));
        assert!(spans.iter().all(|s| s.1 <= 48));
        // Resident regions cost nothing.
        assert!(r.admit(&[3, 2, 0]).unwrap().is_empty());
    }

    #[test]
    fn only_changed_regions_are_written_back_and_moments_come_once() {
        // Three regions of 16 floats in an arena of two.
        let mut r = Residency::new(vec![16; 3], 32, 3);
        let dirty = |moves: &[Move]| -> Vec<(u32, bool)> {
            (moves.iter())
                .filter_map(|m| match *m {
                    Move::Evict { region, dirty, .. } => Some((region, dirty)),
                    Move::Load { .. } => None,
                })
                .collect()
        };
        r.admit(&[0, 1]).unwrap();
        // 0 is trained (its moments come now, once), 1 only evaluated.
        let need: Vec<u32> = r.train(&[0, 0]).iter().map(|n| n.0).collect();
        assert_eq!(need, vec![0]);
        assert!(r.train(&[0]).is_empty(), "its moments are already there");
        // 1 leaves clean (nothing to copy back), then 0 leaves changed.
        assert_eq!(dirty(&r.admit(&[0, 2]).unwrap()), vec![(1, false)]);
        assert_eq!(dirty(&r.admit(&[2, 1]).unwrap()), vec![(0, true)]);
        // A write-back of everything leaves every region clean and resident.
        r.train(&[2]);
        let changed: Vec<u32> = r.dirty().iter().map(|c| c.0).collect();
        assert_eq!(changed, vec![2]);
        r.clean();
        assert!(r.dirty().is_empty());
        // Whichever of 1 and 2 (used at the same tick) makes room, it leaves clean.
        let left = dirty(&r.admit(&[0]).unwrap());
        assert!(left.len() == 1 && !left[0].1, "{left:?}");
        // A region that comes back has lost its moments with its place.
        assert_eq!(r.train(&[0]).len(), 1);
    }

    #[test]
    fn residency_repacks_a_batch_split_by_holes() {
        // Three of 8 in an arena of 32: once 1 leaves, 0 and 2 split the free 16 floats in two
        // holes of 8, neither large enough for 3.
        let mut r = Residency::new(vec![8, 8, 8, 16], 32, 4);
        r.admit(&[0, 1, 2]).unwrap();
        let moves = r.admit(&[0, 2, 3]).unwrap();
        assert_eq!(evictions(&moves), vec![1, 0, 2]);
        let mut loaded = loads(&moves);
        loaded.sort_unstable();
        assert_eq!(loaded, vec![0, 2, 3]);
        let mut spans: Vec<(u64, u64)> = [0, 2, 3]
            .iter()
            .map(|&g| {
                let (_, _, o) = r.resident().find(|&(x, ..)| x == g).unwrap();
                (o, o + r.sizes[g as usize])
            })
            .collect();
        spans.sort_unstable();
        assert!(spans.windows(2).all(|w| w[0].1 <= w[1].0));
        assert!(spans.last().unwrap().1 <= 32);
    }

    #[test]
    fn residency_never_writes_back_a_region_it_loaded_in_the_same_admission() {
        // 4 goes into the last hole of 8; 5 (16) fits only once 0, 2 and 4 are laid out again.
        // 4's arena space was never filled, so it must not be written back over its store.
        let mut r = Residency::new(vec![8, 8, 8, 8, 8, 16], 40, 6);
        r.admit(&[0, 1, 2, 3]).unwrap();
        let moves = r.admit(&[0, 2, 4, 5]).unwrap();
        let mut evicted = evictions(&moves);
        evicted.sort_unstable();
        assert_eq!(evicted, vec![0, 1, 2, 3]);
        let mut loaded = loads(&moves);
        loaded.sort_unstable();
        assert_eq!(loaded, vec![0, 2, 4, 5]);
        for (i, m) in moves.iter().enumerate() {
            if let Move::Load { region, .. } = *m {
                let evicted_later = evictions(&moves[i + 1..]).contains(&region);
                assert!(
                    !evicted_later,
                    "{region} is loaded, then evicted: {moves:?}"
                );
            }
        }
        // The batch is laid out without overlaps inside the arena.
        let mut spans: Vec<(u64, u64)> = (r.resident())
            .map(|(g, _, o)| (o, o + r.sizes[g as usize]))
            .collect();
        spans.sort_unstable();
        assert!(spans.windows(2).all(|w| w[0].1 <= w[1].0));
        assert!(spans.last().unwrap().1 <= 40);
    }

    #[test]
    fn residency_refuses_a_batch_larger_than_the_arena_and_names_flags() {
        let mut r = Residency::new(vec![16; 4], 40, 4);
        let err = r.admit(&[0, 1, 3]).unwrap_err().to_string();
        for flag in [
            "--gpu-budget-mib",
            "--field-budget",
            "--log2-table",
            "--grid-levels",
        ] {
            assert!(err.contains(flag), "{err}");
        }
        let mut slots = Residency::new(vec![8; 4], 1000, 2);
        assert!(slots.admit(&[0, 1, 2]).is_err());
        assert!(slots.admit(&[3, 1]).is_ok());
    }

    #[test]
    fn residency_splits_a_batch_into_parts_that_fit() {
        let r = Residency::new(vec![16, 16, 8, 24, 8], 32, 4);
        assert_eq!(r.split(&[1, 0, 1]), vec![vec![0, 1, 2]]);
        // Regions 0 and 1, then 2 and 3, then 4: each part within 32 floats.
        let parts = r.split(&[4, 0, 3, 1, 2, 0]);
        assert_eq!(parts, vec![vec![1, 3, 5], vec![2, 4], vec![0]]);
        // A region too large for the arena on its own is a part of its own; admitting it
        // reports the flags.
        let big = Residency::new(vec![40, 8], 32, 4);
        assert_eq!(big.split(&[0, 1]), vec![vec![0], vec![1]]);
    }

    #[test]
    fn residency_chooses_the_most_sampled_regions_within_the_arena_and_the_loads() {
        let mut r = Residency::new(vec![16, 16, 8, 24, 8], 32, 4);
        // Regions 0 and 2 fit together: nothing is left out, unless loading both (24 floats)
        // passes the loads.
        assert_eq!(r.choose(&[0, 2, 2, 0], 1000), None);
        assert_eq!(r.choose(&[0, 2, 2, 0], 16), Some(vec![0]));
        // 3 has the most samples, then 1, 4 and 0: 3 and 4 fill the arena (24 + 8), so 1 and 0
        // are left out.
        let batch = [3, 3, 3, 1, 1, 4, 4, 0];
        assert_eq!(r.choose(&batch, 1000), Some(vec![3, 4]));
        // With 8 floats of loads a step, 3 is taken all the same (a step trains something),
        // and then nothing else fits the loads.
        assert_eq!(r.choose(&batch, 8), Some(vec![3]));
        // A region already resident costs no loads.
        r.admit(&[3]).unwrap();
        assert_eq!(r.choose(&batch, 8), Some(vec![3, 4]));
        assert_eq!(r.choose(&batch, 0), Some(vec![3]));
        // A region larger than the arena is never taken; with nothing else, admitting the
        // batch refuses it.
        let big = Residency::new(vec![40, 8, 8], 32, 4);
        assert_eq!(big.choose(&[0, 0, 1], 1000), Some(vec![1]));
        assert_eq!(big.choose(&[0, 0], 1000), None);
        // Slots bound the choice too, and ties go to the lower region id.
        let slots = Residency::new(vec![1; 5], 1000, 2);
        assert_eq!(slots.choose(&[4, 2, 0], 1000), Some(vec![0, 2]));
        // An arena that holds the whole field never leaves a region out: each loads once.
        let all = Residency::new(vec![8; 3], 24, 3);
        assert_eq!(all.choose(&[0, 1, 2], 0), None);
    }

    #[test]
    fn residency_groups_fit_the_arena() {
        let r = Residency::new(vec![16, 16, 8, 24, 8], 32, 4);
        assert_eq!(r.groups(), vec![0..2, 2..4, 4..5]);
        let by_slots = Residency::new(vec![1; 5], 1000, 2);
        assert_eq!(by_slots.groups(), vec![0..2, 2..4, 4..5]);
        let all = Residency::new(vec![16; 3], 48, 3);
        assert!(all.holds_all());
        assert_eq!(all.groups(), vec![0..3]);
    }
}
