//! The whole model against PyTorch: the fixtures of tools/make_model_fixtures.py (a tiny random
//! Depth Anything V2, checked there against transformers) in both key layouts, through odgpu's
//! own preprocessing, network and resize back.

use std::path::{Path, PathBuf};

use odgpu::autograd::Graph;
use odgpu::infer::Predictor;
use odgpu::io::image::load_rgb;
use odgpu::model::load::{open, LoadOptions};
use odgpu::model::preprocess::image_to_tensor;
use odgpu::model::weights::HostTensor;

use crate::common::{assert_close, with_gpu};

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
        let ix = &self.index[&format!("{what}.index")];
        let want: Vec<f64> = self.tensors[&format!("{what}.value")].data.iter().map(|&v| v as f64).collect();
        let picked: Vec<f32> = ix.iter().map(|&i| got[i]).collect();
        assert_close(&format!("{} {what}", self.name), &picked, &want, abs, rel);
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
            let g = Graph::no_grad(gpu);
            let out = model.forward(&g, &g.constant(gpu.upload(&[1, 3, h, w], &x).unwrap())).unwrap();
            for (i, t) in out.taps.iter().enumerate() {
                c.check_samples(&format!("tap{i}"), &gpu.to_vec(&t.value).unwrap(), 2e-4, 1e-3);
            }
            for (k, p) in [4, 3, 2, 1].iter().zip(&out.paths) {
                c.check_samples(&format!("path{k}"), &gpu.to_vec(&p.value).unwrap(), 2e-4, 1e-3);
            }
            c.check_samples("net_depth", &gpu.to_vec(&out.depth.value).unwrap(), 1e-3, 0.0);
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
    // Where the full-resolution head maps exceed one buffer binding (vits at 1036x1036 on
    // lavapipe), the last stage runs in bands of rows with a one-row halo; with the limit lowered
    // to 8 MiB the tiny model's 518x518 output takes five bands and must not change.
    with_gpu(|gpu| {
        let ck = open(&fixtures().join("original.safetensors"), &LoadOptions::default()).unwrap();
        let model = ck.build(gpu).unwrap();
        let img = load_rgb(&fixtures().join("square.png")).unwrap();
        let (x, h, w) = image_to_tensor(&img, 518, 14);
        let run = || {
            let g = Graph::no_grad(gpu);
            let out = model.forward(&g, &g.constant(gpu.upload(&[1, 3, h, w], &x).unwrap())).unwrap();
            gpu.to_vec(&out.depth.value).unwrap()
        };
        let whole = run();
        gpu.set_binding_limit(Some(8 << 20));
        let banded = run();
        gpu.set_binding_limit(None);
        let want: Vec<f64> = whole.iter().map(|&v| v as f64).collect();
        assert_close("banded head", &banded, &want, 1e-4, 1e-6);
    });
}
