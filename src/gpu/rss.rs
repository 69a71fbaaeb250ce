//! The process's resident memory (Linux /proc): on a CPU Vulkan driver device memory is host
//! memory and the driver's shader compiler runs in the process, so this is where a kernel that
//! compiles into gigabytes shows.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// A `VmRSS:`-style line of /proc/self/status, in bytes.
fn status_bytes(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kib: u64 = line.trim_start_matches(field).trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib * 1024)
}

/// Resident memory now, in bytes; None where /proc does not say.
pub fn rss_bytes() -> Option<u64> {
    status_bytes("VmRSS:")
}

/// The process's peak resident memory so far (`VmHWM`, what `/usr/bin/time -v` reports as its
/// maximum resident set size), in bytes; None where /proc does not say.
pub fn peak_rss_bytes() -> Option<u64> {
    status_bytes("VmHWM:")
}

/// Samples the resident memory every 2 ms on a thread of its own until stopped, for the peak of
/// one stretch of work (a pipeline's compile). It leaves the process's own peak (`VmHWM`) alone.
pub struct RssWatch {
    start: u64,
    peak: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    thread: JoinHandle<()>,
}

impl RssWatch {
    /// None where /proc does not say.
    pub fn start() -> Option<RssWatch> {
        let start = rss_bytes()?;
        let peak = Arc::new(AtomicU64::new(start));
        let stop = Arc::new(AtomicBool::new(false));
        let (p, s) = (peak.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                if let Some(r) = rss_bytes() {
                    p.fetch_max(r, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        });
        Some(RssWatch { start, peak, stop, thread })
    }

    /// The most resident memory above the start seen while watching, in bytes.
    pub fn stop(self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.thread.join();
        if let Some(r) = rss_bytes() {
            self.peak.fetch_max(r, Ordering::Relaxed);
        }
        self.peak.load(Ordering::Relaxed).saturating_sub(self.start)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_watch_sees_memory_touched_while_it_runs() {
        let Some(w) = RssWatch::start() else { panic!("/proc/self/status has no VmRSS") };
        let v = vec![1u8; 64 << 20];
        std::thread::sleep(Duration::from_millis(20));
        let seen = w.stop();
        assert!(v.iter().step_by(4096).all(|&b| b == 1));
        drop(v);
        assert!(seen >= 48 << 20, "64 MiB touched, {seen} bytes seen");
    }
}
