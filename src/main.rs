use std::process::ExitCode;

fn main() -> ExitCode {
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
