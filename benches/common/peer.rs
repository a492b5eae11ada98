//! The benches' peer: a JAX script in `benches/peers/` doing the same work, run as a subprocess
//! in the same run (`benches/peers/setup.sh` installs JAX), so that every figure comes with the
//! peer's, measured in one sitting.

use std::path::Path;
use std::process::Command;

/// One `key=value` line of the peer's output.
pub struct Line(Vec<(String, String)>);

impl Line {
    pub fn get(&self, key: &str) -> Option<&str> {
        self.0
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    /// Whether the line carries every one of `pairs`.
    pub fn matches(&self, pairs: &[(&str, &str)]) -> bool {
        pairs.iter().all(|&(k, v)| self.get(k) == Some(v))
    }
}

/// Runs `benches/peers/<script>` with `args`; its lines, or why there are none.
pub fn run(script: &str, args: &[String]) -> Result<Vec<Line>, String> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("benches/peers")
        .join(script);
    let out = Command::new("python3")
        .arg(&path)
        .args(args)
        .output()
        .map_err(|e| format!("python3_not_runnable({})", e.kind()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().last().unwrap_or("").replace(' ', "_");
        return Err(format!("peer_failed({}:{last})", out.status));
    }
    let lines: Vec<Line> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| {
            Line(
                l.split_whitespace()
                    .filter_map(|kv| kv.split_once('='))
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect(),
            )
        })
        .collect();
    if let Some(reason) = lines
        .iter()
        .find(|l| l.get("peer") == Some("unavailable"))
        .and_then(|l| l.get("reason"))
    {
        return Err(reason.to_string());
    }
    Ok(lines)
}

/// The `key=value` tail of a figure: the peer's name, its figure and ours over its as `ratio`
/// (both as speeds: more is faster), or `peer=unavailable reason=...`.
pub fn report(
    peer: &Result<Vec<Line>, String>,
    pairs: &[(&str, &str)],
    key: &str,
    ours: f64,
    higher_is_faster: bool,
) -> String {
    let lines = match peer {
        Ok(lines) => lines,
        Err(reason) => return format!("peer=unavailable reason={reason}"),
    };
    let theirs = lines
        .iter()
        .find(|l| l.matches(pairs))
        .and_then(|l| Some((l.get("peer")?, l.get(key)?.parse::<f64>().ok()?)));
    match theirs {
        Some((name, theirs)) => {
            let ratio = if higher_is_faster {
                ours / theirs
            } else {
                theirs / ours
            };
            format!("peer={name} peer_{key}={theirs} ratio={ratio:.3}")
        }
        None => "peer=unavailable reason=no_matching_line".to_string(),
    }
}
