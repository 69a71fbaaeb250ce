//! Guard zones (`ODGPU_GUARD=1`), a bounds sanitizer for kernels. Every tensor's buffer then
//! carries `GUARD_BYTES` of canary NaNs after its last element, and every binding of a whole
//! tensor covers them. A kernel that reads past a tensor's end reads NaN, which spreads into what
//! it computes and fails the comparison with the CPU reference; one that writes past the end
//! overwrites the canary, which is checked when the tensor is read back, and when it is dropped
//! (at the next `Gpu::sync`).
//!
//! Without the zones such an access is undefined, and each driver answers it its own way:
//! lavapipe (robustBufferAccess2) reads zero and drops the write, while on a driver without
//! robustness2 (SwiftShader) naga's bounds checks clamp the index to the binding's last element,
//! so a kernel that passes every test on one driver gives wrong pixels on the other. With the
//! zones every driver answers the same, and wrongly.

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

use anyhow::{anyhow, bail, Result};

use super::device::Gpu;

/// `ODGPU_GUARD=1` opens the device with guard zones (tests and debugging; it costs a copy per
/// tensor and a readback per sync).
pub const GUARD_ENV: &str = "ODGPU_GUARD";

/// Bytes of canary after each tensor: 256 vec4s, more than a workgroup's worth of a kernel
/// that runs one invocation per vec4 past the end.
pub const GUARD_BYTES: u64 = 4096;

/// The canary word: a quiet NaN with a payload no arithmetic produces.
pub const CANARY: u32 = 0x7FC0_0D6F;

/// Reads `ODGPU_GUARD` (unset, empty or 0: off; 1: on).
pub fn guard_from_env() -> Result<bool> {
    match std::env::var(GUARD_ENV).unwrap_or_default().trim() {
        "" | "0" => Ok(false),
        "1" => Ok(true),
        other => bail!("{GUARD_ENV}='{other}' is not 0 or 1"),
    }
}

/// Where a tensor's guard zone lies in its buffer, and what the tensor was.
#[derive(Clone, Debug)]
pub(crate) struct Zone {
    pub start: u64,
    pub shape: Vec<usize>,
}

/// The zone of a dropped tensor (its buffer is back in the pool), with the kernels that bound
/// the tensor read-write.
pub(crate) struct Retired {
    pub buffer: wgpu::Buffer,
    pub zone: Zone,
    pub writers: Vec<&'static str>,
}

/// Zones copied, in stream order, into one readback buffer, `GUARD_BYTES` each.
pub(crate) struct Copied {
    pub staging: wgpu::Buffer,
    pub zones: Vec<Retired>,
}

/// Zones a readback buffer takes (1 MiB).
pub(crate) const ZONES_PER_READBACK: usize = 256;

/// The guard zones' book-keeping, shared by the device and its tensors.
#[derive(Default)]
pub(crate) struct GuardState {
    /// The kernels that bound each live tensor's buffer read-write.
    pub writers: HashMap<wgpu::Buffer, Vec<&'static str>>,
    /// Dropped tensors whose zones no copy has been recorded for yet: the device records those
    /// copies before it fills any zone (a new tensor may take a retired buffer) and at a sync.
    pub retired: Vec<Retired>,
    /// Zones copied for reading back at the next sync.
    pub copied: Vec<Copied>,
}

pub(crate) type SharedGuard = Rc<RefCell<GuardState>>;

impl GuardState {
    pub fn note_writer(&mut self, buffer: &wgpu::Buffer, entry: &'static str) {
        let w = self.writers.entry(buffer.clone()).or_default();
        if !w.contains(&entry) {
            w.push(entry);
        }
    }

    /// A tensor was dropped: its zone is to be checked.
    pub fn retire(&mut self, buffer: &wgpu::Buffer, zone: Zone) {
        let writers = self.writers.remove(buffer).unwrap_or_default();
        self.retired.push(Retired { buffer: buffer.clone(), zone, writers });
    }
}

/// An error naming the tensor, where in its zone the canary was overwritten, and the kernels
/// that could have done it; None where `bytes`, the zone read back, is intact.
pub(crate) fn breach(zone: &Zone, writers: &[&'static str], bytes: &[u8]) -> Option<String> {
    let word = bytes.chunks_exact(4).position(|w| u32::from_le_bytes([w[0], w[1], w[2], w[3]]) != CANARY)?;
    Some(format!(
        "guard zone: a kernel wrote past the end of a {:?} tensor ({} bytes past its last element); \
         kernels that bound it read-write: {}",
        zone.shape,
        word * 4,
        if writers.is_empty() { "none recorded (a copy?)".to_string() } else { writers.join(", ") }
    ))
}

/// `GUARD_BYTES` of canary words.
pub(crate) fn canary_bytes() -> Vec<u8> {
    std::iter::repeat_n(CANARY.to_le_bytes(), (GUARD_BYTES / 4) as usize).flatten().collect()
}

/// The guard zones' state and the canary their fills copy from.
pub(super) struct Guard {
    pub(super) state: SharedGuard,
    pub(super) canary: wgpu::Buffer,
}

impl Gpu {
    /// The guard zones' shared state, where the device has them.
    pub(crate) fn guard_state(&self) -> Option<SharedGuard> {
        self.guard.as_ref().map(|g| g.state.clone())
    }

    /// Records a fill of the guard zone at `start` in `buffer` with the canary (a tensor was
    /// made there), after the copies of the zones retired so far: the buffer may be one of them.
    pub(crate) fn fill_guard_zone(&self, buffer: &wgpu::Buffer, start: u64) {
        let Some(g) = &self.guard else { return };
        self.record_retired_guard_zones();
        let mut enc = self.encoder();
        enc.copy_buffer_to_buffer(&g.canary, 0, buffer, start, Some(GUARD_BYTES));
    }

    /// An error where `zone_bytes`, read back from `buffer`'s guard zone, is not all canary.
    pub(crate) fn check_guard_zone(&self, buffer: &wgpu::Buffer, zone: &Zone, zone_bytes: &[u8]) -> Result<()> {
        let Some(g) = &self.guard else { return Ok(()) };
        let state = g.state.borrow();
        let writers = state.writers.get(buffer).map_or(&[][..], |w| w.as_slice());
        match breach(zone, writers, zone_bytes) {
            Some(e) => bail!("{e}"),
            None => Ok(()),
        }
    }

    /// Records copies of the retired tensors' zones into readback buffers, for the next sync.
    pub(super) fn record_retired_guard_zones(&self) {
        let Some(g) = &self.guard else { return };
        let mut state = g.state.borrow_mut();
        if state.retired.is_empty() {
            return;
        }
        let mut enc = self.encoder();
        for r in std::mem::take(&mut state.retired) {
            let open = state.copied.last().is_some_and(|c| c.zones.len() < ZONES_PER_READBACK);
            if !open {
                let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("guard zones"),
                    size: GUARD_BYTES * ZONES_PER_READBACK as u64,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                state.copied.push(Copied { staging, zones: Vec::new() });
            }
            let c = state.copied.last_mut().expect("a readback buffer");
            let at = c.zones.len() as u64 * GUARD_BYTES;
            enc.copy_buffer_to_buffer(&r.buffer, r.zone.start, &c.staging, at, Some(GUARD_BYTES));
            c.zones.push(r);
        }
    }

    /// Reads back the zones copied so far and checks them (the device is idle: the end of
    /// `sync`). The first breach is the error.
    pub(super) fn check_copied_guard_zones(&self) -> Result<()> {
        let Some(g) = &self.guard else { return Ok(()) };
        let copied = std::mem::take(&mut g.state.borrow_mut().copied);
        for c in &copied {
            c.staging.map_async(wgpu::MapMode::Read, .., |_| ());
        }
        if copied.is_empty() {
            return Ok(());
        }
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| anyhow!("waiting for the GPU: {e}"))?;
        for c in &copied {
            let view = c.staging.get_mapped_range(..).map_err(|e| anyhow!("reading the guard zones: {e:?}"))?;
            for (i, r) in c.zones.iter().enumerate() {
                let at = i * GUARD_BYTES as usize;
                if let Some(e) = breach(&r.zone, &r.writers, &view[at..at + GUARD_BYTES as usize]) {
                    bail!("{e}");
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_canary_is_a_nan_that_arithmetic_does_not_make() {
        let c = f32::from_bits(CANARY);
        assert!(c.is_nan());
        assert!((c * 0.0 + 1.0).is_nan(), "a read of it spreads through arithmetic");
        assert_ne!(f32::NAN.to_bits(), CANARY, "the canonical NaN differs from the canary");
        assert_eq!(canary_bytes().len() as u64, GUARD_BYTES);
    }
}
