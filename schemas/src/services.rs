//! Service names, QoS and the one way every process opens them.
//!
//! Each topic is a publish-subscribe service plus an event service of the same name: publishers
//! notify after each send so subscribers sleep in a WaitSet instead of polling (busy polling
//! starves a 2-core machine), and the event service's dead-notifier event wakes listeners when a
//! peer dies.

use std::fmt::Debug;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::messages::{
    frame_len, ActuatorState, BrakeCommand, Frame, FrameError, FrameHeader, KeyState, SteerCommand,
};
use crate::SCHEMA_VERSION;

/// The iceoryx2 service flavour every dualdrive process uses (inter-process, single-threaded
/// ports).
pub type Ipc = ipc::Service;
pub type IpcNode = Node<Ipc>;

pub const FRAMES: &str = "dualdrive/frames";
pub const STEERING: &str = "dualdrive/steering";
pub const BRAKING: &str = "dualdrive/braking";
pub const ACTUATOR_STATE: &str = "dualdrive/actuator/state";
pub const KEYS: &str = "dualdrive/keys";
pub const DETECTIONS: &str = "dualdrive/detections";

/// Why opening a service or a port failed; each variant names the service.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error("cannot create iceoryx2 node {name:?}: {detail}")]
    Node { name: String, detail: String },
    #[error("invalid service name {0:?}")]
    Name(String),
    #[error("cannot open publish-subscribe service {service:?}: {detail} (a process built from another schemas version may hold it; stop it or remove stale resources)")]
    PubSub { service: String, detail: String },
    #[error("cannot open event service {service:?}: {detail}")]
    Event { service: String, detail: String },
    #[error("cannot create {port} port on {service:?}: {detail}")]
    Port {
        service: String,
        port: &'static str,
        detail: String,
    },
}

/// Why publishing failed.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    #[error("cannot loan a sample on {service:?}: {detail}")]
    Loan { service: String, detail: String },
    #[error("cannot send on {service:?}: {detail}")]
    Send { service: String, detail: String },
    #[error("frame header invalid: {0}")]
    Frame(#[from] FrameError),
}

/// Why receiving failed.
#[derive(Debug, thiserror::Error)]
#[error("cannot receive on {service:?}: {detail}")]
pub struct ReceiveError {
    pub service: String,
    pub detail: String,
}

/// Quality of service of one topic. Frames keep a short buffer (consumers want the newest frame,
/// not a backlog); commands keep enough that a slow reader loses none in a burst.
#[derive(Debug, Clone, Copy)]
struct Qos {
    buffer: usize,
    max_subscribers: usize,
    max_publishers: usize,
    borrowed: usize,
}

const FRAME_QOS: Qos = Qos {
    buffer: 2,
    max_subscribers: 6,
    // 2 so that a restarted publisher can join before the dead one's port is cleaned up.
    max_publishers: 2,
    borrowed: 2,
};
const COMMAND_QOS: Qos = Qos {
    buffer: 16,
    max_subscribers: 8,
    // Room for a restarted publisher (and a bench or test) next to a dead one not yet cleaned.
    max_publishers: 4,
    borrowed: 2,
};

/// iceoryx2 logs a warning on every start that no config file exists (the intended default
/// here); keep its log to errors unless `IOX2_LOG_LEVEL` asks for more.
fn quiet_iceoryx2_logs() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| set_log_level_from_env_or(LogLevel::Error));
}

/// Creates this process's node. `name` shows up in iceoryx2's node list (e.g. "steer-proc").
/// Signal handling is left to the process (each installs its own SIGINT/SIGTERM handling so
/// keys are released).
pub fn create_node(name: &str) -> Result<IpcNode, OpenError> {
    quiet_iceoryx2_logs();
    let node_name = NodeName::new(name).map_err(|e| OpenError::Node {
        name: name.to_string(),
        detail: format!("{e:?}"),
    })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| OpenError::Node {
            name: name.to_string(),
            detail: format!("{e:?}"),
        })
}

/// Removes the shared-memory resources of nodes whose process died (kill -9). Returns how many
/// dead nodes were cleaned. Costs about a millisecond: call at start, never per frame.
pub fn remove_dead_nodes() -> usize {
    quiet_iceoryx2_logs();
    let mut dead = Vec::new();
    let _ = Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    });
    dead.into_iter()
        .filter(|view| view.clone().try_remove_stale_resources().is_ok())
        .count()
}

/// An opened topic: the payload service and its wake-up event service.
pub struct Topic<T: Debug + ZeroCopySend + 'static> {
    name: &'static str,
    pubsub: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>,
    event: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
}

fn open_topic<T: Debug + ZeroCopySend + 'static>(
    node: &IpcNode,
    name: &'static str,
    qos: Qos,
) -> Result<Topic<T>, OpenError> {
    let service_name: ServiceName = name
        .try_into()
        .map_err(|_| OpenError::Name(name.to_string()))?;
    let pubsub = node
        .service_builder(&service_name)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .history_size(0)
        .subscriber_max_buffer_size(qos.buffer)
        .subscriber_max_borrowed_samples(qos.borrowed)
        .max_subscribers(qos.max_subscribers)
        .max_publishers(qos.max_publishers)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| OpenError::PubSub {
            service: name.to_string(),
            detail: format!("{e:?}"),
        })?;
    let event = node
        .service_builder(&service_name)
        .event()
        .max_notifiers(qos.max_publishers + 2)
        .max_listeners(qos.max_subscribers + 2)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| OpenError::Event {
            service: name.to_string(),
            detail: format!("{e:?}"),
        })?;
    Ok(Topic {
        name,
        pubsub,
        event,
    })
}

pub fn frames(node: &IpcNode) -> Result<Topic<Frame>, OpenError> {
    open_topic(node, FRAMES, FRAME_QOS)
}
pub fn steering(node: &IpcNode) -> Result<Topic<SteerCommand>, OpenError> {
    open_topic(node, STEERING, COMMAND_QOS)
}
pub fn braking(node: &IpcNode) -> Result<Topic<BrakeCommand>, OpenError> {
    open_topic(node, BRAKING, COMMAND_QOS)
}
pub fn actuator_state(node: &IpcNode) -> Result<Topic<ActuatorState>, OpenError> {
    open_topic(node, ACTUATOR_STATE, COMMAND_QOS)
}
pub fn key_state(node: &IpcNode) -> Result<Topic<KeyState>, OpenError> {
    open_topic(node, KEYS, COMMAND_QOS)
}
/// brake-proc's boxes per frame (for the viewer; not on the braking data path).
pub fn detections(node: &IpcNode) -> Result<Topic<crate::DetectionList>, OpenError> {
    open_topic(node, DETECTIONS, COMMAND_QOS)
}

impl<T: Debug + ZeroCopySend + 'static> Topic<T> {
    pub fn name(&self) -> &'static str {
        self.name
    }

    fn port_error(&self, port: &'static str, e: impl Debug) -> OpenError {
        OpenError::Port {
            service: self.name.to_string(),
            port,
            detail: format!("{e:?}"),
        }
    }

    /// A publisher that wakes the topic's subscribers after every send.
    pub fn publisher(&self) -> Result<Outbox<T>, OpenError> {
        let publisher = self
            .pubsub
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(|e| self.port_error("publisher", e))?;
        let notifier = self
            .event
            .notifier_builder()
            .create()
            .map_err(|e| self.port_error("notifier", e))?;
        Ok(Outbox {
            name: self.name,
            publisher,
            notifier,
        })
    }

    /// A subscriber with its listener; attach [`Inbox::listener`] to a WaitSet.
    pub fn subscriber(&self) -> Result<Inbox<T>, OpenError> {
        let subscriber = self
            .pubsub
            .subscriber_builder()
            .create()
            .map_err(|e| self.port_error("subscriber", e))?;
        let listener = self
            .event
            .listener_builder()
            .create()
            .map_err(|e| self.port_error("listener", e))?;
        Ok(Inbox {
            name: self.name,
            subscriber,
            listener,
        })
    }
}

/// Publishing end of a topic.
pub struct Outbox<T: Debug + ZeroCopySend + 'static> {
    name: &'static str,
    publisher: Publisher<Ipc, T, ()>,
    notifier: Notifier<Ipc>,
}

impl<T: Debug + ZeroCopySend + 'static> Outbox<T> {
    fn loan_error(&self, e: impl Debug) -> PublishError {
        PublishError::Loan {
            service: self.name.to_string(),
            detail: format!("{e:?}"),
        }
    }

    fn send_error(&self, e: impl Debug) -> PublishError {
        PublishError::Send {
            service: self.name.to_string(),
            detail: format!("{e:?}"),
        }
    }

    /// Wakes the subscribers; a failed notification only delays them until their next deadline,
    /// so it is not an error for the sender.
    fn wake(&self) {
        let _ = self.notifier.notify();
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Outbox<T> {
    /// Sends a small message by value (commands, states) and wakes the subscribers. Returns how
    /// many subscribers received it.
    pub fn send(&self, value: T) -> Result<usize, PublishError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| self.loan_error(e))?;
        let sample = sample.write_payload(value);
        let receivers = sample.send().map_err(|e| self.send_error(e))?;
        self.wake();
        Ok(receivers)
    }
}

impl Outbox<Frame> {
    /// Publishes one frame with loan → fill in place → send: `fill` writes the pixels straight
    /// into shared memory (exactly `width * height * bytes_per_pixel` bytes). Returns how many
    /// subscribers received the frame (0 means nobody consumed it).
    pub fn publish(
        &self,
        header: &FrameHeader,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<usize, PublishError> {
        let len = frame_len(header.width, header.height, header.format)?;
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| self.loan_error(e))?;
        let frame = sample.payload_mut().as_mut_ptr();
        // SAFETY: `frame` points to a loaned, properly aligned Frame-sized slot in shared memory.
        // Every header field is written here; the pixel array is shared memory that iceoryx2
        // created zero-filled and only ever overwrites with bytes, so it holds initialised u8s,
        // and `fill` writes the `len` bytes that consumers read. Writing through raw field
        // pointers avoids building the 900 KB value on the stack.
        let sample = unsafe {
            std::ptr::addr_of_mut!((*frame).version).write(SCHEMA_VERSION);
            std::ptr::addr_of_mut!((*frame).source_kind).write(header.source_kind as u32);
            std::ptr::addr_of_mut!((*frame).source_id).write(header.source_id);
            std::ptr::addr_of_mut!((*frame).format).write(header.format as u32);
            std::ptr::addr_of_mut!((*frame).width).write(header.width);
            std::ptr::addr_of_mut!((*frame).height).write(header.height);
            std::ptr::addr_of_mut!((*frame).seq).write(header.seq);
            std::ptr::addr_of_mut!((*frame).capture_ns).write(header.capture_ns);
            std::ptr::addr_of_mut!((*frame).world_ns).write(header.world_ns);
            std::ptr::addr_of_mut!((*frame).ego_speed_mps).write(header.ego_speed_mps);
            std::ptr::addr_of_mut!((*frame).ego_yaw_rate_rps).write(header.ego_yaw_rate_rps);
            std::ptr::addr_of_mut!((*frame).camera).write(header.camera);
            let pixels = std::ptr::addr_of_mut!((*frame).pixels) as *mut u8;
            fill(std::slice::from_raw_parts_mut(pixels, len));
            sample.assume_init()
        };
        let receivers = sample.send().map_err(|e| self.send_error(e))?;
        self.wake();
        Ok(receivers)
    }
}

/// Receiving end of a topic.
pub struct Inbox<T: Debug + ZeroCopySend + 'static> {
    name: &'static str,
    subscriber: Subscriber<Ipc, T, ()>,
    listener: Listener<Ipc>,
}

/// The newest message of a drain and how many older ones were dropped unread.
pub struct Latest<T: Debug + ZeroCopySend + 'static> {
    pub sample: Sample<Ipc, T, ()>,
    pub skipped: u64,
}

impl<T: Debug + ZeroCopySend + 'static> Inbox<T> {
    /// Attach this to a WaitSet (`attach_notification` or `attach_deadline`).
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }

    /// Consumes pending wake-ups so the WaitSet does not fire again for the same messages.
    pub fn clear_wakeups(&self) {
        let _ = self.listener.try_wait(|_| {});
    }

    /// The next message in order, if any.
    pub fn receive(&self) -> Result<Option<Sample<Ipc, T, ()>>, ReceiveError> {
        self.subscriber.receive().map_err(|e| ReceiveError {
            service: self.name.to_string(),
            detail: format!("{e:?}"),
        })
    }

    /// Drains everything pending and keeps only the newest message (consumers that must work on
    /// the newest frame); the count of skipped ones is returned with it.
    pub fn latest(&self) -> Result<Option<Latest<T>>, ReceiveError> {
        self.clear_wakeups();
        let mut newest = None;
        let mut skipped = 0u64;
        while let Some(sample) = self.receive()? {
            if newest.replace(sample).is_some() {
                skipped += 1;
            }
        }
        Ok(newest.map(|sample| Latest { sample, skipped }))
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Inbox<T> {
    /// Drains everything pending, in order, as copies: a subscriber may borrow only a couple of
    /// samples at a time, so holding every pending sample would fail under a burst.
    pub fn drain(&self) -> Result<Vec<T>, ReceiveError> {
        self.clear_wakeups();
        let mut all = Vec::new();
        while let Some(sample) = self.receive()? {
            all.push(*sample);
        }
        Ok(all)
    }
}

/// Environment variable that sets the receivers' spin budget in microseconds (0 = never spin:
/// sleep in the WaitSet at once, as before). Read by the frame consumers (steer-proc,
/// brake-proc) and the actuator.
pub const SPIN_ENV: &str = "DUALDRIVE_SPIN_US";
/// The spin budget when [`SPIN_ENV`] is not set: short enough that two receivers spinning on a
/// 2-core machine cost about 1% of a core at 30 fps, long enough to cover the wake-up jitter.
pub const DEFAULT_SPIN: Duration = Duration::from_micros(150);
/// The longest spin budget accepted; larger values are clamped (never unbounded busy polling).
pub const MAX_SPIN: Duration = Duration::from_millis(2);

/// The spin budget from [`SPIN_ENV`] (clamped to [`MAX_SPIN`]), [`DEFAULT_SPIN`] when unset, and
/// the default with a warning on stderr when the value is not a number of microseconds.
pub fn spin_budget_from_env() -> Duration {
    match std::env::var(SPIN_ENV) {
        Err(_) => DEFAULT_SPIN,
        Ok(text) => parse_spin_us(&text).unwrap_or_else(|| {
            eprintln!(
                "{SPIN_ENV}={text:?} is not a number of microseconds; using {} µs",
                DEFAULT_SPIN.as_micros()
            );
            DEFAULT_SPIN
        }),
    }
}

fn parse_spin_us(text: &str) -> Option<Duration> {
    let us: u64 = text.trim().parse().ok()?;
    Some(Duration::from_micros(us).min(MAX_SPIN))
}

/// Asks the kernel to fire this thread's timed sleeps within `slack` of their deadline (Linux's
/// default is 50 µs, as long as a spin budget). Best effort: returns false where it is refused.
pub fn set_timer_slack(slack: Duration) -> bool {
    let ns = slack.as_nanos().clamp(1, u32::MAX as u128) as libc::c_ulong;
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument and touches no memory of ours.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns, 0, 0, 0) == 0 }
}

/// Predicts when the next message of a periodic stream (frames) arrives, from the arrival times
/// seen so far, so a receiver can sleep until just before it and spin only across the expected
/// arrival instead of paying the wake-up latency after it. Intervals far from the running
/// estimate (a pause, a restarted publisher) restart the estimate instead of skewing it.
#[derive(Debug, Clone, Default)]
pub struct ArrivalPredictor {
    last: Option<Instant>,
    period: Option<Duration>,
    /// Consecutive intervals that agreed with the estimate; predictions need a few.
    steady: u32,
    /// How late a timed sleep of this thread wakes (learnt; ~70 µs on these VMs).
    sleep_late: Option<Duration>,
    /// Arrivals seen while spinning / after a wake-up.
    caught: u64,
    woken: u64,
}

impl ArrivalPredictor {
    /// Intervals that agreed with the estimate before a prediction is made.
    const STEADY: u32 = 3;

    pub fn new() -> Self {
        Self::default()
    }

    /// Records that a message arrived at `at` (seen while spinning, so the time is exact).
    pub fn observe(&mut self, at: Instant) {
        self.record(at);
        self.caught += 1;
    }

    fn record(&mut self, at: Instant) {
        if let Some(last) = self.last {
            let interval = at.saturating_duration_since(last);
            match self.period {
                Some(p) if interval >= p / 2 && interval <= p * 3 / 2 => {
                    // EWMA with weight 1/8: follows a rate change within a few dozen frames.
                    let ns = (p.as_nanos() as u64 * 7 + interval.as_nanos() as u64) / 8;
                    self.period = Some(Duration::from_nanos(ns));
                    self.steady = self.steady.saturating_add(1);
                }
                _ => {
                    self.period = Some(interval);
                    self.steady = 0;
                }
            }
        }
        self.last = Some(at);
    }

    /// Records a message that was found after a wake-up (or pending on entry), so it arrived
    /// some time before `at`: it is counted as arriving half the spin budget earlier. That moves
    /// the next spin window earlier after a miss, so a receiver whose wake-up is slower than the
    /// window does not keep sleeping through it (each late sighting would otherwise push the
    /// window later), and it locks on once a message is caught while spinning.
    pub fn observe_woken(&mut self, at: Instant, spin: Duration) {
        self.record(at.checked_sub(spin / 2).unwrap_or(at));
        self.woken += 1;
    }

    /// Arrivals recorded with [`ArrivalPredictor::observe`] (caught while spinning) and with
    /// [`ArrivalPredictor::observe_woken`] (after a wake-up).
    pub fn counts(&self) -> (u64, u64) {
        (self.caught, self.woken)
    }

    /// Sleeps (not woken by messages) until about `at`, waking early by the learnt lateness of
    /// this thread's timed sleeps; learns from each sleep. Used only for the last stretch before
    /// a spin window (at most [`WAITSET_COARSE_MARGIN`]).
    pub fn sleep_until(&mut self, at: Instant) {
        let late = self.sleep_late.unwrap_or(Duration::from_micros(80));
        let now = Instant::now();
        let Some(target) = at.checked_sub(late).filter(|&t| t > now) else {
            return;
        };
        std::thread::sleep(target - now);
        let overshoot = Instant::now().saturating_duration_since(target);
        // EWMA with weight 1/4, capped so one preempted sleep cannot widen it for long.
        let overshoot = overshoot.min(Duration::from_micros(500));
        let ns = (late.as_nanos() as u64 * 3 + overshoot.as_nanos() as u64) / 4;
        self.sleep_late = Some(Duration::from_nanos(ns));
    }

    /// The estimated period once the stream has been steady for a few messages.
    pub fn period(&self) -> Option<Duration> {
        self.period.filter(|_| self.steady >= Self::STEADY)
    }

    /// When the next message is expected; `None` until the stream is steady.
    pub fn next_arrival(&self) -> Option<Instant> {
        Some(self.last? + self.period()?)
    }

    /// When a receiver with spin budget `budget` should start spinning: half the budget before
    /// the expected arrival, so the spin covers it from -budget/2 to +budget/2. `None` while the
    /// stream is not steady or the budget is zero (then just block).
    pub fn spin_start(&self, budget: Duration) -> Option<Instant> {
        if budget.is_zero() {
            return None;
        }
        self.next_arrival()?.checked_sub(budget / 2)
    }
}

impl<T: Debug + ZeroCopySend + 'static> Inbox<T> {
    /// True when a message is waiting to be received (does not consume it).
    pub fn has_pending(&self) -> Result<bool, ReceiveError> {
        self.subscriber.has_samples().map_err(|e| ReceiveError {
            service: self.name.to_string(),
            detail: format!("{e:?}"),
        })
    }

    /// Busy-polls the subscriber for at most `budget`; true as soon as a message is pending,
    /// false when the budget ran out. Bounded by design: callers spin for a short budget around
    /// an expected arrival, never indefinitely.
    pub fn spin_for(&self, budget: Duration) -> Result<bool, ReceiveError> {
        spin_until(Instant::now() + budget, || self.has_pending())
    }

    /// Spin-then-block: polls the subscriber for up to `spin` (catching a message that is about
    /// to arrive without paying the sleeping receiver's wake-up, ~60 µs on a VM), then sleeps in
    /// the listener until a notification arrives or `timeout` passes. Returns whether a message
    /// is pending. The listener's pending wake-ups are left for [`Inbox::latest`]/[`Inbox::drain`]
    /// to clear.
    pub fn wait_spin_then_block(
        &self,
        spin: Duration,
        timeout: Duration,
    ) -> Result<bool, ReceiveError> {
        if self.has_pending()? || (!spin.is_zero() && self.spin_for(spin)?) {
            return Ok(true);
        }
        self.listener
            .timed_wait(|_| {}, timeout)
            .map_err(|e| ReceiveError {
                service: self.name.to_string(),
                detail: format!("listener wait: {e:?}"),
            })?;
        self.has_pending()
    }
}

impl<T: Debug + ZeroCopySend + 'static> Inbox<T> {
    /// Spin-then-block around the expected arrival of a periodic stream. `waitset` must have
    /// this inbox's listener attached (it may hold other attachments, e.g. a periodic tick: their
    /// wake-ups make this return `false` early).
    ///
    /// It sleeps in the WaitSet (woken at once by a message) until shortly before the window
    /// that opens `spin / 2` before the arrival `predictor` expects, sleeps the last stretch
    /// precisely ([`ArrivalPredictor::sleep_until`]: iceoryx2's WaitSet and listener timeouts are
    /// only millisecond-accurate), polls the subscriber across the window for at most `spin`, and
    /// then sleeps in the WaitSet until a message comes or `timeout` passes. Without a prediction
    /// yet (or with `spin` zero) it is a plain WaitSet wait. Records the arrival in `predictor`
    /// and returns whether a message is pending.
    pub fn wait_expected(
        &self,
        waitset: &WaitSet<Ipc>,
        predictor: &mut ArrivalPredictor,
        spin: Duration,
        timeout: Duration,
    ) -> Result<bool, ReceiveError> {
        let wait_error = |e: iceoryx2::waitset::WaitSetRunError| ReceiveError {
            service: self.name.to_string(),
            detail: format!("WaitSet wait: {e:?}"),
        };
        let started = Instant::now();
        let deadline = started + timeout;
        if self.has_pending()? {
            // It came while the caller was busy: when exactly is unknown.
            predictor.observe_woken(Instant::now(), spin);
            return Ok(true);
        }
        if let Some(start) = predictor.spin_start(spin).filter(|&s| s < deadline) {
            let coarse_end = start.checked_sub(WAITSET_COARSE_MARGIN);
            if let Some(coarse_end) = coarse_end.filter(|&c| c > started) {
                waitset
                    .wait_and_process_once_with_timeout(
                        |_| CallbackProgression::Stop,
                        coarse_end - started,
                    )
                    .map_err(wait_error)?;
                if self.has_pending()? {
                    predictor.observe_woken(Instant::now(), spin);
                    return Ok(true);
                }
                if Instant::now() < coarse_end {
                    // Another attachment (a tick) woke the WaitSet: let the caller handle it.
                    return Ok(false);
                }
            }
            predictor.sleep_until(start);
            let end = (start + spin).min(deadline);
            if self.spin_until_pending(end)? {
                predictor.observe(Instant::now());
                return Ok(true);
            }
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if !left.is_zero() {
            waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, left)
                .map_err(wait_error)?;
        }
        let got = self.has_pending()?;
        if got {
            predictor.observe_woken(Instant::now(), spin);
        }
        Ok(got)
    }

    fn spin_until_pending(&self, end: Instant) -> Result<bool, ReceiveError> {
        spin_until(end, || self.has_pending())
    }
}

/// How long before a spin window the WaitSet sleep must end: its timeouts are rounded up to
/// whole milliseconds and a timed wake-up on these VMs comes ~90 µs late (more under load).
const WAITSET_COARSE_MARGIN: Duration = Duration::from_micros(2000);

/// Polls `ready` until it returns true or `deadline` passes (with a CPU pause hint between
/// polls); true when it did.
pub fn spin_until<E>(
    deadline: Instant,
    mut ready: impl FnMut() -> Result<bool, E>,
) -> Result<bool, E> {
    loop {
        if ready()? {
            return Ok(true);
        }
        if Instant::now() >= deadline {
            return Ok(false);
        }
        for _ in 0..16 {
            std::hint::spin_loop();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{CameraIntrinsics, PixelFormat, SourceKind};

    fn unique(prefix: &str) -> String {
        format!("{prefix}-{}", std::process::id())
    }

    #[test]
    fn frame_and_command_round_trip_in_one_process() {
        let node = create_node(&unique("schemas-test")).expect("node");
        let frames = frames(&node).expect("frames topic");
        let inbox = frames.subscriber().expect("subscriber");
        let outbox = frames.publisher().expect("publisher");
        let header = FrameHeader {
            source_kind: SourceKind::Synthetic,
            source_id: 7,
            format: PixelFormat::Gray8,
            width: 160,
            height: 120,
            seq: 0,
            capture_ns: 42,
            world_ns: 42,
            ego_speed_mps: f32::NAN,
            ego_yaw_rate_rps: f32::NAN,
            camera: CameraIntrinsics::UNKNOWN,
        };
        for seq in 0..3u64 {
            let h = FrameHeader { seq, ..header };
            let receivers = outbox
                .publish(&h, |px| px.fill(seq as u8 + 1))
                .expect("publish");
            assert_eq!(receivers, 1);
        }
        let latest = inbox.latest().expect("receive").expect("a frame");
        // Buffer of 2 with safe overflow: frame 0 was overwritten, frame 1 skipped, frame 2 kept.
        assert_eq!(latest.sample.seq, 2);
        assert_eq!(latest.skipped, 1);
        let (format, pixels) = latest.sample.image().expect("valid frame");
        assert_eq!(format, PixelFormat::Gray8);
        assert_eq!(pixels.len(), 19_200);
        assert!(pixels.iter().all(|&p| p == 3));

        let oversize = FrameHeader {
            width: 4000,
            ..header
        };
        assert!(matches!(
            outbox.publish(&oversize, |_| {}),
            Err(PublishError::Frame(_))
        ));
    }

    #[test]
    fn drain_returns_a_burst_larger_than_the_borrow_limit() {
        let node = create_node(&unique("schemas-drain")).expect("node");
        let topic = steering(&node).expect("steering topic");
        let inbox = topic.subscriber().expect("subscriber");
        let outbox = topic.publisher().expect("publisher");
        for seq in 0..10u64 {
            let mut cmd = SteerCommand::new();
            cmd.frame_seq = seq;
            outbox.send(cmd).expect("send");
        }
        let got: Vec<u64> = inbox
            .drain()
            .expect("drain")
            .iter()
            .map(|c| c.frame_seq)
            .collect();
        assert_eq!(got, (0..10).collect::<Vec<_>>());
    }

    /// A steering-typed topic of this test process alone (tests run in parallel, and other
    /// processes may use the real topics).
    fn private_topic(node: &IpcNode, test: &str) -> Topic<SteerCommand> {
        let name: &'static str =
            Box::leak(format!("dualdrive/test/{}/{test}", std::process::id()).into_boxed_str());
        open_topic(node, name, COMMAND_QOS).expect("private topic")
    }

    #[test]
    fn spin_then_block_returns_pending_at_once_and_times_out_when_idle() {
        let node = create_node(&unique("schemas-spin")).expect("node");
        let topic = private_topic(&node, "idle");
        let inbox = topic.subscriber().expect("subscriber");
        let outbox = topic.publisher().expect("publisher");

        // Nothing sent: spins for its budget, then sleeps until the timeout.
        let started = Instant::now();
        let got = inbox
            .wait_spin_then_block(Duration::from_micros(200), Duration::from_millis(20))
            .expect("wait");
        let waited = started.elapsed();
        assert!(!got);
        assert!(waited >= Duration::from_millis(19), "{waited:?}");
        assert!(waited < Duration::from_secs(2), "{waited:?}");

        // A message already pending: returned without sleeping, and not consumed.
        outbox.send(SteerCommand::new()).expect("send");
        let started = Instant::now();
        assert!(inbox
            .wait_spin_then_block(Duration::from_micros(200), Duration::from_secs(5))
            .expect("wait"));
        assert!(started.elapsed() < Duration::from_secs(1));
        assert_eq!(inbox.drain().expect("drain").len(), 1);

        // Zero spin budget: a plain blocking wait.
        assert!(!inbox
            .wait_spin_then_block(Duration::ZERO, Duration::from_millis(5))
            .expect("wait"));
        assert!(!inbox.spin_for(Duration::from_micros(100)).expect("spin"));
    }

    #[test]
    fn spin_then_block_is_woken_by_a_message_from_another_thread() {
        let node = create_node(&unique("schemas-spin-rx")).expect("node");
        let topic = private_topic(&node, "woken");
        let inbox = topic.subscriber().expect("subscriber");
        let name = unique("schemas-spin-tx");
        // The publisher must outlive the receive: its samples live in its own data segment.
        let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
        let sender = std::thread::spawn(move || {
            let node = create_node(&name).expect("node");
            let outbox = private_topic(&node, "woken")
                .publisher()
                .expect("publisher");
            std::thread::sleep(Duration::from_millis(50));
            outbox.send(SteerCommand::new()).expect("send");
            let _ = done_rx.recv_timeout(Duration::from_secs(20));
        });
        let started = Instant::now();
        let mut got = false;
        while !got && started.elapsed() < Duration::from_secs(10) {
            got = inbox
                .wait_spin_then_block(Duration::from_micros(100), Duration::from_secs(10))
                .expect("wait");
        }
        let waited = started.elapsed();
        let _ = done_tx.send(());
        sender.join().expect("sender thread");
        assert!(got, "the message never arrived");
        assert!(waited >= Duration::from_millis(40), "{waited:?}");
    }

    #[test]
    fn wait_expected_sleeps_until_the_window_and_times_out() {
        let node = create_node(&unique("schemas-expected")).expect("node");
        let topic = private_topic(&node, "expected");
        let inbox = topic.subscriber().expect("subscriber");
        let outbox = topic.publisher().expect("publisher");
        let mut predictor = ArrivalPredictor::new();
        let spin = Duration::from_micros(200);
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .expect("waitset");
        let _guard = waitset
            .attach_notification(inbox.listener())
            .expect("attach");
        // Learn a 5 ms stream, then let it stop: the wait must still end at its timeout. On a
        // loaded machine a sleep can overrun and restart the learning, so send until it is
        // steady (6 regular intervals), within a bound.
        for _ in 0..300 {
            outbox.send(SteerCommand::new()).expect("send");
            assert!(inbox
                .wait_expected(&waitset, &mut predictor, spin, Duration::from_secs(1))
                .expect("wait"));
            let _ = inbox.drain().expect("drain");
            if predictor.period().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(
            predictor.period().is_some(),
            "no steady period in 300 messages"
        );
        let started = Instant::now();
        assert!(!inbox
            .wait_expected(&waitset, &mut predictor, spin, Duration::from_millis(30))
            .expect("wait"));
        let waited = started.elapsed();
        assert!(waited >= Duration::from_millis(29), "{waited:?}");
        assert!(waited < Duration::from_secs(2), "{waited:?}");
    }

    #[test]
    fn arrival_predictor_learns_a_period_and_restarts_on_a_gap() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut p = ArrivalPredictor::new();
        assert!(p.spin_start(Duration::from_micros(100)).is_none());
        for i in 0..6u64 {
            p.observe(t0 + ms(10 * i));
        }
        assert_eq!(p.period(), Some(ms(10)));
        assert_eq!(p.next_arrival(), Some(t0 + ms(60)));
        assert_eq!(
            p.spin_start(Duration::from_micros(200)),
            Some(t0 + ms(60) - Duration::from_micros(100))
        );
        assert!(p.spin_start(Duration::ZERO).is_none());
        // A pause of a second: no prediction until the stream is steady again.
        p.observe(t0 + ms(1050));
        assert!(p.next_arrival().is_none());
        for i in 1..=4u64 {
            p.observe(t0 + ms(1050 + 20 * i));
        }
        assert_eq!(p.period(), Some(ms(20)));
    }

    #[test]
    fn spin_budget_parses_and_clamps() {
        assert_eq!(parse_spin_us("150"), Some(Duration::from_micros(150)));
        assert_eq!(parse_spin_us(" 0 "), Some(Duration::ZERO));
        assert_eq!(parse_spin_us("999999"), Some(MAX_SPIN));
        assert_eq!(parse_spin_us("fast"), None);
    }
}
