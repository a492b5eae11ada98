//! Measured kernel choices. Where a device has more than one kernel for the same work (the VGG's
//! direct and Winograd convolutions), the first run on a device times each on the work's shape
//! and keeps the fastest. The choices are cached in one JSON file per device and driver, so
//! that later runs, and a resumed one, take the same kernels without measuring again.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gpu::{Context, DeviceInfo, Recorder};

/// One work shape's measured choice.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Choice {
    /// The fastest candidate, the one that runs.
    pub kernel: String,
    /// Each candidate's time in milliseconds, as measured.
    pub ms: BTreeMap<String, f64>,
    /// The candidates' build the times are of (a checksum the caller gives): a choice of
    /// another build is measured again, and replaced.
    #[serde(default)]
    pub build: String,
}

/// What the cache file holds: the device and driver it was measured on, which its name also
/// encodes, and the choices by work key.
#[derive(Serialize, Deserialize)]
struct CacheFile {
    device: String,
    driver: String,
    choices: BTreeMap<String, Choice>,
}

/// The measured choices of one device and driver, read from and written to their cache file.
pub struct Tuning {
    path: PathBuf,
    device: String,
    driver: String,
    choices: Mutex<BTreeMap<String, Choice>>,
    /// Whether a write failed already, so that a read-only folder is warned about once.
    write_failed: AtomicBool,
    /// The keys whose measuring failed this run, which their fallbacks run until it ends.
    failed: Mutex<BTreeSet<String>>,
}

/// Held while a cache file is read, merged and replaced: two contexts of one process on the
/// same device would otherwise share the temporary file's name.
static WRITING: Mutex<()> = Mutex::new(());

impl Tuning {
    /// The choices cached in `dir` for `info`'s device and driver. A missing file is an empty
    /// cache; an unreadable or corrupt one is warned about and measured again (its choices are
    /// only ever a speed-up), and replaced at the next choice.
    pub fn open(dir: &Path, info: &DeviceInfo) -> Tuning {
        let device = format!(
            "{} ({:04x}:{:04x})",
            info.name, info.vendor_id, info.device_id
        );
        let driver = format!(
            "{} {} (Vulkan {})",
            info.driver_name, info.driver_info, info.api_version
        );
        Self::at(dir, device, driver)
    }

    /// [`Tuning::open`] of the device and driver so described.
    fn at(dir: &Path, device: String, driver: String) -> Tuning {
        // The name keeps what a person can read of the device, and a checksum of the rest.
        let words: Vec<&str> = (device.split(|c: char| !c.is_ascii_alphanumeric()))
            .filter(|w| !w.is_empty())
            .collect();
        let readable: String = words.join("-").chars().take(48).collect();
        let sum = crc32fast::hash(format!("{device}\n{driver}").as_bytes());
        let path = dir.join(format!("{readable}-{sum:08x}.json"));
        let choices = match read(&path) {
            Ok(file) if file.device == device && file.driver == driver => file.choices,
            Ok(_) => {
                log::warn!(
                    "kernel tuning cache {} is of another device or driver; measuring again",
                    path.display()
                );
                BTreeMap::new()
            }
            Err(e) => {
                let missing = matches!(&e, Error::Io { source, .. }
                    if source.kind() == std::io::ErrorKind::NotFound);
                if !missing {
                    log::warn!("{e}; measuring the kernels again");
                }
                BTreeMap::new()
            }
        };
        Tuning {
            path,
            device,
            driver,
            choices: Mutex::new(choices),
            write_failed: AtomicBool::new(false),
            failed: Mutex::new(BTreeSet::new()),
        }
    }

    /// The choices, whatever panicked while they were held: they are only ever a cache.
    fn lock(&self) -> MutexGuard<'_, BTreeMap<String, Choice>> {
        self.choices.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The cache file this device's choices are read from and written to.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The choices known so far, by work key.
    pub fn choices(&self) -> BTreeMap<String, Choice> {
        self.lock().clone()
    }

    /// The kernel for the work `key`: the cached choice if it is one of `candidates` and of
    /// their `build`, else the fastest of them as `time` measures them (milliseconds),
    /// remembered and written to the cache file at once (a failed write is warned about once,
    /// and the choices kept for this run). A single candidate is returned unmeasured. Where
    /// measuring fails (an error, or a time that is not a finite non-negative number),
    /// `fallback` (one of the candidates) runs it: warned about once, and kept for the rest of
    /// the run, not cached.
    pub fn choose(
        &self,
        key: &str,
        build: &str,
        candidates: &[&str],
        fallback: &str,
        mut time: impl FnMut(&str) -> Result<f64>,
    ) -> Result<String> {
        if !candidates.contains(&fallback) {
            return Err(Error::InvalidInput(format!(
                "{key}: the fallback {fallback:?} is not one of the kernels {candidates:?}"
            )));
        }
        if candidates.len() == 1 {
            return Ok(fallback.to_string());
        }
        // Held while measuring, so that two threads asking for the same key measure it once.
        let mut choices = self.lock();
        if let Some(c) = choices
            .get(key)
            .filter(|c| c.build == build && candidates.contains(&c.kernel.as_str()))
        {
            return Ok(c.kernel.clone());
        }
        let mut failed = self.failed.lock().unwrap_or_else(PoisonError::into_inner);
        if failed.contains(key) {
            return Ok(fallback.to_string());
        }
        let mut ms = BTreeMap::new();
        for &c in candidates {
            let why = match time(c) {
                Ok(t) if t.is_finite() && t >= 0.0 => {
                    ms.insert(c.to_string(), t);
                    continue;
                }
                Ok(t) => format!("timed at {t} ms"),
                Err(e) => e.to_string(),
            };
            log::warn!("{key}: measuring {c} failed ({why}); {fallback} runs it this run");
            failed.insert(key.to_string());
            return Ok(fallback.to_string());
        }
        let kernel = (ms.iter())
            .min_by(|a, b| a.1.total_cmp(b.1))
            .map(|(k, _)| k.clone())
            .unwrap_or_default();
        let times: Vec<String> = ms.iter().map(|(k, t)| format!("{k} {t:.2} ms")).collect();
        log::info!("tuned {key}: {kernel} ({})", times.join(", "));
        choices.insert(
            key.to_string(),
            Choice {
                kernel: kernel.clone(),
                ms,
                build: build.to_string(),
            },
        );
        if let Err(e) = self.write(&choices) {
            if !self.write_failed.swap(true, Ordering::SeqCst) {
                log::warn!(
                    "{e}: the kernel choices this run measures are not cached (the CLI's \
                     STYLECITY_TUNING names another folder)"
                );
            }
        }
        Ok(kernel)
    }

    /// Writes `choices` over what the file holds now, so that a process keeps the choices
    /// others wrote since it opened the file. Processes are not locked out of each other: of
    /// two writing at once, the last replaces the other's new choices, which are then measured
    /// again by a later run.
    fn write(&self, choices: &BTreeMap<String, Choice>) -> Result<()> {
        let _writing = WRITING.lock().unwrap_or_else(PoisonError::into_inner);
        let mut file = match read(&self.path) {
            Ok(f) if f.device == self.device && f.driver == self.driver => f,
            _ => CacheFile {
                device: self.device.clone(),
                driver: self.driver.clone(),
                choices: BTreeMap::new(),
            },
        };
        file.choices
            .extend(choices.iter().map(|(k, c)| (k.clone(), c.clone())));
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        crate::io::write_atomic(&self.path, |w| {
            serde_json::to_writer_pretty(&mut *w, &file).map_err(std::io::Error::other)
        })
    }
}

fn read(path: &Path) -> Result<CacheFile> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| {
        Error::InvalidInput(format!(
            "kernel tuning cache {} is corrupt: {e}",
            path.display()
        ))
    })
}

/// Milliseconds `record`'s work takes on `ctx`'s device, submit to fence: the fastest of two
/// submissions after one that is not counted, which compiles the pipelines (lavapipe compiles
/// at the first dispatch) and warms the caches.
/// The profiler neither times nor counts these submissions ([`crate::gpu::profiler`]).
pub fn time_submission(
    ctx: &Arc<Context>,
    mut record: impl FnMut(&mut Recorder<'_>) -> Result<()>,
) -> Result<f64> {
    ctx.profiler().paused(|| {
        ctx.submit(&mut record)?;
        let mut best = f64::INFINITY;
        for _ in 0..2 {
            let started = Instant::now();
            ctx.submit(&mut record)?;
            best = best.min(started.elapsed().as_secs_f64() * 1e3);
        }
        Ok(best)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open(dir: &Path, driver: &str) -> Tuning {
        Tuning::at(
            dir,
            "llvmpipe (LLVM 15.0.6, 256 bits)".into(),
            driver.into(),
        )
    }

    #[test]
    fn the_fastest_is_kept_cached_and_read_back_without_measuring() {
        let dir = tempfile::tempdir().unwrap();
        let t = open(dir.path(), "Mesa 25.0.7");
        let times = [("direct", 30.0), ("winograd2", 12.5), ("winograd4", 20.0)];
        let mut measured = Vec::new();
        let got = t
            .choose(
                "conv 64>64 1x32x32",
                "b1",
                &["direct", "winograd2", "winograd4"],
                "winograd4",
                |c| {
                    measured.push(c.to_string());
                    Ok(times.iter().find(|(k, _)| *k == c).unwrap().1)
                },
            )
            .unwrap();
        assert_eq!(got, "winograd2");
        assert_eq!(measured, ["direct", "winograd2", "winograd4"]);
        // A single candidate is not measured.
        let one = t
            .choose("conv 3>64", "b1", &["direct"], "direct", |_| {
                panic!("measured")
            })
            .unwrap();
        assert_eq!(one, "direct");

        // Another process on the same device and driver reads the choice and measures nothing.
        let again = open(dir.path(), "Mesa 25.0.7");
        assert_eq!(again.path(), t.path());
        let c = &again.choices()["conv 64>64 1x32x32"];
        assert_eq!(c.kernel, "winograd2");
        assert_eq!(c.ms["direct"], 30.0);
        let cands = ["direct", "winograd2", "winograd4"];
        let got = again.choose("conv 64>64 1x32x32", "b1", &cands, "direct", |_| {
            panic!("measured")
        });
        assert_eq!(got.unwrap(), "winograd2");
        // A cached kernel that is no longer a candidate is measured again.
        let got = again.choose(
            "conv 64>64 1x32x32",
            "b1",
            &["direct", "winograd4"],
            "winograd4",
            |c| Ok(if c == "direct" { 1.0 } else { 2.0 }),
        );
        assert_eq!(got.unwrap(), "direct");
        // A choice of another build is measured again, and replaced: one entry per key.
        let got = again.choose("conv 64>64 1x32x32", "b2", &cands, "direct", |c| {
            Ok(if c == "winograd4" { 1.0 } else { 2.0 })
        });
        assert_eq!(got.unwrap(), "winograd4");
        let c = &open(dir.path(), "Mesa 25.0.7").choices()["conv 64>64 1x32x32"];
        assert_eq!((c.kernel.as_str(), c.build.as_str()), ("winograd4", "b2"));
        assert_eq!(again.choices().len(), 1);

        // Another driver has its own file, and measures.
        let other = open(dir.path(), "Mesa 25.2.1");
        assert_ne!(other.path(), t.path());
        assert!(other.choices().is_empty());
    }

    #[test]
    fn a_corrupt_cache_is_measured_again_and_a_failed_measurement_falls_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = open(dir.path(), "Mesa").path().to_path_buf();
        std::fs::write(&path, b"{\"device\": 3").unwrap();
        let t = open(dir.path(), "Mesa");
        assert!(t.choices().is_empty());
        let got = t.choose("k", "b1", &["a", "b"], "a", |c| {
            Ok(if c == "a" { 2.0 } else { 1.0 })
        });
        assert_eq!(got.unwrap(), "b");
        assert_eq!(open(dir.path(), "Mesa").choices()["k"].kernel, "b");

        // A NaN time, or an error, gives the fallback, which runs the key for the rest of the
        // run without measuring again, and is not cached.
        let got = t.choose("nan", "b1", &["a", "b"], "b", |_| Ok(f64::NAN));
        assert_eq!(got.unwrap(), "b");
        let got = t.choose("nan", "b1", &["a", "b"], "b", |_| panic!("measured again"));
        assert_eq!(got.unwrap(), "b");
        let got = t.choose("oom", "b1", &["a", "b"], "a", |c| match c {
            "a" => Ok(1.0),
            _ => Err(Error::InvalidInput("out of device memory".into())),
        });
        assert_eq!(got.unwrap(), "a");
        assert!(!t.choices().contains_key("nan") && !t.choices().contains_key("oom"));
        assert!(!open(dir.path(), "Mesa").choices().contains_key("nan"));
        // No candidates, or a fallback that is not one, are refused.
        assert!(t.choose("none", "b1", &[], "a", |_| Ok(1.0)).is_err());
        assert!(t.choose("k2", "b1", &["a", "b"], "c", |_| Ok(1.0)).is_err());
    }
}
