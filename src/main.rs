//! The `pacl` binary: parses the command line and maps errors to exit codes
//! (0 success, 1 failure, 2 invalid input such as a bad experiment file or override).

use std::process::ExitCode;

fn main() -> ExitCode {
    match pacl::cli::main() {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            if let Some(invalid) = err.downcast_ref::<pacl::cli::InvalidInput>() {
                eprint!("{invalid}");
                return ExitCode::from(2);
            }
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
