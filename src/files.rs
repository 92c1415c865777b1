//! Reading input files safely: only regular files, only up to a stated size, and — for the files
//! a scenario references — only inside the scenario's own folder.
//!
//! Owns the rules every reader of user-supplied paths follows (`docs/scenario-format.md`,
//! "Resource limits"): a device, a FIFO or a directory is refused before a byte is read (reading
//! `/dev/zero` would never end); a file larger than its bound is refused by its size, and read
//! through a bounded reader so a file that grows while it is read cannot exceed the bound either;
//! a path a scenario names is relative, has no `..` and resolves (symbolic links followed) to a
//! file below the scenario's folder, so a scenario from someone else cannot read files elsewhere
//! and attach them to its log. Errors are reasons for the caller to attach to its key.

use std::io::Read;
use std::path::{Component, Path, PathBuf};

/// Largest scenario, profile CSV or samples CSV read: 2 GiB (a ten-hour 100 Hz trajectory in
/// text is ≈ 1 GB).
pub const MAX_TEXT_BYTES: u64 = 2 << 30;

/// Largest log read: 16 GiB (logs are read into memory whole).
pub const MAX_LOG_BYTES: u64 = 16 << 30;

fn size_text(bytes: u64) -> String {
    const GIB: f64 = (1u64 << 30) as f64;
    const MIB: f64 = (1u64 << 20) as f64;
    let b = bytes as f64;
    if b >= GIB {
        format!("{:.1} GiB", b / GIB)
    } else {
        format!("{:.1} MiB", b / MIB)
    }
}

/// Refuses anything but a regular file (after following symbolic links) and a file above
/// `limit` bytes.
///
/// # Errors
/// The reason, naming what the path is and the bound.
pub fn check_regular(path: &Path, limit: u64) -> Result<u64, String> {
    let meta = std::fs::metadata(path).map_err(|e| format!("cannot be read: {e}"))?;
    let ft = meta.file_type();
    if !ft.is_file() {
        let what = if ft.is_dir() {
            "a directory"
        } else {
            "not a regular file (a device, a FIFO or a socket)"
        };
        return Err(format!("is {what}; only regular files are read"));
    }
    if meta.len() > limit {
        return Err(format!(
            "is {} ({} bytes), above the bound of {} for this kind of file",
            size_text(meta.len()),
            meta.len(),
            size_text(limit)
        ));
    }
    Ok(meta.len())
}

/// The bytes of the regular file `path`, at most `limit` of them.
///
/// # Errors
/// As [`check_regular`], a read error, or a file that grew past the bound while being read.
pub fn read_regular(path: &Path, limit: u64) -> Result<Vec<u8>, String> {
    let len = check_regular(path, limit)?;
    let file = std::fs::File::open(path).map_err(|e| format!("cannot be read: {e}"))?;
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("cannot be read: {e}"))?;
    if bytes.len() as u64 > limit {
        return Err(format!(
            "grew above the bound of {} while it was read",
            size_text(limit)
        ));
    }
    Ok(bytes)
}

/// The path of `name`, a file a scenario in folder `base` references: relative, without `..`,
/// and resolving (links followed) to a file inside `base`.
///
/// # Errors
/// The reason: an absolute path, a `..`, a path that leaves the folder through a link, or one
/// that does not exist.
pub fn inside(base: &Path, name: &str) -> Result<PathBuf, String> {
    let rel = Path::new(name);
    for c in rel.components() {
        match c {
            Component::Normal(_) | Component::CurDir => {}
            Component::ParentDir => {
                return Err(format!(
                    "{name:?} contains `..`: a scenario reads only files in its own folder and \
                     below it"
                ));
            }
            Component::RootDir | Component::Prefix(_) => {
                return Err(format!(
                    "{name:?} must be a path relative to the scenario file"
                ));
            }
        }
    }
    let base_real = std::fs::canonicalize(if base.as_os_str().is_empty() {
        Path::new(".")
    } else {
        base
    })
    .map_err(|e| format!("cannot resolve the scenario's folder: {e}"))?;
    let full = base_real.join(rel);
    let real = std::fs::canonicalize(&full).map_err(|e| format!("cannot read {name:?}: {e}"))?;
    if !real.starts_with(&base_real) {
        return Err(format!(
            "{name:?} leads out of the scenario's folder (through a symbolic link): a scenario \
             reads only files in its own folder and below it"
        ));
    }
    Ok(real)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_directories_escapes_and_sizes_are_refused() {
        let dir = std::env::temp_dir().join(format!("truthsim-files-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        std::fs::write(dir.join("sub/a.csv"), b"t,x\n0,1\n").unwrap();
        std::fs::write(dir.join("outside.csv"), b"t,x\n").unwrap();
        let sub = dir.join("sub");
        assert!(inside(&sub, "a.csv").is_ok());
        assert!(inside(&sub, "./a.csv").is_ok());
        assert!(inside(&sub, "../outside.csv").unwrap_err().contains(".."));
        assert!(inside(&sub, "/etc/passwd").is_err());
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(dir.join("outside.csv"), sub.join("link.csv")).unwrap();
            assert!(inside(&sub, "link.csv").unwrap_err().contains("leads out"));
            let e = read_regular(Path::new("/dev/zero"), MAX_TEXT_BYTES).unwrap_err();
            assert!(e.contains("not a regular file"), "{e}");
        }
        assert!(
            read_regular(&sub, MAX_TEXT_BYTES)
                .unwrap_err()
                .contains("directory")
        );
        let e = read_regular(&sub.join("a.csv"), 4).unwrap_err();
        assert!(e.contains("above the bound"), "{e}");
        assert_eq!(
            read_regular(&sub.join("a.csv"), 100).unwrap(),
            b"t,x\n0,1\n"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
