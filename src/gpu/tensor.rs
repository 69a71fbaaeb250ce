//! GPU tensors: an f32 storage buffer from the pool plus a row-major shape.

use std::cell::{Cell, RefCell};
use std::rc::Rc;

use anyhow::{bail, Result};

use super::guard::{SharedGuard, Zone, GUARD_BYTES};
use super::pool::{size_class, BufferPool};
use super::texture::Texture;
use super::{Access, Bind, Gpu, Resource};

struct Storage {
    buffer: Option<wgpu::Buffer>,
    class: u64,
    pool: Rc<RefCell<BufferPool>>,
    /// Bumped whenever the contents may change (a read-write binding, a host write).
    version: Cell<u64>,
    /// The last texture this tensor was staged into, with the staging parameters and the
    /// version it was made from: a weight is packed for the matmul once, not every call.
    staged: RefCell<Option<(Vec<u8>, u64, Rc<Texture>)>>,
    /// A copy in 16-bit floats, two to a word, with the version it was made from: a weight the
    /// portable GEMM reads at `--precision f16` (`matmul_staging::stage_linear_weight`).
    half: RefCell<Option<(u64, Tensor)>>,
    /// The buffer was destroyed and the staged texture (or the 16-bit copy) is all that is left
    /// (`release_buffer`).
    released: Cell<bool>,
    /// With guard zones on (`gpu::guard`): the zone after the tensor's bytes, and the shared
    /// state that checks it when the tensor is dropped.
    guard: Option<(SharedGuard, Zone)>,
    /// Its id in the pool's trace (0 untraced).
    trace_id: u64,
}

impl Drop for Storage {
    fn drop(&mut self) {
        if let Some(b) = self.buffer.take() {
            if self.released.get() {
                return;
            }
            // The zone is checked at the next sync (its copy recorded before the buffer's next use).
            if let Some((guard, zone)) = self.guard.take() {
                guard.borrow_mut().retire(&b, zone);
            }
            let mut pool = self.pool.borrow_mut();
            if let Some(trace) = &pool.trace {
                trace.line(format_args!("buffer {} free", self.trace_id));
            }
            pool.give_back(self.class, b);
        }
    }
}

/// An f32 tensor on the GPU. Clones share the buffer; `reshape` is free.
#[derive(Clone)]
pub struct Tensor {
    storage: Rc<Storage>,
    shape: Vec<usize>,
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor{:?}", self.shape)
    }
}

impl Tensor {
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn bytes(&self) -> u64 {
        self.numel() as u64 * 4
    }
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.storage.buffer.as_ref().expect("live tensor has a buffer")
    }
    /// Size of dimension `i`, counting from the end when negative.
    pub fn dim(&self, i: isize) -> usize {
        let n = self.shape.len() as isize;
        self.shape[if i < 0 { n + i } else { i } as usize]
    }
    /// The same data under another shape with as many elements.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if n != self.numel() {
            bail!("cannot reshape {:?} ({} elements) to {:?} ({} elements)", self.shape, self.numel(), shape, n);
        }
        Ok(Tensor { storage: self.storage.clone(), shape: shape.to_vec() })
    }
    /// A view of the first `n` elements as a vector (binds the start of the same buffer).
    pub fn prefix(&self, n: usize) -> Result<Tensor> {
        if n > self.numel() {
            bail!("prefix of {n} elements of a tensor with {}", self.numel());
        }
        Ok(Tensor { storage: self.storage.clone(), shape: vec![n] })
    }
    fn touch(&self) {
        self.storage.version.set(self.storage.version.get() + 1);
        self.storage.staged.replace(None);
        self.storage.half.replace(None);
    }
    /// The 16-bit copy of this tensor (`set_half_copy`), if its contents have not changed since.
    pub(crate) fn half_copy(&self) -> Option<Tensor> {
        match &*self.storage.half.borrow() {
            Some((v, t)) if *v == self.storage.version.get() => Some(t.clone()),
            _ => None,
        }
    }
    /// Keeps `words` (this tensor's elements as 16-bit floats, two to a word) as its copy.
    pub(crate) fn set_half_copy(&self, words: Tensor) {
        self.storage.half.replace(Some((self.storage.version.get(), words)));
    }
    /// The texture this tensor was last staged into with `key`, if its contents have not changed.
    pub(crate) fn staged(&self, key: &[u8]) -> Option<Rc<Texture>> {
        match &*self.storage.staged.borrow() {
            Some((k, v, t)) if k == key && *v == self.storage.version.get() => Some(t.clone()),
            _ => None,
        }
    }
    /// Whether the texture this tensor was last staged into, contents unchanged since, has a
    /// key that ends with `suffix`.
    pub(crate) fn staged_key_ends_with(&self, suffix: &[u8]) -> bool {
        matches!(&*self.storage.staged.borrow(), Some((k, v, _)) if k.ends_with(suffix) && *v == self.storage.version.get())
    }
    /// The key and texture this tensor was last staged into, if its contents have not changed.
    pub(crate) fn last_staged(&self) -> Option<(Vec<u8>, Rc<Texture>)> {
        match &*self.storage.staged.borrow() {
            Some((k, v, t)) if *v == self.storage.version.get() => Some((k.clone(), t.clone())),
            _ => None,
        }
    }
    pub(crate) fn set_staged(&self, key: Vec<u8>, texture: Rc<Texture>) {
        self.storage.staged.replace(Some((key, self.storage.version.get(), texture)));
    }
    /// Frees the buffer of a tensor that from now on is read only through the texture it was
    /// staged into: the GEMM weights of a model that only infers, which would otherwise be held
    /// twice. The work recorded so far that reads the buffer must have been submitted
    /// (`Gpu::flush`). Afterwards, staging the tensor anew or reading it back is an error, and
    /// binding it a device error.
    pub(crate) fn release_buffer(&self) -> Result<()> {
        if self.storage.staged.borrow().is_none() && self.half_copy().is_none() {
            bail!("a {:?} tensor that was not staged into a texture or 16 bits cannot give up its buffer", self.shape);
        }
        if !self.storage.released.replace(true) {
            self.buffer().destroy();
            let mut pool = self.storage.pool.borrow_mut();
            if let Some(trace) = &pool.trace {
                trace.line(format_args!("buffer {} destroy", self.storage.trace_id));
            }
            pool.note_released(self.storage.class);
        }
        Ok(())
    }
    /// Whether `release_buffer` freed this tensor's buffer.
    pub fn is_released(&self) -> bool {
        self.storage.released.get()
    }
    /// The guard zone after this view's last element: where guard zones are on and the view is
    /// the whole tensor (a prefix is followed by the rest of the tensor, not by its zone).
    pub(crate) fn guard_zone(&self) -> Option<&Zone> {
        self.storage.guard.as_ref().map(|(_, z)| z).filter(|z| z.start == self.bytes())
    }
    /// Bytes a binding of this view covers: its own, and its guard zone where it has one.
    fn binding_bytes(&self) -> u64 {
        self.bytes() + if self.guard_zone().is_some() { GUARD_BYTES } else { 0 }
    }
    /// Binds the tensor read-only at `binding`.
    pub fn ro(&self, binding: u32) -> Bind<'_> {
        Bind {
            binding,
            resource: Resource::Buffer { buffer: self.buffer(), size: self.binding_bytes() },
            access: Access::Read,
        }
    }
    /// Binds the tensor read-write at `binding` (which may change it: staged copies go stale).
    pub fn rw(&self, binding: u32) -> Bind<'_> {
        self.touch();
        Bind {
            binding,
            resource: Resource::Buffer { buffer: self.buffer(), size: self.binding_bytes() },
            access: Access::ReadWrite,
        }
    }
}

impl Gpu {
    /// A tensor with undefined contents (every kernel writes its whole output).
    pub fn empty(&self, shape: &[usize]) -> Result<Tensor> {
        let numel: usize = shape.iter().product();
        let bytes = numel as u64 * 4;
        if bytes > self.limits.max_buffer_size {
            bail!(
                "a tensor of shape {:?} needs {} MiB, over this device's {} MiB buffer limit",
                shape,
                bytes >> 20,
                self.limits.max_buffer_size >> 20
            );
        }
        let wanted = size_class(bytes);
        let taken = self.pool.borrow_mut().take(wanted);
        let how = if taken.is_some() { "reused" } else { "new" };
        let (class, buffer) = match taken {
            Some(found) => found,
            None => {
                let what = || format!("a buffer for a {shape:?} tensor");
                let b = self.allocate(wanted, &what, || self.create_storage_buffer(wanted))?;
                self.pool.borrow_mut().note_created(wanted);
                (wanted, b)
            }
        };
        let trace_id = match &self.pool.borrow().trace {
            Some(trace) => {
                let id = trace.new_buffer_id();
                trace.line(format_args!("buffer {id} take {bytes} {class} {how}"));
                id
            }
            None => 0,
        };
        // A zone only where the binding with it still fits the device's limit.
        let room = buffer.size().min(self.max_binding_bytes());
        let guard = self.guard_state().filter(|_| bytes + GUARD_BYTES <= room).map(|g| {
            self.fill_guard_zone(&buffer, bytes);
            (g, Zone { start: bytes, shape: shape.to_vec() })
        });
        Ok(Tensor {
            storage: Rc::new(Storage {
                buffer: Some(buffer),
                class,
                pool: self.pool.clone(),
                version: Cell::new(0),
                staged: RefCell::new(None),
                half: RefCell::new(None),
                released: Cell::new(false),
                guard,
                trace_id,
            }),
            shape: shape.to_vec(),
        })
    }

    pub fn zeros(&self, shape: &[usize]) -> Result<Tensor> {
        let t = self.empty(shape)?;
        self.clear(t.buffer(), t.bytes());
        Ok(t)
    }

    pub fn upload(&self, shape: &[usize], data: &[f32]) -> Result<Tensor> {
        let numel: usize = shape.iter().product();
        if numel != data.len() {
            bail!("upload: shape {:?} has {} elements but {} values were given", shape, numel, data.len());
        }
        let t = self.empty(shape)?;
        if numel > 0 {
            self.write(t.buffer(), bytemuck::cast_slice(data));
        }
        Ok(t)
    }

    /// Overwrites a tensor's contents from the host (same number of elements).
    pub fn overwrite(&self, t: &Tensor, data: &[f32]) -> Result<()> {
        if data.len() != t.numel() {
            bail!("overwrite: tensor {:?} has {} elements but {} values were given", t.shape(), t.numel(), data.len());
        }
        if !data.is_empty() {
            t.touch();
            self.write(t.buffer(), bytemuck::cast_slice(data));
        }
        Ok(())
    }

    /// Copies the tensor to the host (waits for the work that writes it).
    pub fn to_vec(&self, t: &Tensor) -> Result<Vec<f32>> {
        if t.numel() == 0 {
            return Ok(Vec::new());
        }
        if t.is_released() {
            bail!("a {:?} tensor held only as a GEMM's texture (or its 16-bit copy) cannot be read back", t.shape());
        }
        let Some(zone) = t.guard_zone() else {
            return Ok(bytemuck::pod_collect_to_vec(&self.read(t.buffer(), t.bytes())?));
        };
        // The tensor and its zone in one readback: an output read back is checked at once.
        let mut bytes = self.read(t.buffer(), t.bytes() + GUARD_BYTES)?;
        self.check_guard_zone(t.buffer(), zone, &bytes[t.bytes() as usize..])?;
        bytes.truncate(t.bytes() as usize);
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    /// A new tensor with the same contents.
    pub fn duplicate(&self, t: &Tensor) -> Result<Tensor> {
        let out = self.empty(t.shape())?;
        if t.numel() > 0 {
            self.copy(t.buffer(), out.buffer(), t.bytes());
        }
        Ok(out)
    }

    /// Copies `n` elements of `src` from `src_start` into `dst` at `dst_start` (on the device).
    pub fn copy_elements(
        &self,
        src: &Tensor,
        src_start: usize,
        dst: &Tensor,
        dst_start: usize,
        n: usize,
    ) -> Result<()> {
        if src_start + n > src.numel() || dst_start + n > dst.numel() {
            bail!(
                "copy of {n} elements from {src_start} of {:?} to {dst_start} of {:?} is out of bounds",
                src.shape(),
                dst.shape()
            );
        }
        dst.touch();
        self.copy_region(src.buffer(), src_start as u64 * 4, dst.buffer(), dst_start as u64 * 4, n as u64 * 4);
        Ok(())
    }

    /// Bytes the pool holds now and the peak of live tensor bytes since the last reset.
    pub fn memory(&self) -> (u64, u64) {
        let p = self.pool.borrow();
        (p.held_bytes, p.peak_live_bytes)
    }
    /// Bytes of the pool's buffers (by size class) in live tensors now.
    pub fn buffer_live_bytes(&self) -> u64 {
        self.pool.borrow().live_bytes
    }
    pub fn reset_peak_memory(&self) {
        self.pool.borrow_mut().reset_peak();
    }
    pub fn buffers_created(&self) -> u64 {
        self.pool.borrow().created
    }
    /// Writes `mark <text>` into the pools' trace, where there is one (`gpu::pool_trace`).
    pub fn trace_mark(&self, text: &str) {
        if let Some(trace) = &self.pool.borrow().trace {
            trace.line(format_args!("mark {text}"));
        }
    }
}
