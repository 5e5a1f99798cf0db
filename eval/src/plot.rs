//! PNG charts drawn with `image` and the project's bitmap font (no plotting dependency):
//! autonomy per condition per model against the paper, and lateral offset over time.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::report::{paper_figure, PAPER_TABLE_IV};
use crate::results::SessionResult;

const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const BLACK: Rgb<u8> = Rgb([20, 20, 20]);
const GRID: Rgb<u8> = Rgb([220, 220, 220]);
const RED: Rgb<u8> = Rgb([200, 40, 40]);
/// One colour per model, in first-seen order.
const PALETTE: [Rgb<u8>; 4] = [
    Rgb([60, 110, 200]),
    Rgb([235, 140, 40]),
    Rgb([70, 160, 90]),
    Rgb([150, 80, 170]),
];

#[derive(Debug, thiserror::Error)]
#[error("cannot write the plot {path}: {detail}")]
pub struct PlotError {
    pub path: String,
    pub detail: String,
}

fn save(img: &RgbImage, path: &Path) -> Result<(), PlotError> {
    img.save(path).map_err(|e| PlotError {
        path: path.display().to_string(),
        detail: e.to_string(),
    })
}

fn text(img: &mut RgbImage, s: &str, x: i64, y: i64, scale: usize, color: Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    if x < 0 || y < 0 {
        return;
    }
    viewer::font::render(s, x as usize, y as usize, scale, |px, py| {
        if (px as i64) < w && (py as i64) < h {
            img.put_pixel(px as u32, py as u32, color);
        }
    });
}

fn text_width(s: &str, scale: usize) -> i64 {
    (s.chars().count() * viewer::font::cell_width(scale)) as i64
}

fn rect(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, color: Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}

/// A line from (x0, y0) to (x1, y1), one pixel wide (DDA).
fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), color: Rgb<u8>) {
    let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    let (w, h) = (img.width() as f64, img.height() as f64);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        if x >= 0.0 && y >= 0.0 && x < w && y < h {
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}

/// A colour square and the name of each model along the bottom edge, from `x`.
fn legend<S: AsRef<str>>(img: &mut RgbImage, x: i64, models: &[S]) {
    let h = img.height() as i64;
    let mut lx = x;
    for (m, model) in models.iter().enumerate() {
        let model = model.as_ref();
        rect(img, lx, h - 26, lx + 16, h - 10, PALETTE[m % PALETTE.len()]);
        text(img, model, lx + 22, h - 25, 2, BLACK);
        lx += 40 + text_width(model, 2);
    }
}

fn models(results: &[&SessionResult]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for r in results {
        if !out.contains(&r.model) {
            out.push(r.model.clone());
        }
    }
    out
}

/// Short label of a condition, e.g. "HW DAY SUN".
fn short(scene: &str) -> String {
    scene
        .split('-')
        .map(|p| match p {
            "highway" => "HW",
            "city" => "CITY",
            "sunny" => "SUN",
            "night" => "NIGHT",
            "day" => "DAY",
            "rain" => "RAIN",
            "clear" => "CLEAR",
            other => other,
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// Grouped bars: autonomy % per condition (x) and model (colour); a red tick marks the paper's
/// figure for the same model and condition.
pub fn autonomy_bars(results: &[SessionResult], path: &Path) -> Result<(), PlotError> {
    let rows: Vec<&SessionResult> = results.iter().filter(|r| r.kind == "autonomy").collect();
    let scenes: Vec<&str> = PAPER_TABLE_IV
        .iter()
        .map(|r| r.0)
        .filter(|c| rows.iter().any(|r| r.scene == *c))
        .collect();
    let models = models(&rows);
    let (w, h) = (960i64, 420i64);
    let (left, right, top, bottom) = (60i64, 20i64, 50i64, 70i64);
    let mut img = RgbImage::from_pixel(w as u32, h as u32, WHITE);
    let plot_h = (h - top - bottom) as f64;
    let y_of = |pct: f64| top + (plot_h * (1.0 - pct.clamp(0.0, 100.0) / 100.0)) as i64;
    for pct in [0.0, 25.0, 50.0, 75.0, 100.0] {
        let y = y_of(pct);
        rect(&mut img, left, y, w - right, y + 1, GRID);
        let label = format!("{pct:.0}");
        text(
            &mut img,
            &label,
            left - 8 - text_width(&label, 2),
            y - 7,
            2,
            BLACK,
        );
    }
    text(
        &mut img,
        "AUTONOMY % PER CONDITION (RED TICK: PAPER)",
        left,
        12,
        2,
        BLACK,
    );
    let groups = scenes.len().max(1) as i64;
    let group_w = (w - left - right) / groups;
    let bar_w = ((group_w - 16) / models.len().max(1) as i64).max(2);
    for (g, scene) in scenes.iter().enumerate() {
        let gx = left + g as i64 * group_w + 8;
        for (m, model) in models.iter().enumerate() {
            let Some(r) = rows.iter().find(|r| r.scene == *scene && &r.model == model) else {
                continue;
            };
            let x0 = gx + m as i64 * bar_w;
            rect(
                &mut img,
                x0 + 1,
                y_of(r.autonomy_pct),
                x0 + bar_w - 1,
                y_of(0.0),
                PALETTE[m % PALETTE.len()],
            );
            if let Some((_, paper)) = paper_figure(scene, model) {
                let y = y_of(paper);
                rect(&mut img, x0 - 1, y - 1, x0 + bar_w + 1, y + 2, RED);
            }
        }
        let label = short(scene);
        let scale = if text_width(&label, 2) <= group_w {
            2
        } else {
            1
        };
        let lx = gx + (group_w - 16 - text_width(&label, scale)) / 2;
        text(&mut img, &label, lx, y_of(0.0) + 8, scale, BLACK);
    }
    legend(&mut img, left, &models);
    save(&img, path)
}

/// One session's lateral offset over time: (scene, model, [(t s, offset m)]).
pub type OffsetSeries = (String, String, Vec<(f64, f64)>);

/// One panel per condition: lateral offset (m) over world time per model; dashed lines at
/// +-1 m (the intervention threshold).
pub fn offset_panels(series: &[OffsetSeries], path: &Path) -> Result<(), PlotError> {
    let mut scenes: Vec<&str> = Vec::new();
    let mut models: Vec<&str> = Vec::new();
    for (s, m, _) in series {
        if !scenes.contains(&s.as_str()) {
            scenes.push(s);
        }
        if !models.contains(&m.as_str()) {
            models.push(m);
        }
    }
    let cols = 2i64;
    let rows = ((scenes.len() as i64) + cols - 1) / cols;
    let (pw, ph) = (480i64, 150i64);
    let (w, h) = (pw * cols, ph * rows.max(1) + 40);
    let mut img = RgbImage::from_pixel(w as u32, h as u32, WHITE);
    let t_max = series
        .iter()
        .flat_map(|(_, _, v)| v.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    for (i, scene) in scenes.iter().enumerate() {
        let (px, py) = ((i as i64 % cols) * pw, (i as i64 / cols) * ph);
        let (l, r, t, b) = (px + 40, px + pw - 10, py + 22, py + ph - 12);
        let y_of = |off: f64| {
            let f = (off.clamp(-1.25, 1.25) + 1.25) / 2.5;
            b as f64 - f * (b - t) as f64
        };
        let x_of = |s: f64| l as f64 + (s / t_max) * (r - l) as f64;
        rect(&mut img, l, y_of(0.0) as i64, r, y_of(0.0) as i64 + 1, GRID);
        for lim in [-1.0, 1.0] {
            let y = y_of(lim) as i64;
            let mut x = l;
            while x < r {
                rect(&mut img, x, y, (x + 4).min(r), y + 1, RED);
                x += 8;
            }
        }
        text(&mut img, "+1M", px + 4, y_of(1.0) as i64 - 3, 1, BLACK);
        text(&mut img, "-1M", px + 4, y_of(-1.0) as i64 - 3, 1, BLACK);
        text(&mut img, &short(scene), l, py + 6, 2, BLACK);
        for (m, model) in models.iter().enumerate() {
            let Some((_, _, pts)) = series.iter().find(|(s, mm, _)| s == scene && mm == model)
            else {
                continue;
            };
            let color = PALETTE[m % PALETTE.len()];
            // Decimate to about two points per pixel column.
            let step = (pts.len() / ((r - l) as usize * 2).max(1)).max(1);
            let mut prev: Option<(f64, f64)> = None;
            for p in pts.iter().step_by(step) {
                let q = (x_of(p.0), y_of(p.1));
                if let Some(a) = prev {
                    line(&mut img, a, q, color);
                }
                prev = Some(q);
            }
        }
    }
    let mut lx = 10;
    let note = format!("LATERAL OFFSET (M) OVER {t_max:.0} S:");
    text(&mut img, &note, lx, h - 26, 2, BLACK);
    lx += text_width(&note, 2) + 12;
    legend(&mut img, lx, &models);
    save(&img, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(scene: &str, model: &str, autonomy: f64) -> SessionResult {
        crate::results::sample(scene, model, 0, autonomy)
    }

    fn tmp(name: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("eval-plot-{name}-{}.png", std::process::id()))
    }

    #[test]
    fn bar_heights_follow_the_autonomy() {
        let rs = vec![
            result("highway-day-sunny", "pilotnet", 100.0),
            result("highway-day-sunny", "pilotnet_modified", 50.0),
        ];
        let p = tmp("bars");
        autonomy_bars(&rs, &p).expect("plot");
        let img = image::open(&p).expect("png").to_rgb8();
        // Count each model's coloured pixels: the 100% bar is about twice the 50% one.
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count() as f64;
        let (a, b) = (count(PALETTE[0]), count(PALETTE[1]));
        assert!(
            b > 0.0 && (a - 16.0 * 16.0) / (b - 16.0 * 16.0) > 1.8,
            "{a} {b}"
        );
        assert!(img.pixels().any(|p| *p == RED), "paper tick drawn");
        let _ = std::fs::remove_file(p);
    }

    #[test]
    fn offset_panels_draw_each_model() {
        let pts: Vec<(f64, f64)> = (0..300)
            .map(|i| (i as f64, (i as f64 / 30.0).sin()))
            .collect();
        let series = vec![
            (
                "city-day-sunny".to_string(),
                "pilotnet".to_string(),
                pts.clone(),
            ),
            (
                "city-day-sunny".to_string(),
                "pilotnet_modified".to_string(),
                pts,
            ),
        ];
        let p = tmp("offsets");
        offset_panels(&series, &p).expect("plot");
        let img = image::open(&p).expect("png").to_rgb8();
        assert!(img.pixels().filter(|p| **p == PALETTE[0]).count() > 200);
        assert!(img.pixels().filter(|p| **p == PALETTE[1]).count() > 200);
        let _ = std::fs::remove_file(p);
    }
}
