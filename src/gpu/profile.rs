//! Measuring the device: per-kernel profiling (each dispatch waited for alone), each pipeline's
//! compile (time and resident memory), and GPU timestamps around a piece of work.

use std::collections::HashMap;

use anyhow::Result;

use super::device::Gpu;
use super::shaders::KernelKey;

/// What compiling one pipeline cost: the driver's time to create it and run its first dispatch
/// (lavapipe compiles at the first dispatch, SwiftShader at creation), and the most resident
/// memory above the start the process took meanwhile (None where /proc does not say).
#[derive(Clone, Debug)]
pub struct CompileStat {
    pub entry: &'static str,
    pub variant: String,
    pub seconds: f64,
    pub peak_bytes: Option<u64>,
}

impl Gpu {
    /// Measures (or stops measuring) each new pipeline's compile: the time to create it and run
    /// its first dispatch, waited for alone, and the peak resident memory meanwhile. Each is
    /// reported on stderr as it happens, the kernel's name before the compile starts, so that a
    /// driver that runs out of memory on one shows which.
    pub fn set_compile_watch(&self, on: bool) {
        self.compile_watch.set(on);
    }

    /// The compiles measured so far, in order.
    pub fn compiles(&self) -> Vec<CompileStat> {
        self.compiles.borrow().clone()
    }

    pub(super) fn start_compile_watch(
        &self,
        key: &KernelKey,
    ) -> Result<(std::time::Instant, Option<super::rss::RssWatch>)> {
        self.sync()?;
        eprint!("  compiling {} [{}] ... ", key.entry, key.variant());
        Ok((std::time::Instant::now(), super::rss::RssWatch::start()))
    }

    pub(super) fn finish_compile_watch(
        &self,
        key: &KernelKey,
        (started, rss): (std::time::Instant, Option<super::rss::RssWatch>),
    ) -> Result<()> {
        self.sync()?;
        let stat = CompileStat {
            entry: key.entry,
            variant: key.variant(),
            seconds: started.elapsed().as_secs_f64(),
            peak_bytes: rss.map(|w| w.stop()),
        };
        match stat.peak_bytes {
            Some(b) => eprintln!("{:.2} s, +{} MB resident", stat.seconds, b >> 20),
            None => eprintln!("{:.2} s", stat.seconds),
        }
        self.compiles.borrow_mut().push(stat);
        Ok(())
    }

    /// Starts (or stops and clears) per-kernel profiling: each dispatch is then submitted and
    /// waited for alone, so the totals are exact per kernel but the whole runs slower.
    pub fn set_profiling(&self, on: bool) {
        self.profile.replace(on.then(HashMap::new));
        self.tiles.watch_tiles(on);
    }

    /// (entry point, dispatches, seconds) since profiling started, slowest first.
    pub fn profile(&self) -> Vec<(&'static str, u32, f64)> {
        let mut v: Vec<_> =
            self.profile.borrow().iter().flat_map(|p| p.iter().map(|(k, (n, s))| (*k, *n, *s))).collect();
        v.sort_by(|a, b| b.2.total_cmp(&a.2));
        v
    }

    /// Runs `work` between two GPU timestamps and returns the device time in seconds, or the host
    /// wall time around a full sync where the adapter has no timestamp queries.
    pub fn time<F: FnOnce() -> Result<()>>(&self, work: F) -> Result<f64> {
        self.sync()?;
        if !self.features.timestamps {
            let t = std::time::Instant::now();
            work()?;
            self.sync()?;
            return Ok(t.elapsed().as_secs_f64());
        }
        let set = self.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: None,
            ty: wgpu::QueryType::Timestamp,
            count: 2,
        });
        let resolve = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: 16,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        self.timestamp_pass(&set, 0);
        work()?;
        self.timestamp_pass(&set, 1);
        {
            let mut enc = self.encoder();
            enc.resolve_query_set(&set, 0..2, &resolve, 0);
        }
        let bytes = self.read(&resolve, 16)?;
        let t: &[u64] = bytemuck::cast_slice(&bytes);
        let period = self.queue.get_timestamp_period() as f64;
        Ok(t[1].saturating_sub(t[0]) as f64 * period * 1e-9)
    }

    /// An empty compute pass whose only job is to write timestamp `index` (timestamp writes on
    /// pass boundaries need only TIMESTAMP_QUERY, not the inside-pass feature).
    pub(super) fn timestamp_pass(&self, set: &wgpu::QuerySet, index: u32) {
        let mut enc = self.encoder();
        let pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: None,
            timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                query_set: set,
                beginning_of_pass_write_index: Some(index),
                end_of_pass_write_index: None,
            }),
        });
        drop(pass);
    }
}
