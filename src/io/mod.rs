//! Files odgpu writes and reads: images (`image`), depth maps (`depth_files`), colour previews
//! (`colormap`), and the
//! temporary-file-and-rename rule every writer follows.

pub mod colormap;
pub mod depth_files;
pub mod image;

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};

/// Writes `bytes` to `path` through `path.tmp-<pid>` and a rename, so a crash or a full disk
/// never leaves a half-written file under the final name, and an existing file is replaced whole.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path.file_name().with_context(|| format!("{}: not a file path", path.display()))?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if !dir.is_dir() {
            anyhow::bail!("cannot write {}: the folder {} does not exist", path.display(), dir.display());
        }
    }
    let tmp = path.with_file_name(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("cannot write {}", path.display()));
    }
    std::fs::rename(&tmp, path).with_context(|| {
        let _ = std::fs::remove_file(&tmp);
        format!("cannot move the finished file into place at {}", path.display())
    })
}
