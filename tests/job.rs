//! Render-farm jobs end to end: a tiled city planned into shards, one shard killed mid-run,
//! the job run through `openjd run` (Open Job Description) and again through a single-node
//! Slurm (tools/slurm_local.sh), and the two assembled tile sets compared.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use stylecity::city::{generate_tiles, CityConfig, TilesConfig};
use stylecity::clip::weights::ClipWeights;
use stylecity::scene::RenderScene;

#[path = "support/small_clip.rs"]
mod small_clip;

const BIN: &str = env!("CARGO_BIN_EXE_stylecity");

/// The bundled style photo at half size (256×192): `job plan` runs VGG-19 over the whole style
/// image for the shared patch bank, and the flow, not the bank, is under test here.
fn style() -> PathBuf {
    static SMALL: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    SMALL
        .get_or_init(|| {
            let photo =
                Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/data/styles/venice_sunset.png");
            let small = image::open(photo).unwrap().resize_exact(
                256,
                192,
                image::imageops::FilterType::Triangle,
            );
            let path = Path::new(env!("CARGO_TARGET_TMPDIR")).join("job_style_256.png");
            small.save(&path).unwrap();
            path
        })
        .clone()
}

/// The binary, with no CLIP weights from the caller's environment: a job's own are used.
fn stylecity(args: &[&str]) -> Output {
    stylecity_with_clip(args, None)
}

/// The binary with `$STYLECITY_CLIP_WEIGHTS` set to `clip`, or unset.
fn stylecity_with_clip(args: &[&str], clip: Option<&Path>) -> Output {
    let mut c = Command::new(BIN);
    c.args(args).env_remove("STYLECITY_CLIP_WEIGHTS");
    if let Some(w) = clip {
        c.env("STYLECITY_CLIP_WEIGHTS", w);
    }
    c.output().unwrap()
}

fn ok(out: &Output) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// A one-block tiled city: `side`² leaf tiles (one region each), no coarser levels.
fn tiled_city(dir: &Path, side: u32) -> PathBuf {
    let city = CityConfig {
        blocks: 1,
        texture_size: 128,
        ..CityConfig::default()
    };
    let tiles = TilesConfig {
        tiles_per_side: side,
        lod_levels: 1,
        tile_texture_size: 128,
        origin: None,
    };
    let out = dir.join("city");
    generate_tiles(&city, &tiles, &out).unwrap();
    out
}

/// The prompt the farm jobs steer by.
const PROMPT: &str = "a city at night with lit windows";

/// A small random CLIP (CLIP's vocabulary and context, one small layer a tower), as open_clip's
/// safetensors in `dir`; `seed` picks the weights.
fn small_clip(dir: &Path, seed: u64) -> PathBuf {
    let file = dir.join(format!("clip-{seed}.safetensors"));
    let weights = ClipWeights::random(small_clip::SMALL_CLIP, seed).unwrap();
    std::fs::write(&file, weights.to_safetensors().unwrap()).unwrap();
    file
}

/// `job plan` on a tiny schedule, steered by [`PROMPT`] through the CLIP weights `clip` if
/// given: checkpoints at every step, so a kill loses nothing.
fn plan(scene: &Path, job: &Path, shards: usize, resolution: u32, clip: Option<&Path>) -> String {
    let shards = shards.to_string();
    let resolution = resolution.to_string();
    let style = style();
    let args = [
        "job",
        "plan",
        "--scene",
        scene.to_str().unwrap(),
        "--style",
        style.to_str().unwrap(),
        "--out",
        job.to_str().unwrap(),
        "--shards",
        &shards,
        "--resolution",
        &resolution,
        "--levels",
        "1",
        "--steps-per-level",
        "6",
        "--pivots",
        "4",
        "--regions",
        "2",
        "--distill-steps",
        "20",
        "--distill-batch",
        "4096",
        "--checkpoint-every",
        "0",
        "--sky-size",
        "64",
    ];
    let text = clip.map(|c| ["--text", PROMPT, "--clip-weights", c.to_str().unwrap()]);
    ok(&stylecity(
        &[&args[..], text.as_ref().map_or(&[], |t| &t[..])].concat(),
    ))
}

fn state(job: &Path, shard: usize) -> Option<serde_json::Value> {
    let path = job.join(format!("shards/{shard}/run/checkpoint/state.json"));
    serde_json::from_slice(&std::fs::read(path).ok()?).ok()
}

/// Starts shard `k` and kills it (SIGKILL) once it has checkpointed a style step.
fn kill_mid_way(job: &Path, k: usize) {
    let mut child = Command::new(BIN)
        .args([
            "job",
            "run",
            job.to_str().unwrap(),
            "--shard",
            &k.to_string(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    loop {
        if state(job, k).is_some_and(|s| s["style_steps"].as_u64().unwrap_or(0) >= 1) {
            child.kill().unwrap();
            child.wait().unwrap();
            break;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the shard ended before it could be killed"
        );
        assert!(started.elapsed() < Duration::from_secs(300), "no progress");
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(!job.join(format!("shards/{k}/done.json")).exists());
}

/// Every region texture of the assembled tile set, in region order.
fn textures(scene: &Path) -> Vec<image::RgbaImage> {
    let s = RenderScene::open(scene).unwrap();
    (0..s.regions().len())
        .map(|r| s.decode_region_texture(r).unwrap())
        .collect()
}

fn openjd() -> Command {
    // pip --user puts its scripts here; tools/setup.sh installs openjd-cli so.
    let home = std::env::var("HOME").unwrap_or_default();
    let path = format!(
        "{home}/.local/bin:{}",
        std::env::var("PATH").unwrap_or_default()
    );
    let mut c = Command::new("openjd");
    c.env("PATH", path).env_remove("STYLECITY_CLIP_WEIGHTS");
    c
}

/// Starts the local Slurm if it is not running (tools/slurm_local.sh), submits JOB/slurm/submit.sh
/// and waits for its array job and its assemble job to leave the queue; the assemble job must
/// have completed with exit 0. Returns the assemble job's log (its summary line).
fn slurm_submit_and_wait(slurm: &Path, shards: usize) -> String {
    ok(
        &Command::new(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/slurm_local.sh"))
            .output()
            .expect("bash runs tools/slurm_local.sh"),
    );
    let submitted = ok(&Command::new("bash")
        .arg(slurm.join("submit.sh"))
        .output()
        .unwrap());
    // sbatch --parsable prints `id` or `id;cluster`, one line per job.
    let ids: Vec<&str> = submitted
        .lines()
        .map(|l| l.split(';').next().unwrap().trim())
        .collect();
    assert_eq!(
        ids.len(),
        2,
        "an array job and an assemble job: {submitted}"
    );
    let started = Instant::now();
    loop {
        let queued = ok(&Command::new("squeue")
            .args(["-h", "-o", "%i %T %r", "-j", &ids.join(",")])
            .output()
            .unwrap());
        if queued.trim().is_empty() {
            break;
        }
        // A shard ran alone in 10 minutes on a loaded 2-core machine; both run at once here.
        assert!(
            started.elapsed() < Duration::from_secs(1800),
            "the Slurm jobs are still queued: {queued}"
        );
        std::thread::sleep(Duration::from_secs(2));
    }
    // The assemble job starts only once every array task has exited 0 (`afterok`), and a failed
    // task cancels it, so its end state says how the whole job went. (A finished job stays
    // known to the controller for MinJobAge, 300 s: the assemble job's is read at once, an
    // early shard's may be gone already.)
    let shown = ok(&Command::new("scontrol")
        .args(["-o", "show", "job", ids[1]])
        .output()
        .unwrap());
    let logs: String = (0..shards)
        .map(|k| std::fs::read_to_string(slurm.join(format!("shard-{k}.log"))).unwrap_or_default())
        .collect();
    assert!(
        shown.contains("JobState=COMPLETED") && shown.contains("ExitCode=0:0"),
        "{shown}\n{logs}"
    );
    std::fs::read_to_string(slurm.join("assemble.log")).unwrap()
}

/// The whole farm flow on `side`² tiles in `shards` shards.
fn farm_round_trip(side: u32, shards: usize) {
    let weights = stylecity::vgg::weights::default_cache_path().unwrap();
    assert!(
        weights.is_file(),
        "needs the real VGG-19 weights at {} (run `stylecity weights fetch`)",
        weights.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let scene = tiled_city(dir.path(), side);
    let clip = small_clip(dir.path(), 21);
    let (planned_a, b) = (dir.path().join("job-a"), dir.path().join("job-b"));
    let planned = plan(&scene, &planned_a, shards, 64, Some(&clip));
    assert!(planned.contains(&format!("shards={shards}")), "{planned}");
    plan(&scene, &b, shards, 64, Some(&clip));
    // The shared inputs are the same for both jobs: planning is deterministic.
    for f in ["views.json", "style_labels.png", "sky/sky.exr"] {
        assert_eq!(
            std::fs::read(planned_a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }

    // Assembling before the shards ran names the missing ones.
    let early = stylecity(&[
        "job",
        "assemble",
        b.to_str().unwrap(),
        "--out",
        dir.path().join("early").to_str().unwrap(),
    ]);
    assert_eq!(early.status.code(), Some(2));
    let err = String::from_utf8_lossy(&early.stderr);
    assert!(
        err.contains(&format!(
            "{shards} of {shards} shards have not finished: 0, 1"
        )),
        "{err}"
    );
    // A shard refuses CLIP weights other than those the job was planned with, before any work.
    let other = small_clip(dir.path(), 22);
    let refused = stylecity(&[
        "job",
        "run",
        b.to_str().unwrap(),
        "--shard",
        "0",
        "--clip-weights",
        other.to_str().unwrap(),
    ]);
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("not the ones the job was planned with"),
        "{err}"
    );
    // Where the planned file is not on the node, $STYLECITY_CLIP_WEIGHTS is taken, and must
    // be the same weights; without it the shard says which file it lacks.
    let away = dir.path().join("clip-away");
    std::fs::rename(&clip, &away).unwrap();
    let run_b = |weights: Option<&Path>| {
        let args = ["job", "run", b.to_str().unwrap(), "--shard", "0"];
        let out = stylecity_with_clip(&args, weights);
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, err) = run_b(Some(&other));
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("not the ones the job was planned with"),
        "{err}"
    );
    let (code, err) = run_b(None);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("which this node does not have") && err.contains(clip.to_str().unwrap()),
        "{err}"
    );
    std::fs::rename(&away, &clip).unwrap();
    assert!(state(&b, 0).is_none(), "{err}");

    // Job A: shard 1 killed mid-way, the job folder moved (a farm may mount it elsewhere on
    // the next node), then the whole job through Open Job Description, which reruns shard 1
    // (it resumes its checkpoint) beside the others and then assembles.
    kill_mid_way(&planned_a, 1);
    let a = dir.path().join("moved").join("job-a");
    std::fs::create_dir(a.parent().unwrap()).unwrap();
    std::fs::rename(&planned_a, &a).unwrap();
    ok(&stylecity(&[
        "job",
        "export",
        a.to_str().unwrap(),
        "--openjd",
    ]));
    let template = a.join("openjd.json");
    let run = openjd()
        .arg("run")
        .arg(&template)
        .args(["--step", "assemble", "--run-dependencies"])
        .output()
        .expect("openjd-cli is installed (tools/setup.sh)");
    ok(&run);
    let log = String::from_utf8_lossy(&run.stdout);
    assert!(log.contains("resumed_at_step="), "shard 1 resumed: {log}");

    // A finished shard is a no-op.
    let again = ok(&stylecity(&[
        "job",
        "run",
        a.to_str().unwrap(),
        "--shard",
        "1",
    ]));
    assert!(again.contains("done=already"), "{again}");
    // A record whose texture changed or went since is stale: the shard bakes it again from its
    // checkpoint, as assemble's "run the shard again" says, and is then finished again.
    let run_a1 = || stylecity(&["job", "run", a.to_str().unwrap(), "--shard", "1"]);
    let record = a.join("shards/1/done.json");
    let read_record = || -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(&record).unwrap()).unwrap()
    };
    let baked = a
        .join("shards/1")
        .join(read_record()["baked"][0][1].as_str().unwrap());
    std::fs::write(&baked, b"damaged").unwrap();
    let rebaked = ok(&run_a1());
    // From the finished checkpoint (the resume's step is the last), not trained again.
    assert!(
        rebaked.contains("done=now") && rebaked.contains("resumed_at_step="),
        "{rebaked}"
    );
    let crc = read_record()["baked"][0][2].as_u64().unwrap();
    assert_eq!(crc32fast::hash(&std::fs::read(&baked).unwrap()) as u64, crc);
    assert!(ok(&run_a1()).contains("done=already"));
    // A record of another job (or of this one before its job.json changed) is refused.
    let kept = read_record();
    let mut foreign = kept.clone();
    foreign["job"] = "0badc0de".into();
    std::fs::write(&record, serde_json::to_vec(&foreign).unwrap()).unwrap();
    let refused = run_a1();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{err}");
    assert!(err.contains("was written for job 0badc0de"), "{err}");
    std::fs::write(&record, serde_json::to_vec(&kept).unwrap()).unwrap();
    // Every shard steered by the prompt: its text term is in each step's losses.
    for k in 0..shards {
        let history = state(&a, k).unwrap()["clip_loss"].clone();
        let losses = history.as_array().unwrap();
        assert!(!losses.is_empty(), "shard {k}");
        assert!(
            losses.iter().all(|l| l.as_f64().unwrap() > 0.0),
            "shard {k}: {history}"
        );
    }

    // Job B, never killed: submitted to a single-node Slurm on this machine with the generated
    // submit.sh (an array job over the shards, and assemble after all of them, `afterok`).
    ok(&stylecity(&[
        "job",
        "export",
        b.to_str().unwrap(),
        "--slurm",
    ]));
    let slurm = b.join("slurm");
    let assembled = slurm_submit_and_wait(&slurm, shards);
    // Seams across shard borders, which assemble stitches from both owners' bakes, are no
    // worse than the seams inside a shard, which its own bake stitched.
    let inside = figure(&assembled, "seam_delta_inside_stitched");
    let across = figure(&assembled, "seam_delta_across_stitched");
    assert!(figure(&assembled, "seam_pairs_across") > 0.0, "{assembled}");
    assert!(figure(&assembled, "seam_pairs_inside") > 0.0, "{assembled}");
    // The figures themselves, key=value, for the record (the README's).
    for key in [
        "seam_delta_inside_baked",
        "seam_delta_across_baked",
        "seam_delta_inside_stitched",
        "seam_delta_across_stitched",
        "seam_pairs_inside",
        "seam_pairs_across",
    ] {
        println!("{key}={}", figure(&assembled, key));
    }
    assert!(across <= inside, "{assembled}");

    // The two assembled tile sets agree texel for texel, within rounding.
    let ta = textures(&a.join("assembled/scene"));
    let tb = textures(&b.join("assembled/scene"));
    let original = textures(&scene);
    assert_eq!(ta.len(), (side * side) as usize);
    assert_eq!(ta.len(), tb.len());
    // Differences per channel value, counted by size.
    let mut histogram = [0u64; 256];
    let mut changed = 0usize;
    for ((x, y), o) in ta.iter().zip(&tb).zip(&original) {
        assert_eq!(x.dimensions(), y.dimensions());
        for (p, q) in x.as_raw().iter().zip(y.as_raw()) {
            histogram[p.abs_diff(*q) as usize] += 1;
        }
        changed += (x.as_raw() != o.as_raw()) as usize;
    }
    // Not bit for bit: the field's gradients are summed with float atomics in whatever order
    // the device runs them, so even two unkilled runs differ (max 2 levels in the PNG bakes),
    // and a resumed shard's trajectory a little more; JPEG then amplifies a level's change at
    // a few block edges, so the largest difference is a poor bound and the bound is on the
    // mean and the 99.9th percentile, at about twice what was measured (2 shards on 2×2 tiles:
    // max 13 and 17 levels, means 0.47 and 0.52; with the colour term, mean 0.93, 99th
    // percentile 5, 99.9th 8, max 14).
    let count: u64 = histogram.iter().sum();
    let mean = (histogram.iter().enumerate())
        .map(|(d, &n)| d as f64 * n as f64)
        .sum::<f64>()
        / count as f64;
    let quantile = |q: f64| {
        let mut seen = 0;
        (0..256)
            .find(|&d| {
                seen += histogram[d];
                seen as f64 >= q * count as f64
            })
            .unwrap()
    };
    let worst = (0..256).rev().find(|&d| histogram[d] > 0).unwrap_or(0);
    let (p99, p999) = (quantile(0.99), quantile(0.999));
    println!("killed_vs_unkilled_mean={mean:.3} p99={p99} p99_9={p999} max={worst}");
    assert!(
        mean < 2.0 && p999 <= 16,
        "killed and unkilled jobs differ by {mean:.3} levels on average, {p99} at the 99th \
         percentile, {p999} at the 99.9th, {worst} at most"
    );
    assert_eq!(changed, ta.len(), "every tile was restyled");

    // The assembled set passes the Khronos glTF validator.
    let glbs: Vec<PathBuf> = walk(&a.join("assembled/scene"))
        .into_iter()
        .filter(|p| p.extension().is_some_and(|e| e == "glb"))
        .collect();
    assert_eq!(glbs.len(), (side * side) as usize);
    let validate =
        Command::new(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/gltf_validate.sh"))
            .args(&glbs)
            .output()
            .unwrap();
    ok(&validate);
}

/// The figure `key` of a command's `key=value` summary line.
fn figure(summary: &str, key: &str) -> f64 {
    let prefix = format!("{key}=");
    summary
        .split_whitespace()
        .find_map(|kv| kv.strip_prefix(&prefix))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no number {key} in {summary}"))
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights, openjd-cli, node and root for a local Slurm (tools/setup.sh); CI runs it"
)]
fn farm_job_survives_a_killed_shard_through_openjd_and_slurm() {
    farm_round_trip(2, 2);
}

/// The acceptance run: 8 shards on 16 tiles (several minutes on lavapipe).
#[test]
#[ignore = "several minutes on a CPU driver: cargo test --test job -- --ignored eight"]
fn eight_shards_survive_a_killed_shard() {
    farm_round_trip(4, 8);
}

#[test]
#[cfg_attr(
    not(ci),
    ignore = "job plan needs the real VGG-19 weights (the style patch bank); CI runs it"
)]
fn a_shard_refuses_a_device_it_cannot_fit() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiled_city(dir.path(), 2);
    let job = dir.path().join("job");
    // 2048² views need 1 GiB of VGG-19 activations in one buffer; lavapipe binds 128 MiB. The
    // plan computes the style statistics at the views' size, so it refuses such a device too.
    let big = stylecity(&[
        "job",
        "plan",
        "--scene",
        scene.to_str().unwrap(),
        "--style",
        style().to_str().unwrap(),
        "--out",
        dir.path().join("big").to_str().unwrap(),
        "--shards",
        "2",
        "--resolution",
        "2048",
    ]);
    let err = String::from_utf8_lossy(&big.stderr);
    assert_eq!(big.status.code(), Some(3), "{err}");
    assert!(err.contains("maxStorageBufferRange"), "{err}");
    // A job planned on a larger device: its settings ask for 2048² views.
    plan(&scene, &job, 2, 64, None);
    // CLIP weights for a job planned without a prompt are refused, not ignored.
    let clip = small_clip(dir.path(), 21);
    let args = [
        "job",
        "run",
        job.to_str().unwrap(),
        "--shard",
        "0",
        "--clip-weights",
    ];
    let out = stylecity(&[&args[..], &[clip.to_str().unwrap()]].concat());
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("planned without --text"), "{err}");
    let manifest = job.join("job.json");
    let planned = std::fs::read(&manifest).unwrap();
    let mut m: serde_json::Value = serde_json::from_slice(&planned).unwrap();
    m["settings"]["resolution"] = 2048.into();
    std::fs::write(&manifest, serde_json::to_vec(&m).unwrap()).unwrap();
    let out = stylecity(&["job", "run", job.to_str().unwrap(), "--shard", "0"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(
        err.contains("maxStorageBufferRange") && err.contains("--resolution"),
        "{err}"
    );
    // Refused before anything was written.
    assert!(!job.join("shards/0/run").exists());
    // A shard that does not exist is bad input, naming the range.
    let run = || {
        let out = stylecity(&["job", "run", job.to_str().unwrap(), "--shard", "0"]);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        (out.status.code(), err)
    };
    let out = stylecity(&["job", "run", job.to_str().unwrap(), "--shard", "2"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("shards 0 to 1"));
    // A setting no device could run is the job's fault (2, naming job.json), not the device's
    // (3, which a farm retries elsewhere); owners that disagree are refused, not a panic.
    let edited = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut m: serde_json::Value = serde_json::from_slice(&planned).unwrap();
        edit(&mut m);
        std::fs::write(&manifest, serde_json::to_vec(&m).unwrap()).unwrap();
        run()
    };
    let (code, err) = edited(&|m| m["settings"]["resolution"] = 100_000.into());
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("job.json") && err.contains("--resolution"),
        "{err}"
    );
    let (code, err) = edited(&|m| m["regions"][0]["shard"] = 7.into());
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("region 0 names shard 7"), "{err}");
    let (code, err) = edited(&|m| {
        let regions = m["regions"].as_array_mut().unwrap();
        regions.truncate(regions.len() - 1);
    });
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("which the job's 3 regions do not hold"),
        "{err}"
    );
    std::fs::write(&manifest, &planned).unwrap();
    // While another process runs the shard (a farm's requeue of a live task), a second run
    // changes nothing and says so: exit 6.
    let lock = std::fs::File::create(job.join("shards/0/.lock")).unwrap();
    lock.try_lock().unwrap();
    let (code, err) = run();
    assert_eq!(code, Some(6), "{err}");
    assert!(
        err.contains("shard 0 is being run by another process"),
        "{err}"
    );
    assert!(!job.join("shards/0/run").exists());
    drop(lock);
    // A scene re-exported since the plan is refused before any training, though its
    // tileset.json is the same: two tiles' contents swapped.
    let mut tiles: Vec<PathBuf> = walk(&scene)
        .into_iter()
        .filter(|p| p.extension().is_some_and(|e| e == "glb"))
        .collect();
    tiles.sort();
    let (a, b) = (
        std::fs::read(&tiles[0]).unwrap(),
        std::fs::read(&tiles[1]).unwrap(),
    );
    std::fs::write(&tiles[0], &b).unwrap();
    std::fs::write(&tiles[1], &a).unwrap();
    let (code, err) = run();
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("has changed since the job was planned"),
        "{err}"
    );
    assert!(state(&job, 0).is_none(), "nothing was trained");
}

/// Every argument of `job plan` is checked before the device opens: with STYLECITY_DEVICE
/// naming no device, a bad argument still fails as bad input (exit 2) with its message, and
/// only good arguments reach the device (exit 3). No weights or device are needed.
#[test]
fn job_plan_checks_its_arguments_before_the_device() {
    let dir = tempfile::tempdir().unwrap();
    let scene = tiled_city(dir.path(), 2);
    let style = style();
    let not_an_image = dir.path().join("style.png");
    std::fs::write(&not_an_image, b"not a PNG").unwrap();
    let a_file = dir.path().join("a-file");
    std::fs::write(&a_file, b"").unwrap();
    let holds_a_job = dir.path().join("old-job");
    std::fs::create_dir(&holds_a_job).unwrap();
    std::fs::write(holds_a_job.join("job.json"), b"{}").unwrap();
    let fresh = dir.path().join("job");
    let (scene, style) = (scene.to_str().unwrap(), style.to_str().unwrap());
    let plan = |scene: &str, style: &str, out: &Path, more: &[&str]| {
        let out = Command::new(BIN)
            .env("STYLECITY_DEVICE", "no-such-device-anywhere")
            .env_remove("STYLECITY_CLIP_WEIGHTS")
            .args(["job", "plan", "--scene", scene, "--style", style])
            .args(["--out", out.to_str().unwrap()])
            .args(more)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let missing = dir.path().join("no-scene.glb");
    let clip = small_clip(dir.path(), 21);
    let clip = clip.to_str().unwrap();
    let long_prompt = "a city ".repeat(60);
    let not_clip = not_an_image.to_str().unwrap();
    let with_text = ["--shards", "2", "--text"];
    let not_clip_args = [&with_text[..], &[PROMPT, "--clip-weights", not_clip]].concat();
    let long_prompt_args = [&with_text[..], &[&long_prompt, "--clip-weights", clip]].concat();
    // The shard count is checked before the prompt's weights are read.
    let too_many_with_text = [
        "--shards",
        "5",
        "--text",
        PROMPT,
        "--clip-weights",
        not_clip,
    ];
    let cases: [(&str, &str, &Path, &[&str], &str); 11] = [
        (
            missing.to_str().unwrap(),
            style,
            &fresh,
            &["--shards", "2"],
            "no-scene.glb",
        ),
        (
            scene,
            not_an_image.to_str().unwrap(),
            &fresh,
            &["--shards", "2"],
            "style image",
        ),
        (scene, style, &fresh, &["--shards", "5"], "--shards 5"),
        (scene, style, &fresh, &too_many_with_text, "--shards 5"),
        (
            scene,
            style,
            &fresh,
            &["--shard-texels", "0"],
            "--shard-texels",
        ),
        (scene, style, &a_file, &["--shards", "2"], "is a file"),
        (
            scene,
            style,
            &holds_a_job,
            &["--shards", "2"],
            "already holds a job",
        ),
        (
            scene,
            style,
            &fresh,
            &["--shards", "2", "--levels", "0"],
            "--levels",
        ),
        // A prompt without weights, weights that are not CLIP's, a prompt CLIP cannot hold.
        (
            scene,
            style,
            &fresh,
            &["--shards", "2", "--text", PROMPT],
            "needs CLIP ViT weights",
        ),
        (
            scene,
            style,
            &fresh,
            &not_clip_args,
            "style.png: not CLIP weights",
        ),
        (scene, style, &fresh, &long_prompt_args, "shorten it"),
    ];
    for (scene, style, out, more, message) in cases {
        let (code, err) = plan(scene, style, out, more);
        assert_eq!(code, Some(2), "{more:?}: {err}");
        assert!(err.contains(message), "{more:?}: {err}");
    }
    // Good arguments, a prompt and its weights get as far as the device, which does not
    // exist, and leave no job folder behind.
    let text = ["--shards", "2", "--text", PROMPT, "--clip-weights", clip];
    let (code, err) = plan(scene, style, &fresh, &text);
    assert_eq!(code, Some(3), "{err}");
    assert!(err.contains("STYLECITY_DEVICE"), "{err}");
    assert!(!fresh.exists());
}
