//! `stylecity job plan|run|assemble|export`: one stylization as shards for render farms.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use serde_json::{json, Map};
use stylecity::job::{self, export, JobDir, PlanInputs, ShardOutcome, Sharding};

use super::stylize::{record_text, weights_or_fetch, RunMonitor, Settings};
use super::{summary, Global};

#[derive(clap::Subcommand)]
pub enum JobCommand {
    /// Split a stylization into shards and make what they share (view plan, style labels, style
    /// patch bank, sky).
    Plan(Box<PlanArgs>),
    /// Run one shard (a no-op if it finished; resumes its checkpoint if it was stopped).
    Run(RunArgs),
    /// Check that every shard finished and write the scene back whole.
    Assemble(AssembleArgs),
    /// Write farm templates: Open Job Description and/or Slurm batch scripts.
    Export(ExportArgs),
}

#[derive(clap::Args)]
pub struct PlanArgs {
    /// The scene: .gltf, .glb, .obj, or a 3D Tiles tileset.json (or its folder).
    #[arg(long)]
    scene: PathBuf,
    /// The style image.
    #[arg(long)]
    style: PathBuf,
    /// The job folder (new or empty).
    #[arg(long)]
    out: PathBuf,
    /// Number of shards (at most one per region).
    #[arg(long, conflicts_with = "shard_texels")]
    shards: Option<usize>,
    /// Texels of the regions' textures per shard, instead of --shards.
    #[arg(long = "shard-texels")]
    shard_texels: Option<u64>,
    /// Distance in scene units within which a neighbouring region joins a shard's overlap
    /// ring; 0 takes the regions that touch it.
    #[arg(long, default_value_t = 0.0)]
    ring: f32,
    #[command(flatten)]
    settings: Settings,
}

#[derive(clap::Args)]
pub struct RunArgs {
    /// The job folder.
    job: PathBuf,
    #[arg(long)]
    shard: usize,
    /// Where this node keeps the CLIP weights of a job planned with --text (else
    /// $STYLECITY_CLIP_WEIGHTS, else the path `job plan` read them from); they must be the
    /// same file.
    #[arg(long = "clip-weights")]
    clip_weights: Option<PathBuf>,
}

#[derive(clap::Args)]
pub struct AssembleArgs {
    /// The job folder.
    job: PathBuf,
    /// Output folder: scene/ and sky/.
    #[arg(long)]
    out: PathBuf,
}

#[derive(clap::Args)]
pub struct ExportArgs {
    /// The job folder.
    job: PathBuf,
    /// Write JOB/openjd.json, an Open Job Description (2023-09) template.
    #[arg(long, required_unless_present = "slurm")]
    openjd: bool,
    /// Write JOB/slurm/: shard.sbatch (an array job), assemble.sbatch and submit.sh.
    #[arg(long)]
    slurm: bool,
    /// Where the templates' assemble step writes the scene; default JOB/assembled.
    #[arg(long = "assemble-out")]
    assemble_out: Option<PathBuf>,
}

pub fn run(global: &Global, command: &JobCommand) -> anyhow::Result<()> {
    match command {
        JobCommand::Plan(a) => plan(global, a),
        JobCommand::Run(a) => run_shard(global, a),
        JobCommand::Assemble(a) => assemble(global, a),
        JobCommand::Export(a) => export_templates(global, a),
    }
}

fn plan(global: &Global, a: &PlanArgs) -> anyhow::Result<()> {
    let sharding = match (a.shards, a.shard_texels) {
        (Some(n), None) => Sharding::Count(n),
        (None, Some(t)) => Sharding::Texels(t),
        _ => anyhow::bail!("give --shards N or --shard-texels T"),
    };
    let started = std::time::Instant::now();
    // The plan needs no text guidance: the shards steer their steps with it.
    let cfg = a.settings.config();
    let inputs = PlanInputs {
        scene: &a.scene,
        style: &a.style,
        out: &a.out,
        cfg: &cfg,
        sharding,
        ring: a.ring,
    };
    // Every argument is checked before the device opens: a typo fails at once, on any node,
    // and before the prompt's weights, hundreds of MiB, are read.
    let prepared = job::prepare(&inputs)?;
    let mut settings = serde_json::to_value(&a.settings)?;
    // The prompt's weights are read and checked here, before the device, and recorded for the
    // shards, which read them again (they steer every step).
    if let Some((guidance, path)) = a.settings.text.guidance("--text")? {
        guidance.validate()?;
        settings["text"] = serde_json::to_value(a.settings.text.planned(&guidance, &path)?)?;
    }
    let ctx = global.context()?;
    let weights = weights_or_fetch()?;
    let m = job::plan(&ctx, &weights, prepared, settings)?;
    let mut f = Map::new();
    f.insert("shards".into(), json!(m.shards.len()));
    f.insert("regions".into(), json!(m.regions.len()));
    let texels: Vec<u64> = m.shards.iter().map(|s| s.texels).collect();
    f.insert("shard_texels_min".into(), json!(texels.iter().min()));
    f.insert("shard_texels_max".into(), json!(texels.iter().max()));
    let ring: usize = m.shards.iter().map(|s| s.ring.len()).sum();
    f.insert(
        "ring_regions_mean".into(),
        json!((ring as f64 / m.shards.len() as f64 * 100.0).round() / 100.0),
    );
    f.insert(
        "plan_s".into(),
        json!((started.elapsed().as_secs_f64() * 10.0).round() / 10.0),
    );
    f.insert("job".into(), json!(a.out.display().to_string()));
    summary(global, &f);
    Ok(())
}

/// The job's settings, as `job plan` recorded them.
fn settings(dir: &JobDir) -> anyhow::Result<Settings> {
    let m = dir.load()?;
    serde_json::from_value(m.settings).with_context(|| {
        format!(
            "{}: the recorded settings are not this build's: plan the job again",
            dir.manifest().display()
        )
    })
}

fn run_shard(global: &Global, a: &RunArgs) -> anyhow::Result<()> {
    let dir = JobDir {
        root: a.job.clone(),
    };
    let recorded = settings(&dir)?;
    let mut cfg = recorded.config();
    let mut f = Map::new();
    f.insert("shard".into(), json!(a.shard));
    // A finished shard needs no device: the farm may rerun it anywhere.
    if let Some(done) = job::done(&dir, a.shard)? {
        f.insert("done".into(), json!("already"));
        f.insert("regions".into(), json!(done.baked.len()));
        summary(global, &f);
        return Ok(());
    }
    // The job's own settings, then the shard's claim, before the prompt's weights and the
    // device: a bad setting fails the same on any node, and a duplicate of a running shard
    // stops at once.
    job::check_settings(&dir, &cfg)?;
    let claim = job::claim(&dir, a.shard)?;
    let mut text = recorded.text;
    if text.text.is_none() && a.clip_weights.is_some() {
        anyhow::bail!("--clip-weights: this job was planned without --text");
    }
    // The weights: this node's copy if it names one, else the planning node's path if this node
    // sees it, else $STYLECITY_CLIP_WEIGHTS. Whichever it is, it must be the planned file.
    let planned = text.clip_weights.take();
    let why = match &planned {
        Some(p) => format!(
            "the job's --text (planned with the CLIP weights at {}, which this node does not \
             have)",
            p.display()
        ),
        None => "the job's --text".into(),
    };
    text.clip_weights = a.clip_weights.clone().or(planned.filter(|p| p.exists()));
    if let Some((guidance, path)) = text.guidance(&why)? {
        record_text(&guidance, &path, &mut f);
        cfg.text = Some(guidance);
    }
    let ctx = global.context()?;
    // The device's limits before the VGG weights and the scene are read (the CLIP weights, a
    // check of the job's own inputs, came first).
    job::preflight(&dir, a.shard, &cfg, ctx.info())?;
    let weights = weights_or_fetch()?;
    let monitor = RunMonitor::new(global.progress)?;
    let outcome = job::run_shard(&ctx, &weights, &claim, &cfg, &monitor)?;
    let d = match outcome {
        ShardOutcome::AlreadyDone(d) => {
            f.insert("done".into(), json!("already"));
            d
        }
        ShardOutcome::Ran(report, d) => {
            f.insert("done".into(), json!("now"));
            f.insert("trained_regions".into(), json!(report.regions));
            f.insert("distill_steps".into(), json!(report.distill_steps));
            f.insert(
                "psnr_db".into(),
                json!((report.psnr_db * 100.0).round() / 100.0),
            );
            if let Some(at) = report.resumed_at {
                f.insert("resumed_at_step".into(), json!(at));
            }
            f.insert("texels_baked".into(), json!(report.texels_baked));
            // Where a shard's time goes, for sizing farm tasks.
            for (stage, secs) in &report.stages {
                f.insert(format!("{stage}_s"), json!((secs * 10.0).round() / 10.0));
            }
            d
        }
    };
    f.insert("regions".into(), json!(d.baked.len()));
    f.insert("steps".into(), json!(d.style_steps));
    f.insert("shard_s".into(), json!((d.seconds * 10.0).round() / 10.0));
    summary(global, &f);
    Ok(())
}

fn assemble(global: &Global, a: &AssembleArgs) -> anyhow::Result<()> {
    let dir = JobDir {
        root: a.job.clone(),
    };
    let r = job::assemble(&dir, &a.out, &settings(&dir)?.config())?;
    let mut f = Map::new();
    f.insert("shards".into(), json!(r.shards));
    f.insert("regions".into(), json!(r.regions));
    f.insert("images_replaced".into(), json!(r.images_replaced));
    f.insert("files_written".into(), json!(r.files_written));
    // seam_delta (ΔE*ab) inside shards and across their borders, as baked and as stitched.
    let round = |v: f64| (v * 1000.0).round() / 1000.0;
    for (when, s) in [("baked", r.seams_baked), ("stitched", r.seams)] {
        f.insert(format!("seam_delta_inside_{when}"), json!(round(s.inside)));
        f.insert(format!("seam_delta_across_{when}"), json!(round(s.across)));
    }
    f.insert("seam_pairs_inside".into(), json!(r.seams.inside_pairs));
    f.insert("seam_pairs_across".into(), json!(r.seams.across_pairs));
    f.insert("scene".into(), json!(r.scene_out.display().to_string()));
    summary(global, &f);
    Ok(())
}

fn absolute(p: &Path) -> anyhow::Result<PathBuf> {
    std::path::absolute(p).with_context(|| p.display().to_string())
}

fn export_templates(global: &Global, a: &ExportArgs) -> anyhow::Result<()> {
    // Read before the path is made absolute, so that a folder that is not a job gets the
    // message that says so.
    let m = JobDir {
        root: a.job.clone(),
    }
    .load()?;
    let dir = JobDir {
        root: std::fs::canonicalize(&a.job).with_context(|| a.job.display().to_string())?,
    };
    let out = match &a.assemble_out {
        Some(p) => absolute(p)?,
        None => dir.root.join("assembled"),
    };
    let bin = std::env::current_exe().context("the path of this stylecity binary")?;
    let farm = export::Farm {
        stylecity: &bin,
        job: &dir.root,
        out: &out,
        shards: m.shards.len(),
    };
    let write = |path: &Path, text: &[u8]| -> anyhow::Result<()> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).with_context(|| parent.display().to_string())?;
        }
        stylecity::io::write_atomic(path, |w| std::io::Write::write_all(w, text))?;
        Ok(())
    };
    // Checked before anything is written.
    let slurm_dir = dir.root.join("slurm");
    let slurm = a
        .slurm
        .then(|| export::slurm(&farm, &slurm_dir))
        .transpose()?;
    let mut f = Map::new();
    if a.openjd {
        let path = dir.root.join("openjd.json");
        write(&path, &serde_json::to_vec_pretty(&export::openjd(&farm))?)?;
        f.insert("openjd".into(), json!(path.display().to_string()));
    }
    if let Some(s) = slurm {
        for (name, text) in [
            ("shard.sbatch", &s.shards),
            ("assemble.sbatch", &s.assemble),
            ("submit.sh", &s.submit),
        ] {
            write(&slurm_dir.join(name), text.as_bytes())?;
        }
        f.insert("slurm".into(), json!(slurm_dir.display().to_string()));
    }
    f.insert("shards".into(), json!(m.shards.len()));
    summary(global, &f);
    Ok(())
}
