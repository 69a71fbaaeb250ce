//! EXIF orientation: a JPEG is read as a viewer shows it (as OpenCV's imread), so its depth map
//! lies as the photo does; `--ignore-orientation` reads the stored pixels. Fixtures from
//! tools/make_orientation_fixtures.py: each of the 8 orientations stores the same 48x32 picture
//! turned so that applying its orientation shows it upright.

use std::path::PathBuf;
use std::process::Command;

use odgpu::io::depth_files::read_npy;
use odgpu::io::image::{load_rgb, load_rgb_oriented, Orientation, RgbImage};

fn dir() -> PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/fixtures/orientation")
}

fn mean_abs(a: &RgbImage, b: &RgbImage) -> f64 {
    assert_eq!((a.width, a.height), (b.width, b.height));
    a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs() as f64).sum::<f64>() / a.data.len() as f64
}

#[test]
fn each_of_the_eight_orientations_reads_upright_and_as_stored_on_request() {
    let upright = load_rgb(&dir().join("upright.png")).unwrap();
    assert_eq!((upright.width, upright.height), (48, 32));
    for k in 1..=8 {
        let path = dir().join(format!("orientation-{k}.jpg"));
        let shown = load_rgb(&path).unwrap();
        let err = mean_abs(&shown, &upright);
        assert!(err < 0.01, "orientation {k}: {err:.4} from the upright picture");
        let stored = load_rgb_oriented(&path, Orientation::AsStored).unwrap();
        let turned = k >= 5;
        assert_eq!((stored.width, stored.height), if turned { (32, 48) } else { (48, 32) }, "orientation {k}");
        if k == 1 {
            assert!(mean_abs(&stored, &upright) < 0.01);
        } else if !turned {
            let off = mean_abs(&stored, &upright);
            assert!(off > 0.1, "orientation {k}: the stored pixels are the upright ones ({off:.4})");
        }
    }
}

#[test]
fn infer_gives_the_depth_of_a_turned_photo_the_way_it_is_shown() {
    let tmp = std::env::temp_dir().join(format!("odgpu-orientation-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let model = crate::model_parity::fixtures().join("hf");
    let run = |input: &str, out: &str, extra: &[&str]| {
        let mut args = vec!["infer", "--model", model.to_str().unwrap(), "--input-size", "42"];
        let (i, o) = (dir().join(input), tmp.join(out));
        args.extend(["--input", i.to_str().unwrap(), "--output", o.to_str().unwrap()]);
        args.extend(extra);
        let r = Command::new(env!("CARGO_BIN_EXE_odgpu")).args(&args).output().unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        read_npy(&o).unwrap()
    };
    let upright = run("orientation-1.jpg", "1.npy", &[]);
    // Orientation 6: a portrait phone photo (stored on its side, shown turned 90 degrees).
    let shown = run("orientation-6.jpg", "6.npy", &[]);
    assert_eq!((shown.width, shown.height), (48, 32));
    let diff = shown.data.iter().zip(&upright.data).map(|(a, b)| (a - b).abs() / b).fold(0f32, f32::max);
    assert!(diff < 0.05, "the turned photo's depth is {diff:.3} from the upright one's");
    let stored = run("orientation-6.jpg", "6-stored.npy", &["--ignore-orientation"]);
    assert_eq!((stored.width, stored.height), (32, 48));
    std::fs::remove_dir_all(&tmp).ok();
}
