//! The command recorder: kernel launches go into one open compute pass and are submitted in
//! batches, so that a dispatch costs the host a few microseconds on lavapipe; `sync` waits for the
//! device and returns the first error it reported. What the host asked of the device is counted.

use anyhow::{anyhow, bail, Result};

use super::device::Gpu;
use super::shaders::KernelKey;

/// What the host has asked of the device: kernel dispatches, queue submits, host-to-device
/// writes, device-to-host readbacks, and blocking waits for the device (each readback is one).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HostCounts {
    pub dispatches: u64,
    pub submits: u64,
    pub writes: u64,
    pub readbacks: u64,
    pub waits: u64,
}

impl HostCounts {
    /// The counts accrued since `earlier`.
    pub fn since(&self, earlier: &HostCounts) -> HostCounts {
        HostCounts {
            dispatches: self.dispatches - earlier.dispatches,
            submits: self.submits - earlier.submits,
            writes: self.writes - earlier.writes,
            readbacks: self.readbacks - earlier.readbacks,
            waits: self.waits - earlier.waits,
        }
    }
}

/// How a resource is bound: a storage buffer read-only or read-write, or an rgba32float
/// texture read with textureLoad or written as a storage texture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    Read,
    ReadWrite,
    TextureRead,
    TextureWrite,
}

pub enum Resource<'a> {
    Buffer { buffer: &'a wgpu::Buffer, size: u64 },
    Texture(&'a wgpu::TextureView),
}

/// One bound resource in a dispatch.
pub struct Bind<'a> {
    /// Binding number in group 0 (0 is the uniform parameters).
    pub binding: u32,
    pub resource: Resource<'a>,
    pub access: Access,
}

pub(super) struct Recorder {
    pub(super) encoder: Option<wgpu::CommandEncoder>,
    pub(super) pass: Option<wgpu::ComputePass<'static>>,
    /// Next free byte in the uniform ring for this submission.
    pub(super) uniform_cursor: u64,
    pub(super) dispatches: u32,
    /// Bytes written through queue.write_buffer since the device last finished its work.
    pub(super) staged_write_bytes: u64,
}

pub(super) const UNIFORM_RING_BYTES: u64 = 1 << 20;
/// Submit after this many recorded dispatches so the device starts while the host records.
pub(super) const DISPATCHES_PER_SUBMIT: u32 = 256;

impl Gpu {
    /// Host-to-device writes plus device-to-host readbacks so far.
    pub fn host_transfers(&self) -> u64 {
        let c = self.counts.get();
        c.writes + c.readbacks
    }

    /// Dispatches, submits, writes, readbacks and waits so far (`bench infer` prints what one
    /// forward pass costs the host).
    pub fn host_counts(&self) -> HostCounts {
        self.counts.get()
    }

    /// The open command encoder, outside any compute pass: for a copy, a clear or a query
    /// resolve recorded after everything before it.
    pub(super) fn encoder(&self) -> std::cell::RefMut<'_, wgpu::CommandEncoder> {
        std::cell::RefMut::map(self.recorder.borrow_mut(), |rec| {
            rec.pass = None;
            rec.encoder.get_or_insert_with(|| self.device.create_command_encoder(&Default::default()))
        })
    }

    pub(super) fn count(&self, f: impl FnOnce(&mut HostCounts)) {
        let mut c = self.counts.get();
        f(&mut c);
        self.counts.set(c);
    }

    /// Records one dispatch of `key` with uniform `params` (binding 0) and `binds` (bindings 1..).
    pub fn dispatch(&self, key: &KernelKey, params: &[u8], binds: &[Bind], groups: [u32; 3]) -> Result<()> {
        self.check_device()?;
        if !self.check_dispatch(key, binds, groups)? {
            return Ok(());
        }
        let access: Vec<(u32, Access)> = binds.iter().map(|b| (b.binding, b.access)).collect();
        let watch = self.compile_watch.get() && !self.pipelines.borrow().contains_key(key);
        let compile = if watch { Some(self.start_compile_watch(key)?) } else { None };
        let pipeline = self.pipeline(key, &access);
        let profiling = self.profile.borrow().is_some();
        if profiling {
            self.sync()?;
        }
        let started = std::time::Instant::now();
        let param_bytes = (params.len() as u64).max(16).next_multiple_of(16);
        let slot = param_bytes.next_multiple_of(self.uniform_align);
        if self.recorder.borrow().uniform_cursor + slot > UNIFORM_RING_BYTES {
            self.flush();
        }
        let mut rec = self.recorder.borrow_mut();
        let offset = rec.uniform_cursor;
        rec.uniform_cursor += slot;
        let mut padded = params.to_vec();
        padded.resize(param_bytes as usize, 0);
        // Ordered before this submission's commands; every dispatch of the submission has its own slot.
        self.queue.write_buffer(&self.uniform_ring, offset, &padded);
        let bind_group = self.bind_group(&pipeline.layout, offset, param_bytes, binds);
        if rec.encoder.is_none() {
            rec.encoder = Some(self.device.create_command_encoder(&Default::default()));
        }
        if rec.pass.is_none() {
            let enc = rec.encoder.as_mut().unwrap();
            let pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
            rec.pass = Some(pass.forget_lifetime());
        }
        let pass = rec.pass.as_mut().unwrap();
        pass.set_pipeline(&pipeline.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        rec.dispatches += 1;
        self.count(|c| c.dispatches += 1);
        let full = rec.dispatches >= DISPATCHES_PER_SUBMIT;
        drop(rec);
        if full {
            self.flush();
        }
        self.lose_if_asked(self.counts.get().dispatches);
        if let Some(started) = compile {
            self.finish_compile_watch(key, started)?;
        }
        if profiling {
            self.sync()?;
            let secs = started.elapsed().as_secs_f64();
            if let Some(p) = self.profile.borrow_mut().as_mut() {
                let e = p.entry(key.entry).or_insert((0, 0.0));
                e.0 += 1;
                e.1 += secs;
            }
        }
        Ok(())
    }

    /// Whether a dispatch of `key` over `groups` has work (false: a zero-sized grid, nothing
    /// recorded), or an error naming the limit it breaks. Notes the kernel as the writer of each
    /// read-write buffer where guard zones are on.
    fn check_dispatch(&self, key: &KernelKey, binds: &[Bind], groups: [u32; 3]) -> Result<bool> {
        let max = self.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            bail!("kernel {}: dispatch {:?} exceeds the device's {} workgroups per dimension", key.entry, groups, max);
        }
        if groups.contains(&0) {
            return Ok(false);
        }
        for b in binds {
            if let Resource::Buffer { size, .. } = b.resource {
                if size > self.max_binding_bytes() {
                    bail!(
                        "kernel {}: a {} MiB buffer exceeds this device's {} MiB storage binding limit; \
                         use a smaller input size",
                        key.entry,
                        size >> 20,
                        self.max_binding_bytes() >> 20
                    );
                }
            }
        }
        if let Some(g) = &self.guard {
            for b in binds.iter().filter(|b| b.access == Access::ReadWrite) {
                if let Resource::Buffer { buffer, .. } = b.resource {
                    g.state.borrow_mut().note_writer(buffer, key.entry);
                }
            }
        }
        Ok(true)
    }

    /// The bind group of one dispatch: its slot of the uniform ring at binding 0, `binds` after.
    fn bind_group(
        &self,
        layout: &wgpu::BindGroupLayout,
        offset: u64,
        param_bytes: u64,
        binds: &[Bind],
    ) -> wgpu::BindGroup {
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &self.uniform_ring,
                offset,
                size: wgpu::BufferSize::new(param_bytes),
            }),
        }];
        for b in binds {
            let resource = match b.resource {
                Resource::Buffer { buffer, size } => wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer,
                    offset: 0,
                    size: wgpu::BufferSize::new(size.max(4)),
                }),
                Resource::Texture(view) => wgpu::BindingResource::TextureView(view),
            };
            entries.push(wgpu::BindGroupEntry { binding: b.binding, resource });
        }
        self.device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout, entries: &entries })
    }

    /// Submits everything recorded so far.
    pub fn flush(&self) {
        let mut rec = self.recorder.borrow_mut();
        rec.pass = None;
        if let Some(enc) = rec.encoder.take() {
            self.queue.submit([enc.finish()]);
            self.count(|c| c.submits += 1);
        }
        rec.uniform_cursor = 0;
        rec.dispatches = 0;
    }

    /// Blocks until the device has finished all submitted work.
    pub fn sync(&self) -> Result<()> {
        self.record_retired_guard_zones();
        self.flush();
        self.count(|c| c.waits += 1);
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| self.check_device().err().unwrap_or_else(|| anyhow!("waiting for the GPU: {e}")))?;
        self.recorder.borrow_mut().staged_write_bytes = 0;
        // A lost device also reports errors for the work sent to it: the loss is the cause.
        self.check_device()?;
        if let Some(e) = self.device_error.lock().ok().and_then(|mut first| first.take()) {
            bail!("{e}");
        }
        if let Some(e) = crate::logging::take_validation_error() {
            bail!("the Vulkan validation layer reported an error: {e}");
        }
        self.check_copied_guard_zones()
    }
}
