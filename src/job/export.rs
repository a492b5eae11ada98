//! Farm templates of a planned job: an Open Job Description template (specification
//! `jobtemplate-2023-09`, which AWS Deadline Cloud runs and `openjd run` runs locally) and Slurm
//! batch scripts. Both run the same two stages: `job run --shard K` for every shard as
//! independent tasks, then `job assemble` once all of them have succeeded.

use std::path::Path;

use serde_json::{json, Value};

/// What a template runs: the binary, the job folder and the assembled output, all absolute.
#[derive(Clone, Copy)]
pub struct Farm<'a> {
    pub stylecity: &'a Path,
    pub job: &'a Path,
    pub out: &'a Path,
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
    pub shards: String,
    pub assemble: String,
    pub submit: String,
}

/// `logs` is double-quoted in the `#SBATCH` lines: sbatch splits a directive at spaces outside
/// quotes (checked with slurm-wlm 22.05).
pub fn slurm(farm: &Farm<'_>, logs: &Path) -> Slurm {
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
        logs = logs.display(),
    );
    let assemble = format!(
        "#!/bin/bash\n\
         #SBATCH --job-name=stylecity-assemble\n\
         #SBATCH --output=\"{logs}/assemble.log\"\n\
         set -euo pipefail\n\
         exec {bin} job assemble {job} --out {out}\n",
        logs = logs.display(),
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
    Slurm {
        shards,
        assemble,
        submit,
    }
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
        let s = slurm(&farm, Path::new("/farm/it's a job/slurm"));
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
}
