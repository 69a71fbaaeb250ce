//! Pooled rgba32float textures (rgba16float at `--precision f16`, `gpu::precision`). Kernels that read a large operand many times (the matmul) stage
//! it into a texture first: on llvmpipe a texture load is vectorised, while a storage-buffer load
//! whose address differs between lanes becomes a per-lane scalar loop (5x slower GEMM here).

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

use anyhow::{bail, Result};

use super::pool_trace::PoolTrace;
use super::Tensor;
use super::{Access, Bind, Gpu, Resource};

pub(crate) struct TexturePool {
    free: HashMap<(u32, u32), Vec<(wgpu::Texture, wgpu::TextureView)>>,
    /// Bytes per texel of the pool's format.
    texel_bytes: u64,
    /// Bytes of every texture created (textures are kept for reuse, never released).
    pub held_bytes: u64,
    /// Bytes of the textures in use now (staged operands, weights' textures).
    pub live_bytes: u64,
    /// The most bytes of textures in use at once.
    pub peak_live_bytes: u64,
    trace: Option<Rc<PoolTrace>>,
}

impl TexturePool {
    pub(crate) fn new(texel_bytes: u64, trace: Option<Rc<PoolTrace>>) -> TexturePool {
        TexturePool { free: HashMap::new(), texel_bytes, held_bytes: 0, live_bytes: 0, peak_live_bytes: 0, trace }
    }

    /// Lets the free textures go (to make room under the memory budget), as
    /// `BufferPool::release_free` does its buffers.
    pub(crate) fn release_free(&mut self) {
        for (_, list) in std::mem::take(&mut self.free) {
            for (t, _) in list {
                self.held_bytes -= t.width() as u64 * t.height() as u64 * self.texel_bytes;
            }
        }
    }
}

struct TextureStorage {
    inner: Option<(wgpu::Texture, wgpu::TextureView)>,
    size: (u32, u32),
    pool: Rc<RefCell<TexturePool>>,
    /// Its id in the pool's trace (0 untraced).
    trace_id: u64,
}

impl Drop for TextureStorage {
    fn drop(&mut self) {
        if let Some(t) = self.inner.take() {
            let mut pool = self.pool.borrow_mut();
            if let Some(trace) = &pool.trace {
                trace.line(format_args!("texture {} free", self.trace_id));
            }
            pool.live_bytes -= self.size.0 as u64 * self.size.1 as u64 * pool.texel_bytes;
            pool.free.entry(self.size).or_default().push(t);
        }
    }
}

/// A width x height texture of vec4<f32> texels.
pub struct Texture {
    storage: TextureStorage,
}

impl Texture {
    pub fn size(&self) -> (u32, u32) {
        self.storage.size
    }
    /// The sides the texture was allocated with (`Gpu::create_texture`: no power of two).
    pub fn allocated_size(&self) -> (u32, u32) {
        (self.raw().width(), self.raw().height())
    }
    fn raw(&self) -> &wgpu::Texture {
        &self.storage.inner.as_ref().expect("live texture").0
    }
    fn view(&self) -> &wgpu::TextureView {
        &self.storage.inner.as_ref().expect("live texture").1
    }
    /// Binds the texture for textureLoad at `binding`.
    pub fn sampled(&self, binding: u32) -> Bind<'_> {
        Bind { binding, resource: Resource::Texture(self.view()), access: Access::TextureRead }
    }
    /// Binds the texture as a write-only storage texture at `binding`.
    pub fn storage(&self, binding: u32) -> Bind<'_> {
        Bind { binding, resource: Resource::Texture(self.view()), access: Access::TextureWrite }
    }
}

impl Gpu {
    /// Bytes held in pooled textures (matmul and attention staging).
    pub fn texture_bytes(&self) -> u64 {
        self.textures.borrow().held_bytes
    }
    /// The most bytes of textures in use at once.
    pub fn texture_peak_bytes(&self) -> u64 {
        self.textures.borrow().peak_live_bytes
    }
    /// Bytes in textures in use now.
    pub fn texture_live_bytes(&self) -> u64 {
        self.textures.borrow().live_bytes
    }

    /// A texture of `t`'s elements as they lie, rows of `width` texels (`width` a multiple of 16
    /// and the tensor exactly width x height vec4s): a copy, where a pack kernel would be a
    /// per-texel store (on lavapipe a copy moves rows with memcpy, several times faster). Only
    /// at f32: a copy cannot convert to rgba16float (`can_copy_rows_to_texture`).
    pub fn texture_of_rows(&self, t: &Tensor, width: u32, height: u32) -> Result<Texture> {
        if !self.can_copy_rows_to_texture() {
            bail!("a {:?} tensor cannot be copied into an {} texture (only packed)", t.shape(), self.precision.name());
        }
        if !width.is_multiple_of(16) || t.numel() as u64 != width as u64 * height as u64 * 4 {
            bail!("a {:?} tensor cannot be copied into a {width}x{height} texture as rows", t.shape());
        }
        let tex = self.texture(width, height)?;
        self.copy_buffer_rows_to_texture(t.buffer(), tex.raw(), width, height);
        Ok(tex)
    }

    /// Whether an f32 tensor's bytes can be copied into a staging texture as they are (at f32).
    pub fn can_copy_rows_to_texture(&self) -> bool {
        self.precision == super::Precision::F32
    }

    /// A texture of width x height texels with undefined contents, from the pool.
    pub fn texture(&self, width: u32, height: u32) -> Result<Texture> {
        let max = self.max_texture_side();
        if width == 0 || height == 0 || width > max || height > max {
            bail!("a {width}x{height} texture is outside this device's 1..{max} texture size");
        }
        let reused = self.textures.borrow_mut().free.get_mut(&(width, height)).and_then(|v| v.pop());
        let how = if reused.is_some() { "reused" } else { "new" };
        let texel = self.precision.texel_bytes();
        let bytes = width as u64 * height as u64 * texel;
        let inner = match reused {
            Some(t) => t,
            None => {
                let what = || format!("a {width}x{height} staging texture");
                let t = self.allocate(bytes, &what, || self.create_texture(width, height))?;
                // What was allocated, which may be larger than asked (`allocated_side`).
                self.textures.borrow_mut().held_bytes += t.0.width() as u64 * t.0.height() as u64 * texel;
                t
            }
        };
        let mut pool = self.textures.borrow_mut();
        pool.live_bytes += bytes;
        pool.peak_live_bytes = pool.peak_live_bytes.max(pool.live_bytes);
        let trace_id = match &pool.trace {
            Some(trace) => {
                let id = trace.new_texture_id();
                trace.line(format_args!("texture {id} take {width} {height} {how}"));
                id
            }
            None => 0,
        };
        drop(pool);
        Ok(Texture {
            storage: TextureStorage {
                inner: Some(inner),
                size: (width, height),
                pool: self.textures.clone(),
                trace_id,
            },
        })
    }
}
