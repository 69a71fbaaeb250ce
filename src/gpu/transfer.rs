//! Buffers and textures made, and data moved between host and device: writes, clears, copies and
//! readbacks, each ordered after the work recorded before it.

use anyhow::{anyhow, Result};

use super::device::Gpu;
use super::guard::GUARD_BYTES;

/// queue.write_buffer stages every write in a buffer of its own, freed when the device has
/// finished the submission that carries it; past this many bytes written `write` waits for that,
/// so that loading a model does not interleave its weights' buffers with ~100 MiB of staging
/// holes in the allocator's memory blocks (which lavapipe keeps resident).
pub(super) const WRITE_STAGING_BYTES: u64 = 16 << 20;

/// The side a texture asked for with `side` texels is allocated with: the next side that is not
/// a power of two where one fits (1 -> 3, 2 -> 3, 16 -> 17). llvmpipe compiles a pipeline once
/// for each mix of power-of-two and other sides among the textures bound to it (its sampler and
/// image state records both), and for the unrolled GEMMs each such variant costs 0.2-8 s of LLVM
/// and 5-150 MB that stay resident. Kernels address the texels asked for and never read the
/// extra column or row; the two that bound a loop or a store by `textureDimensions` write zeros
/// there.
fn allocated_side(side: u32, max: u32) -> u32 {
    let mut s = side;
    while s.is_power_of_two() && s < max {
        s += 1;
    }
    s
}

impl Gpu {
    /// A new rgba32float (at f16: rgba16float) texture that kernels read with textureLoad and write as a storage
    /// texture, or that a buffer is copied into (used by the texture pool). Its sides are
    /// `allocated_side`s: at least width x height, never a power of two where that fits.
    pub(crate) fn create_texture(&self, width: u32, height: u32) -> (wgpu::Texture, wgpu::TextureView) {
        let max = self.max_texture_side();
        let texture = self.device.create_texture(&wgpu::TextureDescriptor {
            label: None,
            size: wgpu::Extent3d {
                width: allocated_side(width, max),
                height: allocated_side(height, max),
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: self.precision.texture_format(),
            usage: wgpu::TextureUsages::TEXTURE_BINDING
                | wgpu::TextureUsages::STORAGE_BINDING
                | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        let view = texture.create_view(&Default::default());
        (texture, view)
    }

    /// A new storage buffer (used by the pool; everything else asks the pool), with room for a
    /// guard zone after any tensor it may hold where guard zones are on.
    pub(crate) fn create_storage_buffer(&self, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: if self.guard.is_some() { (bytes + GUARD_BYTES).min(self.limits.max_buffer_size) } else { bytes },
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Writes `data` at the start of `buffer`, after all work recorded so far.
    pub(crate) fn write(&self, buffer: &wgpu::Buffer, data: &[u8]) {
        // queue.write_buffer lands before the commands of the next submission: flush what is
        // recorded so that earlier readers of a recycled buffer see its old contents.
        self.flush();
        self.count(|c| c.writes += 1);
        self.queue.write_buffer(buffer, 0, data);
        let staged = {
            let mut rec = self.recorder.borrow_mut();
            rec.staged_write_bytes += data.len() as u64;
            rec.staged_write_bytes
        };
        if staged > WRITE_STAGING_BYTES {
            // Submits the pending writes and waits, which frees their staging; a device error
            // here comes back from the next `sync`, as every device error does.
            self.queue.submit([]);
            self.count(|c| c.waits += 1);
            let _ = self.device.poll(wgpu::PollType::Wait { submission_index: None, timeout: None });
            self.recorder.borrow_mut().staged_write_bytes = 0;
        }
    }

    /// Records a fill of `bytes` bytes with zeros.
    pub(crate) fn clear(&self, buffer: &wgpu::Buffer, bytes: u64) {
        let mut enc = self.encoder();
        enc.clear_buffer(buffer, 0, Some(bytes.next_multiple_of(4)));
    }

    /// Records a copy of `bytes` bytes between two storage buffers.
    pub(crate) fn copy(&self, src: &wgpu::Buffer, dst: &wgpu::Buffer, bytes: u64) {
        self.copy_region(src, 0, dst, 0, bytes);
    }

    /// Records a copy of `bytes` bytes from `src` at `src_offset` to `dst` at `dst_offset`
    /// (offsets and size multiples of 4).
    pub(crate) fn copy_region(
        &self,
        src: &wgpu::Buffer,
        src_offset: u64,
        dst: &wgpu::Buffer,
        dst_offset: u64,
        bytes: u64,
    ) {
        let mut enc = self.encoder();
        enc.copy_buffer_to_buffer(src, src_offset, dst, dst_offset, Some(bytes));
    }

    /// Records a copy of `buffer`'s first width x height texels (rows of `width` vec4s, `width`
    /// a multiple of 16: wgpu copies rows of multiples of 256 bytes) into `texture`.
    pub(crate) fn copy_buffer_rows_to_texture(
        &self,
        buffer: &wgpu::Buffer,
        texture: &wgpu::Texture,
        width: u32,
        height: u32,
    ) {
        debug_assert!(width.is_multiple_of(16));
        let mut enc = self.encoder();
        enc.copy_buffer_to_texture(
            wgpu::TexelCopyBufferInfo {
                buffer,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(width * 16),
                    rows_per_image: Some(height),
                },
            },
            wgpu::TexelCopyTextureInfo {
                texture,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::Extent3d { width, height, depth_or_array_layers: 1 },
        );
    }

    /// Reads `bytes` bytes from the start of `buffer` (waits for all recorded work).
    pub(crate) fn read(&self, buffer: &wgpu::Buffer, bytes: u64) -> Result<Vec<u8>> {
        self.count(|c| c.readbacks += 1);
        let size = bytes.next_multiple_of(4).max(4);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        {
            let mut enc = self.encoder();
            enc.copy_buffer_to_buffer(buffer, 0, &staging, 0, Some(size));
        }
        self.flush();
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.sync()?;
        rx.recv()
            .map_err(|_| anyhow!("readback callback was dropped"))?
            .map_err(|e| anyhow!("mapping a readback buffer: {e}"))?;
        let view = staging.get_mapped_range(..).map_err(|e| anyhow!("reading a mapped buffer: {e:?}"))?;
        let mut out = view.to_vec();
        drop(view);
        staging.unmap();
        out.truncate(bytes as usize);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::allocated_side;

    #[test]
    fn no_allocated_texture_side_is_a_power_of_two_where_a_larger_one_fits() {
        let max = 16384;
        for (asked, allocated) in [(1, 3), (2, 3), (3, 3), (4, 5), (16, 17), (96, 96), (1369, 1369), (4096, 4097)] {
            assert_eq!(allocated_side(asked, max), allocated, "a side of {asked}");
        }
        assert_eq!(allocated_side(max, max), max, "the largest side has no larger one");
        for side in 1..3000 {
            let a = allocated_side(side, max);
            assert!(a >= side && a <= side + 2 && !a.is_power_of_two(), "{side} -> {a}");
        }
    }
}
