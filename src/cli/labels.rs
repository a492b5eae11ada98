//! `stylecity labels`: the 3D semantic texture of a scene, written so that a user can check it.

use std::path::PathBuf;

use anyhow::Context as _;
use serde_json::{json, Map};
use stylecity::labels::scene::{label_scene, ClassMap};
use stylecity::labels::{colourise, pixel_labels, Class};
use stylecity::render::plan::reference_cameras;
use stylecity::render::{preview, GBufferRenderer};
use stylecity::scene::RenderScene;

use super::{summary, Global};

#[derive(clap::Args)]
pub struct LabelsArgs {
    #[arg(long)]
    scene: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// JSON object of names (or feature ids) to classes, looked up before the built-in name table.
    #[arg(long)]
    class_map: Option<PathBuf>,
    /// Preview views rendered around the scene.
    #[arg(long, default_value_t = 4)]
    views: usize,
    #[arg(long, default_value_t = 384)]
    resolution: u32,
}

/// Writes per region `region_NNN_labels.png` (8-bit grey class ids, in the region texture's UV
/// layout) and `region_NNN_labels_colour.png`, and `preview.png`, views of the scene coloured by
/// class.
pub fn run(global: &Global, a: &LabelsArgs) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let class_map = match &a.class_map {
        Some(p) => ClassMap::load(p)?,
        None => ClassMap::default(),
    };
    let mut scene = RenderScene::open(&a.scene)?;
    let labels = label_scene(&scene, &class_map)?;
    labels.apply(&mut scene);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut counts = [0u64; 9];
    for (r, map) in labels.maps.iter().enumerate() {
        let grey = image::GrayImage::from_raw(map.width, map.height, map.labels.clone())
            .context("a label map of the wrong size")?;
        for &l in &map.labels {
            if let Some(c) = counts.get_mut(l as usize) {
                *c += 1;
            }
        }
        let path = a.out.join(format!("region_{r:03}_labels.png"));
        grey.save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        let colour = a.out.join(format!("region_{r:03}_labels_colour.png"));
        preview::write_png(&colourise(&grey), &colour)?;
    }
    let ctx = global.context()?;
    let mut renderer = GBufferRenderer::new(&ctx, &scene, a.resolution, a.resolution, 1)?;
    let mut images = Vec::new();
    for cam in reference_cameras(&scene, a.views) {
        let g = renderer.render(&cam)?;
        let px = pixel_labels(&g);
        let grey = image::GrayImage::from_raw(g.width, g.height, px).context("view size")?;
        images.push(colourise(&grey));
    }
    preview::write_contact_sheet(&images, &a.out.join("preview.png"))?;
    let total: u64 = counts.iter().sum();
    let mut m = Map::new();
    m.insert("regions".into(), json!(labels.maps.len()));
    m.insert("labels".into(), json!(labels.summary()));
    for c in Class::ALL.into_iter().filter(|&c| counts[c as usize] > 0) {
        let share = counts[c as usize] as f64 / total.max(1) as f64;
        m.insert(
            format!("texels_{}", c.name()),
            json!((share * 1e4).round() / 1e4),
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
