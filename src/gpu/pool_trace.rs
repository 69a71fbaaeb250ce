//! `ODGPU_POOL_TRACE=<file>`: every buffer and texture the pools hand out or take back, one line
//! each, so that a pool policy can be tried offline on a real pass's sequence of requests
//! (`tools/pool_sim.py`) before anyone builds it. The pools' own figures (`bench infer`'s
//! "buffers held", "staging textures held") follow from the trace, which the simulator checks.
//!
//! Lines (ids count up from 1 per kind), after a first `texel_bytes <n>` (the textures' format):
//! - `buffer <id> take <bytes> <class> new|reused`, `buffer <id> free` (back to the pool),
//!   `buffer <id> destroy` (`Tensor::release_buffer`: the pool no longer holds it);
//! - `texture <id> take <width> <height> new|reused`, `texture <id> free`;
//! - `mark <text>` (`Gpu::trace_mark`: where a pass or stage begins).

use std::cell::{Cell, RefCell};
use std::fmt::Arguments;
use std::fs::File;
use std::io::{LineWriter, Write};
use std::path::Path;
use std::rc::Rc;

use anyhow::{Context, Result};

pub struct PoolTrace {
    out: RefCell<Option<LineWriter<File>>>,
    path: String,
    next_buffer: Cell<u64>,
    next_texture: Cell<u64>,
}

impl PoolTrace {
    /// A trace into `path` (created, or emptied): `DeviceOptions::pool_trace`, which
    /// `ODGPU_POOL_TRACE` sets.
    pub fn create(path: &Path) -> Result<Rc<PoolTrace>> {
        let file = File::create(path).with_context(|| format!("cannot create the pool trace {}", path.display()))?;
        Ok(Rc::new(PoolTrace {
            out: RefCell::new(Some(LineWriter::new(file))),
            path: path.display().to_string(),
            next_buffer: Cell::new(0),
            next_texture: Cell::new(0),
        }))
    }

    pub(crate) fn new_buffer_id(&self) -> u64 {
        self.next_buffer.set(self.next_buffer.get() + 1);
        self.next_buffer.get()
    }

    pub(crate) fn new_texture_id(&self) -> u64 {
        self.next_texture.set(self.next_texture.get() + 1);
        self.next_texture.get()
    }

    /// Writes one line. A trace that cannot be written stops with one warning: tracing must not
    /// fail the run it watches.
    pub(crate) fn line(&self, args: Arguments) {
        let mut out = self.out.borrow_mut();
        if let Some(w) = out.as_mut() {
            if let Err(e) = w.write_fmt(args).and_then(|_| w.write_all(b"\n")) {
                eprintln!("odgpu: the pool trace {} stopped: {e}", self.path);
                *out = None;
            }
        }
    }
}
