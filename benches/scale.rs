//! Scale: `cargo bench --bench scale`.
//!
//! Generates the city as a photogrammetry-shaped tileset with `stylecity city --tiles` at two
//! sizes, a quarter (16² leaves over 4 blocks: 320 textures, 33 Mtexels) and full (32² leaves
//! over 16 blocks: 1,280 textures, 131 Mtexels), and stylizes each with `stylecity stylize` on a
//! short schedule, every command a subprocess under `/usr/bin/time -v` for its peak RSS. Prints
//! per size one `bench=scale_set` line (generation, `tiles info`, `plan`) and one `bench=scale`
//! line `regions texels peak_rss_mb gpu_resident_mb field_params_per_texel trained_sample_share
//! s_per_step` (the summary's `style_step_s`: the median time between the 8 style-step events;
//! the share is of the steps' samples they trained, below 1 where wide views see more of the
//! field than the GPU budget holds), then the ratio of
//! s_per_step between the sizes. A figure the stylize summary does not give is `na`;
//! a command that fails is reported with its last error line, and the bench goes on.
//!
//! `SCALE_BENCH=quarter` (or `full`) runs one size; `SCALE_BENCH_TIMEOUT_S` (default 1800)
//! bounds each command.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use serde_json::Value;

struct Size {
    name: &'static str,
    blocks: u32,
    tiles_per_side: u32,
}

const SIZES: [Size; 2] = [
    Size {
        name: "quarter",
        blocks: 4,
        tiles_per_side: 16,
    },
    Size {
        name: "full",
        blocks: 16,
        tiles_per_side: 32,
    },
];
const LOD_LEVELS: u32 = 2;
const TILE_TEXTURE_SIZE: u32 = 320;

/// What one subprocess gave: its summary (`--json`), seconds, peak RSS and last error line.
struct Run {
    summary: Option<Value>,
    seconds: f64,
    peak_rss_mb: Option<f64>,
    error: Option<String>,
}

fn run(args: &[&str], timeout_s: u64) -> Run {
    let exe = env!("CARGO_BIN_EXE_stylecity");
    let started = Instant::now();
    let out = Command::new("/usr/bin/time")
        .arg("-v")
        .arg("timeout")
        .arg(timeout_s.to_string())
        .arg(exe)
        .arg("--json")
        .args(args)
        .output();
    let seconds = started.elapsed().as_secs_f64();
    let out = match out {
        Ok(o) => o,
        Err(e) => {
            return Run {
                summary: None,
                seconds,
                peak_rss_mb: None,
                error: Some(format!("/usr/bin/time could not start: {e}")),
            }
        }
    };
    let stderr = String::from_utf8_lossy(&out.stderr);
    // GNU time's report is the last thing on stderr; the command's own lines come before it.
    let peak_rss_mb = stderr
        .lines()
        .find_map(|l| l.trim().strip_prefix("Maximum resident set size (kbytes):"))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .map(|kb| kb / 1024.0);
    let own: Vec<&str> = stderr
        .lines()
        .take_while(|l| !l.trim_start().starts_with("Command "))
        .filter(|l| !l.trim().is_empty())
        .collect();
    let summary = String::from_utf8_lossy(&out.stdout)
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str::<Value>(l).ok());
    let error = if out.status.success() && summary.is_some() {
        None
    } else if out.status.code() == Some(124) || stderr.contains("exit status 124") {
        Some(format!("timed out after {timeout_s} s"))
    } else {
        Some(
            own.last()
                .map_or("no error message".to_string(), |l| l.trim().to_string()),
        )
    };
    Run {
        summary,
        seconds,
        peak_rss_mb,
        error,
    }
}

fn figure(v: Option<&Value>) -> String {
    match v {
        Some(Value::Number(n)) => n.to_string(),
        Some(Value::String(s)) => s.clone(),
        _ => "na".to_string(),
    }
}

fn mb(v: Option<f64>) -> String {
    v.map_or("na".to_string(), |v| format!("{v:.0}"))
}

fn status(r: &Run) -> String {
    match &r.error {
        None => "ok".to_string(),
        Some(e) => format!("failed({e:?})"),
    }
}

/// One size: generate, inspect, plan, stylize. Returns s_per_step when stylize succeeded.
fn bench(size: &Size, dir: &Path, timeout_s: u64) -> Option<f64> {
    let set = dir.join(format!("{}-tiles", size.name));
    let set_s = set.to_string_lossy().into_owned();
    let gen = run(
        &[
            "city",
            "--tiles",
            "--out",
            &set_s,
            "--blocks",
            &size.blocks.to_string(),
            "--tiles-per-side",
            &size.tiles_per_side.to_string(),
            "--lod-levels",
            &LOD_LEVELS.to_string(),
            "--tile-texture-size",
            &TILE_TEXTURE_SIZE.to_string(),
        ],
        timeout_s,
    );
    let g = gen.summary.as_ref();
    let info = run(&["tiles", "info", &set_s], timeout_s);
    let i = info.summary.as_ref();
    let views = dir.join(format!("{}-views.json", size.name));
    let plan = run(
        &["plan", "--scene", &set_s, "--out", &views.to_string_lossy()],
        timeout_s,
    );
    println!(
        "bench=scale_set size={} tiles={} levels={} textures={} texels={} triangles={} bytes={} \
         gen_s={:.1} gen_peak_rss_mb={} gen={} info_tiles_per_level={} info={} plan_s={:.1} \
         plan_views={} plan_peak_rss_mb={} plan={}",
        size.name,
        figure(g.and_then(|g| g.get("tiles"))),
        figure(g.and_then(|g| g.get("levels"))),
        figure(i.and_then(|i| i.get("textures"))),
        figure(i.and_then(|i| i.get("texels"))),
        figure(i.and_then(|i| i.get("triangles"))),
        figure(g.and_then(|g| g.get("bytes"))),
        gen.seconds,
        mb(gen.peak_rss_mb),
        status(&gen),
        i.and_then(|i| i.get("tiles_per_level"))
            .map_or("na".to_string(), |v| v.to_string()),
        status(&info),
        plan.seconds,
        figure(plan.summary.as_ref().and_then(|p| p.get("views"))),
        mb(plan.peak_rss_mb),
        status(&plan),
    );
    let style = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/data/styles/venice_sunset.png");
    let stylized = dir.join(format!("{}-stylized", size.name));
    let st = run(
        &[
            "stylize",
            "--scene",
            &set_s,
            "--style",
            &style.to_string_lossy(),
            "--out",
            &stylized.to_string_lossy(),
            "--resolution",
            "64",
            "--levels",
            "1",
            "--steps-per-level",
            "8",
            "--distill-steps",
            "20",
            "--distill-batch",
            "4096",
        ],
        timeout_s,
    );
    let s = st.summary.as_ref();
    // The summary's median time between step events: the stage's own seconds also hold its
    // set-up (reading the distilled field into the trainer's store), which grows with the
    // scene and is not a step's cost.
    let per_step = s.and_then(|s| s.get("style_step_s")?.as_f64());
    println!(
        "bench=scale size={} regions={} texels={} peak_rss_mb={} gpu_resident_mb={} \
         field_params_per_texel={} trained_sample_share={} s_per_step={} stylize_s={:.1} \
         stylize={}",
        size.name,
        figure(s.and_then(|s| s.get("regions"))),
        figure(i.and_then(|i| i.get("texels"))),
        mb(st.peak_rss_mb),
        figure(s.and_then(|s| s.get("gpu_resident_mb"))),
        figure(s.and_then(|s| s.get("field_params_per_texel"))),
        figure(s.and_then(|s| s.get("trained_sample_share"))),
        per_step.map_or("na".to_string(), |v| format!("{v:.3}")),
        st.seconds,
        status(&st),
    );
    per_step
}

fn main() -> anyhow::Result<()> {
    let only = std::env::var("SCALE_BENCH").ok();
    let timeout_s = std::env::var("SCALE_BENCH_TIMEOUT_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1800);
    let dir = tempfile::tempdir()?;
    let mut per_step = Vec::new();
    for size in &SIZES {
        if only.as_deref().is_some_and(|o| o != size.name) {
            continue;
        }
        per_step.push(bench(size, dir.path(), timeout_s));
    }
    if let [Some(quarter), Some(full)] = per_step[..] {
        println!("bench=scale s_per_step_ratio={:.2}", full / quarter);
    } else if per_step.len() == 2 {
        println!("bench=scale s_per_step_ratio=na");
    }
    Ok(())
}
