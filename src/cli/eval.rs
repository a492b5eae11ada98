//! `stylecity eval`: how a restyle did, from before/after renders of the same views: eSSIM,
//! VGG-19 perceptual distance, style distances, the edge-energy ratio, with the views' labels
//! per-class colour distances to the style (`stylecity::eval`) and, with a text, the paper's CLIP
//! score (`clip score`'s path).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _};
use image::imageops::FilterType;
use serde_json::{json, Map};
use stylecity::eval::lod::lod_delta;
use stylecity::eval::{
    class_distances, energy_ratio, ClassColours, Evaluator, PairFigures, Summary,
};
use stylecity::labels;
use stylecity::render::plan::ViewPlan;
use stylecity::render::sampler::Texels;
use stylecity::scene::seam::{SeamConfig, SeamGraph};
use stylecity::scene::RenderScene;
use stylecity::stylize::style::{load_style, Rgb};

use super::clip::{clip_score, weights_path, ClipScorer};
use super::vgg::load_weights;
use super::{summary, Global};

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Folder of before images (PNG); each pairs with the file of the same name in --after.
    #[arg(long, requires = "after", conflicts_with = "run")]
    before: Option<PathBuf>,
    #[arg(long, requires = "before")]
    after: Option<PathBuf>,
    /// A `stylize` output folder: its `previews/before_NN.png` and `after_NN.png`, with the
    /// views' class ids `labels_NN.png`. The figures are also written to `DIR/eval.json` and
    /// into the evaluation section of `DIR/report.html`.
    #[arg(long, required_unless_present = "before")]
    run: Option<PathBuf>,
    /// With --before: a folder of the views' class ids (8-bit PNG, the name of the before
    /// image), for the per-class colour distances.
    #[arg(long, requires = "before")]
    labels: Option<PathBuf>,
    /// The style image the run was given.
    #[arg(long)]
    style: PathBuf,
    /// The style image's class ids (as `stylize --style-labels`); default: the map beside the
    /// style (`NAME.labels.png`), else the heuristic segmenter's, as `stylize` takes them.
    #[arg(long = "style-labels")]
    style_labels: Option<PathBuf>,
    /// Long side the style image is resized to before its statistics are taken (stylize's
    /// smallest patch).
    #[arg(long, default_value_t = 256)]
    style_size: u32,
    /// The original scene (glTF/GLB, OBJ or 3D Tiles folder), for `seam_delta`: the mean
    /// ΔE*ab across its seams (README, "Seams"), before and after; with --run and a 3D Tiles
    /// set with textured tiles at two depths or more, also `lod_delta_before` (on it) and
    /// `lod_delta_after` (on the run's scene/), over the run's planned views (README, "Levels
    /// of detail").
    #[arg(long)]
    scene: Option<PathBuf>,
    /// The restyled scene of the same geometry, for `seam_delta_after`; with --run, the run's
    /// `scene/` copy of --scene by default.
    #[arg(long = "stylized-scene", requires = "scene")]
    stylized_scene: Option<PathBuf>,
    /// VGG-19 weights file (default: the cache `stylecity weights fetch` fills).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// The text the run was steered by: the paper's CLIP score of the views against it,
    /// `clip_score_before` and `clip_score_after` (the mean over the views of max(cos, 0), each
    /// view scored as `clip score` scores it). Needs CLIP weights.
    #[arg(long)]
    text: Option<String>,
    /// CLIP ViT weights for --text (else $STYLECITY_CLIP_WEIGHTS), in any layout `clip score`
    /// reads.
    #[arg(long = "clip-weights", requires = "text")]
    clip_weights: Option<PathBuf>,
}

/// The PNG files of a folder, by name.
fn pngs(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read the folder {}", dir.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()?;
    out.retain(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")));
    out.sort();
    Ok(out)
}

/// One view to compare: its before and after images and, if it has them, its class ids.
struct Pair {
    before: PathBuf,
    after: PathBuf,
    labels: Option<PathBuf>,
}

/// The views to compare.
fn pairs(a: &EvalArgs) -> anyhow::Result<Vec<Pair>> {
    let pairs: Vec<(PathBuf, PathBuf)> = match (&a.run, &a.before, &a.after) {
        (Some(run), ..) => {
            let previews = run.join("previews");
            let befores = pngs(&previews)?.into_iter().filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("before_"))
            });
            befores
                .map(|b| {
                    let name = b.file_name().and_then(|n| n.to_str()).unwrap_or_default();
                    let after = previews.join(name.replacen("before_", "after_", 1));
                    (b, after)
                })
                .collect()
        }
        (None, Some(before), Some(after)) => pngs(before)?
            .into_iter()
            .map(|b| {
                let name = b.file_name().expect("a file").to_owned();
                (b, after.join(name))
            })
            .collect(),
        _ => bail!("give --run DIR, or --before DIR and --after DIR"),
    };
    if pairs.is_empty() {
        bail!("no before images (PNG) to evaluate");
    }
    for (b, after) in &pairs {
        if !after.is_file() {
            bail!("{} has no after image {}", b.display(), after.display());
        }
    }
    let labels_of = |before: &Path| -> Option<PathBuf> {
        let name = before.file_name()?.to_str()?;
        match (&a.run, &a.labels) {
            (Some(_), _) => Some(before.with_file_name(name.replacen("before_", "labels_", 1))),
            (None, Some(dir)) => Some(dir.join(name)),
            (None, None) => None,
        }
    };
    Ok(pairs
        .into_iter()
        .map(|(before, after)| {
            let labels = labels_of(&before);
            Pair {
                before,
                after,
                labels,
            }
        })
        .collect())
}

/// Class ids of a label PNG (its first channel), checked against the image size.
fn load_labels(path: &Path, img: &Rgb) -> anyhow::Result<Vec<u8>> {
    let ids = image::open(path)
        .with_context(|| format!("cannot read the labels {}", path.display()))?
        .to_luma8();
    if ids.dimensions() != (img.width, img.height) {
        bail!(
            "the labels {} are {}x{}; their view is {}x{}",
            path.display(),
            ids.width(),
            ids.height(),
            img.width,
            img.height
        );
    }
    Ok(ids.into_raw())
}

fn load(path: &Path) -> anyhow::Result<Rgb> {
    let img = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    Ok(Rgb::from_image(&img.to_rgb8()))
}

/// `seam_delta` of the original scene and, where one is given or the run holds one, of the
/// restyled one: (pairs, before, after).
fn seams(a: &EvalArgs) -> anyhow::Result<Option<(usize, f64, Option<f64>)>> {
    let Some(original) = &a.scene else {
        return Ok(None);
    };
    let scene = RenderScene::open(original)?;
    let graph = SeamGraph::build(&scene, &SeamConfig::default());
    let delta = |s: &RenderScene| {
        graph.delta_by_region(s.regions().len(), |r| {
            let img = Texels::from_rgba8(&s.decode_region_texture(r)?);
            Ok((img, s.regions()[r].wrap))
        })
    };
    let before = delta(&scene)?;
    let main = if original.is_dir() {
        PathBuf::from("tileset.json")
    } else {
        PathBuf::from(original.file_name().context("--scene names no file")?)
    };
    let stylized = match (&a.stylized_scene, &a.run) {
        (Some(p), _) => Some(p.clone()),
        (None, Some(run)) => Some(run.join("scene").join(main)),
        (None, None) => None,
    };
    let Some(path) = stylized else {
        return Ok(Some((graph.pairs.len(), before, None)));
    };
    let after = RenderScene::open(&path)
        .with_context(|| format!("cannot open the restyled scene {}", path.display()))?;
    let same = |r: &stylecity::scene::RegionInfo| (r.file.clone(), r.image, r.width, r.height);
    if !after
        .regions()
        .iter()
        .map(same)
        .eq(scene.regions().iter().map(same))
        || after.triangle_count() != scene.triangle_count()
    {
        bail!(
            "{} is not a restyle of {}: its textures or triangles differ",
            path.display(),
            original.display()
        );
    }
    Ok(Some((graph.pairs.len(), before, Some(delta(&after)?))))
}

pub fn run(global: &Global, a: &EvalArgs) -> anyhow::Result<()> {
    // Missing CLIP weights are refused before any work, as `stylize --text` refuses them.
    let clip_weights = a
        .text
        .as_ref()
        .map(|_| weights_path(a.clip_weights.as_deref(), "--clip-weights", "eval --text"))
        .transpose()?;
    let pairs = pairs(a)?;
    let seams = seams(a)?;
    let style = load_style(&a.style)?;
    let (style_labels, _) = labels::style::resolve(a.style_labels.as_deref(), &a.style, &style)?;
    let mut style_colours = ClassColours::default();
    style_colours.add(&Rgb::from_image(&style), style_labels.as_raw())?;
    let (mut before_colours, mut after_colours) =
        (ClassColours::default(), ClassColours::default());
    let mut labelled = 0;
    let scale = a.style_size as f64 / style.width().max(style.height()) as f64;
    let (w, h) = (style.width() as f64 * scale, style.height() as f64 * scale);
    let (w, h) = ((w.round() as u32).max(16), (h.round() as u32).max(16));
    let style = image::imageops::resize(&style, w, h, FilterType::Lanczos3);
    let weights = load_weights(a.weights.as_deref())?;
    let ctx = global.context()?;
    let mut evaluator = Evaluator::new(&ctx, &weights, Rgb::from_image(&style));
    let scorer = match (&clip_weights, &a.text) {
        (Some(path), Some(text)) => Some(ClipScorer::new(&ctx, path, text)?),
        _ => None,
    };
    let mut figures: Vec<PairFigures> = Vec::new();
    let (mut clip_before, mut clip_after) = (Vec::new(), Vec::new());
    let clip_columns = if scorer.is_some() {
        "  clip_before  clip_after"
    } else {
        ""
    };
    eprintln!(
        "pair  essim  perceptual  style_before  style_after  edge_ratio  relative_edge_ratio\
         {clip_columns}"
    );
    for Pair {
        before: b,
        after,
        labels,
    } in &pairs
    {
        let (before_img, after_img) = (load(b)?, load(after)?);
        let f = evaluator
            .pair(&before_img, &after_img)
            .with_context(|| format!("evaluating {} against {}", after.display(), b.display()))?;
        // A run's views have labels; a folder without a labels file for a view is left out of
        // the per-class figures only.
        if let Some(path) = labels.as_ref().filter(|p| p.is_file()) {
            let ids = load_labels(path, &before_img)?;
            before_colours.add(&before_img, &ids)?;
            after_colours.add(&after_img, &ids)?;
            labelled += 1;
        }
        let mut clip = String::new();
        if let Some(scorer) = &scorer {
            let (cb, ca) = (scorer.cosine(b)?, scorer.cosine(after)?);
            clip = format!("  {cb:.4}  {ca:.4}");
            clip_before.push(cb);
            clip_after.push(ca);
        }
        let name = b.file_stem().and_then(|n| n.to_str()).unwrap_or_default();
        eprintln!(
            "{name}  {:.4}  {:.4}  {:.4}  {:.4}  {:.4}  {:.4}{clip}",
            f.essim,
            f.perceptual,
            f.style_before,
            f.style_after,
            energy_ratio(f.edge_energy_before, f.edge_energy_after),
            energy_ratio(f.relative_edge_energy_before, f.relative_edge_energy_after)
        );
        figures.push(f);
    }
    let s = Summary::of(&figures)?;
    let round = |v: f64| json!((v * 1e4).round() / 1e4);
    let mut m = Map::new();
    m.insert("pairs".into(), json!(s.pairs));
    m.insert("essim".into(), round(s.essim));
    m.insert("essim_min".into(), round(s.essim_min));
    m.insert("perceptual".into(), round(s.perceptual));
    m.insert("style_before".into(), round(s.style_before));
    m.insert("style_after".into(), round(s.style_after));
    m.insert("edge_energy_ratio".into(), round(s.edge_energy_ratio));
    m.insert(
        "relative_edge_energy_ratio".into(),
        round(s.relative_edge_energy_ratio),
    );
    m.insert("labelled_pairs".into(), json!(labelled));
    if let (Some(scorer), Some(text)) = (&scorer, &a.text) {
        m.insert("clip_score_before".into(), round(clip_score(&clip_before)));
        m.insert("clip_score_after".into(), round(clip_score(&clip_after)));
        m.insert("clip_text".into(), json!(text));
        m.insert(
            "clip_weights".into(),
            json!(scorer.path.display().to_string()),
        );
    }
    let classes = class_distances(&before_colours, &after_colours, &style_colours);
    if !classes.is_empty() {
        eprintln!("class  delta_e_before  delta_e_after  moved");
    }
    for d in &classes {
        let name = d.class.name();
        eprintln!("{name}  {:.2}  {:.2}  {:.3}", d.before, d.after, d.moved());
        m.insert(format!("{name}_delta_e_before"), round(d.before));
        m.insert(format!("{name}_delta_e_after"), round(d.after));
        m.insert(format!("{name}_moved"), round(d.moved()));
    }
    if let Some(least) = classes.iter().map(|d| d.moved()).reduce(f64::min) {
        m.insert("classes_moved_min".into(), round(least));
    }
    if let Some((n, before, after)) = seams {
        m.insert("seam_pairs".into(), json!(n));
        m.insert("seam_delta_before".into(), round(before));
        if let Some(after) = after {
            m.insert("seam_delta_after".into(), round(after));
        }
    }
    // Levels of detail exist only in a 3D Tiles set.
    let tileset = |p: &Path| p.is_dir() || p.extension().is_some_and(|e| e == "json");
    if let (Some(scene), Some(run)) = (&a.scene, &a.run) {
        if tileset(scene) {
            lod_figures(&ctx, scene, run, &mut m)?;
        }
    }
    if let Some(run) = &a.run {
        // The run's report shows them too; eval.json keeps them for tools.
        stylecity::report::add_eval(run, &m)?;
    }
    summary(global, &m);
    Ok(())
}

/// Planned views `lod_delta` renders, spread evenly over the plan (every level is a distance).
const LOD_VIEWS: usize = 8;

/// `lod_delta_before` and `lod_delta_after` of a run over a tileset (`stylecity::eval::lod`).
fn lod_figures(
    ctx: &std::sync::Arc<stylecity::gpu::Context>,
    scene: &Path,
    run: &Path,
    m: &mut Map<String, serde_json::Value>,
) -> anyhow::Result<()> {
    let plan = ViewPlan::load(&run.join("views.json"))?;
    let n = plan.views.len();
    let cameras: Vec<_> = (0..LOD_VIEWS.min(n))
        .map(|i| plan.views[i * n / LOD_VIEWS.min(n)].camera())
        .collect();
    let main = if scene.is_dir() {
        scene.join("tileset.json")
    } else {
        scene.to_path_buf()
    };
    let name = main.file_name().context("--scene names no file")?;
    let after_path = run.join("scene").join(name);
    let size = plan.width;
    let Some(before) = lod_delta(ctx, &main, plan.origin, &cameras, size)
        .with_context(|| format!("--scene {}", scene.display()))?
    else {
        eprintln!(
            "lod_delta not measured: fewer than two depths of {} have textured tiles",
            scene.display()
        );
        return Ok(());
    };
    let after = lod_delta(ctx, &after_path, plan.origin, &cameras, size)?.with_context(|| {
        format!(
            "{}: the run's scene has lost the textured levels of detail of its --scene",
            after_path.display()
        )
    })?;
    let depths = |d: &stylecity::eval::lod::LodDelta| -> Vec<(u32, u32)> {
        d.pairs.iter().map(|p| (p.0, p.1)).collect()
    };
    if depths(&before) != depths(&after) {
        anyhow::bail!(
            "{}: the run's scene has textured tiles at other depths than its --scene ({:?} \
             against {:?}), so their lod_delta pairs do not compare",
            after_path.display(),
            depths(&after),
            depths(&before)
        );
    }
    eprintln!("lod pair  delta_e_before  delta_e_after");
    for (b, a) in before.pairs.iter().zip(&after.pairs) {
        eprintln!("{}-{}  {:.2}  {:.2}", b.0, b.1, b.2, a.2);
    }
    let round = |v: f64| json!((v * 1e4).round() / 1e4);
    m.insert("lod_views".into(), json!(cameras.len()));
    m.insert("lod_delta_before".into(), round(before.delta_e));
    m.insert("lod_delta_after".into(), round(after.delta_e));
    Ok(())
}
