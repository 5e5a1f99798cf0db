//! ipc-bench: dualdrive's IPC and latency benchmark (a program, not a timed test).
//!
//! In one run it measures
//! 1. per-hop latency (publisher "send" → subscriber has the frame), p50/p99, for 160x120 gray and
//!    640x480 RGB frames, over iceoryx2 (zero-copy, WaitSet/listener wake-up) and over a
//!    Unix-domain socket carrying a copy of the same bytes; two processes each;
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
use iceoryx2::prelude::*;
use schemas::{ActuatorMode, Frame, PixelFormat};
use serde_json::json;
use system_tests::{bin, Scratch};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    IoxSub,
    UdsSub,
}

/// Measures dualdrive's IPC: iceoryx2 vs a Unix-socket copy per hop, frame → key latency with
/// both models, CPU and memory per process. Prints a table and writes it as Markdown.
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
    /// Internal: the subscriber child polls instead of sleeping until woken.
    #[arg(long, hide = true)]
    spin: bool,
    /// Also measure with polling receivers (transport cost without the wake-up). They keep a
    /// core busy, so on a loaded 2-core machine the scheduler, not the transport, decides them.
    #[arg(long)]
    with_polling: bool,
}

const BENCH_SERVICE: &str = "dualdrive/bench/frames";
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
}

fn stats(mut ns: Vec<u64>) -> Stats {
    ns.sort_unstable();
    Stats {
        n: ns.len(),
        p50_us: percentile(&ns, 0.5) as f64 / 1e3,
        p99_us: percentile(&ns, 0.99) as f64 / 1e3,
        max_us: ns.last().copied().unwrap_or(0) as f64 / 1e3,
    }
}

fn e(x: impl std::fmt::Debug) -> anyhow::Error {
    anyhow!("iceoryx2: {x:?}")
}

struct IoxPorts {
    _node: schemas::IpcNode,
    pubsub:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<schemas::Ipc, Frame, ()>,
    event: iceoryx2::service::port_factory::event::PortFactory<schemas::Ipc>,
}

fn iox_open(name: &str) -> Result<IoxPorts> {
    let node = schemas::create_node(name)?;
    let service: ServiceName = BENCH_SERVICE.try_into().map_err(e)?;
    let pubsub = node
        .service_builder(&service)
        .publish_subscribe::<Frame>()
        .enable_safe_overflow(true)
        .history_size(0)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(2)
        .open_or_create()
        .map_err(e)?;
    let event = node
        .service_builder(&service)
        .event()
        .open_or_create()
        .map_err(e)?;
    Ok(IoxPorts {
        _node: node,
        pubsub,
        event,
    })
}

/// Child: receives `samples` frames, prints the latencies (ns) as one JSON line.
fn iox_sub(cli: &Cli) -> Result<()> {
    let ports = iox_open("bench-sub")?;
    let sub = ports.pubsub.subscriber_builder().create().map_err(e)?;
    let listener = ports.event.listener_builder().create().map_err(e)?;
    println!("ready");
    std::io::stdout().flush()?;
    let mut lat = Vec::with_capacity(cli.samples + WARMUP);
    let mut sink = 0u64;
    let end = Instant::now() + Duration::from_secs(120);
    while lat.len() < cli.samples + WARMUP && Instant::now() < end {
        if cli.spin {
            let _ = listener.try_wait(|_| {});
        } else {
            listener
                .timed_wait(|_| {}, Duration::from_millis(100))
                .map_err(e)?;
        }
        while let Some(sample) = sub.receive().map_err(e)? {
            let now = schemas::monotonic_ns();
            lat.push(now.saturating_sub(sample.capture_ns));
            let len = sample.width as usize * sample.height as usize * cli.bpp;
            sink = sink.wrapping_add(sample.pixels[0] as u64 + sample.pixels[len - 1] as u64);
        }
    }
    let measured = lat.split_off(WARMUP.min(lat.len()));
    println!("{}", json!({"lat_ns": measured, "sink": sink}));
    Ok(())
}

/// Child: reads `samples` messages (16-byte header + pixels) from the socket.
fn uds_sub(cli: &Cli) -> Result<()> {
    let path = cli
        .socket
        .as_ref()
        .ok_or_else(|| anyhow!("--socket missing"))?;
    let mut stream =
        UnixStream::connect(path).with_context(|| format!("connect {}", path.display()))?;
    println!("ready");
    std::io::stdout().flush()?;
    let len = cli.width as usize * cli.height as usize * cli.bpp;
    let mut buf = vec![0u8; 16 + len];
    let mut lat = Vec::with_capacity(cli.samples + WARMUP);
    let mut sink = 0u64;
    stream.set_nonblocking(cli.spin)?;
    while lat.len() < cli.samples + WARMUP {
        if cli.spin {
            let mut got = 0;
            while got < buf.len() {
                match stream.read(&mut buf[got..]) {
                    Ok(0) => bail!("socket closed"),
                    Ok(n) => got += n,
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
                    Err(e) => return Err(e.into()),
                }
            }
        } else {
            stream.read_exact(&mut buf)?;
        }
        let now = schemas::monotonic_ns();
        let sent = u64::from_le_bytes(buf[8..16].try_into()?);
        lat.push(now.saturating_sub(sent));
        sink = sink.wrapping_add(buf[16] as u64 + buf[16 + len - 1] as u64);
    }
    let measured = lat.split_off(WARMUP);
    println!("{}", json!({"lat_ns": measured, "sink": sink}));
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

fn child_result(
    mut child: Child,
    mut out: BufReader<std::process::ChildStdout>,
) -> Result<Vec<u64>> {
    let mut line = String::new();
    out.read_line(&mut line)?;
    child.wait()?;
    let v: serde_json::Value = serde_json::from_str(&line).context("child result")?;
    Ok(v["lat_ns"]
        .as_array()
        .ok_or_else(|| anyhow!("no latencies"))?
        .iter()
        .filter_map(|x| x.as_u64())
        .collect())
}

fn child_args(cli: &Cli, role: &str, w: u32, h: u32, bpp: usize, spin: bool) -> Vec<String> {
    let mut args = vec![
        "--role".into(),
        role.into(),
        "--width".into(),
        w.to_string(),
        "--height".into(),
        h.to_string(),
        "--bpp".into(),
        bpp.to_string(),
        "--samples".into(),
        cli.samples.to_string(),
    ];
    if spin {
        args.push("--spin".into());
    }
    args
}

fn hop_iox(
    cli: &Cli,
    scratch: &Scratch,
    w: u32,
    h: u32,
    format: PixelFormat,
    spin: bool,
) -> Result<Stats> {
    let bpp = format.bytes_per_pixel();
    let ports = iox_open("bench-pub")?;
    let publisher = ports.pubsub.publisher_builder().create().map_err(e)?;
    let notifier = ports.event.notifier_builder().create().map_err(e)?;
    let (child, out) = spawn_child(scratch, &child_args(cli, "iox-sub", w, h, bpp, spin))?;
    let period = Duration::from_secs_f64(1.0 / cli.rate_hz);
    let len = w as usize * h as usize * bpp;
    let mut next = Instant::now();
    // A few more than the child needs, in case the first ones raced its subscription.
    for seq in 0..(cli.samples + WARMUP + 50) as u64 {
        next += period;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        let mut sample = publisher.loan_uninit().map_err(e)?;
        let frame = sample.payload_mut().as_mut_ptr();
        // SAFETY: as in schemas::Outbox::publish: header fields written through raw pointers,
        // the pixel bytes are shared memory iceoryx2 zero-filled at creation.
        let sample = unsafe {
            std::ptr::addr_of_mut!((*frame).version).write(schemas::SCHEMA_VERSION);
            std::ptr::addr_of_mut!((*frame).format).write(format as u32);
            std::ptr::addr_of_mut!((*frame).width).write(w);
            std::ptr::addr_of_mut!((*frame).height).write(h);
            std::ptr::addr_of_mut!((*frame).seq).write(seq);
            let px = std::slice::from_raw_parts_mut(
                std::ptr::addr_of_mut!((*frame).pixels) as *mut u8,
                len,
            );
            px.fill(seq as u8);
            // The frame is ready: the hop starts now.
            std::ptr::addr_of_mut!((*frame).capture_ns).write(schemas::monotonic_ns());
            sample.assume_init()
        };
        sample.send().map_err(e)?;
        let _ = notifier.notify();
    }
    Ok(stats(child_result(child, out)?))
}

fn hop_uds(
    cli: &Cli,
    scratch: &Scratch,
    w: u32,
    h: u32,
    format: PixelFormat,
    spin: bool,
) -> Result<Stats> {
    let bpp = format.bytes_per_pixel();
    let path = scratch.path(&format!("bench-{w}x{h}.sock"));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path).with_context(|| format!("bind {}", path.display()))?;
    let mut args = child_args(cli, "uds-sub", w, h, bpp, spin);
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
    let len = w as usize * h as usize * bpp;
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
    Ok(stats(child_result(child, out)?))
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
    md.push_str(
        "Receiver modes: *woken* = the receiver sleeps until woken (iceoryx2 listener, blocking socket read), \
         as dualdrive's processes run; *polling* (only with --with-polling) = the receiver spins \
         (transport cost without the wake-up). On a loaded 2-core machine the p99 tails are the \
         scheduler's; the p50 ratio is the steadier comparison.\n\n",
    );
    md.push_str("## Per-hop latency\n\n| frame | transport | receiver | n | p50 µs | p99 µs | max µs |\n|---|---|---|---|---|---|---|\n");
    println!("| frame | transport | receiver | n | p50 µs | p99 µs | max µs |");
    let mut ratios = Vec::new();
    let modes: &[bool] = if cli.with_polling {
        &[false, true]
    } else {
        &[false]
    };
    for &spin in modes {
        for (label, w, h, format) in [
            ("160x120 gray8", 160, 120, PixelFormat::Gray8),
            ("640x480 rgb8", 640, 480, PixelFormat::Rgb8),
        ] {
            let iox = hop_iox(&cli, &scratch, w, h, format, spin)?;
            let uds = hop_uds(&cli, &scratch, w, h, format, spin)?;
            let mode = if spin { "polling" } else { "woken" };
            for (t, s) in [("iceoryx2", &iox), ("unix socket copy", &uds)] {
                let row = format!(
                    "| {label} | {t} | {mode} | {} | {:.1} | {:.1} | {:.1} |\n",
                    s.n, s.p50_us, s.p99_us, s.max_us
                );
                print!("{row}");
                md.push_str(&row);
            }
            ratios.push((
                format!("{label} ({mode})"),
                uds.p99_us / iox.p99_us.max(1e-3),
                uds.p50_us / iox.p50_us.max(1e-3),
                iox.p99_us,
            ));
        }
    }
    md.push('\n');
    for (label, r99, r50, p99) in &ratios {
        let line = format!(
            "- {label}: socket/iceoryx2 = {r99:.1}x at p99, {r50:.1}x at p50; iceoryx2 p99 {p99:.0} µs{}\n",
            if label.starts_with("640") {
                format!(" (target ≥ 10x: {})", if *r99 >= 10.0 { "met" } else { "NOT met" })
            } else {
                String::new()
            }
        );
        print!("{line}");
        md.push_str(&line);
    }
    if !cli.skip_e2e {
        let r = e2e(&cli, &scratch)?;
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
    if let Some(dir) = cli.out.parent() {
        std::fs::create_dir_all(dir).ok();
    }
    std::fs::write(&cli.out, &md).with_context(|| format!("cannot write {}", cli.out.display()))?;
    println!("report written to {}", cli.out.display());
    Ok(())
}
