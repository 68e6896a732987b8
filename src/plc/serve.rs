//! Server mode: the PLC's `MB_CLIENT` polls tiltcam. A publisher thread puts
//! every new measurement (and, when nothing new comes, the same block with a
//! fresh heartbeat at the quiet period) into the register bank that the
//! Modbus server serves; a poll always reads one whole, consistent block.
//! The PLC may write only the command word; commands are handed to the
//! application through the same [`WriterShared`] handshake as client mode.

use super::client::{latency_us, WriterShared};
use super::registers::{
    encode, offset, BlockInput, RegisterMapConfig, TiltValue, BLOCK_LEN, COMMAND_NONE, COMMAND_RESULT_BUSY,
};
use super::server::{ConnectionPolicy, PlcServer, PlcServerConfig, RegisterBank};
use crate::messages::AlarmCode;
use crate::messages::{InvalidReason, Measurement};
use crate::rt::clock::monotonic_ns;
use crate::rt::latest::Latest;
use std::io;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// How the served block is kept fresh.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub server: PlcServerConfig,
    pub map: RegisterMapConfig,
    /// A measurement older than this is served with valid clear.
    pub stale_after: Duration,
    /// Refresh the block (heartbeat +1) at least this often.
    pub quiet_period: Duration,
}

impl ServeConfig {
    pub fn new(server: PlcServerConfig) -> Self {
        ServeConfig {
            server,
            map: RegisterMapConfig::default(),
            stale_after: Duration::from_millis(500),
            quiet_period: Duration::from_millis(100),
        }
    }
}

/// What the publisher did.
#[derive(Debug, Clone, Default)]
pub struct ServeStats {
    pub blocks: u64,
    pub measurements: u64,
    pub stale_blocks: u64,
    pub commands: u64,
}

/// The running server mode: the Modbus server and its publisher.
pub struct ServerMode {
    server: PlcServer,
    stop: Arc<AtomicBool>,
    publisher: Option<JoinHandle<ServeStats>>,
}

impl ServerMode {
    pub fn start(cfg: ServeConfig, latest: Arc<Latest<Measurement>>, shared: Arc<WriterShared>) -> io::Result<Self> {
        cfg.map.validate().map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e))?;
        let bank = Arc::new(RegisterBank::for_server_mode(&cfg.map));
        let server =
            PlcServer::start_with_policy(cfg.server.bind.as_str(), bank.clone(), ConnectionPolicy::from(&cfg.server))
                .map_err(|e| io::Error::new(e.kind(), format!("plc.server.bind = {:?}: {e}", cfg.server.bind)))?;
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let rt = tokio::runtime::Builder::new_current_thread().enable_time().build()?;
        let publisher = std::thread::Builder::new()
            .name("plc-serve".into())
            .spawn(move || rt.block_on(publish(cfg, bank, latest, shared, st)))?;
        Ok(ServerMode { server, stop, publisher: Some(publisher) })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.server.local_addr()
    }

    pub fn server(&self) -> &PlcServer {
        &self.server
    }

    /// Stop publishing and serving.
    pub fn stop(mut self) -> ServeStats {
        self.stop.store(true, Ordering::SeqCst);
        self.publisher.take().and_then(|t| t.join().ok()).unwrap_or_default()
    }
}

async fn publish(
    cfg: ServeConfig,
    bank: Arc<RegisterBank>,
    latest: Arc<Latest<Measurement>>,
    shared: Arc<WriterShared>,
    stop: Arc<AtomicBool>,
) -> ServeStats {
    let mut st = ServeStats::default();
    let (mut seen, mut current) =
        (0u64, Measurement { invalid_reason: InvalidReason::Dropped as u16, ..Default::default() });
    let mut last_valid: Option<TiltValue> = None;
    let mut heartbeat = 0u16;
    let mut latency = 0u32;
    let mut words = [0u16; BLOCK_LEN];
    let (base, cmd_addr, result_addr) =
        (cfg.map.base, cfg.map.addr(offset::COMMAND), cfg.map.addr(offset::COMMAND_RESULT));
    let mut command_pending = false;
    // The supervision state (alarm, status bits) the bank holds: a change is published at once.
    let mut published_supervision = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let wait = cfg.quiet_period.min(Duration::from_millis(20));
        let now_ns;
        let newer = if shared.supervision_version() != published_supervision {
            latest.newer_than(seen)
        } else {
            tokio::select! {
                r = latest.wait_newer(seen, wait) => r,
                _ = shared.supervision_changed_for_server() => latest.newer_than(seen),
            }
        };
        if let Some((v, m)) = newer {
            seen = v;
            current = m;
            now_ns = monotonic_ns();
            latency = latency_us(m.t_capture_ns, now_ns);
            st.measurements += 1;
            if m.is_valid() {
                last_valid = Some(TiltValue::of(&m));
            }
        } else {
            now_ns = monotonic_ns();
            // Nothing new: refresh at the quiet period so the heartbeat keeps
            // moving, and at once when the alarm or status changed.
            let quiet = shared.counters().last_ack_ns + (cfg.quiet_period.as_nanos() as u64) > now_ns;
            if quiet && shared.supervision_version() == published_supervision {
                serve_commands(&bank, &shared, cmd_addr, result_addr, &mut command_pending, &mut st);
                continue;
            }
        }
        let mut m = current;
        let stale = seen == 0
            || m.t_capture_ns == 0
            || now_ns.saturating_sub(m.t_capture_ns) > cfg.stale_after.as_nanos() as u64;
        published_supervision = shared.supervision_version();
        let mut alarm = shared.alarm_code();
        // A fault the supervisor raised makes the newest measurement untrustworthy at once.
        if stale || shared.fault_active() {
            m.valid = 0;
            if m.invalid_reason == 0 {
                m.invalid_reason = InvalidReason::Dropped as u16;
            }
        }
        if stale {
            st.stale_blocks += 1;
            if alarm == 0 {
                alarm = AlarmCode::MeasurementStale.code();
            }
        }
        heartbeat = heartbeat.wrapping_add(1);
        let input = BlockInput {
            measurement: m,
            last_valid,
            heartbeat,
            extra_status: shared.extra_status(),
            alarm_code: alarm,
            latency_us: latency,
            command_result: 0,
        };
        encode(&input, &cfg.map, &mut words);
        // Offsets 0..=17 only: the command word and its result belong to the handshake.
        bank.store_data(base, &words);
        shared.note_cycle(heartbeat, now_ns);
        st.blocks += 1;
        serve_commands(&bank, &shared, cmd_addr, result_addr, &mut command_pending, &mut st);
    }
    st
}

/// The command handshake inside the bank: a command the PLC wrote goes to the
/// application once (result BUSY meanwhile); its result clears the command.
fn serve_commands(
    bank: &RegisterBank,
    shared: &WriterShared,
    cmd_addr: u16,
    result_addr: u16,
    pending: &mut bool,
    st: &mut ServeStats,
) {
    if *pending {
        if let Some(result) = shared.take_completion() {
            bank.set(cmd_addr, COMMAND_NONE);
            bank.set(result_addr, result);
            *pending = false;
        }
        return;
    }
    let cmd = bank.get(cmd_addr).unwrap_or(COMMAND_NONE);
    if cmd != COMMAND_NONE && shared.offer_command(cmd) {
        st.commands += 1;
        *pending = true;
        bank.set(result_addr, COMMAND_RESULT_BUSY);
        tracing::info!(command = cmd, "PLC command received (server mode)");
    }
}
