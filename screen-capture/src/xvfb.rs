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
        let (read_end, write_end) =
            unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
        let child = Command::new("Xvfb")
            .args(["-displayfd", &fds[1].to_string(), "-screen", "0"])
            .arg(format!("{width}x{height}x24"))
            // No autorepeat: a key held longer than the repeat delay would otherwise add press
            // events that tests do not expect.
            .args(["-nolisten", "tcp", "-noreset", "-r"])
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
                return Err(format!(
                    "Xvfb on {} never accepted a connection",
                    server.display
                ));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Starts Xvfb, or prints `SKIP <test>: <why>` and returns `None` (tests then return early).
    pub fn start_or_skip(test: &str) -> Option<Self> {
        match Self::start(1024, 768) {
            Ok(x) => Some(x),
            Err(e) => {
                // Straight to the stderr handle: the test harness captures print!/eprint!
                // output of passing tests, and a skip must be seen.
                use std::io::Write;
                let _ = writeln!(
                    std::io::stderr(),
                    "SKIP {test}: no X display could be started: {e}"
                );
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
        // SIGTERM first so Xvfb removes its socket and lock file; SIGKILL if it lingers.
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A plain X client window for tests and benchmarks: paints known pixels and reports the key
/// events it receives (like `xev`).
pub struct TestWindow {
    conn: x11rb::rust_connection::RustConnection,
    pub window: u32,
    gc: u32,
    pub width: u16,
    pub height: u16,
}

/// A key event seen by a [`TestWindow`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeyEvent {
    pub press: bool,
    pub keycode: u8,
    /// First keysym of the keycode in the server's keyboard map.
    pub keysym: u32,
}

fn s<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

impl TestWindow {
    /// Creates, names (`WM_NAME` and `_NET_WM_NAME`) and maps a window at (x, y), then gives it
    /// the input focus.
    pub fn create(
        display: &str,
        title: &str,
        x: i16,
        y: i16,
        width: u16,
        height: u16,
    ) -> Result<Self, String> {
        use x11rb::connection::Connection;
        use x11rb::protocol::xproto::{
            AtomEnum, ConnectionExt, CreateGCAux, CreateWindowAux, EventMask, PropMode, WindowClass,
        };
        use x11rb::wrapper::ConnectionExt as _;
        let (conn, screen_num) = x11rb::connect(Some(display)).map_err(s)?;
        let screen = conn.setup().roots[screen_num].clone();
        let window = conn.generate_id().map_err(s)?;
        conn.create_window(
            x11rb::COPY_DEPTH_FROM_PARENT,
            window,
            screen.root,
            x,
            y,
            width,
            height,
            0,
            WindowClass::INPUT_OUTPUT,
            screen.root_visual,
            &CreateWindowAux::new()
                .background_pixel(screen.black_pixel)
                .event_mask(
                    EventMask::KEY_PRESS
                        | EventMask::KEY_RELEASE
                        | EventMask::STRUCTURE_NOTIFY
                        | EventMask::EXPOSURE,
                ),
        )
        .map_err(s)?;
        let utf8 = conn
            .intern_atom(false, b"UTF8_STRING")
            .map_err(s)?
            .reply()
            .map_err(s)?
            .atom;
        let net_wm_name = conn
            .intern_atom(false, b"_NET_WM_NAME")
            .map_err(s)?
            .reply()
            .map_err(s)?
            .atom;
        conn.change_property8(
            PropMode::REPLACE,
            window,
            AtomEnum::WM_NAME,
            AtomEnum::STRING,
            title.as_bytes(),
        )
        .map_err(s)?;
        conn.change_property8(
            PropMode::REPLACE,
            window,
            net_wm_name,
            utf8,
            title.as_bytes(),
        )
        .map_err(s)?;
        let gc = conn.generate_id().map_err(s)?;
        conn.create_gc(gc, window, &CreateGCAux::new()).map_err(s)?;
        conn.map_window(window).map_err(s)?;
        conn.flush().map_err(s)?;
        let w = TestWindow {
            conn,
            window,
            gc,
            width,
            height,
        };
        // Wait until mapped (viewable), then focus it.
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            match w.next_event(Duration::from_millis(100))? {
                Some(x11rb::protocol::Event::MapNotify(e)) if e.window == window => break,
                _ if Instant::now() > deadline => {
                    return Err("the test window was never mapped".into())
                }
                _ => {}
            }
        }
        w.focus()?;
        Ok(w)
    }

    /// Gives this window the keyboard focus.
    pub fn focus(&self) -> Result<(), String> {
        use x11rb::protocol::xproto::{ConnectionExt, InputFocus};
        self.conn
            .set_input_focus(InputFocus::POINTER_ROOT, self.window, x11rb::CURRENT_TIME)
            .map_err(s)?
            .check()
            .map_err(s)
    }

    /// Resizes the window (the size [`TestWindow::paint_rgb`] expects changes with it).
    pub fn resize(&mut self, width: u16, height: u16) -> Result<(), String> {
        use x11rb::protocol::xproto::{ConfigureWindowAux, ConnectionExt};
        use x11rb::wrapper::ConnectionExt as _;
        self.conn
            .configure_window(
                self.window,
                &ConfigureWindowAux::new()
                    .width(width as u32)
                    .height(height as u32),
            )
            .map_err(s)?;
        self.conn.sync().map_err(s)?;
        self.width = width;
        self.height = height;
        Ok(())
    }

    /// Paints `rgb` (width*height*3 bytes, rows top first) into the window and waits until the
    /// server has it.
    pub fn paint_rgb(&self, rgb: &[u8]) -> Result<(), String> {
        use x11rb::protocol::xproto::{ConnectionExt, ImageFormat};
        use x11rb::wrapper::ConnectionExt as _;
        let (w, h) = (self.width as usize, self.height as usize);
        if rgb.len() != w * h * 3 {
            return Err(format!("paint_rgb: {} bytes for {w}x{h}", rgb.len()));
        }
        let rows_per_strip = (64 * 1024 / (w * 4)).max(1);
        let mut y = 0;
        while y < h {
            let rows = rows_per_strip.min(h - y);
            let mut data = Vec::with_capacity(rows * w * 4);
            for p in rgb[y * w * 3..(y + rows) * w * 3].chunks_exact(3) {
                data.extend_from_slice(&[p[2], p[1], p[0], 0]);
            }
            self.conn
                .put_image(
                    ImageFormat::Z_PIXMAP,
                    self.window,
                    self.gc,
                    w as u16,
                    rows as u16,
                    0,
                    y as i16,
                    0,
                    24,
                    &data,
                )
                .map_err(s)?;
            y += rows;
        }
        self.conn.sync().map_err(s)
    }

    /// The next event within `timeout` (sleeps in poll(2), no busy waiting).
    pub fn next_event(&self, timeout: Duration) -> Result<Option<x11rb::protocol::Event>, String> {
        use std::os::fd::AsRawFd;
        use x11rb::connection::Connection;
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(e) = self.conn.poll_for_event().map_err(s)? {
                return Ok(Some(e));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            let mut pfd = libc::pollfd {
                fd: self.conn.stream().as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd.
            unsafe {
                libc::poll(
                    &mut pfd,
                    1,
                    left.as_millis().clamp(1, i32::MAX as u128) as i32,
                )
            };
        }
    }

    /// The next key press or release within `timeout`; other events are skipped.
    pub fn next_key(&self, timeout: Duration) -> Result<Option<KeyEvent>, String> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let (press, keycode) = match self.next_event(left)? {
                None => return Ok(None),
                Some(x11rb::protocol::Event::KeyPress(e)) => (true, e.detail),
                Some(x11rb::protocol::Event::KeyRelease(e)) => (false, e.detail),
                Some(_) => continue,
            };
            return Ok(Some(KeyEvent {
                press,
                keycode,
                keysym: self.keysym(keycode)?,
            }));
        }
    }

    /// First keysym of `keycode`.
    pub fn keysym(&self, keycode: u8) -> Result<u32, String> {
        use x11rb::protocol::xproto::ConnectionExt;
        let map = self
            .conn
            .get_keyboard_mapping(keycode, 1)
            .map_err(s)?
            .reply()
            .map_err(s)?;
        Ok(map.keysyms.first().copied().unwrap_or(0))
    }

    /// Drops every pending event.
    pub fn drain(&self) -> Result<(), String> {
        while self.next_event(Duration::from_millis(20))?.is_some() {}
        Ok(())
    }
}

/// Gives the keyboard focus to the top-level window titled `title` (exact title first, else the
/// one window whose title contains it), as a window manager would when the user clicks it: X
/// key events (XTest included) then go to that window. Returns the window id.
pub fn focus_window(display: &str, title: &str) -> Result<u64, String> {
    use x11rb::protocol::xproto::{ConnectionExt, InputFocus};
    let cap = crate::x11::X11Capture::open(Some(display), &crate::Target::Screen).map_err(s)?;
    let id = crate::pick_window(title, &cap.list_windows().map_err(s)?).map_err(s)?;
    let (conn, _) = x11rb::connect(Some(display)).map_err(s)?;
    conn.set_input_focus(InputFocus::POINTER_ROOT, id as u32, x11rb::CURRENT_TIME)
        .map_err(s)?
        .check()
        .map_err(s)?;
    Ok(id)
}

/// Asks the X server which keys are down right now (`QueryKeymap`): the server's own key
/// state, whichever client pressed them (XTest included), for checking that no key stays held.
pub struct KeyProbe {
    conn: x11rb::rust_connection::RustConnection,
    min_keycode: u8,
    max_keycode: u8,
}

impl KeyProbe {
    pub fn connect(display: &str) -> Result<Self, String> {
        use x11rb::connection::Connection;
        let (conn, _) = x11rb::connect(Some(display)).map_err(s)?;
        let (min_keycode, max_keycode) = (conn.setup().min_keycode, conn.setup().max_keycode);
        Ok(Self {
            conn,
            min_keycode,
            max_keycode,
        })
    }

    /// For each of `keysyms`, whether any keycode that carries it is down. The keyboard map is
    /// read on every call, so keycodes an XTest client remapped on the fly are seen too.
    pub fn down(&self, keysyms: &[u32]) -> Result<Vec<bool>, String> {
        use x11rb::protocol::xproto::ConnectionExt;
        let count = self.max_keycode - self.min_keycode + 1;
        let map_cookie = self
            .conn
            .get_keyboard_mapping(self.min_keycode, count)
            .map_err(s)?;
        let keys_cookie = self.conn.query_keymap().map_err(s)?;
        let map = map_cookie.reply().map_err(s)?;
        let pressed = keys_cookie.reply().map_err(s)?.keys;
        let per = map.keysyms_per_keycode.max(1) as usize;
        let mut out = vec![false; keysyms.len()];
        for (i, syms) in map.keysyms.chunks(per).enumerate() {
            let code = self.min_keycode as usize + i;
            if pressed[code / 8] & (1 << (code % 8)) == 0 {
                continue;
            }
            for (o, want) in out.iter_mut().zip(keysyms) {
                if syms.contains(want) {
                    *o = true;
                }
            }
        }
        Ok(out)
    }
}
