//! X11 backend: one persistent x11rb connection, MIT-SHM `GetImage` into a reused SysV shared
//! memory segment (about 0.1 ms for 640x480), plain `GetImage` (over the socket, ~1.5 ms) when
//! MIT-SHM is unavailable.

use std::fmt::Display;

use tracing::{debug, warn};
use x11rb::connection::{Connection, RequestConnection};
use x11rb::errors::ReplyError;
use x11rb::protocol::shm::{self, ConnectionExt as _};
use x11rb::protocol::xproto::{
    self, AtomEnum, ChangeWindowAttributesAux, ConnectionExt as _, EventMask, ImageFormat,
    ImageOrder,
};
use x11rb::protocol::{ErrorKind, Event};
use x11rb::rust_connection::RustConnection;

use crate::convert::{Converter, PixelLayout, SourceImage};
use crate::{pick_window, CaptureError, OutputSpec, Rect, ScreenSource, Target};

fn xerr(e: impl Display) -> CaptureError {
    CaptureError::X11(e.to_string())
}

/// A SysV shared memory segment attached both here and in the X server.
struct ShmSegment {
    seg: shm::Seg,
    addr: *mut u8,
    size: usize,
}

/// What the last grab left where.
#[derive(Debug, Clone, Copy)]
struct Grabbed {
    width: u32,
    height: u32,
    layout: PixelLayout,
    in_shm: bool,
}

/// Captures one window or screen region of an X11 display.
pub struct X11Capture {
    conn: RustConnection,
    display: String,
    root: xproto::Window,
    screen_w: u32,
    screen_h: u32,
    drawable: u32,
    /// Window id and title when capturing a window.
    window: Option<(u32, String)>,
    /// The grabbed rectangle in the drawable's coordinates.
    area: Rect,
    shm: Option<ShmSegment>,
    shm_wanted: bool,
    shm_available: bool,
    plain: Vec<u8>,
    grabbed: Option<Grabbed>,
    image_order: ImageOrder,
    converter: Converter,
}

// SAFETY: the segment's memory belongs to this process and is only touched through `&mut self`
// (grabs) or `&self` reads after a grab; moving the capture to another thread is sound.
unsafe impl Send for X11Capture {}

impl X11Capture {
    /// Connects to `display` (`None` = `$DISPLAY`) and prepares to capture `target`.
    pub fn open(display: Option<&str>, target: &Target) -> Result<Self, CaptureError> {
        let display_name = display
            .map(str::to_string)
            .or_else(|| std::env::var("DISPLAY").ok())
            .unwrap_or_default();
        let (conn, screen_num) = x11rb::connect(display).map_err(|e| CaptureError::NoDisplay {
            display: display_name.clone(),
            detail: e.to_string(),
        })?;
        let setup = conn.setup();
        let screen = &setup.roots[screen_num];
        let (root, screen_w, screen_h) = (
            screen.root,
            screen.width_in_pixels as u32,
            screen.height_in_pixels as u32,
        );
        let image_order = setup.image_byte_order;
        let shm_available = match conn.extension_information(shm::X11_EXTENSION_NAME) {
            Ok(Some(_)) => match conn.shm_query_version().map(|c| c.reply()) {
                Ok(Ok(v)) => {
                    debug!(
                        major = v.major_version,
                        minor = v.minor_version,
                        "MIT-SHM available"
                    );
                    true
                }
                _ => false,
            },
            _ => false,
        };
        let mut capture = Self {
            conn,
            display: display_name,
            root,
            screen_w,
            screen_h,
            drawable: root,
            window: None,
            area: Rect {
                x: 0,
                y: 0,
                width: screen_w,
                height: screen_h,
            },
            shm: None,
            shm_wanted: true,
            shm_available,
            plain: Vec::new(),
            grabbed: None,
            image_order,
            converter: Converter::new(),
        };
        match target {
            Target::Screen => {}
            Target::Region(region) => {
                if region.x as u64 + region.width as u64 > screen_w as u64
                    || region.y as u64 + region.height as u64 > screen_h as u64
                    || region.width == 0
                    || region.height == 0
                {
                    return Err(CaptureError::RegionOffScreen {
                        region: *region,
                        screen_width: screen_w,
                        screen_height: screen_h,
                    });
                }
                capture.area = *region;
            }
            Target::Window(title) => {
                let windows = capture.list_windows()?;
                let id = pick_window(title, &windows)? as u32;
                let title = windows
                    .iter()
                    .find(|(w, _)| *w == id as u64)
                    .map(|(_, t)| t.clone())
                    .unwrap_or_default();
                capture.use_window(id, title)?;
            }
            Target::WindowId(id) => {
                let id = u32::try_from(*id).map_err(|_| CaptureError::WindowGone(*id))?;
                let title = capture.title_of(id).unwrap_or_default();
                capture.use_window(id, title)?;
            }
        }
        if !capture.shm_available {
            warn!(
                display = %capture.display,
                "MIT-SHM is not available (remote display?): falling back to plain GetImage, about 20x slower"
            );
        }
        Ok(capture)
    }

    fn use_window(&mut self, id: u32, title: String) -> Result<(), CaptureError> {
        let geometry = self
            .conn
            .get_geometry(id)
            .map_err(xerr)?
            .reply()
            .map_err(|_| CaptureError::WindowGone(id as u64))?;
        // Follow resizes and closing without a round trip per grab.
        self.conn
            .change_window_attributes(
                id,
                &ChangeWindowAttributesAux::new().event_mask(EventMask::STRUCTURE_NOTIFY),
            )
            .map_err(xerr)?;
        self.conn.flush().map_err(xerr)?;
        self.drawable = id;
        self.area = Rect {
            x: 0,
            y: 0,
            width: geometry.width as u32,
            height: geometry.height as u32,
        };
        debug!(window = format!("{id:#x}"), %title, size = %format!("{}x{}", geometry.width, geometry.height), "capturing window");
        self.window = Some((id, title));
        Ok(())
    }

    /// Whether grabs go through MIT-SHM.
    pub fn uses_shm(&self) -> bool {
        self.shm_wanted && self.shm_available
    }

    /// Turns MIT-SHM off (plain `GetImage`, for comparison) or back on where available.
    pub fn set_use_shm(&mut self, on: bool) {
        self.shm_wanted = on;
    }

    /// The display's screen size.
    pub fn screen_size(&self) -> (u32, u32) {
        (self.screen_w, self.screen_h)
    }

    /// Top-level windows with a title: from the window manager's `_NET_CLIENT_LIST` when there
    /// is one, else by walking the window tree (no window manager, e.g. bare Xvfb).
    pub fn list_windows(&self) -> Result<Vec<(u64, String)>, CaptureError> {
        let client_list = self.atom(b"_NET_CLIENT_LIST")?;
        let reply = self
            .conn
            .get_property(false, self.root, client_list, AtomEnum::WINDOW, 0, 4096)
            .map_err(xerr)?
            .reply()
            .map_err(xerr)?;
        let mut ids: Vec<u32> = reply.value32().map(|v| v.collect()).unwrap_or_default();
        if ids.is_empty() {
            self.walk(self.root, 0, &mut ids)?;
        }
        Ok(ids
            .into_iter()
            .filter_map(|id| self.title_of(id).map(|t| (id as u64, t)))
            .collect())
    }

    fn walk(&self, window: u32, depth: u32, out: &mut Vec<u32>) -> Result<(), CaptureError> {
        if depth > 3 {
            return Ok(());
        }
        let Ok(tree) = self.conn.query_tree(window).map_err(xerr)?.reply() else {
            return Ok(()); // destroyed meanwhile
        };
        for child in tree.children {
            out.push(child);
            self.walk(child, depth + 1, out)?;
        }
        Ok(())
    }

    fn atom(&self, name: &[u8]) -> Result<u32, CaptureError> {
        Ok(self
            .conn
            .intern_atom(false, name)
            .map_err(xerr)?
            .reply()
            .map_err(xerr)?
            .atom)
    }

    /// `_NET_WM_NAME` (UTF-8) or else `WM_NAME` of a window; `None` when it has no title.
    fn title_of(&self, window: u32) -> Option<String> {
        let net_wm_name = self.atom(b"_NET_WM_NAME").ok()?;
        let utf8 = self.atom(b"UTF8_STRING").ok()?;
        for (property, ty) in [
            (net_wm_name, utf8),
            (AtomEnum::WM_NAME.into(), AtomEnum::ANY.into()),
        ] {
            let reply = self
                .conn
                .get_property(false, window, property, ty, 0, 1024)
                .ok()?
                .reply()
                .ok()?;
            if reply.format == 8 && !reply.value.is_empty() {
                return Some(String::from_utf8_lossy(&reply.value).into_owned());
            }
        }
        None
    }

    /// Applies pending resize/close notifications of the captured window.
    fn process_events(&mut self) -> Result<(), CaptureError> {
        while let Some(event) = self.conn.poll_for_event().map_err(xerr)? {
            match event {
                Event::ConfigureNotify(e) if e.window == self.drawable => {
                    self.area.width = e.width as u32;
                    self.area.height = e.height as u32;
                }
                Event::DestroyNotify(e) if e.window == self.drawable => {
                    return Err(CaptureError::WindowGone(e.window as u64));
                }
                _ => {}
            }
        }
        Ok(())
    }

    fn ensure_shm(&mut self, size: usize) -> Result<(), String> {
        if self.shm.as_ref().is_some_and(|s| s.size >= size) {
            return Ok(());
        }
        self.drop_shm();
        // SAFETY: plain SysV calls; the address is checked before use and detached in drop_shm.
        unsafe {
            let shmid = libc::shmget(libc::IPC_PRIVATE, size, libc::IPC_CREAT | 0o600);
            if shmid < 0 {
                return Err(format!("shmget: {}", std::io::Error::last_os_error()));
            }
            let addr = libc::shmat(shmid, std::ptr::null(), 0);
            if addr as isize == -1 {
                let e = std::io::Error::last_os_error();
                libc::shmctl(shmid, libc::IPC_RMID, std::ptr::null_mut());
                return Err(format!("shmat: {e}"));
            }
            let attached = (|| -> Result<shm::Seg, String> {
                let seg = self.conn.generate_id().map_err(|e| e.to_string())?;
                self.conn
                    .shm_attach(seg, shmid as u32, false)
                    .map_err(|e| e.to_string())?
                    .check()
                    .map_err(|e| e.to_string())?;
                Ok(seg)
            })();
            // The server has attached (or failed to): mark for removal so it vanishes with us.
            libc::shmctl(shmid, libc::IPC_RMID, std::ptr::null_mut());
            match attached {
                Ok(seg) => {
                    self.shm = Some(ShmSegment {
                        seg,
                        addr: addr as *mut u8,
                        size,
                    });
                    Ok(())
                }
                Err(e) => {
                    libc::shmdt(addr);
                    Err(format!("X server refused the segment: {e}"))
                }
            }
        }
    }

    fn drop_shm(&mut self) {
        if let Some(s) = self.shm.take() {
            let _ = self.conn.shm_detach(s.seg);
            let _ = self.conn.flush();
            // SAFETY: addr came from shmat and nothing borrows it any more (`&mut self`).
            unsafe {
                libc::shmdt(s.addr as *const libc::c_void);
            }
        }
    }

    fn map_get_image_error(&self, e: ReplyError) -> CaptureError {
        match &e {
            ReplyError::X11Error(x) => match x.error_kind {
                ErrorKind::Window | ErrorKind::Drawable => {
                    CaptureError::WindowGone(self.drawable as u64)
                }
                ErrorKind::Match => CaptureError::WindowUnavailable {
                    id: self.drawable as u64,
                    reason: "not viewable (unmapped or minimised) or partly off the screen".into(),
                },
                _ => xerr(e),
            },
            _ => xerr(e),
        }
    }

    /// Layout of a `depth` image of `visual` as the server sends it.
    fn layout_for(&self, depth: u8, visual: u32) -> Result<PixelLayout, CaptureError> {
        let setup = self.conn.setup();
        let bpp = setup
            .pixmap_formats
            .iter()
            .find(|f| f.depth == depth)
            .map(|f| f.bits_per_pixel)
            .unwrap_or(0);
        if bpp != 32 || !(depth == 24 || depth == 32) {
            return Err(CaptureError::UnsupportedFormat(format!(
                "depth {depth} at {bpp} bits per pixel (only 24/32-bit depth in 32-bit pixels is supported)"
            )));
        }
        let visual_type = setup
            .roots
            .iter()
            .flat_map(|s| s.allowed_depths.iter())
            .flat_map(|d| d.visuals.iter())
            .find(|v| v.visual_id == visual);
        let (r, g, b) = visual_type
            .map(|v| (v.red_mask, v.green_mask, v.blue_mask))
            .unwrap_or((0xff0000, 0xff00, 0xff));
        let byte = |mask: u32| -> Result<usize, CaptureError> {
            let shift = mask.trailing_zeros();
            if mask.count_ones() != 8 || shift & 7 != 0 || mask >> shift != 0xff {
                return Err(CaptureError::UnsupportedFormat(format!(
                    "colour mask {mask:#x} is not one whole byte"
                )));
            }
            let b = (shift / 8) as usize;
            Ok(if self.image_order == ImageOrder::MSB_FIRST {
                3 - b
            } else {
                b
            })
        };
        Ok(PixelLayout {
            bytes_per_pixel: 4,
            r: byte(r)?,
            g: byte(g)?,
            b: byte(b)?,
        })
    }

    /// Grabs the captured area into this capture's buffer (shared memory or the plain reply).
    fn fetch(&mut self) -> Result<Grabbed, CaptureError> {
        match self.fetch_once() {
            // The window may have been resized after our last look (its ConfigureNotify not yet
            // read): GetImage then refuses the old rectangle. Re-read the size and try once more.
            Err(CaptureError::WindowUnavailable { .. }) if self.window.is_some() => {
                let geometry = self
                    .conn
                    .get_geometry(self.drawable)
                    .map_err(xerr)?
                    .reply()
                    .map_err(|_| CaptureError::WindowGone(self.drawable as u64))?;
                self.area.width = geometry.width as u32;
                self.area.height = geometry.height as u32;
                self.fetch_once()
            }
            other => other,
        }
    }

    fn fetch_once(&mut self) -> Result<Grabbed, CaptureError> {
        self.process_events()?;
        let area = self.area;
        if area.width == 0 || area.height == 0 {
            return Err(CaptureError::WindowUnavailable {
                id: self.drawable as u64,
                reason: "the window has zero size".into(),
            });
        }
        let size = area.width as usize * area.height as usize * 4;
        if self.uses_shm() {
            if let Err(e) = self.ensure_shm(size) {
                warn!(error = %e, "MIT-SHM segment could not be set up: falling back to plain GetImage");
                self.shm_available = false;
            }
        }
        let grabbed = if let (true, Some(seg)) = (self.uses_shm(), self.shm.as_ref()) {
            let reply = self
                .conn
                .shm_get_image(
                    self.drawable,
                    area.x as i16,
                    area.y as i16,
                    area.width as u16,
                    area.height as u16,
                    !0,
                    ImageFormat::Z_PIXMAP.into(),
                    seg.seg,
                    0,
                )
                .map_err(xerr)?
                .reply()
                .map_err(|e| self.map_get_image_error(e))?;
            Grabbed {
                width: area.width,
                height: area.height,
                layout: self.layout_for(reply.depth, reply.visual)?,
                in_shm: true,
            }
        } else {
            let reply = self
                .conn
                .get_image(
                    ImageFormat::Z_PIXMAP,
                    self.drawable,
                    area.x as i16,
                    area.y as i16,
                    area.width as u16,
                    area.height as u16,
                    !0,
                )
                .map_err(xerr)?
                .reply()
                .map_err(|e| self.map_get_image_error(e))?;
            let layout = self.layout_for(reply.depth, reply.visual)?;
            self.plain = reply.data;
            Grabbed {
                width: area.width,
                height: area.height,
                layout,
                in_shm: false,
            }
        };
        self.grabbed = Some(grabbed);
        Ok(grabbed)
    }

    /// Grabs and returns the raw 32-bit image (for benchmarks and tests).
    pub fn grab_raw(&mut self) -> Result<SourceImage<'_>, CaptureError> {
        let g = self.fetch()?;
        Ok(image_of(g, self.shm.as_ref(), &self.plain))
    }
}

fn image_of<'a>(g: Grabbed, shm: Option<&'a ShmSegment>, plain: &'a [u8]) -> SourceImage<'a> {
    let len = g.width as usize * g.height as usize * 4;
    let data: &[u8] = match (g.in_shm, shm) {
        // SAFETY: the server wrote `len` bytes (<= size) into the segment and finished (we
        // waited for the reply); it stays attached while `self` is borrowed.
        (true, Some(s)) => unsafe { std::slice::from_raw_parts(s.addr, len.min(s.size)) },
        _ => plain,
    };
    SourceImage {
        data,
        width: g.width,
        height: g.height,
        stride: g.width as usize * 4,
        layout: g.layout,
    }
}

impl ScreenSource for X11Capture {
    fn source_size(&self) -> (u32, u32) {
        (self.area.width, self.area.height)
    }

    fn grab(&mut self) -> Result<(), CaptureError> {
        self.fetch().map(|_| ())
    }

    fn convert_last(&mut self, out: &mut [u8], spec: &OutputSpec) -> Result<(), CaptureError> {
        let g = self.grabbed.ok_or_else(|| {
            CaptureError::InvalidSpec("convert_last before the first grab".into())
        })?;
        let image = image_of(g, self.shm.as_ref(), &self.plain);
        self.converter.convert(&image, out, spec)
    }

    fn describe(&self) -> String {
        let what = match &self.window {
            Some((id, title)) => format!("window {id:#x} {title:?}"),
            None => format!(
                "region {} of the {}x{} screen",
                self.area, self.screen_w, self.screen_h
            ),
        };
        let how = if self.uses_shm() {
            "MIT-SHM"
        } else {
            "GetImage"
        };
        format!("{what} on X display {:?} via {how}", self.display)
    }
}

impl Drop for X11Capture {
    fn drop(&mut self) {
        self.drop_shm();
    }
}
