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
