//! Per-stream rate and latency, for the panel.

use std::collections::VecDeque;

/// Arrivals of one stream and a smoothed latency.
#[derive(Debug, Default, Clone)]
pub struct StreamStats {
    arrivals: VecDeque<u64>,
    latency_ms: Option<f64>,
    last_ns: Option<u64>,
    pub total: u64,
}

/// A stream is "silent" after this long without a message.
pub const SILENT_NS: u64 = 1_000_000_000;

impl StreamStats {
    /// Records `count` messages arriving at `now_ns`, the newest with `latency_ns`.
    pub fn on_message(&mut self, now_ns: u64, latency_ns: Option<u64>, count: u64) {
        for _ in 0..count.min(64) {
            self.arrivals.push_back(now_ns);
        }
        while self.arrivals.len() > 64 {
            self.arrivals.pop_front();
        }
        self.total += count;
        self.last_ns = Some(now_ns);
        if let Some(l) = latency_ns {
            let ms = l as f64 / 1e6;
            self.latency_ms = Some(match self.latency_ms {
                Some(old) => old * 0.9 + ms * 0.1,
                None => ms,
            });
        }
    }

    /// Messages per second over the last second (None before two messages or when silent).
    pub fn rate_hz(&self, now_ns: u64) -> Option<f64> {
        let recent: Vec<u64> = self
            .arrivals
            .iter()
            .copied()
            .filter(|t| now_ns.saturating_sub(*t) <= SILENT_NS)
            .collect();
        let (first, last) = (*recent.first()?, *recent.last()?);
        if recent.len() < 2 || last == first {
            return None;
        }
        Some((recent.len() - 1) as f64 * 1e9 / (last - first) as f64)
    }

    pub fn latency_ms(&self) -> Option<f64> {
        self.latency_ms
    }

    /// "FRAMES 30.0HZ 0.21MS", "STEER SILENT 2.3S" or "BRAKE --", and whether it is healthy.
    pub fn line(&self, name: &str, now_ns: u64) -> (String, bool) {
        match self.last_ns {
            None => (format!("{name} --"), false),
            Some(t) if now_ns.saturating_sub(t) > SILENT_NS => (
                format!(
                    "{name} SILENT {:.1}S",
                    now_ns.saturating_sub(t) as f64 / 1e9
                ),
                false,
            ),
            Some(_) => {
                let rate = self
                    .rate_hz(now_ns)
                    .map_or("--".to_string(), |r| format!("{r:.1}HZ"));
                let lat = self
                    .latency_ms
                    .map_or(String::new(), |l| format!(" {l:.2}MS"));
                (format!("{name} {rate}{lat}"), true)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_latency_and_silence() {
        let mut s = StreamStats::default();
        assert_eq!(s.line("FRAMES", 0).0, "FRAMES --");
        for i in 0..31u64 {
            s.on_message(i * 33_333_333, Some(200_000), 1);
        }
        let now = 30 * 33_333_333;
        let r = s.rate_hz(now).expect("rate");
        assert!((r - 30.0).abs() < 0.1, "{r}");
        let (line, ok) = s.line("FRAMES", now);
        assert!(ok);
        assert_eq!(line, "FRAMES 30.0HZ 0.20MS");
        let (line, ok) = s.line("FRAMES", now + 2_500_000_000);
        assert!(!ok);
        assert_eq!(line, "FRAMES SILENT 2.5S");
    }
}
