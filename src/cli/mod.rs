//! The `stylecity` command line.

mod atlas;
mod city;
mod clip;
mod edit;
mod eval;
mod field;
mod info;
mod job;
mod labels;
mod render;
mod sky;
mod style2d;
mod stylize;
mod tiles;
mod vgg;
mod weights;

use std::process::ExitCode;
use std::sync::{Arc, OnceLock};

use clap::{Parser, Subcommand};
use stylecity::error::{scene_category, Category};
use stylecity::gpu::{Context, ContextOptions};
use stylecity::loss::StyleKind;

#[derive(Parser)]
#[command(
    name = "stylecity",
    version,
    about = "Restyle the textures of large urban meshes and 3D Tiles sets"
)]
pub struct Cli {
    /// Print the final figures as one JSON object instead of key=value.
    #[arg(long, global = true)]
    json: bool,
    /// Time every GPU kernel and print a per-kernel table at exit (also STYLECITY_PROFILE=1).
    #[arg(long, global = true)]
    profile: bool,
    /// Enable the Vulkan validation layers (also STYLECITY_VALIDATION=1).
    #[arg(long, global = true)]
    validate: bool,
    /// How long runs report progress: `bar` (progress bars on a terminal, quiet otherwise) or
    /// `json` (one JSON object per event on stdout, for farm monitors).
    #[arg(long, global = true, value_enum, default_value_t = ProgressMode::Bar)]
    progress: ProgressMode,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Device, driver, limits and features.
    Info,
    /// Neural texture fields: distil from a texture, bake back to an image.
    Field {
        #[command(subcommand)]
        command: field::FieldCommand,
    },
    /// The out-of-core texture store: ingest, export, info.
    Atlas {
        #[command(subcommand)]
        command: atlas::AtlasCommand,
    },
    /// Scene and 3D Tiles IO.
    Tiles {
        #[command(subcommand)]
        command: tiles::TilesCommand,
    },
    /// Plan training views: pivots, Bezier novel views, progressive levels; coverage report.
    Plan(render::PlanArgs),
    /// Render a plan's views from the original textures: view PNGs and a contact sheet.
    Render(render::RenderArgs),
    /// Write the procedural demo city (textured glTF with semantic label atlases).
    City(city::CityArgs),
    /// The scene's 3D semantic texture (label textures per region and a coloured preview).
    Labels(labels::LabelsArgs),
    /// The VGG-19 weights the losses use.
    Weights {
        #[command(subcommand)]
        command: weights::WeightsCommand,
    },
    /// The VGG-19 loss network: feature taps of an image.
    Vgg {
        #[command(subcommand)]
        command: vgg::VggCommand,
    },
    /// CLIP, the text guidance's network: the CLIP score of an image and a prompt.
    Clip {
        #[command(subcommand)]
        command: clip::ClipCommand,
    },
    /// Classic neural style transfer on one image: optimise its pixels under the VGG losses.
    Style2d(style2d::Style2dArgs),
    /// The main job: restyle a scene's textures from a style image; writes the scene back.
    Stylize(stylize::StylizeArgs),
    /// The main job on the procedural demo city with a bundled style photo.
    Demo(stylize::DemoArgs),
    /// Carry an edit of one rendered view (a recoloured façade, a sign) into the whole scene.
    Edit(edit::EditArgs),
    /// A style-aligned 360° sky from a style image: EXR, PNG and CesiumJS sky-box faces.
    Sky(sky::SkyArgs),
    /// How a restyle did: eSSIM, perceptual and style distances, edge energy of before/after.
    Eval(eval::EvalArgs),
    /// Shards for render farms: plan, run one, assemble, export Open Job Description / Slurm.
    Job {
        #[command(subcommand)]
        command: job::JobCommand,
    },
}

/// `--style-statistic` of `stylize` and `style2d` ([`StyleKind`]); a job stores it by name.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Statistic {
    #[default]
    #[value(name = "meanstd")]
    MeanStd,
    Gram,
}

impl From<Statistic> for StyleKind {
    fn from(s: Statistic) -> StyleKind {
        match s {
            Statistic::MeanStd => StyleKind::MeanStd,
            Statistic::Gram => StyleKind::Gram,
        }
    }
}

/// The options every command shares, and the process's one GPU context.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ProgressMode {
    Bar,
    Json,
}

pub struct Global {
    pub json: bool,
    pub progress: ProgressMode,
    options: ContextOptions,
    context: OnceLock<Arc<Context>>,
}

impl Global {
    /// The context, opened at the first call; every later call shares it, so that resources
    /// made by one part of a command can be used by another.
    pub fn context(&self) -> anyhow::Result<Arc<Context>> {
        if let Some(ctx) = self.context.get() {
            return Ok(ctx.clone());
        }
        let ctx = Context::with_options(self.options.clone())?;
        Ok(self.context.get_or_init(|| ctx).clone())
    }
}

/// Prints the one-line summary every command ends with: `key=value ...`, or JSON with `--json`.
/// A text value with a space, a quote or a backslash in it (a path, a device's name) is written
/// as a JSON string, quotes and escapes included, so that the line splits on spaces and every
/// value reads back as it was.
pub fn summary(global: &Global, figures: &serde_json::Map<String, serde_json::Value>) {
    if global.json {
        println!("{}", serde_json::Value::Object(figures.clone()));
    } else {
        let line: Vec<String> = figures
            .iter()
            .map(|(k, v)| match v {
                serde_json::Value::String(s)
                    if s.contains(|c: char| c.is_whitespace() || c == '"' || c == '\\') =>
                {
                    format!("{k}={v}")
                }
                serde_json::Value::String(s) => format!("{k}={s}"),
                other => format!("{k}={other}"),
            })
            .collect();
        println!("{}", line.join(" "));
    }
}

/// What kind of failure a command's error is: the library's own errors say; the CLI's own checks
/// (bail!) are of its arguments; other I/O is the environment's unless a file was missing.
/// Usage errors clap finds exit 2 before a command runs, as bad input does.
fn category(e: &anyhow::Error) -> Category {
    for cause in e.chain() {
        if let Some(ours) = cause.downcast_ref::<stylecity::error::Error>() {
            return ours.category();
        }
        if let Some(scene) = cause.downcast_ref::<stylecity_tiles::Error>() {
            return scene_category(scene);
        }
        if let Some(io) = cause.downcast_ref::<std::io::Error>() {
            return if io.kind() == std::io::ErrorKind::NotFound {
                Category::BadInput
            } else {
                Category::Environment
            };
        }
    }
    Category::BadInput
}

pub fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    let mut options = ContextOptions::from_env();
    // The CLI measures its kernel choices, and caches them beside the weights unless
    // `STYLECITY_TUNING` names another folder, or is `off` (or `0`).
    options.tuning = match std::env::var_os("STYLECITY_TUNING").filter(|v| !v.is_empty()) {
        Some(v) if v == "off" || v == "0" => None,
        Some(dir) => Some(dir.into()),
        None => stylecity::vgg::weights::default_cache_dir()
            .ok()
            .map(|d| d.join("tuning")),
    };
    options.profile |= cli.profile;
    options.validation |= cli.validate;
    let checkpoints = matches!(
        cli.command,
        Command::Stylize(_)
            | Command::Demo(_)
            | Command::Edit(_)
            | Command::Job {
                command: job::JobCommand::Run(_)
            }
    );
    if checkpoints {
        if let Err(e) = stylize::stop_flag() {
            eprintln!("error: {e:#}");
            return ExitCode::from(Category::Internal.exit_code());
        }
    }
    let mut global = Global {
        json: cli.json,
        progress: cli.progress,
        options,
        context: OnceLock::new(),
    };
    let result = match cli.command {
        Command::Info => info::run(&global),
        Command::Field { command } => field::run(&global, &command),
        Command::Tiles { command } => tiles::run(&global, &command),
        Command::Weights { command } => weights::run(&global, &command),
        Command::Atlas { command } => atlas::run(&global, &command),
        Command::Plan(args) => render::run_plan(&global, &args),
        Command::Render(args) => render::run_render(&global, &args),
        Command::City(args) => city::run(&global, &args),
        Command::Labels(args) => labels::run(&global, &args),
        Command::Vgg { command } => vgg::run(&global, &command),
        Command::Clip { command } => clip::run(&global, &command),
        Command::Style2d(args) => style2d::run(&global, &args),
        Command::Stylize(args) => stylize::stylize(&global, &args),
        Command::Demo(args) => stylize::demo(&global, &args),
        Command::Edit(args) => edit::run(&global, &args),
        Command::Eval(args) => eval::run(&global, &args),
        Command::Sky(args) => sky::run(&global, &args),
        Command::Job { command } => job::run(&global, &command),
    };
    // A run the validation layer objected to has failed, even if it produced its output: the
    // CLI-driven tests count on the exit status.
    let validation_errors = global
        .context
        .take()
        .map_or(0, |ctx| ctx.validation_errors());
    if validation_errors > 0 {
        eprintln!("error: the Vulkan validation layer reported {validation_errors} error(s), logged above");
    }
    match result {
        Ok(()) if validation_errors == 0 => ExitCode::SUCCESS,
        Ok(()) => ExitCode::FAILURE,
        Err(e) => {
            // Most of our errors already print their cause; show only causes that add something.
            let mut message = e.to_string();
            for cause in e.chain().skip(1) {
                let text = cause.to_string();
                if !message.contains(&text) {
                    message = format!("{message}: {text}");
                }
            }
            eprintln!("error: {message}");
            ExitCode::from(category(&e).exit_code())
        }
    }
}
