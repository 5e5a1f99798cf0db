//! Helpers for the bad-model tests of the model processes (feature `testing`): they run the real
//! binary on missing, empty, truncated, random and wrong models and check that it exits non-zero
//! within seconds with stderr naming the file and the problem.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The repository's `models/` directory.
pub fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

/// A scratch directory removed when dropped.
pub struct TempDir(PathBuf);

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

impl TempDir {
    /// Writes `bytes` to the file `name` in this directory and returns its path.
    pub fn write(&self, name: &str, bytes: impl AsRef<[u8]>) -> PathBuf {
        let path = self.0.join(name);
        std::fs::write(&path, bytes).unwrap();
        path
    }
}

/// 100 000 pseudo-random bytes (xorshift32), the same every run.
pub fn random_bytes() -> Vec<u8> {
    let mut x = 0x9e37_79b9u32;
    (0..100_000)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x >> 7) as u8
        })
        .collect()
}

/// A model process binary under test: its name (`steer-proc`) and path
/// (`env!("CARGO_BIN_EXE_steer-proc")`).
pub struct Binary {
    pub name: &'static str,
    pub path: &'static str,
}

impl Binary {
    /// A scratch directory for `test`, named after the binary and this process.
    pub fn temp_dir(&self, test: &str) -> TempDir {
        let dir = std::env::temp_dir().join(format!("{}-{test}-{}", self.name, std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        TempDir(dir)
    }

    /// Runs the binary on `model`; returns (exit code, stderr). Fails when it runs past 20 s.
    pub fn run_with(&self, model: &Path) -> (i32, String) {
        let mut child = Command::new(self.path)
            .arg("--model")
            .arg(model)
            .env("RUST_LOG", "warn")
            .env("IOX2_LOG_LEVEL", "Error")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("start {}: {e:?}", self.name));
        let started = Instant::now();
        loop {
            if let Some(status) = child.try_wait().expect("wait") {
                let mut stderr = String::new();
                child
                    .stderr
                    .take()
                    .expect("stderr")
                    .read_to_string(&mut stderr)
                    .expect("read stderr");
                return (status.code().unwrap_or(-1), stderr);
            }
            if started.elapsed() > Duration::from_secs(20) {
                let _ = child.kill();
                panic!(
                    "{} still running after 20 s with model {}",
                    self.name,
                    model.display()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The binary refuses `model`: non-zero exit, stderr names the file and says `problem`
    /// (lower case).
    pub fn assert_refused(&self, model: &Path, problem: &str) {
        let (code, stderr) = self.run_with(model);
        assert_ne!(
            code,
            0,
            "{} accepted {}: {stderr}",
            self.name,
            model.display()
        );
        let name = model.file_name().unwrap().to_string_lossy();
        assert!(
            stderr.contains(&*name),
            "stderr does not name {name}: {stderr}"
        );
        assert!(
            stderr.to_lowercase().contains(problem),
            "stderr does not say {problem:?}: {stderr}"
        );
        println!("{name}: exit {code}: {}", stderr.trim());
    }

    /// The binary refuses the shipped model `shipped` (a file in `models/`) cut at half, 100 bytes
    /// short and at 200 bytes, naming the truncated file.
    pub fn assert_truncations_refused(&self, shipped: &str) {
        let bytes = std::fs::read(models().join(shipped)).expect("shipped model");
        let dir = self.temp_dir("truncated");
        for (i, cut) in [bytes.len() / 2, bytes.len() - 100, 200]
            .into_iter()
            .enumerate()
        {
            let path = dir.write(&format!("truncated-{i}.onnx"), &bytes[..cut]);
            let (code, stderr) = self.run_with(&path);
            assert_ne!(code, 0, "accepted a truncated model: {stderr}");
            assert!(stderr.contains(&format!("truncated-{i}.onnx")), "{stderr}");
            println!("cut at {cut}: {}", stderr.trim());
        }
    }

    /// `--bench 3` on the shipped model `name` succeeds and prints the latency line with the
    /// plan this CPU gets by default.
    pub fn assert_bench_runs(&self, name: &str) {
        let out = Command::new(self.path)
            .arg("--model")
            .arg(models().join(name))
            .args(["--bench", "3"])
            .env("RUST_LOG", "warn")
            .output()
            .unwrap_or_else(|e| panic!("run {}: {e:?}", self.name));
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(stdout.contains("p99"), "{name}: {stdout}");
        // The default plan (`--plan by-cpu`): plain with our kernels where they run on AVX-512; with AVX2
        // the start-up race of tract's plans and ours, whose winner says so; else the race
        // between plain and conv_nhwc, whose outcome names both.
        if crate::kernels::always_substituted() {
            assert!(stdout.contains("(plain + our kernels)"), "{name}: {stdout}");
        } else if crate::kernels::available() {
            assert!(stdout.contains("(raced"), "{name}: {stdout}");
        } else {
            assert!(stdout.contains("conv_nhwc"), "{name}: {stdout}");
        }
    }
}
