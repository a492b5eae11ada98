//! File output helpers shared by every command that writes results.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use crate::error::{Error, Result};

/// Writes through `write` atomically (see [`stylecity_tiles::paths::write_atomic_with`]): readers
/// never see a half-written output and a crash leaves the old file.
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<()> {
    stylecity_tiles::paths::write_atomic_with(path, write).map_err(|e| Error::io(path, e))
}

/// Makes `to` name the file `from` names, atomically: a hard link (no copy of a large file)
/// made under a temporary name and renamed, or where the file system has no hard links a copy
/// written as [`write_atomic`] writes.
pub fn link_atomic(from: &Path, to: &Path) -> Result<()> {
    let mut tmp = to.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let _ = std::fs::remove_file(&tmp);
    if std::fs::hard_link(from, &tmp).is_ok() {
        return std::fs::rename(&tmp, to).map_err(|e| Error::io(to, e));
    }
    let mut source = File::open(from).map_err(|e| Error::io(from, e))?;
    write_atomic(to, |w| std::io::copy(&mut source, w).map(drop))
}

/// An exclusive claim on a piece of work (a shard, a run's output folder), held until dropped.
/// It is an advisory lock (`flock`) on a file, which the operating system releases when the
/// process ends however it ends, so a killed run leaves no stale claim.
#[derive(Debug)]
pub struct WorkLock {
    _file: File,
}

/// Claims the work that the lock file `path` stands for (creating the file and its folder),
/// or fails with [`Error::Busy`], naming `what` and the holder's process id, when another
/// process holds it. Two runs of one shard on a farm (a requeue while the first still runs)
/// would otherwise write the same files.
pub fn lock(path: &Path, what: &str) -> Result<WorkLock> {
    use std::io::{Read, Seek, Write};
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = match holder.trim() {
                "" => String::new(),
                pid => format!(" (process {pid})"),
            };
            return Err(Error::Busy(format!(
                "{what} is being run by another process{holder}, which holds {}: nothing was \
                 changed; run it again once that one has ended",
                path.display()
            )));
        }
        // Some cluster file systems keep no locks (NFS mounted `nolock`, Lustre without
        // `flock`): the work goes on unguarded, as it did before there was a lock.
        Err(std::fs::TryLockError::Error(e)) if lockless(&e) => {
            log::warn!(
                "{}: this file system takes no locks ({e}), so nothing stops a second run of \
                 {what}",
                path.display()
            );
            return Ok(WorkLock { _file: file });
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(Error::io(path, e)),
    }
    // The holder's id, for the message above; the lock does not depend on it.
    let pid = std::process::id().to_string();
    let written = file
        .set_len(0)
        .and_then(|()| file.rewind())
        .and_then(|()| file.write_all(pid.as_bytes()));
    written.map_err(|e| Error::io(path, e))?;
    Ok(WorkLock { _file: file })
}

/// Whether `e` says that the file system does not do locks at all (ENOLCK, ENOSYS, EOPNOTSUPP
/// on Linux), rather than that this lock failed.
fn lockless(e: &std::io::Error) -> bool {
    e.kind() == std::io::ErrorKind::Unsupported || matches!(e.raw_os_error(), Some(37 | 38 | 95))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_lock_refuses_a_second_claim_until_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/.lock");
        let held = lock(&path, "shard 3").unwrap();
        // flock belongs to the open file, so a second open in this process is refused too.
        let err = lock(&path, "shard 3").unwrap_err();
        assert_eq!(err.category(), crate::error::Category::Busy);
        let msg = err.to_string();
        let pid = format!("process {}", std::process::id());
        assert!(msg.contains("shard 3") && msg.contains(&pid), "{msg}");
        drop(held);
        lock(&path, "shard 3").unwrap();
    }
}
