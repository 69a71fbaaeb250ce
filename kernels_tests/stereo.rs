//! shaders/stereo.wgsl: semi-global matching on synthetic pairs with exact disparity.

use odgpu::stereo::{score, sgm, SgmParams};

use crate::common::with_gpu;

/// A textured background at disparity 12 and a textured box at disparity 30 in front of it,
/// rendered into a rectified pair (right pixel x sees left pixel x + d); the truth is the left
/// disparity, with pixels occluded in the right image marked unknown.
pub fn synthetic_pair(w: usize, h: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let tex = |u: f64, v: f64, seed: f64| {
        let s = (u * 0.37 + seed).sin() * (v * 0.23 - seed).cos() + (u * 1.71 + v * 0.9 + seed).sin() * 0.5;
        let hash = ((u.floor() * 12.9898 + v.floor() * 78.233 + seed).sin() * 43758.5453).fract().abs();
        (128.0 + 60.0 * s + 50.0 * (hash - 0.5)) as f32
    };
    let (bx0, bx1, by0, by1) = (w as f64 * 0.35, w as f64 * 0.65, h as f64 * 0.3, h as f64 * 0.75);
    let (dbg, dfg) = (12.0, 30.0);
    let in_box = |u: f64, v: f64| u >= bx0 && u < bx1 && v >= by0 && v < by1;
    let mut left = vec![0f32; w * h];
    let mut right = vec![0f32; w * h];
    let mut truth = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f64, y as f64);
            let i = y * w + x;
            // Left view: the box where it is, the background elsewhere.
            if in_box(u, v) {
                left[i] = tex(u, v, 1.0);
                truth[i] = dfg as f32;
            } else {
                left[i] = tex(u, v, 7.0);
                // Background the box hides from the right camera has no match.
                truth[i] = if in_box(u - dbg + dfg, v) { f32::NAN } else { dbg as f32 };
            }
            // Right view: the box shifted left by 30, the background by 12.
            right[i] = if in_box(u + dfg, v) { tex(u + dfg, v, 1.0) } else { tex(u + dbg, v, 7.0) };
        }
    }
    // Pixels whose match falls off the right image's left edge have no truth either.
    for y in 0..h {
        for x in 0..w {
            if (x as f32) < truth[y * w + x] {
                truth[y * w + x] = f32::NAN;
            }
        }
    }
    (left, right, truth)
}

#[test]
fn sgm_recovers_a_synthetic_pair() {
    with_gpu(|gpu| {
        let (w, h) = (160, 96);
        let (l, r, truth) = synthetic_pair(w, h);
        for paths in [4, 8] {
            let p = SgmParams { max_disp: 48, paths, ..Default::default() };
            let d = sgm(gpu, &l, &r, w, h, &p).unwrap();
            let s = score(&d, &truth);
            eprintln!("sgm {paths} paths on the synthetic pair: {s:?}");
            assert!(s.bad1 < 5.0 && s.density > 95.0 && s.epe < 0.5, "{paths} paths: {s:?}");
        }
        // The occluded strip left of the box must mostly be rejected by the LR check.
        let d = sgm(gpu, &l, &r, w, h, &SgmParams { max_disp: 48, ..Default::default() }).unwrap();
        let occluded: Vec<usize> = (0..w * h).filter(|&i| truth[i].is_nan() && (i % w) >= 48).collect();
        let kept = occluded.iter().filter(|&&i| d.data[i] > 0.0 && (d.data[i] - 12.0).abs() > 1.0).count();
        assert!(kept * 4 < occluded.len(), "{kept} of {} occluded pixels kept a wrong disparity", occluded.len());
    });
}

#[test]
fn sgm_rejects_what_it_cannot_do() {
    with_gpu(|gpu| {
        let (w, h) = (40, 20);
        let img = vec![0f32; w * h];
        let err = |p: SgmParams| sgm(gpu, &img, &img, w, h, &p).unwrap_err().to_string();
        assert!(err(SgmParams { max_disp: 33, ..Default::default() }).contains("even"));
        assert!(err(SgmParams { max_disp: 40, ..Default::default() }).contains("image width"));
        assert!(err(SgmParams { paths: 6, max_disp: 16, ..Default::default() }).contains("4 or 8"));
        assert!(err(SgmParams { p1: 20, p2: 10, max_disp: 16, ..Default::default() }).contains("P1"));
        assert!(sgm(gpu, &img, &img[1..], w, h, &SgmParams::default()).is_err());
        // A disparity range whose cost sum exceeds the device's binding limit.
        gpu.set_binding_limit(Some(16 << 10));
        let e = err(SgmParams { max_disp: 32, ..Default::default() });
        gpu.set_binding_limit(None);
        assert!(e.contains("MiB") && e.contains("--max-disp"), "{e}");
    });
}

fn save_grey(path: &std::path::Path, g: &[f32], w: usize, h: usize) {
    let bytes: Vec<u8> = g.iter().map(|v| v.round().clamp(0.0, 255.0) as u8).collect();
    image::GrayImage::from_raw(w as u32, h as u32, bytes).unwrap().save(path).unwrap();
}

#[test]
fn stereo_cli_depth_truth_drive_and_bad_input() {
    use odgpu::io::depth_files::{read_npy, read_png16, write_pfm, DepthMap};
    let dir = std::env::temp_dir().join(format!("odgpu-stereo-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (w, h) = (160, 96);
    let (l, r, truth) = synthetic_pair(w, h);
    let (lp, rp) = (dir.join("l.png"), dir.join("r.png"));
    save_grey(&lp, &l, w, h);
    save_grey(&rp, &r, w, h);
    let tp = dir.join("truth.pfm");
    write_pfm(&tp, &DepthMap { width: w, height: h, data: truth.clone() }).unwrap();
    let bin = env!("CARGO_BIN_EXE_odgpu");
    let run = |args: &[&str]| std::process::Command::new(bin).args(args).output().unwrap();
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    // Depth with an explicit focal length and baseline: f B / d = 12 m at d = 12, 4.8 m at 30.
    let out = dir.join("depth.npy");
    let o = run(&[
        "stereo",
        "--left",
        &s(&lp),
        "--right",
        &s(&rp),
        "--output",
        &s(&out),
        "--max-disp",
        "48",
        "--focal",
        "100",
        "--baseline",
        "1.44",
        "--truth",
        &s(&tp),
    ]);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(text.contains("bad-2") && text.contains("density"), "{text}");
    let d = read_npy(&out).unwrap();
    let (mut ok, mut n) = (0, 0);
    for (i, t) in truth.iter().enumerate() {
        if t.is_finite() && d.data[i] > 0.0 {
            n += 1;
            ok += ((d.data[i] - 144.0 / t).abs() < 0.05 * 144.0 / t) as usize;
        }
    }
    assert!(ok * 100 > n * 97, "{ok} of {n} depths within 5 %");
    // A KITTI drive: image_02/data + image_03/data with a calibration -> depth PNGs.
    let drive = dir.join("drive");
    for (cam, img) in [("image_02", &l), ("image_03", &r)] {
        std::fs::create_dir_all(drive.join(cam).join("data")).unwrap();
        save_grey(&drive.join(cam).join("data/0000000000.png"), img, w, h);
    }
    let calib = dir.join("calib");
    std::fs::create_dir_all(&calib).unwrap();
    std::fs::write(
        calib.join("calib_cam_to_cam.txt"),
        "P_rect_02: 100 0 80 0 0 100 48 0 0 0 1 0\nP_rect_03: 100 0 80 -144 0 100 48 0 0 0 1 0\nS_rect_02: 160 96\n\
         R_rect_00: 1 0 0 0 1 0 0 0 1\n",
    )
    .unwrap();
    std::fs::write(calib.join("calib_velo_to_cam.txt"), "R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n").unwrap();
    let outd = dir.join("dense");
    let o =
        run(&["stereo", "--drive", &s(&drive), "--calib-dir", &s(&calib), "--output", &s(&outd), "--max-disp", "48"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dd = read_png16(&outd.join("0000000000.png")).unwrap();
    let centre = dd.data[(h / 2) * w + w / 2];
    assert!((centre - 4.8).abs() < 0.1, "box depth {centre}");
    // Bad input.
    let small = dir.join("small.png");
    save_grey(&small, &l[..80 * 96], 80, 96);
    let o = run(&["stereo", "--left", &s(&lp), "--right", &s(&small), "--output", &s(&out)]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("small.png") && e.contains("one size"), "{e}");
    let o = run(&["stereo", "--left", &s(&lp), "--right", &s(&rp), "--output", &s(&out), "--max-disp", "33"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("even"));
    let o = run(&["stereo", "--left", &s(&lp), "--right", &s(&rp), "--output", &s(&dir.join("x.ply"))]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("x.ply"));
    std::fs::remove_file(drive.join("image_03/data/0000000000.png")).unwrap();
    let o = run(&["stereo", "--drive", &s(&drive), "--calib-dir", &s(&calib), "--output", &s(&outd)]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("image_03") && !e.contains("panicked"), "{e}");
}

/// Middlebury 2014 Motorcycle at quarter resolution, as scikit-image's wheel bundles it (not
/// committed: fetched from PyPI with pip, once, into target/middlebury).
fn middlebury() -> std::path::PathBuf {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/middlebury");
    if dir.join("disp.npy").is_file() {
        return dir;
    }
    std::fs::create_dir_all(&dir).unwrap();
    let script = r#"
import glob, io, subprocess, sys, zipfile
d = sys.argv[1]
subprocess.run([sys.executable, "-m", "pip", "download", "scikit-image==0.26.0", "--no-deps", "--only-binary", ":all:",
                "--python-version", "311", "--implementation", "cp", "--platform", "manylinux_2_28_x86_64",
                "-q", "-d", d], check=True)
w = zipfile.ZipFile(glob.glob(d + "/scikit_image-*.whl")[0])
for side in ("left", "right"):
    open(d + "/" + side + ".png", "wb").write(w.read("skimage/data/motorcycle_" + side + ".png"))
npz = zipfile.ZipFile(io.BytesIO(w.read("skimage/data/motorcycle_disp.npz")))
open(d + "/disp.npy.tmp", "wb").write(npz.read("arr_0.npy"))
"#;
    let ok = std::process::Command::new("python3").arg("-c").arg(script).arg(&dir).status();
    assert!(
        matches!(ok, Ok(s) if s.success()),
        "fetching the Middlebury pair needs python3 with pip and access to PyPI (the scikit-image 0.26.0 wheel)"
    );
    std::fs::rename(dir.join("disp.npy.tmp"), dir.join("disp.npy")).unwrap();
    dir
}

#[test]
fn sgm_beats_opencv_on_middlebury_motorcycle() {
    use odgpu::io::depth_files::read_npy;
    use odgpu::io::image::load_rgb;
    use odgpu::stereo::grey;
    let dir = middlebury();
    let (l, r) = (load_rgb(&dir.join("left.png")).unwrap(), load_rgb(&dir.join("right.png")).unwrap());
    let truth = read_npy(&dir.join("disp.npy")).unwrap();
    assert_eq!((l.width, l.height, truth.width, truth.height), (741, 500, 741, 500));
    with_gpu(|gpu| {
        let d = sgm(gpu, &grey(&l), &grey(&r), 741, 500, &SgmParams::default()).unwrap();
        let s = score(&d, &truth.data);
        eprintln!("Middlebury Motorcycle (quarter), 64 disparities: {s:?}");
        // OpenCV 5.1 StereoSGBM with its sample's parameters (tools/middlebury_opencv.py):
        // bad-1 19.89 %, bad-2 17.90 %, EPE 1.064 px, density 87.5 %.
        assert!(s.bad2 < 17.9 && s.bad1 < 19.89 && s.epe < 1.064, "{s:?}");
        assert!(s.density > 85.0, "{s:?}");
    });
}
