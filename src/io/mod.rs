//! Files odgpu writes and reads: images (`image`), depth maps (`depth_files`), camera and LiDAR
//! calibration (`calib`), and the temporary-file-and-rename rule every writer follows.

pub mod calib;
pub mod depth_files;
pub mod image;

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};

/// Writes `bytes` to `path` through `path.tmp-<pid>` and a rename, so a crash or a full disk
/// never leaves a half-written file under the final name, and an existing file is replaced whole.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_together(&[(path, bytes)])
}

/// Writes several files that belong together (a checkpoint and its optimiser state): every
/// temporary file is written and synced before any is renamed into place, so a write that fails
/// (a full disk) replaces none of them and the previous set stays whole. (A crash between two of
/// the renames can still leave a mixed set; the reader must check they agree.)
pub fn write_atomic_together(files: &[(&Path, &[u8])]) -> Result<()> {
    let mut written = Vec::new();
    let result = (|| -> Result<()> {
        for &(path, bytes) in files {
            let name = path.file_name().with_context(|| format!("{}: not a file path", path.display()))?;
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                if !dir.is_dir() {
                    anyhow::bail!("cannot write {}: the folder {} does not exist", path.display(), dir.display());
                }
            }
            let tmp = path.with_file_name(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
            written.push(tmp.clone());
            (|| -> std::io::Result<()> {
                let mut f = std::fs::File::create(&tmp)?;
                f.write_all(bytes)?;
                f.sync_all()
            })()
            .with_context(|| format!("cannot write {}", path.display()))?;
        }
        Ok(())
    })();
    if let Err(e) = result {
        for tmp in &written {
            let _ = std::fs::remove_file(tmp);
        }
        return Err(e);
    }
    for (&(path, _), tmp) in files.iter().zip(&written) {
        std::fs::rename(tmp, path).with_context(|| {
            let _ = std::fs::remove_file(tmp);
            format!("cannot move the finished file into place at {}", path.display())
        })?;
    }
    Ok(())
}

/// Appends `line` and a newline to `path` (created if missing). A write that fails part-way (a
/// full disk) is cut back off, so the file never ends in half a line.
pub fn append_line(path: &Path, line: &str) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot append to {}", path.display()))?;
    let before = f.metadata().with_context(|| format!("cannot append to {}", path.display()))?.len();
    let written = f.write_all(format!("{line}\n").as_bytes()).and_then(|()| f.sync_data());
    if let Err(e) = written {
        let _ = f.set_len(before);
        return Err(e).with_context(|| format!("cannot append to {}", path.display()));
    }
    Ok(())
}
