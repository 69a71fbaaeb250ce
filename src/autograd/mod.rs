//! A small tape-based autograd over the GPU kernels.
//!
//! `Graph` records each op whose inputs need gradients, with exactly the tensors its backward
//! needs; ops whose inputs are all constants (a frozen encoder, a no-grad graph) are computed and
//! not recorded, so they keep no activations alive. The tape is in execution order, so the
//! backward walk is that order reversed, one match arm per op (`backward.rs`).
//! Parameter gradients accumulate into `Param::grad` across backward calls until `zero_grad`;
//! activation gradients are written by the first contribution and added to by the rest.

mod backward;
mod fused;
mod ops;

use std::cell::{Cell, RefCell};
use std::rc::Rc;

use anyhow::{bail, Result};

use crate::gpu::{Gpu, Tensor};
pub use fused::ChainStep;
pub use ops::{Op, SilogLoss};

/// A named trainable tensor with a persistent gradient.
pub struct Param {
    pub name: String,
    pub value: Tensor,
    pub grad: RefCell<Option<Tensor>>,
    pub trainable: Cell<bool>,
}

impl Param {
    pub fn new(name: impl Into<String>, value: Tensor) -> Rc<Param> {
        Rc::new(Param { name: name.into(), value, grad: RefCell::new(None), trainable: Cell::new(true) })
    }
    pub fn zero_grad(&self) {
        self.grad.replace(None);
    }
}

/// A value in the graph: its tensor and, when it needs a gradient, its slot on the tape.
#[derive(Clone, Debug)]
pub struct Var {
    pub value: Tensor,
    pub(crate) id: Option<usize>,
}

impl Var {
    pub fn shape(&self) -> &[usize] {
        self.value.shape()
    }
    pub fn requires_grad(&self) -> bool {
        self.id.is_some()
    }
}

enum Slot {
    Activation,
    Param(Rc<Param>),
}

pub(crate) struct Record {
    pub op: Op,
    pub inputs: Vec<Option<usize>>,
    pub output: usize,
}

pub struct Graph<'g> {
    pub gpu: &'g Gpu,
    records: RefCell<Vec<Record>>,
    slots: RefCell<Vec<Slot>>,
    recording: bool,
}

/// Gradients of the leaf inputs (`Graph::input` with `requires_grad`) after a backward pass.
pub struct Grads {
    by_id: Vec<Option<Tensor>>,
}

impl Grads {
    pub fn get(&self, v: &Var) -> Option<&Tensor> {
        v.id.and_then(|i| self.by_id.get(i)).and_then(|g| g.as_ref())
    }
}

impl<'g> Graph<'g> {
    /// A graph that records ops for a backward pass.
    pub fn new(gpu: &'g Gpu) -> Graph<'g> {
        Graph { gpu, records: RefCell::new(Vec::new()), slots: RefCell::new(Vec::new()), recording: true }
    }

    /// A graph that records nothing: inference, or a frozen part of a model.
    pub fn no_grad(gpu: &'g Gpu) -> Graph<'g> {
        Graph { recording: false, ..Graph::new(gpu) }
    }

    fn new_slot(&self, slot: Slot) -> usize {
        let mut s = self.slots.borrow_mut();
        s.push(slot);
        s.len() - 1
    }

    /// A value that needs no gradient.
    pub fn constant(&self, t: Tensor) -> Var {
        Var { value: t, id: None }
    }

    /// A leaf value whose gradient `backward` returns when `requires_grad`.
    pub fn input(&self, t: Tensor, requires_grad: bool) -> Var {
        let id = (self.recording && requires_grad).then(|| self.new_slot(Slot::Activation));
        Var { value: t, id }
    }

    /// A parameter: tracked when it is trainable and the graph records.
    pub fn param(&self, p: &Rc<Param>) -> Var {
        let id = (self.recording && p.trainable.get()).then(|| self.new_slot(Slot::Param(p.clone())));
        Var { value: p.value.clone(), id }
    }

    /// Records `op` producing `value` when any input needs a gradient.
    pub(crate) fn record(&self, value: Tensor, inputs: &[&Var], op: impl FnOnce() -> Op) -> Var {
        if !self.recording || inputs.iter().all(|v| v.id.is_none()) {
            return Var { value, id: None };
        }
        let output = self.new_slot(Slot::Activation);
        self.records.borrow_mut().push(Record { op: op(), inputs: inputs.iter().map(|v| v.id).collect(), output });
        Var { value, id: Some(output) }
    }

    /// Whether an op on these inputs would be recorded (then fused inference kernels, which keep
    /// no intermediates, must not be used).
    pub fn records(&self, inputs: &[&Var]) -> bool {
        self.recording && inputs.iter().any(|v| v.id.is_some())
    }

    /// Number of recorded ops (a frozen encoder adds none).
    pub fn tape_len(&self) -> usize {
        self.records.borrow().len()
    }

    /// Back-propagates from a one-element `loss`, consuming the tape.
    pub fn backward(&self, loss: &Var) -> Result<Grads> {
        let Some(root) = loss.id else { bail!("backward: the loss does not depend on anything that needs a gradient") };
        if loss.value.numel() != 1 {
            bail!("backward: the loss must have one element, got shape {:?}", loss.shape());
        }
        let mut grads: Vec<Option<Tensor>> = (0..self.slots.borrow().len()).map(|_| None).collect();
        grads[root] = Some(crate::kernels::elementwise::fill_forward(self.gpu, &[1], 1.0)?);
        let records = std::mem::take(&mut *self.records.borrow_mut());
        for rec in records.into_iter().rev() {
            let Some(g) = grads[rec.output].take() else {
                continue;
            };
            let mut sink = Sink { graph: self, grads: &mut grads, inputs: &rec.inputs };
            backward::backward(self.gpu, &rec.op, &g, &mut sink)?;
        }
        Ok(Grads { by_id: grads })
    }
}

/// Where one op's backward sends its input gradients.
pub(crate) struct Sink<'a, 'g> {
    graph: &'a Graph<'g>,
    grads: &'a mut Vec<Option<Tensor>>,
    inputs: &'a [Option<usize>],
}

impl Sink<'_, '_> {
    /// Whether input `i` of the op needs a gradient.
    pub fn wants(&self, i: usize) -> bool {
        self.inputs.get(i).copied().flatten().is_some()
    }

    /// Runs `write(dst, accumulate)` on input `i`'s gradient tensor (of `shape`): with
    /// accumulate false on the first contribution, true after.
    pub fn add_with(
        &mut self,
        i: usize,
        shape: &[usize],
        write: impl FnOnce(&Tensor, bool) -> Result<()>,
    ) -> Result<()> {
        let Some(id) = self.inputs.get(i).copied().flatten() else {
            return Ok(());
        };
        let gpu = self.graph.gpu;
        let slots = self.graph.slots.borrow();
        let cell: &mut Option<Tensor> = self.grads.get_mut(id).expect("slot");
        match &slots[id] {
            Slot::Param(p) => {
                let mut pg = p.grad.borrow_mut();
                match pg.as_ref() {
                    Some(t) => write(t, true),
                    None => {
                        let t = gpu.empty(p.value.shape())?;
                        write(&t, false)?;
                        *pg = Some(t);
                        Ok(())
                    }
                }
            }
            Slot::Activation => match cell.as_ref() {
                Some(t) => write(t, true),
                None => {
                    let t = gpu.empty(shape)?;
                    write(&t, false)?;
                    *cell = Some(t);
                    Ok(())
                }
            },
        }
    }

    /// Sends a whole tensor as input `i`'s gradient (kept as is where it is the first, so it must
    /// be a tensor no other gradient shares: a fresh one, or the consumed output gradient).
    pub fn add_tensor(&mut self, i: usize, g: Tensor) -> Result<()> {
        let Some(id) = self.inputs.get(i).copied().flatten() else {
            return Ok(());
        };
        let first = match &self.graph.slots.borrow()[id] {
            Slot::Param(p) => p.grad.borrow().is_none(),
            Slot::Activation => self.grads[id].is_none(),
        };
        if first {
            match &self.graph.slots.borrow()[id] {
                Slot::Param(p) => *p.grad.borrow_mut() = Some(g.reshape(p.value.shape())?),
                Slot::Activation => self.grads[id] = Some(g),
            }
            return Ok(());
        }
        let gpu = self.graph.gpu;
        let shape = g.shape().to_vec();
        self.add_with(i, &shape, |dst, acc| crate::kernels::elementwise::scale_into(gpu, &g, 1.0, dst, acc))
    }
}
