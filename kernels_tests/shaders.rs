//! Every shader validates with naga: plain files as they are, specialised ones (matmul_subgroup
//! for every subgroup size an adapter may report, attention per head dim) with their preludes.

use odgpu::gpu::shaders::{shader_text, KernelKey, SHADER_FILES};
use odgpu::kernels::matmul::subgroup_key;

fn validate(what: &str, text: &str, subgroups: bool) -> naga::Module {
    let module = naga::front::wgsl::parse_str(text).unwrap_or_else(|e| panic!("{what}: {}", e.emit_to_string(text)));
    let caps = if subgroups { naga::valid::Capabilities::SUBGROUP } else { naga::valid::Capabilities::empty() };
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
        .validate(&module)
        .unwrap_or_else(|e| panic!("{what}: {}", e.emit_to_string(text)));
    module
}

#[test]
fn every_shader_validates_with_naga() {
    let mut entry_points = 0;
    for (name, _) in SHADER_FILES {
        let text = &shader_text(name);
        let m = match *name {
            "matmul_subgroup"
            | "attention_subgroup"
            | "attention_subgroup_backward"
            | "conv2d_subgroup"
            | "conv2d_subgroup_weight"
            | "layernorm_subgroup" => {
                continue; // below
            }
            "stereo" => validate(
                name,
                &KernelKey::new("stereo", "sgm_path").with_consts("const MAXD: u32 = 64u;".into()).source().text,
                false,
            ),
            "matmul_tiled" => continue, // below
            "attention" => validate(
                name,
                &KernelKey::new("attention", "attention_forward")
                    .with_consts("const HD4: u32 = 16u;".into())
                    .source()
                    .text,
                false,
            ),
            _ => validate(name, text, false),
        };
        assert!(!m.entry_points.is_empty(), "{name} has no entry point");
        entry_points += m.entry_points.len();
    }
    assert!(entry_points >= 40, "only {entry_points} entry points");
}

#[test]
fn tiled_matmul_validates_for_every_tile_and_operand() {
    use odgpu::kernels::matmul_tiled::tiled_key;
    use odgpu::tiles::TiledTile;
    for (wg, rm, cn, bk) in [(16, 1, 1, 16), (8, 2, 2, 16), (4, 1, 2, 8), (16, 2, 2, 8)] {
        let t = TiledTile { wg, rm, cn, bk };
        for (a_mode, gelu, relu, scale, half) in [
            (0, false, false, false, false),
            (0, true, false, true, false),
            (0, false, false, true, true),
            (1, false, true, false, false),
            (2, false, false, false, false),
        ] {
            let text = tiled_key(t, a_mode, gelu, relu, scale, half).source().text;
            let m = validate(&format!("matmul_tiled {t:?} mode {a_mode}"), &text, false);
            assert_eq!(m.entry_points[0].workgroup_size, [wg, wg, 1]);
        }
    }
}

#[test]
fn subgroup_matmul_validates_for_every_subgroup_size() {
    for sg in [4, 8, 16, 32, 64, 128] {
        for (rows, cols) in [(8, 1), (32, 2)] {
            for lane_loop in [false, true] {
                let what = format!("sg={sg} tile={rows}x{cols} lane loop={lane_loop}");
                let text = subgroup_key(sg, rows, cols, lane_loop).source().text;
                let m = validate(&format!("matmul_subgroup {what}"), &text, true);
                assert_eq!(m.entry_points[0].workgroup_size, [sg, 1, 1]);
                let text = odgpu::kernels::matmul::scaled_subgroup_key(sg, rows, cols, true, lane_loop).source().text;
                validate(&format!("matmul_subgroup with column scale {what}"), &text, true);
            }
        }
    }
}

#[test]
fn subgroup_conv_and_layernorm_validate_for_every_subgroup_size() {
    for sg in [4, 8, 16, 32, 64, 128] {
        for (rows, cols) in [(8, 1), (32, 2)] {
            let text = odgpu::kernels::conv2d_subgroup::implicit_key(sg, rows, cols).source().text;
            let m = validate(&format!("conv2d_subgroup sg={sg} tile={rows}x{cols}"), &text, true);
            assert_eq!(m.entry_points[0].workgroup_size, [sg, 1, 1]);
        }
        for (rows, cols) in [(8, 1), (32, 2)] {
            let text = odgpu::kernels::conv2d_subgroup::weight_grad_key(sg, rows, cols).source().text;
            let m = validate(&format!("conv2d_subgroup_weight sg={sg} tile={rows}x{cols}"), &text, true);
            assert_eq!(m.entry_points[0].workgroup_size, [sg, 1, 1]);
        }
        let text = odgpu::kernels::layernorm::subgroup_key(sg).source().text;
        validate(&format!("layernorm_subgroup sg={sg}"), &text, true);
        let text = odgpu::kernels::layernorm::packed_subgroup_key(sg).source().text;
        validate(&format!("layernorm_subgroup into a texture sg={sg}"), &text, true);
    }
}

#[test]
fn subgroup_attention_validates_for_the_sizes_it_runs_at() {
    use odgpu::kernels::attention::subgroup_key as attention_key;
    use odgpu::kernels::attention_subgroup_backward::{subgroup_backward_key, Side};
    for (sg, hd4) in [(4, 16), (8, 16), (16, 16), (8, 8), (4, 4)] {
        for tex in [false, true] {
            for lane_loop in [false, true] {
                let text = attention_key(sg, 16, hd4, tex, lane_loop).source().text;
                let what = format!("sg={sg} hd4={hd4} texture out={tex} lane loop={lane_loop}");
                let m = validate(&format!("attention_subgroup {what}"), &text, true);
                assert_eq!(m.entry_points[0].workgroup_size, [sg, 1, 1]);
            }
        }
        for side in [Side::Query, Side::Key] {
            let key = subgroup_backward_key(side, sg, 16, hd4);
            let m = validate(&format!("{} sg={sg} hd4={hd4}", key.entry), &key.source().text, true);
            let entry = m.entry_points.iter().find(|e| e.name == key.entry).expect("the key's entry point");
            assert_eq!(entry.workgroup_size, [sg, 1, 1]);
        }
    }
}

#[test]
fn subgroup_matmul_needs_the_subgroup_capability() {
    // The fallback exists because this kernel cannot run without subgroups.
    let text = subgroup_key(8, 8, 1, false).source().text;
    let module = naga::front::wgsl::parse_str(&text).unwrap();
    let r = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty())
        .validate(&module);
    assert!(r.is_err());
}

/// One pipeline's WGSL through naga to SPIR-V (Vulkan 1.1's SPIR-V 1.3, for subgroups), MSL 2.4
/// (Metal, simdgroup functions) and HLSL shader model 6.0 (DX12, wave intrinsics): the SPIR-V
/// words, or the first error, naming the back end. The SPIR-V is read back by naga and
/// validated again; the MSL and HLSL must hold the entry point, and the subgroup kernels their
/// broadcasts as simd_broadcast and WaveReadLaneAt. At `precision` (a device's: f16 declares the
/// storage textures rgba16float).
fn translate(key: &odgpu::gpu::KernelKey, precision: odgpu::gpu::Precision) -> Result<Vec<u32>, String> {
    use naga::back::{hlsl, msl, spv};
    let text = precision.shader_text(key.source().text);
    let module = naga::front::wgsl::parse_str(&text).map_err(|e| format!("WGSL: {}", e.emit_to_string(&text)))?;
    let subgroups = odgpu::kernels::catalog::needs_subgroups(key);
    let validate = |module: &naga::Module| {
        let caps = if subgroups { naga::valid::Capabilities::SUBGROUP } else { naga::valid::Capabilities::empty() };
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
            .subgroup_stages(naga::valid::ShaderStages::COMPUTE)
            .subgroup_operations(naga::valid::SubgroupOperationSet::all())
            .validate(module)
            .map_err(|e| e.into_inner().to_string())
    };
    let info = validate(&module).map_err(|e| format!("validation: {e}"))?;
    let entry = Some((naga::ShaderStage::Compute, key.entry.to_string()));
    // No debug info: it names WGSL as the source language, which spirv-val 2023.1 rejects.
    let spv_options = spv::Options { lang_version: (1, 3), flags: spv::WriterFlags::empty(), ..Default::default() };
    let spv_pipeline = spv::PipelineOptions { shader_stage: naga::ShaderStage::Compute, entry_point: key.entry.into() };
    let words =
        spv::write_vec(&module, &info, &spv_options, Some(&spv_pipeline)).map_err(|e| format!("SPIR-V: {e}"))?;
    let back = naga::front::spv::parse_u8_slice(bytemuck_words(&words), &Default::default())
        .map_err(|e| format!("SPIR-V read back: {e}"))?;
    validate(&back).map_err(|e| format!("SPIR-V read back, validation: {e}"))?;
    let msl_options = msl::Options { lang_version: (2, 4), ..Default::default() };
    let msl_pipeline = msl::PipelineOptions { entry_point: entry.clone(), ..Default::default() };
    let (msl_text, _) =
        msl::write_string(&module, &info, &msl_options, &msl_pipeline).map_err(|e| format!("MSL: {e}"))?;
    let hlsl_options = hlsl::Options { shader_model: hlsl::ShaderModel::V6_0, ..Default::default() };
    let hlsl_pipeline = hlsl::PipelineOptions { entry_point: entry };
    let mut hlsl_text = String::new();
    hlsl::Writer::new(&mut hlsl_text, &hlsl_options, &hlsl_pipeline)
        .write(&module, &info, None)
        .map_err(|e| format!("HLSL: {e}"))?;
    for (lang, out, broadcast) in [("MSL", &msl_text, "simd_broadcast"), ("HLSL", &hlsl_text, "WaveReadLaneAt")] {
        if !out.contains(key.entry) {
            return Err(format!("{lang}: no entry point {}", key.entry));
        }
        if subgroups && text.contains("subgroupBroadcast(") && !out.contains(broadcast) {
            return Err(format!("{lang}: the subgroup broadcasts are not {broadcast}"));
        }
    }
    Ok(words)
}

fn bytemuck_words(words: &[u32]) -> &[u8] {
    // SAFETY: u32 has no padding and u8 no alignment requirement.
    unsafe { std::slice::from_raw_parts(words.as_ptr().cast::<u8>(), words.len() * 4) }
}

/// Khronos' SPIR-V validator on each module, for Vulkan 1.1 (SPIRV-Tools' spirv-val, Debian's
/// spirv-tools). Where it is not installed the check fails under CI=true and is said to be left
/// out elsewhere.
fn spirv_val_all(modules: &[(String, Vec<u32>)]) {
    if std::process::Command::new("spirv-val").arg("--version").output().is_err() {
        let ci = std::env::var("CI").is_ok_and(|v| v == "true");
        assert!(!ci, "spirv-val is not installed (apt-get install spirv-tools); CI runs it on every pipeline");
        crate::common::not_run("spirv-val on every pipeline: it is not installed (apt-get install spirv-tools)");
        return;
    }
    let dir = std::env::temp_dir().join(format!("odgpu-spirv-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut bad = Vec::new();
    for (i, (name, words)) in modules.iter().enumerate() {
        let path = dir.join(format!("{i}.spv"));
        std::fs::write(&path, bytemuck_words(words)).unwrap();
        let out =
            std::process::Command::new("spirv-val").args(["--target-env", "vulkan1.1"]).arg(&path).output().unwrap();
        if !out.status.success() {
            bad.push(format!("{name}: {}", String::from_utf8_lossy(&out.stderr).trim()));
        }
    }
    std::fs::remove_dir_all(&dir).ok();
    for b in bad.iter().take(5) {
        eprintln!("{b}");
    }
    assert!(bad.is_empty(), "spirv-val rejected {} of {} pipelines", bad.len(), modules.len());
}

#[test]
fn every_entry_point_is_built_by_some_key() {
    // An entry point no launcher's key names is dead code that no test runs.
    use odgpu::kernels::catalog::{entries_not_covered, every_kernel, SUBGROUP_SIZES};
    let missing = entries_not_covered(&every_kernel(&SUBGROUP_SIZES));
    assert!(missing.is_empty(), "no key builds {missing:?}");
    // And the search finds the entry points: with no keys, every one is missing.
    let all = entries_not_covered(&[]);
    assert!(all.len() > 70 && all.contains(&"matmul_pack::matmul_unpack".to_string()), "found only {all:?}");
}

#[test]
fn every_pipeline_translates_for_vulkan_metal_and_dx12() {
    use odgpu::gpu::Precision;
    // What wgpu does with odgpu's WGSL on each native API, for every specialisation odgpu can
    // build (both families, every subgroup width adapters report, every plan's tiles, fused
    // variants). Translating is not running: the README says which adapters odgpu ran on.
    use odgpu::kernels::catalog::{every_kernel, SUBGROUP_SIZES};
    let keys = every_kernel(&SUBGROUP_SIZES);
    assert!(keys.len() > 300, "only {} pipelines in the catalog", keys.len());
    let mut failures = Vec::new();
    let mut modules = Vec::new();
    let mut at_f16 = 0;
    for k in &keys {
        // Pipelines that write a staging texture are built again at --precision f16.
        let f16 = k.source().text.contains("texture_storage_2d<rgba32float,");
        at_f16 += f16 as usize;
        for precision in [Precision::F32, Precision::F16].into_iter().take(1 + f16 as usize) {
            let name = format!("{} [{}] at {}", k.entry, k.variant(), precision.name());
            match translate(k, precision) {
                Ok(words) => modules.push((name, words)),
                Err(e) => failures.push(format!("{name}: {e}")),
            }
        }
    }
    assert!(at_f16 > 50, "only {at_f16} pipelines write a staging texture");
    for f in failures.iter().take(5) {
        eprintln!("{f}");
    }
    assert!(
        failures.is_empty(),
        "{} of {} pipelines failed to translate",
        failures.len(),
        modules.len() + failures.len()
    );
    spirv_val_all(&modules);
}
