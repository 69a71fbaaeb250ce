//! The whole model against PyTorch: the fixtures of tools/make_model_fixtures.py (a tiny random
//! Depth Anything V2, checked there against transformers) in both key layouts, through odgpu's
//! own preprocessing, network and resize back.

use std::path::{Path, PathBuf};

use odgpu::autograd::Graph;
use odgpu::infer::Predictor;
use odgpu::io::image::load_rgb;
use odgpu::kernels::matmul_staging;
use odgpu::model::host_tensor::HostTensor;
use odgpu::model::load::{open, LoadOptions};
use odgpu::model::preprocess::image_to_tensor;

use crate::common::{assert_close, with_each_gpu, with_gpu};

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/fixtures/dav2_tiny")
}

pub struct Case {
    name: &'static str,
    pub tensors: std::collections::BTreeMap<String, HostTensor>,
    index: std::collections::BTreeMap<String, Vec<usize>>,
}

pub fn case(name: &'static str) -> Case {
    // The loader reads float tensors; the sample indices are int32, read here directly.
    let path = fixtures().join(format!("{name}.safetensors"));
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut index = std::collections::BTreeMap::new();
    let mut tensors = std::collections::BTreeMap::new();
    for (k, v) in st.iter() {
        if v.dtype() == safetensors::Dtype::I32 {
            let ix = v.data().chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as usize).collect();
            index.insert(k.to_string(), ix);
        } else {
            let data = v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            tensors.insert(k.to_string(), HostTensor { shape: v.shape().to_vec(), data });
        }
    }
    Case { name, tensors, index }
}

impl Case {
    fn check_samples(&self, what: &str, got: &[f32], abs: f64, rel: f64) {
        self.check_samples_as(what, what, got, abs, rel)
    }
    /// `check_samples` of fixture tensor `what`, reported as `label`.
    fn check_samples_as(&self, what: &str, label: &str, got: &[f32], abs: f64, rel: f64) {
        let ix = &self.index[&format!("{what}.index")];
        let want: Vec<f64> = self.tensors[&format!("{what}.value")].data.iter().map(|&v| v as f64).collect();
        let picked: Vec<f32> = ix.iter().map(|&i| got[i]).collect();
        assert_close(&format!("{} {label}", self.name), &picked, &want, abs, rel);
    }
}

const CASES: [&str; 3] = ["square", "wide", "odd"];

#[test]
fn preprocessing_matches_opencv_pipeline() {
    for name in CASES {
        let c = case(name);
        let img = load_rgb(&fixtures().join(format!("{name}.png"))).unwrap();
        let (x, h, w) = image_to_tensor(&img, 518, 14);
        let net = &c.index["net_size"];
        assert_eq!((h, w), (net[0], net[1]), "{name}: network size");
        // The fixture samples channels-last; ours is channels-first.
        let nhwc: Vec<f32> = (0..h * w * 3).map(|i| x[(i % 3) * h * w + i / 3]).collect();
        c.check_samples("input", &nhwc, 1e-5, 1e-5);
    }
}

#[test]
fn taps_fusions_and_depth_match_pytorch() {
    with_gpu(|gpu| {
        let ck = open(&fixtures().join("original.safetensors"), &LoadOptions::default()).unwrap();
        let model = ck.build(gpu).unwrap();
        for name in CASES {
            let c = case(name);
            let img = load_rgb(&fixtures().join(format!("{name}.png"))).unwrap();
            let (x, h, w) = image_to_tensor(&img, 518, 14);
            // Every map whole (no bands), so that path_1 exists to be compared; then the depth
            // again as it is made by default (the wide image's path_1, 296x528x16, in bands).
            let default_budget = gpu.band_bytes();
            gpu.set_band_bytes(u64::MAX);
            let g = Graph::no_grad(gpu);
            let out = model.forward(&g, &g.constant(gpu.upload(&[1, 3, h, w], &x).unwrap())).unwrap();
            gpu.set_band_bytes(default_budget);
            for (i, t) in out.taps.iter().enumerate() {
                c.check_samples(&format!("tap{i}"), &gpu.to_vec(&t.value).unwrap(), 2e-4, 1e-3);
            }
            assert_eq!(out.paths.len(), 4, "path_1 was made in bands");
            for (k, p) in [4, 3, 2, 1].iter().zip(&out.paths) {
                c.check_samples(&format!("path{k}"), &gpu.to_vec(&p.value).unwrap(), 2e-4, 1e-3);
            }
            c.check_samples("net_depth", &gpu.to_vec(&out.depth.value).unwrap(), 1e-3, 0.0);
            let g = Graph::no_grad(gpu);
            let out = model.forward(&g, &g.constant(gpu.upload(&[1, 3, h, w], &x).unwrap())).unwrap();
            let depth = gpu.to_vec(&out.depth.value).unwrap();
            c.check_samples_as("net_depth", "net_depth, default bands", &depth, 1e-3, 0.0);
        }
    });
}

#[test]
fn depth_within_a_millimetre_in_both_layouts() {
    with_gpu(|gpu| {
        for model_path in [fixtures().join("original.safetensors"), fixtures().join("hf")] {
            let ck = open(&model_path, &LoadOptions::default()).unwrap();
            let p = Predictor::new(gpu, ck.build(gpu).unwrap(), 518).unwrap();
            for name in CASES {
                let c = case(name);
                let img = load_rgb(&fixtures().join(format!("{name}.png"))).unwrap();
                let pred = p.predict(&img, None).unwrap();
                let want: Vec<f64> = c.tensors["depth"].data.iter().map(|&v| v as f64).collect();
                assert_eq!((pred.depth.height, pred.depth.width), (img.height, img.width));
                assert_close(&format!("{} depth ({})", name, model_path.display()), &pred.depth.data, &want, 1e-3, 0.0);
            }
        }
    });
}

#[test]
fn banded_output_head_matches_the_whole_one() {
    // Where a full-resolution head map exceeds `band_bytes` (4 MiB by default, at most one
    // binding), the last stage runs in bands of rows with a one-row halo: the tiny model's
    // 518x518 output takes nine bands by default, five under an 8 MiB binding limit (and no band
    // budget), and 18 in 2 MiB bands (the last shifted inwards); none may change the depth of the
    // whole map. path_1 is made in bands too, by default and in 2 MiB bands: within each of the
    // tail's bands, resize, out_conv and output_conv1 over the window of path_1 rows that band
    // reads, so output_conv1's map (296x296x16, 5.6 MB) is never whole; both are whole under the
    // 8 MiB binding limit alone (the tail in bands).
    with_gpu(|gpu| {
        let ck = open(&fixtures().join("original.safetensors"), &LoadOptions::default()).unwrap();
        let model = ck.build(gpu).unwrap();
        let img = load_rgb(&fixtures().join("square.png")).unwrap();
        let (x, h, w) = image_to_tensor(&img, 518, 14);
        let run = |paths: usize| {
            let g = Graph::no_grad(gpu);
            let out = model.forward(&g, &g.constant(gpu.upload(&[1, 3, h, w], &x).unwrap())).unwrap();
            assert_eq!(out.paths.len(), paths, "path_1 made whole (4 paths) or in bands (3)");
            gpu.to_vec(&out.depth.value).unwrap()
        };
        let default_budget = gpu.band_bytes();
        gpu.set_band_bytes(u64::MAX);
        let whole = run(4);
        gpu.set_binding_limit(Some(8 << 20));
        let by_binding = run(4);
        gpu.set_binding_limit(None);
        gpu.set_band_bytes(2 << 20);
        let narrow = run(3);
        gpu.set_band_bytes(default_budget);
        let banded = run(3);
        let want: Vec<f64> = whole.iter().map(|&v| v as f64).collect();
        assert_close("banded head", &banded, &want, 1e-4, 1e-6);
        assert_close("banded head, 8 MiB bindings", &by_binding, &want, 1e-4, 1e-6);
        assert_close("banded head, 2 MiB bands", &narrow, &want, 1e-4, 1e-6);
    });
}

#[test]
fn the_banded_tail_reads_rows_of_a_map_too_large_to_bind() {
    // vitl at 1036x1036: output_conv1's 592x592x128 map (171 MiB) is over a 128 MiB binding, so
    // each band of the tail resizes rows of it from a buffer that holds only those rows (made
    // for the band from its window of path_1). Here the tiny preset at 518x518 (a 296x296x16
    // map, 5.6 MB) under a 4 MiB binding limit, against the whole head.
    use odgpu::model::{DepthAnything, ModelConfig, OutputKind};
    with_each_gpu(|gpu| {
        let cfg = ModelConfig::preset("tiny", OutputKind::Metric { max_depth: 80.0 }).unwrap();
        let model = DepthAnything::random(gpu, &cfg, 3).unwrap();
        let x: Vec<f32> = (0..3 * 518 * 518usize).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
        let run = || {
            let g = Graph::no_grad(gpu);
            let out = model.forward(&g, &g.constant(gpu.upload(&[1, 3, 518, 518], &x).unwrap())).unwrap();
            gpu.to_vec(&out.depth.value).unwrap()
        };
        let default_budget = gpu.band_bytes();
        gpu.set_band_bytes(u64::MAX);
        let whole = run();
        gpu.set_band_bytes(default_budget);
        gpu.set_binding_limit(Some(4 << 20));
        let rows = run();
        gpu.set_binding_limit(None);
        let want: Vec<f64> = whole.iter().map(|&v| v as f64).collect();
        assert_close("tail from rows of output_conv1's map", &rows, &want, 1e-4, 1e-6);
    });
}

#[test]
fn weights_held_as_textures_give_the_same_depth() {
    // A predictor frees the buffers of the encoder's GEMM weights once they are staged into the
    // textures the subgroup GEMMs read (before its first forward pass): the depth must be that
    // of a model that keeps them, at a batch size they were not staged at too; the pool must
    // hold that much less, and a freed weight must not be read.
    with_each_gpu(|gpu| {
        let ck = open(&fixtures().join("original.safetensors"), &LoadOptions::default()).unwrap();
        let img = load_rgb(&fixtures().join("wide.png")).unwrap();
        let (x, h, w) = image_to_tensor(&img, 224, 14);
        let run = |model: &odgpu::model::DepthAnything, batch: usize| {
            let g = Graph::no_grad(gpu);
            let xs: Vec<f32> = (0..batch).flat_map(|_| x.iter().copied()).collect();
            let out = model.forward(&g, &g.constant(gpu.upload(&[batch, 3, h, w], &xs).unwrap())).unwrap();
            gpu.to_vec(&out.depth.value).unwrap()
        };
        let want: Vec<f64> = run(&ck.build(gpu).unwrap(), 1).iter().map(|&v| v as f64).collect();
        let model = ck.build(gpu).unwrap();
        let linear: Vec<_> = (model.pretrained.blocks.iter())
            .flat_map(|b| [&b.attn.qkv, &b.attn.proj, &b.mlp.fc1, &b.mlp.fc2])
            .map(|l| l.weight.value.clone())
            .collect();
        let held = gpu.memory().0;
        let freed = model.pretrained.hold_weights_as_textures(gpu).unwrap();
        // And the head's convolution weights, transposed ones too.
        let head_freed = model.depth_head.hold_weights_as_textures(gpu).unwrap();
        let head_convs: Vec<_> = (model.store.params().into_iter())
            .filter(|p| p.name.starts_with("depth_head.") && p.name.ends_with(".weight") && p.value.shape().len() == 4)
            .collect();
        let released: Vec<&str> =
            head_convs.iter().filter(|p| p.value.is_released()).map(|p| p.name.as_str()).collect();
        if gpu.subgroup_size.is_some() {
            let bytes: u64 = head_convs.iter().filter(|p| p.value.is_released()).map(|p| p.value.bytes()).sum();
            assert_eq!(head_freed, bytes, "the head's freed bytes are its released weights'");
            assert_eq!(released.len(), head_convs.len(), "every convolution weight of the head, transposed ones too");
        } else {
            assert!(released.is_empty() && head_freed == 0, "the portable kernels read the head's weight buffers");
        }
        let freed_both = freed + head_freed;
        if gpu.subgroup_size.is_some() {
            assert_eq!(freed, linear.iter().map(|t| t.bytes()).sum::<u64>(), "every block's Linear weights");
            assert!(linear.iter().all(|t| t.is_released()));
            assert!(gpu.to_vec(&linear[0]).unwrap_err().to_string().contains("held only as a GEMM's texture"));
            // The projection and fc2 carry the LayerScale after them (the order is qkv, proj, fc1, fc2).
            let folded: Vec<bool> = linear.iter().map(matmul_staging::holds_folded_layerscale).collect();
            assert_eq!(
                folded,
                [false, true, false, true].repeat(linear.len() / 4),
                "LayerScale folded into proj and fc2"
            );
        } else {
            // The portable kernels read weights from their buffers.
            assert_eq!(freed, 0);
            assert!(linear.iter().all(|t| !t.is_released()));
        }
        // The pool holds whole size classes: a buffer of a weight smaller than 64 KiB is
        // rounded up to 256 bytes.
        let dropped = held - gpu.memory().0;
        let slack = 256 * released.len() as u64;
        assert!(
            (freed_both..=freed_both + slack).contains(&dropped),
            "the pool holds the freed buffers no more: {dropped} bytes fewer for {freed_both} freed"
        );
        assert_eq!(model.pretrained.hold_weights_as_textures(gpu).unwrap(), 0, "a second call frees nothing");
        assert_eq!(model.depth_head.hold_weights_as_textures(gpu).unwrap(), 0, "nor for the head");
        assert_close("depth with the weights as textures", &run(&model, 1), &want, 1e-6, 1e-6);
        let two = run(&model, 2);
        assert_close("second image of a batch of two", &two[want.len()..], &want, 1e-5, 1e-5);
        // Built for inference (`odgpu infer`, Python, eval): the checkpoint's tensors taken as
        // they are uploaded and each block staged as it is built: the same weights released,
        // the same depth.
        let built = ck.into_inference_model(gpu).unwrap();
        let (all, released) = built.store.bytes();
        assert_eq!((all, released), model.store.bytes(), "parameter bytes, and those held only as textures");
        assert_eq!(released, freed_both);
        assert_eq!(built.pretrained.hold_weights_as_textures(gpu).unwrap(), 0, "staged while built");
        assert_eq!(built.depth_head.hold_weights_as_textures(gpu).unwrap(), 0, "the head too");
        assert_close("depth of the model built for inference", &run(&built, 1), &want, 1e-6, 1e-6);
    });
}

#[test]
fn every_pipeline_a_model_runs_is_in_the_catalog() {
    // The shader test translates the catalog's pipelines for every back end; a launcher that
    // makes a specialisation the catalog lacks would escape it. A tiny model's inference and
    // training step (frozen and one block unfrozen), and whatever else this thread's device ran.
    use odgpu::kernels::catalog::{every_kernel, SUBGROUP_SIZES};
    let catalog: std::collections::HashSet<_> = every_kernel(&SUBGROUP_SIZES).into_iter().collect();
    with_each_gpu(|gpu| {
        odgpu::bench::infer::bench_infer(gpu, "tiny", 70, 98, 1, false).unwrap();
        odgpu::bench::train::bench_train(gpu, "tiny", (70, 84), 2, 1, 1, false).unwrap();
        let missing: Vec<String> = gpu
            .pipeline_keys()
            .iter()
            .filter(|k| !catalog.contains(k))
            .map(|k| format!("{} [{}]", k.entry, k.variant()))
            .collect();
        assert!(missing.is_empty(), "{} ran pipelines the catalog lacks: {missing:?}", gpu.kernel_family());
    });
}

#[test]
fn predict_frees_each_map_once_read_and_gives_the_depth_of_forward() {
    // `DepthAnything::predict` (what infer, the Python Model, eval and tune run) drops the taps
    // and the fusion outputs as soon as the next stage has read them: the same kernels on the
    // same inputs, so the same depth bit for bit, with a lower peak of live maps.
    use odgpu::model::{DepthAnything, ModelConfig, OutputKind};
    with_gpu(|gpu| {
        let cfg = ModelConfig::preset("tiny", OutputKind::Metric { max_depth: 80.0 }).unwrap();
        let model = DepthAnything::random_with(gpu, &cfg, 5, true).unwrap();
        let x: Vec<f32> = (0..3 * 518 * 518usize).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
        let x = gpu.upload(&[1, 3, 518, 518], &x).unwrap();
        gpu.sync().unwrap();
        let g = Graph::no_grad(gpu);
        gpu.reset_peak_memory();
        let out = model.forward(&g, &g.constant(x.clone())).unwrap();
        let taps_bytes: u64 = out.taps.iter().map(|t| t.value.bytes()).sum();
        let by_forward = gpu.to_vec(&out.depth.value).unwrap();
        let forward_peak = gpu.memory().1;
        drop(out);
        gpu.sync().unwrap();
        gpu.reset_peak_memory();
        let depth = model.predict(&g, &g.constant(x.clone())).unwrap();
        let by_predict = gpu.to_vec(&depth.value).unwrap();
        let predict_peak = gpu.memory().1;
        drop(depth);
        assert!(by_predict == by_forward, "predict's depth differs from forward's");
        assert!(
            predict_peak + taps_bytes <= forward_peak,
            "predict's peak of live bytes {predict_peak} is not below forward's {forward_peak} by the taps' {taps_bytes}"
        );
        // A second image runs as the first did.
        let again = gpu.to_vec(&model.predict(&g, &g.constant(x)).unwrap().value).unwrap();
        assert!(again == by_forward, "predict's second run differs");
    });
}
