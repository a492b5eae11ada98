//! `stylecity style2d`: classic neural style transfer on one image. The pixels themselves,
//! initialised from the content image, are optimised with Adam under the VGG-19 content and
//! style losses (mean/std, or Gram for the global term): the loss network end to end, without
//! any texture field. With the content's labels (`--labels`, e.g. a stylize run's
//! `previews/labels_NN.png`) the local semantic term joins, against the style's labels as
//! `stylize` takes them, and the summary gives `eval`'s per-class colour distances: a fast
//! testbed for what moves the colours.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use image::imageops::FilterType;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Map};
use stylecity::cpu::adam::adam;
use stylecity::eval::{class_distances, ClassColours};
use stylecity::field::AdamConfig;
use stylecity::labels;
use stylecity::loss::{LossConfig, PerceptualLoss, COLOUR_WEIGHT};

use super::Statistic;
use stylecity::stylize::style::Rgb;
use stylecity::vgg::net::Tap;

use super::vgg::load_weights;
use super::{summary, Global};

#[derive(clap::Args)]
pub struct Style2dArgs {
    #[arg(long)]
    content: PathBuf,
    #[arg(long)]
    style: PathBuf,
    /// The stylised image (PNG); `<stem>_side.png` beside it shows content | style | result.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 200)]
    steps: u32,
    /// Long side of the optimised image, in pixels (the content is resized to it).
    #[arg(long, default_value_t = 256)]
    size: u32,
    /// Long side the style image is resized to before its statistics are taken (default --size).
    #[arg(long)]
    style_size: Option<u32>,
    #[arg(long, default_value_t = 10.0)]
    content_weight: f32,
    #[arg(long, default_value_t = 1.0)]
    style_weight: f32,
    /// Adam step size on pixels in 0-1.
    #[arg(long, default_value_t = 0.02)]
    lr: f32,
    /// The VGG-19 taps of the style terms, comma-separated (as `stylize --style-taps`).
    #[arg(long = "style-taps", value_delimiter = ',', value_parser = parse_tap,
          default_value = "relu2_1,relu3_1,relu4_1")]
    style_taps: Vec<Tap>,
    /// The content image's class ids (8-bit PNG of its size, e.g. `previews/labels_NN.png`):
    /// adds the local semantic style term and the per-class colour figures.
    #[arg(long)]
    labels: Option<PathBuf>,
    /// The style image's class ids; default: its `NAME.labels.png`, else the heuristic.
    #[arg(long = "style-labels", requires = "labels")]
    style_labels: Option<PathBuf>,
    /// λ_ls, the local semantic style weight (with --labels).
    #[arg(long = "semantic-weight", default_value_t = 0.1)]
    semantic_weight: f32,
    /// λ_col, the colour term's weight: per class with --labels, over the image without (0: off).
    #[arg(long = "colour-weight", default_value_t = COLOUR_WEIGHT)]
    colour_weight: f32,
    /// What the global style term matches: the channels' mean and std (the paper's), or their
    /// Gram matrices (Gatys et al.), which also match how channels co-occur: brush strokes.
    /// The semantic and colour terms (with --labels) match mean/std either way.
    #[arg(long = "style-statistic", value_enum, default_value_t = Statistic::MeanStd)]
    style_statistic: Statistic,
    /// VGG-19 weights file (default: the cache `stylecity weights fetch` fills).
    #[arg(long)]
    weights: Option<PathBuf>,
}

fn parse_tap(name: &str) -> Result<Tap, String> {
    Tap::parse(name).map_err(|e| e.to_string())
}

/// Class ids resized (nearest) to `w`×`h`: labels follow their image's resize.
fn labels_resized(labels: &image::GrayImage, w: u32, h: u32) -> Vec<u8> {
    image::imageops::resize(labels, w, h, FilterType::Nearest).into_raw()
}

/// Opens an image and resizes it so that its long side is `long` pixels.
fn load_resized(path: &Path, long: u32) -> anyhow::Result<image::Rgb32FImage> {
    let img = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    let (w, h) = (img.width(), img.height());
    let scale = long as f64 / w.max(h) as f64;
    let (nw, nh) = (
        ((w as f64 * scale).round() as u32).max(1),
        ((h as f64 * scale).round() as u32).max(1),
    );
    Ok(img.resize_exact(nw, nh, FilterType::Lanczos3).to_rgb32f())
}

fn to_rgb8(rgb: &[f32], w: u32, h: u32) -> image::RgbImage {
    let bytes = rgb
        .iter()
        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    image::RgbImage::from_raw(w, h, bytes).expect("w*h*3 bytes")
}

/// The result's pixels as an sRGB-encoded image (clamped to 0-1, as written).
fn rgb_of(data: &[f32], width: u32, height: u32) -> Rgb {
    Rgb {
        width,
        height,
        data: data.iter().map(|v| v.clamp(0.0, 1.0)).collect(),
    }
}

fn write_png(path: &Path, img: &image::RgbImage) -> anyhow::Result<()> {
    stylecity::io::write_atomic(path, |f| {
        img.write_to(f, image::ImageFormat::Png)
            .map_err(std::io::Error::other)
    })?;
    Ok(())
}

/// Adam over the pixels (the one host Adam, `cpu::adam`), kept inside [0, 1] after each step.
struct PixelAdam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    lr: f32,
}

impl PixelAdam {
    fn step(&mut self, x: &mut [f32], g: &[f32]) {
        self.t += 1;
        // Kingma and Ba's defaults: pixels want a longer second-moment memory than a hash grid.
        let cfg = AdamConfig {
            lr: self.lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        };
        // `adam` clears the gradients it uses; the loss keeps its own.
        let mut grads = g.to_vec();
        adam(
            x,
            &mut grads,
            &mut self.m,
            &mut self.v,
            &cfg.push(x.len() as u32, self.t),
        );
        for p in x.iter_mut() {
            *p = p.clamp(0.0, 1.0);
        }
    }
}

pub fn run(global: &Global, a: &Style2dArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.steps >= 1, "--steps must be at least 1");
    anyhow::ensure!(
        a.size >= 16,
        "--size {} is too small: the style taps need at least 8x8 pixels after resizing (use 16 or more)",
        a.size
    );
    anyhow::ensure!(a.lr > 0.0 && a.lr.is_finite(), "--lr must be positive");
    let weights = load_weights(a.weights.as_deref())?;
    let content = load_resized(&a.content, a.size)?;
    let style = load_resized(&a.style, a.style_size.unwrap_or(a.size))?;
    let (w, h) = content.dimensions();
    // Labels at their images' full size, for the colour figures, and at the optimised sizes.
    let classes = match &a.labels {
        Some(path) => {
            let view = image::open(path)
                .with_context(|| format!("cannot read the labels {}", path.display()))?
                .to_luma8();
            let (cw, ch) = image::image_dimensions(&a.content)?;
            anyhow::ensure!(
                view.dimensions() == (cw, ch),
                "the labels {} are {}x{}; the content image is {cw}x{ch}",
                path.display(),
                view.width(),
                view.height()
            );
            let full = stylecity::stylize::style::load_style(&a.style)?;
            let (style_ids, source) =
                labels::style::resolve(a.style_labels.as_deref(), &a.style, &full)?;
            Some((view, full, style_ids, source))
        }
        None => None,
    };
    let view_labels = classes.as_ref().map(|(v, ..)| labels_resized(v, w, h));
    let style_labels =
        (classes.as_ref()).map(|(.., s, _)| labels_resized(s, style.width(), style.height()));
    let ctx = global.context()?;
    let cfg = LossConfig {
        content_weight: a.content_weight,
        style_weight: a.style_weight,
        semantic_weight: a.semantic_weight,
        colour_weight: a.colour_weight,
        style: a.style_statistic.into(),
        style_taps: a.style_taps.clone(),
        ..LossConfig::default()
    };
    let mut loss = PerceptualLoss::new(&ctx, &weights, w, h, cfg)?;
    let style_targets = loss.style_targets(
        style.as_raw(),
        style.width(),
        style.height(),
        style_labels.as_deref(),
    )?;
    let content_targets = loss.content_targets(content.as_raw())?;

    let mut z = content.as_raw().clone();
    let mut adam = PixelAdam {
        m: vec![0.0; z.len()],
        v: vec![0.0; z.len()],
        t: 0,
        lr: a.lr,
    };
    let bar = ProgressBar::new(a.steps as u64).with_message("style2d");
    if let Ok(style) = ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed}<{eta}")
    {
        bar.set_style(style);
    }
    let started = std::time::Instant::now();
    let mut first = None;
    for _ in 0..a.steps {
        let value = loss.eval(
            &z,
            None,
            view_labels.as_deref(),
            &content_targets,
            &style_targets,
        )?;
        anyhow::ensure!(value.total.is_finite(), "the loss diverged (lower --lr)");
        adam.step(&mut z, &value.grad);
        first.get_or_insert((value.content, value.style, value.semantic, value.colour));
        bar.inc(1);
    }
    let ms_per_step = started.elapsed().as_secs_f64() * 1000.0 / a.steps as f64;
    // The losses of the final pixels, after the last update.
    let end = loss.eval(
        &z,
        None,
        view_labels.as_deref(),
        &content_targets,
        &style_targets,
    )?;
    bar.finish_and_clear();
    let (c0, s0, sem0, col0) = first.expect("at least one step");

    let result = to_rgb8(&z, w, h);
    write_png(&a.out, &result)?;
    let style_small = image::imageops::resize(
        &to_rgb8(style.as_raw(), style.width(), style.height()),
        ((style.width() as f64 * h as f64 / style.height() as f64).round() as u32).max(1),
        h,
        FilterType::Triangle,
    );
    let mut side = image::RgbImage::new(2 * w + style_small.width(), h);
    image::imageops::replace(&mut side, &to_rgb8(content.as_raw(), w, h), 0, 0);
    image::imageops::replace(&mut side, &style_small, w as i64, 0);
    image::imageops::replace(&mut side, &result, (w + style_small.width()) as i64, 0);
    let stem = a
        .out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "style2d".into());
    let side_path = a.out.with_file_name(format!("{stem}_side.png"));
    write_png(&side_path, &side)?;

    let round = |v: f32| json!((v as f64 * 1e4).round() / 1e4);
    let mut m = Map::new();
    m.insert("steps".into(), json!(a.steps));
    m.insert("width".into(), json!(w));
    m.insert("height".into(), json!(h));
    m.insert("content_loss_start".into(), round(c0));
    m.insert("content_loss_end".into(), round(end.content));
    m.insert("style_loss_start".into(), round(s0));
    m.insert("style_loss_end".into(), round(end.style));
    m.insert("colour_loss_start".into(), round(col0));
    m.insert("colour_loss_end".into(), round(end.colour));
    if let (Some((_, full, style_ids, source)), Some(ids)) = (&classes, &view_labels) {
        m.insert("semantic_loss_start".into(), round(sem0));
        m.insert("semantic_loss_end".into(), round(end.semantic));
        m.insert("style_labels".into(), json!(source));
        // eval's figures: the content (before) and the result (after) at the result's size.
        let mut figures = (ClassColours::default(), ClassColours::default());
        figures.0.add(&rgb_of(content.as_raw(), w, h), ids)?;
        figures.1.add(&rgb_of(&z, w, h), ids)?;
        let mut style_colours = ClassColours::default();
        style_colours.add(&Rgb::from_image(full), style_ids.as_raw())?;
        for d in class_distances(&figures.0, &figures.1, &style_colours) {
            let name = d.class.name();
            m.insert(
                format!("{name}_de_before"),
                json!((d.before * 100.0).round() / 100.0),
            );
            m.insert(
                format!("{name}_de_after"),
                json!((d.after * 100.0).round() / 100.0),
            );
            m.insert(
                format!("{name}_moved"),
                json!((d.moved() * 100.0).round() / 100.0),
            );
        }
    }
    m.insert("ms_per_step".into(), json!(ms_per_step.round()));
    m.insert("out".into(), json!(a.out.display().to_string()));
    m.insert("side".into(), json!(side_path.display().to_string()));
    summary(global, &m);
    Ok(())
}
