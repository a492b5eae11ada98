//! `stylecity vgg features`: VGG-19 feature taps of an image, as safetensors.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context as _;
use serde_json::{json, Map};
use stylecity::vgg::net::{Network, Tap};
use stylecity::vgg::weights::VggWeights;

use super::{summary, Global};

#[derive(clap::Subcommand)]
pub enum VggCommand {
    /// Run VGG-19 on an image exactly as given (no resizing) and write its feature taps as f32
    /// [C, H, W] safetensors named relu1_1, relu2_1, relu3_1, relu4_1, relu5_1, relu4_2.
    Features {
        image: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Comma-separated taps (default: all six).
        #[arg(
            long,
            default_value = "relu1_1,relu2_1,relu3_1,relu4_1,relu5_1,relu4_2"
        )]
        layers: String,
        /// VGG-19 weights file (default: the cache `stylecity weights fetch` fills).
        #[arg(long)]
        weights: Option<PathBuf>,
    },
}

/// The weights named on the command line, else the default cache.
pub fn load_weights(path: Option<&std::path::Path>) -> anyhow::Result<VggWeights> {
    Ok(match path {
        Some(p) => VggWeights::load(p)?,
        None => VggWeights::load_default()?,
    })
}

/// An image file as interleaved RGB f32 in 0-1 (alpha dropped, grey expanded).
pub fn load_rgb(path: &std::path::Path) -> anyhow::Result<(Vec<f32>, u32, u32)> {
    let img = image::open(path)
        .with_context(|| format!("cannot read image {}", path.display()))?
        .to_rgb32f();
    let (w, h) = img.dimensions();
    Ok((img.into_raw(), w, h))
}

pub fn run(global: &Global, cmd: &VggCommand) -> anyhow::Result<()> {
    match cmd {
        VggCommand::Features {
            image,
            out,
            layers,
            weights,
        } => {
            let taps = Tap::parse_list(layers)?;
            anyhow::ensure!(!taps.is_empty(), "--layers names no tap");
            let weights = load_weights(weights.as_deref())?;
            let (rgb, w, h) = load_rgb(image)?;
            let ctx = global.context()?;
            let started = std::time::Instant::now();
            let net = Network::new(&ctx, &weights)?;
            let features = net.features(&rgb, w, h, &taps)?;
            let seconds = started.elapsed().as_secs_f64();
            let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = features
                .iter()
                .map(|(t, s, v)| {
                    (
                        t.name().to_string(),
                        vec![s.channels as usize, s.height as usize, s.width as usize],
                        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    )
                })
                .collect();
            let views = bytes
                .iter()
                .map(|(name, shape, data)| {
                    safetensors::tensor::TensorView::new(
                        safetensors::Dtype::F32,
                        shape.clone(),
                        data,
                    )
                    .map(|v| (name.clone(), v))
                })
                .collect::<Result<Vec<_>, _>>()?;
            let meta = std::collections::HashMap::from([
                ("format".to_string(), "stylecity-vgg19-features".to_string()),
                (
                    "preprocess".to_string(),
                    weights.preprocess().name().to_string(),
                ),
            ]);
            let file = safetensors::serialize(views, &Some(meta))?;
            stylecity::io::write_atomic(out, |f| f.write_all(&file))?;
            let mut m = Map::new();
            m.insert("out".into(), json!(out.display().to_string()));
            m.insert("width".into(), json!(w));
            m.insert("height".into(), json!(h));
            m.insert(
                "layers".into(),
                json!(taps.iter().map(|t| t.name()).collect::<Vec<_>>().join(",")),
            );
            m.insert("seconds".into(), json!((seconds * 1000.0).round() / 1000.0));
            summary(global, &m);
            Ok(())
        }
    }
}
