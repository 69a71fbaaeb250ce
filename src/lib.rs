//! odgpu: metric monocular depth for orchards and vineyards, on any Vulkan GPU.
//!
//! Layers, bottom up: `gpu` owns the device (the only code with version-sensitive wgpu calls),
//! `kernels` launches the WGSL in `shaders/`, `reference` holds the plain CPU twin of every
//! kernel, `autograd` records a tape of kernel calls and walks it backwards. `model` is Depth
//! Anything V2 built on the graph, `infer` runs it on images, `io` reads and writes images and
//! depth files. Beside the network: `data`, `stereo`, `lidar` and `synth` make training data
//! (none of them uses `model`), `train` trains, `eval` scores, `bench` measures.

#![allow(clippy::too_many_arguments, clippy::type_complexity)]

pub mod autograd;
pub mod bench;
pub mod data;
pub mod dist;
pub mod eval;
pub mod gpu;
pub mod infer;
pub mod io;
pub mod kernels;
pub mod lidar;
pub mod loaders;
pub mod logging;
pub mod model;
pub mod plot;
pub mod reference;
pub mod rng;
pub mod stereo;
pub mod synth;
pub mod tiles;
pub mod train;
pub mod tune;

#[cfg(test)]
mod layout_tests {
    /// The data-preparation modules (and the file formats) stand below the network: a robot's
    /// data pipeline can use them without it, and a change to the model cannot break them.
    #[test]
    fn data_preparation_does_not_use_the_network() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mut offenders = Vec::new();
        for dir in ["data", "stereo", "lidar", "synth", "io", "eval"] {
            let mut stack = vec![root.join(dir)];
            while let Some(d) = stack.pop() {
                for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())) {
                    let p = e.unwrap().path();
                    if p.is_dir() {
                        stack.push(p);
                    } else if p.extension().is_some_and(|x| x == "rs") {
                        let text = std::fs::read_to_string(&p).unwrap();
                        for (n, line) in text.lines().enumerate() {
                            if ["crate::model", "crate::train", "crate::infer", "crate::autograd"]
                                .iter()
                                .any(|m| line.contains(m))
                            {
                                offenders.push(format!("{}:{}: {}", p.display(), n + 1, line.trim()));
                            }
                        }
                    }
                }
            }
        }
        assert!(offenders.is_empty(), "data preparation uses the network:\n{}", offenders.join("\n"));
    }
}
