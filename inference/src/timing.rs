//! Timing helpers: microsecond stopwatches and a latency window with percentiles, for the
//! periodic rate/latency summaries the processes log.

use std::time::{Duration, Instant};

/// Microseconds since `start`, saturating at `u32::MAX` (~71 minutes).
pub fn elapsed_us(start: Instant) -> u32 {
    duration_us(start.elapsed())
}

/// A duration in whole microseconds, saturating.
pub fn duration_us(d: Duration) -> u32 {
    u32::try_from(d.as_micros()).unwrap_or(u32::MAX)
}

/// Nearest-rank percentile (`p` in 0..=100) of sorted samples; 0 when empty.
pub fn percentile(sorted: &[u32], p: f64) -> u32 {
    if sorted.is_empty() {
        return 0;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Summary of one window of samples.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Summary {
    pub count: u64,
    pub p50: u32,
    pub p99: u32,
    pub max: u32,
    pub mean: f64,
}

/// Collects latency samples (µs) for one reporting window. The buffers are allocated once
/// (`capacity` samples); beyond that only count/max/mean keep being updated, so recording never
/// allocates.
#[derive(Debug, Clone)]
pub struct LatencyWindow {
    samples: Vec<u32>,
    scratch: Vec<u32>,
    count: u64,
    sum: u64,
    max: u32,
}

impl LatencyWindow {
    pub fn new(capacity: usize) -> Self {
        Self {
            samples: Vec::with_capacity(capacity),
            scratch: Vec::with_capacity(capacity),
            count: 0,
            sum: 0,
            max: 0,
        }
    }

    pub fn record(&mut self, us: u32) {
        if self.samples.len() < self.samples.capacity() {
            self.samples.push(us);
        }
        self.count += 1;
        self.sum += u64::from(us);
        self.max = self.max.max(us);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    /// Percentiles over the stored samples, count/max/mean over all recorded.
    pub fn summary(&mut self) -> Summary {
        self.scratch.clear();
        self.scratch.extend_from_slice(&self.samples);
        self.scratch.sort_unstable();
        Summary {
            count: self.count,
            p50: percentile(&self.scratch, 50.0),
            p99: percentile(&self.scratch, 99.0),
            max: self.max,
            mean: if self.count == 0 {
                0.0
            } else {
                self.sum as f64 / self.count as f64
            },
        }
    }

    /// Summary, then start a new window.
    pub fn take(&mut self) -> Summary {
        let summary = self.summary();
        self.samples.clear();
        self.count = 0;
        self.sum = 0;
        self.max = 0;
        summary
    }
}

/// Fires once every `period`: `due()` is true at most once per period.
#[derive(Debug, Clone)]
pub struct Every {
    period: Duration,
    next: Instant,
}

/// `now + period`, or about a century ahead when that does not fit an `Instant`.
fn later(now: Instant, period: Duration) -> Instant {
    now.checked_add(period)
        .or_else(|| now.checked_add(Duration::from_secs(3_155_760_000)))
        .unwrap_or(now)
}

impl Every {
    pub fn new(period: Duration) -> Self {
        Self {
            period,
            next: later(Instant::now(), period),
        }
    }

    /// True when the period has passed since the last time it was true (or since creation).
    pub fn due(&mut self) -> bool {
        let now = Instant::now();
        if now < self.next {
            return false;
        }
        self.next = later(now, self.period);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let sorted: Vec<u32> = (1..=100).collect();
        assert_eq!(percentile(&sorted, 50.0), 50);
        assert_eq!(percentile(&sorted, 99.0), 99);
        assert_eq!(percentile(&sorted, 100.0), 100);
        assert_eq!(percentile(&sorted, 0.0), 1);
        assert_eq!(percentile(&[], 50.0), 0);
        assert_eq!(percentile(&[7], 99.0), 7);
    }

    #[test]
    fn window_summarises_and_resets() {
        let mut w = LatencyWindow::new(4);
        for us in [30, 10, 20, 40, 1000] {
            w.record(us);
        }
        let s = w.take();
        assert_eq!(s.count, 5);
        assert_eq!(s.max, 1000);
        assert_eq!(s.p50, 20); // over the 4 stored samples
        assert!((s.mean - 220.0).abs() < 1e-9);
        assert_eq!(w.take().count, 0);
    }

    #[test]
    fn every_fires_once_per_period() {
        let mut e = Every::new(Duration::from_millis(0));
        assert!(e.due());
        let mut slow = Every::new(Duration::from_secs(3600));
        assert!(!slow.due());
        let mut never = Every::new(Duration::MAX);
        assert!(!never.due());
    }
}
