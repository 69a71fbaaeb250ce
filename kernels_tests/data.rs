//! Training data: datasets from a KITTI-style tree or a manifest, f_mean, augmentation.

use std::collections::HashSet;

use odgpu::data::augment::Augment;
use odgpu::data::dataset::{mean_focal, Dataset, Supervision, DENSE, IMAGES, SPARSE};
use odgpu::io::depth_files::{write_png16, DepthMap};
use odgpu::io::image::RgbImage;
use odgpu::rng::Rng;

fn tree() -> std::path::PathBuf {
    let root = std::env::temp_dir().join(format!("odgpu-data-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let seq = root.join("00_orchard");
    for d in [IMAGES, SPARSE, DENSE] {
        std::fs::create_dir_all(seq.join(d)).unwrap();
    }
    std::fs::write(seq.join("calib_cam_to_cam.txt"), "P_rect_02: 300 0 64 0 0 300 48 0 0 0 1 0\n").unwrap();
    let d = DepthMap { width: 8, height: 6, data: vec![5.0; 48] };
    for k in 0..3 {
        image::RgbImage::new(8, 6).save(seq.join(IMAGES).join(format!("{k:010}.png"))).unwrap();
    }
    write_png16(&seq.join(SPARSE).join("0000000000.png"), &d).unwrap();
    write_png16(&seq.join(DENSE).join("0000000000.png"), &d).unwrap();
    write_png16(&seq.join(SPARSE).join("0000000001.png"), &d).unwrap();
    root
}

#[test]
fn datasets_from_a_tree_and_a_manifest() {
    let root = tree();
    let mut skipped = Vec::new();
    let sparse = Dataset::from_kitti_tree(&root, Supervision::Sparse, &mut skipped).unwrap();
    assert_eq!(sparse.samples.len(), 2);
    assert_eq!(skipped.len(), 1, "{skipped:?}");
    assert!(skipped[0].contains("0000000002") && skipped[0].contains("no sparse depth"));
    assert!(sparse.samples.iter().all(|s| s.focal == 300.0 && s.dense.is_none()));
    skipped.clear();
    let dense = Dataset::from_kitti_tree(&root, Supervision::Dense, &mut skipped).unwrap();
    assert_eq!((dense.samples.len(), skipped.len()), (1, 2));
    assert!(dense.samples[0].dense.is_some());
    let m = root.join("list.txt");
    std::fs::write(&m, "# image sparse dense focal\n00_orchard/image_02/data/0000000000.png a.png - 250\nb.png c.png d.png 350 # dense\n").unwrap();
    let md = Dataset::from_manifest(&m).unwrap();
    assert_eq!(md.samples.len(), 2);
    assert_eq!(md.supervision, Supervision::Sparse);
    assert_eq!(md.samples[0].image, root.join("00_orchard/image_02/data/0000000000.png"));
    assert_eq!(md.samples[1].dense, Some(root.join("d.png")));
    assert_eq!(mean_focal(&[sparse, md]), Some((300.0 + 300.0 + 250.0 + 350.0) / 4.0));
    // Through --data, the supervision written after ':' is the dataset's, also for a manifest.
    let all_dense = root.join("dense_list.txt");
    std::fs::write(
        &all_dense,
        "b.png c.png d.png 350
",
    )
    .unwrap();
    let spec = |s: &str| odgpu::train::DataSpec::parse(&format!("{}:{s}", all_dense.display())).unwrap();
    assert_eq!(spec("sparse").load(&mut skipped).unwrap().supervision, Supervision::Sparse);
    assert_eq!(spec("dense").load(&mut skipped).unwrap().supervision, Supervision::Dense);
    assert!(odgpu::train::DataSpec::parse("list.txt:both").unwrap_err().to_string().contains("dense or sparse"));
    std::fs::write(&m, "a.png b.png 250\n").unwrap();
    let e = Dataset::from_manifest(&m).unwrap_err().to_string();
    assert!(e.contains("list.txt:1") && e.contains("3 fields"), "{e}");
    std::fs::write(&m, "a.png b.png - -4\n").unwrap();
    assert!(Dataset::from_manifest(&m).unwrap_err().to_string().contains("'-4'"));
    assert!(Dataset::from_kitti_tree(&root.join("nope"), Supervision::Sparse, &mut skipped).is_err());
}

#[test]
fn augmentation_scales_focal_crops_to_the_patch_and_flips_consistently() {
    let (w, h) = (60, 40);
    let img = RgbImage { width: w, height: h, data: (0..w * h * 3).map(|i| (i % 251) as f32 / 251.0).collect() };
    let depth: Vec<f32> = (0..w * h).map(|i| if i % 7 == 0 { 0.0 } else { 1.0 + (i % 13) as f32 }).collect();
    let d = DepthMap { width: w, height: h, data: depth.clone() };
    let aug = Augment { crop: (28, 42), ..Default::default() };
    let values: HashSet<u32> = depth.iter().map(|v| v.to_bits()).collect();
    for seed in 0..20 {
        let a = aug.apply(&mut Rng::new(seed), &img, &d, Some(&d), 500.0).unwrap();
        assert_eq!((a.image.width, a.image.height), (42, 28));
        assert_eq!((a.sparse.width, a.sparse.height), (42, 28));
        let s = a.focal / 500.0;
        assert!((0.84..=1.16).contains(&s), "focal scale {s}");
        // Nearest neighbour: every depth value is one of the originals (or empty).
        assert!(a.sparse.data.iter().all(|v| values.contains(&v.to_bits())));
        assert_eq!(a.sparse.data, a.dense.unwrap().data, "sparse and dense see the same geometry");
    }
    // The same seed, the same sample.
    let a = aug.apply(&mut Rng::new(3), &img, &d, None, 500.0).unwrap();
    let b = aug.apply(&mut Rng::new(3), &img, &d, None, 500.0).unwrap();
    assert_eq!(a.image.data, b.image.data);
    // Without scaling and at full size, a flip mirrors image and depth together.
    let plain = Augment { scale_min: 1.0, scale_max: 1.0, crop: (h, w), flip: true, patch: 1, random_crop: true };
    let mut flipped = 0;
    for seed in 0..10 {
        let a = plain.apply(&mut Rng::new(seed), &img, &d, None, 500.0).unwrap();
        let mirrored = a.sparse.data[1] == depth[w - 2];
        if a.sparse.data == depth {
            assert_eq!(a.image.data, img.data);
        } else {
            assert!(mirrored);
            assert_eq!(&a.image.data[..3], &img.data[(w - 1) * 3..w * 3]);
            flipped += 1;
        }
    }
    assert!(flipped > 0 && flipped < 10, "flips happen about half the time ({flipped} of 10)");
}

#[test]
fn no_augmentation_is_the_centre_crop_of_the_image_as_it_is() {
    let (w, h) = (70, 56);
    let img = RgbImage { width: w, height: h, data: (0..w * h * 3).map(|i| (i % 251) as f32 / 251.0).collect() };
    let depth: Vec<f32> = (0..w * h).map(|i| (i % 17) as f32).collect();
    let d = DepthMap { width: w, height: h, data: depth.clone() };
    // The crop equal to the image: the image, its depth and its focal length as they are, every seed.
    let whole = Augment::none((h, w));
    for seed in 0..5 {
        let a = whole.apply(&mut Rng::new(seed), &img, &d, Some(&d), 500.0).unwrap();
        assert!(
            a.image.data == img.data && a.sparse.data == depth && a.focal == 500.0,
            "seed {seed} changed the sample"
        );
        assert!(a.dense.unwrap().data == depth);
    }
    // A smaller crop: the centre one, (56 - 28) / 2 = 14 rows and (70 - 42) / 2 = 14 columns in.
    let a = Augment::none((28, 42)).apply(&mut Rng::new(1), &img, &d, None, 500.0).unwrap();
    assert_eq!((a.image.width, a.image.height, a.focal), (42, 28, 500.0));
    for y in 0..28 {
        assert!(a.sparse.data[y * 42..(y + 1) * 42] == depth[(y + 14) * w + 14..(y + 14) * w + 56], "row {y}");
    }
    assert_eq!(&a.image.data[..3], &img.data[(14 * w + 14) * 3..(14 * w + 14) * 3 + 3]);
    // An image smaller than the crop is refused, not resized.
    let e = Augment::none((70, 42)).apply(&mut Rng::new(1), &img, &d, None, 500.0).err().expect("refused");
    assert!(format!("{e}").contains("smaller than the 70x42 crop"), "{e}");
}
