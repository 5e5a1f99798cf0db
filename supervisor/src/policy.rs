//! Restart policy and exponential back-off, as dora-rs and openpilot's manager do it.

use std::time::Duration;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Restart {
    /// Never restart; a process that exits stays down.
    Never,
    /// Restart when a process exits with a non-zero status or is killed by a signal.
    OnFailure,
    /// Restart whenever a process exits (except the frame-server finishing its source).
    Always,
}

#[derive(Debug, Clone, PartialEq)]
pub struct RestartPolicy {
    pub restart: Restart,
    /// Restarts allowed per process over the run; past it the run stops with an error.
    pub max_restarts: u32,
    pub backoff_base: Duration,
    pub backoff_cap: Duration,
    /// A process that ran this long before exiting starts the back-off from the base again.
    pub stable_after: Duration,
}

/// How a process ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    Code(i32),
    Signal(i32),
}

impl Exit {
    pub fn from_status(status: std::process::ExitStatus) -> Self {
        use std::os::unix::process::ExitStatusExt;
        match (status.code(), status.signal()) {
            (Some(c), _) => Exit::Code(c),
            (None, Some(s)) => Exit::Signal(s),
            (None, None) => Exit::Code(-1),
        }
    }

    pub fn success(self) -> bool {
        self == Exit::Code(0)
    }

    pub fn describe(self) -> String {
        match self {
            Exit::Code(c) => format!("exit status {c}"),
            Exit::Signal(9) => "killed by SIGKILL".to_string(),
            Exit::Signal(15) => "killed by SIGTERM".to_string(),
            Exit::Signal(6) => "aborted (SIGABRT)".to_string(),
            Exit::Signal(11) => "crashed (SIGSEGV)".to_string(),
            Exit::Signal(s) => format!("killed by signal {s}"),
        }
    }
}

/// What to do after an exit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    RestartAfter(Duration),
    StayDown,
    GiveUp,
}

/// Per-process restart bookkeeping.
#[derive(Debug, Clone, Default)]
pub struct RestartState {
    pub restarts: u32,
    /// Consecutive quick failures: the back-off exponent.
    pub streak: u32,
}

impl RestartPolicy {
    /// Delay before restart number `streak` (0-based): base · 2^streak, capped.
    pub fn backoff(&self, streak: u32) -> Duration {
        let factor = 1u32.checked_shl(streak.min(20)).unwrap_or(u32::MAX);
        self.backoff_base
            .checked_mul(factor)
            .unwrap_or(self.backoff_cap)
            .min(self.backoff_cap)
    }

    /// Decides after a process ended with `exit` having run for `ran`.
    pub fn on_exit(&self, state: &mut RestartState, exit: Exit, ran: Duration) -> Verdict {
        let wanted = match self.restart {
            Restart::Never => false,
            Restart::OnFailure => !exit.success(),
            Restart::Always => true,
        };
        if !wanted {
            return Verdict::StayDown;
        }
        if state.restarts >= self.max_restarts {
            return Verdict::GiveUp;
        }
        if ran >= self.stable_after {
            state.streak = 0;
        }
        let delay = self.backoff(state.streak);
        state.streak += 1;
        state.restarts += 1;
        Verdict::RestartAfter(delay)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(restart: Restart) -> RestartPolicy {
        RestartPolicy {
            restart,
            max_restarts: 3,
            backoff_base: Duration::from_millis(100),
            backoff_cap: Duration::from_millis(350),
            stable_after: Duration::from_secs(10),
        }
    }

    #[test]
    fn backoff_doubles_and_caps() {
        let p = policy(Restart::OnFailure);
        assert_eq!(p.backoff(0), Duration::from_millis(100));
        assert_eq!(p.backoff(1), Duration::from_millis(200));
        assert_eq!(p.backoff(2), Duration::from_millis(350));
        assert_eq!(p.backoff(40), Duration::from_millis(350));
    }

    #[test]
    fn on_failure_restarts_crashes_only_and_gives_up() {
        let p = policy(Restart::OnFailure);
        let mut s = RestartState::default();
        let quick = Duration::from_millis(50);
        assert_eq!(p.on_exit(&mut s, Exit::Code(0), quick), Verdict::StayDown);
        assert_eq!(
            p.on_exit(&mut s, Exit::Signal(9), quick),
            Verdict::RestartAfter(Duration::from_millis(100))
        );
        assert_eq!(
            p.on_exit(&mut s, Exit::Code(1), quick),
            Verdict::RestartAfter(Duration::from_millis(200))
        );
        // A stable run resets the back-off, not the budget.
        assert_eq!(
            p.on_exit(&mut s, Exit::Code(1), Duration::from_secs(11)),
            Verdict::RestartAfter(Duration::from_millis(100))
        );
        assert_eq!(p.on_exit(&mut s, Exit::Code(1), quick), Verdict::GiveUp);
    }

    #[test]
    fn never_and_always() {
        let mut s = RestartState::default();
        let t = Duration::from_millis(1);
        assert_eq!(
            policy(Restart::Never).on_exit(&mut s, Exit::Signal(9), t),
            Verdict::StayDown
        );
        assert!(matches!(
            policy(Restart::Always).on_exit(&mut s, Exit::Code(0), t),
            Verdict::RestartAfter(_)
        ));
    }

    #[test]
    fn exit_descriptions() {
        assert_eq!(Exit::Signal(9).describe(), "killed by SIGKILL");
        assert_eq!(Exit::Code(2).describe(), "exit status 2");
        assert!(Exit::Code(0).success());
    }
}
