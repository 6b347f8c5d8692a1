//! The `hevpr` binary: parses the command line, calls the library and prints; one error line on failure.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    cli::quiet_gdal();
    match cli::run() {
        Ok(code) => code,
        Err(err) => {
            eprintln!("hevpr: {err}");
            ExitCode::from(2)
        }
    }
}
