//! Service names, QoS and the one way every process opens them.
//!
//! Each topic is a publish-subscribe service plus an event service of the same name: publishers
//! notify after each send so subscribers sleep in a WaitSet instead of polling (busy polling
//! starves a 2-core machine), and the event service's dead-notifier event wakes listeners when a
//! peer dies.

use std::fmt::Debug;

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
}
