use std::process::ExitCode;

fn main() -> ExitCode {
    odgpu::gpu::disable_device_select_layer();
    odgpu::logging::init();
    // Before any thread starts: MPI is initialised here under a launcher (the `mpi` feature).
    let comm = odgpu::dist::Comm::init();
    match odgpu_cli::run(&comm) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let together = e.downcast_ref::<odgpu::dist::EveryRank>().is_some();
            if !together {
                eprintln!("error: {}{e:#}", comm.prefix());
                if comm.is_distributed() {
                    // The other ranks may be waiting for this one in a collective: end them all.
                    comm.abort(1);
                }
            } else if comm.is_root() {
                eprintln!("error: {e:#}");
            }
            ExitCode::FAILURE
        }
    }
}

#[path = "cli/mod.rs"]
mod odgpu_cli;
