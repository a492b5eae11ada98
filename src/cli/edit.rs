//! `stylecity edit`: carry an edit of one rendered view into the whole scene's textures.

use std::path::PathBuf;
use std::time::Duration;

use serde_json::{json, Map};
use stylecity::labels::scene::{label_scene, ClassMap};
use stylecity::render::preview;
use stylecity::stylize::edit::{self, RenderStyle, Request};
use stylecity::stylize::StylizeConfig;

use super::render::{background, load_plan, BACKGROUND};
use super::stylize::{print_report, weights_or_fetch, RunMonitor};
use super::Global;

#[derive(clap::Args)]
pub struct EditArgs {
    /// The scene: .gltf, .glb, .obj, or a 3D Tiles tileset.json (or its folder).
    #[arg(long)]
    scene: PathBuf,
    /// views.json from `stylecity plan`: the plan `stylecity render` drew the view from. The
    /// run trains over its views, at its resolution and levels.
    #[arg(long)]
    views: PathBuf,
    /// The edited view's index: N of the view_NNNN.png that `stylecity render` wrote.
    #[arg(long)]
    view: usize,
    /// The edited view: an image of the view's size (view_NNNN.png painted over).
    #[arg(long)]
    edited: PathBuf,
    /// Output folder, as `stylize` writes it, plus edit/ (original.png, mask.png,
    /// style_labels.png).
    #[arg(long)]
    out: PathBuf,
    /// Which pixels the edit term counts: an image of the view's size, non-zero where edited.
    /// Default: the pixels where a channel differs from the original render by more than
    /// --threshold.
    #[arg(long)]
    mask: Option<PathBuf>,
    /// Per-channel difference (0-255) above which a pixel counts as edited.
    #[arg(long, default_value_t = edit::DEFAULT_THRESHOLD)]
    threshold: u8,
    /// λ_e, the weight of L_edited (a mean over the edited pixels of the squared RGB distance).
    #[arg(long = "edit-weight", default_value_t = edit::DEFAULT_EDIT_WEIGHT)]
    edit_weight: f32,
    /// λ_k, the keep term's weight: the surfaces the edit does not cover are held, at every
    /// step's view, to what bakes back to the original's colours (0: off).
    #[arg(long = "keep-weight", default_value_t = edit::DEFAULT_KEEP_WEIGHT)]
    keep_weight: f32,
    /// The sky colour the view was rendered with (`render --background`), sRGB 0-255 r,g,b.
    #[arg(long, value_delimiter = ',', default_value = BACKGROUND)]
    background: Vec<u8>,
    /// Samples per pixel the view was rendered with (`render --samples`).
    #[arg(long, default_value_t = 4)]
    samples: u32,
    /// Epochs per level over the plan's views.
    #[arg(long = "epochs-per-level", default_value_t = 1)]
    epochs_per_level: u32,
    /// A cap on each level's steps.
    #[arg(long = "steps-per-level")]
    steps_per_level: Option<u32>,
    /// Distillation step budget (the field first learns the original textures).
    #[arg(long = "distill-steps", default_value_t = 1000)]
    distill_steps: u32,
    /// Adam learning rate of the style stage.
    #[arg(long, default_value_t = 2e-2)]
    lr: f32,
    /// λ_c, the content weight (paper: 10).
    #[arg(long = "content-weight", default_value_t = 10.0)]
    content_weight: f32,
    /// λ_gs, the global style weight against the edited view (paper: 1; off by default, which
    /// suits a local edit: a whole-view restyle turns the style terms on).
    #[arg(long = "style-weight", default_value_t = edit::DEFAULT_EDIT_STYLE_WEIGHT)]
    style_weight: f32,
    /// λ_ls, the semantic style weight against the edited view's classes (paper: 0.1; off by
    /// default).
    #[arg(long = "semantic-weight", default_value_t = edit::DEFAULT_EDIT_STYLE_WEIGHT)]
    semantic_weight: f32,
    /// λ_col, the colour term's weight against the edited view's classes (as `stylize
    /// --colour-weight`; off by default).
    #[arg(long = "colour-weight", default_value_t = edit::DEFAULT_EDIT_STYLE_WEIGHT)]
    colour_weight: f32,
    /// JSON object of the scene's material, mesh or feature class names to classes.
    #[arg(long = "class-map")]
    class_map: Option<PathBuf>,
    /// How much of the original's fine detail the bake adds back to the edited field (as
    /// `stylize --bake-detail`): 0 bakes the field alone, 1 all that distillation did not learn.
    #[arg(long = "bake-detail", default_value_t = 1.0)]
    bake_detail: f32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue from the checkpoint in --out.
    #[arg(long)]
    resume: bool,
}

pub fn run(global: &Global, a: &EditArgs) -> anyhow::Result<()> {
    let class_map = match &a.class_map {
        Some(p) => ClassMap::load(p)?,
        None => ClassMap::default(),
    };
    let mut scene = stylecity::scene::RenderScene::open(&a.scene)?;
    label_scene(&scene, &class_map)?.apply(&mut scene);
    let plan = load_plan(&a.views, &scene, &a.scene)?;
    let edited = image::open(&a.edited)
        .map_err(|e| anyhow::anyhow!("--edited {}: {e}", a.edited.display()))?
        .to_rgb8();
    let mask = match &a.mask {
        Some(p) => Some(
            image::open(p)
                .map_err(|e| anyhow::anyhow!("--mask {}: {e}", p.display()))?
                .to_luma8(),
        ),
        None => None,
    };
    if a.samples == 0 || (a.samples as f64).sqrt().fract() != 0.0 {
        anyhow::bail!("--samples must be a square number (1, 4, 9, ...)");
    }
    let ctx = global.context()?;
    let prepared = edit::prepare(
        &ctx,
        &scene,
        Request {
            plan,
            view: a.view,
            edited: &edited,
            mask: mask.as_ref(),
            threshold: a.threshold,
            look: RenderStyle {
                background: background(&a.background)?,
                samples: a.samples,
            },
            weight: a.edit_weight,
            keep_weight: a.keep_weight,
        },
    )?;
    drop(scene);
    let dir = a.out.join("edit");
    // The run locks OUT itself; this holds the edit's own inputs, written before it, against a
    // second edit into the same folder.
    let _lock = stylecity::io::lock(
        &dir.join(".lock"),
        &format!("the edit in {}", dir.display()),
    )?;
    preview::write_png(&prepared.original, &dir.join("original.png"))?;
    let (w, h) = prepared.original.dimensions();
    let mask_png = image::GrayImage::from_raw(
        w,
        h,
        prepared
            .edit
            .mask
            .iter()
            .map(|&m| (m * 255.0) as u8)
            .collect(),
    )
    .expect("one weight per pixel");
    stylecity::io::write_atomic(&dir.join("mask.png"), |f| {
        mask_png
            .write_to(f, image::ImageFormat::Png)
            .map_err(std::io::Error::other)
    })?;
    let labels = dir.join("style_labels.png");
    stylecity::io::write_atomic(&labels, |f| {
        prepared
            .labels
            .write_to(f, image::ImageFormat::Png)
            .map_err(std::io::Error::other)
    })?;
    let plan = &prepared.edit.plan;
    let defaults = StylizeConfig::default();
    let cfg = StylizeConfig {
        resolution: plan.width,
        levels: plan
            .views
            .iter()
            .map(|v| v.level as u32 + 1)
            .max()
            .unwrap_or(1),
        epochs_per_level: a.epochs_per_level,
        steps_per_level: a.steps_per_level,
        distill_steps: a.distill_steps,
        content_weight: a.content_weight,
        style_weight: a.style_weight,
        semantic_weight: a.semantic_weight,
        colour_weight: a.colour_weight,
        style_labels: Some(labels),
        class_map: a.class_map.clone(),
        style_lr: a.lr,
        bake_detail: a.bake_detail,
        seed: a.seed,
        // The previews' sky comes from a view-sized style image: a wider panorama than the
        // quick demo's adds no detail.
        sky_size: 1024,
        checkpoint_interval: Duration::from_secs(120),
        ..defaults
    };
    let weights = weights_or_fetch()?;
    let monitor = RunMonitor::new(global.progress)?;
    let job = stylecity::stylize::Job {
        scene: &a.scene,
        style: &a.edited,
        out: &a.out,
        resume: a.resume,
        part: None,
    };
    let report =
        stylecity::stylize::propagate_edit(&ctx, &weights, &job, &cfg, &prepared.edit, &monitor)?;
    monitor.finish();
    let mut extra = Map::new();
    let edited_pixels = prepared.edit.mask.iter().filter(|&&m| m > 0.0).count();
    extra.insert("edited_pixels".into(), json!(edited_pixels));
    let round = |v: f32| (v as f64 * 1e4).round() / 1e4;
    extra.insert(
        "edited_loss_start".into(),
        json!(round(report.edited_loss.0)),
    );
    extra.insert("edited_loss_end".into(), json!(round(report.edited_loss.1)));
    extra.insert("kept_loss_start".into(), json!(round(report.kept_loss.0)));
    extra.insert("kept_loss_end".into(), json!(round(report.kept_loss.1)));
    print_report(global, &report, extra);
    Ok(())
}
