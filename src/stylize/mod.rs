//! The main job (paper Fig. 3): a textured scene and a style image (and optionally a text
//! prompt) in, the same scene with stylized baked textures out.
//!
//! 1. Every base-colour texture of the scene becomes a region of one neural texture field,
//!    its hash grid sized from that texture alone (see [`StylizeConfig::field_budget`]).
//! 2. The field is distilled from the textures (L_tex) until a PSNR target or a step budget.
//! 3. Views are planned (pivots, Bezier novel views, progressive levels).
//! 4. Level by level, each step rasterises a view's G-buffer, renders the content view c from
//!    the original textures and the stylized view z from the field, computes
//!    λ_c·L_c + λ_gs·L_gs + λ_ls·L_ls on VGG-19 features against the structure-matched style
//!    patch, with the colour term, λ_pht·L_pht after its warm-up levels, λ_ts·L_clip when a
//!    prompt is given, and the seam term, and pulls dL/dz back into the field (deferred
//!    back-propagation), then takes an Adam step. The background is masked out of the VGG
//!    terms: it has no UVs, so no gradient reaches the field from it.
//! 5. Every region is baked at its texture's resolution (times `texture_scale`), charts padded,
//!    and the scene is written back in its own format with before/after previews.
//!
//! The run checkpoints (field, Adam state, schedule position, loss history) every few minutes
//! and at each stage and level boundary; `resume` continues from the last checkpoint.

pub mod checkpoint;
mod deferred;
mod distill;
pub mod edit;
pub mod mode;
mod optimise;
pub mod patches;
mod previews;
mod seams;
pub mod style;
pub mod text;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::bake::charts::{bake_charts, chart_mask, SeamPoint, SeamTargets};
use crate::bake::lod;
use crate::bake::source::{BakeSource, Detail};
use crate::error::{Error, Result};
use crate::field::{Evaluator, FieldConfig, Paging};
use crate::gpu::profiler::Mark;
use crate::gpu::Context;
use crate::labels;
use crate::labels::scene::{label_scene, ClassMap};
use crate::loss::{LossConfig, StyleKind};
use crate::render::gbuffer::GBufferRenderer;
use crate::render::plan::{plan, PlanConfig};
use crate::render::preview;
use crate::render::sampler::Texels;
use crate::scene::seam::{SeamConfig, SeamGraph};
use crate::scene::texture::RegionTexture;
use crate::scene::RenderScene;
use crate::sky::synth::{synthesize, SkyConfig};
use crate::sky::{valid_width, Panorama, MAX_WIDTH};
use crate::vgg::net::Tap;
use crate::vgg::weights::VggWeights;
use checkpoint::{Checkpoints, Stage, Start, State};
use edit::Edit;
pub use mode::{Init, Mode};
pub use text::TextGuidance;

/// Grid parameters per texel by default: where distillation PSNR against parameters per texel
/// flattens on the measured photographs of smooth content; finely grained ones (weathered
/// wood) keep gaining about 1.6 dB per tripling (README, "How big the field is").
pub const DEFAULT_FIELD_BUDGET: f64 = 1.0;

/// The seam term's weight by default (README, "Seams": against 0 on the tiled city it lowered
/// the baked seam_delta from 3.59 to 3.51 ΔE*ab; larger weights are not measured yet).
pub const DEFAULT_SEAM_WEIGHT: f32 = 1.0;

/// Everything a run can be told. The defaults are the paper's where it gives them.
#[derive(Clone, Debug)]
pub struct StylizeConfig {
    /// Side of the square training views, in pixels.
    pub resolution: u32,
    /// Progressive levels (paper: N = 5).
    pub levels: u32,
    /// Epochs per level: each epoch trains on every planned view of the level once, in an order
    /// shuffled by the seed. The paper trains 20 epochs over its 5 levels; one per level keeps
    /// a default run within hours on a CPU driver.
    pub epochs_per_level: u32,
    /// A cap on the steps of each level, which cuts its last epoch short (no view repeats
    /// within an epoch all the same); `None` runs every epoch whole.
    pub steps_per_level: Option<u32>,
    /// How the field starts the style stage: distilled from the textures (the main job), or
    /// from its random initialisation (the artistic mode, [`Mode::Artistic`]).
    pub init: Init,
    /// Distillation step budget and PSNR target (whichever comes first).
    pub distill_steps: u32,
    /// Distillation stops once the field's PSNR against the textures reaches this, in dB.
    pub distill_psnr_db: f64,
    /// Texel samples per distillation step: a positive multiple of 4.
    pub distill_batch: u32,
    /// λ_c and λ_gs (paper: 10 and 1).
    pub content_weight: f32,
    /// λ_gs, the global style term's weight (the mean and deviation of VGG features).
    pub style_weight: f32,
    /// λ_pht, the weight of the matting-Laplacian photorealism term (paper: 1e-3); 0 turns it off.
    pub photoreal_weight: f32,
    /// Levels before the photorealism term is switched on. The paper keeps it off for the first
    /// two epochs, so that the style is found before the structure is held to c's; a level is
    /// this schedule's pass, so the default is two levels.
    pub photoreal_warmup: u32,
    /// λ_ls, the local semantic style loss weight (paper: 0.1); 0 leaves only the global term.
    pub semantic_weight: f32,
    /// λ_col, the colour term's weight ([`crate::loss`]: each view class's colour mean/std
    /// against its matched style class); 0 turns it off.
    pub colour_weight: f32,
    /// w_s, the seam term's weight ([`crate::loss::seam`]); 0 turns the term off (the bake
    /// still blends seams).
    pub seam_weight: f32,
    /// The text-guided term λ_ts·L_clip (paper §3.3, [`text`]); `None` runs without it.
    pub text: Option<TextGuidance>,
    /// The style image's class ids (a PNG of its size); without one, the heuristic segmenter's.
    pub style_labels: Option<PathBuf>,
    /// The user's names for the scene's classes (`--class-map`).
    pub class_map: Option<PathBuf>,
    /// Adam learning rates of the two stages.
    pub distill_lr: f32,
    /// Adam learning rate of the style stage (`--lr`).
    pub style_lr: f32,
    /// Random crops in the style patch bank, beside the whole image (paper §3.3).
    pub style_patches: u32,
    /// Baked texture size relative to the original.
    pub texture_scale: f32,
    /// Gutter texels dilated around every chart.
    pub gutter: u32,
    /// How much of the original's detail the bake adds back (`--bake-detail`, see
    /// [`crate::bake::source`]): 0 bakes the field alone, 1 adds all that distillation did not
    /// learn. Only a distilled field has it to add: the artistic mode's preset is 0.
    pub bake_detail: f32,
    /// Seconds between checkpoints (besides those at stage and level ends).
    pub checkpoint_interval: Duration,
    /// Planned views rendered before and after, for the previews and the contact sheet.
    pub previews: u32,
    /// Side of the square preview renders, in pixels.
    pub preview_size: u32,
    /// The VGG-19 taps of the style terms (global and semantic): the paper's relu2_1, relu3_1,
    /// relu4_1 by default.
    pub style_taps: Vec<Tap>,
    /// The statistic the global style term matches ([`LossConfig::style`]): mean/std, the
    /// paper's, by default.
    pub style_statistic: StyleKind,
    /// The colour the training views put behind the scene, where the losses mask it out.
    pub sky: [f32; 3],
    /// The sky the previews show: a user's panorama (`--sky`), else one synthesised from the
    /// style image as `stylecity sky` makes it, `sky_size` pixels wide, written to `OUT/sky/`.
    pub sky_panorama: Option<PathBuf>,
    /// Width of the synthesised panorama in pixels (even, 16 to [`MAX_WIDTH`]); its height is
    /// half that. Unused with `sky_panorama`.
    pub sky_size: u32,
    /// Seeds everything random in the run (the field's initialisation, distillation samples,
    /// view plan, epoch order, style crops), so that a resumed run repeats what it would have done.
    pub seed: u64,
    /// GPU memory for the scene's cached geometry, in bytes.
    pub gpu_budget: u64,
    /// Grid parameters per texel of each region's texture. Capacity follows the data: each
    /// region's grid has its finest level at one cell per texel of its own texture and the
    /// largest hash table (at most 2^`field.log2_table`) whose parameters stay within
    /// `field_budget` × its texel count ([`FieldConfig::grid_for_texels`]). A parameter is an
    /// f32 and a texel 3 bytes of 8-bit RGB, so the grids take up to 4/3·`field_budget` of the
    /// textures' bytes (more only where a texture is so small that even 2^4 entries per level
    /// are over its budget).
    pub field_budget: f64,
    /// The field's level count, feature count and MLP shape, and in `log2_table` the largest
    /// table any region may get; `regions` and the per-region grids are set per scene.
    pub field: FieldConfig,
    /// The view planner's settings; `levels`, `resolution` and `seed` follow the fields above.
    pub plan: PlanConfig,
}

impl Default for StylizeConfig {
    fn default() -> Self {
        StylizeConfig {
            resolution: 256,
            levels: 5,
            epochs_per_level: 1,
            steps_per_level: None,
            init: Init::Distill,
            distill_steps: 1000,
            distill_psnr_db: 35.0,
            distill_batch: 1 << 14,
            content_weight: 10.0,
            style_weight: 1.0,
            photoreal_weight: 1e-3,
            photoreal_warmup: 2,
            semantic_weight: 0.1,
            colour_weight: crate::loss::COLOUR_WEIGHT,
            seam_weight: DEFAULT_SEAM_WEIGHT,
            text: None,
            style_labels: None,
            class_map: None,
            distill_lr: 2e-2,
            style_lr: 5e-3,
            style_patches: 8,
            texture_scale: 1.0,
            gutter: 8,
            bake_detail: 1.0,
            checkpoint_interval: Duration::from_secs(120),
            previews: 4,
            preview_size: 512,
            style_taps: LossConfig::default().style_taps,
            style_statistic: StyleKind::MeanStd,
            sky: [0.62, 0.72, 0.85],
            sky_panorama: None,
            sky_size: 4096,
            seed: 0,
            gpu_budget: 512 << 20,
            field_budget: DEFAULT_FIELD_BUDGET,
            field: FieldConfig {
                levels: 16,
                features: 2,
                log2_table: 18,
                base_resolution: 16,
                finest_resolution: 1024,
                width: 32,
                hidden_layers: 2,
                regions: 1,
                mlp_per_region: false,
                region_grids: Vec::new(),
            },
            plan: PlanConfig::default(),
        }
    }
}

impl StylizeConfig {
    /// The view planner's settings: `plan`'s, with this run's levels, resolution and seed.
    pub fn plan_config(&self) -> PlanConfig {
        PlanConfig {
            levels: self.levels as usize,
            resolution: self.resolution,
            seed: self.seed,
            ..self.plan.clone()
        }
    }

    /// The perceptual loss of the style stage: this run's weights and style taps. A job's plan
    /// computes its stored style statistics with the same loss.
    pub fn loss_config(&self) -> LossConfig {
        LossConfig {
            content_weight: self.content_weight,
            style_weight: self.style_weight,
            semantic_weight: self.semantic_weight,
            colour_weight: self.colour_weight,
            style_taps: self.style_taps.clone(),
            style: self.style_statistic,
            ..LossConfig::default()
        }
    }

    /// Whether the bake adds the original's detail, and so the run keeps its distilled field.
    pub fn bakes_detail(&self) -> bool {
        self.bake_detail > 0.0
    }

    /// Errors on a setting no run could take, naming its flag: what a run checks first,
    /// and what a caller checks before opening the device.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(Error::InvalidInput(what.to_string()));
        if !(32..=2048).contains(&self.resolution) {
            return bad("--resolution must be 32..=2048 (VGG-19 pools five times)");
        }
        if !(32..=4096).contains(&self.preview_size) {
            return bad("--preview-size must be 32..=4096");
        }
        if self.levels == 0 || self.levels > 16 {
            return bad("--levels must be 1..=16");
        }
        if self.epochs_per_level == 0 || self.steps_per_level == Some(0) {
            return bad("--epochs-per-level and --steps-per-level must be at least 1");
        }
        for (v, name) in [
            (self.content_weight, "--content-weight"),
            (self.style_weight, "--style-weight"),
            (self.photoreal_weight, "--photoreal-weight"),
            (self.semantic_weight, "--semantic-weight"),
            (self.colour_weight, "--colour-weight"),
            (self.seam_weight, "--seam-weight"),
            (self.distill_lr, "distillation learning rate"),
            (self.style_lr, "--lr"),
            (self.texture_scale, "--texture-scale"),
        ] {
            if !v.is_finite() || v < 0.0 {
                return Err(Error::InvalidInput(format!(
                    "{name} must be a finite non-negative number"
                )));
            }
        }
        if self.texture_scale == 0.0 || self.texture_scale > 16.0 {
            return bad("--texture-scale must be in (0, 16]");
        }
        if !(0.0..=1.0).contains(&self.bake_detail) {
            return bad("--bake-detail must be in [0, 1]");
        }
        if self.init == Init::Random && self.bakes_detail() {
            return bad(
                "--bake-detail adds back what distillation did not learn, and the artistic mode \
                 does not distil: leave --bake-detail out (or 0) with --mode artistic",
            );
        }
        if !(self.field_budget.is_finite() && self.field_budget > 0.0) {
            return bad("--field-budget must be a positive number of parameters per texel");
        }
        if !valid_width(self.sky_size) {
            return Err(Error::InvalidInput(format!(
                "--sky-size must be an even width from 16 to {MAX_WIDTH}"
            )));
        }
        if self.distill_batch == 0 || !self.distill_batch.is_multiple_of(4) {
            return bad("--distill-batch must be a positive multiple of 4");
        }
        // Before the sky and the distillation, not after them.
        self.plan_config().check()?;
        self.text.as_ref().map_or(Ok(()), TextGuidance::validate)
    }
}

/// What a run did, for the summary line and the per-stage table.
#[derive(Clone, Debug, Default)]
pub struct StylizeReport {
    /// Regions (base-colour textures that textured triangles use) that were trained: the
    /// scene's, or a shard's part's.
    pub regions: u32,
    /// Where the previews' sky came from: "file", or the synthesis's source ("sky", "palette").
    pub sky: String,
    /// Views in the plan, over every level.
    pub views: u32,
    /// Distillation steps done, over every invocation of the run (0 in the artistic mode).
    pub distill_steps: u32,
    /// PSNR of the distilled field against the original textures, in dB; 0 when the run did
    /// not distil.
    pub psnr_db: f64,
    /// Style steps done, over every invocation of the run.
    pub style_steps: u64,
    /// Mean of the first and of the last few steps' losses.
    pub content_loss: (f32, f32),
    /// λ_gs·L_gs, mean of the first and of the last few steps.
    pub style_loss: (f32, f32),
    /// λ_pht·L_pht, the same; 0 while it is off (warm-up levels, or a zero weight).
    pub photoreal_loss: (f32, f32),
    /// λ_ls·L_ls, the same.
    pub semantic_loss: (f32, f32),
    /// λ_col times the colour term, the same.
    pub colour_loss: (f32, f32),
    /// w_s times the seam term, the same.
    pub seam_loss: (f32, f32),
    /// λ_ts·L_clip, (0, 0) without text guidance.
    pub clip_loss: (f32, f32),
    /// Seam pairs of the scene's seam graph, and `seam_delta` (mean ΔE*ab across them) of the
    /// original textures and of the baked ones.
    pub seam_pairs: usize,
    /// (before, after): mean ΔE*ab across the seam pairs, sampled from the original textures
    /// and from the baked ones (the latter 0 for a shard, which writes no scene).
    pub seam_delta: (f64, f64),
    /// L_edited of an edit run ([`edit`]), (0, 0) otherwise.
    pub edited_loss: (f32, f32),
    /// L_kept of an edit run, start and end.
    pub kept_loss: (f32, f32),
    /// Style steps done before this invocation (a resumed run), if any.
    pub resumed_at: Option<u64>,
    /// (stage, seconds) of each stage as it ended, then ("total", seconds) of the invocation.
    pub stages: Vec<(&'static str, f64)>,
    /// Where the scene's labels and the style's came from ([`crate::labels::scene::Source`]
    /// names joined by '+'; "file" or "heuristic").
    pub labels: String,
    /// Where the style image's labels came from: "file" (`--style-labels`), "sidecar" (a
    /// `.labels.png` beside the image) or "heuristic".
    pub style_labels: String,
    /// Folder the restyled scene was written to (`OUT/scene`); empty for a shard.
    pub scene_out: PathBuf,
    /// Texels baked over the regions this run bakes (at `texture_scale`); the coarser levels of
    /// detail count in `lod`.
    pub texels_baked: u64,
    /// Coarser REPLACE-refined textures of a tileset baked from the finest surface
    /// (`bake::lod`), and how their chart texels went.
    pub lod_regions: u32,
    /// Chart texels of those coarser textures baked from the finer surface, and those kept.
    pub lod: crate::bake::lod::Transfer,
    /// Meshes and triangles of the scene left out: no UVs or no base-colour texture.
    pub skipped_meshes: usize,
    /// Triangles of those skipped meshes.
    pub skipped_triangles: usize,
    /// Texels of the regions' textures, and the field's parameters (grids and MLP).
    pub texels: u64,
    /// Parameters of the field, grids and MLPs, padding included (`Layout::total`).
    pub field_params: u64,
    /// The share of the style steps' foreground samples they trained: below 1 when wide views
    /// saw more of the field than the GPU holds ([`crate::field::Trainer::step_regions`]);
    /// `None` before any step.
    pub trained_sample_share: Option<f64>,
    /// Bytes the field took on the GPU while training (its resident arena: parameters,
    /// gradients and Adam's moments), 0 when no training stage ran in this invocation.
    pub field_gpu_bytes: u64,
}

/// Where a run's outputs go, all below one folder.
pub struct OutDir {
    /// The output folder; everything of the run is below it.
    pub root: PathBuf,
}

impl OutDir {
    /// `OUT/.lock`: held while a run writes the folder ([`crate::io::lock`]).
    pub fn lock(&self) -> PathBuf {
        self.root.join(".lock")
    }
    /// `OUT/scene`: the restyled scene, in the input's format.
    pub fn scene(&self) -> PathBuf {
        self.root.join("scene")
    }
    /// `OUT/checkpoint`: `state.json` and the field file it names (see [`checkpoint`]).
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoint")
    }
    /// `OUT/previews`: before/after renders, their label maps, the contact sheet and the
    /// style's labels.
    pub fn previews(&self) -> PathBuf {
        self.root.join("previews")
    }
    /// `OUT/views.json`: the view plan the run trained on.
    pub fn views(&self) -> PathBuf {
        self.root.join("views.json")
    }
    /// `OUT/field.field`: the final field (see [`crate::field::save`]), for `field bake` (which
    /// bakes the field alone, without the original's detail).
    pub fn field(&self) -> PathBuf {
        self.root.join("field.field")
    }
    /// sky.exr, sky.png and the cube faces of a synthesised sky.
    pub fn sky(&self) -> PathBuf {
        self.root.join("sky")
    }
    /// The whole field while a stage trains or bakes it (the GPU holds only some regions);
    /// scratch, removed at the end: checkpoints are what a resume reads.
    pub fn field_pages(&self) -> PathBuf {
        self.root.join("field.pages")
    }
    /// The field as distillation left it, what the bake's detail is measured against
    /// ([`crate::bake::source`]); written only when the bake adds detail.
    pub fn distilled(&self) -> PathBuf {
        self.root.join("distilled.field")
    }
    /// The distilled field's store while the bake reads it; scratch, removed at the end.
    pub fn distilled_pages(&self) -> PathBuf {
        self.root.join("distilled.pages")
    }
    /// The field stores a finished bake leaves: the stylized field's, and the distilled
    /// field's when the bake added the original's detail.
    fn field_stores(&self, cfg: &StylizeConfig) -> Vec<PathBuf> {
        let detail = cfg.bakes_detail().then(|| self.distilled_pages());
        [self.field_pages()].into_iter().chain(detail).collect()
    }
    /// Each region's original texture, decoded (see [`RegionTexture`]); scratch, removed at the
    /// end.
    pub fn textures(&self) -> PathBuf {
        self.root.join("textures")
    }
    /// Each region's baked texture, one PNG a region, until the scene is written back.
    pub fn baked(&self) -> PathBuf {
        self.root.join("baked")
    }
}

/// Samples a bake evaluates per submission: large enough to amortise a submission, small
/// enough that its buffers stay a few MiB.
const BAKE_CHUNK: u32 = 1 << 18;

/// How much of the GPU the field may take while it trains or bakes: the same budget as the
/// G-buffer's chunks, the whole field on the host in `dirs.field_pages()`.
fn paging(cfg: &StylizeConfig, dirs: &OutDir) -> Paging {
    Paging {
        gpu_budget: cfg.gpu_budget,
        max_binding: None,
        store: Some(dirs.field_pages()),
    }
}

/// What a run reports as it goes (`--progress json` prints each as one JSON line).
#[derive(Clone, Debug, serde::Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event<'a> {
    /// `done` of `total` units of a stage: distillation steps, style steps, regions baked.
    Progress {
        /// Stage it belongs to: `distill`, `stylize`, `bake` or `lod`.
        stage: &'a str,
        /// Units done so far.
        done: u64,
        /// Units in the whole stage.
        total: u64,
    },
    /// A style step's losses, weights applied.
    Step {
        /// Style steps done, this one included, over every invocation of the run.
        step: u64,
        /// Progressive level of the step's view, from 0.
        level: u32,
        /// λ_c·L_c.
        content: f32,
        /// λ_gs·L_gs.
        style: f32,
        /// λ_ls·L_ls.
        semantic: f32,
        /// The colour term, weighted.
        colour: f32,
        /// λ_pht·L_pht; 0 during the warm-up levels.
        photoreal: f32,
        /// λ_ts·L_clip; 0 without text guidance.
        clip: f32,
    },
    /// A stage began: `sky`, `read`, `distill`, `plan`, `stylize`, `bake`, `lod` (inside
    /// `bake`) or `previews`. A resumed run starts and ends every stage, even one it skips.
    StageStart {
        /// The stage's name.
        stage: &'a str,
    },
    /// A stage ended after `seconds` (the summary's `*_s`).
    StageEnd {
        /// The stage's name.
        stage: &'a str,
        /// Wall-clock seconds from its start.
        seconds: f64,
    },
    /// A checkpoint was written: a resume continues from here.
    Checkpoint {
        /// Stage a resume would continue in: `distill`, `stylize` or `done`.
        stage: &'a str,
        /// Distillation steps done.
        distill_step: u32,
        /// Style steps done.
        style_steps: u64,
    },
}

/// Watches a run and may stop it. A run asked to stop writes a checkpoint at its next step (so
/// that `--resume` loses nothing) and returns [`Error::Cancelled`].
pub trait Monitor {
    /// Told of each event as the run goes, on the run's own thread.
    fn event(&self, event: &Event<'_>);
    /// Asked between steps and between baked textures; `true` stops the run after a
    /// checkpoint. Never, by default.
    fn cancelled(&self) -> bool {
        false
    }
}

/// A monitor that ignores everything and never stops a run.
pub struct Quiet;

impl Monitor for Quiet {
    fn event(&self, _: &Event<'_>) {}
}

/// How a run's stages take their monitor: borrowed, as a trait object.
pub type Progress<'a> = &'a dyn Monitor;

/// Reports a stage's start and returns its clock, which also marks the profiler's totals.
fn stage_start(ctx: &Context, progress: Progress<'_>, stage: &'static str) -> Mark {
    progress.event(&Event::StageStart { stage });
    ctx.profiler().mark()
}

/// [`stage_end`] of a stage that nests no other, which `--profile` also splits into GPU time,
/// submits and the host's work between them. Returns the stage's seconds.
fn stage_done(
    ctx: &Context,
    report: &mut StylizeReport,
    progress: Progress<'_>,
    stage: &'static str,
    clock: Mark,
) -> f64 {
    let s = clock.elapsed().as_secs_f64();
    stage_end(report, progress, stage, s);
    ctx.profiler().span(stage, clock);
    s
}

/// A stage's end: its seconds go into the report and to the monitor. The levels of detail are
/// baked inside the bake stage and reported apart, so `bake` excludes their time.
fn stage_end(report: &mut StylizeReport, progress: Progress<'_>, stage: &'static str, s: f64) {
    report.stages.push((stage, s));
    progress.event(&Event::StageEnd { stage, seconds: s });
}

/// Reports a checkpoint just written from `state`.
fn checkpointed(progress: Progress<'_>, state: &State) {
    progress.event(&Event::Checkpoint {
        stage: state.stage.name(),
        distill_step: state.distill_step,
        style_steps: state.style_steps,
    });
}

/// Embeds the main job: a scene, a style and settings in, the report out, progress through a
/// [`Monitor`], which can also cancel it.
///
/// ```no_run
/// use stylecity::stylize::{Event, Monitor, Stylizer, StylizeConfig};
///
/// struct Log;
/// impl Monitor for Log {
///     fn event(&self, e: &Event<'_>) {
///         eprintln!("{e:?}");
///     }
/// }
/// let report = Stylizer::new("city.glb".as_ref(), "style.png".as_ref(), "out".as_ref())
///     .config(StylizeConfig::default())
///     .monitor(&Log)
///     .run()?;
/// println!("{} style steps", report.style_steps);
/// # Ok::<(), stylecity::Error>(())
/// ```
pub struct Stylizer<'a> {
    job: Job<'a>,
    cfg: StylizeConfig,
    monitor: &'a dyn Monitor,
    ctx: Option<Arc<Context>>,
}

impl<'a> Stylizer<'a> {
    /// A job of the scene at `scene` (glTF, GLB, OBJ or a 3D Tiles tileset) and the style image
    /// at `style`, into the folder `out`, with the default settings, a [`Quiet`] monitor and the
    /// default device.
    pub fn new(scene: &'a Path, style: &'a Path, out: &'a Path) -> Self {
        Stylizer {
            job: Job {
                scene,
                style,
                out,
                resume: false,
                part: None,
            },
            cfg: StylizeConfig::default(),
            monitor: &Quiet,
            ctx: None,
        }
    }

    /// Replaces the settings (by default [`StylizeConfig::default`]).
    pub fn config(mut self, cfg: StylizeConfig) -> Self {
        self.cfg = cfg;
        self
    }

    /// Continue the checkpoint in the output folder (a finished run is then a no-op but for
    /// the bake and the previews).
    pub fn resume(mut self, resume: bool) -> Self {
        self.job.resume = resume;
        self
    }

    /// Sends the run's events to `monitor`, which may also cancel it (by default [`Quiet`]).
    pub fn monitor(mut self, monitor: &'a dyn Monitor) -> Self {
        self.monitor = monitor;
        self
    }

    /// The GPU context to run on; without one, the device `STYLECITY_DEVICE` names (else the
    /// best one) is opened.
    pub fn context(mut self, ctx: Arc<Context>) -> Self {
        self.ctx = Some(ctx);
        self
    }

    /// Runs the job with the VGG-19 weights from the cache `stylecity weights fetch` fills.
    pub fn run(self) -> Result<StylizeReport> {
        let ctx = match self.ctx {
            Some(ctx) => ctx,
            None => Context::with_options(crate::gpu::ContextOptions::from_env())?,
        };
        let weights = VggWeights::load_default()?;
        stylize(&ctx, &weights, &self.job, &self.cfg, self.monitor)
    }
}

/// What to stylize and where the results go.
pub struct Job<'a> {
    /// The scene: a glTF, GLB or OBJ file, or a 3D Tiles tileset (`tileset.json` or its folder).
    pub scene: &'a Path,
    /// The style image (PNG, JPEG, TIFF or EXR; at least 16×16 pixels).
    pub style: &'a Path,
    /// The output folder (see [`OutDir`]).
    pub out: &'a Path,
    /// Continue from `out`'s checkpoint; without it, a checkpoint already in `out` is refused
    /// rather than overwritten.
    pub resume: bool,
    /// Only a render-farm shard's part of the scene; `None` runs the whole scene.
    pub part: Option<Part<'a>>,
}

/// A render-farm shard's share of a job ([`crate::job`]): some of the scene's regions, trained
/// on the view plan made once for the whole scene. It bakes only the regions it owns, into
/// `OUT/baked/ID.png` by scene region id, and writes neither the scene nor previews: the job's
/// assemble step does.
#[derive(Clone, Copy)]
pub struct Part<'a> {
    /// Scene region ids trained: the shard's own and its overlap ring, ascending.
    pub regions: &'a [u32],
    /// The shard's own regions (scene ids, among `regions`).
    pub owned: &'a [u32],
    /// The job's view plan, made on the whole scene.
    pub views: &'a crate::render::plan::ViewPlan,
    /// The job's style patch bank (crops and descriptors), made once for every shard.
    pub bank: &'a patches::StyleBank,
    /// The style statistics of the bank's patches, made once with it.
    pub targets: &'a patches::StoredTargets,
    /// The scene's [`RenderScene::content_crc`] when the job was planned, in hex: a scene
    /// re-exported since is refused before any training.
    pub scene_crc: &'a str,
}

/// Runs the whole job.
pub fn stylize(
    ctx: &Arc<Context>,
    weights: &VggWeights,
    job: &Job<'_>,
    cfg: &StylizeConfig,
    progress: Progress<'_>,
) -> Result<StylizeReport> {
    run(ctx, weights, job, cfg, None, progress)
}

/// Propagates an edit of one view ([`edit::prepare`]) into the scene: the whole job over the
/// edit's plan, with the edited view (`job.style`) as the style and L_edited at that view.
pub fn propagate_edit(
    ctx: &Arc<Context>,
    weights: &VggWeights,
    job: &Job<'_>,
    cfg: &StylizeConfig,
    edit: &Edit,
    progress: Progress<'_>,
) -> Result<StylizeReport> {
    let levels = edit
        .plan
        .views
        .iter()
        .map(|v| v.level + 1)
        .max()
        .unwrap_or(0);
    if (cfg.resolution, cfg.levels) != (edit.plan.width, levels as u32) {
        return Err(Error::InvalidInput(format!(
            "the edit's plan has {levels} levels of {}x{} views; the settings ask for {} of {}²",
            edit.plan.width, edit.plan.height, cfg.levels, cfg.resolution
        )));
    }
    run(ctx, weights, job, cfg, Some(edit), progress)
}

fn run(
    ctx: &Arc<Context>,
    weights: &VggWeights,
    job: &Job<'_>,
    cfg: &StylizeConfig,
    edit: Option<&Edit>,
    progress: Progress<'_>,
) -> Result<StylizeReport> {
    let (scene_path, style_path, out, resume) = (job.scene, job.style, job.out, job.resume);
    cfg.validate()?;
    let t_all = Instant::now();
    let mut report = StylizeReport::default();
    let dirs = OutDir {
        root: out.to_path_buf(),
    };
    let style_img = style::load_style(style_path)?;
    let given = cfg.style_labels.as_deref();
    let (style_labels, source) = labels::style::resolve(given, style_path, &style_img)?;
    report.style_labels = source.into();
    // What the end of the run would refuse, refused now (a shard writes no scene).
    if job.part.is_none() {
        stylecity_tiles::check_replacing(scene_path, &dirs.scene())?;
    }
    // Held to the end: a second run into the same folder would share its checkpoint, its
    // field's pages and its baked textures.
    let _lock = crate::io::lock(&dirs.lock(), &format!("the run into {}", out.display()))?;

    let t = stage_start(ctx, progress, "sky");
    // A shard makes no previews; the job's plan step made the sky once.
    let sky = if job.part.is_some() {
        report.sky = "job".into();
        None
    } else {
        let (pano, source) = sky(cfg, &style_img, &style_labels)?;
        if cfg.sky_panorama.is_none() {
            pano.write(&dirs.sky())?;
        }
        report.sky = source;
        Some(pano)
    };
    stage_done(ctx, &mut report, progress, "sky", t);

    let t = stage_start(ctx, progress, "read");
    let mut scene = RenderScene::open(scene_path)?;
    if let Some(part) = &job.part {
        check_planned_scene(&scene, part.scene_crc)?;
        scene.retain_regions(part.regions)?;
    }
    report.skipped_meshes = scene.skipped_meshes;
    report.skipped_triangles = scene.skipped_triangles;
    let class_map = match &cfg.class_map {
        Some(p) => ClassMap::load(p)?,
        None => ClassMap::default(),
    };
    let scene_labels = label_scene(&scene, &class_map)?;
    scene_labels.apply(&mut scene);
    report.labels = scene_labels.summary();
    let regions = scene.regions().len() as u32;
    if regions == 0 {
        return Err(Error::InvalidInput(format!(
            "{} has no textured triangles (no baseColorTexture with TEXCOORD_0): stylize \
             restyles textures, so give it a scene whose meshes have UVs and base-colour textures",
            scene_path.display()
        )));
    }
    // Decoded one at a time into the output folder's texture cache, which the OS pages.
    let cache = dirs.textures();
    std::fs::create_dir_all(&cache).map_err(|e| Error::io(&cache, e))?;
    let mut textures = Vec::with_capacity(regions as usize);
    let mut texels = crc32fast::Hasher::new();
    for r in 0..regions {
        let img = scene.decode_region_texture(r as usize)?;
        texels.update(img.as_raw());
        let wrap = scene.regions()[r as usize].wrap;
        let path = cache.join(format!("{r}.tex"));
        textures.push(RegionTexture::new(
            &img,
            wrap,
            &scene.uv_triangles(r),
            &path,
        )?);
    }
    report.regions = regions;
    let seams = SeamGraph::build(&scene, &SeamConfig::default());
    report.seam_pairs = seams.pairs.len();
    report.seam_delta.0 = seams.delta(|s| textures[s.region as usize].sample(s.uv));
    // The seam points run along every chart's border, so they touch most texture pages.
    textures.iter().for_each(RegionTexture::release);
    stage_done(ctx, &mut report, progress, "read", t);

    let scene_id = scene_identity(scene_path, &scene, texels.finalize())?;
    let mut fingerprint = fingerprint(&scene_id, style_path, cfg, job.part.as_ref())?;
    if let Some(e) = edit {
        // The style file is the edited view; which view it is and what counts of it are not.
        let mask: Vec<u8> = e.mask.iter().map(|&m| (m * 255.0) as u8).collect();
        let view = e.plan.views[e.view].index;
        fingerprint += &format!(
            " edit_view={view} mask={:08x} weights={:?}",
            crc32fast::hash(&mask),
            (e.weight, e.keep_weight)
        );
    }
    let mut checkpoints = Checkpoints::new(&dirs.checkpoints())?;
    let mut config = cfg.field.clone();
    config.regions = regions;
    config.region_grids = textures
        .iter()
        .map(|t| config.grid_for_texels(t.width, t.height, cfg.field_budget))
        .collect();
    report.field_params = config.layout().total as u64;
    let (mut state, mut field) = if checkpoints.exists() {
        if !resume {
            return Err(Error::InvalidInput(format!(
                "{} holds the checkpoint of an earlier run: pass --resume to continue it, or \
                 choose an empty --out folder",
                out.display()
            )));
        }
        let (s, f) = checkpoints.load(&fingerprint)?;
        report.resumed_at = Some(s.style_steps);
        (s, f)
    } else {
        (
            State::new(fingerprint),
            Start::New {
                config,
                seed: cfg.seed,
            },
        )
    };
    report.texels = textures
        .iter()
        .map(|t| t.width as u64 * t.height as u64)
        .sum();

    // Distillation.
    let t = stage_start(ctx, progress, "distill");
    if state.stage == Stage::Distill && cfg.init == Init::Random {
        // The artistic mode starts from the field's initialisation, a near-flat grey.
        state.stage = Stage::Style;
    }
    if state.stage == Stage::Distill {
        let keep = cfg.bakes_detail().then(|| dirs.distilled());
        report.field_gpu_bytes = distill::distill(
            (ctx, &paging(cfg, &dirs)),
            cfg,
            &textures,
            &mut state,
            field,
            (&mut checkpoints, keep.as_deref()),
            progress,
        )?;
        field = checkpoints.field_of(&state);
    }
    report.distill_steps = state.distill_step;
    report.psnr_db = state.psnr_db.unwrap_or(0.0);
    // Far short of the target, the field's blur shows wherever the style changes the colours
    // (the bake's detail term restores it only where the style does not).
    if let Some(db) = state.psnr_db.filter(|&db| db < cfg.distill_psnr_db - 6.0) {
        log::warn!(
            "distillation stopped at {db:.1} dB after {} steps, well short of the {:.0} dB \
             target: the restyled textures will be blurred where the style changes them; more \
             distillation steps help (`--distill-steps` of stylize and job plan)",
            state.distill_step,
            cfg.distill_psnr_db
        );
    }
    stage_done(ctx, &mut report, progress, "distill", t);

    // View planning: deterministic, so a resumed run plans the same views again.
    let t = stage_start(ctx, progress, "plan");
    let views = match (&job.part, edit) {
        (Some(part), _) => part.views.clone(),
        (None, Some(e)) => e.plan.clone(),
        (None, None) => plan(&scene, &cfg.plan_config())?,
    };
    views.save(&dirs.views())?;
    report.views = views.views.len() as u32;
    stage_done(ctx, &mut report, progress, "plan", t);

    // Style optimisation.
    let t = stage_start(ctx, progress, "stylize");
    let mut renderer = GBufferRenderer::new(ctx, &scene, cfg.resolution, cfg.resolution, 1)?;
    renderer.set_memory_budget(cfg.gpu_budget);
    let eval = if state.stage == Stage::Style {
        // An edit's keep term reads the distilled field beside the trainer, with a quarter of
        // the budget on top of the trainer's: a region that trains within the whole of it, with
        // its gradients and moments (four floats a parameter), evaluates within a quarter.
        let distilled = (edit.filter(|_| cfg.bakes_detail()))
            .map(|_| distilled_field(&dirs))
            .transpose()?;
        let distilled_paging = Paging {
            gpu_budget: cfg.gpu_budget / 4,
            store: Some(dirs.distilled_pages()),
            ..paging(cfg, &dirs)
        };
        let inputs = optimise::StyleInputs {
            ctx,
            weights,
            cfg,
            style_img: &style_img,
            style_labels: &style_labels,
            views: &views,
            textures: &textures,
            paging: &paging(cfg, &dirs),
            seams: &seams,
            edit,
            distilled: distilled.as_deref().map(|d| (d, &distilled_paging)),
            stored_bank: job.part.map(|p| p.bank),
            stored_targets: job.part.map(|p| p.targets),
        };
        optimise::optimise(
            &inputs,
            &mut renderer,
            &mut state,
            field,
            &mut checkpoints,
            progress,
        )?
    } else {
        // A run resumed after its style stage; baking needs the parameters only.
        field.evaluator(ctx, BAKE_CHUNK, &paging(cfg, &dirs))?
    };
    report.style_steps = state.style_steps;
    report.trained_sample_share =
        (state.samples > 0).then(|| state.samples_trained as f64 / state.samples as f64);
    report.content_loss = ends(&state.content_loss);
    report.style_loss = ends(&state.style_loss);
    report.photoreal_loss = ends(&state.photoreal_loss);
    report.semantic_loss = ends(&state.semantic_loss);
    report.colour_loss = ends(&state.colour_loss);
    report.seam_loss = ends(&state.seam_loss);
    report.clip_loss = ends(&state.clip_loss);
    report.edited_loss = ends(&state.edited_loss);
    report.kept_loss = ends(&state.kept_loss);
    stage_done(ctx, &mut report, progress, "stylize", t);

    // Bake and write the scene back.
    let t = stage_start(ctx, progress, "bake");
    let mut eval = bake_source(ctx, cfg, &dirs, eval, &textures)?;
    let baked_dir = dirs.baked();
    std::fs::create_dir_all(&baked_dir).map_err(|e| Error::io(&baked_dir, e))?;
    // Named by scene region id, which a shard's own numbering is not.
    let scene_id = |r: usize| job.part.map_or(r as u32, |p| p.regions[r]);
    let baked_path = |r: usize| baked_dir.join(format!("{}.png", scene_id(r)));
    let to_bake: Vec<usize> = (0..regions as usize)
        .filter(|&r| job.part.is_none_or(|p| p.owned.contains(&scene_id(r))))
        .collect();
    let seam_targets = seam_targets(&mut eval, &seams, regions as usize)?;
    for (done, &r) in to_bake.iter().enumerate() {
        let tex = &textures[r];
        progress.event(&Event::Progress {
            stage: "bake",
            done: done as u64,
            total: to_bake.len() as u64,
        });
        if progress.cancelled() {
            // The field is saved: a resume bakes again from it.
            return Err(Error::Cancelled);
        }
        let w = ((tex.width as f32 * cfg.texture_scale).round() as u32).max(1);
        let h = ((tex.height as f32 * cfg.texture_scale).round() as u32).max(1);
        // At the texture's own size the charts are the ones distillation sampled.
        let mask = if (w, h) == (tex.width, tex.height) {
            tex.chart_mask()
        } else {
            chart_mask(&scene.uv_triangles(r as u32), w, h)
        };
        let targets = SeamTargets {
            wrap: tex.wrap,
            points: &seam_targets[r],
        };
        let rgb = bake_charts(
            &mut eval,
            r as u32,
            [w, h],
            &mask,
            cfg.gutter,
            Some(&targets),
        )?;
        report.texels_baked += w as u64 * h as u64;
        // Streamed to disk so that no more than one baked texture is in memory at a time.
        write_baked(&to_rgba(&rgb, w, h, tex), &baked_path(r))?;
        tex.release();
    }
    // The coarser levels of detail, baked from the field on the finest surface.
    let t_lod = stage_start(ctx, progress, "lod");
    let coarse = lod::coarse_levels(scene_path, &scene)?;
    let coarse_path = |r: usize| baked_dir.join(format!("coarse_{r}.png"));
    if let Some(coarse) = &coarse {
        let finer = lod::SurfaceIndex::new(&scene);
        let total = coarse.regions().len();
        for r in 0..total {
            progress.event(&Event::Progress {
                stage: "lod",
                done: r as u64,
                total: total as u64,
            });
            if progress.cancelled() {
                return Err(Error::Cancelled);
            }
            let original = coarse.decode_region_texture(r)?;
            let mut colours = |uv: &[[f32; 2]], region: &[u32]| eval.colours(uv, region, None);
            let (img, transfer) = lod::bake_coarse(
                coarse,
                r as u32,
                &original,
                &finer,
                &mut colours,
                cfg.gutter,
            )?;
            report.lod += transfer;
            report.lod_regions += 1;
            write_baked(&img, &coarse_path(r))?;
        }
    }
    let lod_s = stage_done(ctx, &mut report, progress, "lod", t_lod);
    drop(eval);
    if job.part.is_some() {
        drop(textures);
        remove_scratch(&[dirs.field_stores(cfg), vec![cache]].concat())?;
        stage_end(
            &mut report,
            progress,
            "bake",
            t.elapsed().as_secs_f64() - lod_s,
        );
        report.stages.push(("total", t_all.elapsed().as_secs_f64()));
        return Ok(report);
    }
    report.seam_delta.1 = baked_seam_delta(&seams, &textures, &baked_path)?;
    let scene_out = dirs.scene();
    let copy = stylecity_tiles::scene::copy_replacing(scene_path, &scene_out, &mut |id, img| {
        let is = |info: &crate::scene::RegionInfo| info.file == id.file && info.image == id.image;
        let coarse_r = coarse
            .as_ref()
            .and_then(|c| c.regions().iter().position(is));
        // A texture no textured triangle uses (e.g. on meshes without UVs) was never
        // trained: it is written back as it was.
        match (scene.regions().iter().position(is), coarse_r) {
            (Some(r), _) => Ok(read_baked(&baked_path(r))?),
            (None, Some(r)) => Ok(read_baked(&coarse_path(r))?),
            (None, None) => Ok(img),
        }
    })?;
    report.scene_out = scene_out;
    log::info!(
        "wrote {} files ({} images replaced)",
        copy.files_written,
        copy.images_replaced
    );
    stage_end(
        &mut report,
        progress,
        "bake",
        t.elapsed().as_secs_f64() - lod_s,
    );

    let t = stage_start(ctx, progress, "previews");
    let sky = sky.expect("a whole run has a sky");
    let shown = previews::Inputs {
        cfg,
        sky: &sky,
        views: &views,
        textures: &textures,
        baked: &baked_path,
    };
    previews::previews(ctx, &scene, &shown, &mut renderer, &dirs)?;
    // The style's classes as the losses saw them, to check a heuristic segmentation by eye.
    let style_classes = dirs.previews().join("style_labels.png");
    preview::write_png(&labels::colourise(&style_labels), &style_classes)?;
    stage_done(ctx, &mut report, progress, "previews", t);
    drop(textures);
    remove_scratch(&[dirs.field_stores(cfg), vec![baked_dir.clone(), cache]].concat())?;
    report.stages.push(("total", t_all.elapsed().as_secs_f64()));
    let run = crate::report::Run {
        cfg,
        report: &report,
        state: &state,
        views: &views,
        style: &style_img,
    };
    crate::report::write(&dirs.root, &run)?;
    Ok(report)
}

/// The previews' sky: the user's panorama, else one synthesised from the style image; and
/// where it came from ("file", or the synthesis's source).
pub fn sky(
    cfg: &StylizeConfig,
    style_img: &image::RgbImage,
    style_labels: &image::GrayImage,
) -> Result<(Panorama, String)> {
    if let Some(path) = &cfg.sky_panorama {
        return Ok((Panorama::load(path)?, "file".into()));
    }
    let sky_cfg = SkyConfig {
        width: cfg.sky_size,
        seed: cfg.seed,
        ..SkyConfig::default()
    };
    let (pano, report) = synthesize(style_img, style_labels, &sky_cfg)?;
    Ok((pano, report.source.as_str().into()))
}

/// Removes a run's scratch files and folders.
fn remove_scratch(paths: &[PathBuf]) -> Result<()> {
    for scratch in paths {
        let removed = if scratch.is_dir() {
            std::fs::remove_dir_all(scratch)
        } else {
            std::fs::remove_file(scratch)
        };
        removed.map_err(|e| Error::io(scratch, e))?;
    }
    Ok(())
}

/// Errors unless `scene` is the scene a job was planned on (its [`RenderScene::content_crc`],
/// `planned`, in hex).
pub(crate) fn check_planned_scene(scene: &RenderScene, planned: &str) -> Result<()> {
    let now = format!("{:08x}", scene.content_crc());
    if now != planned {
        return Err(Error::InvalidInput(format!(
            "{} has changed since the job was planned (its content's CRC-32 is {now}, planned \
             {planned}): plan the job again",
            scene.path().display()
        )));
    }
    Ok(())
}

/// The scene's part of a resume's fingerprint, three CRC-32s: of its main file (`scene` itself
/// or a folder's `tileset.json`: materials and samplers, which the scene as read does not
/// keep), of the scene as read ([`RenderScene::content_crc`], the check a job's shards make
/// of the whole scene, [`check_planned_scene`]; here of the shard's part: a tile replaced under
/// an unchanged `tileset.json`), and of the decoded texels of its textures, `texels` (a texture
/// repainted at the same size).
fn scene_identity(path: &Path, scene: &RenderScene, texels: u32) -> Result<String> {
    let file = stylecity_tiles::scene::main_file(path);
    let bytes = std::fs::read(&file).map_err(|e| Error::io(&file, e))?;
    let main = crc32fast::hash(&bytes);
    Ok(format!(
        "{main:08x}/{:08x}/{texels:08x}",
        scene.content_crc()
    ))
}

/// The run's identity: a resume must see the same inputs (`scene`, from [`scene_identity`]),
/// settings and part of the scene.
fn fingerprint(
    scene: &str,
    style: &Path,
    cfg: &StylizeConfig,
    part: Option<&Part<'_>>,
) -> Result<String> {
    let hash = |p: &Path| -> Result<u32> {
        let bytes = std::fs::read(p).map_err(|e| Error::io(p, e))?;
        Ok(crc32fast::hash(&bytes))
    };
    let part = part.map_or(String::new(), |p| {
        let key = format!("{:?} {:?} {:?}", p.regions, p.owned, p.views);
        format!(" part={:08x}", crc32fast::hash(key.as_bytes()))
    });
    // The files the settings name count by their contents, not their paths: a render-farm
    // job's shards read their style labels from the job folder, which may move (or be mounted
    // elsewhere on another node) between a kill and the resume.
    let named = |p: &Option<PathBuf>| p.as_deref().map(hash).transpose();
    let files = format!(
        " files={:?}",
        [
            named(&cfg.style_labels)?,
            named(&cfg.class_map)?,
            named(&cfg.sky_panorama)?
        ]
    );
    Ok(format!(
        "scene={scene} style={:08x} settings={:08x}{part}",
        hash(style)?,
        crc32fast::hash(
            format!(
                "{:?}{files}",
                StylizeConfig {
                    // How often checkpoints are taken does not change the result, so it may
                    // differ.
                    checkpoint_interval: Duration::ZERO,
                    style_labels: None,
                    class_map: None,
                    sky_panorama: None,
                    ..cfg.clone()
                }
            )
            .as_bytes()
        )
    ))
}

/// Per region, the seam points on it and the colour the bake must give them: the mean of the
/// field's two sides of each pair.
fn seam_targets(
    eval: &mut BakeSource<'_>,
    seams: &SeamGraph,
    regions: usize,
) -> Result<Vec<Vec<SeamPoint>>> {
    let sides = || (seams.pairs.iter()).flat_map(|p| [p.a, p.b]);
    let uv: Vec<[f32; 2]> = sides().map(|s| s.uv).collect();
    let region: Vec<u32> = sides().map(|s| s.region).collect();
    let rgb = eval.colours(&uv, &region, None)?;
    let mut out = vec![Vec::new(); regions];
    for (k, p) in seams.pairs.iter().enumerate() {
        let (a, b) = (rgb[2 * k], rgb[2 * k + 1]);
        let mean: [f32; 3] = std::array::from_fn(|c| 0.5 * (a[c] + b[c]));
        out[p.a.region as usize].push((p.a.uv, mean));
        out[p.b.region as usize].push((p.b.uv, mean));
    }
    Ok(out)
}

/// `seam_delta` of the baked textures, read back one at a time (as the write-back reads them).
fn baked_seam_delta(
    seams: &SeamGraph,
    textures: &[RegionTexture],
    baked: &dyn Fn(usize) -> PathBuf,
) -> Result<f64> {
    seams.delta_by_region(textures.len(), |r| {
        let img = Texels::from_rgba8(&read_baked(&baked(r))?);
        Ok((img, textures[r].wrap))
    })
}

/// What the bake writes (see [`crate::bake::source`]): the stylized field `styled`, saved to
/// `field.field` first, and when `cfg.bake_detail` asks for it the original's detail against
/// the distilled field. The two fields then share the GPU budget: each is read back from its
/// file with half of it (a region that trained within the whole budget, with its moments and
/// gradients, evaluates within half).
fn bake_source<'a>(
    ctx: &Arc<Context>,
    cfg: &StylizeConfig,
    dirs: &OutDir,
    mut styled: Evaluator,
    textures: &'a [RegionTexture],
) -> Result<BakeSource<'a>> {
    styled.save(&dirs.field())?;
    if !cfg.bakes_detail() {
        return Ok(BakeSource::new(styled, None));
    }
    let distilled = distilled_field(dirs)?;
    drop(styled);
    let half = Paging {
        gpu_budget: cfg.gpu_budget / 2,
        ..paging(cfg, dirs)
    };
    let styled = Evaluator::read(ctx, &dirs.field(), BAKE_CHUNK, &half)?;
    let distilled = Evaluator::read(
        ctx,
        &distilled,
        BAKE_CHUNK,
        &Paging {
            store: Some(dirs.distilled_pages()),
            ..half
        },
    )?;
    let detail = Detail {
        distilled,
        textures,
        weight: cfg.bake_detail,
    };
    Ok(BakeSource::new(styled, Some(detail)))
}

/// The distilled field a run that bakes the original's detail keeps, refused with what to do
/// when it has gone.
fn distilled_field(dirs: &OutDir) -> Result<PathBuf> {
    let distilled = dirs.distilled();
    if !distilled.is_file() {
        return Err(Error::InvalidInput(format!(
            "{} is missing (was it removed?), so there is no distilled field to measure the \
             original's detail against: start the run afresh",
            distilled.display()
        )));
    }
    Ok(distilled)
}

/// Means of the first and the last five values (single steps are noisy), or of the first and
/// the last half of a shorter run, so that start and end share no step unless there is one.
fn ends(v: &[f32]) -> (f32, f32) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let k = (v.len() / 2).clamp(1, 5);
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len() as f32;
    (mean(&v[..k]), mean(&v[v.len() - k..]))
}

/// Writes one baked texture (RGBA, lossless) for write-back and previews to read back.
fn write_baked(img: &image::RgbaImage, path: &Path) -> Result<()> {
    crate::io::write_atomic(path, |w| {
        img.write_to(w, image::ImageFormat::Png)
            .map_err(std::io::Error::other)
    })
}

/// Reads a texture [`write_baked`] wrote.
pub(crate) fn read_baked(path: &Path) -> Result<image::RgbaImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_baked(path, &bytes)
}

/// A baked texture's PNG bytes (read from `path`) decoded.
pub(crate) fn decode_baked(path: &Path, bytes: &[u8]) -> Result<image::RgbaImage> {
    let reader = stylecity_tiles::gltf::image_reader(bytes, image::ImageFormat::Png);
    let img = reader
        .decode()
        .map_err(|e| Error::format(path, e.to_string()))?;
    Ok(img.into_rgba8())
}

/// The baked colours as RGBA, alpha carried over from the original where the size is the same.
fn to_rgba(rgb: &[[f32; 3]], w: u32, h: u32, original: &RegionTexture) -> image::RgbaImage {
    let same = (w, h) == (original.width, original.height);
    image::RgbaImage::from_fn(w, h, |x, y| {
        let i = (y * w + x) as usize;
        let c = rgb[i].map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
        let a = if same { original.alpha(i) } else { 255 };
        image::Rgba([c[0], c[1], c[2], a])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingerprint_names_files_by_contents_not_paths() {
        let dir = tempfile::tempdir().unwrap();
        let file = |name: &str, bytes: &[u8]| {
            let p = dir.path().join(name);
            std::fs::write(&p, bytes).unwrap();
            p
        };
        let (scene, style) = ("scene", file("s.png", b"style"));
        let labels_here = file("labels.png", b"classes");
        // A job folder moved elsewhere: the same labels at another path.
        let labels_moved = file("moved.png", b"classes");
        let with = |labels: &Path| StylizeConfig {
            style_labels: Some(labels.to_path_buf()),
            ..StylizeConfig::default()
        };
        let print = |cfg: &StylizeConfig| fingerprint(scene, &style, cfg, None).unwrap();
        assert_eq!(print(&with(&labels_here)), print(&with(&labels_moved)));
        // Other labels are another run; so are none at all.
        let other = file("other.png", b"other classes");
        assert_ne!(print(&with(&labels_here)), print(&with(&other)));
        assert_ne!(print(&with(&labels_here)), print(&StylizeConfig::default()));
        // A missing file is an error that names it, not a fingerprint that ignores it.
        let gone = dir.path().join("gone.png");
        let err = fingerprint(scene, &style, &with(&gone), None).unwrap_err();
        assert!(err.to_string().contains("gone.png"), "{err}");
    }

    #[test]
    fn the_style_statistic_reaches_the_loss_and_the_fingerprint() {
        let base = StylizeConfig::default();
        assert_eq!(base.loss_config().style, StyleKind::MeanStd);
        let gram = StylizeConfig {
            style_statistic: StyleKind::Gram,
            ..base.clone()
        };
        assert_eq!(gram.loss_config().style, StyleKind::Gram);
        let dir = tempfile::tempdir().unwrap();
        let style = dir.path().join("t.png");
        std::fs::write(&style, b"style").unwrap();
        let print = |cfg: &StylizeConfig| fingerprint("scene", &style, cfg, None).unwrap();
        assert_ne!(
            print(&base),
            print(&gram),
            "a resume must not switch statistics"
        );
    }

    #[test]
    fn bake_detail_is_a_share_of_a_distilled_fields_detail() {
        let ok = StylizeConfig::default();
        assert_eq!(ok.bake_detail, 1.0);
        ok.validate().unwrap();
        for bad in [-0.1, 1.5, f32::NAN] {
            let cfg = StylizeConfig {
                bake_detail: bad,
                ..ok.clone()
            };
            let err = cfg.validate().unwrap_err().to_string();
            assert!(err.contains("--bake-detail must be in [0, 1]"), "{err}");
        }
        // The artistic mode never distils, so its preset has no detail and asking for some
        // says why.
        let art = Mode::Artistic.apply(ok);
        art.validate().unwrap();
        let err = (StylizeConfig {
            bake_detail: 0.5,
            ..art
        })
        .validate()
        .unwrap_err()
        .to_string();
        assert!(err.contains("with --mode artistic"), "{err}");
    }

    #[test]
    fn loss_ends_share_no_step() {
        assert_eq!(ends(&[]), (0.0, 0.0));
        assert_eq!(ends(&[3.0]), (3.0, 3.0));
        assert_eq!(ends(&[1.0, 2.0, 3.0, 4.0]), (1.5, 3.5));
        assert_eq!(ends(&[1.0, 2.0, 3.0]), (1.0, 3.0));
        let long: Vec<f32> = (0..12).map(|i| i as f32).collect();
        assert_eq!(ends(&long), (2.0, 9.0));
    }
}
