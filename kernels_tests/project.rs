//! `odgpu project` and the LiDAR code under it: KITTI calibration, the monodepth2 projection
//! rule, several LiDARs, the occlusion filter on a scene with known truth, and bad input.

use std::path::{Path, PathBuf};
use std::process::Command;

use glam::{DMat4, DVec3, DVec4};
use odgpu::io::calib::{mat4_from_3x4, KittiCalib, Rig};
use odgpu::io::depth_files::{read_npy, read_png16, DepthMap};
use odgpu::lidar::occlusion::OcclusionFilter;
use odgpu::lidar::project::{project, Cloud, ProjectOptions};
use odgpu::lidar::velodyne::{read_bin, write_bin};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("odgpu-project-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// KITTI raw 2011_09_26's calibration (the values the KITTI devkit ships), shared with the
/// Python tests and the fuzz seeds.
const KITTI_CALIB: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/kernels_tests/fixtures/kitti_2011_09_26");

fn kitti_dir(name: &str) -> PathBuf {
    let d = scratch(name);
    for f in ["calib_cam_to_cam.txt", "calib_velo_to_cam.txt"] {
        std::fs::copy(Path::new(KITTI_CALIB).join(f), d.join(f)).unwrap();
    }
    d
}

#[test]
fn kitti_calibration_gives_focal_baseline_and_size() {
    let c = KittiCalib::read(&kitti_dir("calib"), 2).unwrap();
    assert!((c.cam.focal() - 721.5377).abs() < 1e-9);
    assert!((c.baseline.unwrap() - 0.532725).abs() < 1e-5, "{:?}", c.baseline);
    assert_eq!((c.cam.width, c.cam.height), (1242, 375));
}

#[test]
fn projection_follows_the_monodepth2_rule() {
    let c = KittiCalib::read(&kitti_dir("rule"), 2).unwrap();
    let to_velo = c.velo_to_rect.inverse();
    // Points given in the rectified camera frame, stored in the Velodyne frame.
    let cam_pts = [DVec3::new(1.0, 0.5, 10.0), DVec3::new(-3.0, 1.0, 20.0), DVec3::new(0.0, 0.0, 40.0)];
    let mut pts: Vec<[f32; 4]> = cam_pts
        .iter()
        .map(|p| {
            let v = to_velo * DVec4::new(p.x, p.y, p.z, 1.0);
            [v.x as f32, v.y as f32, v.z as f32, 0.5]
        })
        .collect();
    // On the first point's ray from P_rect_02's centre (P = K [I | t], centre -t), twice as far:
    // the same pixel, so it loses the z-buffer.
    let tz = 0.002745884;
    let centre = -DVec3::new((44.85728 - 609.5593 * tz) / 721.5377, (0.2163791 - 172.854 * tz) / 721.5377, tz);
    let f = centre + (cam_pts[0] - centre) * 2.0;
    let far = to_velo * DVec4::new(f.x, f.y, f.z, 1.0);
    pts.push([far.x as f32, far.y as f32, far.z as f32, 0.1]);
    // Behind the Velodyne, and beyond --max-range.
    pts.push([-5.0, 0.0, 0.0, 0.0]);
    pts.push([100.0, 0.0, 0.0, 0.0]);
    let proj = c.velo_to_image();
    let opts = ProjectOptions { min_range: 0.0, max_range: 80.0 };
    let (d, s) = project(&[Cloud { points: &pts, proj, front_only: true }], 1242, 375, &opts);
    assert_eq!((s.points, s.behind, s.out_of_range, s.hidden_in_pixel, s.pixels), (6, 1, 1, 1, 3), "{s:?}");
    // The rule written out with P_rect_02's numbers: u = round(fx X / Z' + ...) - 1, depth Z'.
    let p = [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]];
    for c in cam_pts {
        let q: Vec<f64> = p.iter().map(|r| r[0] * c.x + r[1] * c.y + r[2] * c.z + r[3]).collect();
        let u = (q[0] / q[2]).round_ties_even() as usize - 1;
        let v = (q[1] / q[2]).round_ties_even() as usize - 1;
        let got = d.data[v * 1242 + u] as f64;
        assert!((got - q[2]).abs() < 1e-4, "pixel ({u}, {v}): {got} vs {}", q[2]);
    }
}

/// A wall at z = 20 m and a pole at z = 5 m in front of the camera; a LiDAR 1 m to the camera's
/// right sees wall behind the pole that the camera cannot. Returns the camera-visible depth.
fn scene_depth(o: DVec3, d: DVec3) -> f64 {
    let mut best = f64::INFINITY;
    if d.z > 1e-9 {
        let t = (20.0 - o.z) / d.z;
        let p = o + d * t;
        if t > 0.0 && p.x.abs() < 30.0 && p.y.abs() < 10.0 {
            best = best.min(t);
        }
    }
    // The pole: an axis-aligned box x in [-0.4, 0.4], y in [-4, 4], z in [4.6, 5.4] (slab test).
    let (lo, hi) = (DVec3::new(-0.4, -4.0, 4.6), DVec3::new(0.4, 4.0, 5.4));
    let inv = DVec3::ONE / d;
    let (t0, t1) = ((lo - o) * inv, (hi - o) * inv);
    let (tmin, tmax) = (t0.min(t1).max_element(), t0.max(t1).min_element());
    if tmax >= tmin.max(0.0) && tmin > 0.0 {
        best = best.min(tmin);
    }
    best
}

#[test]
fn occlusion_filter_removes_points_hidden_from_the_camera() {
    let (w, h, f) = (320usize, 240usize, 260.0);
    let p_rect =
        mat4_from_3x4(&[f, 0.0, w as f64 / 2.0 + 1.0, 0.0, 0.0, f, h as f64 / 2.0 + 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
    // LiDAR frame (x forward, y left, z up) at camera (1, 0, 0): camera = T * lidar.
    let t_cam_lidar = mat4_from_3x4(&[0.0, -1.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
    let mut pts = Vec::new();
    for row in 0..64 {
        let el = (-20.0 + 40.0 * row as f64 / 63.0).to_radians();
        for col in 0..900 {
            let az = (-45.0 + 90.0 * col as f64 / 899.0).to_radians();
            let dir_l = DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let o = DVec3::new(1.0, 0.0, 0.0);
            let dc = t_cam_lidar.transform_vector3(dir_l);
            let t = scene_depth(o, dc);
            if t.is_finite() {
                let p = dir_l * t;
                pts.push([p.x as f32, p.y as f32, p.z as f32, 0.0]);
            }
        }
    }
    let cloud = Cloud { points: &pts, proj: p_rect * t_cam_lidar, front_only: false };
    let (mut d, _) = project(&[cloud], w, h, &ProjectOptions::default());
    // Truth: the camera's own ray through each pixel (u + 1, v + 1 in P's convention).
    let truth = |x: usize, y: usize| {
        let dir = DVec3::new(
            (x as f64 + 1.0 - (w as f64 / 2.0 + 1.0)) / f,
            (y as f64 + 1.0 - (h as f64 / 2.0 + 1.0)) / f,
            1.0,
        );
        scene_depth(DVec3::ZERO, dir) * dir.z
    };
    let classify = |d: &DepthMap| {
        let (mut good, mut bad) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let z = d.data[y * w + x] as f64;
                if z > 0.0 {
                    if (z - truth(x, y)).abs() > 0.1 * truth(x, y) {
                        bad += 1;
                    } else {
                        good += 1;
                    }
                }
            }
        }
        (good, bad)
    };
    let (good0, bad0) = classify(&d);
    let removed = OcclusionFilter::default().apply(&mut d);
    let (good1, bad1) = classify(&d);
    eprintln!("occlusion filter: {good0} right + {bad0} occluded points -> {good1} + {bad1} ({removed} removed)");
    assert!(bad0 > 50, "the scene must have occluded points to remove ({bad0})");
    assert!(bad1 * 10 <= bad0, "it must remove at least 90 % of the occluded points: {bad0} -> {bad1}");
    assert!((good0 - good1) * 50 <= good0, "it must keep 98 % of the right points: {good0} -> {good1}");
}

fn odgpu(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_odgpu")).args(args).output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn project_cli_kitti_and_rig_modes_and_bad_input() {
    let dir = kitti_dir("cli");
    let c = KittiCalib::read(&dir, 2).unwrap();
    let to_velo = c.velo_to_rect.inverse();
    let pts: Vec<[f32; 4]> = (0..200)
        .map(|i| {
            let v = to_velo * DVec4::new(-5.0 + i as f64 * 0.05, 1.0, 15.0, 1.0);
            [v.x as f32, v.y as f32, v.z as f32, 0.3]
        })
        .collect();
    let velo = dir.join("velo");
    std::fs::create_dir_all(&velo).unwrap();
    write_bin(&velo.join("0000000000.bin"), &pts).unwrap();
    write_bin(&velo.join("0000000001.bin"), &pts[..100]).unwrap();
    let out = dir.join("one.png");
    let o = odgpu(&["project", "--calib-dir", s(&dir), "--velo", s(&velo.join("0000000000.bin")), "--output", s(&out)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let d = read_png16(&out).unwrap();
    assert_eq!((d.width, d.height), (1242, 375));
    let n = d.data.iter().filter(|v| **v > 0.0).count();
    assert!(n > 150, "{n} pixels");
    assert!(d.data.iter().filter(|v| **v > 0.0).all(|v| (v - 15.0027).abs() < 0.01));
    // A folder of scans.
    let outd = dir.join("out");
    let o = odgpu(&["project", "--calib-dir", s(&dir), "--velo", s(&velo), "--output", s(&outd), "--format", "npy"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(read_npy(&outd.join("0000000001.npy")).is_ok());
    // A rig of two LiDARs: the same points seen from two sensors, merged.
    let rig = Rig {
        cam: c.cam,
        lidars: vec![("left".into(), c.velo_to_rect), ("right".into(), c.velo_to_rect * DMat4::IDENTITY)],
    };
    let rig_file = dir.join("rig.txt");
    std::fs::write(&rig_file, rig.to_text()).unwrap();
    for l in ["left", "right"] {
        std::fs::create_dir_all(dir.join("scans").join(l)).unwrap();
        write_bin(&dir.join("scans").join(l).join("f0.bin"), &pts[if l == "left" { 0..100 } else { 100..200 }])
            .unwrap();
    }
    let rig_out = dir.join("rig.npy");
    let o = odgpu(&["project", "--rig", s(&rig_file), "--velo", s(&dir.join("scans")), "--output", s(&rig_out)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let merged = read_npy(&rig_out).unwrap().data.iter().filter(|v| **v > 0.0).count();
    assert_eq!(merged, n, "both halves of the line land in the one image");
    // Bad input, each named.
    let bad = |args: &[&str], needles: &[&str]| {
        let o = odgpu(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "expected failure for {args:?}");
        assert!(!err.contains("panicked"), "{err}");
        for n in needles {
            assert!(err.contains(n), "'{n}' not in: {err}");
        }
    };
    let trunc = dir.join("trunc.bin");
    std::fs::write(&trunc, vec![0u8; 17]).unwrap();
    bad(&["project", "--calib-dir", s(&dir), "--velo", s(&trunc), "--output", s(&out)], &["trunc.bin", "truncated"]);
    let nocal = kitti_dir("nocal");
    let cam_to_cam = std::fs::read_to_string(nocal.join("calib_cam_to_cam.txt")).unwrap();
    std::fs::write(nocal.join("calib_cam_to_cam.txt"), cam_to_cam.replace("P_rect_02", "P_rect_0x")).unwrap();
    bad(
        &["project", "--calib-dir", s(&nocal), "--velo", s(&velo), "--output", s(&outd)],
        &["calib_cam_to_cam.txt", "P_rect_02"],
    );
    std::fs::write(nocal.join("calib_cam_to_cam.txt"), &cam_to_cam).unwrap();
    std::fs::write(nocal.join("calib_velo_to_cam.txt"), "R: 1 0 0 0 1 0 0 0 1\n").unwrap();
    bad(
        &["project", "--calib-dir", s(&nocal), "--velo", s(&velo), "--output", s(&outd)],
        &["calib_velo_to_cam.txt", "no T"],
    );
    let norig = dir.join("norig.txt");
    std::fs::write(&norig, "image_size: 10 10\nP_rect: 1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    bad(
        &["project", "--rig", s(&norig), "--velo", s(&dir.join("scans")), "--output", s(&outd)],
        &["norig.txt", "T_cam_"],
    );
    std::fs::remove_file(dir.join("scans/right/f0.bin")).unwrap();
    bad(
        &["project", "--rig", s(&rig_file), "--velo", s(&dir.join("scans")), "--output", s(&outd)],
        &["f0.bin", "missing"],
    );
    bad(&["project", "--velo", s(&velo), "--output", s(&outd)], &["--calib-dir", "--rig"]);
    bad(
        &[
            "project",
            "--calib-dir",
            s(&dir),
            "--velo",
            s(&velo.join("0000000000.bin")),
            "--output",
            s(&dir.join("x.ply")),
        ],
        &["x.ply"],
    );
    assert!(read_bin(&trunc).is_err());
}
