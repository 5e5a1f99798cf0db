//! ipc-bench: dualdrive's IPC and latency benchmark (a program, not a timed test).
//!
//! In one run it measures
//! 1. per-hop latency (publisher "send" → subscriber has the frame), p50/p99, for 160x120 gray and
//!    640x480 RGB frames, over iceoryx2 (the real frame topic and `schemas::Inbox`, zero-copy) and
//!    over a Unix-domain socket carrying a copy of the same bytes; two processes each; for each
//!    receiver strategy: woken (sleep until notified), spin-then-block (`Inbox::wait_expected`,
//!    the default of dualdrive's processes; budget `--spin-us`), and with `--with-polling` a
//!    receiver that never sleeps; with `--with-pinning` also with sender and receiver pinned to
//!    CPUs 0 and 1; the receiver's CPU % and how many frames it caught while spinning;
//! 2. end-to-end latency frame capture → the actuator's key decision, p50/p99, at 30 fps with
//!    both models running (frame-server synthetic → steer-proc + brake-proc → actuator --output
//!    sim), measured from outside by subscribing to the frames and the key state;
//! 3. CPU % and peak RSS of every process (from /proc).
//!
//! Everything runs in a private iceoryx2 namespace, so a running dualdrive is not disturbed.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::{Parser, ValueEnum};
use schemas::{ActuatorMode, PixelFormat};
use serde_json::json;
use system_tests::{bin, Scratch};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    IoxSub,
    UdsSub,
}

/// Measures dualdrive's IPC: iceoryx2 vs a Unix-socket copy per hop, frame → key latency with
/// both models, CPU and memory per process. Prints a table and writes it as Markdown.
///
/// Each hop is measured with the receiver sleeping until woken and with spin-then-block (sleep
/// until just before the expected frame, poll across its arrival for --spin-us, then sleep):
/// the latter is what steer-proc, brake-proc and the actuator do by default
/// (DUALDRIVE_SPIN_US). --with-polling and --with-pinning add rows; --json writes the numbers
/// for `bench`.
#[derive(Debug, Parser)]
#[command(version, about, long_about)]
struct Cli {
    /// Frames measured per hop configuration.
    #[arg(long, default_value_t = 600)]
    samples: usize,
    /// Publishing rate of the hop measurements (Hz).
    #[arg(long, default_value_t = 100.0)]
    rate_hz: f64,
    /// Seconds of the end-to-end measurement at 30 fps (after the models are warm).
    #[arg(long, default_value_t = 20.0)]
    e2e_seconds: f64,
    /// Skip the end-to-end part (no models needed).
    #[arg(long)]
    skip_e2e: bool,
    /// Models for the end-to-end part.
    #[arg(long, default_value = "models/pilotnet_modified.onnx")]
    steer_model: PathBuf,
    #[arg(long, default_value = "models/detector.onnx")]
    brake_model: PathBuf,
    /// Markdown report.
    #[arg(long, default_value = "target/bench/ipc-bench.md")]
    out: PathBuf,
    /// Internal: run as the subscriber child of a hop measurement.
    #[arg(long, value_enum, hide = true)]
    role: Option<Role>,
    #[arg(long, hide = true, default_value_t = 160)]
    width: u32,
    #[arg(long, hide = true, default_value_t = 120)]
    height: u32,
    #[arg(long, hide = true, default_value_t = 1)]
    bpp: usize,
    #[arg(long, hide = true)]
    socket: Option<PathBuf>,
    /// Internal: how the subscriber child waits.
    #[arg(long, value_enum, hide = true, default_value_t = Recv::Woken)]
    recv: Recv,
    /// Internal: the CPU the child pins itself to.
    #[arg(long, hide = true)]
    cpu: Option<usize>,
    /// Spin budget of the spin-then-block receivers, µs (the receiver sleeps until half of it
    /// before the expected frame, polls across the arrival for at most this long, then sleeps).
    /// dualdrive's processes read the same setting from DUALDRIVE_SPIN_US.
    #[arg(long, default_value_t = schemas::DEFAULT_SPIN.as_micros() as u64)]
    spin_us: u64,
    /// Also measure with polling receivers (transport cost without the wake-up). They keep a
    /// core busy, so on a loaded 2-core machine the scheduler, not the transport, decides them.
    #[arg(long)]
    with_polling: bool,
    /// Also measure every hop with the publisher pinned to CPU 0 and the receiver to CPU 1
    /// (sched_setaffinity), next to the unpinned rows.
    #[arg(long)]
    with_pinning: bool,
    /// Also write the results as JSON (for the Table III bench).
    #[arg(long)]
    json: Option<PathBuf>,
}

/// How a hop's receiver waits for the next frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Recv {
    /// Sleeps until woken (iceoryx2 listener, blocking socket read), as before spin-then-block.
    Woken,
    /// Spin-then-block around the expected arrival (what dualdrive's processes do by default).
    SpinBlock,
    /// Polls without ever sleeping (a core busy; only with --with-polling).
    Polling,
}

impl Recv {
    fn label(self) -> &'static str {
        match self {
            Recv::Woken => "woken",
            Recv::SpinBlock => "spin-then-block",
            Recv::Polling => "polling",
        }
    }
    fn arg(self) -> &'static str {
        match self {
            Recv::Woken => "woken",
            Recv::SpinBlock => "spin-block",
            Recv::Polling => "polling",
        }
    }
}

/// Pins the calling thread to `cpu` (best effort; false when refused).
fn pin_to(cpu: usize) -> bool {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes inside it, and
    // sched_setaffinity only reads it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    }
}

/// Pins the publisher (this process) for one hop row and undoes it on drop.
struct PinGuard(bool);

impl PinGuard {
    fn new(pin: bool) -> Self {
        if pin {
            pin_to(0);
        }
        Self(pin)
    }
}

impl Drop for PinGuard {
    fn drop(&mut self) {
        if self.0 {
            // SAFETY: as in pin_to; every CPU the machine has.
            unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                let n = std::thread::available_parallelism().map_or(1, |n| n.get());
                for cpu in 0..n {
                    libc::CPU_SET(cpu, &mut set);
                }
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
            }
        }
    }
}

/// Frames sent before the measured ones (connection set-up, page faults, caches).
const WARMUP: usize = 30;

fn percentile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

#[derive(Debug, Clone)]
struct Stats {
    n: usize,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
    /// The receiver's CPU use over the measurement, % of one core (hops only).
    cpu_pct: f64,
    /// Spin-then-block receivers: % of frames that arrived while spinning.
    caught_pct: f64,
}

fn stats(mut ns: Vec<u64>) -> Stats {
    ns.sort_unstable();
    Stats {
        n: ns.len(),
        p50_us: percentile(&ns, 0.5) as f64 / 1e3,
        p99_us: percentile(&ns, 0.99) as f64 / 1e3,
        max_us: ns.last().copied().unwrap_or(0) as f64 / 1e3,
        cpu_pct: f64::NAN,
        caught_pct: f64::NAN,
    }
}

/// The child's CPU ticks since it started measuring, and the wall time, as % of one core.
struct CpuMeter {
    ticks: u64,
    at: Instant,
}

impl CpuMeter {
    fn start() -> Self {
        Self {
            ticks: self_usage().map_or(0, |(t, _)| t),
            at: Instant::now(),
        }
    }
    fn pct(&self) -> f64 {
        let ticks = self_usage()
            .map_or(0, |(t, _)| t)
            .saturating_sub(self.ticks);
        // SAFETY: sysconf only reads a system constant.
        let tck = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
        ticks as f64 / tck / self.at.elapsed().as_secs_f64().max(1e-9) * 100.0
    }
}

/// The hop's send time, stamped into the first 8 pixel bytes as the last write before send.
fn stamp(pixels: &mut [u8]) {
    pixels[..8].copy_from_slice(&schemas::monotonic_ns().to_le_bytes());
}

fn stamped(pixels: &[u8]) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&pixels[..8]);
    u64::from_le_bytes(b)
}

/// Child: receives `samples` frames on the real frame topic (schemas::frames, the same Inbox the
/// model processes use), prints the latencies (ns) and its CPU % as one JSON line.
fn iox_sub(cli: &Cli) -> Result<()> {
    if let Some(cpu) = cli.cpu {
        pin_to(cpu);
    }
    let node = schemas::create_node("bench-sub")?;
    let inbox = schemas::frames(&node)?.subscriber()?;
    let spin = Duration::from_micros(cli.spin_us).min(schemas::MAX_SPIN);
    if cli.recv == Recv::SpinBlock {
        schemas::set_timer_slack(Duration::from_micros(5));
    }
    let waitset = iceoryx2::prelude::WaitSetBuilder::new()
        .signal_handling_mode(iceoryx2::prelude::SignalHandlingMode::Disabled)
        .create::<schemas::Ipc>()
        .map_err(|e| anyhow!("iceoryx2 WaitSet: {e:?}"))?;
    let _guard = waitset
        .attach_notification(inbox.listener())
        .map_err(|e| anyhow!("iceoryx2 WaitSet: {e:?}"))?;
    println!("ready");
    std::io::stdout().flush()?;
    let mut lat = Vec::with_capacity(cli.samples + WARMUP);
    let mut sink = 0u64;
    let mut predictor = schemas::ArrivalPredictor::new();
    let mut meter = CpuMeter::start();
    let end = Instant::now() + Duration::from_secs(120);
    let timeout = Duration::from_millis(100);
    let mut last_frame = Instant::now();
    while lat.len() < cli.samples + WARMUP && Instant::now() < end {
        if !lat.is_empty() && last_frame.elapsed() > Duration::from_secs(2) {
            // The publisher is done; frames lost to a full buffer are not coming.
            break;
        }
        match cli.recv {
            Recv::Woken => {
                inbox.wait_spin_then_block(Duration::ZERO, timeout)?;
            }
            Recv::SpinBlock => {
                inbox.wait_expected(&waitset, &mut predictor, spin, timeout)?;
            }
            Recv::Polling => {
                while !inbox.has_pending()? && Instant::now() < end {
                    std::hint::spin_loop();
                }
            }
        }
        inbox.clear_wakeups();
        while let Some(sample) = inbox.receive()? {
            let now = schemas::monotonic_ns();
            last_frame = Instant::now();
            let (_, pixels) = sample.image().map_err(|e| anyhow!("{e}"))?;
            lat.push(now.saturating_sub(stamped(pixels)));
            sink = sink.wrapping_add(pixels[8] as u64 + pixels[pixels.len() - 1] as u64);
            if lat.len() == WARMUP {
                meter = CpuMeter::start();
            }
        }
    }
    let cpu = meter.pct();
    let (caught, woken) = predictor.counts();
    let measured = lat.split_off(WARMUP.min(lat.len()));
    println!(
        "{}",
        json!({"lat_ns": measured, "sink": sink, "cpu_pct": cpu, "caught": caught, "woken": woken})
    );
    Ok(())
}

/// Sleeps until `fd` is readable or `timeout` passes (ppoll: µs resolution).
fn wait_readable(fd: i32, timeout: Duration) -> bool {
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: one valid pollfd and a timespec that outlive the call; no signal mask.
    unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) > 0 }
}

/// Child: reads `samples` messages (16-byte header + pixels) from the socket.
fn uds_sub(cli: &Cli) -> Result<()> {
    if let Some(cpu) = cli.cpu {
        pin_to(cpu);
    }
    let path = cli
        .socket
        .as_ref()
        .ok_or_else(|| anyhow!("--socket missing"))?;
    let mut stream =
        UnixStream::connect(path).with_context(|| format!("connect {}", path.display()))?;
    let spin = Duration::from_micros(cli.spin_us).min(schemas::MAX_SPIN);
    if cli.recv == Recv::SpinBlock {
        schemas::set_timer_slack(Duration::from_micros(5));
    }
    println!("ready");
    std::io::stdout().flush()?;
    let len = cli.width as usize * cli.height as usize * cli.bpp;
    let mut buf = vec![0u8; 16 + len];
    let mut lat = Vec::with_capacity(cli.samples + WARMUP);
    let mut sink = 0u64;
    let mut predictor = schemas::ArrivalPredictor::new();
    let mut meter = CpuMeter::start();
    use std::os::fd::AsRawFd;
    let fd = stream.as_raw_fd();
    stream.set_nonblocking(true)?;
    while lat.len() < cli.samples + WARMUP {
        // Spin-then-block as Inbox::wait_expected does it: sleep (woken early by data) until
        // the window, poll across it, then sleep until data comes.
        let mut caught = false;
        let window = match cli.recv {
            Recv::Woken => None,
            Recv::Polling => Some(Instant::now() + Duration::from_secs(3600)),
            Recv::SpinBlock => predictor.spin_start(spin).map(|start| {
                let now = Instant::now();
                if start > now {
                    wait_readable(fd, start - now);
                }
                start + spin
            }),
        };
        let mut got = 0;
        while got < buf.len() {
            match stream.read(&mut buf[got..]) {
                Ok(0) => bail!("socket closed"),
                Ok(n) => {
                    if got == 0 && window.is_some_and(|until| Instant::now() < until) {
                        caught = true;
                    }
                    got += n;
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if got == 0 && window.is_none_or(|until| Instant::now() >= until) {
                        // Nothing started and no window (left): sleep until readable.
                        wait_readable(fd, Duration::from_secs(10));
                    } else if window.is_some() {
                        std::hint::spin_loop();
                    } else {
                        // Woken mode, mid-message: sleep until the rest is readable.
                        wait_readable(fd, Duration::from_secs(10));
                    }
                }
                Err(e) => return Err(e.into()),
            }
        }
        let now = schemas::monotonic_ns();
        if cli.recv == Recv::SpinBlock {
            if caught {
                predictor.observe(Instant::now());
            } else {
                predictor.observe_woken(Instant::now(), spin);
            }
        }
        let sent = u64::from_le_bytes(buf[8..16].try_into()?);
        lat.push(now.saturating_sub(sent));
        sink = sink.wrapping_add(buf[16] as u64 + buf[16 + len - 1] as u64);
        if lat.len() == WARMUP {
            meter = CpuMeter::start();
        }
    }
    let cpu = meter.pct();
    let measured = lat.split_off(WARMUP);
    println!(
        "{}",
        json!({"lat_ns": measured, "sink": sink, "cpu_pct": cpu, "caught": predictor.counts().0, "woken": predictor.counts().1})
    );
    Ok(())
}

fn spawn_child(
    scratch: &Scratch,
    args: &[String],
) -> Result<(Child, BufReader<std::process::ChildStdout>)> {
    let mut child = Command::new(std::env::current_exe()?)
        .args(args)
        .current_dir(&scratch.dir)
        .env("IOX2_LOG_LEVEL", "Error")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .context("spawn the subscriber child")?;
    let mut out = BufReader::new(
        child
            .stdout
            .take()
            .ok_or_else(|| anyhow!("no child stdout"))?,
    );
    let mut line = String::new();
    out.read_line(&mut line)?;
    if line.trim() != "ready" {
        bail!("subscriber child did not start: {line:?}");
    }
    Ok((child, out))
}

fn child_result(mut child: Child, mut out: BufReader<std::process::ChildStdout>) -> Result<Stats> {
    let mut line = String::new();
    out.read_line(&mut line)?;
    child.wait()?;
    let v: serde_json::Value = serde_json::from_str(&line).context("child result")?;
    let lat = v["lat_ns"]
        .as_array()
        .ok_or_else(|| anyhow!("no latencies"))?
        .iter()
        .filter_map(|x| x.as_u64())
        .collect();
    let mut st = stats(lat);
    st.cpu_pct = v["cpu_pct"].as_f64().unwrap_or(f64::NAN);
    if let (Some(c), Some(w)) = (v["caught"].as_u64(), v["woken"].as_u64()) {
        if c + w > 0 {
            st.caught_pct = c as f64 * 100.0 / (c + w) as f64;
        }
    }
    Ok(st)
}

/// One hop configuration.
#[derive(Debug, Clone, Copy)]
struct Hop {
    w: u32,
    h: u32,
    format: PixelFormat,
    recv: Recv,
    pinned: bool,
}

fn child_args(cli: &Cli, role: &str, hop: &Hop) -> Vec<String> {
    let mut args = vec![
        "--role".into(),
        role.into(),
        "--width".into(),
        hop.w.to_string(),
        "--height".into(),
        hop.h.to_string(),
        "--bpp".into(),
        hop.format.bytes_per_pixel().to_string(),
        "--samples".into(),
        cli.samples.to_string(),
        "--recv".into(),
        hop.recv.arg().into(),
        "--spin-us".into(),
        cli.spin_us.to_string(),
    ];
    if hop.pinned {
        args.extend(["--cpu".into(), "1".into()]);
    }
    args
}

fn hop_iox(cli: &Cli, scratch: &Scratch, hop: &Hop) -> Result<Stats> {
    let node = schemas::create_node("bench-pub")?;
    let outbox = schemas::frames(&node)?.publisher()?;
    let (child, out) = spawn_child(scratch, &child_args(cli, "iox-sub", hop))?;
    let _pin = PinGuard::new(hop.pinned);
    let period = Duration::from_secs_f64(1.0 / cli.rate_hz);
    let mut next = Instant::now();
    // A few more than the child needs, in case the first ones raced its subscription.
    for seq in 0..(cli.samples + WARMUP + 50) as u64 {
        next += period;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        let header = schemas::FrameHeader {
            source_kind: schemas::SourceKind::Synthetic,
            source_id: 0,
            format: hop.format,
            width: hop.w,
            height: hop.h,
            seq,
            capture_ns: 0,
            world_ns: 0,
            ego_speed_mps: f32::NAN,
            ego_yaw_rate_rps: f32::NAN,
            camera: schemas::CameraIntrinsics::UNKNOWN,
        };
        // Loan, fill in place, then stamp: the hop starts when the frame is ready.
        outbox.publish(&header, |px| {
            px.fill(seq as u8);
            stamp(px);
        })?;
    }
    child_result(child, out)
}

fn hop_uds(cli: &Cli, scratch: &Scratch, hop: &Hop) -> Result<Stats> {
    let bpp = hop.format.bytes_per_pixel();
    let path = scratch.path(&format!("bench-{}x{}.sock", hop.w, hop.h));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path).with_context(|| format!("bind {}", path.display()))?;
    let mut args = child_args(cli, "uds-sub", hop);
    args.extend(["--socket".into(), path.display().to_string()]);
    let mut child = Command::new(std::env::current_exe()?)
        .args(&args)
        .current_dir(&scratch.dir)
        .stdout(Stdio::piped())
        .spawn()
        .context("spawn the socket child")?;
    let (mut stream, _) = listener.accept()?;
    let mut out = BufReader::new(
        child
            .stdout
            .take()
            .ok_or_else(|| anyhow!("no child stdout"))?,
    );
    let mut line = String::new();
    out.read_line(&mut line)?;
    let _pin = PinGuard::new(hop.pinned);
    let len = hop.w as usize * hop.h as usize * bpp;
    let mut buf = vec![0u8; 16 + len];
    let period = Duration::from_secs_f64(1.0 / cli.rate_hz);
    let mut next = Instant::now();
    for seq in 0..(cli.samples + WARMUP) as u64 {
        next += period;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        buf[16..].fill(seq as u8);
        buf[..8].copy_from_slice(&seq.to_le_bytes());
        buf[8..16].copy_from_slice(&schemas::monotonic_ns().to_le_bytes());
        stream.write_all(&buf)?;
    }
    let _ = std::fs::remove_file(&path);
    child_result(child, out)
}

/// utime + stime of a process in clock ticks, and its peak RSS in kB.
fn proc_usage(pid: u32) -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let hwm = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some((ticks, hwm))
}

fn self_usage() -> Option<(u64, u64)> {
    proc_usage(std::process::id())
}

fn resolve(path: &Path) -> PathBuf {
    if path.exists() {
        return path.to_path_buf();
    }
    system_tests::workspace().join(path)
}

struct ProcRow {
    name: String,
    cpu_pct: f64,
    peak_rss_mb: f64,
}

struct E2e {
    stats: Stats,
    steer: Stats,
    brake: Stats,
    inf_steer: Stats,
    inf_brake: Stats,
    actuator: serde_json::Value,
    rows: Vec<ProcRow>,
    seconds: f64,
    frames: usize,
}

fn e2e(cli: &Cli, scratch: &Scratch) -> Result<E2e> {
    let steer = resolve(&cli.steer_model);
    let brake = resolve(&cli.brake_model);
    for m in [&steer, &brake] {
        if !m.exists() {
            bail!(
                "model {} not found (pass --steer-model/--brake-model, or --skip-e2e)",
                m.display()
            );
        }
    }
    let node = schemas::create_node("bench-observer")?;
    let frames_in = schemas::frames(&node)?.subscriber()?;
    let keys_in = schemas::key_state(&node)?.subscriber()?;
    let state_in = schemas::actuator_state(&node)?.subscriber()?;
    let steer_in = schemas::steering(&node)?.subscriber()?;
    let brake_in = schemas::braking(&node)?.subscriber()?;
    let summary = scratch.path("actuator-summary.json");
    let spawn = |name: &str, args: Vec<String>| -> Result<Child> {
        let log = std::fs::File::create(scratch.path(&format!("{name}.log")))?;
        Command::new(bin(name))
            .args(args)
            .current_dir(&scratch.dir)
            .env("IOX2_LOG_LEVEL", "Error")
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("start {name}"))
    };
    let mut procs: Vec<(String, Child)> = vec![
        (
            "actuator".into(),
            spawn(
                "actuator",
                vec![
                    "--output".into(),
                    "sim".into(),
                    "--summary".into(),
                    summary.display().to_string(),
                ],
            )?,
        ),
        (
            "steer-proc".into(),
            spawn(
                "steer-proc",
                vec!["--model".into(), steer.display().to_string()],
            )?,
        ),
        (
            "brake-proc".into(),
            spawn(
                "brake-proc",
                vec!["--model".into(), brake.display().to_string()],
            )?,
        ),
        (
            "frame-server".into(),
            spawn(
                "frame-server",
                vec![
                    "--source".into(),
                    "synthetic".into(),
                    "--fps".into(),
                    "30".into(),
                ],
            )?,
        ),
    ];
    let result = (|| -> Result<E2e> {
        // Warm-up: until the actuator is normal (models loaded), plus a second.
        let warm_end = Instant::now() + Duration::from_secs(180);
        let mut normal_since: Option<Instant> = None;
        loop {
            while let Some(s) = state_in.receive()? {
                if s.mode == ActuatorMode::Normal {
                    normal_since.get_or_insert_with(Instant::now);
                }
            }
            let _ = frames_in.latest()?;
            let _ = keys_in.latest()?;
            if normal_since.is_some_and(|t| t.elapsed() > Duration::from_secs(1)) {
                break;
            }
            if Instant::now() > warm_end {
                bail!(
                    "the pipeline never reached normal (see the logs in {})",
                    scratch.dir.display()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let usage0: Vec<Option<(u64, u64)>> =
            procs.iter().map(|(_, c)| proc_usage(c.id())).collect();
        let self0 = self_usage();
        let t0 = Instant::now();
        let mut capture: std::collections::HashMap<u64, u64> = std::collections::HashMap::new();
        let mut answered: std::collections::HashSet<u64> = std::collections::HashSet::new();
        let mut lat = Vec::new();
        let (mut lat_steer, mut lat_brake) = (Vec::new(), Vec::new());
        let (mut seen_steer, mut seen_brake) = (u64::MAX, u64::MAX);
        let (mut inf_steer, mut inf_brake) = (Vec::new(), Vec::new());
        let _ = steer_in.drain();
        let _ = brake_in.drain();
        let mut frames = 0usize;
        while t0.elapsed().as_secs_f64() < cli.e2e_seconds {
            let _ = frames_in
                .listener()
                .timed_wait(|_| {}, Duration::from_millis(5));
            while let Some(f) = frames_in.receive()? {
                capture.insert(f.seq, f.capture_ns);
                frames += 1;
            }
            while let Some(k) = keys_in.receive()? {
                if let Some(c) = capture.get(&k.frame_seq) {
                    if answered.insert(k.frame_seq) {
                        lat.push(k.time_ns.saturating_sub(*c));
                    }
                }
            }
            while let Some(c) = steer_in.receive()? {
                inf_steer.push(c.inference_us as u64 * 1000);
            }
            while let Some(c) = brake_in.receive()? {
                inf_brake.push(c.inference_us as u64 * 1000);
            }
            while let Some(st) = state_in.receive()? {
                if st.last_steer_seq != seen_steer {
                    seen_steer = st.last_steer_seq;
                    if let Some(c) = capture.get(&st.last_steer_seq) {
                        lat_steer.push(st.time_ns.saturating_sub(*c));
                    }
                }
                if st.last_brake_seq != seen_brake {
                    seen_brake = st.last_brake_seq;
                    if let Some(c) = capture.get(&st.last_brake_seq) {
                        lat_brake.push(st.time_ns.saturating_sub(*c));
                    }
                }
            }
        }
        let seconds = t0.elapsed().as_secs_f64();
        let tck = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
        let mut rows = Vec::new();
        for (i, (name, c)) in procs.iter().enumerate() {
            let (Some((t0, _)), Some((t1, hwm))) = (usage0[i], proc_usage(c.id())) else {
                bail!(
                    "{name} is not running any more (see {}/{name}.log)",
                    scratch.dir.display()
                );
            };
            rows.push(ProcRow {
                name: name.clone(),
                cpu_pct: (t1 - t0) as f64 / tck / seconds * 100.0,
                peak_rss_mb: hwm as f64 / 1024.0,
            });
        }
        if let (Some((a, _)), Some((b, hwm))) = (self0, self_usage()) {
            rows.push(ProcRow {
                name: "ipc-bench (observer)".into(),
                cpu_pct: (b - a) as f64 / tck / seconds * 100.0,
                peak_rss_mb: hwm as f64 / 1024.0,
            });
        }
        Ok(E2e {
            stats: stats(lat),
            steer: stats(lat_steer),
            brake: stats(lat_brake),
            inf_steer: stats(inf_steer),
            inf_brake: stats(inf_brake),
            actuator: json!(null),
            rows,
            seconds,
            frames,
        })
    })();
    for (_, c) in procs.iter() {
        unsafe {
            libc::kill(c.id() as i32, libc::SIGTERM);
        }
    }
    for (_, c) in procs.iter_mut() {
        let _ = c.wait();
    }
    let mut r = result?;
    r.actuator = std::fs::read_to_string(&summary)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(json!(null));
    Ok(r)
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.role {
        Some(Role::IoxSub) => return iox_sub(&cli),
        Some(Role::UdsSub) => return uds_sub(&cli),
        None => {}
    }
    if !(cli.rate_hz > 0.0 && cli.rate_hz <= 10_000.0) || cli.samples == 0 {
        bail!("--rate-hz must be in (0, 10000] and --samples at least 1");
    }
    let scratch = Scratch::new("ipc-bench");
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let mut md = String::new();
    md.push_str("# dualdrive IPC benchmark\n\n");
    md.push_str(&format!(
        "Machine: {} CPUs, load average at start {}. Hop: {} frames at {} Hz per row, two processes, \
         publisher \"frame ready\" → subscriber has it (iceoryx2: loan, fill in place, send + notify, \
         subscriber woken by its listener; socket: the same bytes written to a Unix stream socket and \
         read into a buffer).\n\n",
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        load.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
        cli.samples,
        cli.rate_hz
    ));
    md.push_str(&format!(
        "Receiver modes: *woken* = the receiver sleeps until woken (iceoryx2 listener, blocking socket read), \
         as dualdrive's processes ran before; *spin-then-block* = the receiver sleeps until {half} µs before \
         the frame it expects (the stream's period, learnt from the arrivals), polls across the arrival for \
         at most {spin} µs, then sleeps until woken (`Inbox::wait_expected`; the socket receiver gets the same \
         treatment with non-blocking reads): what dualdrive's processes do by default (`DUALDRIVE_SPIN_US`); \
         *polling* (only with --with-polling) = the receiver never sleeps. *pinned* rows: publisher on CPU 0, \
         receiver on CPU 1. rx CPU = the receiver's CPU use over the measurement, % of one core. On a loaded \
         2-core machine the p99 tails are the scheduler's.\n\n",
        half = cli.spin_us / 2,
        spin = cli.spin_us
    ));
    let header = "| frame | transport | receiver | pinned | n | p50 µs | p99 µs | max µs | rx CPU % | caught spinning % |";
    md.push_str(&format!(
        "## Per-hop latency\n\n{header}\n|---|---|---|---|---|---|---|---|---|---|\n"
    ));
    println!("{header}");
    let mut recvs = vec![Recv::Woken, Recv::SpinBlock];
    if cli.with_polling {
        recvs.push(Recv::Polling);
    }
    let pins: &[bool] = if cli.with_pinning {
        &[false, true]
    } else {
        &[false]
    };
    let mut hops_json = Vec::new();
    let mut results: Vec<(Hop, Stats, Stats)> = Vec::new();
    for &pinned in pins {
        for &recv in &recvs {
            for (label, w, h, format) in [
                ("160x120 gray8", 160, 120, PixelFormat::Gray8),
                ("640x480 rgb8", 640, 480, PixelFormat::Rgb8),
            ] {
                let hop = Hop {
                    w,
                    h,
                    format,
                    recv,
                    pinned,
                };
                let iox = hop_iox(&cli, &scratch, &hop)?;
                let uds = hop_uds(&cli, &scratch, &hop)?;
                for (t, s) in [("iceoryx2", &iox), ("unix socket copy", &uds)] {
                    let row = format!(
                        "| {label} | {t} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} |\n",
                        recv.label(),
                        if pinned { "yes" } else { "no" },
                        s.n,
                        s.p50_us,
                        s.p99_us,
                        s.max_us,
                        s.cpu_pct,
                        if s.caught_pct.is_nan() {
                            "–".to_string()
                        } else {
                            format!("{:.0}", s.caught_pct)
                        }
                    );
                    print!("{row}");
                    md.push_str(&row);
                    hops_json.push(json!({
                        "frame": label, "transport": t, "receiver": recv.label(), "pinned": pinned,
                        "n": s.n, "p50_us": s.p50_us, "p99_us": s.p99_us, "max_us": s.max_us,
                        "rx_cpu_pct": s.cpu_pct, "caught_pct": s.caught_pct,
                    }));
                }
                results.push((hop, iox, uds));
            }
        }
    }
    md.push_str("\n## Ratios (socket p99 / iceoryx2 p99), 640x480 RGB\n\n");
    let mut verdicts = Vec::new();
    for &pinned in pins {
        let find = |recv: Recv| {
            results
                .iter()
                .find(|(h, _, _)| h.w == 640 && h.recv == recv && h.pinned == pinned)
        };
        let pin_label = if pinned { ", pinned" } else { "" };
        for &recv in &recvs {
            let Some((_, iox, uds)) = find(recv) else {
                continue;
            };
            let line = format!(
                "- {} both{pin_label}: {:.1}x at p99, {:.1}x at p50 (iceoryx2 p50/p99 {:.1}/{:.1} µs, socket {:.1}/{:.1} µs)\n",
                recv.label(),
                uds.p99_us / iox.p99_us.max(1e-3),
                uds.p50_us / iox.p50_us.max(1e-3),
                iox.p50_us,
                iox.p99_us,
                uds.p50_us,
                uds.p99_us
            );
            print!("{line}");
            md.push_str(&line);
        }
        if let (Some((_, iox_spin, _)), Some((_, _, uds_woken))) =
            (find(Recv::SpinBlock), find(Recv::Woken))
        {
            let r = uds_woken.p99_us / iox_spin.p99_us.max(1e-3);
            let line = format!(
                "- iceoryx2 spin-then-block vs the socket copy as it was run (woken){pin_label}: {r:.1}x at p99 (target ≥ 10x: {})\n",
                if r >= 10.0 { "met" } else { "NOT met" }
            );
            print!("{line}");
            md.push_str(&line);
            verdicts.push(json!({"pinned": pinned, "ratio_p99_spin_vs_socket_woken": r}));
        }
    }
    let mut report = json!({
        "load_average_start": load.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
        "spin_us": cli.spin_us,
        "samples": cli.samples,
        "rate_hz": cli.rate_hz,
        "hops": hops_json,
        "verdicts": verdicts,
    });
    if !cli.skip_e2e {
        let r = e2e(&cli, &scratch)?;
        let st = |s: &Stats| json!({"n": s.n, "p50_ms": s.p50_us / 1e3, "p99_ms": s.p99_us / 1e3, "max_ms": s.max_us / 1e3});
        report["e2e"] = json!({
            "seconds": r.seconds, "frames": r.frames,
            "steer_key": st(&r.steer), "brake_key": st(&r.brake), "both": st(&r.stats),
            "steer_inference": st(&r.inf_steer), "brake_inference": st(&r.inf_brake),
            "processes": r.rows.iter().map(|p| json!({"name": p.name, "cpu_pct": p.cpu_pct, "peak_rss_mb": p.peak_rss_mb})).collect::<Vec<_>>(),
        });
        md.push_str(&format!(
            "\n## End to end at 30 fps, both models\n\nframe-server (synthetic 160x120 gray, 30 fps) → steer-proc ({}) + brake-proc ({}) → actuator (--output sim); \
             {:.1} s after warm-up, {} frames. Latency = key state time − frame capture time (same monotonic clock), first decision per frame.\n\n",
            cli.steer_model.display(), cli.brake_model.display(), r.seconds, r.frames
        ));
        md.push_str("| measure | n | p50 ms | p99 ms | max ms |\n|---|---|---|---|---|\n");
        for (what, st) in [
            ("frame capture → steering key decision (A/D)", &r.steer),
            ("frame capture → braking key decision (space/W)", &r.brake),
            (
                "frame capture → decision with both commands (lockstep answer)",
                &r.stats,
            ),
            ("steer-proc inference (its own count)", &r.inf_steer),
            ("brake-proc inference (its own count)", &r.inf_brake),
        ] {
            let row = format!(
                "| {what} | {} | {:.2} | {:.2} | {:.2} |\n",
                st.n,
                st.p50_us / 1e3,
                st.p99_us / 1e3,
                st.max_us / 1e3
            );
            print!("{row}");
            md.push_str(&row);
        }
        let lat = &r.actuator["latency_capture_to_key_us"];
        if lat.is_object() {
            let line = format!(
                "\nThe actuator's own count (whole run incl. warm-up): p50 {} µs, p99 {} µs over {} decisions.\n",
                lat["p50"], lat["p99"], lat["count"]
            );
            md.push_str(&line);
        }
        let met = |p99: f64| if p99 <= 10_000.0 { "met" } else { "NOT met" };
        let verdict = format!(
            "\n- frame → key p99 (target ≤ 10 ms): steering {:.2} ms ({}), braking {:.2} ms ({}), both {:.2} ms ({}); load average at the end {}\n",
            r.steer.p99_us / 1e3,
            met(r.steer.p99_us),
            r.brake.p99_us / 1e3,
            met(r.brake.p99_us),
            r.stats.p99_us / 1e3,
            met(r.stats.p99_us),
            std::fs::read_to_string("/proc/loadavg")
                .unwrap_or_default()
                .split_whitespace()
                .take(3)
                .collect::<Vec<_>>()
                .join(" ")
        );
        print!("{verdict}");
        md.push_str(&verdict);
        md.push_str("\n## CPU and memory per process (end-to-end run)\n\n| process | CPU % | peak RSS MB |\n|---|---|---|\n");
        let mut over = Vec::new();
        for p in &r.rows {
            let row = format!("| {} | {:.1} | {:.1} |\n", p.name, p.cpu_pct, p.peak_rss_mb);
            print!("{row}");
            md.push_str(&row);
            if p.peak_rss_mb > 50.0 && !p.name.starts_with("ipc-bench") {
                over.push(p.name.clone());
            }
        }
        let v = format!(
            "\n- peak RSS ≤ 50 MB per process: {}\n",
            if over.is_empty() {
                "met".to_string()
            } else {
                format!("NOT met by {}", over.join(", "))
            }
        );
        print!("{v}");
        md.push_str(&v);
    }
    report["load_average_end"] = json!(std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" "));
    if let Some(path) = &cli.json {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).ok();
        }
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(dir) = cli.out.parent() {
        std::fs::create_dir_all(dir).ok();
    }
    std::fs::write(&cli.out, &md).with_context(|| format!("cannot write {}", cli.out.display()))?;
    println!("report written to {}", cli.out.display());
    Ok(())
}
