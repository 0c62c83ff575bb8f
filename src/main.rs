//! The `stac` binary: see `stac --help`.

use std::process::ExitCode;

fn main() -> ExitCode {
    match stac_mpc::cli::run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
