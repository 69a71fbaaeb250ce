//! The shapes of the tunable kernels' launches, as `Tiles::record_tunables` records them from a
//! model's forward or training step for the tuner to time candidates on.

use serde::{Deserialize, Serialize};

use super::TunedKernel;

/// One launch of a tunable kernel with its whole shape, as recorded from a model's forward or
/// training step (`Gpu::record_tunables`), which the tuner times candidates on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(tag = "kernel", rename_all = "snake_case")]
pub enum Tunable {
    Gemm { m: usize, n: usize, k: usize },
    Conv { batch: usize, h: usize, w: usize, cin: usize, cout: usize, size: usize, stride: usize, pad: usize },
    Attention { batch: usize, tokens: usize, heads: usize, head_dim: usize },
    AttentionBackward { batch: usize, tokens: usize, heads: usize, head_dim: usize },
    PortableGemm { m: usize, n: usize, k: usize },
}

impl Tunable {
    pub fn kernel(&self) -> TunedKernel {
        match self {
            Tunable::Gemm { .. } => TunedKernel::Gemm,
            Tunable::Conv { .. } => TunedKernel::Conv,
            Tunable::Attention { .. } => TunedKernel::Attention,
            Tunable::AttentionBackward { .. } => TunedKernel::AttentionBackward,
            Tunable::PortableGemm { .. } => TunedKernel::PortableGemm,
        }
    }

    /// The shape key the tuned table keeps its choice under.
    pub fn key(&self) -> usize {
        match *self {
            Tunable::Gemm { n, .. } | Tunable::PortableGemm { n, .. } => n,
            Tunable::Conv { cout, .. } => cout,
            Tunable::Attention { head_dim, .. } | Tunable::AttentionBackward { head_dim, .. } => head_dim,
        }
    }

    pub fn describe(&self) -> String {
        match *self {
            Tunable::Gemm { m, n, k } | Tunable::PortableGemm { m, n, k } => format!("{m}x{k} @ {k}x{n}"),
            Tunable::Conv { batch, h, w, cin, cout, size, stride, pad } => {
                format!("{batch}x{h}x{w}x{cin} -> {cout}, {size}x{size} s{stride} p{pad}")
            }
            Tunable::Attention { batch, tokens, heads, head_dim }
            | Tunable::AttentionBackward { batch, tokens, heads, head_dim } => {
                format!("{batch}x{tokens} tokens, {heads} heads x {head_dim}")
            }
        }
    }
}
