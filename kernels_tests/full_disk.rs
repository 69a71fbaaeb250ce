//! A full disk. Training whose save finds no room fails with an error naming the file, keeps the
//! last saved checkpoint and optimiser pair, `metrics.jsonl` and `config.json` whole, and resumes
//! once room is made; `odgpu infer` into a full folder leaves no half-written depth file.
//!
//! As root (CI, this project's machines) the disk is a real one: a small tmpfs mounted by the
//! test and filled with a file of zeros. Otherwise the child process gets a file-size limit
//! (RLIMIT_FSIZE, SIGXFSZ ignored): its writes past it fail with EFBIG, through the same code.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::common::with_gpu;

/// Where the test writes: a tmpfs it mounted (root), or a plain folder whose writer is limited.
struct Disk {
    dir: PathBuf,
    mounted: bool,
    /// Under RLIMIT_FSIZE, the largest file the children may write (None: no limit).
    file_limit: Option<u64>,
}

impl Disk {
    fn new(name: &str) -> Disk {
        let dir = std::env::temp_dir().join(format!("odgpu-full-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        // SAFETY: geteuid reads no memory.
        let root = unsafe { libc::geteuid() } == 0;
        if root {
            let c = |s: &str| std::ffi::CString::new(s).unwrap();
            let (src, target, fs, opts) = (c("tmpfs"), c(dir.to_str().unwrap()), c("tmpfs"), c("size=24m"));
            // SAFETY: every pointer is a NUL-terminated string alive for the call.
            let rc = unsafe {
                libc::mount(src.as_ptr(), target.as_ptr(), fs.as_ptr(), 0, opts.as_ptr() as *const libc::c_void)
            };
            assert_eq!(rc, 0, "mount a tmpfs on {}: {}", dir.display(), std::io::Error::last_os_error());
        }
        Disk { dir, mounted: root, file_limit: None }
    }

    /// Leaves about `room` bytes free for the next children: fills the tmpfs with zeros, or
    /// limits each file they write to `room` bytes.
    fn fill_leaving(&mut self, room: u64) {
        if !self.mounted {
            self.file_limit = Some(room);
            return;
        }
        use std::io::Write;
        let mut f = std::fs::File::create(self.dir.join("filler")).unwrap();
        let chunk = vec![0u8; 64 << 10];
        // (A write past the end of the room fails: the disk is then as full as it gets.)
        while self.free() > room {
            let n = (self.free() - room).min(chunk.len() as u64) as usize;
            if f.write_all(&chunk[..n]).and_then(|()| f.sync_all()).is_err() {
                break;
            }
        }
    }

    fn make_room(&mut self) {
        self.file_limit = None;
        let _ = std::fs::remove_file(self.dir.join("filler"));
    }

    fn free(&self) -> u64 {
        // SAFETY: statvfs writes into the struct it is given; the path is NUL-terminated.
        unsafe {
            let mut st: libc::statvfs = std::mem::zeroed();
            let p = std::ffi::CString::new(self.dir.to_str().unwrap()).unwrap();
            assert_eq!(libc::statvfs(p.as_ptr(), &mut st), 0);
            st.f_bavail as u64 * st.f_frsize as u64
        }
    }

    /// What a write past the room says.
    fn full_error(&self) -> &'static str {
        if self.mounted {
            "No space left on device"
        } else {
            "File too large"
        }
    }

    fn odgpu(&self, args: &[&str]) -> Output {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_odgpu"));
        cmd.args(args);
        if let Some(limit) = self.file_limit {
            // SAFETY: between fork and exec only async-signal-safe calls (signal, setrlimit).
            unsafe {
                cmd.pre_exec(move || {
                    libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                    let lim = libc::rlimit { rlim_cur: limit, rlim_max: limit };
                    if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    Ok(())
                });
            }
        }
        cmd.output().expect("run odgpu")
    }
}

impl Drop for Disk {
    fn drop(&mut self) {
        if self.mounted {
            let p = std::ffi::CString::new(self.dir.to_str().unwrap()).unwrap();
            // SAFETY: the path is NUL-terminated.
            unsafe { libc::umount2(p.as_ptr(), libc::MNT_DETACH) };
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// No temporary file of a failed write is left behind.
fn no_temporaries(dir: &Path) {
    let left: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.contains(".tmp-"))
        .collect();
    assert!(left.is_empty(), "temporary files left in {}: {left:?}", dir.display());
}

#[test]
fn a_save_onto_a_full_disk_fails_naming_the_file_keeps_the_last_run_whole_and_resumes_after() {
    let data = std::env::temp_dir().join(format!("odgpu-full-data-{}", std::process::id()));
    let specs = with_gpu(|gpu| crate::train::tiny_data(gpu, &data).0);
    let mut disk = Disk::new("train");
    let run = disk.dir.join("run");
    let first = crate::train::tiny_cli_args(&run, &specs, "1");
    let o = disk.odgpu(&first.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let kept = ["checkpoint.safetensors", "optimizer.safetensors", "best.safetensors", "metrics.jsonl"];
    let before: Vec<Vec<u8>> = kept.iter().map(|f| read(&run.join(f))).collect();
    // Room for config.json, a metrics line and the new optimiser state (written first), not for
    // the checkpoint as well: a save that renamed each file as it was written would leave the
    // new optimiser state beside the old checkpoint, a pair no resume takes.
    let room = before[1].len() as u64 + (128 << 10);
    assert!(before[0].len() as u64 > room, "the checkpoint ({} bytes) must not fit in {room}", before[0].len());
    disk.fill_leaving(room);
    let resume = [crate::train::tiny_cli_args(&run, &specs, "2"), vec!["--resume".to_string()]].concat();
    let resume: Vec<&str> = resume.iter().map(|s| s.as_str()).collect();
    let o = disk.odgpu(&resume);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(1), "a failed save is an error, not a crash:\n{err}");
    assert!(
        err.contains("cannot write") && err.contains(".safetensors") && err.contains(disk.full_error()),
        "the error names the file and the cause:\n{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    for (f, b) in kept.iter().zip(&before) {
        assert!(read(&run.join(f)) == *b, "{f} changed on the full disk");
    }
    odgpu::train::TrainConfig::read(&run.join("config.json")).expect("config.json is whole");
    no_temporaries(&run);
    // Room made: the resume continues from the last saved epoch.
    disk.make_room();
    let o = disk.odgpu(&resume);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let records = odgpu::train::read_records(&run.join("metrics.jsonl")).unwrap();
    assert_eq!(records.iter().map(|r| r.epoch).collect::<Vec<_>>(), [0, 1, 2]);
}

#[test]
fn infer_onto_a_full_disk_fails_naming_the_file_and_leaves_no_depth_file() {
    let mut disk = Disk::new("infer");
    let model = crate::model_parity::fixtures().join("hf");
    let image = crate::model_parity::fixtures().join("square.png");
    disk.fill_leaving(0);
    for name in ["d.npy", "d.png", "d.pfm"] {
        let out = disk.dir.join(name);
        let o = disk.odgpu(&[
            "infer",
            "--model",
            model.to_str().unwrap(),
            "--input",
            image.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
            "--input-size",
            "70",
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains(&format!("cannot write {}", out.display())) && err.contains(disk.full_error()), "{err}");
        assert!(!out.exists(), "{name}: a half-written file under its final name");
    }
    no_temporaries(&disk.dir);
}
