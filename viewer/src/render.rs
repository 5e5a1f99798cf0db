//! Draws the overlay: the camera image scaled up, brake-proc's detected boxes (in-lane ones
//! highlighted) and ego-lane region, the steering needle and bar, the brake decision, the
//! actuator mode and held keys, and per-stream rates/latencies.
//!
//! Pure code (no window, no IPC) so tests and `--headless --snapshot` share it with the window.

use schemas::{
    keys, ActuatorMode, ActuatorState, BrakeCommand, BrakeMode, CommandStatus, DetectedBox,
    DetectionList, SteerCommand,
};

use crate::font;

pub const BACKGROUND: u32 = 0x101010;
pub const PANEL: u32 = 0x202020;
pub const TEXT: u32 = 0xE0E0E0;
pub const DIM: u32 = 0x808080;
pub const LANE: u32 = 0x00FF00;
/// A detected vehicle outside the ego lane.
pub const BOX: u32 = 0x30A0FF;
/// A detected vehicle in the ego lane (the ones the brake decision looks at).
pub const BOX_IN_LANE: u32 = 0xFF30FF;
/// Line width of the boxes.
pub const BOX_THICKNESS: usize = 2;
pub const NEEDLE: u32 = 0xFFD000;
pub const BAR_FILL: u32 = 0x00C8FF;
pub const BAR_BACK: u32 = 0x404040;
pub const BRAKE_ON: u32 = 0xFF2020;
pub const OK: u32 = 0x40E040;
pub const WARN: u32 = 0xFFB000;
pub const KEY_HELD: u32 = 0xFFD000;
pub const KEY_IDLE: u32 = 0x505050;

/// Font scale of the panel text.
pub const TEXT_SCALE: usize = 2;
/// Panel lines below the image.
pub const PANEL_LINES: usize = 7;
/// Thickness of the red border drawn round the image while braking.
pub const BRAKE_BORDER: usize = 4;

/// The ego-lane trapezoid in normalised image coordinates (x left→right, y top→bottom), with
/// the same fields and defaults as brake-proc's `LaneRegion`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lane {
    pub top_y: f32,
    pub top_left_x: f32,
    pub top_right_x: f32,
    pub bottom_y: f32,
    pub bottom_left_x: f32,
    pub bottom_right_x: f32,
}

impl Default for Lane {
    fn default() -> Self {
        Self {
            top_y: 0.45,
            top_left_x: 0.45,
            top_right_x: 0.55,
            bottom_y: 1.0,
            bottom_left_x: 0.1,
            bottom_right_x: 0.9,
        }
    }
}

impl std::str::FromStr for Lane {
    type Err = String;

    /// `TOP_Y,TOP_LEFT_X,TOP_RIGHT_X,BOTTOM_Y,BOTTOM_LEFT_X,BOTTOM_RIGHT_X`, each in [0, 1].
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let v: Vec<f32> = s
            .split(',')
            .map(|p| p.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("lane {s:?}: expected 6 numbers TOP_Y,TOP_LEFT_X,TOP_RIGHT_X,BOTTOM_Y,BOTTOM_LEFT_X,BOTTOM_RIGHT_X"))?;
        if v.len() != 6 {
            return Err(format!("lane {s:?}: {} numbers instead of 6", v.len()));
        }
        if v.iter().any(|x| !(0.0..=1.0).contains(x)) {
            return Err(format!(
                "lane {s:?}: every value must be a normalised coordinate in [0, 1]"
            ));
        }
        if v[0] >= v[3] || v[1] >= v[2] || v[4] >= v[5] {
            return Err(format!(
                "lane {s:?}: top must be above bottom and left of right"
            ));
        }
        Ok(Lane {
            top_y: v[0],
            top_left_x: v[1],
            top_right_x: v[2],
            bottom_y: v[3],
            bottom_left_x: v[4],
            bottom_right_x: v[5],
        })
    }
}

/// An RGB8 copy of the newest frame.
#[derive(Debug, Clone)]
pub struct FrameView {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    pub seq: u64,
}

impl FrameView {
    /// Copies gray8 or rgb8 pixels into RGB8.
    pub fn from_pixels(
        width: usize,
        height: usize,
        format: schemas::PixelFormat,
        pixels: &[u8],
        seq: u64,
    ) -> Self {
        let rgb = match format {
            schemas::PixelFormat::Rgb8 => pixels[..width * height * 3].to_vec(),
            schemas::PixelFormat::Gray8 => pixels[..width * height]
                .iter()
                .flat_map(|&g| [g, g, g])
                .collect(),
        };
        Self {
            width,
            height,
            rgb,
            seq,
        }
    }
}

/// Everything the overlay shows.
#[derive(Debug, Default, Clone)]
pub struct View {
    pub frame: Option<FrameView>,
    pub steer: Option<SteerCommand>,
    pub brake: Option<BrakeCommand>,
    pub actuator: Option<ActuatorState>,
    /// brake-proc's boxes of its latest frame and the lane polygon it used.
    pub detections: Option<DetectionList>,
    /// Stream statistics lines, pre-formatted with their colour.
    pub stats: Vec<(String, u32)>,
}

/// Where things are, for a frame of `frame_w` x `frame_h` shown at `scale`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub scale: usize,
    pub image_w: usize,
    pub image_h: usize,
    pub width: usize,
    pub height: usize,
    /// The steering bar: x, y, width, height.
    pub bar: (usize, usize, usize, usize),
    /// Top of the first text line.
    pub text_y: usize,
    /// Left edge of the first key cap and a cap's size.
    pub keys_x: usize,
    pub key_size: usize,
}

impl Layout {
    pub fn new(frame_w: usize, frame_h: usize, scale: usize) -> Self {
        let image_w = frame_w * scale;
        let image_h = frame_h * scale;
        let width = image_w.max(640);
        let bar = (8, image_h + 6, width - 16, 10);
        let text_y = image_h + 22;
        let height = text_y + PANEL_LINES * font::line_height(TEXT_SCALE) + 4;
        let key_size = 22;
        let keys_x = width - 8 - 5 * (key_size + 4);
        Self {
            scale,
            image_w,
            image_h,
            width,
            height,
            bar,
            text_y,
            keys_x,
            key_size,
        }
    }

    /// Text line `i`'s top y.
    pub fn line_y(&self, i: usize) -> usize {
        self.text_y + i * font::line_height(TEXT_SCALE)
    }

    /// Canvas position of a normalised image point (x 0..1 left→right, y 0..1 top→bottom).
    pub fn norm_to_image(&self, x: f32, y: f32) -> (f32, f32) {
        (
            x.clamp(0.0, 1.0) * (self.image_w as f32 - 1.0),
            y.clamp(0.0, 1.0) * (self.image_h as f32 - 1.0),
        )
    }

    /// The outline rectangle `(x, y, w, h)` a detected box is drawn with.
    pub fn box_rect(&self, b: &DetectedBox) -> (usize, usize, usize, usize) {
        let (x0, y0) = self.norm_to_image(b.x0.min(b.x1), b.y0.min(b.y1));
        let (x1, y1) = self.norm_to_image(b.x0.max(b.x1), b.y0.max(b.y1));
        let (x0, y0) = (x0.round() as usize, y0.round() as usize);
        let (x1, y1) = (x1.round() as usize, y1.round() as usize);
        (
            x0,
            y0,
            (x1 - x0 + 1).max(BOX_THICKNESS),
            (y1 - y0 + 1).max(BOX_THICKNESS),
        )
    }

    /// Centre pixel of the scaled-up source pixel (x, y).
    pub fn image_pixel(&self, x: usize, y: usize) -> (usize, usize) {
        (
            x * self.scale + self.scale / 2,
            y * self.scale + self.scale / 2,
        )
    }
}

/// A 0RGB pixel buffer (minifb's format).
#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u32>,
}

impl Canvas {
    pub fn new(width: usize, height: usize, colour: u32) -> Self {
        Self {
            width,
            height,
            pixels: vec![colour; width * height],
        }
    }

    pub fn get(&self, x: usize, y: usize) -> Option<u32> {
        (x < self.width && y < self.height).then(|| self.pixels[y * self.width + x])
    }

    #[inline]
    pub fn put(&mut self, x: i64, y: i64, colour: u32) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            self.pixels[y as usize * self.width + x as usize] = colour;
        }
    }

    pub fn fill_rect(&mut self, x: usize, y: usize, w: usize, h: usize, colour: u32) {
        for yy in y..(y + h).min(self.height) {
            for xx in x..(x + w).min(self.width) {
                self.pixels[yy * self.width + xx] = colour;
            }
        }
    }

    pub fn rect_outline(&mut self, x: usize, y: usize, w: usize, h: usize, t: usize, colour: u32) {
        self.fill_rect(x, y, w, t, colour);
        self.fill_rect(x, (y + h).saturating_sub(t), w, t, colour);
        self.fill_rect(x, y, t, h, colour);
        self.fill_rect((x + w).saturating_sub(t), y, t, h, colour);
    }

    /// A line `thickness` pixels wide (square brush), clipped to the canvas.
    pub fn line(
        &mut self,
        (x0, y0): (f32, f32),
        (x1, y1): (f32, f32),
        thickness: i64,
        colour: u32,
    ) {
        let steps = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as i64;
        let half = thickness / 2;
        for i in 0..=steps {
            let t = i as f32 / steps as f32;
            let x = (x0 + t * (x1 - x0)).round() as i64;
            let y = (y0 + t * (y1 - y0)).round() as i64;
            for dy in -half..thickness - half {
                for dx in -half..thickness - half {
                    self.put(x + dx, y + dy, colour);
                }
            }
        }
    }

    pub fn text(&mut self, text: &str, x: usize, y: usize, colour: u32) {
        self.text_scaled(text, x, y, TEXT_SCALE, colour);
    }

    /// Text at font scale `scale` (1 = the smallest).
    pub fn text_scaled(&mut self, text: &str, x: usize, y: usize, scale: usize, colour: u32) {
        let max_chars = self.width.saturating_sub(x) / font::cell_width(scale);
        let clipped: String = text.chars().take(max_chars).collect();
        let width = self.width;
        let height = self.height;
        let pixels = &mut self.pixels;
        font::render(&clipped, x, y, scale, |px, py| {
            if px < width && py < height {
                pixels[py * width + px] = colour;
            }
        });
    }

    /// RGB8 bytes (for PNG and GIF).
    pub fn to_rgb(&self) -> Vec<u8> {
        self.pixels
            .iter()
            .flat_map(|p| [(p >> 16) as u8, (p >> 8) as u8, *p as u8])
            .collect()
    }
}

fn fmt_metres(v: f32) -> String {
    if v.is_finite() {
        format!("{v:.1}M")
    } else {
        "--".into()
    }
}

fn fmt_seconds(v: f32) -> String {
    if v.is_finite() {
        format!("{v:.1}S")
    } else {
        "INF".into()
    }
}

/// Renders `view`; without a frame yet, a 160x120 placeholder says what it waits for.
pub fn render(view: &View, scale: usize, lane: Option<&Lane>) -> Canvas {
    let (fw, fh) = view
        .frame
        .as_ref()
        .map(|f| (f.width, f.height))
        .unwrap_or((160, 120));
    let layout = Layout::new(fw, fh, scale);
    let mut c = Canvas::new(layout.width, layout.height, BACKGROUND);

    // Camera image, nearest-neighbour upscaled.
    match &view.frame {
        Some(f) => {
            for y in 0..layout.image_h {
                let sy = y / scale;
                let row = &f.rgb[sy * f.width * 3..(sy + 1) * f.width * 3];
                let out = &mut c.pixels[y * layout.width..y * layout.width + layout.image_w];
                for (x, px) in out.iter_mut().enumerate() {
                    let i = (x / scale) * 3;
                    *px = (row[i] as u32) << 16 | (row[i + 1] as u32) << 8 | row[i + 2] as u32;
                }
            }
        }
        None => c.text("WAITING FOR FRAMES", 16, layout.image_h / 2 - 8, DIM),
    }
    let (iw, ih) = (layout.image_w as f32, layout.image_h as f32);

    // Ego lane: the polygon brake-proc used when its detections arrive, else the configured one.
    if let Some(l) = lane {
        let corners = match &view.detections {
            Some(d) if polygon_is_set(&d.lane_polygon) => d.lane_polygon,
            _ => schemas::trapezoid_outline(
                [l.bottom_left_x, l.bottom_y],
                [l.top_left_x, l.top_y],
                [l.top_right_x, l.top_y],
                [l.bottom_right_x, l.bottom_y],
            ),
        };
        let p: Vec<(f32, f32)> = corners
            .iter()
            .map(|[x, y]| layout.norm_to_image(*x, *y))
            .collect();
        for i in 0..p.len() {
            c.line(p[i], p[(i + 1) % p.len()], 2, LANE);
        }
    }

    // Detected vehicles: outlines, in-lane ones highlighted, with score and distance.
    if let Some(d) = &view.detections {
        for b in d.boxes() {
            let colour = if b.in_lane != 0 { BOX_IN_LANE } else { BOX };
            let (x, y, w, h) = layout.box_rect(b);
            c.rect_outline(x, y, w, h, BOX_THICKNESS, colour);
            let label = if b.distance_m.is_finite() {
                format!("{:.2} {:.0}M", b.score, b.distance_m)
            } else {
                format!("{:.2}", b.score)
            };
            let ly = y.checked_sub(font::line_height(1)).unwrap_or(y + h + 1);
            c.text_scaled(&label, x, ly, 1, colour);
        }
    }

    // Steering needle from the bottom centre (full lock = 60 degrees) and the bar under the image.
    let bar = layout.bar;
    c.fill_rect(bar.0, bar.1, bar.2, bar.3, BAR_BACK);
    let centre_x = bar.0 + bar.2 / 2;
    if let Some(s) = &view.steer {
        if s.status == CommandStatus::Valid && s.angle.is_finite() {
            let a = s.angle.clamp(-1.0, 1.0);
            let theta = a * std::f32::consts::FRAC_PI_3;
            let len = ih * 0.35;
            let base = (iw / 2.0, ih - 1.0);
            c.line(
                base,
                (base.0 + len * theta.sin(), base.1 - len * theta.cos()),
                3,
                NEEDLE,
            );
            let reach = (a.abs() * (bar.2 / 2) as f32).round() as usize;
            let x0 = if a >= 0.0 { centre_x } else { centre_x - reach };
            c.fill_rect(x0, bar.1, reach, bar.3, BAR_FILL);
        }
    }
    c.fill_rect(centre_x - 1, bar.1 - 2, 2, bar.3 + 4, TEXT);

    // Brake: a red border round the image.
    let braking = view
        .brake
        .as_ref()
        .is_some_and(|b| b.status == CommandStatus::Valid && b.brake >= 0.5);
    if braking {
        c.rect_outline(0, 0, layout.image_w, layout.image_h, BRAKE_BORDER, BRAKE_ON);
    }

    // Text panel.
    let x = 8;
    let line = |i: usize| layout.line_y(i);
    match &view.steer {
        Some(s) if s.status == CommandStatus::Valid => c.text(
            &format!(
                "STEER {:+.3}  INF {:.1}MS  {}",
                s.angle,
                s.inference_us as f32 / 1000.0,
                s.model_name
            ),
            x,
            line(0),
            TEXT,
        ),
        Some(_) => c.text("STEER INVALID (NAN MODEL OUTPUT)", x, line(0), WARN),
        None => c.text("STEER --  (NO STEER-PROC YET)", x, line(0), DIM),
    }
    match &view.brake {
        Some(b) if b.status == CommandStatus::Valid => {
            let colour = if braking { BRAKE_ON } else { OK };
            let word = if braking { "BRAKE" } else { "NO BRAKE" };
            c.text(
                &format!(
                    "{word} {:.2}  DIST {}  TTC {}",
                    b.brake,
                    fmt_metres(b.nearest_distance_m),
                    fmt_seconds(b.ttc_s)
                ),
                x,
                line(1),
                colour,
            );
            let mode = match b.mode {
                BrakeMode::Paper => "PAPER",
                BrakeMode::Geometric => "GEOMETRIC",
            };
            c.text(
                &format!(
                    "CONF {:.2}  DET {}  IN LANE {}  {mode}  INF {:.1}MS",
                    b.confidence,
                    b.detections,
                    b.in_lane,
                    b.inference_us as f32 / 1000.0
                ),
                x,
                line(2),
                TEXT,
            );
        }
        Some(_) => c.text("BRAKE INVALID (NAN MODEL OUTPUT)", x, line(1), WARN),
        None => c.text("BRAKE --  (NO BRAKE-PROC YET)", x, line(1), DIM),
    }
    let held = view.actuator.as_ref().map_or(0, |a| a.keys_held);
    match &view.actuator {
        Some(a) => {
            let colour = match a.mode {
                ActuatorMode::Normal => OK,
                ActuatorMode::Degraded => WARN,
                ActuatorMode::Failsafe => BRAKE_ON,
            };
            let names = keys::names(a.keys_held);
            c.text(
                &format!(
                    "ACTUATOR {}  KEYS {}",
                    a.mode.name(),
                    if names.is_empty() { "-" } else { &names }
                ),
                x,
                line(3),
                colour,
            );
            c.text(a.reason.as_str(), x, line(4), DIM);
        }
        None => c.text("ACTUATOR --  (NO ACTUATOR YET)", x, line(3), DIM),
    }
    for (i, (text, colour)) in view.stats.iter().take(PANEL_LINES - 5).enumerate() {
        c.text(text, x, line(5 + i), *colour);
    }

    // Key caps W A S D space at the right of the actuator line.
    let ky = line(3) - 4;
    for (i, (bit, label)) in [
        (keys::W, "W"),
        (keys::A, "A"),
        (keys::S, "S"),
        (keys::D, "D"),
        (keys::SPACE, "_"),
    ]
    .into_iter()
    .enumerate()
    {
        let kx = layout.keys_x + i * (layout.key_size + 4);
        let on = held & bit != 0;
        c.fill_rect(
            kx,
            ky,
            layout.key_size,
            layout.key_size,
            if on { KEY_HELD } else { KEY_IDLE },
        );
        c.text(label, kx + 6, ky + 4, if on { 0x000000 } else { TEXT });
    }
    c
}

/// Whether a lane polygon carries a region (an all-zero one is "none").
fn polygon_is_set(p: &[[f32; 2]]) -> bool {
    p.iter().flatten().any(|v| *v != 0.0) && p.iter().flatten().all(|v| v.is_finite())
}

/// One fixed 256-colour palette for GIFs: a 6x6x6 colour cube and 40 greys (no per-frame
/// quantisation, so recording keeps up with the stream).
pub fn gif_palette() -> Vec<u8> {
    let mut p = Vec::with_capacity(768);
    for r in 0..6u32 {
        for g in 0..6u32 {
            for b in 0..6u32 {
                p.extend_from_slice(&[(r * 51) as u8, (g * 51) as u8, (b * 51) as u8]);
            }
        }
    }
    for i in 0..40u32 {
        let v = (i * 255 / 39) as u8;
        p.extend_from_slice(&[v, v, v]);
    }
    p
}

/// Index of the palette colour nearest to a 0RGB pixel.
pub fn gif_index(px: u32) -> u8 {
    let (r, g, b) = ((px >> 16) & 0xff, (px >> 8) & 0xff, px & 0xff);
    let (max, min) = (r.max(g).max(b), r.min(g).min(b));
    if max - min < 24 {
        let v = (r + g + b) / 3;
        return 216 + ((v * 39 + 127) / 255) as u8;
    }
    let q = |v: u32| (v * 5 + 127) / 255;
    (q(r) * 36 + q(g) * 6 + q(b)) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: usize, h: usize, value: u8) -> FrameView {
        FrameView::from_pixels(w, h, schemas::PixelFormat::Gray8, &vec![value; w * h], 0)
    }

    #[test]
    fn lane_parses_like_brake_proc_defaults() {
        assert_eq!(
            "0.45,0.45,0.55,1.0,0.1,0.9".parse::<Lane>(),
            Ok(Lane::default())
        );
        assert!("0.5,0.4".parse::<Lane>().unwrap_err().contains("2 numbers"));
        assert!("0.9,0.45,0.55,0.5,0.1,0.9".parse::<Lane>().is_err());
        assert!("0.45,0.45,0.55,1.5,0.1,0.9".parse::<Lane>().is_err());
    }

    #[test]
    fn image_lane_bar_brake_and_keys_land_where_the_layout_says() {
        let mut steer = SteerCommand::new();
        steer.angle = 0.5;
        let mut brake = BrakeCommand::new();
        brake.brake = 1.0;
        brake.nearest_distance_m = 12.5;
        brake.ttc_s = 2.0;
        let mut act = ActuatorState::new();
        act.keys_held = keys::W | keys::D;
        let view = View {
            frame: Some(frame(160, 120, 100)),
            steer: Some(steer),
            brake: Some(brake),
            actuator: Some(act),
            detections: None,
            stats: vec![("FRAMES 30.0HZ".into(), TEXT)],
        };
        let c = render(&view, 4, Some(&Lane::default()));
        let l = Layout::new(160, 120, 4);
        assert_eq!((c.width, c.height), (l.width, l.height));
        let (x, y) = l.image_pixel(20, 20);
        assert_eq!(c.get(x, y), Some(0x646464));
        assert_eq!(c.get(1, 1), Some(BRAKE_ON));
        // Left lane edge half-way down.
        let lx = ((0.45 + 0.1) / 2.0 * (l.image_w - 1) as f32) as usize;
        let ly = ((0.45 + 1.0) / 2.0 * (l.image_h - 1) as f32) as usize;
        let near =
            (lx - 2..=lx + 2).any(|xx| (ly - 2..=ly + 2).any(|yy| c.get(xx, yy) == Some(LANE)));
        assert!(near, "no lane pixel near ({lx}, {ly})");
        let centre = l.bar.0 + l.bar.2 / 2;
        assert_eq!(c.get(centre + l.bar.2 / 8, l.bar.1 + 5), Some(BAR_FILL));
        assert_eq!(c.get(centre - l.bar.2 / 8, l.bar.1 + 5), Some(BAR_BACK));
        let ky = l.line_y(3) - 4 + 1;
        assert_eq!(c.get(l.keys_x + 1, ky), Some(KEY_HELD)); // W
        assert_eq!(c.get(l.keys_x + (l.key_size + 4) + 1, ky), Some(KEY_IDLE)); // A
    }

    #[test]
    fn boxes_and_the_lists_lane_are_drawn() {
        let mut list = DetectionList {
            count: 2,
            ..DetectionList::default()
        };
        list.boxes[0] = DetectedBox {
            x0: 0.4,
            y0: 0.5,
            x1: 0.6,
            y1: 0.7,
            score: 0.9,
            class: 1,
            in_lane: 1,
            distance_m: 12.0,
        };
        list.boxes[1] = DetectedBox {
            x0: 0.05,
            y0: 0.5,
            x1: 0.2,
            y1: 0.6,
            score: 0.7,
            class: 2,
            in_lane: 0,
            distance_m: f32::NAN,
        };
        // A lane polygon other than the configured one: the list's wins.
        list.lane_polygon =
            schemas::trapezoid_outline([0.2, 1.0], [0.48, 0.4], [0.52, 0.4], [0.8, 1.0]);
        let view = View {
            frame: Some(frame(160, 120, 100)),
            detections: Some(list),
            ..View::default()
        };
        let c = render(&view, 4, Some(&Lane::default()));
        let l = Layout::new(160, 120, 4);
        let (x, y, w, h) = l.box_rect(&list.boxes[0]);
        assert_eq!(c.get(x, y + h / 2), Some(BOX_IN_LANE));
        assert_eq!(c.get(x + w - 1, y + h / 2), Some(BOX_IN_LANE));
        assert_eq!(
            c.get(x + w / 2, y + h / 2),
            Some(0x646464),
            "inside stays image"
        );
        let (x, y, _, h) = l.box_rect(&list.boxes[1]);
        assert_eq!(c.get(x + 1, y + h / 2), Some(BOX));
        // The list's lane top edge at y 0.4, not the configured 0.45.
        let (tx, ty) = l.norm_to_image(0.5, 0.4);
        assert_eq!(c.get(tx as usize, ty as usize), Some(LANE));
    }

    #[test]
    fn renders_without_anything() {
        let c = render(&View::default(), 2, None);
        assert_eq!(c.width, 640);
        assert!(c.pixels.contains(&DIM));
    }

    #[test]
    fn gif_palette_covers_greys_and_colours() {
        let p = gif_palette();
        assert_eq!(p.len(), 768);
        let i = gif_index(0x646464) as usize;
        assert!((p[i * 3] as i32 - 100).abs() <= 4);
        let i = gif_index(BRAKE_ON) as usize;
        assert_eq!(&p[i * 3..i * 3 + 3], &[255, 51, 51]);
    }
}
