//! Embedding stylecity in a studio's own tool: the main job through `stylecity::stylize::Stylizer`,
//! with progress from a `Monitor` that can also stop the run.
//!
//! `cargo run --example embed -- OUT [--stop-after N]` writes a small procedural city into
//! `OUT/city/` and stylizes it into `OUT/run/` on a short schedule, printing each event. With
//! `--stop-after N` the monitor asks the run to stop after N events: it checkpoints and returns
//! `Error::Cancelled`, and the example then resumes it to the end (`--resume` on the CLI).
//! Needs the VGG-19 weights (`stylecity weights fetch`).

use std::cell::Cell;
use std::path::PathBuf;

use stylecity::city::{self, CityConfig};
use stylecity::render::PlanConfig;
use stylecity::stylize::{Event, Monitor, StylizeConfig, Stylizer};

/// Prints every event; after `stop_after` of them, asks the run to stop.
struct Printer {
    seen: Cell<u64>,
    stop_after: Option<u64>,
}

impl Monitor for Printer {
    fn event(&self, event: &Event<'_>) {
        self.seen.set(self.seen.get() + 1);
        println!("{event:?}");
    }

    fn cancelled(&self) -> bool {
        self.stop_after.is_some_and(|n| self.seen.get() >= n)
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(args.next().ok_or("usage: embed OUT [--stop-after N]")?);
    let stop_after = match (args.next().as_deref(), args.next()) {
        (Some("--stop-after"), Some(n)) => Some(n.parse()?),
        (None, _) => None,
        _ => return Err("usage: embed OUT [--stop-after N]".into()),
    };
    let small = CityConfig {
        blocks: 1,
        texture_size: 128,
        ..CityConfig::default()
    };
    let scene = city::generate(&small, &out.join("city"))?.gltf;
    let style =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/data/styles/venice_sunset.png");
    let run = out.join("run");
    let cfg = StylizeConfig {
        resolution: 64,
        levels: 1,
        // Two style steps and a short distillation: enough to stop and resume, and short in CI.
        steps_per_level: Some(2),
        distill_steps: 20,
        distill_batch: 4096,
        style_patches: 1,
        previews: 1,
        preview_size: 64,
        sky_size: 64,
        plan: PlanConfig {
            pivots: 2,
            regions: 1,
            ..PlanConfig::default()
        },
        ..StylizeConfig::default()
    };
    let printer = Printer {
        seen: Cell::new(0),
        stop_after,
    };
    let first = Stylizer::new(&scene, &style, &run)
        .config(cfg.clone())
        .monitor(&printer)
        .run();
    let report = match first {
        // Asked to stop, a run that ends anyway has not shown that stopping works.
        Ok(_) if stop_after.is_some() => {
            return Err(format!(
                "the run ended before {} events: stop earlier",
                printer.seen.get()
            )
            .into())
        }
        Ok(report) => report,
        Err(stylecity::Error::Cancelled) => {
            println!("stopped after {} events; resuming", printer.seen.get());
            let quiet = Printer {
                seen: Cell::new(0),
                stop_after: None,
            };
            Stylizer::new(&scene, &style, &run)
                .config(cfg)
                .resume(true)
                .monitor(&quiet)
                .run()?
        }
        Err(e) => return Err(e.into()),
    };
    if stop_after.is_some() && report.resumed_at.is_none() {
        return Err("the second run did not resume the stopped one's checkpoint".into());
    }
    println!(
        "done: {} regions, {} style steps, resumed at step {:?}, scene at {}",
        report.regions,
        report.style_steps,
        report.resumed_at,
        report.scene_out.display()
    );
    Ok(())
}
