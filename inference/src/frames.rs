//! The frame loop both model processes share: sleep in an iceoryx2 WaitSet on the frame topic's
//! listener (no busy polling) plus a periodic wake for shutdown checks and summaries, always take
//! the newest frame, and count the frames never looked at.

use std::fmt::{Debug, Display};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;
use schemas::{Frame, Inbox, Ipc, ReceiveError};

/// Why the frame loop stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum FrameLoopError<E: Debug + Display> {
    #[error("cannot create the WaitSet: {0}")]
    WaitSet(String),
    #[error("cannot attach {what} to the WaitSet: {detail}")]
    Attach { what: &'static str, detail: String },
    #[error("WaitSet wait failed: {0}")]
    Wait(String),
    #[error(transparent)]
    Receive(#[from] ReceiveError),
    #[error("{0}")]
    Handler(E),
}

/// Counts frames that were never processed, from the sequence numbers (this also counts frames
/// the subscriber's buffer overwrote), falling back to the drain count when the sequence restarts
/// (a restarted frame-server).
#[derive(Debug, Clone, Default)]
pub struct SkipCounter {
    last_seq: Option<u64>,
    pub total: u64,
}

impl SkipCounter {
    /// Frames skipped before `seq`; `drained` is how many older frames the drain dropped.
    pub fn observe(&mut self, seq: u64, drained: u64) -> u64 {
        let skipped = match self.last_seq {
            Some(last) if seq > last => (seq - last - 1).max(drained),
            _ => drained,
        };
        self.last_seq = Some(seq);
        self.total += skipped;
        skipped
    }
}

/// What woke the loop.
pub enum Wake<'a> {
    /// The newest frame and how many frames before it were never processed.
    Frame { frame: &'a Frame, skipped: u64 },
    /// The periodic wake (no new frame).
    Tick,
}

/// Runs until `running` turns false (checked at least every `tick`) or `handle` fails.
pub fn run_frame_loop<E: Debug + Display>(
    inbox: &Inbox<Frame>,
    tick: Duration,
    running: &AtomicBool,
    mut handle: impl FnMut(Wake<'_>) -> Result<(), E>,
) -> Result<(), FrameLoopError<E>> {
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| FrameLoopError::WaitSet(format!("{e:?}")))?;
    let _frames =
        waitset
            .attach_notification(inbox.listener())
            .map_err(|e| FrameLoopError::Attach {
                what: "the frame listener",
                detail: format!("{e:?}"),
            })?;
    let _tick = waitset
        .attach_interval(tick)
        .map_err(|e| FrameLoopError::Attach {
            what: "the periodic wake",
            detail: format!("{e:?}"),
        })?;
    let mut skips = SkipCounter::default();
    while running.load(Ordering::SeqCst) {
        waitset
            .wait_and_process_once(|_| CallbackProgression::Stop)
            .map_err(|e| FrameLoopError::Wait(format!("{e:?}")))?;
        if !running.load(Ordering::SeqCst) {
            break;
        }
        match inbox.latest()? {
            Some(latest) => {
                let frame: &Frame = &latest.sample;
                let skipped = skips.observe(frame.seq, latest.skipped);
                handle(Wake::Frame { frame, skipped }).map_err(FrameLoopError::Handler)?;
            }
            None => handle(Wake::Tick).map_err(FrameLoopError::Handler)?,
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skips_follow_sequence_gaps_and_restarts() {
        let mut s = SkipCounter::default();
        assert_eq!(s.observe(0, 0), 0);
        assert_eq!(s.observe(1, 0), 0);
        assert_eq!(s.observe(5, 1), 3); // 2, 3, 4 never seen
        assert_eq!(s.observe(0, 0), 0); // frame-server restarted
        assert_eq!(s.observe(2, 1), 1);
        assert_eq!(s.total, 4);
    }
}
