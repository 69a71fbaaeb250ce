//! The device layer: adapter choice, tensors, buffer reuse.

use crate::common::*;

#[test]
fn an_unknown_adapter_is_a_clear_error_listing_what_exists() {
    let err = match odgpu::gpu::Gpu::with_adapter(Some("no-such-adapter-xyz")) {
        Ok(_) => panic!("an adapter named no-such-adapter-xyz was opened"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("no-such-adapter-xyz"), "{err}");
    assert!(err.contains("Adapters found") || err.contains("mesa-vulkan-drivers"), "{err}");
}

#[test]
fn tensors_round_trip_and_buffers_are_reused() {
    with_gpu(|gpu| {
        let data: Vec<f32> = (0..1000).map(|i| i as f32 * 0.5).collect();
        let t = gpu.upload(&[10, 100], &data).unwrap();
        assert_eq!(gpu.to_vec(&t).unwrap(), data);
        assert_eq!(gpu.to_vec(&gpu.duplicate(&t).unwrap()).unwrap(), data);
        assert!(gpu.upload(&[3, 3], &data).is_err(), "shape and data length disagree");
        assert!(t.reshape(&[7, 7]).is_err());
        assert_eq!(gpu.to_vec(&gpu.zeros(&[0]).unwrap()).unwrap(), Vec::<f32>::new());
        drop(t);
        let before = gpu.buffers_created();
        let again = gpu.empty(&[10, 100]).unwrap();
        assert_eq!(gpu.buffers_created(), before, "a dropped buffer of the same class is reused");
        drop(again);
        // A larger free buffer (up to twice the size) serves a smaller tensor, which binds and
        // reads back only its own bytes.
        let big = gpu.upload(&[3_000_017], &vec![7.0; 3_000_017]).unwrap();
        drop(big);
        let before = gpu.buffers_created();
        let small: Vec<f32> = (0..2_000_003).map(|i| (i % 977) as f32).collect();
        let t = gpu.upload(&[2_000_003], &small).unwrap();
        assert_eq!(gpu.buffers_created(), before, "a free buffer 1.5x the size was not reused");
        assert!(gpu.to_vec(&t).unwrap() == small);
        assert!(gpu.to_vec(&gpu.duplicate(&t).unwrap()).unwrap() == small, "a device copy from the reused buffer");
    });
}

#[test]
fn odgpu_info_reports_the_adapter_and_refuses_an_unknown_one() {
    let bin = env!("CARGO_BIN_EXE_odgpu");
    let out = std::process::Command::new(bin).arg("info").output().expect("run odgpu info");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "odgpu info failed: {}", String::from_utf8_lossy(&out.stderr));
    for needle in ["chosen:", "max_storage_buffer_binding_size", "subgroups", "timestamp queries"] {
        assert!(text.contains(needle), "no '{needle}' in:\n{text}");
    }
    let out = std::process::Command::new(bin).args(["--adapter", "no-such-adapter-xyz", "info"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no-such-adapter-xyz"));
}

#[test]
fn odgpu_on_a_headless_machine_prints_no_display_server_errors() {
    // Mesa's device-select layer (installed with mesa-vulkan-drivers, as in CI) probes Wayland
    // and libwayland complains about XDG_RUNTIME_DIR when there is no display. In CI the layer
    // must be there, or this test would pass without testing anything.
    let layer = std::path::Path::new("/usr/share/vulkan/implicit_layer.d/VkLayer_MESA_device_select.json");
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        assert!(layer.is_file(), "{} is missing: the test has nothing to switch off", layer.display());
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .arg("info")
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("NODEVICE_SELECT")
        .env_remove("MESA_VK_DEVICE_SELECT")
        .output()
        .expect("run odgpu info");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "odgpu info failed: {err}");
    assert!(!err.contains("XDG_RUNTIME_DIR"), "display-server noise on stderr:\n{err}");
}

#[test]
fn a_device_error_comes_back_from_sync_as_an_error_not_a_panic() {
    // Its own device: the error must not reach the shared one the other tests use.
    let gpu = odgpu::gpu::Gpu::new().unwrap();
    gpu.sync().unwrap();
    gpu.provoke_device_error();
    let e = gpu.sync().expect_err("the validation error is returned").to_string();
    assert!(e.contains("the GPU reported an error"), "{e}");
    // It is reported once; the device goes on working.
    gpu.sync().unwrap();
    let t = gpu.upload(&[3], &[1.0, 2.0, 3.0]).unwrap();
    assert_eq!(gpu.to_vec(&t).unwrap(), vec![1.0, 2.0, 3.0]);
}

#[test]
fn odgpu_kernels_picks_the_family_and_refuses_what_the_adapter_cannot_run() {
    let bin = env!("CARGO_BIN_EXE_odgpu");
    let info = |value: &str| std::process::Command::new(bin).arg("info").env("ODGPU_KERNELS", value).output().unwrap();
    let out = info("portable");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("kernels: portable"), "ODGPU_KERNELS=portable, but:\n{text}");
    let out = info("auto");
    let text = String::from_utf8_lossy(&out.stdout);
    let fixed = with_gpu(|g| g.report.subgroup_min_size == g.report.subgroup_max_size && g.features.subgroups);
    let family = if fixed { "kernels: subgroup" } else { "kernels: portable" };
    assert!(text.contains(family), "this adapter should run {family}:\n{text}");
    let out = info("subgroup");
    assert_eq!(out.status.success(), fixed, "ODGPU_KERNELS=subgroup on an adapter with fixed subgroups: {fixed}");
    let out = info("fastest");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("ODGPU_KERNELS='fastest'") && err.contains("portable"), "{err}");
}

#[test]
fn a_forward_pass_waits_for_the_device_once() {
    // On a GPU a forward takes milliseconds, so the host must record it all and wait only for
    // the depth's readback: no write, no wait and no readback inside.
    use odgpu::autograd::Graph;
    use odgpu::model::{DepthAnything, ModelConfig, OutputKind};
    with_each_gpu(|gpu| {
        let cfg = ModelConfig::preset("tiny", OutputKind::Metric { max_depth: 80.0 }).unwrap();
        let model = DepthAnything::random(gpu, &cfg, 1).unwrap();
        let x = gpu.zeros(&[1, 3, 56, 70]).unwrap();
        gpu.sync().unwrap();
        let before = gpu.host_counts();
        let g = Graph::no_grad(gpu);
        let out = model.forward(&g, &g.constant(x.clone())).unwrap();
        gpu.to_vec(&out.depth.value).unwrap();
        let c = gpu.host_counts().since(&before);
        assert_eq!((c.writes, c.readbacks, c.waits), (0, 1, 1), "{c:?}");
        assert!(c.dispatches > 50, "{c:?}: a forward of the tiny preset is some 90 kernels");
        assert!(c.submits <= c.dispatches.div_ceil(256) + 1, "{c:?}: the dispatches go in large submits");
    });
}

#[test]
fn uploads_wait_for_the_device_every_16_mib() {
    // Each queue write stages its bytes in a buffer of its own until the device has run the
    // submission carrying it: loading a model must not pile up all its weights' staging at once
    // (freed later, it left holes in the allocator's blocks), and the data must still arrive.
    with_gpu(|gpu| {
        gpu.sync().unwrap();
        let before = gpu.host_counts();
        let n = 2 << 20; // 8 MiB of f32
        let tensors: Vec<_> = (0..6).map(|i| gpu.upload(&[n], &vec![i as f32 + 0.5; n]).unwrap()).collect();
        let c = gpu.host_counts().since(&before);
        assert_eq!((c.writes, c.waits), (6, 2), "48 MiB of uploads wait after 24 and 48 MiB: {c:?}");
        for (i, t) in tensors.iter().enumerate() {
            let v = gpu.to_vec(t).unwrap();
            assert!(v.iter().all(|&x| x == i as f32 + 0.5), "upload {i} arrived changed");
        }
    });
}

#[test]
fn a_tensor_is_copied_into_a_texture_only_as_whole_rows_of_16_texels() {
    // wgpu copies rows of multiples of 256 bytes, and the copy takes the tensor's own bytes
    // only: other shapes are refused (the callers pack those instead).
    with_gpu(|gpu| {
        let t = gpu.zeros(&[2, 16, 4]).unwrap();
        assert!(gpu.texture_of_rows(&t, 16, 2).is_ok());
        let odd = gpu.zeros(&[2, 15, 4]).unwrap();
        assert!(gpu.texture_of_rows(&odd, 15, 2).is_err(), "15-texel rows");
        assert!(gpu.texture_of_rows(&t, 16, 3).is_err(), "a texture larger than the tensor");
    });
}

#[test]
fn textures_are_allocated_with_no_power_of_two_side() {
    // llvmpipe compiles a pipeline again for every mix of power-of-two and other texture sides
    // it is bound to; odgpu's textures keep their asked-for size and get a larger allocation.
    with_gpu(|gpu| {
        for ((w, h), allocated) in [((16, 64), (17, 65)), ((1, 1), (3, 3)), ((96, 37), (96, 37)), ((2, 300), (3, 300))]
        {
            let t = gpu.texture(w, h).unwrap();
            assert_eq!(t.size(), (w, h));
            assert_eq!(t.allocated_size(), allocated, "a {w}x{h} texture");
        }
    });
}

/// elementwise.wgsl's Params (n, nb, accumulate, scale): a dispatch told of more elements than
/// its tensors have reads or writes past their ends, as a kernel with a wrong count would.
fn elementwise_params(n: u32, value: f32) -> Vec<u8> {
    [n.to_le_bytes(), 1u32.to_le_bytes(), 0u32.to_le_bytes(), value.to_le_bytes()].concat()
}

#[test]
fn guard_zones_catch_a_write_past_a_tensors_end() {
    use odgpu::gpu::KernelKey;
    with_guarded_gpu(|gpu| {
        let fill = KernelKey::new("elementwise", "fill_forward");
        // An output that is read back is checked at once, and the error names the kernel.
        let t = gpu.zeros(&[10]).unwrap();
        gpu.dispatch(&fill, &elementwise_params(13, 2.0), &[t.rw(3)], [1, 1, 1]).unwrap();
        let err = gpu.to_vec(&t).expect_err("three elements were written past the end").to_string();
        assert!(err.contains("past the end of a [10] tensor") && err.contains("fill_forward"), "{err}");
        // Dropped, it is checked again at the next sync (which leaves no breach for a later test).
        drop(t);
        assert!(gpu.sync().is_err());
        // A tensor that is only dropped is checked at the next sync.
        let u = gpu.zeros(&[5, 7]).unwrap();
        gpu.dispatch(&fill, &elementwise_params(36, 1.0), &[u.rw(3)], [1, 1, 1]).unwrap();
        drop(u);
        let err = gpu.sync().expect_err("one element was written past the end").to_string();
        assert!(err.contains("[5, 7] tensor (0 bytes past its last element)"), "{err}");
        // A kernel that stays inside its tensor passes, here and on a buffer reused from the pool.
        for _ in 0..2 {
            let v = gpu.zeros(&[5, 7]).unwrap();
            gpu.dispatch(&fill, &elementwise_params(35, 1.0), &[v.rw(3)], [1, 1, 1]).unwrap();
            assert_eq!(gpu.to_vec(&v).unwrap(), vec![1.0; 35]);
            drop(v);
            gpu.sync().unwrap();
        }
    });
}

#[test]
fn guard_zones_make_a_read_past_a_tensors_end_nan() {
    use odgpu::gpu::KernelKey;
    with_guarded_gpu(|gpu| {
        // out[i] = a[i] + b[0] over 12 elements, with a of 9: the last three read a's zone.
        let a = gpu.upload(&[9], &[1.0; 9]).unwrap();
        let b = gpu.upload(&[1], &[0.5]).unwrap();
        let out = gpu.zeros(&[12]).unwrap();
        let add = KernelKey::new("elementwise", "add_forward");
        gpu.dispatch(&add, &elementwise_params(12, 0.0), &[a.ro(1), b.ro(2), out.rw(3)], [1, 1, 1]).unwrap();
        let got = gpu.to_vec(&out).unwrap();
        assert_eq!(&got[..9], &[1.5; 9]);
        assert!(got[9..].iter().all(|v| v.is_nan()), "past a's end: {:?}", &got[9..]);
    });
}

/// `ODGPU_POOL_TRACE` (`gpu::pool_trace`): a traced pass of the tiny model lists every buffer and
/// texture its pools hand out and take back, and the lines add up to what the pools hold.
/// (CI also replays a vits pass's trace with tools/pool_sim.py, which checks its replay of the
/// pools' policies against every line.)
#[test]
fn the_pool_trace_lists_every_take_and_return_and_adds_up_to_what_the_pools_hold() {
    use std::collections::HashMap;
    odgpu::logging::init_for_tests();
    let dir = std::env::temp_dir().join(format!("odgpu-pool-trace-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("trace.txt");
    let adapter = std::env::var("ODGPU_ADAPTER").ok();
    let options =
        odgpu::gpu::DeviceOptions { pool_trace: Some(path.clone()), ..odgpu::gpu::DeviceOptions::from_env().unwrap() };
    let gpu = match odgpu::gpu::Gpu::with_options(adapter.as_deref(), &options) {
        Ok(g) => g,
        Err(e) => panic!("kernel tests need a GPU adapter (CI={}): {e:#}", std::env::var("CI").unwrap_or_default()),
    };
    odgpu::bench::infer::bench_infer(&gpu, "tiny", 70, 98, 1, false).unwrap();
    let trace = std::fs::read_to_string(&path).unwrap();
    let mut lines = trace.lines();
    assert_eq!(lines.next(), Some(format!("texel_bytes {}", gpu.precision.texel_bytes()).as_str()));
    // id -> class (buffers) or bytes (textures) of what is taken and not yet returned.
    let (mut buffers, mut textures) = (HashMap::new(), HashMap::new());
    let (mut next_buffer, mut next_texture) = (1u64, 1u64);
    let (mut created, mut held, mut marks, mut reused) = (0u64, 0u64, Vec::new(), 0);
    for line in lines {
        let w: Vec<&str> = line.split(' ').collect();
        match (w[0], w.get(2).copied()) {
            ("mark", _) => marks.push(line["mark ".len()..].to_string()),
            ("buffer", Some("take")) => {
                let (id, bytes, class): (u64, u64, u64) =
                    (w[1].parse().unwrap(), w[3].parse().unwrap(), w[4].parse().unwrap());
                assert_eq!(id, next_buffer, "{line}: buffer ids count up");
                next_buffer += 1;
                assert!(class >= bytes, "{line}");
                if w[5] == "new" {
                    created += 1;
                    held += class;
                } else {
                    assert_eq!(w[5], "reused", "{line}");
                    reused += 1;
                }
                buffers.insert(id, class);
            }
            ("buffer", Some(what @ ("free" | "destroy"))) => {
                let class =
                    buffers.remove(&w[1].parse::<u64>().unwrap()).unwrap_or_else(|| panic!("{line}: not taken"));
                if what == "destroy" {
                    held -= class;
                }
            }
            ("texture", Some("take")) => {
                let id: u64 = w[1].parse().unwrap();
                assert_eq!(id, next_texture, "{line}: texture ids count up");
                next_texture += 1;
                let texels = w[3].parse::<u64>().unwrap() * w[4].parse::<u64>().unwrap();
                textures.insert(id, texels * gpu.precision.texel_bytes());
            }
            ("texture", Some("free")) => {
                textures.remove(&w[1].parse::<u64>().unwrap()).unwrap_or_else(|| panic!("{line}: not taken"));
            }
            _ => panic!("not a pool trace line: {line:?}"),
        }
    }
    assert_eq!(marks, ["built", "pass 0 encoder", "pass 0 head", "pass 1 encoder", "pass 1 head"]);
    assert_eq!(created, gpu.buffers_created(), "buffers the trace says were created");
    assert!(reused > 0, "the second pass reuses the first's buffers");
    assert_eq!(held, gpu.memory().0, "bytes the pool holds by the trace");
    assert_eq!(buffers.values().sum::<u64>(), gpu.buffer_live_bytes(), "bytes in live tensors by the trace");
    assert_eq!(textures.values().sum::<u64>(), gpu.texture_live_bytes(), "bytes in live textures by the trace");
    let _ = std::fs::remove_dir_all(&dir);
}
