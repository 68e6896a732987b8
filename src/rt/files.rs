//! Files the appliance writes while it runs (the reference a re-reference
//! teaches, the reports): written whole or not at all, so a crash or a power
//! cut mid-write never leaves half a file where a reader or the next start
//! looks for it.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Write `bytes` to `path` through a temporary file beside it: write, fsync,
/// rename over `path`, fsync the folder (so the rename itself survives a
/// power cut). On an error `path` keeps what it held and the temporary file
/// is removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temporary_beside(path);
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
        return written;
    }
    // The rename is an entry of the folder: make it durable too (best effort
    // where a folder cannot be opened for syncing).
    let folder = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if let Ok(d) = std::fs::File::open(folder) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// `.NAME.partial` in the same folder (a rename only replaces atomically
/// within one file system).
fn temporary_beside(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.partial"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_is_replaced_whole_and_nothing_is_left_beside_it() {
        let dir = std::env::temp_dir().join(format!("tiltcam-atomic-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("reference.tkf");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second, longer").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second, longer");
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["reference.tkf"], "no temporary file left");
        // A write that cannot finish (the target is a folder) leaves the old file and no temporary.
        let folder = dir.join("sub");
        std::fs::create_dir_all(folder.join("x")).unwrap();
        assert!(write_atomic(&folder, b"nope").is_err());
        assert!(folder.is_dir() && !dir.join(".sub.partial").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
