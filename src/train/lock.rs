//! One run folder, one training process. A second `odgpu train` (or `--resume`, `--overwrite`,
//! `demo`) on a folder whose run is still going would write the same checkpoints and metrics
//! beside it, and neither run would be whole. So a process that trains into a folder first takes
//! an advisory lock on `<folder>/odgpu.lock` (`flock`, through `std::fs::File::try_lock`) and
//! writes its process id into it. The kernel drops the lock when the process ends, however it
//! ends (a crash, SIGKILL), so a stale lock file never blocks a later run; a second process is
//! refused at once, with the holder's process id.
//!
//! Within one process the lock is taken once per folder and shared: the CLI holds it from before
//! it clears or generates anything in the folder, and `train` asks for it again (the library's
//! callers get the same guard), since a second `flock` on another descriptor of the same file
//! would refuse its own process.

use std::collections::HashMap;
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock, Weak};

use anyhow::{bail, Context, Result};

/// The lock file's name inside a run folder. It is not one of the run's files (`RUN_FILES`):
/// `--overwrite` keeps it, and a folder holding only it is free for a new run.
pub const LOCK_FILE: &str = "odgpu.lock";

/// Held while this process trains into a folder; the lock goes when the last clone is dropped.
#[derive(Clone)]
pub struct RunLock {
    _held: Arc<Held>,
}

struct Held {
    _file: File,
}

/// The folders this process holds, by canonical path.
fn held() -> &'static Mutex<HashMap<PathBuf, Weak<Held>>> {
    static HELD: OnceLock<Mutex<HashMap<PathBuf, Weak<Held>>>> = OnceLock::new();
    HELD.get_or_init(Default::default)
}

impl RunLock {
    /// Takes the lock of run folder `out` (created if missing), or refuses naming the process
    /// that holds it.
    pub fn acquire(out: &Path) -> Result<RunLock> {
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        let key = out.canonicalize().with_context(|| format!("cannot resolve {}", out.display()))?;
        let mut map = held().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(h) = map.get(&key).and_then(Weak::upgrade) {
            return Ok(RunLock { _held: h });
        }
        let path = out.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open the run's lock file {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                let who = match text.trim().parse::<u32>() {
                    Ok(pid) => format!("process {pid}"),
                    Err(_) => "another process".to_string(),
                };
                bail!(
                    "{}: {who} is training in this run folder (it holds {}); two runs in one folder would \
                     overwrite each other's checkpoints. Wait for it to end or stop it (a run that crashed or \
                     was killed holds nothing)",
                    out.display(),
                    path.display()
                );
            }
            Err(TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("cannot lock {}", path.display()));
            }
        }
        // The holder's id, for the message a second process prints (the lock itself is the flock).
        file.set_len(0)
            .and_then(|()| file.seek(SeekFrom::Start(0)))
            .and_then(|_| writeln!(file, "{}", std::process::id()))
            .and_then(|()| file.flush())
            .with_context(|| format!("cannot write {}", path.display()))?;
        let h = Arc::new(Held { _file: file });
        map.retain(|_, w| w.strong_count() > 0);
        map.insert(key, Arc::downgrade(&h));
        Ok(RunLock { _held: h })
    }
}
