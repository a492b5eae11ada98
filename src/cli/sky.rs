//! `stylecity sky`: a style-aligned 360° sky from a style image (see `stylecity::sky::synth`).

use std::path::PathBuf;

use serde_json::{json, Map};
use stylecity::labels;
use stylecity::sky::synth::{synthesize, SkyConfig};
use stylecity::stylize::style::load_style;

use super::{summary, Global};

#[derive(clap::Args)]
pub struct SkyArgs {
    /// The style image whose sky the panorama follows.
    #[arg(long)]
    style: PathBuf,
    /// Folder for sky.exr, sky.png, the cube faces sky_px.png … sky_nz.png and style_labels.png
    /// (the style's classes, sky first, as the synthesis saw them).
    #[arg(long)]
    out: PathBuf,
    /// The style image's class labels (PNG, one class id 0-8 per pixel; 0 is sky). Without it,
    /// a heuristic finds the sky.
    #[arg(long)]
    style_labels: Option<PathBuf>,
    /// Panorama width in pixels (the height is half).
    #[arg(long, default_value_t = 4096)]
    size: u32,
    /// The vertical field of view the style photo is taken to have, degrees.
    #[arg(long, default_value_t = 60.0)]
    style_fov: f32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(global: &Global, a: &SkyArgs) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    if !stylecity::sky::valid_width(a.size) {
        anyhow::bail!(
            "--size {}: give an even panorama width from 16 to {}",
            a.size,
            stylecity::sky::MAX_WIDTH
        );
    }
    let style = load_style(&a.style)?;
    let (style_labels, _) = labels::style::resolve(a.style_labels.as_deref(), &a.style, &style)?;
    let cfg = SkyConfig {
        width: a.size,
        seed: a.seed,
        style_fov_deg: a.style_fov,
    };
    let (pano, report) = synthesize(&style, &style_labels, &cfg)?;
    let files = pano.write(&a.out)?;
    // The classes the sky was taken from, to check a heuristic segmentation by eye.
    stylecity::render::preview::write_png(
        &labels::colourise(&style_labels),
        &a.out.join("style_labels.png"),
    )?;
    let (across, inside) = pano.wrap_steps();
    let mut m = Map::new();
    m.insert("width".into(), json!(pano.width));
    m.insert("height".into(), json!(pano.height));
    m.insert("sky_source".into(), json!(report.source.as_str()));
    m.insert(
        "sky_fraction".into(),
        json!((report.sky_fraction as f64 * 1e4).round() / 1e4),
    );
    m.insert("octaves".into(), json!(report.octaves));
    m.insert(
        "lab_distance".into(),
        json!((report.lab_distance as f64 * 100.0).round() / 100.0),
    );
    m.insert(
        "wrap_step".into(),
        json!((across as f64 * 100.0).round() / 100.0),
    );
    m.insert(
        "neighbour_step_p95".into(),
        json!((inside as f64 * 100.0).round() / 100.0),
    );
    m.insert("exr".into(), json!(files.exr.display().to_string()));
    m.insert("png".into(), json!(files.png.display().to_string()));
    m.insert(
        "total_s".into(),
        json!((started.elapsed().as_secs_f64() * 10.0).round() / 10.0),
    );
    summary(global, &m);
    Ok(())
}
