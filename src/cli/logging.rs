//! Logging: `tracing` events go to stderr at the level of `-v` / `-q` (or `RUST_LOG`), and, once
//! `pacl run` knows its output directory, also to `OUT/<name>/pacl.log` at debug level with
//! timestamps, appended by every invocation (so a long sweep's history survives the terminal).

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer};

/// The log file shared by the file layer; `None` until [`log_to_file`] opens one.
#[derive(Clone, Default)]
struct LogFile(Arc<Mutex<Option<File>>>);

impl Write for LogFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match self.0.lock().expect("log file lock").as_mut() {
            Some(file) => file.write(buf),
            None => Ok(buf.len()),
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        match self.0.lock().expect("log file lock").as_mut() {
            Some(file) => file.flush(),
            None => Ok(()),
        }
    }
}

impl<'a> MakeWriter<'a> for LogFile {
    type Writer = LogFile;
    fn make_writer(&'a self) -> Self::Writer {
        self.clone()
    }
}

static LOG_FILE: OnceLock<LogFile> = OnceLock::new();

/// Installs the global subscriber: stderr at the level `-v`/`-q` ask for, and the (not yet
/// opened) log file at debug level.
pub fn init(verbose: u8, quiet: bool) {
    let level = match (quiet, verbose) {
        (true, _) => "warn",
        (false, 0) => "info",
        (false, 1) => "debug",
        (false, _) => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(format!("pacl={level},warn")));
    // Colour only for a person at a terminal: a log redirected to a file or a pipe stays plain.
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(io::stderr)
        .with_ansi(io::IsTerminal::is_terminal(&io::stderr()))
        .with_target(false)
        .without_time()
        .with_filter(filter);
    let file = LOG_FILE.get_or_init(LogFile::default).clone();
    let file_level = if verbose >= 2 { "pacl=trace,warn" } else { "pacl=debug,warn" };
    let to_file = tracing_subscriber::fmt::layer()
        .with_writer(file)
        .with_ansi(false)
        .with_target(false)
        .with_filter(EnvFilter::new(file_level));
    let _ = tracing_subscriber::registry().with(stderr).with(to_file).try_init();
}

/// From now on, log events are also appended to `dir/pacl.log` (created with `dir`). Returns the
/// file's path.
pub fn log_to_file(dir: &Path) -> io::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    let path = dir.join("pacl.log");
    let mut file = OpenOptions::new().create(true).append(true).open(&path)?;
    let args: Vec<String> = std::env::args().collect();
    writeln!(file, "\n=== {}", args.join(" "))?;
    if let Some(shared) = LOG_FILE.get() {
        *shared.0.lock().expect("log file lock") = Some(file);
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_nothing_until_a_file_is_set_then_appends() {
        let dir = std::env::temp_dir().join(format!("pacl-log-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut log = LogFile::default();
        assert_eq!(log.write(b"dropped\n").unwrap(), 8);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("x.log");
        *log.0.lock().unwrap() = Some(OpenOptions::new().create(true).append(true).open(&path).unwrap());
        log.write_all(b"kept\n").unwrap();
        log.flush().unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "kept\n");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
