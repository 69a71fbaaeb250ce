//! `odgpu synth` and the data it writes: determinism, the KITTI layout and calibration, and the
//! round trip through stereo and LiDAR projection against the exact depth.

use std::path::PathBuf;

use odgpu::bench::prep::bench_prep;
use odgpu::io::calib::{KittiCalib, Rig};
use odgpu::io::depth_files::read_png16;
use odgpu::lidar::velodyne::read_bin;
use odgpu::synth::lidar::LidarFaults;
use odgpu::synth::{generate, read_info, rescan, Domain, SynthConfig};

use crate::common::with_gpu;

fn cfg(name: &str, seed: u64) -> SynthConfig {
    let out = std::env::temp_dir().join(format!("odgpu-synth-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    SynthConfig {
        out,
        street_sequences: 1,
        orchard_sequences: 1,
        frames: 2,
        width: 128,
        height: 96,
        seed,
        lidar_faults: LidarFaults::REAL,
    }
}

fn files(dir: &PathBuf) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn synth_is_deterministic_and_writes_the_kitti_layout() {
    let a = cfg("a", 7);
    let info = generate(&a, &|_, _| {}).unwrap();
    let b = cfg("b", 7);
    generate(&b, &|_, _| {}).unwrap();
    assert_eq!(files(&a.out), files(&b.out), "the same seed writes the same bytes");
    let c = cfg("c", 8);
    generate(&c, &|_, _| {}).unwrap();
    assert_ne!(files(&a.out), files(&c.out), "another seed writes another scene");
    assert_eq!(read_info(&a.out).unwrap().sequences.len(), 2);
    assert_eq!(info.sequences[0].domain, Domain::Street);
    assert_eq!(info.sequences[1].domain, Domain::Orchard);
    for s in &info.sequences {
        let d = a.out.join(&s.name);
        let k = KittiCalib::read(&d, 2).unwrap_err();
        // No calib_velo_to_cam.txt: the rig file describes the three LiDARs instead.
        assert!(format!("{k:#}").contains("calib_velo_to_cam.txt"));
        let kv = odgpu::io::calib::KeyValues::read(&d.join("calib_cam_to_cam.txt")).unwrap();
        let p2 = kv.mat3x4("P_rect_02").unwrap();
        let p3 = kv.mat3x4("P_rect_03").unwrap();
        assert!((p2.x_axis.x - s.focal).abs() < 1e-9);
        assert!(((p3.w_axis.x / -s.focal) - s.baseline).abs() < 1e-9);
        let rig = Rig::read(&d.join("rig.txt")).unwrap();
        assert_eq!(rig.lidars.len(), 3);
        for frame in ["0000000000", "0000000001"] {
            for (name, _) in &rig.lidars {
                let pts = read_bin(&d.join(format!("velodyne/{name}/{frame}.bin"))).unwrap();
                assert!(pts.len() > 5000, "{name}: {} points", pts.len());
            }
            let depth = read_png16(&d.join(format!("proj_depth/groundtruth/image_02/{frame}.png"))).unwrap();
            assert_eq!((depth.width, depth.height), (128, 96));
            assert!(depth.data.iter().filter(|v| **v > 0.0).count() > 128 * 96 / 2);
            assert!(image::open(d.join(format!("image_03/data/{frame}.png"))).is_ok());
        }
    }
    assert_ne!(info.sequences[0].focal, info.sequences[1].focal, "focal lengths differ between sequences");
}

#[test]
fn synth_round_trips_through_stereo_and_projection() {
    with_gpu(|gpu| {
        // Perfect LiDARs: what is left is the projection's own error (and what the side units see
        // behind occluders, for the filter to catch).
        let c = SynthConfig { frames: 2, width: 192, height: 144, lidar_faults: LidarFaults::NONE, ..cfg("prep", 3) };
        generate(&c, &|_, _| {}).unwrap();
        let s = bench_prep(gpu, &c.out, 48, 2).unwrap();
        eprintln!("synth round trip: {s:?}");
        assert!(s.lidar_abs_rel < 0.03, "projected LiDAR depth vs the exact depth: {s:?}");
        assert!(
            s.lidar_wrong_filtered < s.lidar_wrong * 0.6,
            "the occlusion filter must remove most wrong points: {s:?}"
        );
        assert!(s.stereo_density > 70.0 && s.stereo_bad2 < 25.0 && s.stereo_abs_rel < 0.15, "stereo: {s:?}");
        // Stereo depth error grows with depth (a disparity error of a fraction of a pixel is a
        // larger share of a smaller disparity): the near bin beats the far one.
        let [near, _, _, far] = s.stereo_abs_rel_by_range;
        assert!(near < far, "stereo AbsRel by range: {:?}", s.stereo_abs_rel_by_range);
    });
}

#[test]
fn synth_lidar_faults_are_recorded_rescanned_alike_and_each_does_what_it_says() {
    let c = cfg("faults", 6);
    let info = generate(&c, &|_, _| {}).unwrap();
    assert_eq!(read_info(&c.out).unwrap().lidar_faults, Some(LidarFaults::REAL));
    for (k, seq) in info.sequences.iter().enumerate() {
        // Each unit's drawn calibration error is recorded, of the size asked for.
        let errs = &seq.lidar_calibration_error;
        assert_eq!(
            errs.iter().map(|e| e.lidar.as_str()).collect::<Vec<_>>(),
            ["lidar_left", "lidar_top", "lidar_right"]
        );
        for e in errs {
            let deg = e.rotation_deg.iter().map(|v| v * v).sum::<f64>().sqrt();
            let m = e.translation_m.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!(deg > 0.0 && deg < 1.5 && m > 0.0 && m < 0.15, "{e:?}");
        }
        // Scanned again with the data's faults: the files' points, bit for bit.
        for frame in 0..seq.frames {
            for (name, pts) in rescan(&info, k, frame, &LidarFaults::REAL).unwrap() {
                let file = c.out.join(&seq.name).join(format!("velodyne/{name}/{frame:010}.bin"));
                assert!(read_bin(&file).unwrap() == pts, "{}: rescanned points differ", file.display());
            }
        }
        // One fault at a time, against perfect units, on the top unit of frame 0.
        let top = |f: LidarFaults| rescan(&info, k, 0, &f).unwrap().swap_remove(1).1;
        let exact = top(LidarFaults::NONE);
        let noisy = top(LidarFaults::REAL.noise_only());
        assert_eq!(noisy.len(), exact.len(), "noise moves returns, it loses none");
        let range = |p: &[f32; 4]| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() as f64;
        let dr: Vec<f64> = noisy.iter().zip(&exact).map(|(a, b)| range(a) - range(b)).collect();
        let rms = (dr.iter().map(|d| d * d).sum::<f64>() / dr.len() as f64).sqrt();
        assert!(rms > 0.015 && rms < 0.04, "range noise rms {rms} m for 1.5 cm + 0.05 % of the range");
        let kept = top(LidarFaults::REAL.dropout_only()).len() as f64 / exact.len() as f64;
        assert!(kept > 0.7 && kept < 0.95, "{kept} of the returns kept at 5 % dropout near");
        let moved = top(LidarFaults::REAL.calibration_only());
        assert!(moved != exact, "a calibration error changes where the unit looks");
    }
    // The faults draw from their own streams: without them the same seed makes the same images
    // and exact depth, and other scans.
    let perfect = SynthConfig { lidar_faults: LidarFaults::NONE, ..cfg("faults-none", 6) };
    generate(&perfect, &|_, _| {}).unwrap();
    let (faulty, clean) = (files(&c.out), files(&perfect.out));
    let layer = |f: &[(PathBuf, Vec<u8>)], part: &str| -> Vec<(PathBuf, Vec<u8>)> {
        f.iter().filter(|(p, _)| p.to_string_lossy().contains(part)).cloned().collect()
    };
    for part in ["image_02", "image_03", "groundtruth"] {
        assert!(!layer(&faulty, part).is_empty() && layer(&faulty, part) == layer(&clean, part), "{part} differs");
    }
    assert!(layer(&faulty, "velodyne") != layer(&clean, "velodyne"));
    // Refused settings name themselves.
    let bad = SynthConfig { lidar_faults: LidarFaults { dropout: 1.0, ..LidarFaults::REAL }, ..cfg("faults-bad", 6) };
    assert!(generate(&bad, &|_, _| {}).unwrap_err().to_string().contains("dropout 1 must be below 1"));
    let bad =
        SynthConfig { lidar_faults: LidarFaults { calib_deg: -0.1, ..LidarFaults::REAL }, ..cfg("faults-bad", 6) };
    assert!(generate(&bad, &|_, _| {}).unwrap_err().to_string().contains("calibration rotation -0.1"));
}

#[test]
fn bench_prep_scores_each_lidar_fault_alone_and_the_calibration_error_shows_at_edges() {
    let c = SynthConfig { frames: 2, width: 192, height: 144, ..cfg("by-fault", 3) };
    generate(&c, &|_, _| {}).unwrap();
    let f = odgpu::bench::prep::bench_faults(&c.out, 2).unwrap();
    let names: Vec<&str> = f.iter().map(|f| f.name).collect();
    assert_eq!(names, ["none", "calibration error", "range noise", "dropout", "all (as in the data)"]);
    let by = |n: &str| f.iter().find(|f| f.name == n).unwrap();
    let (none, calib, all) = (by("none"), by("calibration error"), by("all (as in the data)"));
    eprintln!("label error by fault: {f:#?}");
    assert_eq!(none.faults, LidarFaults::NONE);
    // Points land off what they hit, the most at depth edges; the filter still helps.
    assert!(calib.filtered.abs_rel > none.filtered.abs_rel, "{calib:?} vs {none:?}");
    assert!(all.filtered.edge_abs_rel > all.filtered.abs_rel, "{all:?}");
    assert!(all.filtered.wrong < all.raw.wrong, "{all:?}");
    assert!(by("dropout").raw.pixels < none.raw.pixels * 0.97, "{:?}", by("dropout"));
    // The data's own labels are the last variant's.
    with_gpu(|gpu| {
        let s = bench_prep(gpu, &c.out, 48, 2).unwrap();
        assert!((s.lidar_filtered.abs_rel - all.filtered.abs_rel).abs() < 1e-12, "{s:?} vs {all:?}");
    });
    // The same from the command line.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(["bench", "prep", "--data", c.out.to_str().unwrap(), "--frames", "1", "--by-fault", "--max-disp", "48"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for line in
        ["LiDAR faults in the data: calibration error 0.2 deg", "occlusion filter on ", "calibration error, filter on"]
    {
        assert!(stdout.contains(line), "{line:?} not in\n{stdout}");
    }
    // Data made without faults has none to take apart.
    let n = SynthConfig { frames: 1, lidar_faults: LidarFaults::NONE, ..cfg("by-fault-none", 3) };
    generate(&n, &|_, _| {}).unwrap();
    let e = odgpu::bench::prep::bench_faults(&n.out, 1).unwrap_err().to_string();
    assert!(e.contains("--lidar-faults none"), "{e}");
}

#[test]
fn synth_rejects_bad_sizes_and_outputs() {
    let mut c = cfg("bad", 1);
    c.width = 10;
    assert!(generate(&c, &|_, _| {}).unwrap_err().to_string().contains("between 32 and 4096"));
    let c = cfg("file", 1);
    std::fs::write(&c.out, b"x").unwrap();
    assert!(generate(&c, &|_, _| {}).unwrap_err().to_string().contains("not a folder"));
    let _ = std::fs::remove_file(&c.out);
}

#[test]
fn prepared_synth_sequences_load_as_training_datasets() {
    use odgpu::data::dataset::{mean_focal, Dataset, Supervision};
    use odgpu::data::prepare::prepare_sequence;
    with_gpu(|gpu| {
        let c = cfg("datasets", 5);
        let info = generate(&c, &|_, _| {}).unwrap();
        for s in &info.sequences {
            let dense = (s.domain == Domain::Street).then_some((gpu, s.focal, s.baseline, 80.0));
            prepare_sequence(&c.out.join(&s.name), s.frames, dense).unwrap();
        }
        let mut skipped = Vec::new();
        let street =
            Dataset::from_kitti_tree(&c.out.join(&info.sequences[0].name), Supervision::Dense, &mut skipped).unwrap();
        let orchard =
            Dataset::from_kitti_tree(&c.out.join(&info.sequences[1].name), Supervision::Sparse, &mut skipped).unwrap();
        assert!(skipped.is_empty(), "{skipped:?}");
        assert_eq!((street.samples.len(), orchard.samples.len()), (2, 2));
        assert!(street.samples.iter().all(|s| s.dense.is_some()) && orchard.samples.iter().all(|s| s.dense.is_none()));
        let want = (info.sequences[0].focal * 2.0 + info.sequences[1].focal * 2.0) / 4.0;
        assert_eq!(mean_focal(&[street.clone(), orchard]), Some(want));
        // The dense layer is stereo depth: close to the exact depth where it exists.
        let s = &street.samples[0];
        let dense = read_png16(s.dense.as_ref().unwrap()).unwrap();
        let truth =
            read_png16(&c.out.join(&info.sequences[0].name).join("proj_depth/groundtruth/image_02/0000000000.png"))
                .unwrap();
        let (mut n, mut err) = (0, 0.0);
        for (d, t) in dense.data.iter().zip(&truth.data) {
            if *d > 0.0 && *t > 0.0 {
                n += 1;
                err += ((d - t).abs() / t) as f64;
            }
        }
        assert!(n > 128 * 96 / 2 && err / (n as f64) < 0.2, "{n} pixels, AbsRel {}", err / n as f64);
    });
}

#[test]
fn loader_mixes_datasets_in_order_with_canonical_labels() {
    use odgpu::data::augment::Augment;
    use odgpu::data::dataset::{mean_focal, Dataset, Supervision};
    use odgpu::data::prepare::prepare_sequence;
    use odgpu::train::loader::{epoch_batches, epoch_order, micro_batches_per_epoch, LoaderConfig};
    with_gpu(|gpu| {
        let c = cfg("loader", 9);
        let info = generate(&c, &|_, _| {}).unwrap();
        for s in &info.sequences {
            let dense = (s.domain == Domain::Street).then_some((gpu, s.focal, s.baseline, 80.0));
            prepare_sequence(&c.out.join(&s.name), s.frames, dense).unwrap();
        }
        let mut skipped = Vec::new();
        let mut sets = vec![
            Dataset::from_kitti_tree(&c.out.join(&info.sequences[0].name), Supervision::Dense, &mut skipped).unwrap(),
            Dataset::from_kitti_tree(&c.out.join(&info.sequences[1].name), Supervision::Sparse, &mut skipped).unwrap(),
        ];
        // A sample whose image is gone is reported and skipped, not fatal.
        let mut broken = sets[1].samples[0].clone();
        broken.image = c.out.join("missing.png");
        sets[1].samples.push(broken);
        let f_mean = mean_focal(&sets).unwrap();
        let sets = std::sync::Arc::new(sets);
        let aug = Augment::none((84, 112));
        let lc = LoaderConfig { aug, f_mean, batch: 3, seed: 1, threads: 2 };
        let all = micro_batches_per_epoch(&sets, 3);
        assert_eq!(all, 2);
        let batches: Vec<_> = epoch_batches(sets.clone(), &lc, 0, (0..all).collect()).map(|(_, b)| b).collect();
        assert_eq!(batches.len(), 2);
        assert_eq!(batches.iter().map(|b| b.size).sum::<usize>(), 4);
        let skipped: Vec<&String> = batches.iter().flat_map(|b| &b.skipped).collect();
        assert_eq!(skipped.len(), 1);
        assert!(skipped[0].contains("missing.png"), "{skipped:?}");
        let order = epoch_order(&sets, 1, 0);
        let mut k = 0;
        for b in &batches {
            assert_eq!(b.images.len(), b.size * 3 * 84 * 112);
            assert_eq!(b.sparse.len(), b.size * 84 * 112);
            for i in 0..b.size {
                while order[k].1 >= 2 && order[k].0 == 1 && sets[1].samples[order[k].1].image.ends_with("missing.png") {
                    k += 1;
                }
                let (d, _) = order[k];
                k += 1;
                assert_eq!(b.has_dense[i], d == 0, "street samples carry dense depth");
                let ratio = (f_mean / info.sequences[d].focal) as f32;
                // Labels are the sparse depth mapped into the mean camera: a 16-bit PNG value x ratio.
                let plane = &b.sparse[i * 84 * 112..(i + 1) * 84 * 112];
                assert!(plane
                    .iter()
                    .filter(|v| **v > 0.0)
                    .all(|v| ((v / ratio) * 256.0 - ((v / ratio) * 256.0).round()).abs() < 1e-2));
                assert_eq!(b.focal[i], info.sequences[d].focal);
            }
        }
        // The same seed and epoch give the same batches; another epoch another order.
        let again: Vec<_> = epoch_batches(sets.clone(), &LoaderConfig { threads: 1, ..lc }, 0, vec![0, 1]).collect();
        assert_eq!(batches[0].images, again[0].1.images);
        // The second batch alone (a resumed run, or a rank of two) is the same second batch.
        let rest: Vec<_> = epoch_batches(sets.clone(), &lc, 0, vec![1]).collect();
        assert_eq!(rest.len(), 1);
        assert_eq!(rest[0].0, 1);
        assert_eq!((&rest[0].1.images, &rest[0].1.sparse), (&batches[1].images, &batches[1].sparse));
        assert_ne!(epoch_order(&sets, 1, 0), epoch_order(&sets, 1, 1));
    });
}
