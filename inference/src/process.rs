//! Process plumbing both model processes share: logging set-up and SIGINT/SIGTERM handling.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The flags both model processes share: summaries, wake-ups, `--bench` and the log format
/// (`#[command(flatten)]` into each process's arguments).
#[derive(Debug, clap::Args)]
pub struct LoopArgs {
    /// Seconds between rate/latency summaries in the log (0 = never).
    #[arg(long, default_value_t = 5.0)]
    pub summary_secs: f64,

    /// Milliseconds between wake-ups without frames, to notice shutdown and log summaries
    /// (1 to 10000).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub tick_ms: u64,

    /// Load the model, run it N times on a mid-gray frame, print the latency p50/p99 and exit
    /// (no iceoryx2).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub bench: Option<u64>,

    /// Log JSON lines instead of text.
    #[arg(long)]
    pub log_json: bool,
}

/// `--plan`: how tract optimises the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Plan {
    /// Plain with our kernels where the CPU has AVX-512, auto elsewhere.
    // = crate::Optimisation::for_this_cpu
    ByCpu,
    /// tract's default optimisation.
    Plain,
    /// Channels-last convolutions, checked against plain at start.
    Nhwc,
    /// Build plain and nhwc (and, with AVX2 but no AVX-512, plain with our kernels and with our
    /// depthwise kernels only), check they agree, keep the fastest in a short race at start.
    Auto,
}

impl From<Plan> for crate::Optimisation {
    fn from(plan: Plan) -> Self {
        match plan {
            Plan::ByCpu => crate::Optimisation::for_this_cpu(),
            Plan::Plain => crate::Optimisation::Plain,
            Plan::Nhwc => crate::Optimisation::ConvNhwc,
            Plan::Auto => crate::Optimisation::Auto,
        }
    }
}

/// Logs to stderr; `RUST_LOG` is honoured (default `info`), `json` switches to JSON lines.
/// iceoryx2's own log follows `IOX2_LOG_LEVEL` (default `error`: it otherwise warns at every
/// start that no config file exists).
pub fn init_tracing(json: bool) {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    logging::init("info", json);
}

/// Why the shutdown handler could not be installed.
#[derive(Debug, thiserror::Error)]
#[error("cannot install the SIGINT/SIGTERM handler: {0}")]
pub struct SignalError(#[from] ctrlc::Error);

/// A flag that turns false on SIGINT or SIGTERM (or SIGHUP).
pub fn shutdown_flag() -> Result<Arc<AtomicBool>, SignalError> {
    let running = Arc::new(AtomicBool::new(true));
    let flag = running.clone();
    ctrlc::set_handler(move || flag.store(false, Ordering::SeqCst))?;
    Ok(running)
}

/// The model path to open. A path the user gave is used as given (relative to the current
/// directory). When it is the built-in default and does not exist here, the same relative path
/// under the repository the binary was built in (`target/<profile>/../..`) is tried, so the
/// defaults also work when a binary is started from elsewhere.
pub fn resolve_model_path(path: &std::path::Path, default: &str) -> std::path::PathBuf {
    if path.exists() || path != std::path::Path::new(default) {
        return path.to_path_buf();
    }
    let beside_repo = std::env::current_exe().ok().and_then(|exe| {
        let repo = exe.parent()?.parent()?.parent()?;
        Some(repo.join(default))
    });
    match beside_repo {
        Some(candidate) if candidate.exists() => {
            tracing::info!(model = %candidate.display(), "default model found next to the binary's repository");
            candidate
        }
        _ => path.to_path_buf(),
    }
}

/// The `main` both model processes share: sets up logging, runs `run` and reports an error as
/// `<name>: error: <error with its causes>` on stderr with a failure exit status.
pub fn main<E: std::fmt::Display>(
    name: &str,
    log_json: bool,
    run: impl FnOnce() -> Result<(), E>,
) -> std::process::ExitCode {
    init_tracing(log_json);
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// `--bench N`: runs [`bench`] and prints the latency line on stdout.
pub fn print_bench(
    model: &mut crate::Model,
    prep: &mut crate::Preprocessor,
    runs: usize,
) -> Result<(), crate::RunError> {
    let summary = bench(model, prep, runs)?;
    println!(
        "{} ({}): {} runs after warm-up, p50 {} us, p99 {} us, mean {:.0} us, max {} us",
        model.name(),
        model.plan_kind(),
        summary.count,
        summary.p50,
        summary.p99,
        summary.mean,
        summary.max
    );
    Ok(())
}

/// Runs the model `runs` times (after 10% warm-up runs, at least 3) on a mid-gray frame and
/// returns the per-run latency of the model alone.
pub fn bench(
    model: &mut crate::Model,
    prep: &mut crate::Preprocessor,
    runs: usize,
) -> Result<crate::Summary, crate::RunError> {
    let spec = prep.spec().clone();
    let pixels = vec![128u8; spec.width * spec.height];
    let image = crate::ImageView {
        format: schemas::PixelFormat::Gray8,
        width: spec.width,
        height: spec.height,
        pixels: &pixels,
    };
    model
        .fill_input(|input| prep.prepare(&image, input))?
        .map_err(|e| crate::RunError::Tract {
            model: model_name_for(model),
            detail: e.to_string(),
        })?;
    for _ in 0..(runs / 10).max(3) {
        model.run()?;
    }
    let mut window = crate::LatencyWindow::new(runs.max(1));
    for _ in 0..runs {
        let started = std::time::Instant::now();
        model.run()?;
        window.record(crate::elapsed_us(started));
    }
    Ok(window.take())
}

fn model_name_for(model: &crate::Model) -> String {
    model.path().display().to_string()
}

/// Rate limit for repeated warnings: true for the first 5 occurrences, then every 100th, so a
/// stream of bad frames cannot flood the log.
pub fn worth_logging(occurrence: u64) -> bool {
    occurrence <= 5 || occurrence.rem_euclid(100) == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Optimisation;

    #[test]
    fn the_default_plan_is_plain_only_where_our_avx512_kernels_run() {
        let by_cpu = Optimisation::from(Plan::ByCpu);
        if crate::kernels::always_substituted() {
            assert_eq!(by_cpu, Optimisation::Plain);
        } else {
            assert_eq!(by_cpu, Optimisation::Auto);
        }
        assert_eq!(Optimisation::from(Plan::Plain), Optimisation::Plain);
        assert_eq!(Optimisation::from(Plan::Nhwc), Optimisation::ConvNhwc);
        assert_eq!(Optimisation::from(Plan::Auto), Optimisation::Auto);
    }

    #[test]
    fn plan_names_on_the_command_line() {
        use clap::ValueEnum;
        let names: Vec<String> = Plan::value_variants()
            .iter()
            .filter_map(|p| p.to_possible_value().map(|v| v.get_name().to_string()))
            .collect();
        assert_eq!(names, ["by-cpu", "plain", "nhwc", "auto"]);
    }
}
