//! A PNG strip of a drive: a few frames side by side.

use std::path::Path;

use schemas::PixelFormat;

use crate::source::FrameSpec;

/// Collects up to `count` frames, evenly spaced when the total is known, else one every
/// `every` frames keeping the newest.
pub struct Strip {
    spec: FrameSpec,
    count: usize,
    plan: Plan,
    frames: Vec<(u64, Vec<u8>)>,
}

enum Plan {
    Total(u64),
    Every(u64),
}

impl Strip {
    pub fn new(spec: FrameSpec, count: usize, total: Option<u64>, every: u64) -> Self {
        Self {
            spec,
            count: count.max(1),
            plan: match total {
                Some(t) if t > 0 => Plan::Total(t),
                _ => Plan::Every(every.max(1)),
            },
            frames: Vec::new(),
        }
    }

    /// Whether frame `seq` should be kept.
    pub fn wants(&self, seq: u64) -> bool {
        match self.plan {
            Plan::Total(t) => {
                let step = (t / self.count as u64).max(1);
                seq % step == step / 2 && self.frames.len() < self.count
            }
            Plan::Every(e) => seq.is_multiple_of(e),
        }
    }

    pub fn keep(&mut self, seq: u64, pixels: &[u8]) {
        if self.frames.len() == self.count {
            self.frames.remove(0);
        }
        self.frames.push((seq, pixels.to_vec()));
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Writes the frames side by side with a 2-pixel gap.
    pub fn write(&self, path: &Path) -> Result<(), image::ImageError> {
        let (w, h) = (self.spec.width, self.spec.height);
        let n = self.frames.len().max(1) as u32;
        let gap = 2;
        let total_w = n * w + (n - 1) * gap;
        let mut out = image::RgbImage::new(total_w, h);
        for (i, (_, px)) in self.frames.iter().enumerate() {
            let x0 = i as u32 * (w + gap);
            for y in 0..h {
                for x in 0..w {
                    let idx = (y * w + x) as usize;
                    let rgb = match self.spec.format {
                        PixelFormat::Gray8 => {
                            let g = px.get(idx).copied().unwrap_or(0);
                            [g, g, g]
                        }
                        PixelFormat::Rgb8 => {
                            let o = idx * 3;
                            match px.get(o..o + 3) {
                                Some(c) => [c[0], c[1], c[2]],
                                None => [0, 0, 0],
                            }
                        }
                    };
                    out.put_pixel(x0 + x, y, image::Rgb(rgb));
                }
            }
        }
        out.save(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evenly_spaced_when_total_known() {
        let spec = FrameSpec::new(4, 2, PixelFormat::Gray8).expect("spec");
        let mut s = Strip::new(spec, 4, Some(100), 10);
        let kept: Vec<u64> = (0..100)
            .filter(|&q| {
                let w = s.wants(q);
                if w {
                    s.keep(q, &[q as u8; 8]);
                }
                w
            })
            .collect();
        assert_eq!(kept, vec![12, 37, 62, 87]);
        let path = std::env::temp_dir().join(format!("strip-{}.png", std::process::id()));
        s.write(&path).expect("write");
        let img = image::open(&path).expect("read back");
        assert_eq!((img.width(), img.height()), (4 * 4 + 3 * 2, 2));
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn keeps_the_newest_when_total_unknown() {
        let spec = FrameSpec::new(2, 2, PixelFormat::Rgb8).expect("spec");
        let mut s = Strip::new(spec, 2, None, 5);
        for q in 0..30 {
            if s.wants(q) {
                s.keep(q, &[0; 12]);
            }
        }
        assert_eq!(
            s.frames.iter().map(|f| f.0).collect::<Vec<_>>(),
            vec![20, 25]
        );
    }
}
