//! odgpu under `mpirun` (the `mpi` feature): two ranks train exactly as one process with the same
//! global batch does, a resume keeps that and refuses a rank count that does not split the batch,
//! a sharded folder inference writes what one process writes, and a rank that fails or is
//! killed ends the whole job with an error instead of a hang.
//!
//! `cargo test --features mpi --test mpi`; needs `mpirun` (Open MPI) and a Vulkan adapter
//! (lavapipe). Runs as root under CI: Open MPI is told that is allowed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use odgpu::model::weights::read_safetensors;
use odgpu::train::{read_records, Record};

/// The jobs run one at a time: each rank of a job wants the machine's cores.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// A job may take this long; past it the test fails as a hang.
const DEADLINE: Duration = Duration::from_secs(600);

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_odgpu")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("odgpu-mpi-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `cmd` to its end, or kills it and fails the test at the deadline.
fn run_until_deadline(mut cmd: Command, what: &str) -> Output {
    let begin = Instant::now();
    let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("start the job");
    // Drained while it runs, so a full pipe cannot stall it.
    let (mut out, mut err) = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let out_reader = std::thread::spawn(move || {
        let mut v = Vec::new();
        std::io::Read::read_to_end(&mut out, &mut v).ok();
        v
    });
    let err_reader = std::thread::spawn(move || {
        let mut v = Vec::new();
        std::io::Read::read_to_end(&mut err, &mut v).ok();
        v
    });
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if begin.elapsed() > DEADLINE {
            child.kill().ok();
            child.wait().ok();
            panic!("{what} still ran after {} s: a hang", DEADLINE.as_secs());
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    Output { status, stdout: out_reader.join().unwrap(), stderr: err_reader.join().unwrap() }
}

/// `mpirun -np N` of the given programs (one `-np 1` block per entry when `mpmd`), each rank
/// with one lavapipe thread so two ranks share the two cores of a CI machine.
fn mpirun(blocks: &[(usize, Vec<String>)]) -> Output {
    let mut cmd = Command::new("mpirun");
    cmd.args(["--allow-run-as-root", "--oversubscribe"]);
    // Ranks that wait for another yield the core to it rather than spin.
    cmd.env("OMPI_MCA_mpi_yield_when_idle", "1");
    for (i, (n, argv)) in blocks.iter().enumerate() {
        if i > 0 {
            cmd.arg(":");
        }
        cmd.args(["-np", &n.to_string(), "-x", "LP_NUM_THREADS=1"]);
        cmd.args(argv);
    }
    run_until_deadline(cmd, "mpirun")
}

fn odgpu_argv(args: &[&str]) -> Vec<String> {
    std::iter::once(bin()).chain(args.iter().copied()).map(String::from).collect()
}

fn single(args: &[&str]) -> Output {
    let mut cmd = Command::new(bin());
    cmd.args(args);
    run_until_deadline(cmd, "odgpu")
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

fn ok(out: Output) -> String {
    let t = text(&out);
    assert!(out.status.success(), "the job failed:\n{t}");
    t
}

fn failed(out: Output, needles: &[&str]) -> String {
    let t = text(&out);
    assert!(!out.status.success(), "expected the job to fail, it succeeded:\n{t}");
    for n in needles {
        assert!(t.contains(n), "the output lacks '{n}':\n{t}");
    }
    assert!(!t.contains("panicked"), "a panic is not an error message:\n{t}");
    t
}

/// Small synthetic training and validation sets (4 street frames with dense depth and 4 orchard
/// frames with LiDAR only; one frame of each to validate), generated once.
fn data() -> &'static Vec<String> {
    static DATA: OnceLock<Vec<String>> = OnceLock::new();
    DATA.get_or_init(|| {
        let base = scratch("data");
        let layout = ["--sequences", "1", "--frames", "4", "--val-sequences", "1", "--val-frames", "1"];
        let mut args = vec!["train", "--out", s(&base), "--epochs", "0"];
        args.extend(layout);
        ok(single(&args));
        let d = base.join("data");
        [
            ("--data", "train/street:dense"),
            ("--data", "train/orchard:sparse"),
            ("--val", "val/street:dense"),
            ("--val", "val/orchard:sparse"),
        ]
        .iter()
        .flat_map(|(flag, spec)| [flag.to_string(), format!("{}/{spec}", s(&d))])
        .collect()
    })
}

/// A training command on the shared data: batches of 8 in micro-batches of 2, so each step is
/// four forward passes (two per rank of two), one step per epoch.
fn train_args<'a>(out: &'a Path, epochs: &'a str, resume: bool) -> Vec<&'a str> {
    let mut a = vec!["train", "--out", s(out), "--epochs", epochs, "--batch", "8", "--micro-batch", "2"];
    a.extend(["--crop", "112x154", "--lr", "1e-3", "--t-max", "3"]);
    if resume {
        a.push("--resume");
    }
    a.extend(data().iter().map(String::as_str));
    a
}

fn weights(run: &Path) -> BTreeMap<String, Vec<f32>> {
    read_safetensors(&run.join("checkpoint.safetensors"))
        .unwrap()
        .tensors
        .into_iter()
        .map(|(k, t)| (k, t.data))
        .collect()
}

/// The weights after each of three steps, and the records.
fn three_steps(run: &Path, job: impl Fn(&[&str]) -> Output) -> (Vec<BTreeMap<String, Vec<f32>>>, Vec<Record>, String) {
    let mut after = Vec::new();
    let mut said = String::new();
    for (epochs, resume) in [("1", false), ("2", true), ("3", true)] {
        said += &ok(job(&train_args(run, epochs, resume)));
        after.push(weights(run));
    }
    (after, read_records(&run.join("metrics.jsonl")).unwrap(), said)
}

/// Element-wise within abs + rel x |one|: the ranks' summed gradients are added in another order
/// than one process accumulates them, so agreement is to f32 rounding, not necessarily exact.
fn assert_weights_close(step: usize, one: &BTreeMap<String, Vec<f32>>, two: &BTreeMap<String, Vec<f32>>) {
    assert_eq!(one.keys().collect::<Vec<_>>(), two.keys().collect::<Vec<_>>());
    for (k, a) in one {
        let b = &two[k];
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-6 + 1e-5 * x.abs(),
                "after step {step}, {k}[{i}]: one process {x}, two ranks {y}"
            );
        }
    }
}

#[test]
fn two_ranks_train_as_one_process_with_the_same_global_batch() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (run1, run2) = (scratch("one"), scratch("two"));
    let (w1, r1, _) = three_steps(&run1, single);
    let (w2, r2, said) = three_steps(&run2, |args| mpirun(&[(2, odgpu_argv(args))]));
    assert!(said.contains("data-parallel over 2 ranks: 2 micro-batch(es) of 2 per step on each"), "{said}");
    assert!(said.contains("resuming"), "{said}");
    for (step, (a, b)) in w1.iter().zip(&w2).enumerate() {
        assert_weights_close(step + 1, a, b);
    }
    // Training moved the weights: the comparison is not of three copies of the start.
    assert!(w1[0] != w1[2], "the weights did not change between steps 1 and 3");
    // One record per validation: before training and after each step's epoch, once each.
    assert_eq!(r1.len(), 4);
    assert_eq!(r2.len(), 4, "rank 0 alone records (metrics.jsonl)");
    for (a, b) in r1.iter().zip(&r2) {
        assert_eq!((a.step, a.epoch), (b.step, b.epoch));
        match (a.loss, b.loss) {
            (Some(x), Some(y)) => assert!((x - y).abs() <= 1e-6 * x.abs(), "epoch {}: loss {x} against {y}", a.epoch),
            (x, y) => assert_eq!(x, y),
        }
        // Validation is sharded over the ranks and its sums reduced.
        for (set, m) in &a.sets {
            let n = &b.sets[set];
            assert!(
                (m.abs_rel - n.abs_rel).abs() <= 1e-5 * m.abs_rel,
                "{set} AbsRel {} against {}",
                m.abs_rel,
                n.abs_rel
            );
            assert!((m.rmse - n.rmse).abs() <= 1e-5 * m.rmse, "{set} RMSE {} against {}", m.rmse, n.rmse);
        }
    }
    // The same files, written once (by rank 0), and nothing else.
    let names = |d: &Path| {
        let mut v: Vec<String> =
            std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        v.sort();
        v
    };
    assert_eq!(names(&run1), names(&run2));
    // A resume on 3 ranks cannot split 4 passes per step: every rank stops, with the reason.
    let refused = failed(
        mpirun(&[(3, odgpu_argv(&train_args(&run2, "4", true)))]),
        &["4 forward pass(es) per step, which do not split evenly over 3 ranks"],
    );
    // Every rank finds this alike, so they exit together and rank 0 alone says it: no MPI_Abort.
    assert_eq!(refused.matches("do not split evenly").count(), 1, "said once, by rank 0:\n{refused}");
    assert!(!refused.contains("MPI_ABORT"), "a refusal every rank reaches needs no abort:\n{refused}");
    assert_eq!(read_records(&run2.join("metrics.jsonl")).unwrap().len(), 4, "the refused resume wrote nothing");
}

#[test]
fn sharded_folder_inference_writes_what_one_process_writes() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/fixtures/dav2_tiny");
    let dir = scratch("infer");
    let input = dir.join("in");
    std::fs::create_dir_all(&input).unwrap();
    // Three images of three sizes: rank 0 takes two, rank 1 one.
    for name in ["odd.png", "square.png", "wide.png"] {
        std::fs::copy(fixtures.join(name), input.join(name)).unwrap();
    }
    let model = fixtures.join("original.safetensors");
    let (out1, out2) = (dir.join("one"), dir.join("two"));
    let args = |out: &Path| {
        ["infer", "--model", s(&model), "--input", s(&input), "--output", s(out), "--format", "npy"]
            .map(String::from)
            .to_vec()
    };
    ok(single(&args(&out1).iter().map(String::as_str).collect::<Vec<_>>()));
    let said = ok(mpirun(&[(2, std::iter::once(bin().to_string()).chain(args(&out2)).collect())]));
    assert!(said.contains("3 of 3 images"), "rank 0 reports the job's total:\n{said}");
    assert!(said.contains("over 2 ranks"), "{said}");
    assert_eq!(said.matches("3 of 3 images").count(), 1, "only rank 0 prints the total:\n{said}");
    for name in ["odd.npy", "square.npy", "wide.npy"] {
        let (a, b) = (std::fs::read(out1.join(name)).unwrap(), std::fs::read(out2.join(name)).unwrap());
        assert!(a == b, "{name} differs between one process and two ranks");
    }
    // One image does not split: both ranks refuse alike, rank 0 alone says so, nobody aborts.
    let one_image = input.join("odd.png");
    let argv =
        odgpu_argv(&["infer", "--model", s(&model), "--input", s(&one_image), "--output", s(&dir.join("x.npy"))]);
    let refused = failed(mpirun(&[(2, argv)]), &["one image does not split over 2 ranks"]);
    assert_eq!(refused.matches("does not split").count(), 1, "said once, by rank 0:\n{refused}");
    assert!(!refused.contains("MPI_ABORT"), "a refusal every rank reaches needs no abort:\n{refused}");
}

#[test]
fn a_rank_that_fails_or_is_killed_ends_the_job() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = scratch("fails");
    let args = train_args(&run, "50", false);
    // Rank 1 cannot open its adapter: it says so, and rank 0 (waiting for it) is ended too.
    let mut bad = vec!["env".to_string(), "ODGPU_ADAPTER=no-such-adapter".to_string()];
    bad.extend(odgpu_argv(&args));
    failed(mpirun(&[(1, odgpu_argv(&args)), (1, bad)]), &["rank 1 of 2", "no GPU adapter matches 'no-such-adapter'"]);
    // Rank 1 is killed in the middle of the run: the job ends with an error instead of waiting.
    let run = scratch("killed");
    let args = train_args(&run, "50", false);
    let mut killed = vec!["timeout".to_string(), "-s".to_string(), "KILL".to_string(), "20".to_string()];
    killed.extend(odgpu_argv(&args));
    let begin = Instant::now();
    failed(mpirun(&[(1, odgpu_argv(&args)), (1, killed)]), &[]);
    assert!(begin.elapsed() < Duration::from_secs(300), "the job took {:?} to end", begin.elapsed());
}

#[test]
fn sharded_lidar_projection_writes_what_one_process_writes() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let calib = Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/fixtures/kitti_2011_09_26");
    let dir = scratch("project");
    let velo = dir.join("velo");
    std::fs::create_dir_all(&velo).unwrap();
    // Three scans of a grid of points ahead of the car, each shifted: rank 0 takes two, rank 1 one.
    for f in 0..3 {
        let pts: Vec<[f32; 4]> = (0..2000)
            .map(|i| [5.0 + (i % 50) as f32 * 0.6 + f as f32, -8.0 + (i / 50) as f32 * 0.4, -1.0, 0.5])
            .collect();
        odgpu::lidar::velodyne::write_bin(&velo.join(format!("{f:010}.bin")), &pts).unwrap();
    }
    let args = |out: &Path| {
        ["project", "--calib-dir", s(&calib), "--velo", s(&velo), "--output", s(out), "--format", "npy"]
            .map(String::from)
            .to_vec()
    };
    let (out1, out2) = (dir.join("one"), dir.join("two"));
    let one = ok(single(&args(&out1).iter().map(String::as_str).collect::<Vec<_>>()));
    let two = ok(mpirun(&[(2, std::iter::once(bin().to_string()).chain(args(&out2)).collect())]));
    // The same totals, printed once.
    let total = |t: &str| t.lines().find(|l| l.starts_with("3 frames")).map(str::to_string);
    assert!(total(&one).is_some(), "{one}");
    assert_eq!(total(&one).map(|l| l.replace(s(&out1), "OUT")), total(&two).map(|l| l.replace(s(&out2), "OUT")));
    assert_eq!(two.matches("3 frames").count(), 1, "{two}");
    for f in 0..3 {
        let name = format!("{f:010}.npy");
        assert!(std::fs::read(out1.join(&name)).unwrap() == std::fs::read(out2.join(&name)).unwrap(), "{name} differs");
    }
}
