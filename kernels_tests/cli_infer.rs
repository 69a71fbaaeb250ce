//! `odgpu infer` end to end: every output format, folder mode, and the errors for bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use odgpu::io::depth_files::{read_npy, read_pfm, read_png16};

use crate::common::assert_close;
use crate::model_parity::fixtures;

fn odgpu(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_odgpu")).args(args).output().expect("run odgpu")
}

fn ok(out: &Output) -> String {
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "odgpu failed:\n{text}");
    text
}

fn fails(out: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected a failure, got success: {}", String::from_utf8_lossy(&out.stdout));
    for n in needles {
        assert!(err.contains(n), "stderr lacks '{n}':\n{err}");
    }
    assert!(!err.contains("panicked"), "a panic is not an error message:\n{err}");
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("odgpu-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn infer_writes_npy_matching_pytorch_and_says_no_rescaling_happened() {
    let dir = scratch("npy");
    let model = fixtures().join("hf");
    let out = dir.join("wide.npy");
    let text =
        ok(&odgpu(&["infer", "--model", s(&model), "--input", s(&fixtures().join("wide.png")), "--output", s(&out)]));
    assert!(text.contains("no focal rescaling"), "{text}");
    // A fresh machine's first pass compiles for many seconds: the user is told so beforehand.
    assert!(text.contains("the first forward pass also compiles the kernels"), "{text}");
    let d = read_npy(&out).unwrap();
    assert_eq!((d.height, d.width), (60, 80));
    let case = crate::model_parity::case("wide");
    let want: Vec<f64> = case.tensors["depth"].data.iter().map(|&v| v as f64).collect();
    assert_close("odgpu infer wide.npy", &d.data, &want, 1e-3, 0.0);
}

#[test]
fn infer_formats_agree_and_colour_preview_is_written() {
    let dir = scratch("formats");
    let model = fixtures().join("original.safetensors");
    let img = fixtures().join("odd.png");
    let run = |out: &Path, extra: &[&str]| {
        let mut a = vec!["infer", "--model", s(&model), "--input", s(&img), "--output", s(out), "--input-size", "140"];
        a.extend_from_slice(extra);
        ok(&odgpu(&a))
    };
    let color = dir.join("preview.png");
    run(&dir.join("d.pfm"), &["--color", s(&color), "--colormap", "inferno"]);
    run(&dir.join("d.png"), &[]);
    let text = run(&dir.join("d.ply"), &["--focal", "60"]);
    assert!(text.contains("no focal rescaling: the model carries no mean focal length"), "{text}");
    let pfm = read_pfm(&dir.join("d.pfm")).unwrap();
    let png = read_png16(&dir.join("d.png")).unwrap();
    assert_eq!((pfm.width, pfm.height), (97, 53));
    let want: Vec<f64> = pfm.data.iter().map(|&v| v as f64).collect();
    assert_close("png16 vs pfm", &png.data, &want, 0.5 / 256.0 + 1e-6, 0.0);
    // The preview carries a colour bar (56 rows) under the depth; --side-by-side puts the input
    // to its left (4 columns apart); --no-colour-bar leaves the depth alone.
    let prev = image::open(&color).unwrap();
    assert_eq!((prev.width(), prev.height(), prev.color()), (97, 53 + 56, image::ColorType::Rgb8));
    run(&dir.join("d.npy"), &["--color", s(&color), "--side-by-side", "--range", "0.5:20"]);
    let both = image::open(&color).unwrap().to_rgb8();
    assert_eq!((both.width(), both.height()), (2 * 97 + 4, 53 + 56));
    let input = image::open(&img).unwrap().to_rgb8();
    assert_eq!(both.get_pixel(5, 7), input.get_pixel(5, 7), "the input on the left, as it is");
    run(&dir.join("d.npy"), &["--color", s(&color), "--no-colour-bar"]);
    assert_eq!(image::open(&color).unwrap().height(), 53);
    for (range, says) in [("20:0.5", "MIN:MAX"), ("0:20", "above 0 m")] {
        let o = odgpu(&[
            "infer",
            "--model",
            s(&model),
            "--input",
            s(&img),
            "--output",
            s(&dir.join("x.npy")),
            "--color",
            s(&color),
            "--range",
            range,
        ]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(says), "{range}: {e}");
    }
    let ply = std::fs::read(dir.join("d.ply")).unwrap();
    let header_end = ply.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = String::from_utf8_lossy(&ply[..header_end]);
    assert!(header.contains(&format!("element vertex {}", 97 * 53)), "{header}");
    assert_eq!(ply.len() - header_end, 97 * 53 * 15, "x, y, z float + r, g, b bytes per point");
    // The first point: pixel (0, 0), z = depth, x = (0 - cx) z / f with cx = 48.5.
    let f = |o: usize| f32::from_le_bytes(ply[header_end + o..header_end + o + 4].try_into().unwrap());
    let z = pfm.data[0];
    assert!((f(8) - z).abs() < 1e-4 && (f(0) - (-48.5 * z / 60.0)).abs() < 1e-3, "{} {}", f(0), f(8));
}

#[test]
fn infer_a_folder_with_a_broken_image_reports_it_and_keeps_the_rest() {
    let dir = scratch("folder");
    let input = dir.join("in");
    std::fs::create_dir_all(&input).unwrap();
    for n in ["square.png", "wide.png"] {
        std::fs::copy(fixtures().join(n), input.join(n)).unwrap();
    }
    std::fs::write(input.join("broken.png"), b"not a png").unwrap();
    std::fs::write(input.join("notes.txt"), b"ignored").unwrap();
    let out = dir.join("out");
    let colors = dir.join("colors");
    let model = fixtures().join("hf");
    let args = [
        "infer",
        "--model",
        s(&model),
        "--input",
        s(&input),
        "--output",
        s(&out),
        "--format",
        "npy",
        "--color",
        s(&colors),
        "--input-size",
        "140",
    ];
    let o = odgpu(&args);
    fails(&o, &["broken.png", "1 of 3 images failed"]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("2 of 3 images") && stdout.contains("images/s"), "{stdout}");
    for n in ["square", "wide"] {
        assert!(read_npy(&out.join(format!("{n}.npy"))).is_ok(), "{n}.npy");
        assert!(colors.join(format!("{n}.png")).is_file(), "{n} preview");
    }
    assert!(!out.join("broken.npy").exists());
}

#[test]
fn infer_a_folder_in_batches_gives_what_one_image_at_a_time_gives() {
    // Five images: three of one size (a batch of 2, then one left over when the size changes),
    // two of another, one broken in the middle. Each depth must equal the image's own
    // single-image run (the batch shares the forward pass, not the numbers).
    let dir = scratch("batch");
    let input = dir.join("in");
    std::fs::create_dir_all(&input).unwrap();
    for (n, from) in [("a.png", "square.png"), ("b.png", "wide.png"), ("c.png", "wide.png"), ("e.png", "wide.png")] {
        std::fs::copy(fixtures().join(from), input.join(n)).unwrap();
    }
    std::fs::copy(fixtures().join("odd.png"), input.join("f.png")).unwrap();
    std::fs::write(input.join("d.png"), b"not a png").unwrap();
    let model = fixtures().join("hf");
    let run = |name: &str, batch: &str| {
        let out = dir.join(name);
        let o = odgpu(&[
            "infer",
            "--model",
            s(&model),
            "--input",
            s(&input),
            "--output",
            s(&out),
            "--format",
            "npy",
            "--input-size",
            "140",
            "--batch",
            batch,
        ]);
        fails(&o, &["d.png", "1 of 6 images failed"]);
        (out, String::from_utf8_lossy(&o.stdout).to_string())
    };
    let ((one, one_log), (three, three_log)) = (run("one", "1"), run("three", "3"));
    // a alone (the size changes at b), b c e together (d is skipped), f alone; one at a time, 5.
    assert!(three_log.contains("; 3 forward passes)"), "{three_log}");
    assert!(one_log.contains("; 5 forward passes)"), "{one_log}");
    for n in ["a", "b", "c", "e", "f"] {
        let want: Vec<f64> = read_npy(&one.join(format!("{n}.npy"))).unwrap().data.iter().map(|&v| v as f64).collect();
        let got = read_npy(&three.join(format!("{n}.npy"))).unwrap();
        assert_close(&format!("{n}.npy in a batch of 3"), &got.data, &want, 1e-5, 1e-5);
    }
    assert!(!three.join("d.npy").exists());
    let o =
        odgpu(&["infer", "--model", s(&model), "--input", s(&input), "--output", s(&dir.join("x")), "--batch", "0"]);
    fails(&o, &["--batch"]);
}

#[test]
fn infer_rejects_bad_arguments_with_clear_errors() {
    let dir = scratch("bad");
    let model = fixtures().join("hf");
    let img = fixtures().join("square.png");
    let m = s(&model);
    let i = s(&img);
    let o_txt = dir.join("out.txt");
    fails(
        &odgpu(&["infer", "--model", m, "--input", i, "--output", s(&o_txt)]),
        &["out.txt", ".npy, .png, .pfm or .ply"],
    );
    let o_ply = dir.join("out.ply");
    fails(&odgpu(&["infer", "--model", m, "--input", i, "--output", s(&o_ply)]), &["--focal"]);
    let missing = dir.join("missing.png");
    let o_npy = dir.join("o.npy");
    fails(&odgpu(&["infer", "--model", m, "--input", s(&missing), "--output", s(&o_npy)]), &["missing.png", "no such"]);
    fails(
        &odgpu(&["infer", "--model", m, "--input", i, "--output", s(&o_npy), "--input-size", "500"]),
        &["500", "multiple of"],
    );
    let jpg = dir.join("c.jpg");
    fails(
        &odgpu(&["infer", "--model", m, "--input", i, "--output", s(&o_npy), "--color", s(&jpg)]),
        &["c.jpg", ".png"],
    );
    let nowhere = dir.join("no/such/dir/o.npy");
    fails(
        &odgpu(&["infer", "--model", m, "--input", i, "--output", s(&nowhere), "--input-size", "140"]),
        &["does not exist"],
    );
    let bad_model = dir.join("model.pth");
    std::fs::write(&bad_model, b"x").unwrap();
    fails(
        &odgpu(&["infer", "--model", s(&bad_model), "--input", i, "--output", s(&o_npy)]),
        &["model.pth", "convert_pth.py"],
    );
    fails(
        &odgpu(&["infer", "--model", m, "--input", i, "--output", s(&o_npy), "--focal=-5", "--input-size", "140"]),
        &["--focal"],
    );
    assert!(!o_npy.exists(), "nothing is written for a failed run");
}
