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
