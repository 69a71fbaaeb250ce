//! Recycles storage buffers by size class so that a training loop allocates nothing after its
//! first step: a dropped tensor's buffer goes back to its class and the next tensor that fits
//! it takes it.

use std::collections::BTreeMap;
use std::rc::Rc;

use super::pool_trace::PoolTrace;

/// Free buffers by size class, and what the pool holds on the device.
#[derive(Default)]
pub struct BufferPool {
    free: BTreeMap<u64, Vec<wgpu::Buffer>>,
    /// Bytes held on the device, in use or free.
    pub held_bytes: u64,
    /// Bytes in tensors that are alive now, and the most there ever were.
    pub live_bytes: u64,
    pub peak_live_bytes: u64,
    /// Buffers created (a steady training loop stops creating them after its first step).
    pub created: u64,
    /// Where every take and return is written (`ODGPU_POOL_TRACE`).
    pub(crate) trace: Option<Rc<PoolTrace>>,
}

/// Rounds a request up to its class: 256-byte granules below 64 KiB, then eight classes per
/// power of two (at most 12.5 % slack).
pub fn size_class(bytes: u64) -> u64 {
    let b = bytes.max(16);
    if b <= 65536 {
        return b.next_multiple_of(256);
    }
    let top = 63 - b.leading_zeros() as u64; // 2^top <= b < 2^(top+1)
    let step = 1u64 << (top - 3);
    b.next_multiple_of(step)
}

impl BufferPool {
    pub(crate) fn traced(trace: Option<Rc<PoolTrace>>) -> BufferPool {
        BufferPool { trace, ..Default::default() }
    }

    /// A free buffer for a tensor of `class`, with the class it belongs to: the smallest free one
    /// of that class or up to twice its size (tensors bind their own byte count, not the
    /// buffer's, so a larger buffer serves). Taking only exact classes held a third more than
    /// the peak of live tensors (vits at 518: 316 MiB held for a 96 MiB model and 163 MiB of
    /// activations), as the sizes of a forward pass's activations vary from stage to stage.
    pub fn take(&mut self, class: u64) -> Option<(u64, wgpu::Buffer)> {
        let (&found, list) = self.free.range_mut(class..=class.saturating_mul(2)).find(|(_, v)| !v.is_empty())?;
        let b = list.pop()?;
        self.note_live(found as i64);
        Some((found, b))
    }

    pub fn note_created(&mut self, class: u64) {
        self.created += 1;
        self.held_bytes += class;
        self.note_live(class as i64);
    }

    /// A buffer of `class` in use was destroyed: the pool no longer holds it.
    pub fn note_released(&mut self, class: u64) {
        self.held_bytes -= class;
        self.note_live(-(class as i64));
    }

    pub fn give_back(&mut self, class: u64, buffer: wgpu::Buffer) {
        self.note_live(-(class as i64));
        self.free.entry(class).or_default().push(buffer);
    }

    fn note_live(&mut self, delta: i64) {
        self.live_bytes = (self.live_bytes as i64 + delta) as u64;
        self.peak_live_bytes = self.peak_live_bytes.max(self.live_bytes);
    }

    /// Lets the free buffers go (to make room under the memory budget); what stays held is in
    /// use. Dropped, not destroyed: work recorded but not yet submitted may still use them, and
    /// wgpu frees each when the last such work is done.
    pub(crate) fn release_free(&mut self) {
        for (class, list) in std::mem::take(&mut self.free) {
            self.held_bytes -= class * list.len() as u64;
        }
    }

    pub fn reset_peak(&mut self) {
        self.peak_live_bytes = self.live_bytes;
    }
}

#[cfg(test)]
mod tests {
    use super::size_class;

    #[test]
    fn classes_cover_the_request_with_bounded_slack() {
        for bytes in [1u64, 16, 255, 256, 257, 65536, 65537, 1 << 20, (1 << 20) + 1, 123_456_789] {
            let c = size_class(bytes);
            assert!(c >= bytes, "{bytes} -> {c}");
            assert!(c as f64 <= (bytes.max(256) as f64) * 1.126 + 256.0, "{bytes} -> {c}");
            assert_eq!(c % 4, 0);
        }
        assert_eq!(size_class(1000), size_class(1024));
    }
}
