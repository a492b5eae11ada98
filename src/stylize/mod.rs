//! The main job (paper Fig. 3, first version: content and global style terms): a textured scene
//! and a style image in, the same scene with stylized baked textures out.
//!
//! 1. Every base-colour texture of the scene becomes a region of one neural texture field,
//!    its hash grid sized from that texture alone (see [`StylizeConfig::field_budget`]).
//! 2. The field is distilled from the textures (L_tex) until a PSNR target or a step budget.
//! 3. Views are planned (pivots, Bezier novel views, progressive levels).
//! 4. Level by level, each step rasterises a view's G-buffer, renders the content view c from
//!    the original textures and the stylized view z from the field, computes
//!    λ_c·L_c + λ_gs·L_gs on VGG-19 features against a style patch, and pulls dL/dz back into the
//!    field (deferred back-propagation), then takes an Adam step. The background is masked out:
//!    it has no UVs, so no gradient reaches the field from it.
//! 5. Every region is baked at its texture's resolution (times `texture_scale`), charts padded,
//!    and the scene is written back in its own format with before/after previews.
//!
//! The run checkpoints (field, Adam state, schedule position, loss history) every few minutes
//! and at each stage and level boundary; `resume` continues from the last checkpoint.

pub mod checkpoint;
pub mod style;
pub mod texture;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::bake::charts::{bake_charts, UvTriangle};
use crate::error::{Error, Result};
use crate::field::{psnr, AdamConfig, Batch, DistillConfig, Field, FieldConfig, Trainer};
use crate::gpu::Context;
use crate::labels;
use crate::labels::scene::{label_scene, ClassMap};
use crate::loss::matting::{MattingLoss, MattingStats};
use crate::loss::{ContentTargets, LossConfig, PerceptualLoss, StyleTargets};
use crate::render::gbuffer::{GBuffer, GBufferRenderer, BACKGROUND};
use crate::render::plan::{plan, PlanConfig, ViewPlan};
use crate::render::preview::{self, RegionTextures};
use crate::render::sampler::Texels;
use crate::render::scene::RenderScene;
use crate::vgg::weights::VggWeights;
use checkpoint::{Checkpoints, Stage, State};
use style::Rgb;
use texture::{ChartTexels, RegionTexture};

/// Grid parameters per texel by default: where distillation PSNR against parameters per texel
/// flattens on the measured photographs of smooth content; finely grained ones (weathered
/// wood) keep gaining about 1.6 dB per tripling (README, "How big the field is").
pub const DEFAULT_FIELD_BUDGET: f64 = 1.0;

/// Everything a run can be told. The defaults are the paper's where it gives them.
#[derive(Clone, Debug)]
pub struct StylizeConfig {
    /// Side of the square training views, in pixels.
    pub resolution: u32,
    /// Progressive levels (paper: N = 5).
    pub levels: u32,
    /// Style steps per level.
    pub steps_per_level: u32,
    /// Distillation step budget and PSNR target (whichever comes first).
    pub distill_steps: u32,
    pub distill_psnr_db: f64,
    pub distill_batch: u32,
    /// λ_c and λ_gs (paper: 10 and 1).
    pub content_weight: f32,
    pub style_weight: f32,
    /// λ_pht, the weight of the matting-Laplacian photorealism term (paper: 1e-3); 0 turns it off.
    pub photoreal_weight: f32,
    /// Levels before the photorealism term is switched on. The paper keeps it off for the first
    /// two epochs, so that the style is found before the structure is held to c's; a level is
    /// this schedule's pass, so the default is two levels.
    pub photoreal_warmup: u32,
    /// λ_ls, the local semantic style loss weight (paper: 0.1); 0 leaves only the global term.
    pub semantic_weight: f32,
    /// The style image's class ids (a PNG of its size); without one, the heuristic segmenter's.
    pub style_labels: Option<PathBuf>,
    /// The user's names for the scene's classes (`--class-map`).
    pub class_map: Option<PathBuf>,
    /// Adam learning rates of the two stages.
    pub distill_lr: f32,
    pub style_lr: f32,
    /// Style patches drawn per level beyond the first.
    pub patches_per_level: u32,
    /// Baked texture size relative to the original.
    pub texture_scale: f32,
    /// Gutter texels dilated around every chart.
    pub gutter: u32,
    /// Seconds between checkpoints (besides those at stage and level ends).
    pub checkpoint_interval: Duration,
    /// Planned views rendered before and after, for the previews and the contact sheet.
    pub previews: u32,
    pub sky: [f32; 3],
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
            steps_per_level: 40,
            distill_steps: 400,
            distill_psnr_db: 35.0,
            distill_batch: 1 << 14,
            content_weight: 10.0,
            style_weight: 1.0,
            photoreal_weight: 1e-3,
            photoreal_warmup: 2,
            semantic_weight: 0.1,
            style_labels: None,
            class_map: None,
            distill_lr: 1e-2,
            style_lr: 2e-3,
            patches_per_level: 2,
            texture_scale: 1.0,
            gutter: 8,
            checkpoint_interval: Duration::from_secs(120),
            previews: 4,
            sky: [0.62, 0.72, 0.85],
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
    fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(Error::InvalidInput(what.to_string()));
        if !(32..=2048).contains(&self.resolution) {
            return bad("--resolution must be 32..=2048 (VGG-19 pools five times)");
        }
        if self.levels == 0 || self.levels > 16 {
            return bad("--levels must be 1..=16");
        }
        for (v, name) in [
            (self.content_weight, "--content-weight"),
            (self.style_weight, "--style-weight"),
            (self.photoreal_weight, "--photoreal-weight"),
            (self.semantic_weight, "--semantic-weight"),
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
        if !(self.field_budget.is_finite() && self.field_budget > 0.0) {
            return bad("--field-budget must be a positive number of parameters per texel");
        }
        if self.distill_batch == 0 || !self.distill_batch.is_multiple_of(4) {
            return bad("--distill-batch must be a positive multiple of 4");
        }
        Ok(())
    }
}

/// What a run did, for the summary line and the per-stage table.
#[derive(Clone, Debug, Default)]
pub struct StylizeReport {
    pub regions: u32,
    pub views: u32,
    pub distill_steps: u32,
    pub psnr_db: f64,
    pub style_steps: u64,
    /// Mean of the first and of the last few steps' losses.
    pub content_loss: (f32, f32),
    pub style_loss: (f32, f32),
    pub photoreal_loss: (f32, f32),
    pub semantic_loss: (f32, f32),
    /// Style steps done before this invocation (a resumed run), if any.
    pub resumed_at: Option<u64>,
    pub stages: Vec<(&'static str, f64)>,
    /// Where the scene's labels and the style's came from ([`crate::labels::scene::Source`]
    /// names joined by '+'; "file" or "heuristic").
    pub labels: String,
    pub style_labels: String,
    pub scene_out: PathBuf,
    pub texels_baked: u64,
    /// Meshes and triangles of the scene left out: no UVs or no base-colour texture.
    pub skipped_meshes: usize,
    pub skipped_triangles: usize,
    /// Texels of the regions' textures, and the field's parameters (grids and MLP).
    pub texels: u64,
    pub field_params: u64,
}

/// Where a run's outputs go, all below one folder.
pub struct OutDir {
    pub root: PathBuf,
}

impl OutDir {
    pub fn scene(&self) -> PathBuf {
        self.root.join("scene")
    }
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoint")
    }
    pub fn previews(&self) -> PathBuf {
        self.root.join("previews")
    }
    pub fn views(&self) -> PathBuf {
        self.root.join("views.json")
    }
    pub fn field(&self) -> PathBuf {
        self.root.join("field.field")
    }
}

/// Calls back with (stage, done, total) as the run goes.
pub type Progress<'a> = &'a dyn Fn(&str, u64, u64);

/// One foreground sample of a view: its pixel and the field query it makes.
struct ViewSamples {
    pixel: Vec<u32>,
    uv: Vec<[f32; 2]>,
    region: Vec<u32>,
}

/// What to stylize and where the results go.
pub struct Job<'a> {
    pub scene: &'a Path,
    pub style: &'a Path,
    /// The output folder (see [`OutDir`]).
    pub out: &'a Path,
    /// Continue from `out`'s checkpoint; without it, a checkpoint already in `out` is refused
    /// rather than overwritten.
    pub resume: bool,
}

/// Runs the whole job.
pub fn stylize(
    ctx: &Arc<Context>,
    weights: &VggWeights,
    job: &Job<'_>,
    cfg: &StylizeConfig,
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
    let (w, h) = style_img.dimensions();
    let style_labels = match &cfg.style_labels {
        Some(p) => labels::style::load(p, w, h)?,
        None => labels::style::segment(&style_img),
    };
    report.style_labels = if cfg.style_labels.is_some() {
        "file"
    } else {
        "heuristic"
    }
    .into();

    let t = Instant::now();
    let mut scene = RenderScene::open(scene_path)?;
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
    // Each region's UV triangles: its charts, for distillation now and for baking at the end.
    let charts: Vec<Vec<UvTriangle>> = (0..regions).map(|r| uv_triangles(&scene, r)).collect();
    let mut textures = Vec::with_capacity(regions as usize);
    for (r, tris) in charts.iter().enumerate() {
        let img = scene.decode_region_texture(r)?;
        textures.push(RegionTexture::new(&img, scene.regions()[r].wrap, tris));
    }
    report.regions = regions;
    report.stages.push(("read", t.elapsed().as_secs_f64()));

    let fingerprint = fingerprint(scene_path, style_path, cfg)?;
    let mut checkpoints = Checkpoints::new(&dirs.checkpoints())?;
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
        let mut config = cfg.field.clone();
        config.regions = regions;
        config.region_grids = textures
            .iter()
            .map(|t| config.grid_for_texels(t.width, t.height, cfg.field_budget))
            .collect();
        (State::new(fingerprint), Field::init(config, cfg.seed)?)
    };
    report.texels = textures
        .iter()
        .map(|t| t.width as u64 * t.height as u64)
        .sum();
    report.field_params = field.params.len() as u64;

    // Distillation.
    let t = Instant::now();
    if state.stage == Stage::Distill {
        distill(
            ctx,
            cfg,
            &textures,
            &mut state,
            &mut field,
            &mut checkpoints,
            progress,
        )?;
    }
    report.distill_steps = state.distill_step;
    report.psnr_db = state.psnr_db.unwrap_or(0.0);
    report.stages.push(("distill", t.elapsed().as_secs_f64()));

    // View planning: deterministic, so a resumed run plans the same views again.
    let t = Instant::now();
    let plan_cfg = PlanConfig {
        levels: cfg.levels as usize,
        resolution: cfg.resolution,
        seed: cfg.seed,
        ..cfg.plan.clone()
    };
    let views = plan(&scene, &plan_cfg)?;
    views.save(&dirs.views())?;
    report.views = views.views.len() as u32;
    report.stages.push(("plan", t.elapsed().as_secs_f64()));

    // Style optimisation.
    let t = Instant::now();
    let mut renderer = GBufferRenderer::new(ctx, &scene, cfg.resolution, cfg.resolution, 1)?;
    renderer.set_memory_budget(cfg.gpu_budget);
    if state.stage == Stage::Style {
        optimise(
            ctx,
            weights,
            cfg,
            &style_img,
            &style_labels,
            &views,
            &mut renderer,
            &textures,
            &mut state,
            &mut field,
            &mut checkpoints,
            progress,
        )?;
    }
    report.style_steps = state.style_steps;
    report.content_loss = ends(&state.content_loss);
    report.style_loss = ends(&state.style_loss);
    report.photoreal_loss = ends(&state.photoreal_loss);
    report.semantic_loss = ends(&state.semantic_loss);
    report.stages.push(("stylize", t.elapsed().as_secs_f64()));

    // Bake and write the scene back.
    let t = Instant::now();
    crate::field::save(&field, &dirs.field())?;
    let mut baked = Vec::with_capacity(regions as usize);
    for (r, (tex, tris)) in textures.iter().zip(&charts).enumerate() {
        progress("bake", r as u64, regions as u64);
        let w = ((tex.width as f32 * cfg.texture_scale).round() as u32).max(1);
        let h = ((tex.height as f32 * cfg.texture_scale).round() as u32).max(1);
        let rgb = bake_charts(ctx, &field, r as u32, w, h, tris, cfg.gutter)?;
        report.texels_baked += w as u64 * h as u64;
        baked.push(to_rgba(&rgb, w, h, tex));
    }
    let scene_out = dirs.scene();
    let copy = stylecity_tiles::scene::copy(scene_path, &scene_out, &mut |id, img| {
        let r = scene
            .regions()
            .iter()
            .position(|info| info.file == id.file && info.image == id.image);
        // A texture no textured triangle uses (e.g. on meshes without UVs) was never
        // trained: it is written back as it was.
        Ok(r.map_or(img, |r| baked[r].clone()))
    })?;
    report.scene_out = scene_out;
    log::info!(
        "wrote {} files ({} images replaced)",
        copy.files_written,
        copy.images_replaced
    );
    report.stages.push(("bake", t.elapsed().as_secs_f64()));

    let t = Instant::now();
    previews(cfg, &views, &mut renderer, &textures, &baked, &dirs)?;
    // The style's classes as the losses saw them, to check a heuristic segmentation by eye.
    let style_classes = dirs.previews().join("style_labels.png");
    preview::write_png(&labels::colourise(&style_labels), &style_classes)?;
    report.stages.push(("previews", t.elapsed().as_secs_f64()));
    report.stages.push(("total", t_all.elapsed().as_secs_f64()));
    Ok(report)
}

/// The run's identity: a resume must see the same inputs and settings.
fn fingerprint(scene: &Path, style: &Path, cfg: &StylizeConfig) -> Result<String> {
    let hash = |p: &Path| -> Result<u32> {
        let bytes = std::fs::read(p).map_err(|e| Error::io(p, e))?;
        Ok(crc32fast::hash(&bytes))
    };
    let scene_file = if scene.is_dir() {
        scene.join("tileset.json")
    } else {
        scene.to_path_buf()
    };
    Ok(format!(
        "scene={:08x} style={:08x} settings={:08x}",
        hash(&scene_file)?,
        hash(style)?,
        // How often checkpoints are taken does not change the result, so it may differ.
        crc32fast::hash(
            format!(
                "{:?}",
                StylizeConfig {
                    checkpoint_interval: Duration::ZERO,
                    ..cfg.clone()
                }
            )
            .as_bytes()
        )
    ))
}

/// Means of the first and the last five values (single steps are noisy).
fn ends(v: &[f32]) -> (f32, f32) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let k = v.len().min(5);
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len() as f32;
    (mean(&v[..k]), mean(&v[v.len() - k..]))
}

/// The UV triangles of one region: its charts.
fn uv_triangles(scene: &RenderScene, region: u32) -> Vec<UvTriangle> {
    scene
        .chunks
        .iter()
        .filter(|c| c.region == region)
        .flat_map(|c| {
            c.indices
                .chunks_exact(3)
                .map(|t| t.iter().map(|&i| c.vertices[i as usize].uv))
                .map(|mut t| std::array::from_fn(|_| t.next().expect("three corners")))
        })
        .collect()
}

/// The baked colours as RGBA, alpha carried over from the original where the size is the same.
fn to_rgba(rgb: &[[f32; 3]], w: u32, h: u32, original: &RegionTexture) -> image::RgbaImage {
    let same = (w, h) == (original.width, original.height);
    image::RgbaImage::from_fn(w, h, |x, y| {
        let i = (y * w + x) as usize;
        let c = rgb[i].map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
        let a = if same { original.alpha[i] } else { 255 };
        image::Rgba([c[0], c[1], c[2], a])
    })
}

/// Distils the field from the textures, sampling chart texels uniformly over all regions, until
/// the PSNR target or the step budget.
fn distill(
    ctx: &Arc<Context>,
    cfg: &StylizeConfig,
    textures: &[RegionTexture],
    state: &mut State,
    field: &mut Field,
    checkpoints: &mut Checkpoints,
    progress: Progress<'_>,
) -> Result<()> {
    let adam = AdamConfig {
        lr: cfg.distill_lr,
        ..AdamConfig::default()
    };
    let mut trainer = Trainer::new(ctx, field, cfg.distill_batch, adam)?;
    let mut source = ChartTexels::new(textures);
    let distill_cfg = DistillConfig {
        steps: cfg.distill_steps,
        psnr_target: Some(cfg.distill_psnr_db),
        check_every: 50,
        // A strided sample is enough to decide whether to stop; the report measures more.
        check_texels: 1 << 16,
        seed: cfg.seed,
    };
    let mut last_save = Instant::now();
    let from = state.distill_step;
    crate::field::distill(
        &mut trainer,
        &mut source,
        &distill_cfg,
        from,
        &mut |trainer, s| {
            state.distill_step = s.step;
            state.psnr_db = s.psnr_db.or(state.psnr_db);
            progress("distill", s.step as u64, cfg.distill_steps as u64);
            if last_save.elapsed() >= cfg.checkpoint_interval {
                *field = trainer.download()?;
                checkpoints.save(state, field)?;
                last_save = Instant::now();
            }
            Ok(())
        },
    )?;
    state.psnr_db = Some(psnr(&mut trainer, &mut source, 1 << 20, cfg.seed)?.db);
    // The style stage starts its own Adam moments: the distillation's are tuned to another loss.
    *field = trainer.download()?;
    field.optimizer = None;
    state.stage = Stage::Style;
    checkpoints.save(state, field)
}

/// The foreground samples of a G-buffer, UVs wrapped as the sampler wraps them.
fn view_samples(g: &GBuffer, textures: &[RegionTexture]) -> ViewSamples {
    let k = g.samples as usize;
    let mut s = ViewSamples {
        pixel: Vec::new(),
        uv: Vec::new(),
        region: Vec::new(),
    };
    for (i, (&r, &uv)) in g.region.iter().zip(&g.uv).enumerate() {
        if r != BACKGROUND {
            s.pixel.push((i / k) as u32);
            s.uv.push(textures[r as usize].fold(uv));
            s.region.push(r);
        }
    }
    s
}

/// A view image from per-sample colours: each pixel the mean of its k samples, the background
/// samples sky-coloured.
fn compose(g: &GBuffer, s: &ViewSamples, colours: &[[f32; 3]], sky: [f32; 3]) -> Rgb {
    let (w, h, k) = (g.width, g.height, g.samples as f32);
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for _ in 0..w * h {
        data.extend_from_slice(&sky);
    }
    let mut fg = vec![0u32; (w * h) as usize];
    for &p in &s.pixel {
        fg[p as usize] += 1;
    }
    for (p, n) in fg.iter().enumerate() {
        if *n > 0 {
            let bg = (k - *n as f32) / k;
            for c in 0..3 {
                data[p * 3 + c] = sky[c] * bg;
            }
        }
    }
    for (&p, c) in s.pixel.iter().zip(colours) {
        for ch in 0..3 {
            data[p as usize * 3 + ch] += c[ch] / k;
        }
    }
    Rgb {
        width: w,
        height: h,
        data,
    }
}

fn content_colours(s: &ViewSamples, textures: &[RegionTexture]) -> Vec<[f32; 3]> {
    s.uv.iter()
        .zip(&s.region)
        .map(|(&uv, &r)| textures[r as usize].sample(uv))
        .collect()
}

/// The batch capacity a view needs: every sample may be foreground, rounded up to 4.
fn view_batch(cfg: &StylizeConfig) -> u32 {
    (cfg.resolution * cfg.resolution).div_ceil(4) * 4
}

#[allow(clippy::too_many_arguments)]
fn optimise(
    ctx: &Arc<Context>,
    weights: &VggWeights,
    cfg: &StylizeConfig,
    style_img: &image::RgbImage,
    style_labels: &image::GrayImage,
    views: &ViewPlan,
    renderer: &mut GBufferRenderer,
    textures: &[RegionTexture],
    state: &mut State,
    field: &mut Field,
    checkpoints: &mut Checkpoints,
    progress: Progress<'_>,
) -> Result<()> {
    let adam = AdamConfig {
        lr: cfg.style_lr,
        ..AdamConfig::default()
    };
    let mut trainer = Trainer::new(ctx, field, view_batch(cfg), adam)?;
    let loss_cfg = LossConfig {
        content_weight: cfg.content_weight,
        style_weight: cfg.style_weight,
        semantic_weight: cfg.semantic_weight,
        ..LossConfig::default()
    };
    let mut loss = PerceptualLoss::new(ctx, weights, cfg.resolution, cfg.resolution, loss_cfg)?;
    let (res, pht) = (cfg.resolution, cfg.photoreal_weight);
    let matting = (pht > 0.0)
        .then(|| MattingLoss::new(ctx, res, res, pht))
        .transpose()?;
    let total_steps = cfg.levels as u64 * cfg.steps_per_level as u64;
    let mut last_save = Instant::now();
    while state.level < cfg.levels {
        let level = state.level;
        let level_views: Vec<usize> = (0..views.views.len())
            .filter(|&i| views.views[i].level == level as usize)
            .collect();
        if level_views.is_empty() {
            return Err(Error::InvalidInput(format!(
                "the view plan has no views at level {level}"
            )));
        }
        let count = if level == 0 { 1 } else { cfg.patches_per_level };
        let patches = style::patches(
            style_img,
            Some(style_labels),
            level,
            cfg.levels,
            count,
            cfg.resolution.max(style::MIN_PATCH),
            cfg.seed,
        );
        let mut style_targets: Vec<StyleTargets> = Vec::with_capacity(patches.len());
        for p in &patches {
            let (rgb, labels) = (&p.rgb, p.labels.as_deref());
            style_targets.push(loss.style_targets(&rgb.data, rgb.width, rgb.height, labels)?);
        }
        // Per view: c's features and, with the photorealism term, its matting statistics.
        let mut content_cache: Vec<Option<(ContentTargets, Option<MattingStats>)>> =
            level_views.iter().map(|_| None).collect();
        while state.step < cfg.steps_per_level {
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ (0x57e9 << 32) ^ state.style_steps);
            let which = rng.gen_range(0..level_views.len());
            let view = &views.views[level_views[which]];
            let g = renderer.render(&view.camera())?;
            let s = view_samples(&g, textures);
            if s.pixel.is_empty() {
                // A view that sees nothing teaches nothing; it still counts as a step so that
                // the schedule ends.
                state.step += 1;
                state.style_steps += 1;
                continue;
            }
            if content_cache[which].is_none() {
                let c = compose(&g, &s, &content_colours(&s, textures), cfg.sky);
                let stats = matting.as_ref().map(|m| m.stats(&c.data)).transpose()?;
                content_cache[which] = Some((loss.content_targets(&c.data)?, stats));
            }
            let z_samples = trainer.forward(&s.uv, &s.region)?;
            let z = compose(&g, &s, &z_samples, cfg.sky);
            let patch = &style_targets[rng.gen_range(0..style_targets.len())];
            // The sky is masked out of the losses (paper §3.3): each pixel weighs its coverage.
            let mask = g.coverage();
            let (content, stats) = content_cache[which].as_ref().expect("filled");
            let view_labels = (cfg.semantic_weight > 0.0).then(|| labels::pixel_labels(&g));
            let mut value =
                loss.eval(&z.data, Some(&mask), view_labels.as_deref(), content, patch)?;
            // L_pht is unmasked: the sky is flat in c and in z, so L costs nothing there.
            let photoreal = match (&matting, stats) {
                (Some(m), Some(stats)) if level >= cfg.photoreal_warmup => {
                    let p = m.eval(&z.data, stats)?;
                    value
                        .grad
                        .iter_mut()
                        .zip(&p.grad)
                        .for_each(|(g, d)| *g += d);
                    p.loss
                }
                _ => 0.0,
            };
            // dL/dz per pixel to dL/dcolour per sample: each sample weighs 1/k in its pixel.
            let k = g.samples as f32;
            let n = s.pixel.len().div_ceil(4) * 4;
            let mut grad = vec![[0.0f32; 3]; n];
            for (gs, &p) in grad.iter_mut().zip(&s.pixel) {
                *gs = std::array::from_fn(|c| value.grad[p as usize * 3 + c] / k);
            }
            let (mut uv, mut region) = (s.uv.clone(), s.region.clone());
            // Padding samples carry no gradient, so they change nothing.
            uv.resize(n, [0.0, 0.0]);
            region.resize(n, 0);
            trainer.step_output_grad(&Batch {
                uv: &uv,
                region: &region,
                target: &grad,
                ranges: &[],
            })?;
            state.content_loss.push(value.content);
            state.style_loss.push(value.style);
            state.photoreal_loss.push(photoreal);
            state.semantic_loss.push(value.semantic);
            state.step += 1;
            state.style_steps += 1;
            progress("stylize", state.style_steps, total_steps);
            if last_save.elapsed() >= cfg.checkpoint_interval {
                *field = trainer.download()?;
                checkpoints.save(state, field)?;
                last_save = Instant::now();
            }
        }
        state.level += 1;
        state.step = 0;
        if state.level == cfg.levels {
            state.stage = Stage::Done;
        }
        *field = trainer.download()?;
        checkpoints.save(state, field)?;
        last_save = Instant::now();
    }
    Ok(())
}

/// Before/after renders of a few planned views of the middle level with their class ids
/// (`labels_NN.png`, 8-bit grey), and a contact sheet with the befores on top and the afters
/// below. They are shaded as `stylecity render` shades a view (filtered in linear light), so
/// that the two show the same view alike.
fn previews(
    cfg: &StylizeConfig,
    views: &ViewPlan,
    renderer: &mut GBufferRenderer,
    textures: &[RegionTexture],
    baked: &[image::RgbaImage],
    dirs: &OutDir,
) -> Result<()> {
    let dir = dirs.previews();
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    // The middle level: zoomed in enough to show texture detail, wide enough to show context.
    let middle = (cfg.levels / 2) as usize;
    let pool: Vec<&crate::render::plan::View> =
        views.views.iter().filter(|v| v.level == middle).collect();
    let n = pool.len();
    let count = (cfg.previews as usize).min(n);
    let wraps: Vec<_> = textures.iter().map(|t| t.wrap).collect();
    let original = textures
        .iter()
        .map(|t| Texels {
            width: t.width,
            height: t.height,
            rgb: t.rgb.clone(),
        })
        .collect();
    let before_textures = RegionTextures::new(original, wraps.clone())?;
    let after_textures =
        RegionTextures::new(baked.iter().map(Texels::from_rgba8).collect(), wraps)?;
    // The training views put `cfg.sky` over stored (sRGB-encoded) colours; shading is linear.
    let sky = cfg.sky.map(preview::srgb_to_linear);
    let mut sheet = Vec::new();
    let mut afters = Vec::new();
    for i in 0..count {
        let view = pool[i * n / count];
        let g = renderer.render(&view.camera())?;
        let shade =
            |t: &RegionTextures| preview::to_srgb8(&preview::shade(&g, t, sky), g.width, g.height);
        let (before, after) = (shade(&before_textures), shade(&after_textures));
        preview::write_png(&before, &dir.join(format!("before_{i:02}.png")))?;
        preview::write_png(&after, &dir.join(format!("after_{i:02}.png")))?;
        let ids = image::GrayImage::from_raw(g.width, g.height, labels::pixel_labels(&g))
            .expect("one class per pixel");
        let path = dir.join(format!("labels_{i:02}.png"));
        ids.save(&path)
            .map_err(|e| Error::format(&path, e.to_string()))?;
        sheet.push(before);
        afters.push(after);
    }
    if sheet.is_empty() {
        return Ok(());
    }
    sheet.extend(afters);
    preview::write_grid(&sheet, count as u32, &dir.join("contact_sheet.png"))
}
