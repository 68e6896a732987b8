//! The OPC UA server's thread: async-opcua's server on a tokio runtime of its
//! own (two workers, named "opcua"), at normal priority and kept off the
//! cores the real-time stages are pinned to, and the publisher beside it,
//! which takes every new measurement from the pose stage's latest-value slot
//! (the one the Modbus writer reads) and the supervisor's alarm, and sets
//! the variables: the subscriptions see each change.

use super::certificate::{self, Outcome};
use super::config::{Endpoint, OpcuaConfig};
use super::error::OpcuaServerError;
use super::events::AlarmEvents;
use super::model::{self, Identity, Nodes};
use super::quality::{device_health, value_status, DeviceHealth};
use super::users::{read_users, Operators, User};
use crate::messages::{AlarmCode, InvalidReason, Measurement, FRAME_KIND_KEYFRAME};
use crate::plc::client::{WriterShared, E2E_HIGHEST_US, E2E_LOWEST_US, E2E_SIGFIG};
use crate::rt::clock::monotonic_ns;
use crate::rt::latest::Latest;
use crate::telemetry::live::LiveLatency;
use hdrhistogram::Histogram;
use opcua::nodes::Event;
use opcua::server::diagnostics::NamespaceMetadata;
use opcua::server::node_manager::memory::{simple_node_manager, SimpleNodeManager};
use opcua::server::{
    Server, ServerBuilder, ServerEndpoint, ServerHandle, ServerUserToken, SubscriptionCache, ANONYMOUS_USER_TOKEN_ID,
};
use opcua::types::{DataValue, DateTime, LocalizedText, NodeId, StatusCode, Variant};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// How often the publisher looks for a new measurement or alarm. The slot's
/// wake-up belongs to the Modbus writer (one waiter), so this side polls:
/// a frame period is tens of ms, so no measurement is missed, and each waits
/// at most this long before it reaches the subscriptions.
pub const POLL_PERIOD: Duration = Duration::from_millis(1);

/// The subscriptions' own timer, and the shortest publishing interval a client may ask for.
const SUBSCRIPTION_TICK_MS: u64 = 5;

/// The deepest queue a monitored item may ask for: a second of frames at
/// 60 fps and more, so a client with a long publishing interval still gets every one.
const MAX_QUEUE: usize = 256;

/// What the methods ask the appliance to do (the PLC's commands 1, 3 and 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    ReReference,
    ForceKeyframe,
    AckAlarms,
}

/// Carries a command out and answers (on a worker thread of the server's
/// runtime; it may block until the appliance answers).
pub type CommandRunner = Arc<dyn Fn(Command) -> Result<String, String> + Send + Sync>;

/// What the server is given of the running appliance.
pub struct OpcuaInputs {
    /// The pose stage's latest-value slot.
    pub latest: Arc<Latest<Measurement>>,
    /// The supervisor's alarm and status bits.
    pub writer: Arc<WriterShared>,
    pub commands: CommandRunner,
    /// The cores the stages are pinned to, which the server's threads keep off.
    pub rt_cores: Vec<usize>,
    /// Where the publish latency goes for `/metrics`, beside the Modbus writer's.
    pub live: Arc<LiveLatency>,
}

/// What the server did, when it ends: its own publish latency (capture →
/// the value handed to the subscriptions), beside the Modbus writer's.
#[derive(Debug, Clone)]
pub struct OpcuaStats {
    /// Measurements published to the address space.
    pub published: u64,
    /// Measurements overwritten in the slot before the publisher took them.
    pub superseded: u64,
    pub publish_us: Histogram<u64>,
}

/// The running server.
pub struct OpcuaServer {
    url: String,
    handle: ServerHandle,
    thread: Option<JoinHandle<Option<OpcuaStats>>>,
}

/// What the server's thread builds the server from.
struct Prepared {
    cfg: OpcuaConfig,
    endpoint: Endpoint,
    users: Vec<User>,
    inputs: OpcuaInputs,
}

/// A built server: its handle, the publisher and the slot it reads.
type Built = (Server, ServerHandle, Publisher, Arc<Latest<Measurement>>);

impl Prepared {
    /// The server, its model and methods, and the publisher (inside the runtime).
    fn build(self) -> Result<Built, OpcuaServerError> {
        let Prepared { cfg, endpoint, users, inputs } = self;
        let serial = cfg.serial();
        let namespace = cfg.namespace();
        let certificate = certificate::certificate_path(&cfg.pki_dir);
        match certificate::at_start(&cfg)? {
            Outcome::Kept { thumbprint } => {
                tracing::info!("OPC UA: the server's certificate {} (thumbprint {thumbprint})", certificate.display())
            }
            Outcome::Made { thumbprint } => eprintln!(
                "tiltcam: OPC UA: no server certificate was installed: made {} (thumbprint {thumbprint}); make it at install with `tiltcam opcua-cert`",
                certificate.display()
            ),
        }
        let (server, handle) =
            builder(&cfg, &endpoint, &users).build().map_err(|e| OpcuaServerError::Build { detail: e.to_string() })?;
        let manager = handle
            .node_managers()
            .get_of_type::<SimpleNodeManager>()
            .ok_or(OpcuaServerError::Missing { what: "node manager" })?;
        let ns = handle.get_namespace_index(&namespace).ok_or(OpcuaServerError::Missing { what: "namespace" })?;
        let who = Identity {
            manufacturer: "tiltcam developers".into(),
            model: "tiltcam vision inclinometer".into(),
            serial,
            software_revision: env!("CARGO_PKG_VERSION").into(),
            range_deg: cfg.range_deg,
        };
        let nodes = model::build(&mut manager.address_space().write(), ns, &who);
        for (id, command) in
            nodes.methods.iter().zip([Command::ReReference, Command::ForceKeyframe, Command::AckAlarms])
        {
            let run = inputs.commands.clone();
            manager.inner().add_method_callback(id.clone(), move |_args| {
                match tokio::task::block_in_place(|| run(command)) {
                    Ok(answer) => Ok(vec![Variant::from(answer)]),
                    Err(why) => {
                        tracing::warn!("OPC UA {command:?} refused: {why}");
                        Err(StatusCode::BadInvalidState)
                    }
                }
            });
        }
        let publisher = Publisher::new(manager, handle.subscriptions().clone(), nodes, inputs.writer, inputs.live);
        Ok((server, handle, publisher, inputs.latest))
    }
}

fn builder(cfg: &OpcuaConfig, endpoint: &Endpoint, users: &[User]) -> ServerBuilder {
    let namespace = cfg.namespace();
    let mut b = ServerBuilder::new()
        .application_name(certificate::APPLICATION_NAME)
        .application_uri(certificate::application_uri(cfg))
        .product_uri(certificate::PRODUCT_URI)
        .host(endpoint.host.clone())
        .port(endpoint.addr.port())
        .pki_dir(cfg.pki_dir.clone())
        // The certificate is made at install (certificate.rs), never over an existing one.
        .create_sample_keypair(false)
        .certificate_path(certificate::CERTIFICATE_FILE)
        .private_key_path(certificate::PRIVATE_KEY_FILE)
        .trust_client_certs(false)
        .discovery_urls(vec!["/".to_owned()])
        .subscription_poll_interval_ms(SUBSCRIPTION_TICK_MS)
        .diagnostics_enabled(false)
        .with_authenticator(Arc::new(Operators::new(users)))
        .with_node_manager(simple_node_manager(
            NamespaceMetadata { namespace_uri: namespace, ..Default::default() },
            "tiltcam",
        ));
    let limits = &mut b.limits_mut().subscriptions;
    limits.min_sampling_interval_ms = 0.0;
    limits.min_publishing_interval_ms = SUBSCRIPTION_TICK_MS as f64;
    limits.max_monitored_item_queue_size = MAX_QUEUE;
    if endpoint.is_loopback() {
        b = b.add_endpoint("none", ServerEndpoint::new_none("/", &[ANONYMOUS_USER_TOKEN_ID.to_owned()]));
    }
    if !users.is_empty() {
        // The endpoint names its users by id; the config must know them too.
        for u in users {
            b = b.add_user_token(u.token_id(), ServerUserToken::user_pass(u.name.clone(), u.password.clone()));
        }
        let ids: Vec<String> = users.iter().map(User::token_id).collect();
        b = b.add_endpoint("basic256sha256_sign_encrypt", ServerEndpoint::new_basic256sha256_sign_encrypt("/", &ids));
    }
    b
}

impl OpcuaServer {
    /// Listen on `cfg.endpoint` and serve the model from a new thread named
    /// "opcua". Returns once the socket listens.
    pub fn start(cfg: &OpcuaConfig, inputs: OpcuaInputs) -> Result<OpcuaServer, OpcuaServerError> {
        cfg.check()?;
        let url = cfg.endpoint.as_deref().ok_or(OpcuaServerError::NoEndpoint)?;
        let endpoint = Endpoint::parse(url)?;
        let users = cfg.users_file.as_deref().map(read_users).transpose()?.unwrap_or_default();
        if users.is_empty() && !endpoint.is_loopback() {
            return Err(OpcuaServerError::AnonymousRemote { url: url.to_string() });
        }
        let listener = std::net::TcpListener::bind(endpoint.addr)
            .map_err(|source| OpcuaServerError::Listen { url: url.to_string(), source })?;
        let socket = |what| move |source| OpcuaServerError::Socket { what, source };
        listener.set_nonblocking(true).map_err(socket("the listening socket"))?;
        let bound = listener.local_addr().map_err(socket("the listening socket's address"))?;
        let endpoint = Endpoint { addr: bound, ..endpoint };
        let prepared = Prepared { cfg: cfg.clone(), endpoint: endpoint.clone(), users, inputs };
        let (ready_tx, ready) = std::sync::mpsc::sync_channel::<Result<ServerHandle, String>>(1);
        let thread = std::thread::Builder::new()
            .name("opcua".into())
            .spawn(move || {
                let rt_cores = prepared.inputs.rt_cores.clone();
                if crate::rt::thread::keep_off_cores(&rt_cores).is_none() && !rt_cores.is_empty() {
                    tracing::info!("opcua: every core runs a stage; the server shares them at normal priority");
                }
                // The runtime's workers start from this thread, off the stages' cores like it.
                let rt = match tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(2)
                    .thread_name("opcua")
                    .enable_all()
                    .build()
                {
                    Ok(rt) => rt,
                    Err(e) => {
                        let _ = ready_tx.send(Err(format!("opcua: no tokio runtime: {e}")));
                        return None;
                    }
                };
                // The server's parts start tasks as they are built: inside the runtime.
                let entered = rt.enter();
                let (server, handle, publisher, latest) = match prepared.build() {
                    Ok(p) => p,
                    Err(e) => {
                        let _ = ready_tx.send(Err(crate::rt::error_chain::chain(&e)));
                        return None;
                    }
                };
                drop(entered);
                let token = handle.token().clone();
                let _ = ready_tx.send(Ok(handle));
                rt.block_on(async move {
                    let listener = match tokio::net::TcpListener::from_std(listener) {
                        Ok(l) => l,
                        Err(e) => {
                            tracing::error!("opcua: {e}");
                            return None;
                        }
                    };
                    let publishing = tokio::spawn(publisher.run(latest, token));
                    if let Err(e) = server.run_with(listener).await {
                        tracing::error!("opcua: the server ended: {e}");
                    }
                    publishing.await.ok()
                })
            })
            .map_err(OpcuaServerError::Thread)?;
        let handle = match ready.recv_timeout(Duration::from_secs(60)) {
            Ok(Ok(h)) => h,
            Ok(Err(detail)) => return Err(OpcuaServerError::Start { detail }),
            Err(_) => return Err(OpcuaServerError::StartTimeout),
        };
        Ok(OpcuaServer { url: format!("opc.tcp://{}:{}/", endpoint.host, bound.port()), handle, thread: Some(thread) })
    }

    /// The endpoint URL clients connect to (the port chosen when the endpoint asked for port 0).
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Close every session, stop serving and wait for the thread: what it published.
    pub fn stop(mut self) -> OpcuaStats {
        self.handle.cancel();
        let stats = self.thread.take().and_then(|t| t.join().ok()).flatten();
        stats.unwrap_or_else(|| OpcuaStats { published: 0, superseded: 0, publish_us: new_histogram() })
    }
}

fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(E2E_LOWEST_US, E2E_HIGHEST_US, E2E_SIGFIG).expect("valid histogram bounds")
}

/// CLOCK_MONOTONIC ns as an OPC UA DateTime (100 ns ticks since 1601), through the wall clock now.
fn wall_time(monotonic: u64, now_monotonic: u64, now_unix_ns: u64) -> DateTime {
    const UNIX_EPOCH_TICKS: i64 = 116_444_736_000_000_000;
    let unix_ns = now_unix_ns.saturating_sub(now_monotonic.saturating_sub(monotonic));
    DateTime::from(UNIX_EPOCH_TICKS + (unix_ns / 100) as i64)
}

/// Sets the variables from the slot and the supervisor.
struct Publisher {
    manager: Arc<SimpleNodeManager>,
    subscriptions: Arc<SubscriptionCache>,
    nodes: Nodes,
    writer: Arc<WriterShared>,
    live: Arc<LiveLatency>,
    stats: OpcuaStats,
    /// The tilt and sigma of the last valid measurement (what an invalid one shows, as in the registers).
    last_valid: [f64; 4],
    heartbeat: u16,
    events: AlarmEvents,
    /// Alarm, status bits, re-reference in progress: the alarm nodes are set when they change.
    shown: Option<(AlarmCode, u16, bool)>,
    /// The current measurement's capture time as a wall time, converted
    /// once: published again under a new alarm it keeps the same
    /// SourceTimestamp.
    captured: DateTime,
}

impl Publisher {
    fn new(
        manager: Arc<SimpleNodeManager>,
        subscriptions: Arc<SubscriptionCache>,
        nodes: Nodes,
        writer: Arc<WriterShared>,
        live: Arc<LiveLatency>,
    ) -> Publisher {
        Publisher {
            manager,
            subscriptions,
            nodes,
            writer,
            live,
            stats: OpcuaStats { published: 0, superseded: 0, publish_us: new_histogram() },
            last_valid: [0.0; 4],
            heartbeat: 0,
            events: AlarmEvents::new(),
            shown: None,
            captured: DateTime::null(),
        }
    }

    /// Until the server stops: every new measurement, and every alarm change
    /// (a fault shows at once, even when no measurement comes any more).
    async fn run(mut self, latest: Arc<Latest<Measurement>>, stop: tokio_util::sync::CancellationToken) -> OpcuaStats {
        let mut tick = tokio::time::interval(POLL_PERIOD);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        // What the alarm nodes, the health and the events are made from, as last seen.
        let (mut seen, mut supervision, mut current) = (0u64, None, None::<Measurement>);
        loop {
            tokio::select! {
                _ = tick.tick() => {}
                _ = stop.cancelled() => break,
            }
            let newer = latest.newer_than(seen);
            let w = &self.writer;
            let inputs = Some((w.supervision_version(), w.rereferencing(), w.active_alarm_mask()));
            if newer.is_none() && inputs == supervision {
                continue;
            }
            supervision = inputs;
            let fresh = newer.is_some();
            if let Some((v, m)) = newer {
                if seen != 0 {
                    self.stats.superseded += v - seen - 1;
                }
                seen = v;
                current = Some(m);
            }
            let Some(m) = current else {
                self.publish_alarms();
                continue;
            };
            self.publish(&m, fresh);
        }
        self.stats
    }

    fn set(&self, values: Vec<(&NodeId, DataValue)>) {
        let values = values.into_iter().map(|(id, v)| (id, None, v));
        if let Err(e) = self.manager.set_values(&self.subscriptions, values) {
            tracing::warn!("opcua: setting the variables: {e}");
        }
    }

    /// The alarm, the active alarm groups and the health, when they changed.
    fn publish_alarms(&mut self) {
        let raised_and_cleared = self.events.changes(self.writer.active_alarm_mask(), &self.nodes.device);
        if !raised_and_cleared.is_empty() {
            let device = &self.nodes.device;
            self.subscriptions.notify_events(raised_and_cleared.iter().map(|e| (e as &dyn Event, device)));
        }
        let (alarm, bits, rereferencing) =
            (self.writer.alarm(), self.writer.extra_status(), self.writer.rereferencing());
        if self.shown == Some((alarm, bits, rereferencing)) {
            return;
        }
        self.shown = Some((alarm, bits, rereferencing));
        let health = device_health(alarm, bits, rereferencing);
        let groups: Vec<String> = crate::plc::map::register_map()
            .status_bits
            .iter()
            .filter(|b| (3..=8).contains(&b.bit) && bits & (1 << b.bit) != 0)
            .map(|b| b.name.to_string())
            .collect();
        let now = DateTime::now();
        let dv = |v: Variant| DataValue::new_at(v, now);
        let n = &self.nodes;
        self.set(vec![
            (&n.alarm_code, dv(Variant::from(alarm.code()))),
            (&n.alarm_code_text, dv(Variant::from(LocalizedText::new("", alarm.name())))),
            (&n.active_alarms, dv(Variant::from(groups))),
            (&n.device_health, dv(Variant::from(health as i32))),
            (&n.device_health_text, dv(Variant::from(LocalizedText::new("", DeviceHealth::name(health))))),
        ]);
    }

    /// One measurement (`fresh`: new in the slot; else the same one again, under a new alarm).
    fn publish(&mut self, m: &Measurement, fresh: bool) {
        self.publish_alarms();
        let now_unix_ns = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        let now = monotonic_ns();
        if fresh {
            self.captured = wall_time(m.t_capture_ns, now, now_unix_ns);
        }
        let (captured, published) = (self.captured, wall_time(now, now, now_unix_ns));
        if m.is_valid() {
            self.last_valid = [m.tilt_x_deg, m.tilt_y_deg, m.sigma_x_deg, m.sigma_y_deg];
        }
        self.heartbeat = self.heartbeat.wrapping_add(1);
        let latency_us = now.saturating_sub(m.t_capture_ns) / 1000;
        let quality = value_status(m, self.writer.alarm());
        let dv = |v: Variant, status: StatusCode| DataValue {
            value: Some(v),
            status: Some(status),
            source_timestamp: Some(captured),
            source_picoseconds: None,
            server_timestamp: Some(published),
            server_picoseconds: None,
        };
        let good = StatusCode::Good;
        let reason = m.reason();
        let reason_name = if m.is_valid() { InvalidReason::None.name() } else { reason.name() };
        let n = &self.nodes;
        let [tx, ty, sx, sy] = self.last_valid;
        self.set(vec![
            (&n.tilt_x, dv(Variant::from(tx), quality)),
            (&n.tilt_y, dv(Variant::from(ty), quality)),
            (&n.sigma_x, dv(Variant::from(sx), quality)),
            (&n.sigma_y, dv(Variant::from(sy), quality)),
            (&n.valid, dv(Variant::from(m.is_valid() && quality.is_good()), good)),
            (&n.invalid_reason, dv(Variant::from(m.invalid_reason), good)),
            (&n.invalid_reason_text, dv(Variant::from(LocalizedText::new("", reason_name)), good)),
            (&n.frame_seq, dv(Variant::from(m.seq), good)),
            (&n.latency_us, dv(Variant::from(latency_us.min(u32::MAX as u64) as u32), good)),
            (&n.inliers, dv(Variant::from(m.inliers), good)),
            (&n.keyframe, dv(Variant::from(m.kind == FRAME_KIND_KEYFRAME), good)),
            (&n.reference_epoch, dv(Variant::from(m.ref_epoch), good)),
            (&n.heartbeat, dv(Variant::from(self.heartbeat), good)),
        ]);
        if fresh {
            let us = monotonic_ns().saturating_sub(m.t_capture_ns) / 1000;
            self.stats.publish_us.saturating_record(us.max(E2E_LOWEST_US));
            self.live.opcua_publish.record(us);
            self.stats.published += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_monotonic_time_becomes_the_wall_time_it_was() {
        // 1 s before "now", now being the Unix epoch + 10 s.
        let t = wall_time(4_000_000_000, 5_000_000_000, 10_000_000_000);
        let unix: i64 = 116_444_736_000_000_000;
        assert_eq!(i64::from(t), unix + 9 * 10_000_000);
    }
}
