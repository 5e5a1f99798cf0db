//! The one way every dualdrive process sets up its log, so they all behave alike: lines go to
//! stderr (stdout stays free for data such as JSON key logs), `RUST_LOG` is honoured with a
//! per-process default, and colour is used only on a terminal (the supervisor writes each
//! process's log to a file, where escape codes would be noise).

use std::io::IsTerminal;

use tracing_subscriber::EnvFilter;

/// Installs the process's subscriber. `default_filter` applies when `RUST_LOG` is unset or
/// invalid (e.g. `"info"`); `json` switches to JSON lines. A second call (tests) keeps the first
/// subscriber.
pub fn init(default_filter: &str, json: bool) {
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_filter));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_second_init_is_harmless() {
        super::init("info", false);
        super::init("debug", true);
        tracing_subscriber::fmt::try_init().expect_err("the first subscriber stays installed");
    }
}
