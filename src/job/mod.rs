//! Render-farm jobs (DESIGN.md, "Shards"): one stylization split into spatially coherent shards
//! of regions that any farm engine runs, each on its own worker, then assembled.
//!
//! # The job folder
//! - `job.json` ([`Manifest`]): the scene, the stylize settings, every region's owner and every
//!   shard's regions and overlap ring. `job plan` writes it last, so a folder with it is a
//!   complete plan.
//! - What every shard must share, made once by `job plan`: `views.json` (the view plan, on the
//!   whole scene), `style.*` and `style_labels.png` (the style and its classes: the heuristic
//!   segmentation runs once), `style_bank.json` (the style patch bank: crops and descriptors),
//!   `style_targets.json` (the style statistics of every patch at the views' size, which a
//!   shard loads instead of running VGG-19 over the patches, so that every shard trains
//!   against bit-identical targets), `sky/` (the panorama).
//! - `shards/K/`: all that `job run --shard K` writes: `run/` (the stylize output folder of
//!   its part: checkpoint, baked textures) and, last and atomically, `done.json`, which makes
//!   the shard finished. A finished shard is a no-op; an unfinished one resumes its checkpoint.
//!
//! A shard trains its own regions and its ring (the neighbouring regions) on every view of the
//! shared plan that sees them, so the border texels of its own regions see the same context a
//! whole run would, and bakes only its own regions. `job assemble` writes the scene back whole,
//! each region's texture from the shard that owns it.

pub mod export;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::bake::charts::{blend_seams, chart_mask, dilate, grow, SeamPoint, SeamTargets};
use crate::error::{Error, Result};
use crate::gpu::{Context, DeviceInfo};
use crate::loss::PerceptualLoss;
use crate::render::plan::{plan as plan_views, ViewPlan};
use crate::render::preview;
use crate::render::sampler::Texels;
use crate::scene::seam::{seam_delta, SeamConfig, SeamGraph, SeamSide};
use crate::scene::{Aabb, RenderScene};
use crate::stylize::patches::{Crops, PatchBank, StoredTargets, StyleBank, TargetsKey};
use crate::stylize::{self, Job, Monitor, Part, StylizeConfig, StylizeReport};
use crate::vgg::net::Network;
use crate::vgg::weights::VggWeights;

/// File name of the manifest in the job folder ([`Manifest`]).
pub const JOB_FILE: &str = "job.json";
const DONE_FILE: &str = "done.json";
/// 2: the style patch bank in the job folder (`bank`); 3: its style statistics (`targets`);
/// 5: the scene's checksum (`scene_crc`), and shards' records tied to their job.
const VERSION: u32 = 5;

/// Channels of VGG-19's first block, whose activations at the training resolution are the
/// largest buffer a style step binds.
const VGG_FIRST_CHANNELS: u64 = 64;

/// A planned job, as `job.json` holds it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Manifest format version; a build reads only its own (`VERSION`): plan the job again
    /// after an upgrade.
    pub version: u32,
    /// The scene every shard reads (absolute).
    pub scene: PathBuf,
    /// The scene's [`RenderScene::content_crc`] as planned, in hex: a shard refuses to train,
    /// and assemble to write, a scene that changed since.
    pub scene_crc: String,
    /// The stylize settings as the command line took them; every shard reads them back.
    pub settings: serde_json::Value,
    /// The shared inputs, file names in the job folder.
    pub style: String,
    /// The style image's class map (`style_labels.png`, one class id per pixel as grey).
    pub style_labels: String,
    /// The view plan of the whole scene (`views.json`), which every shard trains on.
    pub views: String,
    /// The style patch bank's crops and descriptors ([`StyleBank`]).
    pub bank: String,
    /// The style statistics of the bank's patches ([`StoredTargets`]).
    pub targets: String,
    /// The sky folder, if the plan made one.
    pub sky: Option<String>,
    /// Every region of the scene, by scene region id.
    pub regions: Vec<RegionEntry>,
    /// Every shard, by shard number K (`shards/K/` in the job folder).
    pub shards: Vec<ShardPlan>,
}

impl Manifest {
    /// Errors unless every region has one owner among the shards and every shard lists
    /// exactly the regions it owns, and rings of regions that exist.
    fn check_owners(&self) -> std::result::Result<(), String> {
        let n = self.regions.len();
        for (r, e) in self.regions.iter().enumerate() {
            let owner = self.shards.get(e.shard as usize);
            if !owner.is_some_and(|s| s.regions.contains(&(r as u32))) {
                return Err(format!(
                    "region {r} names shard {} as its owner, which does not list it ({} shards)",
                    e.shard,
                    self.shards.len()
                ));
            }
        }
        for (k, s) in self.shards.iter().enumerate() {
            let owner = |r: u32| self.regions.get(r as usize).map(|e| e.shard);
            let not_own = s.regions.iter().find(|&&r| owner(r) != Some(k as u32));
            let stray = not_own.or_else(|| s.ring.iter().find(|&&r| owner(r).is_none()));
            if let Some(r) = stray {
                return Err(format!(
                    "shard {k} lists region {r}, which the job's {n} regions do not hold, or \
                     whose owner is another shard"
                ));
            }
        }
        Ok(())
    }
}

/// One region (one base-colour texture) and the shard that owns it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RegionEntry {
    /// The document and image index that hold its texture ([`crate::scene::RegionInfo`]).
    pub file: String,
    /// Image index in that document (glTF) or texture index (OBJ).
    pub image: usize,
    /// Texture width in texels.
    pub width: u32,
    /// Texture height in texels.
    pub height: u32,
    /// Number of the shard that owns it: trains it, bakes it, and supplies it to `job assemble`.
    pub shard: u32,
}

/// One shard: the regions it owns and bakes, and the ring it trains beside them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardPlan {
    /// Scene region ids it owns and bakes, ascending.
    pub regions: Vec<u32>,
    /// Other shards' regions within the `--ring` margin of its own ([`ring`]): trained for
    /// context, never baked.
    pub ring: Vec<u32>,
    /// Texels of its own regions.
    pub texels: u64,
}

impl ShardPlan {
    /// Own and ring regions together, ascending: what the shard trains.
    pub fn trained(&self) -> Vec<u32> {
        let all: BTreeSet<u32> = self.regions.iter().chain(&self.ring).copied().collect();
        all.into_iter().collect()
    }
}

/// How many shards: a count, or a texel budget per shard.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sharding {
    /// Exactly this many shards, 1 up to the number of regions.
    Count(usize),
    /// A budget of own-region texels per shard: ceil(total texels / budget) shards, at most one
    /// per region.
    Texels(u64),
}

/// Where a job's files are.
pub struct JobDir {
    /// The job folder.
    pub root: PathBuf,
}

impl JobDir {
    /// `root/job.json`.
    pub fn manifest(&self) -> PathBuf {
        self.root.join(JOB_FILE)
    }
    /// `root/shards/K`: everything shard `k` writes is below it.
    pub fn shard(&self, k: usize) -> PathBuf {
        self.root.join("shards").join(k.to_string())
    }
    /// The stylize output folder of shard `k`'s part.
    pub fn shard_run(&self, k: usize) -> PathBuf {
        self.shard(k).join("run")
    }
    /// `root/shards/K/done.json`, whose presence marks shard `k` finished.
    pub fn shard_done(&self, k: usize) -> PathBuf {
        self.shard(k).join(DONE_FILE)
    }

    /// Reads `job.json`, refusing a folder without one, another manifest version, a shared
    /// input named outside the job folder, or shards and owners that disagree.
    pub fn load(&self) -> Result<Manifest> {
        self.load_with_id().map(|(m, _)| m)
    }

    /// [`JobDir::load`], with the job's identity: the CRC-32 of `job.json` in hex, which every
    /// shard's record carries ([`Done::job`]).
    pub fn load_with_id(&self) -> Result<(Manifest, String)> {
        let path = self.manifest();
        let bytes = std::fs::read(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                Error::InvalidInput(format!(
                    "{} is not a planned job (no {JOB_FILE}): run `stylecity job plan --out {}` first",
                    self.root.display(),
                    self.root.display()
                ))
            } else {
                Error::io(&path, e)
            }
        })?;
        let not_a_job =
            |e: serde_json::Error| Error::format(&path, format!("not a job manifest: {e}"));
        // The version first: another version's fields would not parse.
        #[derive(Deserialize)]
        struct Versioned {
            version: u32,
        }
        let Versioned { version } = serde_json::from_slice(&bytes).map_err(not_a_job)?;
        if version != VERSION {
            return Err(Error::format(
                &path,
                format!("job version {version} but this build reads {VERSION}: plan the job again"),
            ));
        }
        let m: Manifest = serde_json::from_slice(&bytes).map_err(not_a_job)?;
        for name in [&m.style, &m.style_labels, &m.views, &m.bank, &m.targets]
            .into_iter()
            .chain(&m.sky)
        {
            if name.contains(['/', '\\']) || name.starts_with('.') {
                return Err(Error::format(
                    &path,
                    format!("{name:?} must name a file in the job folder"),
                ));
            }
        }
        m.check_owners().map_err(|msg| Error::format(&path, msg))?;
        Ok((m, format!("{:08x}", crc32fast::hash(&bytes))))
    }
}

/// Splits regions into `n` spatially coherent groups by recursive bisection of their centres
/// along the longest axis, each cut placed so the two sides' texels are in proportion to their
/// shard counts. Every group gets at least one region.
pub fn partition(bounds: &[Aabb], texels: &[u64], n: usize) -> Result<Vec<Vec<u32>>> {
    if n == 0 || n > bounds.len() {
        return Err(Error::InvalidInput(format!(
            "--shards {n}: the scene has {} regions (textures); use 1 to {}",
            bounds.len(),
            bounds.len()
        )));
    }
    let mut out = Vec::with_capacity(n);
    bisect(
        (0..bounds.len() as u32).collect(),
        n,
        bounds,
        texels,
        &mut out,
    );
    for g in &mut out {
        g.sort_unstable();
    }
    Ok(out)
}

fn bisect(mut ids: Vec<u32>, n: usize, bounds: &[Aabb], texels: &[u64], out: &mut Vec<Vec<u32>>) {
    if n == 1 {
        out.push(ids);
        return;
    }
    let centre = |r: u32| bounds[r as usize].center();
    let spread = Aabb::of_points(ids.iter().map(|&r| centre(r))).size();
    let axis = if spread.x >= spread.y && spread.x >= spread.z {
        0
    } else if spread.y >= spread.z {
        1
    } else {
        2
    };
    // Ties broken by id, so that the split is the same on every machine.
    ids.sort_by(|&a, &b| centre(a)[axis].total_cmp(&centre(b)[axis]).then(a.cmp(&b)));
    let left_n = n / 2;
    let total: u64 = ids.iter().map(|&r| texels[r as usize]).sum();
    let target = total as f64 * left_n as f64 / n as f64;
    let mut acc = 0u64;
    let mut cut = 0;
    while cut < ids.len() && (acc as f64) < target {
        acc += texels[ids[cut] as usize];
        cut += 1;
    }
    // Enough regions on each side for its shards.
    let cut = cut.clamp(left_n, ids.len() - (n - left_n));
    let right = ids.split_off(cut);
    bisect(ids, left_n, bounds, texels, out);
    bisect(right, n - left_n, bounds, texels, out);
}

/// The overlap ring of `own`: the other regions whose bounds, grown by `margin`, touch the
/// bounds of one of `own`'s.
pub fn ring(bounds: &[Aabb], own: &[u32], margin: f32) -> Vec<u32> {
    let grown = |b: &Aabb| Aabb {
        min: b.min - margin,
        max: b.max + margin,
    };
    let touches = |a: &Aabb, b: &Aabb| a.min.cmple(b.max).all() && b.min.cmple(a.max).all();
    (0..bounds.len() as u32)
        .filter(|r| !own.contains(r))
        .filter(|&r| {
            let g = grown(&bounds[r as usize]);
            own.iter().any(|&o| touches(&g, &bounds[o as usize]))
        })
        .collect()
}

/// What `job plan` is given.
pub struct PlanInputs<'a> {
    /// The scene to stylize (glTF, OBJ or tileset.json).
    pub scene: &'a Path,
    /// The style image.
    pub style: &'a Path,
    /// The job folder to create: new or empty of any job.
    pub out: &'a Path,
    /// The stylize settings every shard runs with.
    pub cfg: &'a StylizeConfig,
    /// How many shards to cut the scene's regions into.
    pub sharding: Sharding,
    /// How far, in scene units, a region may be from a shard's own to join its ring; 0 takes
    /// the regions that touch it.
    pub ring: f32,
}

/// A job's plan checked against its inputs before any device is opened: the settings, the
/// scene (read), the partition, the style image (read) and the job folder (empty of any job).
/// [`plan`] then makes what needs the device, and the folder.
pub struct Prepared<'a> {
    inputs: &'a PlanInputs<'a>,
    scene_path: PathBuf,
    scene: RenderScene,
    regions: Vec<RegionEntry>,
    shards: Vec<ShardPlan>,
    style_img: image::RgbImage,
}

/// Checks every argument of `job plan` and reads the scene and the style, so that a bad
/// argument fails at once, whatever the device.
pub fn prepare<'a>(inputs: &'a PlanInputs<'a>) -> Result<Prepared<'a>> {
    let cfg = inputs.cfg;
    cfg.validate()?;
    if !(inputs.ring.is_finite() && inputs.ring >= 0.0) {
        return Err(Error::InvalidInput(
            "--ring must be a non-negative distance".into(),
        ));
    }
    if inputs.sharding == Sharding::Texels(0) {
        return Err(Error::InvalidInput(
            "--shard-texels must be positive".into(),
        ));
    }
    let root = inputs.out;
    if root.exists() && !root.is_dir() {
        return Err(Error::InvalidInput(format!(
            "--out {} is a file: give a new or empty folder",
            root.display()
        )));
    }
    if root.join("shards").exists() || root.join(JOB_FILE).exists() {
        return Err(Error::InvalidInput(format!(
            "{} already holds a job: choose an empty --out folder",
            root.display()
        )));
    }
    let scene_path = std::fs::canonicalize(inputs.scene).map_err(|e| Error::io(inputs.scene, e))?;
    let scene = RenderScene::open(&scene_path)?;
    let infos = scene.regions();
    let bounds = scene.region_bounds();
    let texels: Vec<u64> = infos
        .iter()
        .map(|r| r.width as u64 * r.height as u64)
        .collect();
    let n = match inputs.sharding {
        Sharding::Count(n) => n,
        Sharding::Texels(t) => (texels.iter().sum::<u64>().div_ceil(t) as usize).min(infos.len()),
    };
    let groups = partition(&bounds, &texels, n)?;
    // Touching boxes meet within rounding of the scene's size.
    let margin = inputs.ring.max(scene.bounds.size().length() * 1e-5);
    let mut regions: Vec<RegionEntry> = infos
        .iter()
        .map(|r| RegionEntry {
            file: r.file.clone(),
            image: r.image,
            width: r.width,
            height: r.height,
            shard: 0,
        })
        .collect();
    let shards: Vec<ShardPlan> = groups
        .iter()
        .enumerate()
        .map(|(k, own)| {
            for &r in own {
                regions[r as usize].shard = k as u32;
            }
            ShardPlan {
                regions: own.clone(),
                ring: ring(&bounds, own, margin),
                texels: own.iter().map(|&r| texels[r as usize]).sum(),
            }
        })
        .collect();
    let style_img = stylize::style::load_style(inputs.style)?;
    Ok(Prepared {
        inputs,
        scene_path,
        scene,
        regions,
        shards,
        style_img,
    })
}

/// Plans a job: shards, and what they share, into the job folder, with `settings` (the stylize
/// settings as the command line took them) stored for the shards. The device and the weights
/// make the style patch bank's descriptors (one VGG-19 pass over the style image) and the
/// style statistics of its patches (one pass each), once for all shards.
pub fn plan(
    ctx: &Arc<Context>,
    weights: &VggWeights,
    prepared: Prepared<'_>,
    settings: serde_json::Value,
) -> Result<Manifest> {
    let Prepared {
        inputs,
        scene_path,
        scene,
        regions,
        shards,
        style_img,
    } = prepared;
    let cfg = inputs.cfg;
    // The patches are cut at the views' size: their statistics take the activations a style
    // step does.
    Needs::of(cfg, &[]).check_style_pass(ctx.info())?;
    // Only now: a node whose device cannot plan leaves no folder behind.
    std::fs::create_dir_all(inputs.out).map_err(|e| Error::io(inputs.out, e))?;
    let dir = JobDir {
        root: inputs.out.to_path_buf(),
    };

    let views = plan_views(&scene, &cfg.plan_config())?;
    let views_name = "views.json".to_string();
    views.save(&dir.root.join(&views_name))?;

    let ext = inputs
        .style
        .extension()
        .map(|e| e.to_string_lossy().to_lowercase())
        .unwrap_or_else(|| "png".into());
    let style_name = format!("style.{ext}");
    let style_bytes = std::fs::read(inputs.style).map_err(|e| Error::io(inputs.style, e))?;
    crate::io::write_atomic(&dir.root.join(&style_name), |w| {
        std::io::Write::write_all(w, &style_bytes)
    })?;
    // As a run finds them: the given map, else the one beside the style, else the heuristic.
    let given = cfg.style_labels.as_deref();
    let (style_labels, _) = crate::labels::style::resolve(given, inputs.style, &style_img)?;
    let labels_name = "style_labels.png".to_string();
    let labels_path = dir.root.join(&labels_name);
    let labels_rgb =
        image::RgbImage::from_fn(style_labels.width(), style_labels.height(), |x, y| {
            let c = style_labels.get_pixel(x, y).0[0];
            image::Rgb([c, c, c])
        });
    preview::write_png(&labels_rgb, &labels_path)?;
    let bank = StyleBank::describe(
        &Network::new(ctx, weights)?,
        &style_img,
        cfg.style_patches,
        cfg.seed,
    )?;
    let bank_name = "style_bank.json".to_string();
    bank.save(&dir.root.join(&bank_name))?;
    // The statistics of the patches as a shard cuts them: from the job's own files.
    let style_path = dir.root.join(&style_name);
    let (shard_labels, _) =
        crate::labels::style::resolve(Some(&labels_path), &style_path, &style_img)?;
    let patches = PatchBank::new(
        ctx,
        weights,
        &style_img,
        Some(&shard_labels),
        Crops::Stored(&bank),
        cfg.resolution,
    )?;
    let res = cfg.resolution;
    let mut loss = PerceptualLoss::new(ctx, weights, res, res, cfg.loss_config())?;
    let key = TargetsKey::of(&style_img, Some(&shard_labels), &bank, res, weights);
    let targets = StoredTargets::new(key, &patches.style_targets(&mut loss, None)?);
    let targets_name = "style_targets.json".to_string();
    targets.save(&dir.root.join(&targets_name))?;
    let (sky, _) = stylize::sky(cfg, &style_img, &style_labels)?;
    let sky_name = "sky".to_string();
    sky.write(&dir.root.join(&sky_name))?;

    let manifest = Manifest {
        version: VERSION,
        scene_crc: format!("{:08x}", scene.content_crc()),
        scene: scene_path,
        settings,
        style: style_name,
        style_labels: labels_name,
        views: views_name,
        bank: bank_name,
        targets: targets_name,
        sky: Some(sky_name),
        regions,
        shards,
    };
    let json = serde_json::to_vec_pretty(&manifest)
        .map_err(|e| Error::format(dir.manifest(), e.to_string()))?;
    crate::io::write_atomic(&dir.manifest(), |w| std::io::Write::write_all(w, &json))?;
    Ok(manifest)
}

/// What a finished shard wrote, as its `done.json` holds it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Done {
    /// The job it was written for ([`JobDir::load_with_id`]): a record copied from another
    /// job, or left from before `job.json` changed, is refused.
    pub job: String,
    /// Each own region's baked texture (scene region id, file below the shard folder, CRC-32).
    pub baked: Vec<(u32, String, u32)>,
    /// Style optimisation steps its stylize run reported.
    pub style_steps: u64,
    /// Wall-clock seconds of the `job run` that finished it (a resumed shard's last run only).
    pub seconds: f64,
}

/// How `job run` went.
pub enum ShardOutcome {
    /// Finished earlier: nothing was done.
    AlreadyDone(Done),
    /// Ran now, or resumed, to the end: its stylize report and the record it wrote.
    Ran(Box<StylizeReport>, Done),
}

/// The largest buffers a shard binds, checked against a device before it starts.
#[derive(Clone, Debug, PartialEq)]
pub struct Needs {
    /// VGG-19's first-block activations at the training resolution, in one storage buffer.
    pub vgg_binding: u64,
    /// The largest region's hash-grid page, one storage range of the field arena.
    pub field_page: u64,
    /// That page with its gradient and Adam moments, which must fit the GPU budget.
    pub field_training: u64,
    /// The job's GPU budget (`--gpu-budget-mib`) in bytes.
    pub gpu_budget: u64,
}

impl Needs {
    /// The needs of training `regions` with `cfg`, in bytes; with no regions only the VGG-19
    /// figure counts (`job plan`'s style pass).
    pub fn of(cfg: &StylizeConfig, regions: &[&RegionEntry]) -> Needs {
        let res = cfg.resolution as u64;
        let field_page = regions
            .iter()
            .map(|r| {
                let grid = cfg
                    .field
                    .grid_for_texels(r.width, r.height, cfg.field_budget);
                cfg.field.grid_floats(grid) * 4
            })
            .max()
            .unwrap_or(0);
        Needs {
            vgg_binding: VGG_FIRST_CHANNELS * res * res * 4,
            field_page,
            field_training: field_page * 4,
            gpu_budget: cfg.gpu_budget,
        }
    }

    /// Refuses a device that cannot run VGG-19 at the job's resolution, in one storage buffer
    /// per activation ([`Error::Unsupported`]): what a style step, and `job plan`'s statistics
    /// of the style patches (cut at the views' size), need.
    pub fn check_style_pass(&self, info: &DeviceInfo) -> Result<()> {
        let mib = |b: u64| b.div_ceil(1 << 20);
        let range = info.max_storage_buffer_range;
        if self.vgg_binding > range {
            return Err(Error::Unsupported(format!(
                "the VGG-19 activations at the job's --resolution take {} MiB in one storage \
                 buffer, over maxStorageBufferRange ({} MiB): a smaller --resolution fits on {}; \
                 plan the job with smaller settings or run this on another device \
                 (STYLECITY_DEVICE)",
                mib(self.vgg_binding),
                mib(range),
                info.name
            )));
        }
        Ok(())
    }

    /// Refuses a device whose limits the shard cannot meet ([`Error::Unsupported`]: exit
    /// status 3, so that a farm retries on another node), naming the limit and the setting.
    pub fn check(&self, info: &DeviceInfo) -> Result<()> {
        let mib = |b: u64| b.div_ceil(1 << 20);
        let range = info.max_storage_buffer_range;
        let heap = info.heap_sizes_bytes.iter().copied().max().unwrap_or(0);
        let refuse = |what: String| {
            Err(Error::Unsupported(format!(
                "{what} on {}; plan the job with smaller settings or run this shard on another \
                 device (STYLECITY_DEVICE)",
                info.name
            )))
        };
        self.check_style_pass(info)?;
        if self.field_page > range {
            return refuse(format!(
                "the largest region's field page takes {} MiB, over maxStorageBufferRange ({} \
                 MiB): a smaller --log2-table or --field-budget fits",
                mib(self.field_page),
                mib(range)
            ));
        }
        if self.field_training > self.gpu_budget {
            return refuse(format!(
                "the largest region's field page trains in {} MiB (parameters, gradients, two \
                 Adam moments), over the job's --gpu-budget-mib {}",
                mib(self.field_training),
                mib(self.gpu_budget)
            ));
        }
        if self.gpu_budget + 2 * self.vgg_binding > heap {
            return refuse(format!(
                "the job's --gpu-budget-mib {} and the VGG-19 activations and gradients ({} \
                 MiB) exceed the largest memory heap ({} MiB)",
                mib(self.gpu_budget),
                mib(2 * self.vgg_binding),
                mib(heap)
            ));
        }
        Ok(())
    }
}

/// Checks that shard `k` exists and that `info`'s device can run it, before anything heavy
/// (the weights, the scene) is read.
pub fn preflight(dir: &JobDir, k: usize, cfg: &StylizeConfig, info: &DeviceInfo) -> Result<()> {
    let m = dir.load()?;
    check_settings(dir, cfg)?;
    let shard = shard_of(&m, k)?;
    let trained: Vec<&RegionEntry> = shard
        .trained()
        .iter()
        .map(|&r| &m.regions[r as usize])
        .collect();
    Needs::of(cfg, &trained).check(info)
}

/// Errors unless the job's recorded settings (`cfg` less this node's text guidance, whose
/// weights are the node's own) could run: a bad one is the job's fault, named in `job.json`,
/// not the device's, since no other node would do better.
pub fn check_settings(dir: &JobDir, cfg: &StylizeConfig) -> Result<()> {
    let recorded = StylizeConfig {
        text: None,
        ..cfg.clone()
    };
    recorded.validate().map_err(|e| match e {
        Error::InvalidInput(msg) => Error::format(dir.manifest(), format!("its settings: {msg}")),
        other => other,
    })
}

fn shard_of(m: &Manifest, k: usize) -> Result<&ShardPlan> {
    m.shards.get(k).ok_or_else(|| {
        Error::InvalidInput(format!(
            "--shard {k}: the job has shards 0 to {}",
            m.shards.len().saturating_sub(1)
        ))
    })
}

/// The finished record of shard `k`, if it finished and the record still holds. A record of
/// another job (copied from one, or left from before `job.json` changed) is an error. A record
/// whose baked textures are gone or changed is stale: the shard is unfinished again, and its
/// next run bakes them anew from its checkpoint.
pub fn done(dir: &JobDir, k: usize) -> Result<Option<Done>> {
    done_of(dir, k, &dir.load_with_id()?.1)
}

/// [`done`] against the job's identity `job`, read once by a caller that checks many shards.
fn done_of(dir: &JobDir, k: usize, job: &str) -> Result<Option<Done>> {
    let path = dir.shard_done(k);
    let d: Done = match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map_err(|e| Error::format(&path, format!("not a finished shard record: {e}")))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(&path, e)),
    };
    if d.job != job {
        return Err(Error::format(
            &path,
            format!(
                "was written for job {} but {} is job {job} (planned again, edited, or the shard \
                 copied from another job): remove it and run the shard again (and remove {} \
                 if the settings changed, whose checkpoint is then another run's)",
                d.job,
                dir.manifest().display(),
                dir.shard(k).display()
            ),
        ));
    }
    for (_, rel, crc) in &d.baked {
        if recorded_bytes(dir, k, rel, *crc)?.is_none() {
            log::warn!(
                "shard {k}: {rel} is gone or not what the shard recorded: it is baked again"
            );
            return Ok(None);
        }
    }
    Ok(Some(d))
}

/// The bytes of shard `k`'s baked texture `rel` (as its record names it), if they are there
/// and their CRC-32 is `crc`.
fn recorded_bytes(dir: &JobDir, k: usize, rel: &str, crc: u32) -> Result<Option<Vec<u8>>> {
    if rel.contains("..") || rel.starts_with('/') {
        return Err(Error::format(
            dir.shard_done(k),
            format!("{rel:?} is not below the shard folder"),
        ));
    }
    let path = dir.shard(k).join(rel);
    match std::fs::read(&path) {
        Ok(bytes) => Ok((crc32fast::hash(&bytes) == crc).then_some(bytes)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(&path, e)),
    }
}

/// Shard `k` of a job, claimed by this process ([`claim`]) until dropped.
pub struct Claim<'a> {
    dir: &'a JobDir,
    k: usize,
    _lock: crate::io::WorkLock,
}

/// Claims shard `k` of the job in `dir` for a run: its lock (`shards/K/.lock`), which
/// [`run_shard`] needs held from before it reads the shard's record until it has written it.
/// A farm's duplicate of a shard still running (a requeue while the first worker goes) gets
/// [`Error::Busy`] here, before it opens a device or reads anything heavy.
pub fn claim(dir: &JobDir, k: usize) -> Result<Claim<'_>> {
    shard_of(&dir.load()?, k)?;
    Ok(Claim {
        dir,
        k,
        _lock: crate::io::lock(&dir.shard(k).join(".lock"), &format!("shard {k}"))?,
    })
}

/// Runs the claimed shard: its part of the stylize pipeline, resumed from its checkpoint if it
/// has one; nothing if it finished. Writes only below its `shards/K` folder. `cfg` is the
/// job's settings ([`Manifest::settings`] as the caller reads them).
pub fn run_shard(
    ctx: &Arc<Context>,
    weights: &VggWeights,
    claim: &Claim<'_>,
    cfg: &StylizeConfig,
    monitor: &dyn Monitor,
) -> Result<ShardOutcome> {
    let (dir, k) = (claim.dir, claim.k);
    let (m, job_id) = dir.load_with_id()?;
    let shard = shard_of(&m, k)?;
    if let Some(d) = done_of(dir, k, &job_id)? {
        return Ok(ShardOutcome::AlreadyDone(d));
    }
    preflight(dir, k, cfg, ctx.info())?;
    let started = std::time::Instant::now();
    let views = ViewPlan::load(&dir.root.join(&m.views))?;
    let bank_path = dir.root.join(&m.bank);
    let bank = StyleBank::load(&bank_path)?;
    if (bank.count, bank.seed) != (cfg.style_patches, cfg.seed) {
        return Err(Error::format(
            &bank_path,
            format!(
                "a bank of {} crops seeded {}, but the job's settings ask for {} seeded {}: plan \
                 the job again",
                bank.count, bank.seed, cfg.style_patches, cfg.seed
            ),
        ));
    }
    let labels_path = dir.root.join(&m.style_labels);
    let cfg = StylizeConfig {
        style_labels: Some(labels_path.clone()),
        ..cfg.clone()
    };
    let style = dir.root.join(&m.style);
    // The stored statistics must be those of the patches this shard cuts, before it starts.
    let targets = StoredTargets::load(&dir.root.join(&m.targets))?;
    let style_img = stylize::style::load_style(&style)?;
    let (labels, _) = crate::labels::style::resolve(Some(&labels_path), &style, &style_img)?;
    targets.check(&TargetsKey::of(
        &style_img,
        Some(&labels),
        &bank,
        cfg.resolution,
        weights,
    ))?;
    let trained = shard.trained();
    let run = dir.shard_run(k);
    let job = Job {
        scene: &m.scene,
        style: &style,
        out: &run,
        // Continues the shard's own checkpoint if a killed run left one.
        resume: true,
        part: Some(Part {
            regions: &trained,
            owned: &shard.regions,
            views: &views,
            bank: &bank,
            targets: &targets,
            scene_crc: &m.scene_crc,
        }),
    };
    let report = stylize::stylize(ctx, weights, &job, &cfg, monitor)?;
    let mut baked = Vec::with_capacity(shard.regions.len());
    for &r in &shard.regions {
        let rel = format!("run/baked/{r}.png");
        let path = dir.shard(k).join(&rel);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        baked.push((r, rel, crc32fast::hash(&bytes)));
    }
    let d = Done {
        job: job_id,
        baked,
        style_steps: report.style_steps,
        seconds: started.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_vec_pretty(&d)
        .map_err(|e| Error::format(dir.shard_done(k), e.to_string()))?;
    crate::io::write_atomic(&dir.shard_done(k), |w| std::io::Write::write_all(w, &json))?;
    Ok(ShardOutcome::Ran(Box::new(report), d))
}

/// `seam_delta` (mean CIELAB ΔE*ab between the two sides of the scene's seam pairs) split by
/// whether a pair's two sides are owned by one shard or by two.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SeamSplit {
    /// Mean ΔE*ab of the pairs whose two sides one shard owns.
    pub inside: f64,
    /// Mean ΔE*ab of the pairs whose sides two different shards own.
    pub across: f64,
    /// Pairs inside one shard.
    pub inside_pairs: usize,
    /// Pairs across a shard border.
    pub across_pairs: usize,
}

impl SeamSplit {
    fn of(colours: &[[[f32; 3]; 2]], across: &[bool]) -> SeamSplit {
        let pick = |want: bool| {
            (colours.iter().zip(across))
                .filter(move |(_, &a)| a == want)
                .map(|(c, _)| *c)
        };
        SeamSplit {
            inside: seam_delta(pick(false)),
            across: seam_delta(pick(true)),
            inside_pairs: pick(false).count(),
            across_pairs: pick(true).count(),
        }
    }
}

/// What `job assemble` wrote.
#[derive(Clone, Debug, Default)]
pub struct AssembleReport {
    /// Shards assembled.
    pub shards: usize,
    /// Regions of the scene, each from its owner.
    pub regions: usize,
    /// Base-colour images the scene copy replaced with baked textures.
    pub images_replaced: u64,
    /// Files the scene copy wrote.
    pub files_written: u64,
    /// The assembled scene's folder, `out/scene`.
    pub scene_out: PathBuf,
    /// Seams of the textures as the shards baked them, and as assembled (stitched).
    pub seams_baked: SeamSplit,
    /// The same seams after assemble stitched the shard borders.
    pub seams: SeamSplit,
}

/// Writes the job's scene back whole into `out/scene` (and the sky into `out/sky`), each
/// region's texture from the shard that owns it, once every shard has finished. The seams
/// across shard borders are stitched as a bake stitches the seams inside one: each side of a
/// pair of the whole scene's seam graph whose two regions have different owners is blended
/// ([`blend_seams`]) to the mean of the two baked sides, and the gutter (`cfg.gutter`) dilated
/// again. A shard stitched its own seams already, against its field; across a border the two
/// owners' fields differ, so only assemble sees both sides.
pub fn assemble(dir: &JobDir, out: &Path, cfg: &StylizeConfig) -> Result<AssembleReport> {
    let (m, job) = dir.load_with_id()?;
    let mut records = Vec::with_capacity(m.shards.len());
    let mut missing = Vec::new();
    for k in 0..m.shards.len() {
        match done_of(dir, k, &job)? {
            Some(d) => records.push(d),
            None => missing.push(k.to_string()),
        }
    }
    if !missing.is_empty() {
        return Err(Error::InvalidInput(format!(
            "{} of {} shards have not finished: {} (run `stylecity job run {} --shard K` for each)",
            missing.len(),
            m.shards.len(),
            missing.join(", "),
            dir.root.display()
        )));
    }
    let scene_out = out.join("scene");
    stylecity_tiles::check_replacing(&m.scene, &scene_out)?;
    let scene = RenderScene::open(&m.scene)?;
    stylize::check_planned_scene(&scene, &m.scene_crc)?;
    let same_regions = scene.regions().len() == m.regions.len()
        && (scene.regions().iter().zip(&m.regions)).all(|(s, e)| {
            (&s.file, s.image, s.width, s.height) == (&e.file, e.image, e.width, e.height)
        });
    if !same_regions {
        return Err(Error::InvalidInput(format!(
            "{} is not the scene the job was planned on (its regions differ): plan the job again",
            m.scene.display()
        )));
    }
    // Each region's baked texture, read from its owner and checked against its record.
    let baked_of = |r: usize| -> Result<image::RgbaImage> {
        let k = m.regions[r].shard as usize;
        let (_, rel, crc) = records[k]
            .baked
            .iter()
            .find(|(id, _, _)| *id as usize == r)
            .ok_or_else(|| {
                Error::format(
                    dir.shard_done(k),
                    format!("shard {k} owns region {r} but did not bake it"),
                )
            })?;
        let path = dir.shard(k).join(rel);
        // Checked by `done` above; this reads what is there now.
        let bytes = recorded_bytes(dir, k, rel, *crc)?.ok_or_else(|| {
            Error::format(
                &path,
                format!(
                    "is gone or differs from what shard {k} recorded: run the shard again \
                     (`stylecity job run {} --shard {k}` bakes it anew)",
                    dir.root.display()
                ),
            )
        })?;
        stylize::decode_baked(&path, &bytes)
    };
    let seams = SeamGraph::build(&scene, &SeamConfig::default());
    let owner = |side: SeamSide| m.regions[side.region as usize].shard;
    let across: Vec<bool> = (seams.pairs.iter())
        .map(|p| owner(p.a) != owner(p.b))
        .collect();
    let n = m.regions.len();
    let wrap = |r: usize| scene.regions()[r].wrap;
    let baked = seams.colours_by_region(n, |r| Ok((Texels::from_rgba8(&baked_of(r)?), wrap(r))))?;
    // Per region, its sides of the cross-border pairs and the colour both must come to.
    let mut targets: Vec<Vec<SeamPoint>> = vec![Vec::new(); n];
    for ((p, c), _) in (seams.pairs.iter().zip(&baked))
        .zip(&across)
        .filter(|(_, &a)| a)
    {
        let mean: [f32; 3] = std::array::from_fn(|k| 0.5 * (c[0][k] + c[1][k]));
        targets[p.a.region as usize].push((p.a.uv, mean));
        targets[p.b.region as usize].push((p.b.uv, mean));
    }
    let stitched = |r: usize| -> Result<image::RgbaImage> {
        let img = baked_of(r)?;
        if targets[r].is_empty() {
            return Ok(img);
        }
        let (w, h) = img.dimensions();
        let mut rgb = Texels::from_rgba8(&img).rgb;
        // The texels the bake evaluated: the charts and one ring (what bilinear reads there).
        let mask = grow(&chart_mask(&scene.uv_triangles(r as u32), w, h), w, h, 1);
        let points = SeamTargets {
            wrap: wrap(r),
            points: &targets[r],
        };
        blend_seams(&mut rgb, [w, h], &mask, &points);
        dilate(&mut rgb, &mask, w, h, cfg.gutter);
        Ok(image::RgbaImage::from_fn(w, h, |x, y| {
            let c = rgb[(y * w + x) as usize].map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
            image::Rgba([c[0], c[1], c[2], img.get_pixel(x, y).0[3]])
        }))
    };
    let after = seams.colours_by_region(n, |r| Ok((Texels::from_rgba8(&stitched(r)?), wrap(r))))?;
    // Two assembles into one folder would share its partial scene.
    let what = format!("the assemble into {}", out.display());
    let _lock = crate::io::lock(&out.join(".lock"), &what)?;
    let copy = stylecity_tiles::scene::copy_replacing(&m.scene, &scene_out, &mut |id, img| {
        let r = m
            .regions
            .iter()
            .position(|e| e.file == id.file && e.image == id.image);
        match r {
            Some(r) => Ok(stitched(r)?),
            // Textures no textured triangle uses (or coarser levels of detail) were not
            // trained: they are written as they were.
            None => Ok(img),
        }
    })?;
    if let Some(sky) = &m.sky {
        copy_dir(&dir.root.join(sky), &out.join("sky"))?;
    }
    Ok(AssembleReport {
        shards: m.shards.len(),
        regions: m.regions.len(),
        images_replaced: copy.images_replaced,
        files_written: copy.files_written,
        scene_out,
        seams_baked: SeamSplit::of(&baked, &across),
        seams: SeamSplit::of(&after, &across),
    })
}

/// Copies the files of `from` (one level) into `to`, each atomically.
fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).map_err(|e| Error::io(to, e))?;
    let entries = std::fs::read_dir(from).map_err(|e| Error::io(from, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(from, e))?;
        let path = entry.path();
        if path.is_file() {
            let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
            let dest = to.join(entry.file_name());
            crate::io::write_atomic(&dest, |w| std::io::Write::write_all(w, &bytes))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    /// A row-major grid of unit boxes, `w` by `h`.
    fn grid(w: usize, h: usize) -> Vec<Aabb> {
        (0..w * h)
            .map(|i| {
                let (x, z) = ((i % w) as f32, (i / w) as f32);
                Aabb {
                    min: Vec3::new(x, 0.0, z),
                    max: Vec3::new(x + 1.0, 1.0, z + 1.0),
                }
            })
            .collect()
    }

    #[test]
    fn partition_is_spatially_coherent_and_balanced() {
        let b = grid(4, 4);
        let texels = vec![100; 16];
        let groups = partition(&b, &texels, 4).unwrap();
        assert_eq!(groups.len(), 4);
        let mut all: Vec<u32> = groups.iter().flatten().copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..16).collect::<Vec<_>>());
        for g in &groups {
            assert_eq!(g.len(), 4);
            // Each quarter of a 4x4 grid is a 2x2 block: its boxes span 2 units each way.
            let span = g
                .iter()
                .map(|&r| b[r as usize])
                .reduce(|a, c| a.union(&c))
                .unwrap()
                .size();
            assert_eq!((span.x, span.z), (2.0, 2.0), "{groups:?}");
        }
        // Seven shards of sixteen: every shard gets a region, awkward counts included.
        let seven = partition(&b, &texels, 7).unwrap();
        assert!(seven.iter().all(|g| !g.is_empty()));
        assert_eq!(seven.iter().map(Vec::len).sum::<usize>(), 16);
        assert!(partition(&b, &texels, 17).is_err());
        assert!(partition(&b, &texels, 0).is_err());
    }

    #[test]
    fn texel_weights_move_the_cut() {
        // A row of four where the first region has as many texels as the other three.
        let b = grid(4, 1);
        let groups = partition(&b, &[300, 100, 100, 100], 2).unwrap();
        assert_eq!(groups, vec![vec![0], vec![1, 2, 3]]);
    }

    #[test]
    fn ring_is_the_touching_neighbours() {
        let b = grid(4, 4);
        let ring = ring(&b, &[5], 1e-4);
        // Region 5 is at (1, 1): its eight neighbours touch it, nothing else does.
        assert_eq!(ring, vec![0, 1, 2, 4, 6, 8, 9, 10]);
    }

    #[test]
    fn device_limits_are_checked_with_the_setting_named() {
        let cfg = StylizeConfig {
            resolution: 2048,
            ..StylizeConfig::default()
        };
        let region = RegionEntry {
            file: "a.glb".into(),
            image: 0,
            width: 512,
            height: 512,
            shard: 0,
        };
        let needs = Needs::of(&cfg, &[&region]);
        assert_eq!(needs.vgg_binding, 64 * 2048 * 2048 * 4);
        // Lavapipe's limits (DESIGN.md): 128 MiB per storage binding, one 2 GiB heap.
        let mut info = DeviceInfo {
            index: 0,
            name: "test device".into(),
            device_type: "cpu".into(),
            vendor_id: 0,
            device_id: 0,
            api_version: "1.3".into(),
            driver_name: String::new(),
            driver_info: String::new(),
            subgroup_size: 8,
            max_shared_memory_bytes: 32 << 10,
            max_storage_buffer_range: 128 << 20,
            max_uniform_buffer_range: 64 << 10,
            min_storage_buffer_offset_alignment: 16,
            max_push_constants_bytes: 128,
            max_workgroup_invocations: 1024,
            max_workgroup_size: [1024; 3],
            max_workgroup_count: [65535; 3],
            heap_sizes_bytes: vec![2 << 30],
            timestamp_period_ns: 1.0,
            features: Default::default(),
        };
        let err = needs.check(&info).unwrap_err();
        assert_eq!(err.category(), crate::error::Category::Device);
        assert!(err.to_string().contains("--resolution"), "{err}");
        info.max_storage_buffer_range = 4 << 30;
        info.heap_sizes_bytes = vec![16 << 30];
        needs.check(&info).unwrap();
        let small = Needs {
            gpu_budget: 1 << 20,
            ..needs
        };
        let err = small.check(&info).unwrap_err().to_string();
        assert!(err.contains("--gpu-budget-mib"), "{err}");
    }
}
