use std::process::ExitCode;

fn main() -> ExitCode {
    odgpu::gpu::disable_device_select_layer();
    match odgpu_cli::run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[path = "cli/mod.rs"]
mod odgpu_cli;
