//! Checkpoints of a stylize run: the field with its optimizer state, and where the schedule
//! stands. A checkpoint is a pair written in an order that survives a crash at any point: the
//! field goes to a new file named by the step count, then `state.json` is replaced to point at
//! it, then older field files are removed. `state.json` therefore always names a complete field.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::field::{AdamConfig, Evaluator, FieldConfig, Paging, Trainer};
use crate::gpu::Context;

const STATE: &str = "state.json";
/// 3 since a region's grid has a resolution per axis (`.field` version 4; 2 since its vertices
/// moved to the cell centres, version 3): an older checkpoint's field is refused here, with
/// the way out, rather than by the field file.
const VERSION: u32 = 3;

/// Which part of the run the checkpoint was taken in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Distilling the field from the original textures; `step` steps done.
    Distill,
    /// Optimising the style; `level` and `step` (within the level) say where.
    Style,
    /// The optimisation is over; only baking and writing remain.
    Done,
}

impl Stage {
    /// The stage's name in [`super::Event::Checkpoint`]: `distill`, `stylize` or `done`.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Distill => "distill",
            Stage::Style => "stylize",
            Stage::Done => "done",
        }
    }
}

/// Where the schedule stands, and the loss history so far.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Format version of `state.json`; a checkpoint of another version is refused.
    pub version: u32,
    /// What the run was started with (scene, style, settings): a resume with anything else
    /// would silently mix two runs, so it is refused.
    pub fingerprint: String,
    /// Stage the run continues in.
    pub stage: Stage,
    /// Distillation steps done; a resume takes the next from here.
    pub distill_step: u32,
    /// Last PSNR of the field against the textures, in dB; `None` before the first check
    /// (and in the artistic mode, which never distils).
    pub psnr_db: Option<f64>,
    /// Progressive level the style stage is at, from 0; the level count once it is over.
    pub level: u32,
    /// Style steps done within `level`; 0 at each level's start.
    pub step: u32,
    /// Style steps done over all levels.
    pub style_steps: u64,
    /// λ_c·L_c of each style step, in order (0 for a view the losses could not see).
    pub content_loss: Vec<f32>,
    /// λ_gs·L_gs of each style step, in order.
    pub style_loss: Vec<f32>,
    /// The photorealism term's, 0 while it is off; absent in checkpoints from before it.
    #[serde(default)]
    pub photoreal_loss: Vec<f32>,
    /// The local semantic style term (absent from checkpoints taken before it existed).
    #[serde(default)]
    pub semantic_loss: Vec<f32>,
    /// The colour term (absent from checkpoints taken before it existed).
    #[serde(default)]
    pub colour_loss: Vec<f32>,
    /// The seam term (absent from checkpoints taken before it existed).
    #[serde(default)]
    pub seam_loss: Vec<f32>,
    /// The text term λ_ts·L_clip, 0 without text guidance (absent from checkpoints taken
    /// before it existed).
    #[serde(default)]
    pub clip_loss: Vec<f32>,
    /// L_edited of an edit run (empty otherwise).
    #[serde(default)]
    pub edited_loss: Vec<f32>,
    /// L_kept of an edit run (empty otherwise; absent from checkpoints taken before it).
    #[serde(default)]
    pub kept_loss: Vec<f32>,
    /// The planned view (index into views.json) of each style step.
    #[serde(default)]
    pub views: Vec<u32>,
    /// Foreground samples of the style steps so far, and those of them the steps trained: a
    /// wide view of a field the GPU cannot hold whole trains its most-sampled regions only.
    #[serde(default)]
    pub samples: u64,
    /// The trained ones of `samples`.
    #[serde(default)]
    pub samples_trained: u64,
    /// Per region, the mean of field minus original colour over its samples when a step last
    /// evaluated it: what a wide view that leaves the region out of its step tints it by
    /// (`stylize::deferred::fill_in`). Empty for a field the GPU holds whole.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub offsets: Vec<[f32; 3]>,
    /// The field file beside `state.json`.
    pub field_file: String,
}

impl State {
    /// The state of a run not yet started, at its first distillation step.
    pub fn new(fingerprint: String) -> State {
        State {
            version: VERSION,
            fingerprint,
            stage: Stage::Distill,
            distill_step: 0,
            psnr_db: None,
            level: 0,
            step: 0,
            style_steps: 0,
            content_loss: Vec::new(),
            style_loss: Vec::new(),
            photoreal_loss: Vec::new(),
            seam_loss: Vec::new(),
            semantic_loss: Vec::new(),
            colour_loss: Vec::new(),
            clip_loss: Vec::new(),
            edited_loss: Vec::new(),
            kept_loss: Vec::new(),
            views: Vec::new(),
            samples: 0,
            samples_trained: 0,
            offsets: Vec::new(),
            field_file: String::new(),
        }
    }
}

/// Where the field a stage goes on from is: a new field (its configuration and seed), or a
/// checkpoint's file. Either is made or read straight into the stage's store, so that the host
/// never holds the whole field.
#[derive(Debug)]
pub enum Start {
    /// A field not made yet, to be initialised straight into the stage's store.
    New {
        /// Its shape, per-region grids included.
        config: FieldConfig,
        /// Seed of [`crate::field::Field::init`]'s initialisation.
        seed: u64,
    },
    /// A checkpoint's field file (parameters and, when saved with them, Adam's moments).
    Saved(PathBuf),
}

impl Start {
    /// A trainer of `batch` samples over it, with the file's moments (fresh ones if it has none).
    pub fn trainer(
        self,
        ctx: &Arc<Context>,
        batch: u32,
        adam: AdamConfig,
        paging: &Paging,
    ) -> Result<Trainer> {
        match self {
            Start::New { config, seed } => Trainer::init(ctx, config, seed, batch, adam, paging),
            Start::Saved(path) => Trainer::read(ctx, &path, batch, adam, paging),
        }
    }

    /// An evaluator of a checkpoint's field, `chunk` samples a submission: what a run resumed
    /// after its style stage bakes.
    pub fn evaluator(self, ctx: &Arc<Context>, chunk: u32, paging: &Paging) -> Result<Evaluator> {
        match self {
            Start::New { .. } => Err(Error::InvalidInput(
                "a new field has no style to bake: the style stage makes one".into(),
            )),
            Start::Saved(path) => Evaluator::read(ctx, &path, chunk, paging),
        }
    }
}

/// A run's checkpoint folder.
pub struct Checkpoints {
    dir: PathBuf,
    serial: u64,
}

impl Checkpoints {
    /// The checkpoint folder `dir`, created if missing.
    pub fn new(dir: &Path) -> Result<Checkpoints> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Ok(Checkpoints {
            dir: dir.to_path_buf(),
            serial: 0,
        })
    }

    /// The folder the checkpoint lives in.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Whether a checkpoint exists here.
    pub fn exists(&self) -> bool {
        self.dir.join(STATE).is_file()
    }

    /// Reads the last checkpoint's state, and where its field is; refuses one of another run
    /// or another version. The field stays in its file, which the stage that goes on reads
    /// into its store (a damaged one is refused then).
    pub fn load(&mut self, fingerprint: &str) -> Result<(State, Start)> {
        let path = self.dir.join(STATE);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let state: State = serde_json::from_slice(&bytes)
            .map_err(|e| Error::format(&path, format!("not a stylize checkpoint: {e}")))?;
        if state.version != VERSION {
            return Err(Error::format(
                &path,
                format!(
                    "checkpoint version {} but this build writes {VERSION}; start afresh in \
                     another --out folder (for a job's shard: remove the shard's folder)",
                    state.version
                ),
            ));
        }
        if state.fingerprint != fingerprint {
            return Err(Error::InvalidInput(format!(
                "{} belongs to a run with other inputs or settings ({}); resume with the same \
                 arguments, or choose another --out folder (for a job's shard: plan the job \
                 again, or remove the shard's folder)",
                path.display(),
                state.fingerprint
            )));
        }
        if state.field_file.contains(['/', '\\']) || state.field_file.starts_with('.') {
            return Err(Error::format(
                &path,
                "field_file must name a file beside it",
            ));
        }
        let field = Start::Saved(self.dir.join(&state.field_file));
        self.serial = serial_of(&state.field_file).map_or(0, |s| s + 1);
        Ok((state, field))
    }

    /// The field file the last [`Checkpoints::save_with`] wrote for `state`.
    pub fn field_of(&self, state: &State) -> Start {
        Start::Saved(self.dir.join(&state.field_file))
    }

    /// Writes a field (by `write`, to the path it is given) and then `state` (pointing at it),
    /// and removes the older field files. A trainer writes its paged field from its store
    /// ([`crate::field::Trainer::save`]), so that a checkpoint needs no copy of the field in
    /// memory.
    pub fn save_with(
        &mut self,
        state: &mut State,
        write: impl FnOnce(&Path) -> Result<()>,
    ) -> Result<()> {
        let name = format!("field-{:06}.field", self.serial);
        self.serial += 1;
        write(&self.dir.join(&name))?;
        state.field_file = name.clone();
        let json = serde_json::to_vec_pretty(state)
            .map_err(|e| Error::format(self.dir.join(STATE), e.to_string()))?;
        crate::io::write_atomic(&self.dir.join(STATE), |w| {
            std::io::Write::write_all(w, &json)
        })?;
        let entries = std::fs::read_dir(&self.dir).map_err(|e| Error::io(&self.dir, e))?;
        for entry in entries.flatten() {
            let n = entry.file_name().to_string_lossy().into_owned();
            if serial_of(&n).is_some() && n != name {
                // A stale file left behind costs only disk space; the state never names it.
                let _ = std::fs::remove_file(entry.path());
            }
        }
        Ok(())
    }
}

/// Removes the checkpoint in `dir` if its run finished; an unfinished one is left for `--resume`.
pub fn clear_finished(dir: &Path) -> Result<()> {
    let path = dir.join(STATE);
    let Ok(bytes) = std::fs::read(&path) else {
        return Ok(());
    };
    match serde_json::from_slice::<State>(&bytes) {
        Ok(s) if s.stage == Stage::Done => {
            std::fs::remove_dir_all(dir).map_err(|e| Error::io(dir, e))
        }
        _ => Ok(()),
    }
}

fn serial_of(name: &str) -> Option<u64> {
    name.strip_prefix("field-")?
        .strip_suffix(".field")?
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::{save as save_field, Field};

    fn tiny() -> Field {
        let config = FieldConfig {
            levels: 2,
            log2_table: 6,
            base_resolution: 4,
            finest_resolution: 8,
            width: 16,
            hidden_layers: 1,
            ..FieldConfig::default()
        };
        Field::init(config, 1).unwrap()
    }

    #[test]
    fn checkpoints_round_trip_and_keep_one_field() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = Checkpoints::new(dir.path()).unwrap();
        assert!(!c.exists());
        let mut state = State::new("run a".into());
        let f = tiny();
        c.save_with(&mut state, |p| save_field(&f, p)).unwrap();
        state.stage = Stage::Style;
        state.level = 2;
        state.content_loss.push(1.5);
        c.save_with(&mut state, |p| save_field(&f, p)).unwrap();
        let fields = std::fs::read_dir(dir.path())
            .unwrap()
            .filter(|e| serial_of(&e.as_ref().unwrap().file_name().to_string_lossy()).is_some())
            .count();
        assert_eq!(fields, 1);

        let mut again = Checkpoints::new(dir.path()).unwrap();
        let (s, start) = again.load("run a").unwrap();
        assert_eq!(s, state);
        let Start::Saved(path) = start else {
            panic!("a checkpoint's field stays in its file")
        };
        let g = crate::field::load(&path).unwrap();
        assert_eq!(g.params, f.params);
        // The next save never reuses the name the state points at.
        let mut s2 = s.clone();
        again.save_with(&mut s2, |p| save_field(&g, p)).unwrap();
        assert_ne!(s2.field_file, s.field_file);

        let err = again.load("run b").unwrap_err().to_string();
        assert!(err.contains("other inputs"), "{err}");
    }

    #[test]
    fn damaged_state_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = Checkpoints::new(dir.path()).unwrap();
        std::fs::write(dir.path().join(STATE), b"{not json").unwrap();
        assert!(c.load("x").is_err());
        let mut state = State::new("x".into());
        state.field_file = "../escape.field".into();
        std::fs::write(dir.path().join(STATE), serde_json::to_vec(&state).unwrap()).unwrap();
        let err = c.load("x").unwrap_err().to_string();
        assert!(err.contains("beside"), "{err}");
    }
}
