//! `odgpu synth` and the data it writes: determinism, the KITTI layout and calibration, and the
//! round trip through stereo and LiDAR projection against the exact depth.

use std::path::PathBuf;

use odgpu::bench::prep::bench_prep;
use odgpu::data::calib::{KittiCalib, Rig};
use odgpu::io::depth_files::read_png16;
use odgpu::lidar::velodyne::read_bin;
use odgpu::synth::{generate, read_info, Domain, SynthConfig};

use crate::common::with_gpu;

fn cfg(name: &str, seed: u64) -> SynthConfig {
    let out = std::env::temp_dir().join(format!("odgpu-synth-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    SynthConfig { out, street_sequences: 1, orchard_sequences: 1, frames: 2, width: 128, height: 96, seed }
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
        let kv = odgpu::data::calib::KeyValues::read(&d.join("calib_cam_to_cam.txt")).unwrap();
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
        let c = SynthConfig { frames: 2, width: 192, height: 144, ..cfg("prep", 3) };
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
