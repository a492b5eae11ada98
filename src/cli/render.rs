//! `stylecity plan` (view planning with a coverage report) and `stylecity render` (preview
//! renders of a plan's views from the original textures).

use std::path::PathBuf;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Map};
use stylecity::labels::{self, scene::label_scene, scene::ClassMap};
use stylecity::render::plan::{reference_cameras, CoverageTracker, ViewKind};
use stylecity::render::preview::{self, Backdrop, RegionTextures};
use stylecity::render::{plan, GBufferRenderer, PlanConfig, ViewPlan};
use stylecity::scene::RenderScene;
use stylecity::sky::Panorama;

use super::{summary, Global};

#[derive(clap::Args)]
pub struct PlanArgs {
    /// glTF/GLB, OBJ or 3D Tiles scene (tileset.json or its folder).
    #[arg(long)]
    scene: PathBuf,
    /// Where to write views.json.
    #[arg(long)]
    out: PathBuf,
    /// P: pivot camera positions on the top and side faces of the bounding box.
    #[arg(long, default_value_t = 12)]
    pivots: usize,
    /// r: sub-regions whose centroids the pivots look at.
    #[arg(long, default_value_t = 4)]
    regions: usize,
    #[arg(long, default_value_t = 5)]
    levels: usize,
    /// Field of view of the first level, degrees.
    #[arg(long, default_value_t = 90.0)]
    fov_start: f32,
    /// Field of view of the last level, degrees.
    #[arg(long, default_value_t = 20.0)]
    fov_end: f32,
    /// Views per level, comma-separated (default P·r·(level + 1)).
    #[arg(long, value_delimiter = ',')]
    views_per_level: Vec<usize>,
    /// Random translation of novel views, as a fraction of the camera's distance to the centre.
    #[arg(long, default_value_t = 0.25)]
    alpha: f32,
    /// How far the pivot box is grown outward, as a fraction of the scene's diagonal.
    #[arg(long, default_value_t = 0.25)]
    offset: f32,
    /// Square render resolution of every view (and of the coverage renders).
    #[arg(long, default_value_t = 256)]
    resolution: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Skip the coverage renders (no GPU needed).
    #[arg(long)]
    no_coverage: bool,
    /// GPU memory for cached geometry, MiB.
    #[arg(long, default_value_t = 512)]
    gpu_budget_mib: u64,
    /// Outside views over the upper hemisphere that, with the plan's, define the visible
    /// surface the coverage is measured against.
    #[arg(long, default_value_t = 64)]
    reference_views: usize,
}

#[derive(clap::Args)]
pub struct RenderArgs {
    #[arg(long)]
    scene: PathBuf,
    /// views.json from `stylecity plan`.
    #[arg(long)]
    views: PathBuf,
    /// Folder for view_NNNN.png and contact_sheet.png.
    #[arg(long)]
    out: PathBuf,
    /// Render only the first N views.
    #[arg(long)]
    limit: Option<usize>,
    /// Sky colour as sRGB 0-255 r,g,b.
    #[arg(long, value_delimiter = ',', default_value = BACKGROUND)]
    background: Vec<u8>,
    /// A sky panorama (equirectangular, 2:1, EXR linear or PNG/JPEG sRGB; e.g. `stylecity
    /// sky`'s sky.exr) shown behind the scene instead of --background.
    #[arg(long)]
    sky: Option<PathBuf>,
    /// Samples per pixel (a square number: supersampled s × s).
    #[arg(long, default_value_t = 4)]
    samples: u32,
    /// GPU memory for cached geometry, MiB.
    #[arg(long, default_value_t = 512)]
    gpu_budget_mib: u64,
    /// Also write each view's class ids, `view_NNNN_labels.png` (8-bit, sky 0 where nothing
    /// covers a pixel; the scene labelled as `stylize` labels it), as `style2d --labels` takes
    /// them.
    #[arg(long)]
    labels: bool,
}

fn bar(len: u64, what: &str) -> ProgressBar {
    // indicatif hides the bar by itself when stderr is not a terminal.
    let bar = ProgressBar::new(len).with_message(what.to_string());
    if let Ok(style) = ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed}<{eta}")
    {
        bar.set_style(style);
    }
    bar
}

fn open_scene(path: &std::path::Path) -> anyhow::Result<RenderScene> {
    let scene = RenderScene::open(path)?;
    if scene.skipped_meshes > 0 {
        log::warn!(
            "{}: skipped {} meshes ({} triangles) without UVs or a base-colour texture",
            path.display(),
            scene.skipped_meshes,
            scene.skipped_triangles
        );
    }
    Ok(scene)
}

pub fn run_plan(global: &Global, a: &PlanArgs) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let scene = open_scene(&a.scene)?;
    let cfg = PlanConfig {
        pivots: a.pivots,
        regions: a.regions,
        levels: a.levels,
        fov_start: a.fov_start,
        fov_end: a.fov_end,
        views_per_level: a.views_per_level.clone(),
        alpha: a.alpha,
        resolution: a.resolution,
        offset: a.offset,
        seed: a.seed,
    };
    let plan = plan(&scene, &cfg)?;
    plan.save(&a.out)?;
    let mut m = Map::new();
    m.insert("views".into(), json!(plan.views.len()));
    m.insert("pivot_views".into(), json!(plan.pivot_views().count()));
    m.insert("triangles".into(), json!(scene.triangle_count()));
    m.insert("regions".into(), json!(scene.regions().len()));
    m.insert("skipped_meshes".into(), json!(scene.skipped_meshes));
    if !a.no_coverage {
        let ctx = global.context()?;
        let mut r = GBufferRenderer::new(&ctx, &scene, a.resolution, a.resolution, 1)?;
        r.set_memory_budget(a.gpu_budget_mib << 20);
        let mut tracker = CoverageTracker::new(&scene);
        let mut pivot_tracker = CoverageTracker::new(&scene);
        // The visible surface: whatever the plan or the outside reference views see.
        let mut visible = CoverageTracker::new(&scene);
        let mut uploads = 0;
        let progress = bar(plan.views.len() as u64, "coverage");
        for v in &plan.views {
            let g = r.render(&v.camera())?;
            uploads += r.last_stats().uploaded_chunks;
            tracker.add(&g.triangle);
            visible.add(&g.triangle);
            if v.kind == ViewKind::Pivot {
                pivot_tracker.add(&g.triangle);
            }
            progress.inc(1);
        }
        progress.finish_and_clear();
        for cam in reference_cameras(&scene, a.reference_views) {
            visible.add(&r.render(&cam)?.triangle);
            uploads += r.last_stats().uploaded_chunks;
        }
        let all = tracker.coverage();
        let pivots = pivot_tracker.coverage();
        let visible_plan = tracker.coverage_of_visible(&visible);
        let visible_pivots = pivot_tracker.coverage_of_visible(&visible);
        let round = |x: f64| (x * 10000.0).round() / 10000.0;
        m.insert("coverage_pivots".into(), json!(round(visible_pivots)));
        m.insert("coverage_plan".into(), json!(round(visible_plan)));
        m.insert("surface_coverage_pivots".into(), json!(round(pivots.area)));
        m.insert("surface_coverage_plan".into(), json!(round(all.area)));
        m.insert("texel_coverage_pivots".into(), json!(round(pivots.texels)));
        m.insert("texel_coverage_plan".into(), json!(round(all.texels)));
        m.insert("chunks_uploaded".into(), json!(uploads));
        let renders = plan.views.len() + a.reference_views;
        m.insert(
            "chunks_uploaded_per_view".into(),
            json!((uploads as f64 / renders.max(1) as f64 * 100.0).round() / 100.0),
        );
    }
    m.insert(
        "seconds".into(),
        json!((started.elapsed().as_secs_f64() * 100.0).round() / 100.0),
    );
    m.insert("out".into(), json!(a.out.display().to_string()));
    summary(global, &m);
    Ok(())
}

/// `views`, checked to be a plan of `scene` (opened from `scene_path`).
pub(super) fn load_plan(
    views: &std::path::Path,
    scene: &RenderScene,
    scene_path: &std::path::Path,
) -> anyhow::Result<ViewPlan> {
    let plan = ViewPlan::load(views)?;
    if plan
        .origin
        .iter()
        .zip(scene.origin)
        .any(|(p, s)| (p - s).abs() > 1e-6 * s.abs().max(1.0))
    {
        anyhow::bail!(
            "{} was planned for a scene with origin {:?}, but {} has origin {:?}; plan it again",
            views.display(),
            plan.origin,
            scene_path.display(),
            scene.origin
        );
    }
    Ok(plan)
}

/// The sky colour of `render --background` and `edit --background` (sRGB 0-255).
pub(super) const BACKGROUND: &str = "135,185,235";

/// `--background r,g,b` (sRGB 0-255) as the linear colour the shading takes.
pub(super) fn background(rgb: &[u8]) -> anyhow::Result<[f32; 3]> {
    let [r, g, b] = rgb[..] else {
        anyhow::bail!("--background takes three numbers r,g,b (0-255)");
    };
    Ok([r, g, b].map(|c| preview::srgb_to_linear(c as f32 / 255.0)))
}

pub fn run_render(global: &Global, a: &RenderArgs) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let background = background(&a.background)?;
    let sky = a.sky.as_deref().map(Panorama::load).transpose()?;
    let mut scene = open_scene(&a.scene)?;
    let plan = load_plan(&a.views, &scene, &a.scene)?;
    if a.labels {
        // The G-buffer's semantic channel reads the scene's label textures, as `stylize` does.
        label_scene(&scene, &ClassMap::default())?.apply(&mut scene);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let textures = RegionTextures::load(&scene)?;
    let ctx = global.context()?;
    let mut renderer = GBufferRenderer::new(&ctx, &scene, plan.width, plan.height, a.samples)?;
    renderer.set_memory_budget(a.gpu_budget_mib << 20);
    let views = &plan.views[..a.limit.unwrap_or(usize::MAX).min(plan.views.len())];
    let progress = bar(views.len() as u64, "render");
    let mut images = Vec::new();
    let mut uploads = 0;
    let mut coverage = 0.0;
    for v in views {
        let camera = v.camera();
        let gbuf = renderer.render(&camera)?;
        uploads += renderer.last_stats().uploaded_chunks;
        coverage += gbuf.coverage().iter().sum::<f32>() as f64 / (gbuf.width * gbuf.height) as f64;
        let backdrop = match &sky {
            Some(pano) => Backdrop::Sky(pano, camera),
            None => Backdrop::Colour(background),
        };
        let px = preview::shade(&gbuf, &textures, &backdrop);
        let img = preview::to_srgb8(&px, gbuf.width, gbuf.height);
        preview::write_png(&img, &a.out.join(format!("view_{:04}.png", v.index)))?;
        if a.labels {
            let ids = labels::pixel_labels(&gbuf);
            let ids = image::GrayImage::from_raw(gbuf.width, gbuf.height, ids)
                .expect("one class per pixel");
            let path = a.out.join(format!("view_{:04}_labels.png", v.index));
            stylecity::io::write_atomic(&path, |f| {
                ids.write_to(f, image::ImageFormat::Png)
                    .map_err(std::io::Error::other)
            })?;
        }
        images.push(img);
        progress.inc(1);
    }
    progress.finish_and_clear();
    preview::write_contact_sheet(&images, &a.out.join("contact_sheet.png"))?;
    let mut m = Map::new();
    m.insert("views".into(), json!(images.len()));
    m.insert("chunks_uploaded".into(), json!(uploads));
    m.insert(
        "chunks_uploaded_per_view".into(),
        json!((uploads as f64 / images.len().max(1) as f64 * 100.0).round() / 100.0),
    );
    m.insert(
        "mean_pixel_coverage".into(),
        json!((coverage / images.len().max(1) as f64 * 1000.0).round() / 1000.0),
    );
    m.insert(
        "seconds".into(),
        json!((started.elapsed().as_secs_f64() * 100.0).round() / 100.0),
    );
    m.insert("out".into(), json!(a.out.display().to_string()));
    summary(global, &m);
    Ok(())
}
