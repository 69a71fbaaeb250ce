//! Fresh weights: PyTorch's default initialisation for the DPT head (a DINOv2 backbone comes with
//! no head), and a DINOv2-like one for the encoder of random benchmark and test models.

use std::collections::BTreeMap;

use super::config::ModelConfig;
use super::host_tensor::HostTensor;
use super::names::expected_tensors;
use crate::rng::Rng;

#[derive(Clone, Copy, PartialEq, Eq)]
pub enum InitScope {
    /// Every tensor.
    All,
    /// Only `depth_head.*`.
    Head,
}

/// PyTorch's fan-in of a conv weight: [O, I, kh, kw] -> I*kh*kw; for ConvTranspose2d, stored
/// [I, O, k, k], PyTorch also takes dim 1 (O*k*k), and so do we.
fn fan_in(shape: &[usize]) -> usize {
    shape[1..].iter().product::<usize>().max(1)
}

/// Fresh tensors for `scope`, by canonical name: head convolutions as `nn.Conv2d.reset_parameters`
/// (weight and bias uniform in +-1/sqrt(fan_in)), encoder linears N(0, 0.02), norms 1/0,
/// LayerScale 1, embeddings N(0, 0.02).
pub fn random_tensors(cfg: &ModelConfig, seed: u64, scope: InitScope) -> BTreeMap<String, HostTensor> {
    RandomTensors::new(cfg, seed, scope).collect()
}

/// The tensors of `random_tensors` one at a time, in checkpoint order (one generator runs through
/// them all, so each tensor's values depend on its place in that order): a model built from them
/// as they come never holds them all on the host (`TensorSet::random`).
#[derive(Clone)]
pub struct RandomTensors {
    rng: Rng,
    /// The tensors still to make, in order, and every tensor's shape (a head bias's bound is its
    /// weight's fan-in).
    todo: std::vec::IntoIter<(String, Vec<usize>)>,
    shapes: BTreeMap<String, Vec<usize>>,
    scope: InitScope,
}

impl RandomTensors {
    pub fn new(cfg: &ModelConfig, seed: u64, scope: InitScope) -> RandomTensors {
        let all = expected_tensors(cfg);
        let shapes = all.iter().cloned().collect();
        RandomTensors { rng: Rng::new(seed), todo: all.into_iter(), shapes, scope }
    }

    /// The names and shapes of the tensors still to come, without drawing them.
    pub fn names_and_shapes(self) -> impl Iterator<Item = (String, Vec<usize>)> {
        let scope = self.scope;
        self.todo.filter(move |(n, _)| in_scope(scope, n))
    }
}

/// Whether `scope` draws the tensor `name` (the head's scope: `depth_head.*` only).
fn in_scope(scope: InitScope, name: &str) -> bool {
    scope == InitScope::All || name.starts_with("depth_head.")
}

impl Iterator for RandomTensors {
    type Item = (String, HostTensor);

    fn next(&mut self) -> Option<(String, HostTensor)> {
        loop {
            let (name, shape) = self.todo.next()?;
            let n: usize = shape.iter().product();
            if !in_scope(self.scope, &name) {
                continue;
            }
            let head = name.starts_with("depth_head.");
            let rng = &mut self.rng;
            let data: Vec<f32> = if head {
                let wname = name.replace(".bias", ".weight");
                let ws = self.shapes.get(&wname).unwrap_or(&shape);
                let bound = 1.0 / (fan_in(ws) as f64).sqrt();
                (0..n).map(|_| ((rng.uniform() * 2.0 - 1.0) * bound) as f32).collect()
            } else if name.ends_with("mask_token") {
                vec![0.0; n]
            } else if name.contains("norm") && name.ends_with(".weight") || name.ends_with(".gamma") {
                vec![1.0; n]
            } else if name.ends_with(".bias") {
                vec![0.0; n]
            } else {
                (0..n).map(|_| (rng.normal() * 0.02).clamp(-0.04, 0.04) as f32).collect()
            };
            return Some((name, HostTensor { shape, data }));
        }
    }
}
