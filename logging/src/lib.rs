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

/// The current UTC time as `YYYYMMDD-HHMMSS`, for run directories (`target/runs/<stamp>`,
/// `target/eval/<stamp>`): sortable, no characters a shell or file system minds.
pub fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    stamp_of(secs)
}

/// `utc_stamp` for `secs` since the Unix epoch (civil date by Howard Hinnant's algorithm).
pub fn stamp_of(secs: u64) -> String {
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    #[test]
    fn stamps_are_civil_utc_dates() {
        assert_eq!(super::stamp_of(0), "19700101-000000");
        // 2026-12-12 14:28:56 UTC
        assert_eq!(super::stamp_of(1_797_085_736), "20261212-142856");
        // 2024-02-29 23:59:59 UTC (leap day)
        assert_eq!(super::stamp_of(1_709_251_199), "20240229-235959");
    }

    #[test]
    fn a_second_init_is_harmless() {
        super::init("info", false);
        super::init("debug", true);
        tracing_subscriber::fmt::try_init().expect_err("the first subscriber stays installed");
    }
}
