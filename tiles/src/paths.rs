//! URI resolution confined to a scene folder, and atomic file writes.

use crate::error::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Decodes `%XX` escapes. Invalid escapes are kept literally, as browsers do.
fn percent_decode(s: &str) -> String {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' && i + 2 < bytes.len() {
            let hex = |b: u8| (b as char).to_digit(16);
            if let (Some(h), Some(l)) = (hex(bytes[i + 1]), hex(bytes[i + 2])) {
                out.push((h * 16 + l) as u8);
                i += 3;
                continue;
            }
        }
        out.push(bytes[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// Resolves `uri`, found in a file at `base` (a path relative to the scene root, using `/`), to a
/// normalised path relative to the root. Refuses anything that could point outside the root, so
/// that neither reading nor writing ever follows it.
pub fn resolve(base: &str, uri: &str, what: &str) -> Result<String> {
    let unsafe_path = || Error::UnsafePath {
        what: what.to_string(),
        uri: uri.to_string(),
    };
    // Query strings and fragments are for web servers, not for files.
    let trimmed = uri.split(['?', '#']).next().unwrap_or("");
    let decoded = percent_decode(trimmed);
    if decoded.is_empty() {
        return Err(Error::malformed(what, "empty URI"));
    }
    let has_scheme = decoded
        .split_once(':')
        .is_some_and(|(scheme, _)| !scheme.is_empty() && !scheme.contains('/'));
    if decoded.starts_with('/') || decoded.starts_with('\\') || has_scheme || decoded.contains('\0')
    {
        return Err(unsafe_path());
    }
    let mut parts: Vec<&str> = base.split('/').filter(|p| !p.is_empty()).collect();
    // `base` names a file: its folder is the starting point.
    parts.pop();
    for part in decoded.split(['/', '\\']) {
        match part {
            "" | "." => {}
            ".." => {
                if parts.pop().is_none() {
                    return Err(unsafe_path());
                }
            }
            p => parts.push(p),
        }
    }
    if parts.is_empty() {
        return Err(unsafe_path());
    }
    Ok(parts.join("/"))
}

/// Joins a path from [`resolve`] onto a root folder.
pub fn join(root: &Path, rel: &str) -> PathBuf {
    let mut p = root.to_path_buf();
    for part in rel.split('/') {
        p.push(part);
    }
    p
}

pub fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// [`read`] of a file that `what` names, where a missing file is the naming file's fault: its
/// error says so (`why` says which reference), and other failures stay I/O errors, the
/// environment's.
pub fn read_named(path: &Path, what: &str, why: impl FnOnce() -> String) -> Result<Vec<u8>> {
    read(path).map_err(|e| match e {
        Error::Io { ref source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
            Error::malformed(what, format!("{} cannot be read: {e}", why()))
        }
        other => other,
    })
}

/// `.NAME.SUFFIX` beside the folder `dir`: where a whole tree is written before it takes
/// `dir`'s place ([`replace_dir`]).
pub fn beside(dir: &Path, suffix: &str) -> Result<PathBuf> {
    let name = dir
        .file_name()
        .ok_or_else(|| Error::malformed(dir.display().to_string(), "is not a folder name"))?;
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Ok(parent.join(format!(".{}.{suffix}", name.to_string_lossy())))
}

/// Removes whatever `path` names, without following a symbolic link: a folder with all it
/// holds, a file, a link; nothing if there is nothing.
pub fn remove_any(path: &Path) -> Result<()> {
    let removed = match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() => std::fs::remove_dir_all(path),
        Ok(_) => std::fs::remove_file(path),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e),
    };
    removed.map_err(|e| Error::io(path, e))
}

/// Puts the complete folder `partial` in `dir`'s place, so that `dir` names the old tree or the
/// new one, each whole. On Linux the two are exchanged in one step (`renameat2`'s
/// `RENAME_EXCHANGE`) and the old tree, now at `partial`, removed. Elsewhere, or on a file
/// system that cannot exchange, the old `dir` steps aside to `.NAME.old` first and is removed
/// after (for the instant between the two renames `dir` names nothing); a leftover
/// `.NAME.old` of a crash is removed first. A symbolic link at `dir` is refused: the swap would
/// replace the link, not the folder it names.
pub fn replace_dir(partial: &Path, dir: &Path) -> Result<()> {
    refuse_link(dir)?;
    let old = beside(dir, "old")?;
    remove_any(&old)?;
    match std::fs::symlink_metadata(dir) {
        Ok(m) if m.is_dir() && exchange(partial, dir) => return remove_any(partial),
        Ok(_) => std::fs::rename(dir, &old).map_err(|e| Error::io(dir, e))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(Error::io(dir, e)),
    }
    std::fs::rename(partial, dir).map_err(|e| Error::io(dir, e))?;
    remove_any(&old)
}

/// Errors if `dir` is a symbolic link: a folder replaced whole would replace the link, not the
/// folder it names.
pub fn refuse_link(dir: &Path) -> Result<()> {
    if std::fs::symlink_metadata(dir).is_ok_and(|m| m.file_type().is_symlink()) {
        return Err(Error::malformed(
            dir.display().to_string(),
            "is a symbolic link; give the folder it names as the output instead",
        ));
    }
    Ok(())
}

/// Exchanges the folders `a` and `b` in one step; false where the system or its file system
/// cannot (the caller then renames twice).
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| std::ffi::CString::new(p.as_os_str().as_bytes()).ok();
    let (Some(a), Some(b)) = (c(a), c(b)) else {
        return false;
    };
    // SAFETY: both are NUL-terminated paths that outlive the call, relative to the working
    // folder (AT_FDCWD), as renameat2(2) takes them.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            a.as_ptr(),
            libc::AT_FDCWD,
            b.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    rc == 0
}

#[cfg(not(target_os = "linux"))]
fn exchange(_: &Path, _: &Path) -> bool {
    false
}

/// Creates `path`'s folder, then writes `bytes` through [`write_atomic_with`].
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    write_atomic_with(path, |w| w.write_all(bytes)).map_err(|e| Error::io(path, e))
}

/// Writes through `write` into a temporary file beside `path`, syncs it, then renames it over
/// `path`, so that readers never see a half-written file and a crash leaves the old one. This is
/// the one atomic write of the workspace; each crate wraps its `io::Error` with the path.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path.file_name().ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a file path (it has no file name)",
        )
    })?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let mut w = BufWriter::new(File::create(&tmp)?);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolve_stays_inside() {
        assert_eq!(
            resolve("tileset.json", "a/b.b3dm", "t").unwrap(),
            "a/b.b3dm"
        );
        assert_eq!(resolve("sub/t.json", "../c.glb", "t").unwrap(), "c.glb");
        assert_eq!(resolve("t.json", "a%20b.glb?v=2", "t").unwrap(), "a b.glb");
        for bad in [
            "../x.glb",
            "/etc/passwd",
            "http://h/x.glb",
            "file:///x",
            "a/../../x",
            "%2e%2e/x",
            "C:\\x",
        ] {
            assert!(
                matches!(resolve("t.json", bad, "t"), Err(Error::UnsafePath { .. })),
                "{bad}"
            );
        }
    }
}
