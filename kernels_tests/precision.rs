//! `--precision f16`: the staged operands (the weights and what the GEMMs, convolutions and
//! attention read) in rgba16float textures on the subgroup family, the Linear weights in 16-bit
//! words on the portable one, against the f32 path (CI runs these at 4, 8 and 16 lanes, on the
//! portable family and on SwiftShader's two).

use odgpu::autograd::Graph;
use odgpu::gpu::{Gpu, Precision};
use odgpu::infer::Predictor;
use odgpu::io::image::load_rgb;
use odgpu::model::load::LoadOptions;
use odgpu::model::{DepthAnything, ModelConfig, OutputKind};

use crate::common::{with_gpu, with_gpu_at_f32_and_f16};
use crate::model_parity::fixtures;

/// Median and largest |a - b| / |b|.
fn relative_errors(a: &[f32], b: &[f32]) -> (f64, f64) {
    assert_eq!(a.len(), b.len());
    let mut rel: Vec<f64> = a.iter().zip(b).map(|(&x, &y)| ((x - y) as f64 / y as f64).abs()).collect();
    assert!(rel.iter().all(|r| r.is_finite()), "a depth is not finite or zero");
    rel.sort_by(f64::total_cmp);
    (rel[rel.len() / 2], rel[rel.len() - 1])
}

/// A random model's depth for one input at `side` x `side`, as a predictor runs it (the
/// encoder's GEMM weights held only as textures).
fn random_depth(gpu: &Gpu, preset: &str, side: usize) -> Vec<f32> {
    let cfg = ModelConfig::preset(preset, OutputKind::Metric { max_depth: 80.0 }).unwrap();
    let model = DepthAnything::random(gpu, &cfg, 7).unwrap();
    model.pretrained.hold_weights_as_textures(gpu).unwrap();
    let x: Vec<f32> = (0..3 * side * side).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    let g = Graph::no_grad(gpu);
    let out = model.forward(&g, &g.constant(gpu.upload(&[1, 3, side, side], &x).unwrap())).unwrap();
    gpu.to_vec(&out.depth.value).unwrap()
}

#[test]
fn f16_textures_hold_half_the_bytes() {
    with_gpu_at_f32_and_f16(|g32, g16| {
        assert_eq!((g32.precision, g16.precision), (Precision::F32, Precision::F16));
        for (gpu, texel) in [(g32, 16), (g16, 8)] {
            let before = gpu.texture_live_bytes();
            let t = gpu.texture(32, 8).unwrap();
            assert_eq!(gpu.texture_live_bytes() - before, 32 * 8 * texel, "{}", gpu.precision.name());
            drop(t);
        }
    });
}

#[test]
fn f16_random_tiny_model_at_518_is_within_1e3_median_and_1e2_max_of_f32() {
    with_gpu_at_f32_and_f16(|g32, g16| {
        let want = random_depth(g32, "tiny", 518);
        let got = random_depth(g16, "tiny", 518);
        let (median, max) = relative_errors(&got, &want);
        eprintln!("f16 against f32, random tiny at 518 ({}): median {median:.2e}, max {max:.2e}", g16.kernel_family());
        assert!(median <= 1e-3, "median relative difference {median:.2e} over 1e-3");
        assert!(max <= 1e-2, "largest relative difference {max:.2e} over 1e-2");
        // The f16 path did run: its rounding shows (f32 runs are equal to ~1e-7). On the
        // portable family only the encoder's weights are rounded, which moves a random model's
        // depth by about 1e-7: the portable test below checks the encoder's tap instead.
        if g16.subgroup_size.is_some() {
            assert!(max > 1e-5, "f16 depth equals f32 (largest difference {max:.2e}): were the textures 16-bit?");
        }
    });
}

#[test]
fn f16_trained_encoder_gives_an_abs_rel_within_1e3_of_f32() {
    // The embedded tiny-synth encoder (trained by odgpu on synthetic scenes) with its seeded head,
    // on a fixture photo, as `odgpu infer --precision f16` runs it.
    with_gpu_at_f32_and_f16(|g32, g16| {
        let img = load_rgb(&fixtures().join("wide.png")).unwrap();
        let depth = |gpu: &Gpu| {
            let ck = odgpu::model::pretrained::open_embedded("tiny-synth", &LoadOptions::default()).unwrap().unwrap();
            let p = Predictor::new(gpu, ck.build(gpu).unwrap(), 266).unwrap();
            p.predict(&img, None).unwrap().depth.data
        };
        let (want, got) = (depth(g32), depth(g16));
        let abs_rel = got.iter().zip(&want).map(|(&a, &b)| ((a - b) / b).abs() as f64).sum::<f64>() / want.len() as f64;
        eprintln!("f16 against f32, tiny-synth ({}): AbsRel {abs_rel:.2e}", g16.kernel_family());
        assert!(abs_rel <= 1e-3, "AbsRel between the f16 and f32 depths {abs_rel:.2e} over 1e-3");
        assert!(abs_rel > 0.0, "f16 depth equals f32: were the textures 16-bit?");
    });
}

#[test]
fn pack_half_forward_matches_reference() {
    // Awkward lengths (odd: the last word's high half is zero), and values that round, tie,
    // fall to f16 subnormals or to zero, and overflow to infinity.
    use odgpu::reference::half::{f32_to_f16_bits, pack_half_forward as reference};
    let special = [0.0f32, -0.0, 1.0, -2.5, 65504.0, 65520.0, 1e5, -1e5, 6e-5, 3e-7, 1e-9, 1.0 + 1.0 / 2048.0, 0.1];
    assert_eq!(f32_to_f16_bits(1.0), 0x3c00);
    assert_eq!(f32_to_f16_bits(65520.0), 0x7c00, "rounds up past the largest half");
    assert_eq!(f32_to_f16_bits(1.0 + 1.0 / 2048.0), 0x3c00, "a tie goes to even");
    assert_eq!(f32_to_f16_bits(6e-8), 0x0001, "the smallest subnormal");
    with_gpu(|gpu| {
        for n in [1usize, 2, 3, 255, 1001, 70001] {
            let x: Vec<f32> = (0..n)
                .map(|i| if i < special.len() { special[i] } else { ((i * 7919) % 2001) as f32 / 97.0 - 10.3 })
                .collect();
            let words = odgpu::kernels::half::pack_half_forward(gpu, &gpu.upload(&[n], &x).unwrap()).unwrap();
            assert_eq!(words.shape(), [n.div_ceil(2)]);
            let got: Vec<u32> = gpu.to_vec(&words).unwrap().iter().map(|w| w.to_bits()).collect();
            let want = reference(&x);
            let bad: Vec<String> = (0..n)
                .filter_map(|i| {
                    let (g, w) = ((got[i / 2] >> (16 * (i % 2))) as u16, (want[i / 2] >> (16 * (i % 2))) as u16);
                    (g != w).then(|| format!("[{i}] {}: {g:#06x}, want {w:#06x}", x[i]))
                })
                .collect();
            assert!(bad.is_empty(), "n = {n}: {} mismatches, first {:?}", bad.len(), &bad[..bad.len().min(5)]);
            if n % 2 == 1 {
                assert_eq!(got[n / 2] >> 16, 0, "n = {n}: the spare half");
            }
        }
    });
}

#[test]
fn f16_on_the_portable_kernels_holds_the_linear_weights_in_16_bits() {
    // The portable family reads the Linear weights from their 16-bit words: their buffers go,
    // the copies take half as many bytes, and the depth stays within the f32 path's tolerance.
    let adapter = std::env::var("ODGPU_ADAPTER").ok();
    let open = |precision| {
        let o = odgpu::gpu::DeviceOptions::from_env().unwrap();
        let o = odgpu::gpu::DeviceOptions { subgroups: false, require_subgroups: false, precision, ..o };
        Gpu::with_options(adapter.as_deref(), &o).unwrap()
    };
    let (g32, g16) = (open(Precision::F32), open(Precision::F16));
    assert!(g16.subgroup_size.is_none(), "{}", g16.kernel_family());
    let cfg = ModelConfig::preset("tiny", OutputKind::Metric { max_depth: 80.0 }).unwrap();
    let model = DepthAnything::random(&g16, &cfg, 7).unwrap();
    let linear: Vec<_> = (model.pretrained.blocks.iter())
        .flat_map(|b| [&b.attn.qkv, &b.attn.proj, &b.mlp.fc1, &b.mlp.fc2])
        .map(|l| l.weight.value.clone())
        .collect();
    let bytes: u64 = linear.iter().map(|t| t.bytes()).sum();
    let held = g16.memory().0;
    let freed = model.pretrained.hold_weights_as_textures(&g16).unwrap();
    assert_eq!(freed, bytes, "every block's Linear weights");
    assert!(linear.iter().all(|t| t.is_released()));
    // The pool now holds the 16-bit words (rounded up to its size classes) instead.
    let after = g16.memory().0;
    assert!(after < held && held - after >= bytes * 4 / 10, "held {held} B before, {after} B after");
    drop(model);
    // At 182x182: the portable family's depth at 518 is f16_random_tiny_model_at_518's, which
    // CI runs on it (lavapipe's portable pass); this one runs on SwiftShader's subgroup pass too,
    // where two portable forwards at 518 took five minutes.
    let (want, got) = (random_depth(&g32, "tiny", 182), random_depth(&g16, "tiny", 182));
    let (median, max) = relative_errors(&got, &want);
    eprintln!("f16 against f32, random tiny at 182 (portable): median {median:.2e}, max {max:.2e}");
    assert!(median <= 1e-3 && max <= 1e-2, "median {median:.2e}, largest {max:.2e}");
    // A random model's depth hardly depends on its encoder, so that the 16-bit weights were
    // read shows in the encoder's last tap: rounded (not equal), and close.
    let tap = |gpu: &Gpu| {
        let model = DepthAnything::random(gpu, &cfg, 7).unwrap();
        model.pretrained.hold_weights_as_textures(gpu).unwrap();
        let x: Vec<f32> = (0..3 * 98 * 98).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
        let g = Graph::no_grad(gpu);
        let taps = model.pretrained.forward_taps(&g, &g.constant(gpu.upload(&[1, 3, 98, 98], &x).unwrap())).unwrap();
        gpu.to_vec(&taps[3].value).unwrap()
    };
    let (want, got) = (tap(&g32), tap(&g16));
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = got.iter().zip(&want).fold(0f32, |m, (a, b)| m.max((a - b).abs())) / scale;
    eprintln!("the last tap at f16 against f32 (portable): largest difference {worst:.2e} of its largest value");
    assert!(worst > 1e-5 && worst < 1e-2, "largest difference {worst:.2e} of the tap's largest value");
}
