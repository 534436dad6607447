//! Logs through `tracing`: readable lines on stderr, and JSON lines in the run folder once there is one.

use std::fs::File;
use std::path::Path;
use std::sync::{Arc, Mutex};

use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer};

/// Where the JSON log goes: nowhere until a stage opens its run folder (`attach_run_dir`).
#[derive(Clone, Default)]
pub struct RunLog(Arc<Mutex<Option<File>>>);

impl RunLog {
    /// Append JSON log lines to `dir/log.jsonl` from now on.
    pub fn attach_run_dir(&self, dir: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        let f = std::fs::OpenOptions::new().create(true).append(true).open(dir.join("log.jsonl"))?;
        *self.0.lock().expect("log poisoned") = Some(f);
        Ok(())
    }
}

pub struct RunLogWriter(Arc<Mutex<Option<File>>>);

impl std::io::Write for RunLogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self.0.lock().expect("log poisoned").as_mut() {
            Some(f) => f.write(buf),
            None => Ok(buf.len()),
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        match self.0.lock().expect("log poisoned").as_mut() {
            Some(f) => f.flush(),
            None => Ok(()),
        }
    }
}

impl<'a> MakeWriter<'a> for RunLog {
    type Writer = RunLogWriter;
    fn make_writer(&'a self) -> Self::Writer {
        RunLogWriter(self.0.clone())
    }
}

/// The target of the error a command ends with: main prints it to stderr itself, so the stderr layer
/// leaves it out and only the run folder's JSON log records it.
pub const EXIT_TARGET: &str = "ogd_exit";

/// An error and its causes in one line, "a: b: c", a cause left out where the message before it
/// already ends with it (errors that print their source in their own message).
pub fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.ends_with(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// Install the subscriber. `verbose` counts `-v`; `OGD_LOG` (an EnvFilter) overrides both.
pub fn init(verbose: u8, quiet: bool) -> RunLog {
    let level = match (quiet, verbose) {
        (true, _) => "warn",
        (false, 0) => "info",
        (false, 1) => "debug",
        _ => "trace",
    };
    let filter = || EnvFilter::try_from_env("OGD_LOG").unwrap_or_else(|_| EnvFilter::new(level));
    let run_log = RunLog::default();
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_filter(filter().add_directive(format!("{EXIT_TARGET}=off").parse().expect("a valid directive")));
    let json = tracing_subscriber::fmt::layer()
        .json()
        .with_span_list(true)
        .with_current_span(false)
        .with_writer(run_log.clone())
        .with_filter(filter());
    tracing_subscriber::registry().with(stderr).with(json).init();
    run_log
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_error_chain_names_each_cause_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file or directory (os error 2)");
        let e = anyhow::Error::new(crate::config::ConfigError::Read { path: "missing.toml".into(), source: io }).context("reading the job config");
        assert_eq!(error_chain(&e), "reading the job config: cannot read config file missing.toml: No such file or directory (os error 2)");
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_chain(&plain), "outer: inner");
    }
}
