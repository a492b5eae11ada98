//! `stylecity field fit` and `stylecity field bake`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Map};
use stylecity::atlas::cache::parse_byte_size;
use stylecity::atlas::{Atlas, AtlasCache};
use stylecity::bake::bake_image;
use stylecity::field::{self, AdamConfig, Batch, Evaluator, Field, FieldConfig, Trainer};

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
    /// Finest grid resolution (default: the texture's larger side, one cell per texel).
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
/// through the GPU tile cache.
enum Source {
    Image(Texture),
    Atlas(Box<AtlasCache>),
}

impl Source {
    fn open(ctx: &std::sync::Arc<stylecity::gpu::Context>, a: &FitArgs) -> anyhow::Result<Source> {
        if a.texture.extension().and_then(|e| e.to_str()) == Some("atlas") {
            let atlas = Atlas::open(&a.texture)?;
            let budget = parse_byte_size(&a.memory_budget)?;
            Ok(Source::Atlas(Box::new(AtlasCache::new(
                ctx, atlas, budget,
            )?)))
        } else {
            Ok(Source::Image(load_texture(&a.texture)?))
        }
    }

    fn size(&self) -> (usize, usize) {
        match self {
            Source::Image(t) => (t.w, t.h),
            Source::Atlas(c) => {
                let h = c.atlas().header();
                (h.width as usize, h.height as usize)
            }
        }
    }

    /// Bilinear colours at `uv` (texel centres at (i+0.5)/size, clamped at the edges).
    fn targets(
        &mut self,
        ctx: &std::sync::Arc<stylecity::gpu::Context>,
        uv: &[[f32; 2]],
        out: &mut [[f32; 3]],
    ) -> anyhow::Result<()> {
        match self {
            Source::Image(t) => {
                for (p, o) in uv.iter().zip(out.iter_mut()) {
                    *o = t.sample(p[0], p[1]);
                }
            }
            Source::Atlas(c) => {
                let colours = c.sample(0, uv)?;
                let rgba: Vec<[f32; 4]> = ctx.readback(&colours, 0, uv.len())?;
                for (c, o) in rgba.iter().zip(out.iter_mut()) {
                    *o = [c[0], c[1], c[2]];
                }
            }
        }
        Ok(())
    }

    /// Texels to measure PSNR on: all of a small texture; for a large one, a seeded sample of whole
    /// tiles (an atlas's, or 256² blocks), tile after tile, so that reading them stays local.
    fn psnr_texels(&self, rng: &mut ChaCha8Rng) -> Vec<(usize, usize)> {
        let (tw, th) = self.size();
        if tw * th <= PSNR_TEXELS {
            return (0..th).flat_map(|y| (0..tw).map(move |x| (x, y))).collect();
        }
        let t = self.tile();
        let (nx, ny) = (tw.div_ceil(t), th.div_ceil(t));
        let mut out = Vec::with_capacity(PSNR_TEXELS);
        while out.len() < PSNR_TEXELS {
            let (bx, by) = (rng.gen_range(0..nx), rng.gen_range(0..ny));
            for y in by * t..((by + 1) * t).min(th) {
                for x in bx * t..((bx + 1) * t).min(tw) {
                    out.push((x, y));
                }
            }
        }
        out
    }

    fn tile(&self) -> usize {
        match self {
            Source::Image(_) => 256,
            Source::Atlas(c) => c.atlas().header().tile as usize,
        }
    }

    /// Hands back the mapped pages of the tile holding (x, y) once it has been read.
    fn release(&self, x: usize, y: usize) -> anyhow::Result<()> {
        if let Source::Atlas(c) = self {
            let t = self.tile();
            c.atlas().release_tile(0, (x / t) as u32, (y / t) as u32)?;
        }
        Ok(())
    }

    /// The stored colour of texel (x, y).
    fn texel(&self, x: usize, y: usize) -> anyhow::Result<[f32; 3]> {
        Ok(match self {
            Source::Image(t) => t.rgb[y * t.w + x],
            Source::Atlas(c) => {
                let atlas = c.atlas();
                let v = atlas.format().decode(atlas.texel(0, x as u32, y as u32)?);
                [v[0], v[1], v[2]]
            }
        })
    }
}

/// Texel centres PSNR is measured on: all of them up to this many, else a seeded sample of tiles.
const PSNR_TEXELS: usize = 1 << 22;

/// Linear RGB-agnostic image in [0,1], row-major, with bilinear lookups at texel centres.
struct Texture {
    w: usize,
    h: usize,
    rgb: Vec<[f32; 3]>,
}

impl Texture {
    fn sample(&self, u: f32, v: f32) -> [f32; 3] {
        let x = (u * self.w as f32 - 0.5).clamp(0.0, (self.w - 1) as f32);
        let y = (v * self.h as f32 - 0.5).clamp(0.0, (self.h - 1) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.w - 1), (y0 + 1).min(self.h - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let at = |x: usize, y: usize| self.rgb[y * self.w + x];
        let mut out = [0.0; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let top = at(x0, y0)[c] * (1.0 - fx) + at(x1, y0)[c] * fx;
            let bottom = at(x0, y1)[c] * (1.0 - fx) + at(x1, y1)[c] * fx;
            *o = top * (1.0 - fy) + bottom * fy;
        }
        out
    }
}

fn load_texture(path: &std::path::Path) -> anyhow::Result<Texture> {
    let img = image::open(path)
        .with_context(|| format!("cannot read texture {}", path.display()))?
        .to_rgb32f();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let rgb = img.pixels().map(|p| [p.0[0], p.0[1], p.0[2]]).collect();
    Ok(Texture { w, h, rgb })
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
    let config = FieldConfig {
        levels: a.levels,
        features: a.features,
        log2_table: a.log2_table,
        base_resolution: a.base_resolution,
        finest_resolution: a.finest.unwrap_or(tw.max(th) as u32),
        width: a.width,
        hidden_layers: a.layers,
        regions: 1,
        mlp_per_region: false,
        region_grids: Vec::new(),
    };
    let field = Field::init(config, a.seed)?;
    let ctx = global.context()?;
    if !(a.lr.is_finite() && a.lr > 0.0 && a.weight_decay.is_finite() && a.weight_decay >= 0.0) {
        anyhow::bail!("--lr must be positive and --weight-decay non-negative");
    }
    let adam = AdamConfig {
        lr: a.lr,
        weight_decay: a.weight_decay,
        ..Default::default()
    };
    let mut trainer = Trainer::new(&ctx, &field, a.batch, adam)?;
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed ^ 0x5eed);
    let n = a.batch as usize;
    let region = vec![0u32; n];
    let mut uv = vec![[0.0f32; 2]; n];
    let mut target = vec![[0.0f32; 3]; n];
    let progress = bar(a.steps as u64, "fit");
    let started = Instant::now();
    let mut loss = f64::NAN;
    for step in 0..a.steps {
        for p in uv.iter_mut() {
            *p = [rng.gen::<f32>(), rng.gen::<f32>()];
        }
        source.targets(&ctx, &uv, &mut target)?;
        trainer.step(&Batch {
            uv: &uv,
            region: &region,
            target: &target,
            ranges: &[],
        })?;
        if step % 25 == 0 || step + 1 == a.steps {
            loss = trainer.last_loss(n)?;
            progress.set_message(format!("fit loss={loss:.2e}"));
        }
        progress.inc(1);
    }
    progress.finish_and_clear();
    let train_s = started.elapsed().as_secs_f64();
    let trained = trainer.download()?;
    field::save(&trained, &a.out)?;

    // PSNR over the texture's texel centres (a seeded subset of them for huge atlases).
    let eval = Evaluator::new(&ctx, &trained, 1 << 18)?;
    let texels = source.psnr_texels(&mut rng);
    let (w, h) = (tw as f32, th as f32);
    let centres: Vec<[f32; 2]> = texels
        .iter()
        .map(|&(x, y)| [(x as f32 + 0.5) / w, (y as f32 + 0.5) / h])
        .collect();
    let rgb = eval.eval(&centres, &vec![0; centres.len()])?;
    let mut sum = 0.0f64;
    let tile = source.tile();
    for (i, (got, &(x, y))) in rgb.iter().zip(&texels).enumerate() {
        let want = source.texel(x, y)?;
        let next_tile = texels.get(i + 1).map(|&(nx, ny)| (nx / tile, ny / tile));
        if next_tile != Some((x / tile, y / tile)) {
            source.release(x, y)?;
        }
        sum += (0..3)
            .map(|c| (got[c] as f64 - want[c] as f64).powi(2))
            .sum::<f64>();
    }
    let mse = sum / (3 * texels.len()) as f64;
    let psnr = 10.0 * (1.0 / mse.max(1e-12)).log10();

    let mut m = Map::new();
    m.insert("psnr_db".into(), json!((psnr * 100.0).round() / 100.0));
    m.insert(
        "samples_per_s".into(),
        json!((a.steps as f64 * n as f64 / train_s).round()),
    );
    m.insert("steps".into(), json!(a.steps));
    m.insert("batch".into(), json!(a.batch));
    m.insert("train_s".into(), json!((train_s * 100.0).round() / 100.0));
    m.insert("loss".into(), json!(loss));
    m.insert("psnr_texels".into(), json!(texels.len()));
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
