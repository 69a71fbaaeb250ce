//! `odgpu bench`: the benchmarks that speed and memory targets are checked by. Each measures on
//! the current adapter and returns its figures; `cli::bench` prints them.

pub mod infer;
pub mod kernels;
pub mod prep;
pub mod train;

/// The process's peak resident memory so far (Linux `VmHWM`, what `/usr/bin/time -v` reports as
/// its maximum resident set size), in bytes; None where /proc does not say. On lavapipe device
/// memory is host memory, so this counts the weights, activations and textures too.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.trim_start_matches("VmHWM:").trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib * 1024)
}
