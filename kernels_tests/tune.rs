//! `odgpu tune` end to end on the tiny preset: the file it writes is read by a second process,
//! whose kernels run at the file's tiles; a wrong candidate (the test hook) is refused and
//! remembered, and a fast one whose compile takes too much memory (the other hook) is left out;
//! foreign, outdated and corrupt files are ignored with one line, never a panic.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use odgpu::tiles::TuningFile;

use crate::model_parity::fixtures;

/// odgpu with its own cache folder, so that neither the user's tuning files nor another test's
/// are read.
fn odgpu(cache: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_odgpu"));
    c.args(args).env("XDG_CACHE_HOME", cache).env_remove("ODGPU_TUNE").env_remove("ODGPU_TUNE_TEST_WRONG");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run odgpu")
}

fn ok(out: &Output) -> (String, String) {
    let (o, e) = (String::from_utf8_lossy(&out.stdout).to_string(), String::from_utf8_lossy(&out.stderr).to_string());
    assert!(out.status.success(), "odgpu failed:\n{o}\n{e}");
    assert!(!e.contains("panicked"), "a panic:\n{e}");
    (o, e)
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("odgpu-tune-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The one tuning file in the cache folder.
fn tuning_file(cache: &Path) -> PathBuf {
    let dir = cache.join("odgpu");
    let files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.extension().is_some_and(|x| x == "json") && !p.file_name().unwrap().to_string_lossy().starts_with('.')
        })
        .collect();
    assert_eq!(files.len(), 1, "one tuning file expected in {}: {files:?}", dir.display());
    files[0].clone()
}

/// `bench infer --profile`'s tile lines: (kernel, shape key, configuration with its source).
fn tiles_of(stdout: &str) -> Vec<String> {
    stdout
        .lines()
        .skip_while(|l| !l.starts_with("tiles ("))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .map(|l| l.trim().to_string())
        .collect()
}

fn bench_tiles(cache: &Path, env: &[(&str, &str)]) -> (Vec<String>, String) {
    let (o, e) =
        ok(&odgpu(cache, &["bench", "infer", "--preset", "tiny", "--size", "56", "--reps", "1", "--profile"], env));
    (tiles_of(&o), e)
}

#[test]
fn tune_writes_a_file_that_a_second_process_uses_and_refuses_a_wrong_candidate() {
    let cache = scratch("use");
    // Before tuning: infer says there is no tuning file, once, and runs the plan's tiles.
    let img = fixtures().join("odd.png");
    let model = fixtures().join("original.safetensors");
    let depth = cache.join("d.npy");
    let args = [
        "infer",
        "--model",
        model.to_str().unwrap(),
        "--input",
        img.to_str().unwrap(),
        "--output",
        depth.to_str().unwrap(),
        "--input-size",
        "56",
    ];
    let (_, e) = ok(&odgpu(&cache, &args, &[]));
    assert_eq!(e.matches("no tuning file for").count(), 1, "{e}");
    let (before, _) = bench_tiles(&cache, &[]);
    assert!(!before.is_empty() && before.iter().all(|t| t.ends_with("(plan)")), "{before:?}");

    // Tune, with the test hooks corrupting the result of one GEMM candidate and making another
    // one twice as fast with a compile 100 GB heavier than it took.
    let (o, e) = ok(&odgpu(
        &cache,
        &["tune", "--preset", "tiny", "--size", "56", "--reps", "1"],
        &[("ODGPU_TUNE_TEST_WRONG", "gemm:16x1"), ("ODGPU_TUNE_TEST_HEAVY", "gemm:16x2")],
    ));
    let text = format!("{o}{e}");
    assert!(text.contains("gemm 16x1: refused: wrong: C element 0"), "{text}");
    // The heavy one was the fastest by far (so time alone would have chosen it) and is left out.
    let line = text.lines().find(|l| l.trim_start().starts_with("gemm 16x2: ") && l.contains("per pass"));
    let line = line.unwrap_or_else(|| panic!("no timing line for gemm 16x2: {text}"));
    let ratio: f64 = line.split(", ").nth(1).and_then(|r| r.split_whitespace().next()).unwrap().parse().unwrap();
    assert!(ratio < 0.8 && line.contains("compile +1000"), "{line}");
    assert!(text.contains("gemm 16x2: left out: its compile took +1000"), "{text}");
    let path = tuning_file(&cache);
    let file = TuningFile::read(&path).unwrap().unwrap();
    assert!(file.refused.iter().any(|r| r.kernel.name() == "gemm" && r.config == "16x1" && r.why.starts_with("wrong")));
    for kernel in ["gemm", "conv", "attention"] {
        let any = file.choices.iter().find(|c| c.kernel.name() == kernel && c.shape.is_none());
        let any = any.unwrap_or_else(|| panic!("{kernel}: no choice for any shape: {:?}", file.choices));
        assert!(any.ms > 0.0 && any.default_ms.is_some(), "{any:?}");
    }
    assert!(
        !file.choices.iter().any(|c| c.kernel.name() == "gemm" && (c.config == "16x1" || c.config == "16x2")),
        "{:?}",
        file.choices
    );

    // A second process reads it: info shows it, every tuned kernel runs at the file's tile (its
    // own shape's where the file has one, else the any-shape tile, which the GEMM may narrow to
    // one column group).
    let (info, _) = ok(&odgpu(&cache, &["info"], &[]));
    assert!(info.contains(&format!("tuning: {}", path.display())), "{info}");
    assert!(info.contains("tuned for tiny 56x56, inference"), "{info}");
    let (after, _) = bench_tiles(&cache, &[]);
    assert_eq!(after.len(), before.len(), "{after:?} against {before:?}");
    for t in &after {
        let mut parts = t.split_whitespace();
        let (kernel, shape, config) = (parts.next().unwrap(), parts.next().unwrap(), parts.next().unwrap());
        let key: usize = shape.split('=').nth(1).unwrap().parse().unwrap();
        let of = |s: Option<usize>| file.choices.iter().find(|c| c.kernel.name() == kernel && c.shape == s);
        match of(Some(key)) {
            Some(c) => assert!(config == c.config && t.ends_with("(tuned)"), "{t}: the file says {}", c.config),
            None => {
                let any = &of(None).unwrap().config;
                let narrowed = format!("{}x1", any.split('x').next().unwrap());
                assert!(
                    t.ends_with("(tuned, any shape)") && (config == any || config == narrowed),
                    "{t}: any is {any}"
                );
            }
        }
    }
    // A file that says what the plan never would: per shape 16x2, for any other 8x1.
    let gemm_choice = |shape: Option<usize>, config: &str| odgpu::tiles::Choice {
        kernel: odgpu::tiles::TunedKernel::Gemm,
        shape,
        config: config.into(),
        ms: 1.0,
        default_config: "32x2".into(),
        default_ms: None,
    };
    let mut forced = file.clone();
    forced.choices.retain(|c| c.kernel.name() != "gemm");
    for t in before.iter().filter(|t| t.starts_with("gemm ")) {
        let key: usize = t.split_whitespace().nth(1).unwrap().split('=').nth(1).unwrap().parse().unwrap();
        forced.choices.push(gemm_choice(Some(key), "16x2"));
    }
    forced.choices.push(gemm_choice(None, "8x1"));
    forced.write(&path).unwrap();
    let (tiles, _) = bench_tiles(&cache, &[]);
    let gemm: Vec<_> = tiles.iter().filter(|t| t.starts_with("gemm ")).collect();
    assert!(!gemm.is_empty() && gemm.iter().all(|t| t.ends_with("16x2 (tuned)")), "{tiles:?}");
    forced.choices.retain(|c| !(c.kernel.name() == "gemm" && c.shape.is_some()));
    forced.write(&path).unwrap();
    let (tiles, _) = bench_tiles(&cache, &[]);
    let gemm: Vec<_> = tiles.iter().filter(|t| t.starts_with("gemm ")).collect();
    assert!(!gemm.is_empty() && gemm.iter().all(|t| t.ends_with("8x1 (tuned, any shape)")), "{tiles:?}");
    file.write(&path).unwrap();
    // Infer no longer says there is no file.
    let (_, e) = ok(&odgpu(&cache, &args, &[]));
    assert!(!e.contains("no tuning file"), "{e}");
    // ODGPU_TUNE=off: the plan again.
    let (off, _) = bench_tiles(&cache, &[("ODGPU_TUNE", "off")]);
    assert_eq!(off, before);

    // Tuned again: the refused candidate is not tried again (the budget of 0 s tries nothing).
    let (o, e) = ok(&odgpu(&cache, &["tune", "--preset", "tiny", "--size", "56", "--budget-s", "0"], &[]));
    assert!(format!("{o}{e}").contains("gemm 16x1: skipped, refused before on this driver: wrong"), "{o}{e}");
    let _ = std::fs::remove_dir_all(&cache);
}

#[test]
fn foreign_outdated_and_corrupt_tuning_files_are_ignored_with_one_line() {
    let cache = scratch("foreign");
    // A valid file for this device, written by a fast tune of nothing (budget 0: the plan only
    // records shapes), then filled with one choice by hand.
    ok(&odgpu(&cache, &["tune", "--preset", "tiny", "--size", "56", "--budget-s", "0"], &[]));
    let path = tuning_file(&cache);
    let good = TuningFile::read(&path).unwrap().unwrap();
    let cases: Vec<(&str, Box<dyn Fn(&mut TuningFile)>, &str)> = vec![
        (
            "another driver version",
            Box::new(|f| f.device.driver_info.push_str(" (another build)")),
            "its driver version is",
        ),
        ("another adapter", Box::new(|f| f.device.name = "NVIDIA GeForce RTX 4090".into()), "its adapter is 'NVIDIA"),
        ("another odgpu", Box::new(|f| f.odgpu = "0.0.1".into()), "it was made by odgpu 0.0.1"),
        (
            "a tile out of range",
            Box::new(|f| {
                f.choices.push(odgpu::tiles::Choice {
                    kernel: odgpu::tiles::TunedKernel::Gemm,
                    shape: None,
                    config: "99x9".into(),
                    ms: 1.0,
                    default_config: "32x2".into(),
                    default_ms: None,
                })
            }),
            "'99x9' is not a gemm tile",
        ),
    ];
    for (what, change, why) in cases {
        let mut f = good.clone();
        change(&mut f);
        f.write(&path).unwrap();
        let (tiles, e) = bench_tiles(&cache, &[]);
        assert_eq!(e.matches("ignoring the tuning file").count(), 1, "{what}: {e}");
        assert!(e.contains(&path.display().to_string()) && e.contains(why), "{what}: {e}");
        assert!(tiles.iter().all(|t| t.ends_with("(plan)")), "{what}: {tiles:?}");
    }
    for (what, bytes) in
        [("not JSON", &b"{ this is not json"[..]), ("empty", &b""[..]), ("another format", &br#"{"format": 7}"#[..])]
    {
        std::fs::write(&path, bytes).unwrap();
        let (tiles, e) = bench_tiles(&cache, &[]);
        assert_eq!(e.matches("ignoring the tuning file").count(), 1, "{what}: {e}");
        assert!(e.contains(&path.display().to_string()), "{what}: {e}");
        assert!(tiles.iter().all(|t| t.ends_with("(plan)")), "{what}: {tiles:?}");
        let (info, _) = ok(&odgpu(&cache, &["info"], &[]));
        assert!(info.contains("ignored:"), "{what}: {info}");
    }
    let _ = std::fs::remove_dir_all(&cache);
}
