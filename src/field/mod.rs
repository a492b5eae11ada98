//! The UV neural texture field (paper §3.2): per-region multi-resolution hash grids and a small
//! MLP, all parameters in one flat buffer.
//!
//! Layout of the flat buffer (f32):
//! `[region 0 grid][region 1 grid]...[MLP 0][MLP 1]...`. A region's grid holds every level's
//! table, level after level, each entry `features` floats. An MLP holds its matrices row-major
//! (`[out][in]`) in order: input→hidden, hidden→hidden (`hidden_layers - 1` of them), hidden→RGB.
//! Every block starts on a 4-float boundary so that GEMMs can bind it directly.
//!
//! The MLP is shared by all regions by default: one decoder keeps colours consistent across
//! region borders, which is where seams would show, and it is what lets a new region start from
//! a decoder that already works. `mlp_per_region` gives each region its own when regions differ
//! so much (say, façades against water) that one small decoder underfits.
//!
//! On the GPU the flat buffer is paged ([`Paging`]): the trainer and the evaluator keep the
//! whole field in a memory-mapped store and only the regions a batch sees in an arena under a
//! budget, so no binding ever has to hold the whole field.

pub mod distill;
mod encoding;
mod file;
mod network;
mod optimizer;
mod resident;
mod trainer;

pub use distill::{
    distill, psnr, DistillConfig, DistillSource, DistillStep, ImageTexels, Psnr, Texel,
};
pub use encoding::{Level, RegionGrid};
pub use file::{load, save};
pub use network::Evaluator;
pub use optimizer::{AdamConfig, AdamKernel};
pub use resident::Paging;
pub use trainer::{check_regions, Batch, Trainer};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use encoding::LOG2_TABLE;
pub use encoding::MAX_CELLS;

/// Everything that fixes the shape of a field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FieldConfig {
    /// Hash-grid levels per region, coarse to fine (instant-ngp's L); 1 to 32.
    pub levels: u32,
    /// Features per grid entry (instant-ngp's F): 1, 2, 4 or 8. `levels × features` is the
    /// MLP's input width.
    pub features: u32,
    /// log2 of the hash table size per level, for every region without its own `region_grids`
    /// entry.
    pub log2_table: u32,
    /// Grid resolution of the coarsest level along a grid's longer axis, in cells; the levels
    /// grow geometrically from it to the finest, the shorter axis in the finest level's aspect.
    pub base_resolution: u32,
    /// Grid resolution of the finest level along both axes, for every region without its own
    /// `region_grids` entry (a square grid).
    pub finest_resolution: u32,
    /// Width of each hidden MLP layer: 16, 32 or 64.
    pub width: u32,
    /// Hidden ReLU layers of the MLP, 1 to 8 (`hidden_layers + 1` matrices, no biases).
    pub hidden_layers: u32,
    /// Regions (textures) the field holds, each with its own grid; at least 1.
    pub regions: u32,
    /// Whether each region has its own MLP; `false` (the default) shares one decoder.
    pub mlp_per_region: bool,
    /// One grid shape per region, when regions differ in size (stylize sizes each from its own
    /// texture, see [`FieldConfig::grid_for_texels`]); empty: every region has
    /// `finest_resolution` and `log2_table`. The level count and features are shared: they set
    /// the MLP's input.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub region_grids: Vec<RegionGrid>,
}

impl Default for FieldConfig {
    fn default() -> Self {
        FieldConfig {
            levels: 16,
            features: 2,
            log2_table: 19,
            base_resolution: 16,
            finest_resolution: 2048,
            width: 64,
            hidden_layers: 2,
            regions: 1,
            mlp_per_region: false,
            region_grids: Vec::new(),
        }
    }
}

/// Where each block of the flat parameter buffer starts, in floats. The grids' blocks are in
/// [`FieldConfig::grid_levels`], whose offsets count from the buffer's start.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layout {
    /// First float of the first MLP, on a 64-float (256-byte) boundary after the grids.
    pub mlp_offset: u32,
    /// Floats of one MLP's matrices, padded to a multiple of 4.
    pub mlp_size: u32,
    /// Floats between per-region MLPs: 0 when the MLP is shared.
    pub mlp_stride: u32,
    /// Floats in the whole buffer, grids, padding and MLPs: the length of `Field::params`.
    pub total: u32,
}

fn round4(x: u64) -> u64 {
    x.div_ceil(4) * 4
}

impl FieldConfig {
    /// The MLP's input width, `levels × features` (the concatenated grid features).
    pub fn input_dim(&self) -> u32 {
        self.levels * self.features
    }

    /// Checks every option and names the one to change.
    pub fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(Error::InvalidInput(msg));
        if ![16, 32, 64].contains(&self.width) {
            return bad(format!(
                "--width {}: the MLP comes in widths 16, 32 and 64",
                self.width
            ));
        }
        if ![1, 2, 4, 8].contains(&self.features) {
            return bad(format!("--features {}: use 1, 2, 4 or 8", self.features));
        }
        if !(1..=32).contains(&self.levels) {
            return bad(format!("--grid-levels {}: use 1 to 32", self.levels));
        }
        if !(1..=8).contains(&self.hidden_layers) {
            return bad(format!(
                "--layers {}: use 1 to 8 hidden layers",
                self.hidden_layers
            ));
        }
        if self.regions == 0 {
            return bad("a field needs at least one region".into());
        }
        if !self.region_grids.is_empty() && self.region_grids.len() != self.regions as usize {
            return bad(format!(
                "{} region grids for a field of {} regions",
                self.region_grids.len(),
                self.regions
            ));
        }
        if !(1..=MAX_CELLS).contains(&self.base_resolution) {
            return bad(format!(
                "--base-resolution {}: use 1 to {MAX_CELLS}",
                self.base_resolution
            ));
        }
        for r in 0..self.regions {
            let g = self.region_grid(r);
            if !LOG2_TABLE.contains(&g.log2_table) {
                return bad(format!("--log2-table {}: use 4 to 24", g.log2_table));
            }
            let [u, v] = g.finest;
            if u.max(v) < self.base_resolution {
                return bad(format!(
                    "grid resolutions {} to {u}x{v}: the finest level's longer side must be at \
                     least the base",
                    self.base_resolution
                ));
            }
            if u.min(v) < 2 {
                return bad(format!(
                    "a finest level of {u}x{v} cells: a bilinear cell needs 2 vertices along \
                     each axis"
                ));
            }
            if u.max(v) > MAX_CELLS {
                return bad(format!(
                    "a finest level of {u}x{v} cells: at most {MAX_CELLS} along an axis"
                ));
            }
        }
        self.layout_checked().map(|_| ())
    }

    fn layout_checked(&self) -> Result<Layout> {
        let grids: u64 = (0..self.regions)
            .map(|r| self.grid_floats(self.region_grid(r)))
            .sum();
        let w = self.width as u64;
        let mlp =
            round4(w * self.input_dim() as u64 + (self.hidden_layers as u64 - 1) * w * w + 3 * w);
        let sets = if self.mlp_per_region {
            self.regions as u64
        } else {
            1
        };
        // MLPs start on a 256-byte boundary so that any device can bind them as a uniform block.
        let mlp_offset = grids.div_ceil(64) * 64;
        let total = mlp_offset + sets * mlp;
        // Indices are 32-bit in the kernels.
        if total > u32::MAX as u64 / 2 {
            return Err(Error::InvalidInput(format!(
                "{total} parameters do not fit 32-bit indexing; lower --log2-table or the region count"
            )));
        }
        Ok(Layout {
            mlp_offset: mlp_offset as u32,
            mlp_size: mlp as u32,
            mlp_stride: if self.mlp_per_region { mlp as u32 } else { 0 },
            total: total as u32,
        })
    }

    /// The parameter layout of a valid configuration.
    pub fn layout(&self) -> Layout {
        self.layout_checked()
            .expect("layout of a configuration that passed validate()")
    }
}

/// Adam's moments and step count, kept with the field so that training resumes exactly.
#[derive(Clone, Debug, PartialEq)]
pub struct OptimizerState {
    /// Adam steps taken so far: the next step is `step + 1` in the bias corrections.
    pub step: u64,
    /// Adam's first moments, one per parameter (`Layout::total` floats).
    pub m: Vec<f32>,
    /// Adam's second moments, one per parameter (`Layout::total` floats).
    pub v: Vec<f32>,
}

/// A field's initial parameters ([`Field::init`]) in storage order, a piece at a time, so that
/// a store can take them without the whole field ever being in memory.
pub(crate) struct InitValues {
    rng: ChaCha8Rng,
    /// (first float, floats, bound) of each run drawn uniform in ±bound, in storage order; the
    /// floats between runs (the MLPs' padding) are 0.
    runs: Vec<(usize, usize, f32)>,
    at: usize,
}

impl InitValues {
    pub(crate) fn new(config: &FieldConfig, seed: u64) -> Self {
        let layout = config.layout();
        let mut runs = vec![(0, layout.mlp_offset as usize, 1e-4)];
        let sets = if config.mlp_per_region {
            config.regions
        } else {
            1
        };
        for s in 0..sets as usize {
            let mut at = layout.mlp_offset as usize + s * layout.mlp_size as usize;
            for (out, inp) in config.mlp_shapes() {
                let (out, inp) = (out as usize, inp as usize);
                runs.push((at, out * inp, (6.0 / (out + inp) as f32).sqrt()));
                at += out * inp;
            }
        }
        InitValues {
            rng: ChaCha8Rng::seed_from_u64(seed),
            runs,
            at: 0,
        }
    }

    /// Writes the next `out.len()` parameters.
    pub(crate) fn fill(&mut self, out: &mut [f32]) {
        let end = self.at + out.len();
        out.fill(0.0);
        for &(start, len, bound) in &self.runs {
            let (from, to) = (start.max(self.at), (start + len).min(end));
            for p in from..to {
                out[p - self.at] = self.rng.gen_range(-bound..bound);
            }
        }
        self.at = end;
    }
}

/// A field's configuration and parameters, on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    /// The shape of the field.
    pub config: FieldConfig,
    /// Every parameter, laid out as [`Layout`] says (see the module docs).
    pub params: Vec<f32>,
    /// Adam's state, to resume training exactly; `None` for a new field, or one saved without
    /// it (a `.field` file whose `optimizer_step` is null).
    pub optimizer: Option<OptimizerState>,
}

impl Field {
    /// Grid features uniform in ±1e-4 and MLP weights uniform in ±sqrt(6/(fan_in+fan_out)), as
    /// tiny-cuda-nn initialises them; deterministic for a seed.
    pub fn init(config: FieldConfig, seed: u64) -> Result<Field> {
        config.validate()?;
        let mut params = vec![0.0f32; config.layout().total as usize];
        InitValues::new(&config, seed).fill(&mut params);
        Ok(Field {
            config,
            params,
            optimizer: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The initialisation as its definition reads: the grids, then each MLP's matrices, one
    /// generator in storage order.
    fn by_definition(config: &FieldConfig, seed: u64) -> Vec<f32> {
        let layout = config.layout();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut params = vec![0.0f32; layout.total as usize];
        for p in &mut params[..layout.mlp_offset as usize] {
            *p = rng.gen_range(-1e-4..1e-4);
        }
        let sets = if config.mlp_per_region {
            config.regions
        } else {
            1
        };
        for s in 0..sets as usize {
            let mut at = layout.mlp_offset as usize + s * layout.mlp_size as usize;
            for (out, inp) in config.mlp_shapes() {
                let n = (out * inp) as usize;
                let bound = (6.0 / (out + inp) as f32).sqrt();
                for p in &mut params[at..at + n] {
                    *p = rng.gen_range(-bound..bound);
                }
                at += n;
            }
        }
        params
    }

    #[test]
    fn grids_a_level_cannot_hold_are_refused_by_name() {
        let ok = FieldConfig {
            levels: 4,
            log2_table: 8,
            finest_resolution: 40,
            width: 16,
            ..FieldConfig::default()
        };
        ok.validate().unwrap();
        let grid = |finest| FieldConfig {
            region_grids: vec![RegionGrid {
                finest,
                log2_table: 8,
            }],
            ..ok.clone()
        };
        grid([40, 2]).validate().unwrap();
        let base = FieldConfig {
            base_resolution: 70_000,
            ..ok.clone()
        };
        for (cfg, needle) in [
            (grid([40, 1]), "2 vertices along each axis"),
            (grid([8, 8]), "at least the base"),
            (grid([70_000, 40]), "at most 65535 along an axis"),
            (base, "--base-resolution 70000: use 1 to 65535"),
        ] {
            let err = cfg.validate().unwrap_err().to_string();
            assert!(err.contains(needle), "{needle}: {err}");
        }
    }

    #[test]
    fn initialisation_in_pieces_is_the_whole_one() {
        for mlp_per_region in [false, true] {
            let config = FieldConfig {
                regions: 3,
                levels: 3,
                log2_table: 7,
                finest_resolution: 40,
                width: 16,
                hidden_layers: 2,
                mlp_per_region,
                ..FieldConfig::default()
            };
            let whole = Field::init(config.clone(), 9).unwrap().params;
            assert_eq!(whole, by_definition(&config, 9));
            // Pieces of awkward sizes that cut the runs anywhere.
            let mut values = InitValues::new(&config, 9);
            let mut pieces = Vec::new();
            for size in [1, 7, 1000, 3, 4099].iter().cycle() {
                if pieces.len() >= whole.len() {
                    break;
                }
                let mut out = vec![f32::NAN; (*size).min(whole.len() - pieces.len())];
                values.fill(&mut out);
                pieces.extend(out);
            }
            assert_eq!(pieces, whole);
        }
    }
}
