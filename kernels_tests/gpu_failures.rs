//! The GPU says no. Out of memory, through a device-memory budget (`ODGPU_GPU_MEMORY`,
//! `gpu::memory`): a buffer or texture past it is an error naming what was being made and how
//! big, and the device keeps working. A lost device (`ODGPU_LOSE_DEVICE_AFTER`, `gpu::lost`): every
//! call after it is an error saying so, never a hang. Either way `odgpu infer` writes no depth
//! file for an image it could not finish and names each one, and training keeps its last
//! checkpoint whole.

use std::path::Path;
use std::process::{Command, Output};

use odgpu::gpu::{DeviceOptions, Gpu, GPU_MEMORY_ENV, LOSE_DEVICE_ENV};

use crate::common::{read, upload, with_gpu};

const MIB: u64 = 1 << 20;

fn gpu_with(change: impl FnOnce(DeviceOptions) -> DeviceOptions) -> Gpu {
    odgpu::logging::init_for_tests();
    let adapter = std::env::var("ODGPU_ADAPTER").ok();
    let options = change(DeviceOptions::from_env().unwrap());
    match Gpu::with_options(adapter.as_deref(), &options) {
        Ok(g) => g,
        Err(e) => panic!("kernel tests need a GPU adapter (CI={}): {e:#}", std::env::var("CI").unwrap_or_default()),
    }
}

#[test]
fn an_allocation_past_the_budget_is_an_error_naming_it_and_the_device_goes_on() {
    let gpu = gpu_with(|o| DeviceOptions { memory_budget: Some(8 * MIB), ..o });
    let small = gpu.empty(&[512, 1024]).unwrap(); // 2 MiB
    let e = gpu.empty(&[1024, 1024, 4]).err().expect("16 MiB past an 8 MiB budget").to_string();
    for needle in ["out of GPU memory", "[1024, 1024, 4] tensor", "16.0 MiB", "8.0 MiB budget", GPU_MEMORY_ENV] {
        assert!(e.contains(needle), "'{needle}' missing from: {e}");
    }
    let e = gpu.texture(2048, 1024).err().expect("a 32 MiB texture past the budget").to_string();
    assert!(e.contains("2048x1024 staging texture") && e.contains("out of GPU memory"), "{e}");
    // The small tensor's buffer goes back to the pool; a larger one needs its room, so the pool
    // gives the free buffer back to the driver rather than refuse.
    drop(small);
    let big = gpu.empty(&[7 * 256, 1024]).expect("7 MiB fits once the free 2 MiB are released");
    assert!(gpu.held_bytes() <= 8 * MIB, "held {} past the budget", gpu.held_bytes());
    drop(big);
    // The device still computes after the refusals.
    let x: Vec<f64> = (0..1000).map(|i| i as f64 * 0.5).collect();
    let t = odgpu::kernels::elementwise::scale_forward(&gpu, &upload(&gpu, &[1000], &x), 2.0).unwrap();
    assert_eq!(read(&gpu, &t), x.iter().map(|&v| (2.0 * v) as f32).collect::<Vec<_>>());
}

#[test]
fn a_lost_device_makes_every_later_call_an_error_saying_so() {
    let gpu = gpu_with(|o| DeviceOptions { lose_after: Some(3), ..o });
    let x = upload(&gpu, &[256], &vec![1.0; 256]);
    let started = std::time::Instant::now();
    let mut results = Vec::new();
    for _ in 0..6 {
        results.push(odgpu::kernels::elementwise::scale_forward(&gpu, &x, 2.0).map(|_| ()));
    }
    // The dispatches after the third are refused at once; the sync finds the loss too.
    let after: Vec<String> =
        results.iter().skip(3).map(|r| r.as_ref().err().expect("an error after the loss").to_string()).collect();
    for e in after.iter().chain([gpu.sync().err().expect("sync on a lost device").to_string()].iter()) {
        assert!(e.contains("the GPU device was lost") && e.contains("destroyed"), "{e}");
    }
    let e = gpu.empty(&[16]).err().expect("no allocation on a lost device").to_string();
    assert!(e.contains("device was lost"), "{e}");
    assert!(started.elapsed().as_secs() < 30, "a lost device must not hang the caller");
}

fn odgpu_with_budget(budget: &str, args: &[&str]) -> Output {
    odgpu_with(GPU_MEMORY_ENV, budget, args)
}

/// odgpu with one environment variable set, stopped if it runs past two minutes (a hang). Its
/// output goes to files, so that a full pipe cannot stop it.
fn odgpu_with(var: &str, value: &str, args: &[&str]) -> Output {
    static RUNS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let base = std::env::temp_dir().join(format!("odgpu-gpu-failures-{}-{n}", std::process::id()));
    let (out, err) = (base.with_extension("out"), base.with_extension("err"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .env(var, value)
        .args(args)
        .stdout(std::fs::File::create(&out).unwrap())
        .stderr(std::fs::File::create(&err).unwrap())
        .spawn()
        .expect("run odgpu");
    let started = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed().as_secs() > 120 {
            let _ = child.kill();
            panic!("odgpu {args:?} with {var}={value} hung");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let output = Output { status, stdout: std::fs::read(&out).unwrap(), stderr: std::fs::read(&err).unwrap() };
    let _ = (std::fs::remove_file(&out), std::fs::remove_file(&err));
    output
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The budget for the fixture model: room for its weights and a pass at `--input-size 70`, not
/// for one at 518 (lavapipe, 25 December: 70 runs in 4M; 518 needs over 16M and runs in 24M).
const INFER_BUDGET: &str = "8M";

#[test]
fn infer_out_of_gpu_memory_or_on_a_lost_device_names_the_image_and_writes_no_depth_file() {
    let dir = std::env::temp_dir().join(format!("odgpu-gpu-memory-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let input = dir.join("in");
    std::fs::create_dir_all(&input).unwrap();
    let fixtures = crate::model_parity::fixtures();
    let model = fixtures.join("hf");
    for n in ["square.png", "wide.png"] {
        std::fs::copy(fixtures.join(n), input.join(n)).unwrap();
    }
    // One image: an error naming the tensor, exit code 1, no file.
    let out = dir.join("d.npy");
    let wide = input.join("wide.png");
    let args = ["infer", "--model", s(&model), "--input", s(&wide), "--output", s(&out)];
    let o = odgpu_with_budget(INFER_BUDGET, &[&args[..], &["--input-size", "518"]].concat());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("out of GPU memory") && err.contains("tensor") && err.contains(GPU_MEMORY_ENV), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!out.exists(), "a depth file from a pass that did not finish");
    // The same budget holds a pass at 70: the refusal was the input's, not the model's.
    let o = odgpu_with_budget(INFER_BUDGET, &[&args[..], &["--input-size", "70"]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.is_file());
    // A device lost part-way through the pass: an error saying so, no file.
    std::fs::remove_file(&out).unwrap();
    let o = odgpu_with(LOSE_DEVICE_ENV, "40", &[&args[..], &["--input-size", "70"]].concat());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("the GPU device was lost") && !err.contains("panicked"), "{err}");
    assert!(!out.exists(), "a depth file from a lost device");
    // A folder: each image is named with the error, none is written, the run fails.
    let outs = dir.join("out");
    let args = ["infer", "--model", s(&model), "--input", s(&input), "--output", s(&outs), "--input-size", "518"];
    let o = odgpu_with_budget(INFER_BUDGET, &args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    for n in ["square.png", "wide.png"] {
        assert!(err.lines().any(|l| l.contains(n) && l.contains("out of GPU memory")), "{n} not named:\n{err}");
    }
    assert!(err.contains("2 of 2 images failed"), "{err}");
    assert_eq!(std::fs::read_dir(&outs).map(|d| d.count()).unwrap_or(0), 0, "files written for failed images");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn training_out_of_gpu_memory_or_on_a_lost_device_fails_and_keeps_the_last_checkpoint_whole() {
    let data = std::env::temp_dir().join(format!("odgpu-gpu-memory-data-{}", std::process::id()));
    let specs = with_gpu(|gpu| crate::train::tiny_data(gpu, &data).0);
    let run = std::env::temp_dir().join(format!("odgpu-gpu-memory-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&run);
    let first = crate::train::tiny_cli_args(&run, &specs, "1");
    let o = Command::new(env!("CARGO_BIN_EXE_odgpu")).args(&first).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // (config.json is rewritten by a resume with more epochs before it trains: it must read.)
    let kept = ["checkpoint.safetensors", "optimizer.safetensors", "best.safetensors", "metrics.jsonl"];
    let before: Vec<Vec<u8>> = kept.iter().map(|f| std::fs::read(run.join(f)).unwrap()).collect();
    let resume = [crate::train::tiny_cli_args(&run, &specs, "2"), vec!["--resume".to_string()]].concat();
    let resume: Vec<&str> = resume.iter().map(|s| s.as_str()).collect();
    let o = odgpu_with_budget(TRAIN_BUDGET, &resume);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "running out of GPU memory is an error, not a crash:\n{err}");
    assert!(err.contains("out of GPU memory") && !err.contains("panicked"), "{err}");
    for (f, b) in kept.iter().zip(&before) {
        assert!(std::fs::read(run.join(f)).unwrap() == *b, "{f} changed when the GPU ran out of memory");
    }
    odgpu::train::TrainConfig::read(&run.join("config.json")).expect("config.json is whole");
    // A device lost in the middle of the epoch: the same.
    let o = odgpu_with(LOSE_DEVICE_ENV, LOSE_DURING_TRAINING, &resume);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "a lost device is an error, not a crash:\n{err}");
    assert!(err.contains("the GPU device was lost") && !err.contains("panicked"), "{err}");
    for (f, b) in kept.iter().zip(&before) {
        assert!(std::fs::read(run.join(f)).unwrap() == *b, "{f} changed when the device was lost");
    }
    // With the memory and the device back, the resume trains the second epoch.
    let o = Command::new(env!("CARGO_BIN_EXE_odgpu")).args(&resume).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let records = odgpu::train::read_records(&run.join("metrics.jsonl")).unwrap();
    assert_eq!(records.iter().map(|r| r.epoch).collect::<Vec<_>>(), [0, 1, 2]);
    let _ = std::fs::remove_dir_all(&run);
    let _ = std::fs::remove_dir_all(&data);
}

/// Room for the tiny model's start, not for its training. 25 December: at 16M the resume failed
/// at 15.8 MiB held on lavapipe but trained on SwiftShader (other tiles, less staging); at 8M it
/// fails on both. Another adapter may need less again.
const TRAIN_BUDGET: &str = "8M";

/// After the resume's model is built, before its save (lavapipe, 25 December: the resume makes
/// between 1000 and 3000 dispatches).
const LOSE_DURING_TRAINING: &str = "1000";
