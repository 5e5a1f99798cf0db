//! Windows backend: GDI `BitBlt` from the window's (or the screen's) device context into a
//! 32-bit top-down DIB section that is reused every grab (BGRX, like X11).
//!
//! **Not built or tested by this project's CI** (Linux only, no Windows target installed): it is
//! written against the windows-sys 0.59 signatures and the Win32 documentation. Known limits:
//! a game in *exclusive* fullscreen (DirectX) gives black frames through GDI — run GTA V in
//! borderless or windowed mode (the classic pygta5 set-up did the same); a minimised window
//! cannot be captured. A DXGI Desktop Duplication backend would lift the first limit.

use std::ffi::c_void;
use std::ptr::null_mut;

use windows_sys::Win32::Foundation::{BOOL, HWND, LPARAM, RECT};
use windows_sys::Win32::Graphics::Gdi::{
    BitBlt, CreateCompatibleDC, CreateDIBSection, DeleteDC, DeleteObject, GetDC, ReleaseDC,
    SelectObject, BITMAPINFO, BITMAPINFOHEADER, BI_RGB, CAPTUREBLT, DIB_RGB_COLORS, HBITMAP, HDC,
    HGDIOBJ, SRCCOPY,
};
use windows_sys::Win32::UI::WindowsAndMessaging::{
    EnumWindows, GetClientRect, GetSystemMetrics, GetWindowTextLengthW, GetWindowTextW, IsIconic,
    IsWindow, IsWindowVisible, SM_CXVIRTUALSCREEN, SM_CYVIRTUALSCREEN, SM_XVIRTUALSCREEN,
    SM_YVIRTUALSCREEN,
};

use crate::convert::{Converter, PixelLayout, SourceImage};
use crate::{pick_window, CaptureError, OutputSpec, Rect, ScreenSource, Target};

fn last_error(call: &'static str) -> CaptureError {
    CaptureError::Windows {
        call,
        detail: std::io::Error::last_os_error().to_string(),
    }
}

fn window_title(hwnd: HWND) -> String {
    // SAFETY: plain Win32 calls on a window handle; the buffer is sized from the length.
    unsafe {
        let len = GetWindowTextLengthW(hwnd);
        if len <= 0 {
            return String::new();
        }
        let mut buf = vec![0u16; len as usize + 1];
        let n = GetWindowTextW(hwnd, buf.as_mut_ptr(), buf.len() as i32);
        String::from_utf16_lossy(&buf[..n.max(0) as usize])
    }
}

unsafe extern "system" fn collect_window(hwnd: HWND, lparam: LPARAM) -> BOOL {
    // SAFETY: lparam is the &mut Vec passed by list_windows for the duration of EnumWindows.
    let out = unsafe { &mut *(lparam as *mut Vec<(u64, String)>) };
    // SAFETY: hwnd comes from EnumWindows.
    if unsafe { IsWindowVisible(hwnd) } != 0 {
        let title = window_title(hwnd);
        if !title.is_empty() {
            out.push((hwnd as usize as u64, title));
        }
    }
    1
}

/// Visible top-level windows with a title.
pub fn list_windows() -> Result<Vec<(u64, String)>, CaptureError> {
    let mut out: Vec<(u64, String)> = Vec::new();
    // SAFETY: the callback only runs during this call and only touches `out`.
    let ok = unsafe { EnumWindows(Some(collect_window), &mut out as *mut _ as LPARAM) };
    if ok == 0 {
        return Err(last_error("EnumWindows"));
    }
    Ok(out)
}

/// Captures a window's client area or a region of the (virtual) screen with GDI.
pub struct GdiCapture {
    /// Null for the screen.
    hwnd: HWND,
    title: String,
    /// For the screen: the region in virtual-screen coordinates relative to its top-left;
    /// for a window: the client area (origin 0,0).
    area: Rect,
    /// Offset of the virtual screen's top-left in screen-DC coordinates.
    origin: (i32, i32),
    mem_dc: HDC,
    dib: HBITMAP,
    previous: HGDIOBJ,
    bits: *mut u8,
    dib_size: (u32, u32),
    /// Size of the last successful grab.
    grabbed: Option<(u32, u32)>,
    converter: Converter,
}

// SAFETY: the GDI objects are owned by this value and used only through `&mut self`.
unsafe impl Send for GdiCapture {}

impl GdiCapture {
    pub fn open(target: &Target) -> Result<Self, CaptureError> {
        // SAFETY: GetSystemMetrics has no preconditions.
        let (vx, vy, vw, vh) = unsafe {
            (
                GetSystemMetrics(SM_XVIRTUALSCREEN),
                GetSystemMetrics(SM_YVIRTUALSCREEN),
                GetSystemMetrics(SM_CXVIRTUALSCREEN).max(0) as u32,
                GetSystemMetrics(SM_CYVIRTUALSCREEN).max(0) as u32,
            )
        };
        let mut capture = Self {
            hwnd: null_mut(),
            title: String::new(),
            area: Rect {
                x: 0,
                y: 0,
                width: vw,
                height: vh,
            },
            origin: (vx, vy),
            mem_dc: null_mut(),
            dib: null_mut(),
            previous: null_mut(),
            bits: null_mut(),
            dib_size: (0, 0),
            grabbed: None,
            converter: Converter::new(),
        };
        match target {
            Target::Screen => {}
            Target::Region(r) => {
                if r.x as u64 + r.width as u64 > vw as u64
                    || r.y as u64 + r.height as u64 > vh as u64
                {
                    return Err(CaptureError::RegionOffScreen {
                        region: *r,
                        screen_width: vw,
                        screen_height: vh,
                    });
                }
                capture.area = *r;
            }
            Target::Window(title) => {
                let windows = list_windows()?;
                let id = pick_window(title, &windows)?;
                capture.hwnd = id as usize as HWND;
                capture.title = window_title(capture.hwnd);
                capture.area = capture.client_area()?;
            }
            Target::WindowId(id) => {
                capture.hwnd = *id as usize as HWND;
                // SAFETY: IsWindow accepts any value.
                if unsafe { IsWindow(capture.hwnd) } == 0 {
                    return Err(CaptureError::WindowGone(*id));
                }
                capture.title = window_title(capture.hwnd);
                capture.area = capture.client_area()?;
            }
        }
        Ok(capture)
    }

    fn client_area(&self) -> Result<Rect, CaptureError> {
        let id = self.hwnd as usize as u64;
        // SAFETY: plain queries on a window handle.
        unsafe {
            if IsWindow(self.hwnd) == 0 {
                return Err(CaptureError::WindowGone(id));
            }
            if IsIconic(self.hwnd) != 0 {
                return Err(CaptureError::WindowUnavailable {
                    id,
                    reason: "the window is minimised".into(),
                });
            }
            let mut rect = RECT {
                left: 0,
                top: 0,
                right: 0,
                bottom: 0,
            };
            if GetClientRect(self.hwnd, &mut rect) == 0 {
                return Err(last_error("GetClientRect"));
            }
            Ok(Rect {
                x: 0,
                y: 0,
                width: (rect.right - rect.left).max(0) as u32,
                height: (rect.bottom - rect.top).max(0) as u32,
            })
        }
    }

    fn free_dib(&mut self) {
        // SAFETY: the objects were created by ensure_dib and are released once.
        unsafe {
            if !self.mem_dc.is_null() {
                if !self.previous.is_null() {
                    SelectObject(self.mem_dc, self.previous);
                }
                DeleteDC(self.mem_dc);
            }
            if !self.dib.is_null() {
                DeleteObject(self.dib as HGDIOBJ);
            }
        }
        self.mem_dc = null_mut();
        self.dib = null_mut();
        self.previous = null_mut();
        self.bits = null_mut();
        self.dib_size = (0, 0);
    }

    fn ensure_dib(&mut self, src_dc: HDC, width: u32, height: u32) -> Result<(), CaptureError> {
        if self.dib_size == (width, height) && !self.bits.is_null() {
            return Ok(());
        }
        self.free_dib();
        let info = BITMAPINFO {
            bmiHeader: BITMAPINFOHEADER {
                biSize: std::mem::size_of::<BITMAPINFOHEADER>() as u32,
                biWidth: width as i32,
                // Negative height: top-down rows, like X11 and our frames.
                biHeight: -(height as i32),
                biPlanes: 1,
                biBitCount: 32,
                biCompression: BI_RGB,
                biSizeImage: 0,
                biXPelsPerMeter: 0,
                biYPelsPerMeter: 0,
                biClrUsed: 0,
                biClrImportant: 0,
            },
            bmiColors: [unsafe { std::mem::zeroed() }],
        };
        // SAFETY: Win32 GDI object creation; every result is checked.
        unsafe {
            self.mem_dc = CreateCompatibleDC(src_dc);
            if self.mem_dc.is_null() {
                return Err(last_error("CreateCompatibleDC"));
            }
            let mut bits: *mut c_void = null_mut();
            self.dib = CreateDIBSection(src_dc, &info, DIB_RGB_COLORS, &mut bits, null_mut(), 0);
            if self.dib.is_null() || bits.is_null() {
                let e = last_error("CreateDIBSection");
                self.free_dib();
                return Err(e);
            }
            self.previous = SelectObject(self.mem_dc, self.dib as HGDIOBJ);
            self.bits = bits as *mut u8;
        }
        self.dib_size = (width, height);
        Ok(())
    }
}

impl ScreenSource for GdiCapture {
    fn source_size(&self) -> (u32, u32) {
        (self.area.width, self.area.height)
    }

    fn grab(&mut self) -> Result<(), CaptureError> {
        if !self.hwnd.is_null() {
            self.area = self.client_area()?;
        }
        let (w, h) = (self.area.width, self.area.height);
        if w == 0 || h == 0 {
            return Err(CaptureError::WindowUnavailable {
                id: self.hwnd as usize as u64,
                reason: "the capture area has zero size".into(),
            });
        }
        self.grabbed = None;
        // SAFETY: the DC is released below on every path; BitBlt writes w*h*4 bytes into the DIB.
        unsafe {
            let src_dc = GetDC(self.hwnd);
            if src_dc.is_null() {
                return Err(last_error("GetDC"));
            }
            let result = self.ensure_dib(src_dc, w, h).and_then(|()| {
                let (sx, sy) = if self.hwnd.is_null() {
                    (
                        self.origin.0 + self.area.x as i32,
                        self.origin.1 + self.area.y as i32,
                    )
                } else {
                    (0, 0)
                };
                let rop = SRCCOPY | CAPTUREBLT;
                if BitBlt(self.mem_dc, 0, 0, w as i32, h as i32, src_dc, sx, sy, rop) == 0 {
                    return Err(last_error("BitBlt"));
                }
                Ok(())
            });
            ReleaseDC(self.hwnd, src_dc);
            result?;
        }
        self.grabbed = Some((w, h));
        Ok(())
    }

    fn convert_last(&mut self, out: &mut [u8], spec: &OutputSpec) -> Result<(), CaptureError> {
        let (w, h) = self.grabbed.ok_or_else(|| {
            CaptureError::InvalidSpec("convert_last before the first grab".into())
        })?;
        if self.bits.is_null() || self.dib_size != (w, h) {
            return Err(CaptureError::InvalidSpec("no grabbed image".into()));
        }
        // SAFETY: the DIB section holds w*h*4 bytes and lives until free_dib (&mut self).
        let data = unsafe { std::slice::from_raw_parts(self.bits, w as usize * h as usize * 4) };
        let image = SourceImage {
            data,
            width: w,
            height: h,
            stride: w as usize * 4,
            layout: PixelLayout::BGRX,
        };
        self.converter.convert(&image, out, spec)
    }

    fn describe(&self) -> String {
        if self.hwnd.is_null() {
            format!("region {} of the screen via GDI BitBlt", self.area)
        } else {
            format!(
                "window {:#x} {:?} via GDI BitBlt",
                self.hwnd as usize, self.title
            )
        }
    }
}

impl Drop for GdiCapture {
    fn drop(&mut self) {
        self.free_dib();
    }
}
