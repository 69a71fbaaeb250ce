//! `--precision f16`: the staged operands (the weights and what the GEMMs, convolutions and
//! attention read) in rgba16float textures, against the f32 path, on the subgroup family (CI runs
//! these at 4, 8 and 16 lanes and on SwiftShader). The portable family refuses f16 (its kernels
//! read f32 buffers), which these tests check where it is the family in use.

use odgpu::autograd::Graph;
use odgpu::gpu::{Gpu, Precision};
use odgpu::infer::Predictor;
use odgpu::io::image::load_rgb;
use odgpu::model::load::LoadOptions;
use odgpu::model::{DepthAnything, ModelConfig, OutputKind};

use crate::common::with_gpu_at_f32_and_f16;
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
        // The f16 path did run: its rounding shows (f32 runs are equal to ~1e-7).
        assert!(max > 1e-5, "f16 depth equals f32 (largest difference {max:.2e}): were the textures 16-bit?");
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
fn f16_is_refused_on_the_portable_kernels_with_the_reason() {
    let adapter = std::env::var("ODGPU_ADAPTER").ok();
    let o = odgpu::gpu::DeviceOptions::from_env().unwrap();
    let opened = Gpu::with_options(
        adapter.as_deref(),
        &odgpu::gpu::DeviceOptions { subgroups: false, require_subgroups: false, precision: Precision::F16, ..o },
    );
    let e = format!("{:#}", opened.err().expect("an f16 device on the portable kernels"));
    assert!(e.contains("--precision f16 needs the subgroup kernels") && e.contains("use --precision f32"), "{e}");
}
