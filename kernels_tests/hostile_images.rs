//! An image whose header claims more pixels than any camera makes (a 68-byte PNG claiming
//! 100000 x 100000, 30 GB of RGB once decoded) is refused on every path that reads an image,
//! with the file's name and its claimed size, and the process lives to say so: the library
//! loaders, `odgpu infer` (one file, a folder, the side-by-side preview), the training loader and
//! `odgpu stereo`. (Python's `read_image` is tested in python/tests.)

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use odgpu::io::image::{check_size, load_rgb, MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE};

fn bomb() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/fixtures/hostile/claims_100000x100000.png")
}

fn good() -> PathBuf {
    crate::model_parity::fixtures().join("square.png")
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("odgpu-hostile-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn odgpu(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_odgpu")).args(args).output().expect("run odgpu")
}

/// The bomb's refusal: the file named, its claim, the limits; no panic, no abort.
fn refused(msg: &str, file: &str) {
    for n in [file, "image too large", "100000 x 100000", "at most 100 megapixels"] {
        assert!(msg.contains(n), "the message lacks '{n}':\n{msg}");
    }
    for n in ["panicked", "memory allocation", "backtrace"] {
        assert!(!msg.contains(n), "not an error message ('{n}'):\n{msg}");
    }
}

/// A command that refused the bomb exited with an error code of its own, not by a signal.
fn exited_with_error(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(1), "odgpu must exit 1, not by a signal ({:?}):\n{err}", o.status);
    err
}

#[test]
fn the_size_limits_are_a_hundred_megapixels_and_65535_a_side() {
    let p = Path::new("x.png");
    assert!(check_size(p, 10_000, 10_000, 8 * MAX_IMAGE_PIXELS).is_ok(), "100 MP of 16-bit RGBA is read");
    assert!(check_size(p, 65_535, 1_000, 0).is_ok());
    assert!(check_size(p, 10_001, 10_000, 0).is_err());
    assert!(check_size(p, MAX_IMAGE_SIDE + 1, 1, 0).is_err());
    assert!(check_size(p, 1, MAX_IMAGE_SIDE + 1, 0).is_err());
    assert!(check_size(p, 100, 100, 2 << 30).is_err(), "the decoded bytes are bounded too");
}

#[test]
fn a_file_too_small_for_its_claim_is_refused_and_the_densest_real_coding_is_not() {
    use image::ImageFormat::{Jpeg, Png};
    use odgpu::io::image::check_can_hold;
    let p = Path::new("x");
    // The densest deflate there is: 20000 x 20000 zeros at 1 bit, zlib level 9, in 48685 bytes
    // (tools/make_fuzz_seeds.py's bomb_deflate), 1027:1 where deflate's limit is 1032:1.
    assert!(check_can_hold(p, Some(Png), 48_685, 20_000, 20_000, 1).is_ok());
    assert!(check_can_hold(p, Some(Png), 68, 9000, 9000, 24).is_err());
    assert!(check_can_hold(p, Some(Png), 68, 64, 64, 24).is_ok(), "small images always pass");
    // A JPEG's floor is 2 bits an 8x8 block (baseline), 1 (a progressive DC scan).
    assert!(check_can_hold(p, Some(Jpeg), 693, 8197, 7430, 24).is_err(), "the fuzzer's 61-megapixel filler");
    assert!(check_can_hold(p, Some(Jpeg), 8197 * 7430 / 512, 8197, 7430, 24).is_ok());
    let e = format!(
        "{:#}",
        load_rgb(&Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/image/bomb_jpeg_8197x7430_in_693_bytes.jpg"))
            .unwrap_err()
    );
    assert!(e.contains("693 bytes cannot hold the 8197 x 7430 pixels"), "{e}");
}

#[test]
fn the_library_refuses_the_bomb_as_an_image_and_as_a_depth_png() {
    let e = format!("{:#}", load_rgb(&bomb()).unwrap_err());
    refused(&e, "claims_100000x100000.png");
    let e = format!("{:#}", odgpu::io::depth_files::read_png16(&bomb()).unwrap_err());
    refused(&e, "claims_100000x100000.png");
    // A JPEG's frame header claiming 65500 x 65500 (4.3 gigapixels).
    let jpeg = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/image/bomb_jpeg_65500x65500.jpg");
    let e = format!("{:#}", load_rgb(&jpeg).unwrap_err());
    assert!(e.contains("image too large") && e.contains("65500 x 65500"), "{e}");
}

#[test]
fn infer_refuses_the_bomb_from_a_file_and_with_the_side_by_side_preview() {
    let dir = scratch("infer");
    let model = crate::model_parity::fixtures().join("hf");
    let bomb = bomb();
    for extra in [&[][..], &["--color", s(&dir.join("c.png")), "--side-by-side"][..]] {
        let out = dir.join("d.npy");
        let mut args = vec!["infer", "--model", s(&model), "--input", s(&bomb), "--output", s(&out)];
        args.extend_from_slice(extra);
        let o = odgpu(&args);
        refused(&exited_with_error(&o), "claims_100000x100000.png");
        assert!(!out.exists() && !dir.join("c.png").exists(), "nothing is written for the refused image");
    }
}

#[test]
fn infer_over_a_folder_names_the_bomb_and_writes_the_rest() {
    let dir = scratch("folder");
    let input = dir.join("in");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::copy(bomb(), input.join("bomb.png")).unwrap();
    std::fs::copy(good(), input.join("good.png")).unwrap();
    let out = dir.join("out");
    let model = crate::model_parity::fixtures().join("hf");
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
        "--color",
        s(&dir.join("colors")),
        "--side-by-side",
    ]);
    let err = exited_with_error(&o);
    refused(&err, "bomb.png");
    assert!(err.contains("1 of 2 images failed"), "{err}");
    assert!(out.join("good.npy").is_file() && dir.join("colors/good.png").is_file());
    assert!(!out.join("bomb.npy").exists());
}

#[test]
fn the_training_loader_skips_the_bomb_naming_it_and_keeps_the_other_sample() {
    use odgpu::data::augment::Augment;
    let dir = scratch("train");
    std::fs::copy(bomb(), dir.join("bomb.png")).unwrap();
    std::fs::copy(good(), dir.join("good.png")).unwrap();
    let img = load_rgb(&good()).unwrap();
    let depth = odgpu::io::depth_files::DepthMap {
        width: img.width,
        height: img.height,
        data: vec![5.0; img.width * img.height],
    };
    odgpu::io::depth_files::write_png16(&dir.join("sparse.png"), &depth).unwrap();
    std::fs::write(dir.join("train.txt"), "bomb.png sparse.png - 300\ngood.png sparse.png - 300\n").unwrap();
    let ds = odgpu::data::dataset::Dataset::from_manifest(&dir.join("train.txt")).unwrap();
    let aug = Augment {
        crop: (28, 28),
        random_crop: false,
        flip: false,
        scale_min: 1.0,
        scale_max: 1.0,
        ..Default::default()
    };
    let b = odgpu::train::loader::make_batch(&[ds], &[(0, 0), (0, 1)], &aug, 300.0, 0);
    assert_eq!(b.size, 1, "the good sample is in the batch");
    assert_eq!(b.skipped.len(), 1, "{:?}", b.skipped);
    refused(&b.skipped[0], "bomb.png");
}

#[test]
fn stereo_refuses_the_bomb_as_either_image() {
    let dir = scratch("stereo");
    for (l, r) in [(bomb(), good()), (good(), bomb())] {
        let o = odgpu(&["stereo", "--left", s(&l), "--right", s(&r), "--output", s(&dir.join("d.npy"))]);
        refused(&exited_with_error(&o), "claims_100000x100000.png");
    }
}
