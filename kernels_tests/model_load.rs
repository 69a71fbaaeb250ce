//! Checkpoint loading: sizes, layouts, and a clear error for every bad input.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use odgpu::autograd::Graph;
use odgpu::infer::{FocalScaling, Predictor};
use odgpu::io::image::load_rgb;
use odgpu::model::host_tensor::HostTensor;
use odgpu::model::load::{open, LoadOptions};
use odgpu::model::names::{expected_tensors, parameter_count};
use odgpu::model::weights::{parse_safetensors, read_safetensors, write_safetensors, Layout};
use odgpu::model::{ModelConfig, OutputKind};

use crate::common::with_gpu;
use crate::model_parity::fixtures;

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("odgpu-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn err_of<T>(r: anyhow::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn preset_parameter_counts_match_pytorch() {
    let metric = OutputKind::Metric { max_depth: 80.0 };
    for (p, n) in [("vits", 24_785_089), ("vitb", 97_470_785), ("vitl", 335_315_649)] {
        assert_eq!(parameter_count(&ModelConfig::preset(p, metric).unwrap()), n, "{p}");
    }
    assert!(ModelConfig::preset("vitx", metric).unwrap_err().to_string().contains("vits, vitb, vitl"));
}

#[test]
fn hf_config_json_of_a_published_metric_model() {
    // The fields of depth-anything/Depth-Anything-V2-Metric-Outdoor-Small-hf's config.json.
    let json = r#"{"architectures": ["DepthAnythingForDepthEstimation"], "backbone_config": {
        "hidden_size": 384, "image_size": 518, "layerscale_value": 1.0, "mlp_ratio": 4,
        "model_type": "dinov2", "num_attention_heads": 6, "num_hidden_layers": 12,
        "out_features": ["stage3", "stage6", "stage9", "stage12"], "out_indices": [3, 6, 9, 12],
        "patch_size": 14, "reshape_hidden_states": false}, "depth_estimation_type": "metric",
        "fusion_hidden_size": 64, "head_hidden_size": 32, "head_in_index": -1, "max_depth": 80,
        "model_type": "depth_anything", "neck_hidden_sizes": [48, 96, 192, 384], "patch_size": 14,
        "reassemble_factors": [4, 2, 1, 0.5], "reassemble_hidden_size": 384}"#;
    let c = ModelConfig::from_hf_json(json).unwrap();
    assert_eq!(c, ModelConfig::preset("vits", OutputKind::Metric { max_depth: 80.0 }).unwrap());
    // odgpu's own writer round-trips.
    assert_eq!(ModelConfig::from_hf_json(&c.to_hf_json()).unwrap(), c);
    let relative = json.replace("\"metric\"", "\"relative\"");
    assert_eq!(ModelConfig::from_hf_json(&relative).unwrap().output, OutputKind::Relative);
    let bad = json.replace("\"out_indices\": [3, 6, 9, 12]", "\"out_indices\": [3, 6, 13, 12]");
    assert!(err_of(ModelConfig::from_hf_json(&bad)).contains("tap 12"));
    assert!(err_of(ModelConfig::from_hf_json("{")).contains("not valid JSON"));
}

/// The fixture's tensors in original names, to edit into bad files.
fn original_tensors() -> (BTreeMap<String, HostTensor>, HashMap<String, String>) {
    let sd = read_safetensors(&fixtures().join("original.safetensors")).unwrap();
    (sd.tensors, sd.metadata)
}

#[test]
fn mismatched_checkpoints_list_what_is_missing_unexpected_and_misshaped() {
    let dir = scratch("mismatch");
    let (mut t, meta) = original_tensors();
    t.remove("pretrained.blocks.2.mlp.fc1.bias");
    t.insert("pretrained.blocks.9.norm1.weight".into(), HostTensor { shape: vec![64], data: vec![0.0; 64] });
    let w = t.get_mut("depth_head.scratch.layer3_rn.weight").unwrap();
    w.shape = vec![16, 31, 3, 3];
    w.data.truncate(16 * 31 * 9);
    let path = dir.join("bad.safetensors");
    write_safetensors(&path, &t, meta).unwrap();
    let e = err_of(open(&path, &LoadOptions::default()));
    assert!(e.contains("bad.safetensors"), "{e}");
    assert!(e.contains("1 missing") && e.contains("pretrained.blocks.2.mlp.fc1.bias"), "{e}");
    assert!(e.contains("1 unexpected") && e.contains("pretrained.blocks.9.norm1.weight"), "{e}");
    assert!(e.contains("wrong shape") && e.contains("layer3_rn.weight: expected [16, 32, 3, 3]"), "{e}");
}

#[test]
fn bad_paths_and_files_are_named() {
    let dir = scratch("badfiles");
    let e = err_of(open(&dir.join("nope.safetensors"), &LoadOptions::default()));
    assert!(e.contains("nope.safetensors") && e.contains("no such"), "{e}");
    let pth = dir.join("depth_anything_v2_vits.pth");
    std::fs::write(&pth, b"PK\x03\x04").unwrap();
    let e = err_of(open(&pth, &LoadOptions::default()));
    assert!(e.contains("tools/convert_pth.py"), "{e}");
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}").unwrap();
    let e = err_of(open(&junk, &LoadOptions::default()));
    assert!(e.contains("junk.safetensors") && e.contains("not a valid safetensors"), "{e}");
    let e = err_of(open(&dir, &LoadOptions::default()));
    assert!(e.contains("no model.safetensors"), "{e}");
    // A folder whose config.json is broken.
    std::fs::copy(fixtures().join("hf/model.safetensors"), dir.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("config.json"), "{\"backbone_config\": {\"hidden_size\": 64}}").unwrap();
    let e = err_of(open(&dir, &LoadOptions::default()));
    assert!(e.contains("config.json") && e.contains("num_hidden_layers"), "{e}");
    // Tensors that are not a depth model at all.
    let other = dir.join("other.safetensors");
    let t = BTreeMap::from([("conv.weight".to_string(), HostTensor { shape: vec![2], data: vec![1.0, 2.0] })]);
    write_safetensors(&other, &t, HashMap::new()).unwrap();
    let e = err_of(open(&other, &LoadOptions::default()));
    assert!(e.contains("other.safetensors") && e.contains("not a Depth Anything V2 or DINOv2"), "{e}");
    // A preset that does not match the file.
    let e = err_of(open(
        &fixtures().join("original.safetensors"),
        &LoadOptions { preset: Some("vits".into()), ..Default::default() },
    ));
    assert!(e.contains("wrong shape") && e.contains("pos_embed"), "{e}");
}

/// The tensors as bits (NaN equals NaN), for comparing two reads.
fn bits_of(sd: &odgpu::model::weights::StateDict) -> (Vec<(String, Vec<usize>, Vec<u32>)>, Vec<(String, String)>) {
    let t = sd.tensors.iter().map(|(k, v)| (k.clone(), v.shape.clone(), v.data.iter().map(|x| x.to_bits()).collect()));
    let mut m: Vec<(String, String)> = sd.metadata.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    m.sort();
    (t.collect(), m)
}

#[test]
fn reading_tensor_by_tensor_agrees_with_the_safetensors_crate() {
    // read_safetensors checks the header itself and reads one tensor at a time; the crate checks
    // a whole file in memory. On every fuzz-corpus file and fixture, and on a file cut short,
    // one byte long and with a header past its end, both must load the same tensors or both refuse.
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files: Vec<PathBuf> =
        std::fs::read_dir(root.join("fuzz/corpus/safetensors")).unwrap().map(|e| e.unwrap().path()).collect();
    files.push(fixtures().join("original.safetensors"));
    files.push(fixtures().join("hf/model.safetensors"));
    let dir = scratch("stream-read");
    let whole = std::fs::read(fixtures().join("original.safetensors")).unwrap();
    for (name, bytes) in [
        ("short.safetensors", whole[..whole.len() - 1].to_vec()),
        ("long.safetensors", [whole.as_slice(), &[0]].concat()),
        ("header-past-end.safetensors", [&(whole.len() as u64).to_le_bytes()[..], &whole[8..]].concat()),
        ("tiny.safetensors", vec![7]),
    ] {
        std::fs::write(dir.join(name), bytes).unwrap();
        files.push(dir.join(name));
    }
    let (mut loaded, mut refused) = (0, 0);
    for f in &files {
        let bytes = std::fs::read(f).unwrap();
        match (read_safetensors(f), parse_safetensors(&bytes, f)) {
            (Ok(a), Ok(b)) => {
                assert!(bits_of(&a) == bits_of(&b), "{}: the two reads differ", f.display());
                loaded += 1;
            }
            (Err(a), Err(_)) => {
                let a = format!("{a:#}");
                assert!(a.contains(&*f.to_string_lossy()), "{}: the error does not name the file: {a}", f.display());
                refused += 1;
            }
            (a, b) => panic!("{}: read tensor by tensor {:?}, by the crate {:?}", f.display(), a.err(), b.err()),
        }
    }
    // The corpus holds both kinds, and the four made here are refused.
    assert!(loaded > 10 && refused > 10, "{loaded} loaded, {refused} refused");
    for name in ["short", "long", "header-past-end", "tiny"] {
        assert!(read_safetensors(&dir.join(format!("{name}.safetensors"))).is_err(), "{name} was read");
    }
}

#[test]
fn sizes_are_inferred_from_shapes_when_nothing_says_them() {
    let dir = scratch("infer");
    let (t, _) = original_tensors();
    let path = dir.join("plain.safetensors");
    write_safetensors(&path, &t, HashMap::new()).unwrap();
    let ck = open(&path, &LoadOptions::default()).unwrap();
    let e = &ck.cfg.encoder;
    assert_eq!((e.embed_dim, e.depth, e.mlp_hidden, e.pos_grid, e.heads), (64, 4, 256, 37, 1));
    assert_eq!(ck.cfg.head.out_channels, [8, 16, 32, 64]);
    assert_eq!(ck.cfg.head.features, 16);
    assert!(ck.config_source.contains("shapes"), "{}", ck.config_source);
    assert_eq!(ck.layout, Layout::Original);
}

#[test]
fn a_dinov2_backbone_alone_gets_a_fresh_head_and_the_same_taps() {
    with_gpu(|gpu| {
        let dir = scratch("backbone");
        let hf = read_safetensors(&fixtures().join("hf/model.safetensors")).unwrap();
        let backbone: BTreeMap<String, HostTensor> = hf
            .tensors
            .into_iter()
            .filter_map(|(k, v)| k.strip_prefix("backbone.").map(|s| (s.to_string(), v)))
            .collect();
        write_safetensors(&dir.join("model.safetensors"), &backbone, HashMap::new()).unwrap();
        let cfg = r#"{"model_type": "dinov2", "hidden_size": 64, "num_hidden_layers": 4, "num_attention_heads": 2,
            "mlp_ratio": 4, "patch_size": 14, "image_size": 518, "layer_norm_eps": 1e-6, "out_indices": [1, 2, 3, 4]}"#;
        std::fs::write(dir.join("config.json"), cfg).unwrap();
        let ck = open(&dir, &LoadOptions::default()).unwrap();
        assert_eq!(ck.layout, Layout::HfBackbone);
        assert!(ck.fresh_head);
        assert_eq!(ck.tensors.len(), expected_tensors(&ck.cfg).len());
        let fresh = ck.build(gpu).unwrap();
        let full = open(&fixtures().join("original.safetensors"), &LoadOptions::default()).unwrap().build(gpu).unwrap();
        let x: Vec<f32> = (0..3 * 28 * 42).map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0).collect();
        let g = Graph::no_grad(gpu);
        let xv = g.constant(gpu.upload(&[1, 3, 28, 42], &x).unwrap());
        let a = fresh.pretrained.forward_taps(&g, &xv).unwrap();
        let b = full.pretrained.forward_taps(&g, &xv).unwrap();
        for (ta, tb) in a.iter().zip(&b) {
            assert_eq!(gpu.to_vec(&ta.value).unwrap(), gpu.to_vec(&tb.value).unwrap());
        }
        // The head is new but usable: a finite depth in (0, max_depth).
        let d = fresh.forward(&g, &xv).unwrap().depth;
        assert!(gpu.to_vec(&d.value).unwrap().iter().all(|v| v.is_finite() && *v > 0.0 && *v < 80.0));
    });
}

#[test]
fn saved_checkpoints_round_trip_with_config_and_f_mean() {
    with_gpu(|gpu| {
        let dir = scratch("roundtrip");
        let opts = LoadOptions { f_mean: Some(721.5), ..Default::default() };
        let ck = open(&fixtures().join("hf"), &opts).unwrap();
        let model = ck.build(gpu).unwrap();
        let path = dir.join("ckpt.safetensors");
        model.save(gpu, &path, &[]).unwrap();
        let back = open(&path, &LoadOptions::default()).unwrap();
        assert_eq!(back.cfg, ck.cfg, "config and f_mean come back from the metadata");
        assert_eq!(back.cfg.f_mean, Some(721.5));
        // The same weights in PyTorch layout as the original-layout fixture (f32 now, not f16).
        let (orig, _) = original_tensors();
        for (k, t) in &back.tensors.to_host().unwrap() {
            assert_eq!(&orig[k].shape, &t.shape, "{k}");
            assert_eq!(&orig[k].data, &t.data, "{k}");
        }
        // The mean canonical camera: depth x F_net / f_mean, with F_net the focal length of the
        // network's input (the 74x74 image goes in at 518x518: 7 x 1443 px).
        let img = load_rgb(&fixtures().join("square.png")).unwrap();
        let p = Predictor::new(gpu, back.build(gpu).unwrap(), 518).unwrap();
        let plain = p.predict(&img, None).unwrap();
        assert_eq!(plain.scaling, FocalScaling::NoFocalGiven);
        let scaled = p.predict(&img, Some(1443.0)).unwrap();
        assert_eq!(scaled.scaling, FocalScaling::Rescaled { focal: 1443.0, net_focal: 7.0 * 1443.0, f_mean: 721.5 });
        for (a, b) in plain.depth.data.iter().zip(&scaled.depth.data) {
            assert!((a * 14.0 - b).abs() <= 1e-5 * b.abs(), "{a} x 14 != {b}");
        }
        assert!(p.predict(&img, Some(-3.0)).is_err());
        // No file is left behind under a temporary name.
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
    });
}

#[test]
fn grey_rgba_and_16_bit_images_are_read_as_rgb() {
    let dir = scratch("images");
    let (w, h) = (5u32, 3u32);
    let grey: Vec<u8> = (0..w * h).map(|i| (i * 17) as u8).collect();
    image::GrayImage::from_raw(w, h, grey.clone()).unwrap().save(dir.join("g.png")).unwrap();
    let rgba: Vec<u8> = grey.iter().flat_map(|&v| [v, v, v, 99]).collect();
    image::RgbaImage::from_raw(w, h, rgba).unwrap().save(dir.join("a.png")).unwrap();
    let g16: Vec<u16> = grey.iter().map(|&v| v as u16 * 257).collect();
    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, g16).unwrap().save(dir.join("g16.png")).unwrap();
    let a = load_rgb(&dir.join("g.png")).unwrap();
    for f in ["a.png", "g16.png"] {
        let b = load_rgb(&dir.join(f)).unwrap();
        assert_eq!((b.width, b.height), (5, 3));
        for (x, y) in a.data.iter().zip(&b.data) {
            assert!((x - y).abs() < 1e-6, "{f}");
        }
    }
    assert!((a.pixel(1, 0)[2] - 17.0 / 255.0).abs() < 1e-6);
    std::fs::write(dir.join("broken.png"), b"\x89PNG\r\n\x1a\nxx").unwrap();
    let e = err_of(load_rgb(&dir.join("broken.png")));
    assert!(e.contains("broken.png"), "{e}");
    std::fs::write(dir.join("text.png"), b"hello").unwrap();
    assert!(err_of(load_rgb(&dir.join("text.png"))).contains("text.png"));
    let _ = Path::new("");
}

#[test]
fn a_checkpoint_is_read_tensor_by_tensor_from_the_file_it_opened() {
    let dir = scratch("lazy");
    let path = dir.join("model.safetensors");
    let (orig, meta) = original_tensors();
    write_safetensors(&path, &orig, meta.clone()).unwrap();
    let ck = open(&path, &LoadOptions::default()).unwrap();
    // Replaced under its name after it was opened, as a training run writes its checkpoints (a
    // temporary file and a rename): what is read is still the file that was opened.
    let mut other = orig.clone();
    other.values_mut().for_each(|t| t.data.iter_mut().for_each(|v| *v += 1.0));
    write_safetensors(&path, &other, meta).unwrap();
    let host = ck.tensors.to_host().unwrap();
    assert_eq!(host.len(), ck.tensors.len());
    for (k, t) in &host {
        assert_eq!(t, &orig[k], "{k}");
    }
    let mut tensors = ck.tensors;
    let name = "depth_head.scratch.output_conv1.weight";
    assert_eq!(tensors.read(name).unwrap().as_ref(), Some(&orig[name]));
    assert_eq!(tensors.take(name).unwrap().as_ref(), Some(&orig[name]), "read leaves it in the set");
    assert!(tensors.take(name).unwrap().is_none(), "take takes it out");
    // Cut short in place after it was opened: a clear error that names the file and the tensor.
    let ck = open(&path, &LoadOptions::default()).unwrap();
    let len = std::fs::metadata(&path).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&path).unwrap().set_len(len - 64).unwrap();
    let e = err_of(ck.tensors.to_host());
    assert!(e.contains(&path.display().to_string()) && e.contains("cannot read tensor"), "{e}");
    // The HuggingFace layout's query, key and value, three parts of the file, come out stacked.
    let hf = open(&fixtures().join("hf"), &LoadOptions::default()).unwrap().tensors.to_host().unwrap();
    for (k, t) in &hf {
        assert_eq!(t.shape, orig[k].shape, "{k}");
        let err = t.data.iter().zip(&orig[k].data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(err < 1e-2, "{k}: {err}");
    }
}

#[test]
fn a_random_model_is_drawn_tensor_by_tensor_with_the_same_values() {
    use odgpu::model::init::{random_tensors, InitScope, RandomTensors};
    use odgpu::model::tensor_set::TensorSet;
    let cfg = ModelConfig::preset("tiny", OutputKind::Metric { max_depth: 80.0 }).unwrap();
    let want = random_tensors(&cfg, 7, InitScope::All);
    let set = || TensorSet::random(RandomTensors::new(&cfg, 7, InitScope::All));
    assert_eq!(set().to_host().unwrap(), want);
    let mut s = set();
    assert_eq!(s.len(), want.len());
    let name = "pretrained.blocks.2.mlp.fc1.weight";
    assert_eq!(s.read(name).unwrap().as_ref(), Some(&want[name]));
    // Taken in another order than the stream draws them (names sorted, backwards).
    for k in want.keys().rev() {
        assert_eq!(s.take(k).unwrap().as_ref(), Some(&want[k]), "{k}");
    }
    assert!(s.is_empty() && s.take(name).unwrap().is_none());
    let head = TensorSet::random(RandomTensors::new(&cfg, 7, InitScope::Head)).to_host().unwrap();
    assert_eq!(head, random_tensors(&cfg, 7, InitScope::Head));
    assert!(head.keys().all(|k| k.starts_with("depth_head.")) && !head.is_empty());
}
