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

use anyhow::{bail, Result};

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
