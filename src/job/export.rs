//! Farm templates of a planned job: an Open Job Description template (specification
//! `jobtemplate-2023-09`, which AWS Deadline Cloud runs and `openjd run` runs locally) and Slurm
//! batch scripts. Both run the same two stages: `job run --shard K` for every shard as
//! independent tasks, then `job assemble` once all of them have succeeded.

use std::path::Path;

use serde_json::{json, Value};

use crate::error::{Error, Result};

/// What a template runs: the binary, the job folder and the assembled output, all absolute.
#[derive(Clone, Copy)]
pub struct Farm<'a> {
    /// The stylecity binary the workers run (a path, or a name on their PATH).
    pub stylecity: &'a Path,
    /// The job folder `job plan` wrote, shared by every worker.
    pub job: &'a Path,
    /// Where `job assemble` writes the assembled scene.
    pub out: &'a Path,
    /// Shards in the job: tasks 0 to `shards − 1`.
    pub shards: usize,
}

/// The Open Job Description template, to be written into the job folder: a step per stage, a
/// task parameter over the shards, and the assemble step depending on the shard step. The
/// folders are PATH job parameters, so that a farm with other mount points maps them; their
/// defaults are relative to the template's folder, which the specification does not let them
/// leave, so an output outside the job folder has none (`openjd run -p OutDir=...`).
pub fn openjd(farm: &Farm<'_>) -> Value {
    let mut out = json!({
        "name": "OutDir",
        "type": "PATH",
        "objectType": "DIRECTORY",
        "dataFlow": "OUT",
        "description": "Where the assembled scene goes."
    });
    if let Ok(rel) = farm.out.strip_prefix(farm.job) {
        out["default"] = json!(rel.display().to_string());
    }
    json!({
        "specificationVersion": "jobtemplate-2023-09",
        "name": format!("stylecity {}", farm.job.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned())),
        "parameterDefinitions": [
            {
                "name": "Stylecity",
                "type": "STRING",
                "default": farm.stylecity.display().to_string(),
                "description": "The stylecity binary on the workers (a path, or a name on PATH)."
            },
            {
                "name": "JobDir",
                "type": "PATH",
                "objectType": "DIRECTORY",
                "dataFlow": "INOUT",
                "default": ".",
                "description": "The job folder `stylecity job plan` wrote, shared by every worker."
            },
            out
        ],
        "steps": [
            {
                "name": "shards",
                "parameterSpace": {
                    "taskParameterDefinitions": [
                        {
                            "name": "Shard",
                            "type": "INT",
                            "range": format!("0-{}", farm.shards.saturating_sub(1))
                        }
                    ]
                },
                "script": {
                    "actions": {
                        "onRun": {
                            "command": "{{Param.Stylecity}}",
                            "args": ["job", "run", "{{Param.JobDir}}", "--shard", "{{Task.Param.Shard}}"],
                            // SIGTERM first: the shard checkpoints and exits 5, and its
                            // rerun continues from there.
                            "cancelation": { "mode": "NOTIFY_THEN_TERMINATE" }
                        }
                    }
                }
            },
            {
                "name": "assemble",
                "dependencies": [{ "dependsOn": "shards" }],
                "script": {
                    "actions": {
                        "onRun": {
                            "command": "{{Param.Stylecity}}",
                            "args": ["job", "assemble", "{{Param.JobDir}}", "--out", "{{Param.OutDir}}"]
                        }
                    }
                }
            }
        ]
    })
}

/// A word for a POSIX shell, single-quoted.
fn quoted(p: &Path) -> String {
    format!("'{}'", p.display().to_string().replace('\'', r"'\''"))
}

/// The Slurm scripts: an array job over the shards, the assemble job, and a submit script that
/// queues the assemble job to start once every array task has succeeded (`afterok`) and prints
/// both jobs' ids (`sbatch --parsable`), a line each.
pub struct Slurm {
    /// `shard.sbatch`: the array job, one task per shard, requeued after a preemption.
    pub shards: String,
    /// `assemble.sbatch`: the one assemble job.
    pub assemble: String,
    /// `submit.sh`: queues both, the assemble job `afterok` the whole array.
    pub submit: String,
}

/// `logs` as a filename pattern of an `#SBATCH --output` line, to be double-quoted there
/// (sbatch splits a directive at spaces outside quotes; checked with slurm-wlm 22.05). Such a
/// line cannot hold a double quote (it ends the quoted word), a backslash (sbatch's directive
/// parser takes it as an escape, and in a pattern it turns every replacement off, so that all
/// shards would log to one `shard-%a.log`) or a control character such as a newline (it ends
/// the line); a path with one is refused. A `%` is written `%%`, the pattern's literal percent
/// sign (sbatch(1), "filename pattern").
fn log_pattern(logs: &Path) -> Result<String> {
    let refuse = |what: &str| {
        Err(Error::InvalidInput(format!(
            "the Slurm log folder {logs:?} holds {what}, which an `#SBATCH --output` line cannot \
             take: move the job folder to a path without it"
        )))
    };
    let Some(text) = logs.to_str() else {
        return refuse("bytes that are not UTF-8");
    };
    if text.contains('"') {
        return refuse("a double quote (\")");
    }
    if text.contains('\\') {
        return refuse("a backslash (\\)");
    }
    if text.chars().any(char::is_control) {
        return refuse("a control character (a newline, a tab)");
    }
    Ok(text.replace('%', "%%"))
}

/// The Slurm scripts of `farm`, logging into `logs`; a log folder that an `#SBATCH` line cannot
/// name is refused ([`Error::InvalidInput`]).
pub fn slurm(farm: &Farm<'_>, logs: &Path) -> Result<Slurm> {
    let logs = log_pattern(logs)?;
    let bin = quoted(farm.stylecity);
    let job = quoted(farm.job);
    let shards = format!(
        "#!/bin/bash\n\
         #SBATCH --job-name=stylecity-shards\n\
         #SBATCH --array=0-{last}\n\
         #SBATCH --output=\"{logs}/shard-%a.log\"\n\
         # A preempted shard exits 5 after a checkpoint; requeued, it continues from there.\n\
         #SBATCH --requeue\n\
         set -euo pipefail\n\
         exec {bin} job run {job} --shard \"${{SLURM_ARRAY_TASK_ID:?set by sbatch --array}}\"\n",
        last = farm.shards.saturating_sub(1),
    );
    let assemble = format!(
        "#!/bin/bash\n\
         #SBATCH --job-name=stylecity-assemble\n\
         #SBATCH --output=\"{logs}/assemble.log\"\n\
         set -euo pipefail\n\
         exec {bin} job assemble {job} --out {out}\n",
        out = quoted(farm.out),
    );
    let submit = "#!/bin/bash\n\
         # Queues the shards as one array job and the assemble job after all of them.\n\
         set -euo pipefail\n\
         here=$(cd \"$(dirname \"$0\")\" && pwd)\n\
         array=$(sbatch --parsable \"$here/shard.sbatch\")\n\
         echo \"$array\"\n\
         # A failed shard cancels the assemble job instead of leaving it pending forever.\n\
         sbatch --parsable --dependency=afterok:\"${array%%;*}\" --kill-on-invalid-dep=yes \\\n\
           \"$here/assemble.sbatch\"\n"
        .to_string();
    Ok(Slurm {
        shards,
        assemble,
        submit,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_name_every_shard_and_the_dependency() {
        let farm = Farm {
            stylecity: Path::new("/opt/bin/stylecity"),
            job: Path::new("/farm/it's a job"),
            out: Path::new("/farm/out"),
            shards: 8,
        };
        let t = openjd(&farm);
        // Outside the job folder the output has no default: the specification allows none.
        assert!(t["parameterDefinitions"][2].get("default").is_none());
        let inside = Farm {
            out: Path::new("/farm/it's a job/assembled"),
            ..farm
        };
        assert_eq!(
            openjd(&inside)["parameterDefinitions"][2]["default"],
            "assembled"
        );
        assert_eq!(t["specificationVersion"], "jobtemplate-2023-09");
        let range = &t["steps"][0]["parameterSpace"]["taskParameterDefinitions"][0]["range"];
        assert_eq!(range, "0-7");
        assert_eq!(t["steps"][1]["dependencies"][0]["dependsOn"], "shards");
        let s = slurm(&farm, Path::new("/farm/it's a job/slurm")).unwrap();
        assert!(s.shards.contains("#SBATCH --array=0-7"), "{}", s.shards);
        // The quote in the path survives the shell.
        assert!(s.shards.contains(r"'/farm/it'\''s a job'"), "{}", s.shards);
        assert!(
            s.shards
                .contains("#SBATCH --output=\"/farm/it's a job/slurm/shard-%a.log\"\n"),
            "{}",
            s.shards
        );
        assert!(s.submit.contains("--dependency=afterok:"));
        assert!(s.submit.contains("--kill-on-invalid-dep=yes"));
    }

    #[test]
    fn slurm_refuses_a_log_folder_its_directives_cannot_name() {
        let farm = |job: &'static str| Farm {
            stylecity: Path::new("/opt/bin/stylecity"),
            job: Path::new(job),
            out: Path::new("/farm/out"),
            shards: 2,
        };
        for (job, what) in [
            ("/farm/a \"big\" job", "double quote"),
            ("/farm/a\\job", "backslash"),
            ("/farm/a\njob", "control character"),
        ] {
            let logs = Path::new(job).join("slurm");
            let err = slurm(&farm(job), &logs).err().expect(job).to_string();
            assert!(err.contains(what), "{err}");
            // The error names the path as written, escaped so that it is visible.
            assert!(err.contains(&format!("{logs:?}")), "{err}");
            assert!(err.contains("move the job folder"), "{err}");
        }
        // A percent sign is the pattern's own escape, not a replacement symbol.
        let s = slurm(&farm("/farm/100%job"), Path::new("/farm/100%job/slurm")).unwrap();
        assert!(
            s.shards
                .contains("#SBATCH --output=\"/farm/100%%job/slurm/shard-%a.log\"\n"),
            "{}",
            s.shards
        );
        assert!(s.assemble.contains("100%%job/slurm/assemble.log"));
        // In the shell words it stays itself.
        assert!(s.shards.contains("'/farm/100%job'"), "{}", s.shards);
    }
}
