//! Crash-safe file writes: the bytes go to a temporary file beside the target, which is
//! flushed to the disk (`fsync`) and renamed over the target; the folder is then synced so
//! that the rename itself survives a power cut. A reader sees the old file or the new one,
//! never a part: a process killed mid-write (SIGKILL) leaves the previous file intact and at
//! most a `*.partial` temporary beside it, which the next write replaces.
//!
//! Written by hand: the standard library has the three calls, and the crates that wrap them
//! (`tempfile::persist`, `atomicwrites`) add nothing this needs.

use std::io::Write;
use std::path::{Path, PathBuf};

/// The temporary file a write of `path` goes through: `path` with `.partial` appended to its
/// name (`map.sspmap` → `map.sspmap.partial`).
pub fn partial_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    path.with_file_name(name)
}

/// Writes `bytes` to `path` atomically (see the module doc). A write that fails (a full
/// disk, a quota) removes its temporary: the previous file stays, and nothing half-written is
/// left beside it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = partial_path(path);
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        // Syncing a folder is not possible everywhere (it is on Linux); the data is safe
        // already, only the rename's durability depends on it.
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_the_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("map.sspmap");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert!(!partial_path(&p).exists());
        assert_eq!(partial_path(&p).file_name().unwrap(), "map.sspmap.partial");
        // A stale temporary from a killed write is replaced, the target untouched until the
        // rename.
        std::fs::write(partial_path(&p), b"half of a").unwrap();
        write_atomic(&p, b"third").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"third");
        // A folder that does not exist is an error, not a panic.
        assert!(write_atomic(&dir.path().join("no/such/dir/f"), b"x").is_err());
        // A full disk (`/dev/full` refuses every write): an error, and no temporary left.
        if Path::new("/dev/full").exists() {
            let full = Path::new("/dev/full");
            // The temporary of /dev/full would be /dev/full.partial: not writable here, so
            // check through a target whose temporary is /dev/full itself, via a link.
            let link_dir = tempfile::tempdir().unwrap();
            let target = link_dir.path().join("t");
            std::os::unix::fs::symlink(full, partial_path(&target)).unwrap();
            let e = write_atomic(&target, &[0u8; 4096]).unwrap_err();
            assert_eq!(e.raw_os_error(), Some(28), "{e}"); // ENOSPC
            assert!(!target.exists());
            assert!(std::fs::symlink_metadata(partial_path(&target)).is_err());
        }
    }
}
