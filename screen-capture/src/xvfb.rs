//! A private Xvfb server for tests and benchmarks: picks a free display number itself
//! (`-displayfd`), waits until it accepts connections, and is killed on drop.
//!
//! Used by this crate's tests, os-keys' and the workspace's end-to-end tests. Needs Debian's
//! `xvfb` package; [`Xvfb::start_or_skip`] prints a clear SKIP line instead of failing where it
//! cannot start.

use std::io::Read;
use std::os::fd::{FromRawFd, OwnedFd};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A running Xvfb; killed when dropped.
pub struct Xvfb {
    child: Child,
    display: String,
}

impl Xvfb {
    /// Starts `Xvfb -screen 0 {width}x{height}x24` on a free display.
    pub fn start(width: u32, height: u32) -> Result<Self, String> {
        let mut fds = [0 as libc::c_int; 2];
        // SAFETY: pipe writes two fds into the array. Without O_CLOEXEC, so Xvfb inherits them.
        if unsafe { libc::pipe(fds.as_mut_ptr()) } != 0 {
            return Err(format!("pipe: {}", std::io::Error::last_os_error()));
        }
        // SAFETY: both fds were just created and are owned here.
        let (read_end, write_end) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
        let child = Command::new("Xvfb")
            .args(["-displayfd", &fds[1].to_string(), "-screen", "0"])
            .arg(format!("{width}x{height}x24"))
            .args(["-nolisten", "tcp", "-noreset"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| format!("cannot run Xvfb ({e}); install Debian's xvfb package"))?;
        drop(write_end);
        let mut server = Xvfb {
            child,
            display: String::new(),
        };
        // Xvfb writes the display number and a newline once it is ready; EOF means it died.
        let mut reader = std::fs::File::from(read_end);
        let mut text = String::new();
        let mut byte = [0u8; 1];
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            match reader.read(&mut byte) {
                Ok(0) => break,
                Ok(_) if byte[0] == b'\n' => break,
                Ok(_) => text.push(byte[0] as char),
                Err(e) => return Err(format!("reading Xvfb's display number: {e}")),
            }
        }
        let number: u32 = text
            .trim()
            .parse()
            .map_err(|_| format!("Xvfb did not report a display number (got {text:?})"))?;
        server.display = format!(":{number}");
        // Wait until it accepts connections.
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if x11rb::connect(Some(&server.display)).is_ok() {
                return Ok(server);
            }
            if Instant::now() > deadline {
                return Err(format!("Xvfb on {} never accepted a connection", server.display));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Starts Xvfb, or prints `SKIP <test>: <why>` and returns `None` (tests then return early).
    pub fn start_or_skip(test: &str) -> Option<Self> {
        match Self::start(1024, 768) {
            Ok(x) => Some(x),
            Err(e) => {
                println!("SKIP {test}: no X display could be started: {e}");
                eprintln!("SKIP {test}: no X display could be started: {e}");
                None
            }
        }
    }

    /// The display name, e.g. `:57`.
    pub fn display(&self) -> &str {
        &self.display
    }
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
