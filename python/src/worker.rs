//! One thread per GPU adapter owns its `Gpu` and the models loaded on it (neither may leave the
//! thread: the engine's device, caches and graphs are single-threaded). Python threads send it
//! jobs and wait for the answers with the GIL released.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{channel, Sender};
use std::sync::{Arc, Mutex, OnceLock};

use anyhow::{anyhow, Result};
use pyo3::prelude::*;

use odgpu::gpu::ADAPTER_ENV;
use odgpu::gpu::{DeviceOptions, Gpu, Precision};
use odgpu::infer::Predictor;

use crate::{engine_error, OdgpuError};

/// The models a worker holds, by the id their `Model` object keeps.
pub struct Models<'g> {
    by_id: HashMap<u64, Predictor<'g>>,
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

impl<'g> Models<'g> {
    pub fn insert(&mut self, p: Predictor<'g>) -> u64 {
        let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
        self.by_id.insert(id, p);
        id
    }

    pub fn get(&self, id: u64) -> Result<&Predictor<'g>> {
        self.by_id.get(&id).ok_or_else(|| anyhow!("the model was released"))
    }
}

/// Work for the thread, run with its GPU and models.
type Job = Box<dyn for<'g> FnOnce(&'g Gpu, &mut Models<'g>) + Send>;

pub struct Worker {
    jobs: Mutex<Sender<Job>>,
    /// The adapter's name, as `odgpu info` prints it.
    pub adapter_name: String,
}

/// The workers started so far, by the adapter asked for ("" = the default choice).
fn workers() -> &'static Mutex<HashMap<String, Arc<Worker>>> {
    static W: OnceLock<Mutex<HashMap<String, Arc<Worker>>>> = OnceLock::new();
    W.get_or_init(Default::default)
}

impl Worker {
    /// The worker of `adapter` (an index or part of a name; None: ODGPU_ADAPTER or the first
    /// GPU) at `precision` (a device is opened at one precision, so each has its worker),
    /// started on first use. Opening the adapter fails here, with the engine's message.
    pub fn for_adapter(py: Python<'_>, adapter: Option<String>, precision: Precision) -> PyResult<Arc<Worker>> {
        let key = format!("{}@{}", adapter.clone().unwrap_or_default(), precision.name());
        if let Some(w) = workers().lock().unwrap().get(&key) {
            return Ok(w.clone());
        }
        let (tx, rx) = channel::<Job>();
        let (ready_tx, ready_rx) = channel::<Result<String>>();
        std::thread::Builder::new()
            .name(format!("odgpu-gpu-{key}"))
            .spawn(move || {
                // wgpu's warnings and the validation layer's errors on stderr, as the CLI has them.
                odgpu::logging::init();
                let wanted = adapter.or_else(|| std::env::var(ADAPTER_ENV).ok()).filter(|s| !s.trim().is_empty());
                let gpu = DeviceOptions::from_env()
                    .and_then(|o| Gpu::with_options(wanted.as_deref(), &DeviceOptions { precision, ..o }));
                let gpu = match gpu {
                    Ok(g) => g,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                if let Some(note) = gpu.tiles.tuning_status().ignored_note() {
                    eprintln!("{note}");
                }
                let _ = ready_tx.send(Ok(gpu.report.name.clone()));
                let mut models = Models { by_id: HashMap::new() };
                // Ends when every sender (the registry's and the models') is gone.
                for job in rx {
                    job(&gpu, &mut models);
                }
            })
            .map_err(|e| OdgpuError::new_err(format!("cannot start the GPU thread: {e}")))?;
        let name = py
            .detach(move || ready_rx.recv())
            .map_err(|_| OdgpuError::new_err("the GPU thread stopped while opening the adapter"))?
            .map_err(engine_error)?;
        let w = Arc::new(Worker { jobs: Mutex::new(tx), adapter_name: name });
        // Two threads may have raced to start one; the first registered wins, the other's thread
        // ends when its last sender is dropped.
        Ok(workers().lock().unwrap().entry(key).or_insert(w).clone())
    }

    /// Runs `f` on the worker's thread and returns its result, waiting with the GIL released.
    /// An engine error becomes OdgpuError with the CLI's message; a panic in the engine becomes
    /// OdgpuError too, and the worker lives on.
    pub fn run<R, F>(&self, py: Python<'_>, f: F) -> PyResult<R>
    where
        R: Send + 'static,
        F: for<'g> FnOnce(&'g Gpu, &mut Models<'g>) -> Result<R> + Send + 'static,
    {
        let (tx, rx) = channel::<Result<R>>();
        let job: Job = Box::new(move |gpu, models| {
            let r = catch_unwind(AssertUnwindSafe(|| f(gpu, models))).unwrap_or_else(|p| {
                let what = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                Err(anyhow!("internal error in odgpu (please report it): {what}"))
            });
            let _ = tx.send(r);
        });
        self.jobs.lock().unwrap().send(job).map_err(|_| OdgpuError::new_err("the GPU thread has stopped"))?;
        py.detach(move || rx.recv())
            .map_err(|_| OdgpuError::new_err("the GPU thread stopped during the call"))?
            .map_err(engine_error)
    }

    /// Releases a model's GPU memory (from `Model`'s drop: no answer awaited).
    pub fn forget(&self, id: u64) {
        let job: Job = Box::new(move |_, models| {
            models.by_id.remove(&id);
        });
        let _ = self.jobs.lock().unwrap().send(job);
    }
}
