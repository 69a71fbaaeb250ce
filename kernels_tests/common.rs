//! Shared test helpers: the per-thread GPU, seeded random data, tolerance checks that print the
//! first mismatches, and central finite differences.

use odgpu::gpu::context::KernelChoice;
use odgpu::gpu::{DeviceOptions, Gpu, Tensor};

thread_local! {
    // Leaked on purpose: wgpu's buffer drops touch thread-local state that is already gone when
    // a test thread's locals are destroyed.
    static GPU: &'static Gpu = open(None);
    static GPU_PORTABLE: &'static Gpu = open(Some(false));
    static GPU_GUARDED: &'static Gpu = open_guarded();
}

/// The default device with guard zones after every tensor (`odgpu::gpu::guard`).
fn open_guarded() -> &'static Gpu {
    odgpu::logging::init_for_tests();
    let adapter = std::env::var("ODGPU_ADAPTER").ok();
    match DeviceOptions::from_env()
        .and_then(|o| Gpu::with_options(adapter.as_deref(), &DeviceOptions { guard: true, ..o }))
    {
        Ok(g) => Box::leak(Box::new(g)),
        Err(e) => panic!("kernel tests need a GPU adapter (CI={}): {e:#}", std::env::var("CI").unwrap_or_default()),
    }
}

/// Runs `f` with this thread's device with guard zones: a kernel that reads past a tensor's end
/// reads NaN, and one that writes past it fails the next readback or sync.
pub fn with_guarded_gpu<R>(f: impl FnOnce(&Gpu) -> R) -> R {
    GPU_GUARDED.with(|g| f(g))
}

/// The default device as `odgpu` opens it (`ODGPU_ADAPTER`, `ODGPU_KERNELS`), or with subgroups
/// allowed or not.
fn open(subgroups: Option<bool>) -> &'static Gpu {
    odgpu::logging::init_for_tests();
    let adapter = std::env::var("ODGPU_ADAPTER").ok();
    let opened = match subgroups {
        None => Gpu::with_adapter(adapter.as_deref()),
        Some(allow) => DeviceOptions::from_env()
            .and_then(|o| Gpu::with_options(adapter.as_deref(), &DeviceOptions { subgroups: allow, ..o })),
    };
    match opened {
        Ok(g) => Box::leak(Box::new(g)),
        // Never a skip: without an adapter every GPU test fails (CI installs lavapipe).
        Err(e) => panic!("kernel tests need a GPU adapter (CI={}): {e:#}", std::env::var("CI").unwrap_or_default()),
    }
}

/// Runs `f` with this thread's GPU (pipelines stay cached across the thread's tests).
pub fn with_gpu<R>(f: impl FnOnce(&Gpu) -> R) -> R {
    GPU.with(|g| f(g))
}

/// Runs `f` on the default device and, where that runs the subgroup kernels, again with the
/// portable ones; only on the default device when `ODGPU_KERNELS` names a family (CI runs the
/// kernel tests once per family and subgroup width).
pub fn with_each_gpu(mut f: impl FnMut(&Gpu)) {
    let subgroups = GPU.with(|g| {
        f(g);
        g.subgroup_size.is_some()
    });
    let auto = KernelChoice::from_env().expect("ODGPU_KERNELS") == KernelChoice::Auto;
    if subgroups && auto {
        GPU_PORTABLE.with(|g| {
            assert!(g.subgroup_size.is_none());
            f(g)
        });
    }
}

/// Says past the test harness's capture that part of a test did not run (where CI=true it
/// fails instead, before this is reached).
pub fn not_run(what: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "NOT RUN: {what}");
}

/// Deterministic values in [-1, 1).
pub fn rand_vec(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15).wrapping_add(0x632BE59BD9B4E019);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

pub fn to_f32(x: &[f64]) -> Vec<f32> {
    x.iter().map(|&v| v as f32).collect()
}

/// The values as f32 and back, so CPU references see exactly what the GPU sees.
pub fn rounded(x: &[f64]) -> Vec<f64> {
    x.iter().map(|&v| v as f32 as f64).collect()
}

pub fn upload(gpu: &Gpu, shape: &[usize], x: &[f64]) -> Tensor {
    gpu.upload(shape, &to_f32(x)).expect("upload")
}

pub fn read(gpu: &Gpu, t: &Tensor) -> Vec<f32> {
    gpu.to_vec(t).expect("readback")
}

/// Asserts |got - want| <= abs + rel * |want| everywhere (non-finite references are skipped),
/// printing the first mismatches.
pub fn assert_close(what: &str, got: &[f32], want: &[f64], abs: f64, rel: f64) {
    assert_eq!(got.len(), want.len(), "{what}: {} values, expected {}", got.len(), want.len());
    let mut bad = 0;
    let mut worst = 0.0f64;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if !w.is_finite() {
            continue;
        }
        let err = (g as f64 - w).abs();
        let tol = abs + rel * w.abs();
        worst = worst.max(err / tol);
        if err.is_nan() || err > tol {
            if bad < 10 {
                eprintln!("{what}[{i}]: got {g}, expected {w} (|err| {err:.3e} > tol {tol:.3e})");
            }
            bad += 1;
        }
    }
    assert!(
        bad == 0,
        "{what}: {bad} of {} values outside abs {abs:e} + rel {rel:e} (worst {worst:.2} x tol)",
        got.len()
    );
}

/// Same check between two f64 vectors (CPU backward against finite differences).
pub fn assert_close64(what: &str, got: &[f64], want: &[f64], abs: f64, rel: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut bad = 0;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs();
        let tol = abs + rel * w.abs();
        if err.is_nan() || err > tol {
            if bad < 10 {
                eprintln!("{what}[{i}]: got {g}, expected {w} (|err| {err:.3e} > tol {tol:.3e})");
            }
            bad += 1;
        }
    }
    assert!(bad == 0, "{what}: {bad} of {} values outside tolerance", got.len());
}

/// Gradient of `f` at `x` by central differences.
pub fn finite_diff(x: &[f64], eps: f64, f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let mut xp = x.to_vec();
    (0..x.len())
        .map(|i| {
            xp[i] = x[i] + eps;
            let up = f(&xp);
            xp[i] = x[i] - eps;
            let down = f(&xp);
            xp[i] = x[i];
            (up - down) / (2.0 * eps)
        })
        .collect()
}

/// sum(r * y): the scalar whose gradient with respect to y is r.
pub fn dot(r: &[f64], y: &[f64]) -> f64 {
    r.iter().zip(y).map(|(a, b)| a * b).sum()
}
