//! Shared test helpers: the per-thread GPU, seeded random data, tolerance checks that print the
//! first mismatches, and central finite differences.

use std::cell::RefCell;
use std::rc::Rc;

use odgpu::gpu::KernelChoice;
use odgpu::gpu::{DeviceOptions, Gpu, Precision, Tensor};

/// The devices a test uses, opened on first use within its outermost `with_*gpu` call and
/// dropped when that call returns. The harness runs each test on a thread of its own, so a
/// device kept in a thread-local would live until the thread's locals are destroyed, where
/// dropping it panics (wgpu-core's lock tracing reads a thread-local of its own that is already
/// gone), and leaking it instead held every test's device, pipelines and pooled memory: 5.5 GB
/// and 200 threads at the end of a kernel-test run.
#[derive(Default)]
struct Devices {
    depth: usize,
    default: Option<Rc<Gpu>>,
    portable: Option<Rc<Gpu>>,
    guarded: Option<Rc<Gpu>>,
    f16: Option<Rc<Result<Gpu, String>>>,
}

thread_local! {
    static DEVICES: RefCell<Devices> = RefCell::new(Devices::default());
}

/// Ends a `with_*gpu` call: the outermost one drops the thread's devices, after a panic too.
struct Scope;

impl Scope {
    fn enter() -> Scope {
        DEVICES.with(|d| d.borrow_mut().depth += 1);
        Scope
    }
}

impl Drop for Scope {
    fn drop(&mut self) {
        let gone = DEVICES.with(|d| {
            let mut d = d.borrow_mut();
            d.depth -= 1;
            if d.depth > 0 {
                return None;
            }
            Some((d.default.take(), d.portable.take(), d.guarded.take(), d.f16.take()))
        });
        drop(gone);
    }
}

/// This thread's device of one kind, opened if the scope has none yet.
fn device<T>(slot: fn(&mut Devices) -> &mut Option<Rc<T>>, open: fn() -> T) -> Rc<T> {
    if let Some(g) = DEVICES.with(|d| slot(&mut d.borrow_mut()).clone()) {
        return g;
    }
    // Opened outside the borrow: opening may run other tests' helpers, never this cell's.
    let g = Rc::new(open());
    DEVICES.with(|d| *slot(&mut d.borrow_mut()) = Some(g.clone()));
    g
}

/// The default device at `--precision f16`, or why it cannot be opened (the portable family).
fn open_f16() -> Result<Gpu, String> {
    odgpu::logging::init_for_tests();
    let adapter = std::env::var("ODGPU_ADAPTER").ok();
    DeviceOptions::from_env()
        .and_then(|o| Gpu::with_options(adapter.as_deref(), &DeviceOptions { precision: Precision::F16, ..o }))
        .map_err(|e| format!("{e:#}"))
}

/// Runs `f` with this thread's default device at f32 and at f16, both of the same kernel family.
pub fn with_gpu_at_f32_and_f16(f: impl FnOnce(&Gpu, &Gpu)) {
    let _scope = Scope::enter();
    let g = device(|d| &mut d.default, || open(None));
    let h = device(|d| &mut d.f16, open_f16);
    match h.as_ref() {
        Ok(h) => {
            assert_eq!(g.subgroup_size, h.subgroup_size, "the f32 and f16 devices' kernel families");
            f(&g, h)
        }
        Err(e) => panic!("no f16 device: {e}"),
    }
}

/// The default device with guard zones after every tensor (`odgpu::gpu::guard`).
fn open_guarded() -> Gpu {
    odgpu::logging::init_for_tests();
    let adapter = std::env::var("ODGPU_ADAPTER").ok();
    match DeviceOptions::from_env()
        .and_then(|o| Gpu::with_options(adapter.as_deref(), &DeviceOptions { guard: true, ..o }))
    {
        Ok(g) => g,
        Err(e) => panic!("kernel tests need a GPU adapter (CI={}): {e:#}", std::env::var("CI").unwrap_or_default()),
    }
}

/// Runs `f` with this thread's device with guard zones: a kernel that reads past a tensor's end
/// reads NaN, and one that writes past it fails the next readback or sync.
pub fn with_guarded_gpu<R>(f: impl FnOnce(&Gpu) -> R) -> R {
    let _scope = Scope::enter();
    f(&device(|d| &mut d.guarded, open_guarded))
}

/// The default device as `odgpu` opens it (`ODGPU_ADAPTER`, `ODGPU_KERNELS`), or with subgroups
/// allowed or not.
fn open(subgroups: Option<bool>) -> Gpu {
    odgpu::logging::init_for_tests();
    let adapter = std::env::var("ODGPU_ADAPTER").ok();
    let opened = match subgroups {
        None => Gpu::with_adapter(adapter.as_deref()),
        Some(allow) => DeviceOptions::from_env()
            .and_then(|o| Gpu::with_options(adapter.as_deref(), &DeviceOptions { subgroups: allow, ..o })),
    };
    match opened {
        Ok(g) => g,
        // Never a skip: without an adapter every GPU test fails (CI installs lavapipe).
        Err(e) => panic!("kernel tests need a GPU adapter (CI={}): {e:#}", std::env::var("CI").unwrap_or_default()),
    }
}

/// Runs `f` with this thread's GPU (its pipelines stay cached for the rest of the call).
pub fn with_gpu<R>(f: impl FnOnce(&Gpu) -> R) -> R {
    let _scope = Scope::enter();
    f(&device(|d| &mut d.default, || open(None)))
}

/// Runs `f` on the default device and, where that runs the subgroup kernels, again with the
/// portable ones; only on the default device when `ODGPU_KERNELS` names a family (CI runs the
/// kernel tests once per family and subgroup width).
pub fn with_each_gpu(mut f: impl FnMut(&Gpu)) {
    let _scope = Scope::enter();
    let g = device(|d| &mut d.default, || open(None));
    f(&g);
    let auto = KernelChoice::from_env().expect("ODGPU_KERNELS") == KernelChoice::Auto;
    if g.subgroup_size.is_some() && auto {
        let p = device(|d| &mut d.portable, || open(Some(false)));
        assert!(p.subgroup_size.is_none());
        f(&p)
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
