//! The device memory odgpu may hold, and allocations that fail. A buffer or texture that would
//! take odgpu past its budget (`ODGPU_GPU_MEMORY`), or that the driver refuses for want of
//! memory, is an error naming what was being made and how big. Without this, wgpu's
//! uncaptured-error handler records the driver's refusal, the next kernel binds an invalid
//! buffer, and the run fails later with a message that names neither.

use anyhow::{bail, Result};

use super::device::Gpu;

/// The most device memory odgpu's buffers and textures may hold, in bytes or with a K, M or G
/// suffix (powers of 1024): for sharing a GPU with other work, and for testing what happens
/// when memory runs out. Unset: no budget of odgpu's own, only the driver's memory.
pub const GPU_MEMORY_ENV: &str = "ODGPU_GPU_MEMORY";

/// `ODGPU_GPU_MEMORY`'s value: `1500000000`, `512M`, `2G`, `64k`.
pub fn parse_bytes(text: &str) -> Result<u64> {
    let t = text.trim();
    let (digits, unit) = match t.char_indices().find(|(_, c)| !c.is_ascii_digit()) {
        Some((i, _)) => t.split_at(i),
        None => (t, ""),
    };
    let shift = match unit.trim().to_ascii_uppercase().as_str() {
        "" | "B" => 0,
        "K" | "KB" | "KIB" => 10,
        "M" | "MB" | "MIB" => 20,
        "G" | "GB" | "GIB" => 30,
        _ => bail!("'{text}' is not a size (bytes, or a whole number with K, M or G, e.g. 512M)"),
    };
    let n: u64 = digits.parse().map_err(|_| anyhow::anyhow!("'{text}' is not a size (e.g. 512M or 2G)"))?;
    match n.checked_mul(1 << shift) {
        Some(b) if b > 0 => Ok(b),
        _ => bail!("'{text}' is not a size above zero that fits in 64 bits"),
    }
}

/// Reads `ODGPU_GPU_MEMORY` (unset or empty: no budget).
pub fn budget_from_env() -> Result<Option<u64>> {
    match std::env::var(GPU_MEMORY_ENV) {
        Ok(v) if !v.trim().is_empty() => {
            parse_bytes(&v).map(Some).map_err(|e| anyhow::anyhow!("{GPU_MEMORY_ENV}: {e}"))
        }
        _ => Ok(None),
    }
}

fn mib(bytes: u64) -> String {
    if bytes < 1 << 20 {
        return format!("{:.1} KiB", bytes as f64 / 1024.0);
    }
    format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
}

/// What to try when memory runs out, for every message below.
const ADVICE: &str = "a smaller --input-size, --batch, --micro-batch or --crop needs less";

impl Gpu {
    /// Bytes odgpu's buffers and textures hold on the device, in use or kept free for reuse.
    pub fn held_bytes(&self) -> u64 {
        self.pool.borrow().held_bytes + self.textures.borrow().held_bytes
    }

    /// The budget the device was opened with (`ODGPU_GPU_MEMORY`).
    pub fn memory_budget(&self) -> Option<u64> {
        self.memory_budget
    }

    /// Makes `make` allocate `bytes` for `what`: within the budget (the pools' free buffers and
    /// textures are given back to the driver first if that makes room), and under an
    /// out-of-memory error scope, so that a refusal is this call's error. Work recorded so far
    /// is submitted before the error returns: it references only valid resources, and left
    /// unsubmitted it would run after writes the caller makes next.
    pub(super) fn allocate<T>(&self, bytes: u64, what: &dyn Fn() -> String, make: impl FnOnce() -> T) -> Result<T> {
        self.check_device()?;
        if let Some(budget) = self.memory_budget {
            if self.held_bytes() + bytes > budget {
                self.pool.borrow_mut().release_free();
                self.textures.borrow_mut().release_free();
            }
            let held = self.held_bytes();
            if held + bytes > budget {
                self.flush();
                bail!(
                    "out of GPU memory: {} ({}) would take odgpu past its {} budget ({GPU_MEMORY_ENV}), with {} \
                     held already; {ADVICE}",
                    what(),
                    mib(bytes),
                    mib(budget),
                    mib(held)
                );
            }
        }
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let made = make();
        if let Some(e) = pollster::block_on(scope.pop()) {
            self.flush();
            bail!(
                "out of GPU memory: the driver refused {} ({}), with {} held by odgpu already; {ADVICE} ({e})",
                what(),
                mib(bytes),
                mib(self.held_bytes())
            );
        }
        Ok(made)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_with_binary_units_and_refuse_the_rest() {
        assert_eq!(parse_bytes("1500000000").unwrap(), 1_500_000_000);
        assert_eq!(parse_bytes("512M").unwrap(), 512 << 20);
        assert_eq!(parse_bytes(" 2g ").unwrap(), 2 << 30);
        assert_eq!(parse_bytes("64KiB").unwrap(), 64 << 10);
        for bad in ["", "0", "12T", "M", "1.5G", "-3M", "99999999999999999999G"] {
            assert!(parse_bytes(bad).is_err(), "{bad:?} parsed");
        }
    }
}
