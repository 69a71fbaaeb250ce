//! The adapters: the process's one wgpu instance, what each adapter is (`odgpu info`), and which
//! one a device opens on (`--adapter`, `ODGPU_ADAPTER`, else the best kind found).

use anyhow::{bail, Result};

use super::options::ADAPTER_ENV;

/// What the chosen adapter is and what it can do; printed by `odgpu info`.
#[derive(Clone, Debug)]
pub struct AdapterReport {
    pub index: usize,
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    pub subgroup_min_size: u32,
    pub subgroup_max_size: u32,
}

/// Switches off Mesa's implicit Vulkan layer `VK_LAYER_MESA_device_select` for this process.
/// To choose a default GPU the layer connects to a Wayland display, and where there is none (a
/// headless robot, CI, ssh) libwayland prints "error: XDG_RUNTIME_DIR is invalid or not set in
/// the environment." twice per Vulkan instance, which looks like odgpu failing. odgpu picks its
/// adapter itself (`--adapter`), so it sets the switch the layer's manifest declares,
/// `NODEVICE_SELECT=1`; a user who set that switch, or asks the layer for a device with
/// `MESA_VK_DEVICE_SELECT`, keeps the layer. Driver warnings are untouched.
///
/// It sets an environment variable, so call it first thing in `main`, before any thread starts.
pub fn disable_device_select_layer() {
    if std::env::var_os("NODEVICE_SELECT").is_none() && std::env::var_os("MESA_VK_DEVICE_SELECT").is_none() {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

/// The process's one instance, made on first use and never dropped. A new one per device made
/// lavapipe build a new screen (its own threads, shader cache and JIT) for every device the
/// kernel tests open, one per test, and destroying one (a device refused before it was made)
/// while another thread compiled on its own device crashed the process.
pub(super) fn instance() -> wgpu::Instance {
    static INSTANCE: std::sync::OnceLock<wgpu::Instance> = std::sync::OnceLock::new();
    INSTANCE.get_or_init(new_instance).clone()
}

fn new_instance() -> wgpu::Instance {
    // Vulkan first (every Linux GPU and lavapipe), Metal and DX12 where they are the native API.
    // GL is left out: on llvmpipe it shadows the Vulkan device and has no compute subgroups.
    let backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = wgpu::Backends::from_env().unwrap_or(backends);
    // No shader debug info unless WGPU_DEBUG=1 asks for it: naga then names WGSL as the SPIR-V
    // source language, which Debian 12's validation layer (1.3.239) rejects as invalid SPIR-V in
    // every shader; the validation itself (debug builds, WGPU_VALIDATION=1) is unaffected.
    if std::env::var_os("WGPU_DEBUG").is_none() {
        desc.flags.remove(wgpu::InstanceFlags::DEBUG);
    }
    wgpu::Instance::new(desc)
}

pub(super) fn describe(index: usize, info: &wgpu::AdapterInfo) -> AdapterReport {
    AdapterReport {
        index,
        name: info.name.clone(),
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        driver: info.driver.clone(),
        driver_info: info.driver_info.clone(),
        subgroup_min_size: info.subgroup_min_size,
        subgroup_max_size: info.subgroup_max_size,
    }
}

/// Every adapter the instance finds, in the order `--adapter N` indexes them.
pub fn list_adapters() -> Vec<AdapterReport> {
    let inst = instance();
    pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()))
        .iter()
        .enumerate()
        .map(|(i, a)| describe(i, &a.get_info()))
        .collect()
}

pub(super) fn no_adapter_message(found: &[AdapterReport], wanted: Option<&str>) -> String {
    let mut msg = match wanted {
        Some(w) => format!("no GPU adapter matches '{w}' (from --adapter or {ADAPTER_ENV})."),
        None => "no usable GPU adapter was found.".to_string(),
    };
    if found.is_empty() {
        msg.push_str(
            " No adapter at all: install a Vulkan driver (on Debian/Ubuntu without a GPU, \
             `apt-get install mesa-vulkan-drivers` gives the lavapipe CPU device).",
        );
    } else {
        msg.push_str(" Adapters found:");
        for a in found {
            msg.push_str(&format!("\n  [{}] {} ({}, {})", a.index, a.name, a.backend, a.device_type));
        }
    }
    msg
}

/// The adapters of the best kind found (discrete GPUs, else integrated ones, else virtual, else
/// CPU devices; never OpenGL), in index order.
pub(super) fn best_of(infos: &[wgpu::AdapterInfo]) -> Vec<usize> {
    let kind = |t: wgpu::DeviceType| match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    };
    let usable: Vec<usize> = (0..infos.len()).filter(|&i| infos[i].backend != wgpu::Backend::Gl).collect();
    let Some(best) = usable.iter().map(|&i| kind(infos[i].device_type)).min() else {
        return Vec::new();
    };
    usable.into_iter().filter(|&i| kind(infos[i].device_type) == best).collect()
}

/// The adapter `wanted` names (an index, or part of its name, case-insensitive), or the best one
/// found; an error listing the adapters found where none fits.
pub(super) fn choose_adapter(wanted: Option<&str>) -> Result<(usize, wgpu::Adapter)> {
    let adapters = pollster::block_on(instance().enumerate_adapters(wgpu::Backends::all()));
    let reports: Vec<AdapterReport> = adapters.iter().enumerate().map(|(i, a)| describe(i, &a.get_info())).collect();
    let chosen = match wanted {
        Some(w) => {
            let w = w.trim();
            let by_index = w.parse::<usize>().ok().filter(|&i| i < adapters.len());
            by_index.or_else(|| {
                let lw = w.to_lowercase();
                reports.iter().position(|r| r.name.to_lowercase().contains(&lw))
            })
        }
        None => best_of(&adapters.iter().map(|a| a.get_info()).collect::<Vec<_>>()).first().copied(),
    };
    let Some(index) = chosen else {
        bail!(no_adapter_message(&reports, wanted));
    };
    Ok((index, adapters.into_iter().nth(index).expect("the chosen index is in range")))
}
