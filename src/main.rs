//! The `pacl` binary: everything is in [`pacl::cli`], which parses the command line, runs the
//! command and maps its end to an exit code (0 success, 1 failure, 2 invalid input such as a bad
//! experiment file or override).

use std::process::ExitCode;

fn main() -> ExitCode {
    pacl::cli::main()
}
