//! Zero-copy links between stages: an iceoryx2 publish/subscribe service in
//! shared memory, paired with an event service so the receiving stage sleeps
//! until data arrives instead of spinning.
//!
//! Each stage thread creates its own node and ports (iceoryx2 ports belong to
//! the thread that made them). A full queue refuses the new sample instead of
//! blocking the sender (backpressure `DiscardData`): the sender sees that the
//! frame reached nobody and accounts it as dropped (`overrun`) on the spot, so
//! frame accounting stays exact without sequence-gap bookkeeping downstream.

use iceoryx2::node::NodeCreationFailure;
use iceoryx2::port::listener::{Listener, ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::service_name::ServiceNameError;
use std::fmt::Debug;
use std::time::Duration;

/// How many samples a subscriber queues before the oldest is overwritten.
pub const QUEUE_DEPTH: usize = 4;

/// Most publishers of a merged link: into "matches" the match and track
/// stages send their pairs, and capture, undistort and ORB their drop markers.
pub const MERGED_PUBLISHERS: usize = 5;

/// What went wrong on a link, with iceoryx2's own error kept (`source`).
#[derive(Debug, thiserror::Error)]
pub enum ChannelError {
    #[error("iceoryx2 node name {name:?} is not valid")]
    NodeName { name: String, source: SemanticStringError },
    #[error("iceoryx2 service name {name:?} is not valid")]
    ServiceName { name: String, source: ServiceNameError },
    #[error("creating the iceoryx2 node {node:?} (is /dev/shm writable and not full?)")]
    Node { node: String, source: NodeCreationFailure },
    #[error("opening link {link:?} (another appliance with the same instance name, or leftovers of a crashed one?)")]
    Service { link: String, source: PublishSubscribeOpenOrCreateError },
    #[error("opening the wake-up event of link {link:?}")]
    Event { link: String, source: EventOpenOrCreateError },
    #[error("creating a publisher on link {link:?}")]
    Publisher { link: String, source: PublisherCreateError },
    #[error("creating a subscriber on link {link:?}")]
    Subscriber { link: String, source: SubscriberCreateError },
    #[error("creating a notifier on link {link:?}")]
    Notifier { link: String, source: NotifierCreateError },
    #[error("creating a listener on link {link:?}")]
    Listener { link: String, source: ListenerCreateError },
    #[error("loaning a sample")]
    Loan(#[source] LoanError),
    #[error("sending a sample")]
    Send(#[source] SendError),
    #[error("receiving a sample")]
    Receive(#[source] ReceiveError),
    #[error("waiting for a sample")]
    Wait(#[source] ListenerWaitError),
}

pub type Result<T, E = ChannelError> = std::result::Result<T, E>;

/// A name space for one running appliance: `tiltcam/<instance>/<link>`. Tests
/// give each appliance its own instance so runs never see each other.
#[derive(Clone, Debug)]
pub struct Links {
    pub instance: String,
}

pub struct Tx<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> {
    pub publisher: Publisher<ipc::Service, P, H>,
    notifier: Notifier<ipc::Service>,
}

pub struct Rx<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<ipc::Service, P, H>,
    listener: Listener<ipc::Service>,
}

impl<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> Tx<P, H> {
    /// Wake the receiving stage after a `send`.
    pub fn notify(&self) {
        // A failed notify only means nobody listens (shutdown); the sample is queued anyway.
        let _ = self.notifier.notify();
    }

    /// After `send`: true when the sample reached the next stage (which is
    /// then woken), false when its queue was full (the caller accounts the
    /// frame as an overrun).
    pub fn delivered(&self, sent: Result<usize, iceoryx2::port::SendError>) -> Result<bool> {
        match sent.map_err(ChannelError::Send)? {
            0 => Ok(false),
            _ => {
                self.notify();
                Ok(true)
            }
        }
    }
}

impl<T: Debug + ZeroCopySend + bytemuck::Zeroable + 'static> Tx<T, ()> {
    /// Loan a sample, zeroed, ready to fill in place.
    pub fn loan_zeroed(&self) -> Result<iceoryx2::sample_mut::SampleMut<ipc::Service, T, ()>> {
        let mut s = self.publisher.loan_uninit().map_err(ChannelError::Loan)?;
        // SAFETY: T: Zeroable, so the zeroed memory holds a valid T.
        unsafe {
            std::ptr::write_bytes(s.payload_mut().as_mut_ptr(), 0, 1);
            Ok(s.assume_init())
        }
    }
}

impl<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> Rx<P, H> {
    fn take(&self) -> Result<Option<Sample<ipc::Service, P, H>>>
    where
        Subscriber<ipc::Service, P, H>: Receive<P, H>,
    {
        self.subscriber.receive_one()
    }

    /// The next sample, waiting at most `timeout` for one to arrive.
    pub fn recv(&self, timeout: Duration) -> Result<Option<Sample<ipc::Service, P, H>>>
    where
        Subscriber<ipc::Service, P, H>: Receive<P, H>,
    {
        if let Some(s) = self.take()? {
            return Ok(Some(s));
        }
        if timeout.is_zero() {
            return Ok(None);
        }
        // Consume the wake-ups that came with samples already taken, then wait.
        self.listener.timed_wait(|_| {}, timeout).map_err(ChannelError::Wait)?;
        self.take()
    }
}

/// `Subscriber::receive` exists separately for sized and slice payloads; this
/// trait lets `Rx::recv` serve both.
pub trait Receive<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> {
    fn receive_one(&self) -> Result<Option<Sample<ipc::Service, P, H>>>;
}

impl<P: Debug + ZeroCopySend + 'static, H: Debug + ZeroCopySend + 'static> Receive<P, H>
    for Subscriber<ipc::Service, P, H>
{
    fn receive_one(&self) -> Result<Option<Sample<ipc::Service, P, H>>> {
        self.receive().map_err(ChannelError::Receive)
    }
}

impl<H: Debug + ZeroCopySend + 'static> Receive<[u8], H> for Subscriber<ipc::Service, [u8], H> {
    fn receive_one(&self) -> Result<Option<Sample<ipc::Service, [u8], H>>> {
        self.receive().map_err(ChannelError::Receive)
    }
}

/// One node per stage thread.
pub fn node(stage: &str) -> Result<Node<ipc::Service>> {
    let name = NodeName::new(stage).map_err(|source| ChannelError::NodeName { name: stage.into(), source })?;
    NodeBuilder::new()
        .config(&quiet_config())
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|source| ChannelError::Node { node: stage.into(), source })
}

/// iceoryx2's settings, given explicitly (without a config file it would
/// warn on every start that it uses its defaults), with its root folder
/// (where it keeps the registry of nodes and services) in
/// [`ipc_root`]. Computed once: every port is made with the same.
fn quiet_config() -> Config {
    static CONFIG: std::sync::OnceLock<Config> = std::sync::OnceLock::new();
    CONFIG
        .get_or_init(|| {
            let mut c = Config::default();
            if let Some(root) = ipc_root() {
                match Path::new(root.as_bytes()) {
                    Ok(p) => c.global.set_root_path(&p),
                    Err(e) => tracing::error!("iceoryx2 root {root}: {e:?}; using iceoryx2's default"),
                }
            }
            c
        })
        .clone()
}

/// Where iceoryx2 keeps its registry: under the service's runtime
/// directory when systemd gives one (`RuntimeDirectory=` sets
/// `RUNTIME_DIRECTORY`), so that the registry and the shared memory it
/// describes share a lifetime — a private /tmp would lose the registry at
/// every restart and leave the segments in /dev/shm for good. Elsewhere
/// iceoryx2's default (/tmp/iceoryx2/).
pub fn ipc_root() -> Option<String> {
    let dir = std::env::var("RUNTIME_DIRECTORY").ok()?;
    // systemd may list several directories, colon-separated: the first is ours.
    let first = dir.split(':').next().filter(|d| d.starts_with('/'))?;
    Some(format!("{}/iceoryx2/", first.trim_end_matches('/')))
}

/// Remove what crashed earlier runs left in shared memory and in the
/// iceoryx2 root ([`super::stale_nodes`]).
pub fn cleanup_dead_nodes() {
    let config = quiet_config();
    if let Some(root) = ipc_root() {
        super::stale_nodes::install_as_global(&config, &root);
    }
    super::stale_nodes::free_dead_nodes(&config);
}

impl Links {
    pub fn new(instance: impl Into<String>) -> Self {
        Links { instance: instance.into() }
    }

    fn service_name(&self, link: &str) -> Result<ServiceName> {
        let s = format!("tiltcam/{}/{}", self.instance, link);
        ServiceName::new(&s).map_err(|source| ChannelError::ServiceName { name: s.clone(), source })
    }

    fn event_pair(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
        node.service_builder(&self.service_name(&format!("{link}/ready"))?)
            .event()
            .max_notifiers(MERGED_PUBLISHERS)
            .max_listeners(2)
            .max_nodes(8)
            .open_or_create()
            .map_err(|source| ChannelError::Event { link: link.into(), source })
    }

    /// The image service: a byte slice of pixels with a header `H`.
    fn frame_service<H: Debug + ZeroCopySend + 'static>(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
    ) -> Result<PubSubFactory<[u8], H>> {
        let b = node.service_builder(&self.service_name(link)?).publish_subscribe::<[u8]>().user_header::<H>();
        link_settings(b).open_or_create().map_err(|source| ChannelError::Service { link: link.into(), source })
    }

    /// A fixed-size message service (features, matches) with up to `publishers` senders.
    fn message_service<T: Debug + ZeroCopySend + 'static>(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
        publishers: usize,
    ) -> Result<PubSubFactory<T, ()>> {
        let b = node.service_builder(&self.service_name(link)?).publish_subscribe::<T>();
        link_settings(b)
            .max_publishers(publishers)
            .open_or_create()
            .map_err(|source| ChannelError::Service { link: link.into(), source })
    }

    fn notifier(&self, node: &Node<ipc::Service>, link: &str) -> Result<Notifier<ipc::Service>> {
        self.event_pair(node, link)?
            .notifier_builder()
            .create()
            .map_err(|source| ChannelError::Notifier { link: link.into(), source })
    }

    fn listener(&self, node: &Node<ipc::Service>, link: &str) -> Result<Listener<ipc::Service>> {
        self.event_pair(node, link)?
            .listener_builder()
            .create()
            .map_err(|source| ChannelError::Listener { link: link.into(), source })
    }

    /// Image link sender; frames of up to `max_len` pixels.
    pub fn frames_tx<H: Debug + ZeroCopySend + 'static>(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
        max_len: usize,
    ) -> Result<Tx<[u8], H>> {
        let publisher = self
            .frame_service(node, link)?
            .publisher_builder()
            .initial_max_slice_len(max_len)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .max_loaned_samples(2)
            .create()
            .map_err(|source| ChannelError::Publisher { link: link.into(), source })?;
        Ok(Tx { publisher, notifier: self.notifier(node, link)? })
    }

    pub fn frames_rx<H: Debug + ZeroCopySend + 'static>(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
    ) -> Result<Rx<[u8], H>> {
        let subscriber = self
            .frame_service(node, link)?
            .subscriber_builder()
            .create()
            .map_err(|source| ChannelError::Subscriber { link: link.into(), source })?;
        Ok(Rx { subscriber, listener: self.listener(node, link)? })
    }

    /// A second reader of an image link that is never woken by it: it takes
    /// what is queued when something else tells it to (the pose stage reads
    /// a keyframe's image when the keyframe's matches arrive).
    pub fn frames_peek<H: Debug + ZeroCopySend + 'static>(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
        seq_of: fn(&H) -> u64,
    ) -> Result<FramePeek<H>> {
        let subscriber = self
            .frame_service(node, link)?
            .subscriber_builder()
            .create()
            .map_err(|source| ChannelError::Subscriber { link: link.into(), source })?;
        Ok(FramePeek { subscriber, held: None, seq_of })
    }

    pub fn tx<T: Debug + ZeroCopySend + 'static>(&self, node: &Node<ipc::Service>, link: &str) -> Result<Tx<T, ()>> {
        self.tx_of::<T>(node, link, 1)
    }

    pub fn rx<T: Debug + ZeroCopySend + 'static>(&self, node: &Node<ipc::Service>, link: &str) -> Result<Rx<T, ()>> {
        self.rx_of::<T>(node, link, 1)
    }

    /// A link several stages publish into and one stage receives from
    /// (match, track and the drop markers → pose): one queue per publisher,
    /// one wake-up event for all. Every port of the link must be made with these two.
    pub fn merged_tx<T: Debug + ZeroCopySend + 'static>(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
    ) -> Result<Tx<T, ()>> {
        self.tx_of::<T>(node, link, MERGED_PUBLISHERS)
    }

    pub fn merged_rx<T: Debug + ZeroCopySend + 'static>(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
    ) -> Result<Rx<T, ()>> {
        self.rx_of::<T>(node, link, MERGED_PUBLISHERS)
    }

    fn tx_of<T: Debug + ZeroCopySend + 'static>(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
        publishers: usize,
    ) -> Result<Tx<T, ()>> {
        let publisher = self
            .message_service::<T>(node, link, publishers)?
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .max_loaned_samples(2)
            .create()
            .map_err(|source| ChannelError::Publisher { link: link.into(), source })?;
        Ok(Tx { publisher, notifier: self.notifier(node, link)? })
    }

    fn rx_of<T: Debug + ZeroCopySend + 'static>(
        &self,
        node: &Node<ipc::Service>,
        link: &str,
        publishers: usize,
    ) -> Result<Rx<T, ()>> {
        let subscriber = self
            .message_service::<T>(node, link, publishers)?
            .subscriber_builder()
            .create()
            .map_err(|source| ChannelError::Subscriber { link: link.into(), source })?;
        Ok(Rx { subscriber, listener: self.listener(node, link)? })
    }
}

/// An image link read by frame number: `Links::frames_peek`.
pub struct FramePeek<H: Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<ipc::Service, [u8], H>,
    /// A frame newer than the one last asked for, kept for the next ask.
    held: Option<Sample<ipc::Service, [u8], H>>,
    /// The frame number in a header.
    seq_of: fn(&H) -> u64,
}

impl<H: Debug + ZeroCopySend + 'static> FramePeek<H> {
    /// The image of frame `seq` if it is queued; older ones are released on
    /// the way, a newer one is kept for later. Never waits, never copies.
    pub fn find(&mut self, seq: u64) -> Result<Option<Sample<ipc::Service, [u8], H>>> {
        loop {
            let s = match self.held.take() {
                Some(s) => s,
                None => match self.subscriber.receive_one()? {
                    Some(s) => s,
                    None => return Ok(None),
                },
            };
            let got = (self.seq_of)(s.user_header());
            if got == seq {
                return Ok(Some(s));
            }
            if got > seq {
                self.held = Some(s);
                return Ok(None);
            }
        }
    }
}

type PubSubFactory<P, H> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, P, H>;

/// Every link has the same shape: one publisher, a short queue that refuses
/// (rather than overwrites) when full, no history for late subscribers.
fn link_settings<P: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend>(
    b: iceoryx2::service::builder::publish_subscribe::Builder<P, H, ipc::Service>,
) -> iceoryx2::service::builder::publish_subscribe::Builder<P, H, ipc::Service> {
    b.enable_safe_overflow(false)
        .subscriber_max_buffer_size(QUEUE_DEPTH)
        .history_size(0)
        .max_publishers(1)
        .max_subscribers(2)
        .max_nodes(8)
}
