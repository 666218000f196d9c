//! The `pacl` binary: parses the command line and maps errors to exit codes.

fn main() -> anyhow::Result<()> {
    Ok(())
}
