//! A lost device: the driver reset, the GPU fell off the bus, a laptop's GPU was powered down.
//! wgpu's device-lost callback records why, and from then on every dispatch, allocation and
//! sync is an error saying the device is gone, so a run stops with that message instead of
//! computing on nothing or waiting on a queue that will never finish.
//!
//! `ODGPU_LOSE_DEVICE_AFTER=N` destroys the device after its Nth dispatch, which is how the
//! tests lose one: wgpu then calls the same callback a driver's loss does.

use std::sync::{Arc, Mutex};

use anyhow::{bail, Result};

use super::device::Gpu;

/// Test hook: destroy the device after this many dispatches (unset: never).
pub const LOSE_DEVICE_ENV: &str = "ODGPU_LOSE_DEVICE_AFTER";

/// Why the device was lost, once it was.
pub(super) type LostSlot = Arc<Mutex<Option<String>>>;

/// Reads `ODGPU_LOSE_DEVICE_AFTER`.
pub fn lose_after_from_env() -> Result<Option<u64>> {
    match std::env::var(LOSE_DEVICE_ENV) {
        Ok(v) if !v.trim().is_empty() => match v.trim().parse::<u64>() {
            Ok(n) if n > 0 => Ok(Some(n)),
            _ => bail!("{LOSE_DEVICE_ENV}='{v}' is not a number of dispatches above zero"),
        },
        _ => Ok(None),
    }
}

/// Installs the callback that fills `slot` when the device is lost.
pub(super) fn watch(device: &wgpu::Device) -> LostSlot {
    let slot: LostSlot = Arc::default();
    let filled = slot.clone();
    device.set_device_lost_callback(move |reason, message| {
        let why = match reason {
            wgpu::DeviceLostReason::Destroyed => "it was destroyed".to_string(),
            _ if message.is_empty() => "the driver lost it".to_string(),
            _ => format!("the driver lost it: {message}"),
        };
        if let Ok(mut s) = filled.lock() {
            s.get_or_insert(why);
        }
    });
    slot
}

impl Gpu {
    /// An error once the device is lost: nothing on it can be trusted or finished.
    pub fn check_device(&self) -> Result<()> {
        if let Some(why) = self.lost.lock().ok().and_then(|s| s.clone()) {
            bail!(
                "the GPU device was lost ({why}); its work and memory are gone, and odgpu cannot go on with \
                 it: run again (after a driver reset the GPU is usable again)"
            );
        }
        Ok(())
    }

    /// The test hook's count: destroys the device after the `ODGPU_LOSE_DEVICE_AFTER`th dispatch.
    pub(super) fn lose_if_asked(&self, dispatches: u64) {
        if self.lose_after == Some(dispatches) {
            self.flush();
            self.device.destroy();
            // wgpu calls the callback once the work submitted before is done: wait for that.
            let _ = self.device.poll(wgpu::PollType::Wait { submission_index: None, timeout: None });
        }
    }
}
