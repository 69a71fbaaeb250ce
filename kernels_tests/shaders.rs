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
    use odgpu::kernels::matmul_tiled::{tiled_key, TiledTile};
    for (wg, rm, cn, bk) in [(16, 1, 1, 16), (8, 2, 2, 16), (4, 1, 2, 8), (16, 2, 2, 8)] {
        let t = TiledTile { wg, rm, cn, bk };
        for (a_mode, gelu, relu, scale) in
            [(0, false, false, false), (0, true, false, true), (1, false, true, false), (2, false, false, false)]
        {
            let text = tiled_key(t, a_mode, gelu, relu, scale).source().text;
            let m = validate(&format!("matmul_tiled {t:?} mode {a_mode}"), &text, false);
            assert_eq!(m.entry_points[0].workgroup_size, [wg, wg, 1]);
        }
    }
}

#[test]
fn subgroup_matmul_validates_for_every_subgroup_size() {
    for sg in [4, 8, 16, 32, 64, 128] {
        for (rows, cols) in [(8, 1), (32, 2)] {
            let text = subgroup_key(sg, rows, cols).source().text;
            let m = validate(&format!("matmul_subgroup sg={sg} tile={rows}x{cols}"), &text, true);
            assert_eq!(m.entry_points[0].workgroup_size, [sg, 1, 1]);
            for gelu in [false, true] {
                let text = odgpu::kernels::matmul::texture_out_subgroup_key(sg, rows, cols, gelu).source().text;
                validate(
                    &format!("matmul_subgroup into a texture sg={sg} tile={rows}x{cols} gelu={gelu}"),
                    &text,
                    true,
                );
            }
        }
    }
}

#[test]
fn subgroup_conv_and_layernorm_validate_for_every_subgroup_size() {
    for sg in [4, 8, 16, 32, 64, 128] {
        for (rows, cols) in [(8, 1), (32, 2)] {
            let text = odgpu::kernels::conv2d::implicit_key(sg, rows, cols).source().text;
            let m = validate(&format!("conv2d_subgroup sg={sg} tile={rows}x{cols}"), &text, true);
            assert_eq!(m.entry_points[0].workgroup_size, [sg, 1, 1]);
        }
        for (rows, cols) in [(8, 1), (32, 2)] {
            let text = odgpu::kernels::conv2d::weight_grad_key(sg, rows, cols).source().text;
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
            let text = attention_key(sg, 16, hd4, tex).source().text;
            let m = validate(&format!("attention_subgroup sg={sg} hd4={hd4} texture out={tex}"), &text, true);
            assert_eq!(m.entry_points[0].workgroup_size, [sg, 1, 1]);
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
    let text = subgroup_key(8, 8, 1).source().text;
    let module = naga::front::wgsl::parse_str(&text).unwrap();
    let r = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty())
        .validate(&module);
    assert!(r.is_err());
}
