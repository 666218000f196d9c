//! The one writer every command prints its results through (uv's `Printer`). Commands write
//! with `writeln!(printer, ...)?`, so a failed write is an `io::Error` that travels up like any
//! other instead of a panic inside `println!`; [`is_broken_pipe`] lets `main` end quietly with
//! status 0 when the reader went away (`pacl tasks | head -1`), as ripgrep does. Logs and progress
//! bars go to stderr, not through here.

use std::fmt;
use std::io::{self, Write};
use std::sync::Mutex;

/// Where command output goes: the process's stdout, or a buffer (tests).
pub struct Printer {
    out: Mutex<Box<dyn Write + Send>>,
}

impl Printer {
    /// Prints to stdout (line-buffered by the standard library).
    pub fn stdout() -> Self {
        Printer { out: Mutex::new(Box::new(io::stdout())) }
    }

    /// Prints into any writer.
    pub fn to_writer(out: impl Write + Send + 'static) -> Self {
        Printer { out: Mutex::new(Box::new(out)) }
    }

    /// Writes formatted text; `write!(printer, ...)` and `writeln!(printer, ...)` call this.
    pub fn write_fmt(&self, args: fmt::Arguments<'_>) -> io::Result<()> {
        self.out.lock().unwrap_or_else(|poisoned| poisoned.into_inner()).write_fmt(args)
    }

    /// Writes text as it is.
    pub fn write_str(&self, text: &str) -> io::Result<()> {
        self.out.lock().unwrap_or_else(|poisoned| poisoned.into_inner()).write_all(text.as_bytes())
    }

    /// Flushes what is buffered (a broken pipe shows up here at the latest).
    pub fn flush(&self) -> io::Result<()> {
        self.out.lock().unwrap_or_else(|poisoned| poisoned.into_inner()).flush()
    }
}

/// Whether an error (anywhere in its chain) is a write to a closed pipe.
pub fn is_broken_pipe(err: &anyhow::Error) -> bool {
    err.chain().any(|cause| cause.downcast_ref::<io::Error>().is_some_and(|e| e.kind() == io::ErrorKind::BrokenPipe))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A writer whose reader has gone away.
    struct ClosedPipe;

    impl Write for ClosedPipe {
        fn write(&mut self, _: &[u8]) -> io::Result<usize> {
            Err(io::Error::from(io::ErrorKind::BrokenPipe))
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_closed_pipe_is_an_error_recognised_through_context() {
        let printer = Printer::to_writer(ClosedPipe);
        let err = writeln!(printer, "lift").unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::BrokenPipe);
        let wrapped = anyhow::Error::from(err).context("printing the tasks");
        assert!(is_broken_pipe(&wrapped));
        assert!(!is_broken_pipe(&anyhow::anyhow!("something else")));
    }
}
