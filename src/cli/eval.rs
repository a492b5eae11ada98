//! `stylecity eval`: how a restyle did, from before/after renders of the same views: eSSIM,
//! VGG-19 perceptual distance, style distances and the edge-energy ratio (`stylecity::eval`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _};
use image::imageops::FilterType;
use serde_json::{json, Map};
use stylecity::eval::{Evaluator, PairFigures, Summary};
use stylecity::stylize::style::{load_style, Rgb};

use super::vgg::load_weights;
use super::{summary, Global};

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Folder of before images (PNG); each pairs with the file of the same name in --after.
    #[arg(long, requires = "after", conflicts_with = "run")]
    before: Option<PathBuf>,
    #[arg(long, requires = "before")]
    after: Option<PathBuf>,
    /// A `stylize` output folder: its `previews/before_NN.png` and `after_NN.png`.
    #[arg(long, required_unless_present = "before")]
    run: Option<PathBuf>,
    /// The style image the run was given.
    #[arg(long)]
    style: PathBuf,
    /// Long side the style image is resized to before its statistics are taken (stylize's
    /// smallest patch).
    #[arg(long, default_value_t = 256)]
    style_size: u32,
    /// VGG-19 weights file (default: the cache `stylecity weights fetch` fills).
    #[arg(long)]
    weights: Option<PathBuf>,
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

/// The (before, after) paths to compare.
fn pairs(a: &EvalArgs) -> anyhow::Result<Vec<(PathBuf, PathBuf)>> {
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
    Ok(pairs)
}

fn load(path: &Path) -> anyhow::Result<Rgb> {
    let img = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    Ok(Rgb::from_image(&img.to_rgb8()))
}

pub fn run(global: &Global, a: &EvalArgs) -> anyhow::Result<()> {
    let pairs = pairs(a)?;
    let style = load_style(&a.style)?;
    let scale = a.style_size as f64 / style.width().max(style.height()) as f64;
    let (w, h) = (style.width() as f64 * scale, style.height() as f64 * scale);
    let (w, h) = ((w.round() as u32).max(16), (h.round() as u32).max(16));
    let style = image::imageops::resize(&style, w, h, FilterType::Lanczos3);
    let weights = load_weights(a.weights.as_deref())?;
    let ctx = global.context()?;
    let mut evaluator = Evaluator::new(&ctx, &weights, Rgb::from_image(&style));
    let mut figures: Vec<PairFigures> = Vec::new();
    eprintln!("pair  essim  perceptual  style_before  style_after  edge_ratio");
    for (b, after) in &pairs {
        let f = evaluator
            .pair(&load(b)?, &load(after)?)
            .with_context(|| format!("evaluating {} against {}", after.display(), b.display()))?;
        let name = b.file_stem().and_then(|n| n.to_str()).unwrap_or_default();
        eprintln!(
            "{name}  {:.4}  {:.4}  {:.4}  {:.4}  {:.4}",
            f.essim,
            f.perceptual,
            f.style_before,
            f.style_after,
            f.edge_energy_after / f.edge_energy_before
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
    summary(global, &m);
    Ok(())
}
