//! `stylecity field fit` and `stylecity field bake`.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Map};
use stylecity::atlas::cache::parse_byte_size;
use stylecity::atlas::{Atlas, AtlasCache};
use stylecity::bake::bake_image;
use stylecity::field::{
    self, distill, psnr, AdamConfig, DistillConfig, DistillSource, Field, FieldConfig, ImageTexels,
    RegionGrid, Texel, Trainer,
};
use stylecity::gpu::Context;
use stylecity::render::sampler::Texels;
use stylecity::scene::Wrap;

use super::{summary, Global};

#[derive(clap::Subcommand)]
pub enum FieldCommand {
    /// Distil a field from a texture image (the paper's L_tex).
    Fit(FitArgs),
    /// Evaluate a field on a W×H texel grid and write PNG (8-bit), EXR (half) or an .atlas store.
    Bake(BakeArgs),
}

#[derive(clap::Args)]
pub struct FitArgs {
    /// A PNG/JPEG image, or an `.atlas` store (`stylecity atlas ingest`) for textures beyond RAM.
    #[arg(long)]
    texture: PathBuf,
    /// GPU memory for resident atlas tiles when --texture is an .atlas (e.g. 512MiB, 2GiB).
    #[arg(long = "memory-budget", default_value = "512MiB")]
    memory_budget: String,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 500)]
    steps: u32,
    /// Samples per step (a multiple of 4).
    #[arg(long, default_value_t = 16384)]
    batch: u32,
    /// Grid levels (`stylize` calls it --grid-levels; its --levels are view-plan levels).
    #[arg(long, visible_alias = "grid-levels", default_value_t = 16)]
    levels: u32,
    #[arg(long, default_value_t = 2)]
    features: u32,
    #[arg(long = "log2-table", default_value_t = 19)]
    log2_table: u32,
    #[arg(long = "base-resolution", default_value_t = 16)]
    base_resolution: u32,
    /// Cells of the finest grid level along the texture's larger side, the other side in the
    /// texture's aspect (default: the larger side, one cell per texel, at least the base
    /// resolution and at most 65535).
    #[arg(long)]
    finest: Option<u32>,
    /// MLP width: 16, 32 or 64.
    #[arg(long, default_value_t = 64)]
    width: u32,
    /// Hidden layers.
    #[arg(long, default_value_t = 2)]
    layers: u32,
    #[arg(long, default_value_t = 1e-2)]
    lr: f32,
    /// L2 weight decay added to every non-zero gradient.
    #[arg(long = "weight-decay", default_value_t = 0.0)]
    weight_decay: f32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(clap::Args)]
pub struct BakeArgs {
    #[arg(long)]
    field: PathBuf,
    /// Output size, e.g. 2048x1536.
    #[arg(long)]
    size: String,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    region: u32,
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

/// Where distillation targets come from: an image decoded in RAM, or an atlas store streamed
/// through the GPU tile cache. Either is one region whose every texel is drawn.
enum Source {
    Image(ImageTexels),
    Atlas {
        cache: Box<AtlasCache>,
        ctx: Arc<Context>,
    },
}

impl Source {
    fn open(ctx: &Arc<Context>, a: &FitArgs) -> anyhow::Result<Source> {
        if a.texture.extension().and_then(|e| e.to_str()) == Some("atlas") {
            let atlas = Atlas::open(&a.texture)?;
            let budget = parse_byte_size(&a.memory_budget)?;
            Ok(Source::Atlas {
                cache: Box::new(AtlasCache::new(ctx, atlas, budget)?),
                ctx: ctx.clone(),
            })
        } else {
            Ok(Source::Image(ImageTexels {
                texels: load_texture(&a.texture)?,
                wrap: [Wrap::ClampToEdge; 2],
            }))
        }
    }

    fn size(&self) -> (u32, u32) {
        match self {
            Source::Image(t) => (t.texels.width, t.texels.height),
            Source::Atlas { cache, .. } => {
                let h = cache.atlas().header();
                (h.width, h.height)
            }
        }
    }
}

impl DistillSource for Source {
    fn texel_count(&self) -> u64 {
        let (w, h) = self.size();
        w as u64 * h as u64
    }

    fn texel(&self, k: u64) -> Texel {
        let (w, h) = self.size();
        Texel::row_major(k, w, h)
    }

    /// Bilinear colours at `uv` (texel centres at (i+0.5)/size, clamped at the edges).
    fn targets(
        &mut self,
        uv: &[[f32; 2]],
        region: &[u32],
        out: &mut [[f32; 3]],
    ) -> stylecity::Result<()> {
        let (cache, ctx) = match self {
            Source::Image(t) => return t.targets(uv, region, out),
            Source::Atlas { cache, ctx } => (cache, ctx),
        };
        let colours = cache.sample(0, uv)?;
        let rgba: Vec<[f32; 4]> = ctx.readback(&colours, 0, uv.len())?;
        for (c, o) in rgba.iter().zip(out.iter_mut()) {
            *o = [c[0], c[1], c[2]];
        }
        Ok(())
    }

    /// The stored colours; an atlas hands back each tile's mapped pages once it has been read.
    fn stored(&mut self, ks: &[u64]) -> stylecity::Result<Vec<[f32; 3]>> {
        let (w, h) = self.size();
        let cache = match self {
            Source::Image(t) => return t.stored(ks),
            Source::Atlas { cache, .. } => cache,
        };
        let atlas = cache.atlas();
        let tile = atlas.header().tile;
        let tile_of = |k: u64| {
            let t = Texel::row_major(k, w, h);
            (t.x, t.y, (t.x / tile, t.y / tile))
        };
        let mut out = Vec::with_capacity(ks.len());
        for (i, &k) in ks.iter().enumerate() {
            let (x, y, here) = tile_of(k);
            let v = atlas.format().decode(atlas.texel(0, x, y)?);
            if ks.get(i + 1).map(|&n| tile_of(n).2) != Some(here) {
                atlas.release_tile(0, here.0, here.1)?;
            }
            out.push([v[0], v[1], v[2]]);
        }
        Ok(out)
    }

    /// All texels of a small texture; for a large image, one drawn from each run of texels; for a
    /// large atlas, a seeded sample of whole tiles, tile after tile, so that reading them stays
    /// local.
    fn psnr_texels(&self, max: usize, seed: u64) -> Vec<u64> {
        let (tw, th) = self.size();
        let t = match self {
            Source::Image(image) => return image.psnr_texels(max, seed),
            _ if self.texel_count() <= max as u64 => return (0..self.texel_count()).collect(),
            Source::Atlas { cache, .. } => cache.atlas().header().tile,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let (nx, ny) = (tw.div_ceil(t), th.div_ceil(t));
        let mut out = Vec::with_capacity(max);
        while out.len() < max {
            let (bx, by) = (rng.gen_range(0..nx), rng.gen_range(0..ny));
            for y in by * t..((by + 1) * t).min(th) {
                for x in bx * t..((bx + 1) * t).min(tw) {
                    out.push(y as u64 * tw as u64 + x as u64);
                }
            }
        }
        out
    }
}

/// Texel centres PSNR is measured on: all of them up to this many, else a sample of them.
const PSNR_TEXELS: usize = 1 << 22;

fn load_texture(path: &std::path::Path) -> anyhow::Result<Texels> {
    let img =
        image::open(path).with_context(|| format!("cannot read texture {}", path.display()))?;
    Ok(Texels::from_rgb32f(&img.to_rgb32f()))
}

pub fn run(global: &Global, cmd: &FieldCommand) -> anyhow::Result<()> {
    match cmd {
        FieldCommand::Fit(a) => fit(global, a),
        FieldCommand::Bake(a) => bake(global, a),
    }
}

fn fit(global: &Global, a: &FitArgs) -> anyhow::Result<()> {
    let ctx = global.context()?;
    let mut source = Source::open(&ctx, a)?;
    let (tw, th) = source.size();
    // As stylize sizes a grid.
    let finest = (a.finest).unwrap_or_else(|| RegionGrid::texel_side(tw, th, a.base_resolution));
    let config = FieldConfig {
        levels: a.levels,
        features: a.features,
        log2_table: a.log2_table,
        base_resolution: a.base_resolution,
        finest_resolution: finest,
        width: a.width,
        hidden_layers: a.layers,
        regions: 1,
        mlp_per_region: false,
        region_grids: vec![RegionGrid::in_aspect(tw, th, finest, a.log2_table)],
    };
    let field = Field::init(config, a.seed)?;
    if !(a.lr.is_finite() && a.lr > 0.0 && a.weight_decay.is_finite() && a.weight_decay >= 0.0) {
        anyhow::bail!("--lr must be positive and --weight-decay non-negative");
    }
    let adam = AdamConfig {
        lr: a.lr,
        weight_decay: a.weight_decay,
        ..Default::default()
    };
    let mut trainer = Trainer::new(&ctx, &field, a.batch, adam)?;
    let distill_cfg = DistillConfig {
        steps: a.steps,
        psnr_target: None,
        check_every: 0,
        check_texels: 0,
        seed: a.seed,
    };
    let n = a.batch as usize;
    let progress = bar(a.steps as u64, "fit");
    let started = Instant::now();
    let mut loss = f64::NAN;
    distill(
        &mut trainer,
        &mut source,
        &distill_cfg,
        0,
        &mut |trainer, s| {
            if (s.step - 1).is_multiple_of(25) || s.step == a.steps {
                loss = trainer.last_loss(n)?;
                progress.set_message(format!("fit loss={loss:.2e}"));
            }
            progress.inc(1);
            Ok(())
        },
    )?;
    progress.finish_and_clear();
    let train_s = started.elapsed().as_secs_f64();
    let trained = trainer.download()?;
    field::save(&trained, &a.out)?;

    // PSNR over the texture's texel centres (a seeded subset of them for huge atlases).
    let psnr = psnr(&mut trainer, &mut source, PSNR_TEXELS, a.seed)?;

    let mut m = Map::new();
    m.insert("psnr_db".into(), json!((psnr.db * 100.0).round() / 100.0));
    m.insert(
        "samples_per_s".into(),
        json!((a.steps as f64 * n as f64 / train_s).round()),
    );
    m.insert("steps".into(), json!(a.steps));
    m.insert("batch".into(), json!(a.batch));
    m.insert("train_s".into(), json!((train_s * 100.0).round() / 100.0));
    m.insert("loss".into(), json!(loss));
    m.insert("psnr_texels".into(), json!(psnr.texels));
    m.insert("params".into(), json!(trained.params.len()));
    m.insert("out".into(), json!(a.out.display().to_string()));
    summary(global, &m);
    Ok(())
}

fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| anyhow::anyhow!("--size {s}: write it as WIDTHxHEIGHT, e.g. 2048x1536"))?;
    Ok((
        w.parse()
            .with_context(|| format!("--size {s}: bad width"))?,
        h.parse()
            .with_context(|| format!("--size {s}: bad height"))?,
    ))
}

fn bake(global: &Global, a: &BakeArgs) -> anyhow::Result<()> {
    let (w, h) = parse_size(&a.size)?;
    let field = field::load(&a.field)?;
    let ctx = global.context()?;
    let progress = bar(h as u64, "bake");
    let started = Instant::now();
    bake_image(&ctx, &field, a.region, w, h, &a.out, &|rows| {
        progress.set_position(rows as u64)
    })?;
    progress.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let mut m = Map::new();
    m.insert("width".into(), json!(w));
    m.insert("height".into(), json!(h));
    m.insert(
        "texels_per_s".into(),
        json!((w as f64 * h as f64 / secs).round()),
    );
    m.insert("bake_s".into(), json!((secs * 100.0).round() / 100.0));
    m.insert("out".into(), json!(a.out.display().to_string()));
    summary(global, &m);
    Ok(())
}
