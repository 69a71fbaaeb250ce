//! Building modules from canonical tensors by name (a prefix builder, as candle's VarBuilder),
//! and writing them back in PyTorch layout.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::fmt::Display;
use std::rc::Rc;

use anyhow::{bail, Context, Result};

use super::host_tensor::HostTensor;
use super::tensor_set::TensorSet;
use crate::autograd::Param;
use crate::gpu::Gpu;

/// How a PyTorch tensor is laid out on the GPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GpuLayout {
    /// Unchanged (Linear [out, in], vectors, tokens).
    Same,
    /// Conv2d [O, I, KH, KW] -> [KH, KW, I, O] (HWIO, channels-last convolution).
    Conv,
    /// ConvTranspose2d [I, O, K, K] -> [I, K, K, O]: read as a matrix [I, K*K*O], the layer is
    /// one GEMM.
    ConvTranspose,
    /// Conv2d [O, I, P, P] as a Linear [O, I*P*P] over (c, ky, kx) patch columns.
    PatchLinear,
}

/// Permutes a 4-D tensor: out[..] = in[perm applied]; `perm[j]` is the input dim of output dim j.
fn permute4(t: &HostTensor, perm: [usize; 4]) -> HostTensor {
    let s = &t.shape;
    let out_shape: Vec<usize> = perm.iter().map(|&p| s[p]).collect();
    let in_strides = [s[1] * s[2] * s[3], s[2] * s[3], s[3], 1];
    let mut data = Vec::with_capacity(t.data.len());
    for a in 0..out_shape[0] {
        for b in 0..out_shape[1] {
            for c in 0..out_shape[2] {
                for d in 0..out_shape[3] {
                    let idx = [a, b, c, d];
                    let mut off = 0;
                    for j in 0..4 {
                        off += idx[j] * in_strides[perm[j]];
                    }
                    data.push(t.data[off]);
                }
            }
        }
    }
    HostTensor { shape: out_shape, data }
}

/// The inverse permutation.
fn inverse(perm: [usize; 4]) -> [usize; 4] {
    let mut inv = [0; 4];
    for (j, &p) in perm.iter().enumerate() {
        inv[p] = j;
    }
    inv
}

impl GpuLayout {
    fn perm(self) -> Option<[usize; 4]> {
        match self {
            GpuLayout::Conv => Some([2, 3, 1, 0]),
            GpuLayout::ConvTranspose => Some([0, 2, 3, 1]),
            _ => None,
        }
    }
    /// PyTorch layout -> GPU layout.
    pub fn to_gpu(self, t: &HostTensor) -> Result<HostTensor> {
        match self {
            GpuLayout::Same => Ok(t.clone()),
            GpuLayout::PatchLinear => {
                let o = t.shape[0];
                Ok(HostTensor { shape: vec![o, t.data.len() / o], data: t.data.clone() })
            }
            _ => {
                if t.shape.len() != 4 {
                    bail!("a convolution weight must be 4-D, got {:?}", t.shape);
                }
                Ok(permute4(t, self.perm().unwrap()))
            }
        }
    }
    /// PyTorch layout -> GPU layout, taking `t` (no copy where the layouts agree).
    pub fn into_gpu(self, t: HostTensor) -> Result<HostTensor> {
        match self {
            GpuLayout::Same => Ok(t),
            GpuLayout::PatchLinear => {
                let o = t.shape[0];
                Ok(HostTensor { shape: vec![o, t.data.len() / o], data: t.data })
            }
            _ => self.to_gpu(&t),
        }
    }
    /// GPU layout -> PyTorch layout of `torch_shape`.
    pub fn to_torch(self, data: Vec<f32>, gpu_shape: &[usize], torch_shape: &[usize]) -> HostTensor {
        match self.perm() {
            Some(p) => permute4(&HostTensor { shape: gpu_shape.to_vec(), data }, inverse(p)),
            None => HostTensor { shape: torch_shape.to_vec(), data },
        }
    }
}

/// Every parameter of a model with its PyTorch shape and GPU layout, in build order.
#[derive(Default)]
pub struct ParamStore {
    entries: RefCell<Vec<(Rc<Param>, Vec<usize>, GpuLayout)>>,
}

impl ParamStore {
    pub fn params(&self) -> Vec<Rc<Param>> {
        self.entries.borrow().iter().map(|(p, _, _)| p.clone()).collect()
    }
    pub fn len(&self) -> usize {
        self.entries.borrow().len()
    }
    /// Bytes of every parameter as f32, and of those whose buffer was released (held only as
    /// a GEMM's texture, `Block::hold_weights_as_textures`).
    pub fn bytes(&self) -> (u64, u64) {
        self.entries.borrow().iter().fold((0, 0), |(all, released), (p, _, _)| {
            let b = p.value.bytes();
            (all + b, released + if p.value.is_released() { b } else { 0 })
        })
    }
    pub fn is_empty(&self) -> bool {
        self.entries.borrow().is_empty()
    }
    /// Reads every parameter back in PyTorch layout under its canonical name.
    pub fn state_dict(&self, gpu: &Gpu) -> Result<BTreeMap<String, HostTensor>> {
        let mut out = BTreeMap::new();
        for (p, torch_shape, layout) in self.entries.borrow().iter() {
            let data = gpu.to_vec(&p.value)?;
            out.insert(p.name.clone(), layout.to_torch(data, p.value.shape(), torch_shape));
        }
        Ok(out)
    }

    /// Reads back, in PyTorch layout under its canonical name, the gradient of every parameter
    /// that has one (a parity check against PyTorch's `.grad`).
    pub fn grad_dict(&self, gpu: &Gpu) -> Result<BTreeMap<String, HostTensor>> {
        let mut out = BTreeMap::new();
        for (p, _, _) in self.entries.borrow().iter() {
            if let Some(g) = p.grad.borrow().as_ref() {
                out.insert(p.name.clone(), self.to_torch(gpu, &p.name, g)?);
            }
        }
        Ok(out)
    }

    /// Reads back `t`, a tensor laid out as the parameter `name` is on the GPU (its gradient, its
    /// optimiser moments), in that parameter's PyTorch layout.
    pub fn to_torch(&self, gpu: &Gpu, name: &str, t: &crate::gpu::Tensor) -> Result<HostTensor> {
        let entries = self.entries.borrow();
        let (p, torch_shape, layout) =
            entries.iter().find(|(p, _, _)| p.name == name).with_context(|| format!("no parameter {name}"))?;
        if t.shape() != p.value.shape() {
            bail!("{name}: a tensor of shape {:?} is not laid out as the parameter's {:?}", t.shape(), p.value.shape());
        }
        Ok(layout.to_torch(gpu.to_vec(t)?, t.shape(), torch_shape))
    }
}

/// Where a model's builder finds its canonical tensors.
#[derive(Clone, Copy)]
enum Source<'a> {
    /// Read and left in place (training keeps its checkpoint's tensors).
    Borrowed(&'a BTreeMap<String, HostTensor>),
    /// Taken out as each is uploaded (and read from its file only then), so the host never holds
    /// the weights whole beside the device's copy (`DepthAnything::from_tensors_taken`).
    Taken(&'a RefCell<TensorSet>),
}

/// A view of the canonical tensors under a name prefix.
#[derive(Clone)]
pub struct Vb<'a> {
    pub gpu: &'a Gpu,
    tensors: Source<'a>,
    store: &'a ParamStore,
    prefix: String,
    /// For a model that only infers: each convolution's weight is held as its texture as soon
    /// as it is uploaded (`Vb::inferring`).
    infer_only: bool,
}

impl<'a> Vb<'a> {
    pub fn new(gpu: &'a Gpu, tensors: &'a BTreeMap<String, HostTensor>, store: &'a ParamStore) -> Vb<'a> {
        Vb { gpu, tensors: Source::Borrowed(tensors), store, prefix: String::new(), infer_only: false }
    }
    /// A builder that takes each tensor out of `tensors` as it uploads it.
    pub fn taking(gpu: &'a Gpu, tensors: &'a RefCell<TensorSet>, store: &'a ParamStore) -> Vb<'a> {
        Vb { gpu, tensors: Source::Taken(tensors), store, prefix: String::new(), infer_only: false }
    }
    /// The same builder for a model that will only infer: the convolutions it builds hold their
    /// weights as the textures their kernels read as soon as each is uploaded
    /// (`conv2d_subgroup::hold_weight_as_texture`), so that no more than one such weight is ever held
    /// twice (vitl's head: 115 MiB of f32 buffers otherwise all uploaded before the first went).
    pub fn inferring(self, infer_only: bool) -> Vb<'a> {
        Vb { infer_only, ..self }
    }
    /// The builder one level down: `vb.pp("blocks").pp(3)`.
    pub fn pp(&self, s: impl Display) -> Vb<'a> {
        let prefix = if self.prefix.is_empty() { s.to_string() } else { format!("{}.{s}", self.prefix) };
        Vb { prefix, ..self.clone() }
    }
    fn full(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }
    /// Uploads tensor `name` under this prefix in `layout`.
    pub fn get(&self, name: &str, layout: GpuLayout) -> Result<Rc<Param>> {
        let full = self.full(name);
        let missing = || format!("the checkpoint has no tensor {full}");
        let (torch_shape, g) = match self.tensors {
            Source::Borrowed(map) => {
                let t = map.get(&full).with_context(missing)?;
                (t.shape.clone(), layout.to_gpu(t))
            }
            Source::Taken(map) => {
                let t = map.borrow_mut().take(&full)?.with_context(missing)?;
                (t.shape.clone(), layout.into_gpu(t))
            }
        };
        let g = g.with_context(|| format!("tensor {full}"))?;
        let value = self.gpu.upload(&g.shape, &g.data)?;
        drop(g);
        let p = Param::new(full, value);
        self.store.entries.borrow_mut().push((p.clone(), torch_shape, layout));
        Ok(p)
    }
}

/// A Linear layer (`weight` [out, in], `bias` [out]).
pub struct Linear {
    pub weight: Rc<Param>,
    pub bias: Rc<Param>,
}

impl Linear {
    pub fn new(vb: &Vb) -> Result<Linear> {
        Ok(Linear { weight: vb.get("weight", GpuLayout::Same)?, bias: vb.get("bias", GpuLayout::Same)? })
    }
    pub fn forward(&self, g: &crate::autograd::Graph, x: &crate::autograd::Var) -> Result<crate::autograd::Var> {
        g.linear(x, &g.param(&self.weight), Some(&g.param(&self.bias)))
    }
}

/// A LayerNorm (`weight`, `bias`).
pub struct LayerNorm {
    pub weight: Rc<Param>,
    pub bias: Rc<Param>,
    pub eps: f32,
}

impl LayerNorm {
    pub fn new(vb: &Vb, eps: f32) -> Result<LayerNorm> {
        Ok(LayerNorm { weight: vb.get("weight", GpuLayout::Same)?, bias: vb.get("bias", GpuLayout::Same)?, eps })
    }
    pub fn forward(&self, g: &crate::autograd::Graph, x: &crate::autograd::Var) -> Result<crate::autograd::Var> {
        g.layernorm(x, &g.param(&self.weight), &g.param(&self.bias), self.eps)
    }
}

/// A Conv2d with its stride and padding; `bias` absent for the `layerN_rn` convolutions.
pub struct Conv2d {
    pub weight: Rc<Param>,
    pub bias: Option<Rc<Param>>,
    pub stride: usize,
    pub pad: usize,
}

impl Conv2d {
    pub fn new(vb: &Vb, stride: usize, pad: usize, bias: bool) -> Result<Conv2d> {
        let weight = vb.get("weight", GpuLayout::Conv)?;
        if vb.infer_only {
            crate::kernels::conv2d_subgroup::hold_weight_as_texture(vb.gpu, &weight.value)?;
        }
        let bias = if bias { Some(vb.get("bias", GpuLayout::Same)?) } else { None };
        Ok(Conv2d { weight, bias, stride, pad })
    }
    pub fn forward(&self, g: &crate::autograd::Graph, x: &crate::autograd::Var) -> Result<crate::autograd::Var> {
        let b = self.bias.as_ref().map(|b| g.param(b));
        g.conv2d(x, &g.param(&self.weight), b.as_ref(), self.stride, self.pad)
    }
    /// This convolution as a step of `Graph::conv2d_chain`, ReLU applied to its input when asked.
    pub fn step(&self, g: &crate::autograd::Graph, relu_input: bool) -> crate::autograd::ChainStep {
        crate::autograd::ChainStep {
            w: g.param(&self.weight),
            b: self.bias.as_ref().map(|b| g.param(b)),
            stride: self.stride,
            pad: self.pad,
            relu_input,
        }
    }
}

/// A ConvTranspose2d with kernel == stride.
pub struct ConvTranspose2d {
    pub weight: Rc<Param>,
    pub bias: Rc<Param>,
}

impl ConvTranspose2d {
    pub fn new(vb: &Vb) -> Result<ConvTranspose2d> {
        let weight = vb.get("weight", GpuLayout::ConvTranspose)?;
        if vb.infer_only {
            crate::kernels::conv_transpose2d::hold_weight_as_texture(vb.gpu, &weight.value)?;
        }
        Ok(ConvTranspose2d { weight, bias: vb.get("bias", GpuLayout::Same)? })
    }
    pub fn forward(&self, g: &crate::autograd::Graph, x: &crate::autograd::Var) -> Result<crate::autograd::Var> {
        g.conv_transpose2d(x, &g.param(&self.weight), Some(&g.param(&self.bias)))
    }
}
