//! The PLC writer: tiltcam as Modbus TCP client, writing the v1 block into
//! the PLC's holding registers (an S7 `MB_SERVER`).
//!
//! It runs on its own OS thread with a tokio current-thread runtime and takes
//! measurements from a [`Latest`] slot: the pipeline only ever calls
//! [`Latest::publish`], so a slow, hung or absent PLC can never stall it.
//!
//! Per cycle: take the newest measurement, encode, write offsets 0..=17 with
//! one `write_multiple_registers` under a timeout. A new measurement is
//! written as soon as it arrives; without one the block is rewritten at least
//! every `max_quiet_period` so the heartbeat (+1 every write cycle) keeps
//! moving. After any timeout, I/O error or exception the connection is
//! dropped (a tokio-modbus context that saw a timeout may pair the next
//! request with the late reply) and re-established with exponential backoff.
//! A measurement older than `stale_after` goes out with valid clear and alarm
//! [`AlarmCode::MeasurementStale`] (unless the supervisor set another alarm):
//! stale is never sent as fresh.
//!
//! Command handshake (offsets 20–21, only with `command_poll_interval`): the
//! writer reads offset 20; a non-zero command is handed to the application
//! ([`WriterShared::take_command`]) and offset 21 is set to BUSY; when the
//! application reports [`WriterShared::complete_command`], the writer writes
//! `command = 0, command_result = result` in one request. The cyclic write
//! never touches 20–21, so it can't wipe a command the PLC just placed.

use super::registers::{
    encode, offset, BlockInput, RegisterMapConfig, TiltValue, BLOCK_LEN, COMMAND_NONE, COMMAND_RESULT_BUSY, DATA_LEN,
};

use crate::messages::AlarmCode;
use crate::messages::{InvalidReason, Measurement};
use crate::rt::clock::monotonic_ns;
use crate::rt::latest::Latest;
use hdrhistogram::Histogram;
use serde::Deserialize;
use std::io;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU32, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;
use tokio::time::{timeout, Instant};
use tokio_modbus::client::Context;
use tokio_modbus::prelude::*;

/// Lowest / highest trackable end-to-end latency in µs (1 µs .. 60 s).
pub const E2E_LOWEST_US: u64 = 1;
pub const E2E_HIGHEST_US: u64 = 60_000_000;
pub const E2E_SIGFIG: u8 = 3;

/// How often the idle writer looks at the shutdown flag and the command
/// completion slot.
const IDLE_SLICE: Duration = Duration::from_millis(20);

/// Writer settings. Deserializes from the `[plc.client]` table of an
/// rt-config file (durations in milliseconds, `*_ms` keys).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(try_from = "PlcClientToml")]
pub struct PlcClientConfig {
    /// The PLC's `MB_SERVER` address, e.g. 192.168.0.1:502.
    pub addr: SocketAddr,
    /// Modbus unit identifier (an S7 `MB_SERVER` usually ignores it; 255 or 1).
    pub unit_id: u8,
    /// Bound on one request (write or read) until its reply.
    pub request_timeout: Duration,
    pub connect_timeout: Duration,
    /// First wait before reconnecting after a failure; doubles per failure...
    pub backoff_min: Duration,
    /// ...up to this (keep it ≤ 1 s: writes must resume within 1 s of the PLC
    /// coming back; a connect attempt is one SYN). Reset by the first acknowledged write.
    pub backoff_max: Duration,
    /// Rewrite the block at least this often without a new measurement.
    pub max_quiet_period: Duration,
    /// A measurement captured longer ago than this is sent with valid clear.
    pub stale_after: Duration,
    /// Poll the PLC's command word this often; None: no command handshake.
    pub command_poll_interval: Option<Duration>,
    pub map: RegisterMapConfig,
}

impl PlcClientConfig {
    /// Defaults for everything but the PLC's address.
    pub fn new(addr: SocketAddr) -> Self {
        PlcClientConfig {
            addr,
            unit_id: 1,
            request_timeout: Duration::from_millis(200),
            connect_timeout: Duration::from_millis(1000),
            backoff_min: Duration::from_millis(100),
            backoff_max: Duration::from_millis(500),
            max_quiet_period: Duration::from_millis(100),
            stale_after: Duration::from_millis(500),
            command_poll_interval: Some(Duration::from_millis(100)),
            map: RegisterMapConfig::default(),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        self.map.validate()?;
        let nonzero = [
            ("request_timeout_ms", self.request_timeout),
            ("connect_timeout_ms", self.connect_timeout),
            ("backoff_min_ms", self.backoff_min),
            ("max_quiet_period_ms", self.max_quiet_period),
            ("stale_after_ms", self.stale_after),
        ];
        for (k, v) in nonzero {
            if v.is_zero() {
                return Err(format!("plc.client.{k} must be > 0"));
            }
        }
        if self.backoff_max < self.backoff_min {
            return Err("plc.client.backoff_max_ms must be >= backoff_min_ms".into());
        }
        Ok(())
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PlcClientToml {
    addr: String,
    #[serde(default = "d_unit")]
    unit_id: u8,
    #[serde(default = "d_req")]
    request_timeout_ms: u64,
    #[serde(default = "d_conn")]
    connect_timeout_ms: u64,
    #[serde(default = "d_bmin")]
    backoff_min_ms: u64,
    #[serde(default = "d_bmax")]
    backoff_max_ms: u64,
    #[serde(default = "d_quiet")]
    max_quiet_period_ms: u64,
    #[serde(default = "d_stale")]
    stale_after_ms: u64,
    /// 0 disables the command handshake.
    #[serde(default = "d_poll")]
    command_poll_interval_ms: u64,
    #[serde(default)]
    map: RegisterMapConfig,
}
fn d_unit() -> u8 {
    1
}
fn d_req() -> u64 {
    200
}
fn d_conn() -> u64 {
    1000
}
fn d_bmin() -> u64 {
    100
}
fn d_bmax() -> u64 {
    500
}
fn d_quiet() -> u64 {
    100
}
fn d_stale() -> u64 {
    500
}
fn d_poll() -> u64 {
    100
}

impl TryFrom<PlcClientToml> for PlcClientConfig {
    type Error = String;
    fn try_from(t: PlcClientToml) -> Result<Self, String> {
        let addr: SocketAddr = t
            .addr
            .parse()
            .map_err(|e| format!("plc.client.addr = {:?}: {e} (expected IP:PORT, e.g. \"192.168.0.1:502\")", t.addr))?;
        let ms = Duration::from_millis;
        let c = PlcClientConfig {
            addr,
            unit_id: t.unit_id,
            request_timeout: ms(t.request_timeout_ms),
            connect_timeout: ms(t.connect_timeout_ms),
            backoff_min: ms(t.backoff_min_ms),
            backoff_max: ms(t.backoff_max_ms),
            max_quiet_period: ms(t.max_quiet_period_ms),
            stale_after: ms(t.stale_after_ms),
            command_poll_interval: (t.command_poll_interval_ms > 0).then(|| ms(t.command_poll_interval_ms)),
            map: t.map,
        };
        c.validate()?;
        Ok(c)
    }
}

/// State of the link to the PLC (as stored in [`WriterShared`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum LinkState {
    /// Not connected yet since start.
    Connecting = 0,
    Up = 1,
    /// Was up; lost, reconnecting with backoff.
    Down = 2,
    /// The writer has ended.
    Stopped = 3,
}

impl LinkState {
    fn from_u8(v: u8) -> Self {
        match v {
            1 => LinkState::Up,
            2 => LinkState::Down,
            3 => LinkState::Stopped,
            _ => LinkState::Connecting,
        }
    }
}

/// Live counters, copied out of [`WriterShared`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WriterCounters {
    pub written: u64,
    pub superseded: u64,
    pub timeouts: u64,
    pub errors: u64,
    pub reconnects: u64,
    pub heartbeat: u16,
    /// CLOCK_MONOTONIC ns of the last acknowledged write (0: none yet).
    pub last_ack_ns: u64,
    /// The newest measurement acknowledged by the PLC: its frame sequence
    /// number and its capture → ack latency (µs); (0, 0) before the first.
    pub last_acked: (u64, u32),
}

/// Lock-free state shared between the writer thread and the rest of
/// tiltcam: the link state and counters (writer → everyone), the status bits
/// and alarm (supervisor → writer), and the command handshake.
#[derive(Debug, Default)]
pub struct WriterShared {
    link: AtomicU8,
    written: AtomicU64,
    superseded: AtomicU64,
    timeouts: AtomicU64,
    errors: AtomicU64,
    reconnects: AtomicU64,
    heartbeat: AtomicU16,
    last_ack_ns: AtomicU64,
    /// seq (low 40 bits) << 24 | e2e µs (24 bits, saturated): one atomic so
    /// the pair is never torn.
    last_acked: AtomicU64,
    extra_status: AtomicU16,
    alarm_code: AtomicU16,
    /// +1 whenever the alarm or the extra status changes: the writer sends
    /// a block at once (a fault must reach the PLC within two frame periods,
    /// not at the next quiet-period repeat).
    supervision_version: AtomicU64,
    /// Woken on such a change: the client writer, and the server-mode publisher.
    wake_writer: tokio::sync::Notify,
    wake_server: tokio::sync::Notify,
    command_pending: AtomicU16,
    command_done: AtomicU32,
    /// The end-to-end interval recorder for the periodic reports, taken by the writer when it starts.
    e2e_interval: std::sync::Mutex<Option<crate::telemetry::interval::IntervalRecorder<Histogram<u64>>>>,
}

impl WriterShared {
    /// Hand the writer its end-to-end interval recorder (before it is spawned).
    pub fn set_e2e_interval(&self, r: crate::telemetry::interval::IntervalRecorder<Histogram<u64>>) {
        *self.e2e_interval.lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
    }

    pub fn new() -> Arc<Self> {
        Arc::new(WriterShared::default())
    }

    pub fn link_state(&self) -> LinkState {
        LinkState::from_u8(self.link.load(Ordering::Acquire))
    }

    pub fn link_up(&self) -> bool {
        self.link_state() == LinkState::Up
    }

    pub fn counters(&self) -> WriterCounters {
        WriterCounters {
            written: self.written.load(Ordering::Acquire),
            superseded: self.superseded.load(Ordering::Relaxed),
            timeouts: self.timeouts.load(Ordering::Relaxed),
            errors: self.errors.load(Ordering::Relaxed),
            reconnects: self.reconnects.load(Ordering::Relaxed),
            heartbeat: self.heartbeat.load(Ordering::Relaxed),
            last_ack_ns: self.last_ack_ns.load(Ordering::Relaxed),
            last_acked: {
                let v = self.last_acked.load(Ordering::Relaxed);
                (v >> 24, (v & 0xFF_FFFF) as u32)
            },
        }
    }

    /// Status bits 3..8 (`STATUS_*`) the next blocks carry (bits 0..2 come
    /// from the measurement, bit 15 from the alarm code).
    pub fn set_extra_status(&self, bits: u16) {
        if self.extra_status.swap(bits, Ordering::AcqRel) != bits {
            self.supervision_changed();
        }
    }

    /// The alarm the writer shows now.
    pub fn alarm(&self) -> AlarmCode {
        AlarmCode::from_code(self.alarm_code.load(Ordering::Acquire)).unwrap_or(AlarmCode::None)
    }

    /// The alarm the next blocks carry; `AlarmCode::None` clears it.
    pub fn set_alarm(&self, alarm: AlarmCode) {
        if self.alarm_code.swap(alarm.code(), Ordering::AcqRel) != alarm.code() {
            self.supervision_changed();
        }
    }

    fn supervision_changed(&self) {
        self.supervision_version.fetch_add(1, Ordering::AcqRel);
        self.wake_writer.notify_one();
        self.wake_server.notify_one();
    }

    /// Server mode: resolves at the next alarm or status change.
    pub(crate) async fn supervision_changed_for_server(&self) {
        self.wake_server.notified().await
    }

    pub(crate) fn supervision_version(&self) -> u64 {
        self.supervision_version.load(Ordering::Acquire)
    }

    /// A command the PLC placed in offset 20, once (then it is yours until
    /// you call [`Self::complete_command`]).
    pub fn take_command(&self) -> Option<u16> {
        match self.command_pending.swap(0, Ordering::AcqRel) {
            0 => None,
            c => Some(c),
        }
    }

    /// Finish the command taken: the writer clears offset 20 and writes
    /// `result` (`COMMAND_RESULT_DONE` / `_REFUSED`) into offset 21.
    pub fn complete_command(&self, result: u16) {
        self.command_done.store(0x1_0000 | result as u32, Ordering::Release);
    }

    /// Server mode: the PLC wrote `cmd` into the bank; hand it to the
    /// application (false when one is still pending).
    pub(crate) fn offer_command(&self, cmd: u16) -> bool {
        self.command_pending.compare_exchange(0, cmd, Ordering::AcqRel, Ordering::Acquire).is_ok()
    }

    /// Server mode: the application's result for the command, once.
    pub(crate) fn take_completion(&self) -> Option<u16> {
        match self.command_done.swap(0, Ordering::AcqRel) {
            0 => None,
            d => Some(d as u16),
        }
    }

    /// An alarm that means the pipeline cannot be trusted right now.
    pub fn fault_active(&self) -> bool {
        AlarmCode::from_code(self.alarm_code.load(Ordering::Acquire)).is_some_and(|a| a.invalidates_measurements())
    }

    pub(crate) fn extra_status(&self) -> u16 {
        self.extra_status.load(Ordering::Acquire)
    }

    pub(crate) fn alarm_code(&self) -> u16 {
        self.alarm_code.load(Ordering::Acquire)
    }

    pub(crate) fn note_cycle(&self, heartbeat: u16, now_ns: u64) {
        self.heartbeat.store(heartbeat, Ordering::Relaxed);
        self.last_ack_ns.store(now_ns, Ordering::Relaxed);
        self.written.fetch_add(1, Ordering::Release);
    }

    fn set_link(&self, s: LinkState) {
        self.link.store(s as u8, Ordering::Release);
    }
}

/// What the writer did, returned when it ends.
#[derive(Debug, Clone)]
pub struct WriterStats {
    /// Acknowledged block writes (new measurements and quiet-period repeats).
    pub written: u64,
    /// Distinct measurements whose block was acknowledged.
    pub measurements_sent: u64,
    /// Measurements overwritten (in the slot, or before their write was
    /// acknowledged) by a newer one before they got out.
    pub superseded: u64,
    /// Acknowledged writes that repeated the previous measurement.
    pub repeats: u64,
    /// Write cycles sent with valid forced clear because the measurement was stale.
    pub stale_writes: u64,
    pub timeouts: u64,
    /// I/O and protocol errors.
    pub errors: u64,
    /// Exception responses from the PLC.
    pub exceptions: u64,
    pub connect_failures: u64,
    /// Successful connections after the first one.
    pub reconnects: u64,
    pub commands_received: u64,
    pub commands_completed: u64,
    /// Heartbeat of the last write cycle.
    pub last_heartbeat: u16,
    /// Connected when the writer ended.
    pub link_up: bool,
    /// Capture → write acknowledged, µs, one sample per measurement sent.
    pub e2e_us: Histogram<u64>,
}

impl WriterStats {
    fn new() -> Self {
        WriterStats {
            written: 0,
            measurements_sent: 0,
            superseded: 0,
            repeats: 0,
            stale_writes: 0,
            timeouts: 0,
            errors: 0,
            exceptions: 0,
            connect_failures: 0,
            reconnects: 0,
            commands_received: 0,
            commands_completed: 0,
            last_heartbeat: 0,
            link_up: false,
            e2e_us: Histogram::new_with_bounds(E2E_LOWEST_US, E2E_HIGHEST_US, E2E_SIGFIG)
                .expect("static histogram bounds are valid"),
        }
    }
}

/// Latency for the `latency_us` register: capture → `now_ns` in µs,
/// saturating; 0 if the capture time is unknown (0) or in the future.
#[inline]
pub fn latency_us(t_capture_ns: u64, now_ns: u64) -> u32 {
    if t_capture_ns == 0 {
        return 0;
    }
    (now_ns.saturating_sub(t_capture_ns) / 1000).min(u32::MAX as u64) as u32
}

/// What is sent before any measurement has been published: invalid, no
/// frame kind, reason "dropped".
const NO_MEASUREMENT: Measurement = Measurement {
    seq: 0,
    t_capture_ns: 0,
    t_measured_ns: 0,
    tilt_x_deg: 0.0,
    tilt_y_deg: 0.0,
    yaw_deg: 0.0,
    sigma_x_deg: 0.0,
    sigma_y_deg: 0.0,
    reproj_rms_px: 0.0,
    truth: crate::messages::Truth {
        known: 0,
        expect_invalid: 0,
        _pad: [0; 6],
        tilt_x_deg: 0.0,
        tilt_y_deg: 0.0,
        yaw_deg: 0.0,
    },
    inliers: 0,
    invalid_reason: InvalidReason::Dropped as u16,
    valid: 0,
    kind: 0xFF,
    _pad: [0; 2],
    ref_epoch: 0,
};

/// The PLC writer thread.
pub struct PlcWriter;

impl PlcWriter {
    /// Starts the writer on its own thread ("plc-writer"). It runs until
    /// `shutdown` is set (seen within ~20 ms, or one request timeout if a
    /// request is in flight), then writes one last block with valid clear if
    /// connected, and returns its stats.
    pub fn spawn(
        cfg: PlcClientConfig,
        source: Arc<Latest<Measurement>>,
        shared: Arc<WriterShared>,
        shutdown: Arc<AtomicBool>,
    ) -> io::Result<JoinHandle<WriterStats>> {
        Self::spawn_with(cfg, source, shared, shutdown, || {})
    }

    /// As [`Self::spawn`], running `thread_setup` first on the new thread
    /// (pinning, scheduling policy).
    pub fn spawn_with<F: FnOnce() + Send + 'static>(
        cfg: PlcClientConfig,
        source: Arc<Latest<Measurement>>,
        shared: Arc<WriterShared>,
        shutdown: Arc<AtomicBool>,
        thread_setup: F,
    ) -> io::Result<JoinHandle<WriterStats>> {
        cfg.validate().map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e))?;
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        std::thread::Builder::new().name("plc-writer".into()).spawn(move || {
            thread_setup();
            let stats = rt.block_on(WriterTask::new(cfg, source, shared.clone(), shutdown).run());
            shared.set_link(LinkState::Stopped);
            stats
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CmdState {
    Idle,
    /// Handed to the application, waiting for its result.
    Pending,
}

enum Failure {
    Timeout,
    Io,
    Exception,
}

struct WriterTask {
    cfg: PlcClientConfig,
    source: Arc<Latest<Measurement>>,
    shared: Arc<WriterShared>,
    shutdown: Arc<AtomicBool>,
    st: WriterStats,
    ctx: Option<Context>,
    ever_connected: bool,
    backoff: Duration,
    next_connect: Instant,
    seen: u64,
    current: Measurement,
    current_version: u64,
    acked_version: u64,
    current_latency_us: u32,
    last_valid: Option<TiltValue>,
    heartbeat: u16,
    last_write: Option<Instant>,
    cmd_state: CmdState,
    pending_result: Option<u16>,
    next_cmd_poll: Instant,
    cmd_poll_enabled: bool,
    /// `WriterShared::supervision_version` the last block written carried.
    written_supervision: u64,
    words: [u16; BLOCK_LEN],
    e2e_interval: Option<crate::telemetry::interval::IntervalRecorder<Histogram<u64>>>,
}

impl WriterTask {
    fn new(
        cfg: PlcClientConfig,
        source: Arc<Latest<Measurement>>,
        shared: Arc<WriterShared>,
        shutdown: Arc<AtomicBool>,
    ) -> Self {
        let now = Instant::now();
        let e2e_interval = shared.e2e_interval.lock().unwrap_or_else(|e| e.into_inner()).take();
        WriterTask {
            e2e_interval,
            backoff: cfg.backoff_min,
            cmd_poll_enabled: cfg.command_poll_interval.is_some(),
            cfg,
            source,
            shared,
            shutdown,
            st: WriterStats::new(),
            ctx: None,
            ever_connected: false,
            next_connect: now,
            seen: 0,
            current: NO_MEASUREMENT,
            current_version: 0,
            acked_version: 0,
            current_latency_us: 0,
            last_valid: None,
            heartbeat: 0,
            last_write: None,
            cmd_state: CmdState::Idle,
            pending_result: None,
            next_cmd_poll: now,
            written_supervision: 0,
            words: [0; BLOCK_LEN],
        }
    }

    async fn run(mut self) -> WriterStats {
        while !self.shutdown.load(Ordering::Acquire) {
            if self.ctx.is_none() {
                self.connect_step().await;
                continue;
            }
            self.take_newest();
            let now = Instant::now();
            let quiet_due = self.last_write.is_none_or(|t| now >= t + self.cfg.max_quiet_period);
            let supervision_changed = self.shared.supervision_version() != self.written_supervision;
            if self.current_version != self.acked_version || quiet_due || supervision_changed {
                if let Err(f) = self.write_block(false).await {
                    self.fail(f);
                    continue;
                }
            }
            if let Err(f) = self.command_step().await {
                self.fail(f);
                continue;
            }
            // Sleep until a new measurement, the quiet deadline or the next
            // command poll, whichever is first (bounded for shutdown).
            let now = Instant::now();
            let mut until = self.last_write.map_or(now, |t| t + self.cfg.max_quiet_period);
            if self.cmd_poll_enabled && self.cmd_state == CmdState::Idle {
                until = until.min(self.next_cmd_poll);
            }
            let wait = until.saturating_duration_since(now).min(IDLE_SLICE);
            if !wait.is_zero() && self.shared.supervision_version() == self.written_supervision {
                tokio::select! {
                    _ = self.source.wait_newer(self.seen, wait) => {}
                    _ = self.shared.wake_writer.notified() => {}
                }
            }
        }
        // Orderly stop: tell the PLC the values are no longer live.
        if self.ctx.is_some() {
            self.take_newest();
            if let Err(f) = self.write_block(true).await {
                self.fail(f);
            }
        }
        self.st.link_up = self.ctx.is_some();
        self.ctx = None;
        self.st
    }

    fn take_newest(&mut self) {
        if let Some((v, m)) = self.source.newer_than(self.seen) {
            let mut lost = v.saturating_sub(self.seen).saturating_sub(1);
            if self.current_version != 0 && self.current_version != self.acked_version {
                lost += 1;
            }
            if lost > 0 {
                self.st.superseded += lost;
                self.shared.superseded.fetch_add(lost, Ordering::Relaxed);
            }
            self.seen = v;
            self.current = m;
            self.current_version = v;
            if m.is_valid() {
                self.last_valid = Some(TiltValue::of(&m));
            }
        }
    }

    async fn connect_step(&mut self) {
        let now = Instant::now();
        if now < self.next_connect {
            tokio::time::sleep((self.next_connect - now).min(IDLE_SLICE)).await;
            return;
        }
        let addr = self.cfg.addr;
        let attempt = async move {
            let stream = tokio::net::TcpStream::connect(addr).await?;
            stream.set_nodelay(true)?;
            Ok::<_, io::Error>(stream)
        };
        match timeout(self.cfg.connect_timeout, attempt).await {
            Ok(Ok(stream)) => {
                self.ctx = Some(tcp::attach_slave(stream, Slave(self.cfg.unit_id)));
                if self.ever_connected {
                    self.st.reconnects += 1;
                    self.shared.reconnects.fetch_add(1, Ordering::Relaxed);
                    tracing::info!(plc = %addr, "PLC link re-established");
                } else {
                    tracing::info!(plc = %addr, "PLC link up");
                }
                self.ever_connected = true;
                self.shared.set_link(LinkState::Up);
                // Bring the PLC up to date at once.
                self.last_write = None;
            }
            Ok(Err(e)) => {
                tracing::debug!(plc = %addr, "connect failed: {e}");
                self.connect_failed();
            }
            Err(_) => {
                tracing::debug!(plc = %addr, "connect timed out");
                self.connect_failed();
            }
        }
    }

    fn connect_failed(&mut self) {
        self.st.connect_failures += 1;
        self.shared.set_link(if self.ever_connected { LinkState::Down } else { LinkState::Connecting });
        self.schedule_reconnect();
    }

    fn schedule_reconnect(&mut self) {
        self.next_connect = Instant::now() + self.backoff;
        self.backoff = (self.backoff * 2).min(self.cfg.backoff_max);
    }

    fn fail(&mut self, f: Failure) {
        match f {
            Failure::Timeout => {
                self.st.timeouts += 1;
                self.shared.timeouts.fetch_add(1, Ordering::Relaxed);
            }
            Failure::Io => {
                self.st.errors += 1;
                self.shared.errors.fetch_add(1, Ordering::Relaxed);
            }
            Failure::Exception => {
                self.st.exceptions += 1;
                self.shared.errors.fetch_add(1, Ordering::Relaxed);
            }
        }
        if self.ctx.take().is_some() {
            tracing::warn!(plc = %self.cfg.addr, "PLC link lost; reconnecting with backoff");
        }
        self.shared.set_link(LinkState::Down);
        self.schedule_reconnect();
    }

    /// Encodes the current measurement and writes offsets 0..=17.
    async fn write_block(&mut self, final_block: bool) -> Result<(), Failure> {
        let now_ns = monotonic_ns();
        let fresh = self.current_version != self.acked_version;
        let mut m = self.current;
        let age_ns = now_ns.saturating_sub(m.t_capture_ns);
        let stale = self.current_version == 0 || m.t_capture_ns == 0 || age_ns > self.cfg.stale_after.as_nanos() as u64;
        // A fault the supervisor raised (stalled stage, silent camera) makes the
        // newest measurement untrustworthy at once, whatever its age.
        if stale || final_block || self.shared.fault_active() {
            m.valid = 0;
            if m.invalid_reason == 0 {
                m.invalid_reason = InvalidReason::Dropped as u16;
            }
        }
        if stale {
            self.st.stale_writes += 1;
        }
        if fresh {
            self.current_latency_us = latency_us(m.t_capture_ns, now_ns);
        }
        self.written_supervision = self.shared.supervision_version();
        let mut alarm = self.shared.alarm_code.load(Ordering::Acquire);
        if alarm == 0 && stale {
            alarm = AlarmCode::MeasurementStale.code();
        }
        self.heartbeat = self.heartbeat.wrapping_add(1);
        let input = BlockInput {
            measurement: m,
            last_valid: self.last_valid,
            heartbeat: self.heartbeat,
            extra_status: self.shared.extra_status.load(Ordering::Acquire),
            alarm_code: alarm,
            latency_us: self.current_latency_us,
            command_result: 0,
        };
        encode(&input, &self.cfg.map, &mut self.words);
        self.st.last_heartbeat = self.heartbeat;
        self.shared.heartbeat.store(self.heartbeat, Ordering::Relaxed);

        let ctx = self.ctx.as_mut().ok_or(Failure::Io)?;
        let base = self.cfg.map.base;
        let r = timeout(self.cfg.request_timeout, ctx.write_multiple_registers(base, &self.words[..DATA_LEN])).await;
        check(r)?;
        let ack_ns = monotonic_ns();
        self.st.written += 1;
        if fresh {
            self.st.measurements_sent += 1;
            if m.t_capture_ns != 0 {
                let e2e = ack_ns.saturating_sub(m.t_capture_ns) / 1000;
                self.st.e2e_us.saturating_record(e2e);
                if let Some(r) = &mut self.e2e_interval {
                    r.record(e2e, ack_ns);
                }
                self.shared.last_acked.store(((m.seq & 0xFF_FFFF_FFFF) << 24) | e2e.min(0xFF_FFFF), Ordering::Relaxed);
            }
        } else {
            self.st.repeats += 1;
        }
        self.acked_version = self.current_version;
        self.last_write = Some(Instant::now());
        self.backoff = self.cfg.backoff_min;
        self.shared.last_ack_ns.store(ack_ns, Ordering::Relaxed);
        self.shared.written.fetch_add(1, Ordering::Release);
        Ok(())
    }

    /// Command handshake: complete a finished command, or poll for a new one.
    async fn command_step(&mut self) -> Result<(), Failure> {
        if self.pending_result.is_none() {
            let d = self.shared.command_done.swap(0, Ordering::AcqRel);
            if d != 0 {
                self.pending_result = Some(d as u16);
            }
        }
        let Some(ctx) = self.ctx.as_mut() else { return Ok(()) };
        let rt = self.cfg.request_timeout;
        let cmd_addr = self.cfg.map.addr(offset::COMMAND);
        if let Some(result) = self.pending_result {
            check(timeout(rt, ctx.write_multiple_registers(cmd_addr, &[COMMAND_NONE, result])).await)?;
            self.pending_result = None;
            self.cmd_state = CmdState::Idle;
            self.st.commands_completed += 1;
            // Give the PLC one poll interval to see the result before the next poll.
            self.next_cmd_poll = Instant::now() + self.cfg.command_poll_interval.unwrap_or_default();
            return Ok(());
        }
        if !self.cmd_poll_enabled || self.cmd_state != CmdState::Idle || Instant::now() < self.next_cmd_poll {
            return Ok(());
        }
        self.next_cmd_poll = Instant::now() + self.cfg.command_poll_interval.unwrap_or_default();
        match timeout(rt, ctx.read_holding_registers(cmd_addr, 1)).await {
            Ok(Ok(Ok(w))) => {
                let cmd = w.first().copied().unwrap_or(0);
                if cmd != COMMAND_NONE {
                    self.st.commands_received += 1;
                    self.cmd_state = CmdState::Pending;
                    self.shared.command_pending.store(cmd, Ordering::Release);
                    tracing::info!(command = cmd, "PLC command received");
                    let busy_addr = self.cfg.map.addr(offset::COMMAND_RESULT);
                    check(timeout(rt, ctx.write_single_register(busy_addr, COMMAND_RESULT_BUSY)).await)?;
                }
                Ok(())
            }
            Ok(Ok(Err(exc))) => {
                // The PLC's register area does not reach offset 20 (or refuses
                // reads): run without the handshake rather than flap the link.
                self.cmd_poll_enabled = false;
                tracing::warn!(plc = %self.cfg.addr, "PLC refused reading the command word ({exc}); command handshake disabled");
                Ok(())
            }
            Ok(Err(e)) => {
                tracing::debug!("PLC request failed: {e}");
                Err(Failure::Io)
            }
            Err(_) => Err(Failure::Timeout),
        }
    }
}

fn check<T>(
    r: Result<Result<Result<T, ExceptionCode>, tokio_modbus::Error>, tokio::time::error::Elapsed>,
) -> Result<T, Failure> {
    match r {
        Ok(Ok(Ok(v))) => Ok(v),
        Ok(Ok(Err(exc))) => {
            tracing::debug!("PLC answered with exception {exc}");
            Err(Failure::Exception)
        }
        Ok(Err(e)) => {
            tracing::debug!("PLC request failed: {e}");
            Err(Failure::Io)
        }
        Err(_) => Err(Failure::Timeout),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::FRAME_KIND_TRACKED;
    use crate::plc::registers::{STATUS_ALARM_ACTIVE, STATUS_DEGRADED, STATUS_VALID};
    use crate::plc::server::PlcSimulator;

    fn wait_until(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
        let t0 = std::time::Instant::now();
        while !f() {
            assert!(t0.elapsed() < limit, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn fast_cfg(addr: SocketAddr) -> PlcClientConfig {
        PlcClientConfig {
            backoff_min: Duration::from_millis(10),
            backoff_max: Duration::from_millis(100),
            stale_after: Duration::from_secs(5),
            ..PlcClientConfig::new(addr)
        }
    }

    fn m(seq: u64, x: f64, valid: bool) -> Measurement {
        Measurement {
            seq,
            t_capture_ns: monotonic_ns(),
            tilt_x_deg: x,
            tilt_y_deg: -x,
            sigma_x_deg: 0.002,
            sigma_y_deg: 0.003,
            inliers: 100 + seq as u16,
            valid: valid as u8,
            invalid_reason: if valid { 0 } else { InvalidReason::HighSigma.code() },
            kind: FRAME_KIND_TRACKED,
            ..Default::default()
        }
    }

    #[test]
    fn latency_register_value() {
        assert_eq!(latency_us(0, 5_000_000), 0);
        assert_eq!(latency_us(1_000_000, 3_500_999), 2500);
        assert_eq!(latency_us(10, 5), 0);
        assert_eq!(latency_us(1, u64::MAX), u32::MAX);
    }

    #[test]
    fn config_from_toml() {
        #[derive(Deserialize)]
        struct Doc {
            client: PlcClientConfig,
        }
        let d: Doc = toml::from_str(
            "[client]\naddr = \"192.168.0.1:502\"\nrequest_timeout_ms = 50\ncommand_poll_interval_ms = 0\n[client.map]\nbase = 10\nword_order = \"cdab\"\n",
        )
        .unwrap();
        assert_eq!(d.client.addr, "192.168.0.1:502".parse().unwrap());
        assert_eq!(d.client.request_timeout, Duration::from_millis(50));
        assert_eq!(d.client.stale_after, Duration::from_millis(500));
        assert_eq!(d.client.command_poll_interval, None);
        assert_eq!(d.client.map.base, 10);
        let e = toml::from_str::<Doc>("[client]\naddr = \"plc:502\"\n").err().unwrap().to_string();
        assert!(e.contains("plc.client.addr"), "{e}");
        assert!(toml::from_str::<Doc>("[client]\naddr = \"1.2.3.4:502\"\nstale_after_ms = 0\n").is_err());
        assert!(toml::from_str::<Doc>("[client]\naddr = \"1.2.3.4:502\"\ntimeout = 1\n").is_err());
    }

    #[test]
    fn writes_each_measurement_and_keeps_the_heartbeat_moving() {
        let sim = PlcSimulator::start("127.0.0.1:0").unwrap();
        let src = Arc::new(Latest::new(Measurement::default()));
        let shared = WriterShared::new();
        let stop = Arc::new(AtomicBool::new(false));
        let h = PlcWriter::spawn(fast_cfg(sim.local_addr()), src.clone(), shared.clone(), stop.clone()).unwrap();
        // Before any measurement: heartbeat moves, invalid, stale alarm.
        wait_until("first write", Duration::from_secs(5), || sim.writes_received() >= 2);
        let d = sim.decoded();
        assert!(!d.valid());
        assert_eq!(d.alarm(), Some(AlarmCode::MeasurementStale));
        assert_eq!(d.invalid_reason, InvalidReason::Dropped.code());
        assert!(shared.link_up());

        shared.set_extra_status(STATUS_DEGRADED);
        src.publish(m(1, 1.25, true));
        wait_until("seq 1", Duration::from_secs(5), || sim.decoded().frame_seq == 1);
        let d = sim.decoded();
        assert!(d.valid());
        assert_eq!(d.status & STATUS_DEGRADED, STATUS_DEGRADED);
        assert_eq!(d.status & STATUS_ALARM_ACTIVE, 0);
        assert_eq!((d.tilt_x_centideg, d.tilt_y_real), (125, -1.25));

        src.publish(m(2, 7.0, false));
        wait_until("seq 2", Duration::from_secs(5), || sim.decoded().frame_seq == 2);
        let d = sim.decoded();
        assert!(!d.valid());
        assert_eq!(d.tilt_x_centideg, 125, "invalid keeps the last valid tilt");
        assert_eq!(d.invalid_reason, InvalidReason::HighSigma.code());
        assert_eq!(d.inliers, 102);

        // Quiet period: no new measurement, heartbeat still advances.
        let hb = sim.decoded().heartbeat;
        wait_until("quiet-period rewrite", Duration::from_secs(5), || sim.decoded().heartbeat != hb);
        assert_eq!(sim.decoded().frame_seq, 2);

        stop.store(true, Ordering::Release);
        let st = h.join().unwrap();
        assert_eq!(shared.link_state(), LinkState::Stopped);
        assert_eq!(st.measurements_sent, 2);
        assert!(st.repeats >= 1);
        assert_eq!(st.e2e_us.len(), 2);
        assert_eq!(st.timeouts + st.errors + st.exceptions, 0);
        let d = sim.decoded();
        assert!(!d.valid(), "final block on shutdown is not valid");
        assert_eq!(d.heartbeat, st.written as u16);
        assert_eq!(sim.writes_received(), st.written);
        assert_eq!(d.tilt_x_centideg, 125);
    }

    #[test]
    fn stale_measurement_goes_out_invalid() {
        let sim = PlcSimulator::start("127.0.0.1:0").unwrap();
        let src = Arc::new(Latest::new(Measurement::default()));
        let shared = WriterShared::new();
        let stop = Arc::new(AtomicBool::new(false));
        let cfg = PlcClientConfig { stale_after: Duration::from_millis(50), ..fast_cfg(sim.local_addr()) };
        let h = PlcWriter::spawn(cfg, src.clone(), shared.clone(), stop.clone()).unwrap();
        let mut old = m(5, 2.0, true);
        old.t_capture_ns -= 200_000_000;
        src.publish(old);
        wait_until("seq 5", Duration::from_secs(5), || sim.decoded().frame_seq == 5);
        let d = sim.decoded();
        assert!(!d.valid());
        assert_eq!(d.alarm(), Some(AlarmCode::MeasurementStale));
        assert!(d.latency_us >= 200_000);
        // A supervisor alarm wins over the writer's own.
        shared.set_alarm(AlarmCode::CameraStalled);
        wait_until("camera alarm", Duration::from_secs(5), || sim.decoded().alarm() == Some(AlarmCode::CameraStalled));
        // Fresh again: valid.
        shared.set_alarm(AlarmCode::None);
        src.publish(m(6, 3.0, true));
        wait_until("seq 6", Duration::from_secs(5), || sim.decoded().frame_seq == 6);
        let d = sim.decoded();
        assert!(d.valid());
        assert_eq!(d.status & STATUS_VALID, STATUS_VALID);
        assert_eq!(d.alarm_code, 0);
        stop.store(true, Ordering::Release);
        let st = h.join().unwrap();
        assert!(st.stale_writes >= 1);
    }

    #[test]
    fn command_handshake_against_simulator() {
        let sim = PlcSimulator::start("127.0.0.1:0").unwrap();
        let src = Arc::new(Latest::new(Measurement::default()));
        let shared = WriterShared::new();
        let stop = Arc::new(AtomicBool::new(false));
        let cfg =
            PlcClientConfig { command_poll_interval: Some(Duration::from_millis(10)), ..fast_cfg(sim.local_addr()) };
        let h = PlcWriter::spawn(cfg, src.clone(), shared.clone(), stop.clone()).unwrap();
        wait_until("link", Duration::from_secs(5), || shared.link_up());
        sim.plc_write(offset::COMMAND, crate::plc::registers::COMMAND_FORCE_KEYFRAME);
        let mut got = None;
        wait_until("command", Duration::from_secs(5), || {
            got = shared.take_command();
            got.is_some()
        });
        assert_eq!(got, Some(crate::plc::registers::COMMAND_FORCE_KEYFRAME));
        wait_until("busy", Duration::from_secs(5), || sim.block()[21] == COMMAND_RESULT_BUSY);
        // Cyclic writes leave the command word alone while it is pending.
        let w = sim.writes_received();
        wait_until("cyclic writes", Duration::from_secs(5), || sim.writes_received() > w + 3);
        assert_eq!(sim.block()[20], crate::plc::registers::COMMAND_FORCE_KEYFRAME);
        assert_eq!(shared.take_command(), None, "a command is handed out once");
        shared.complete_command(crate::plc::registers::COMMAND_RESULT_DONE);
        wait_until("done", Duration::from_secs(5), || sim.block()[20..22] == [0, 1]);
        stop.store(true, Ordering::Release);
        let st = h.join().unwrap();
        assert_eq!((st.commands_received, st.commands_completed), (1, 1));
    }

    #[test]
    fn reconnects_when_the_plc_restarts_and_publisher_never_waits() {
        let sim = PlcSimulator::start("127.0.0.1:0").unwrap();
        let addr = sim.local_addr();
        let src = Arc::new(Latest::new(Measurement::default()));
        let shared = WriterShared::new();
        let stop = Arc::new(AtomicBool::new(false));
        let h = PlcWriter::spawn(fast_cfg(addr), src.clone(), shared.clone(), stop.clone()).unwrap();
        src.publish(m(1, 0.5, true));
        wait_until("seq 1", Duration::from_secs(5), || sim.decoded().frame_seq == 1);
        sim.stop();
        wait_until("link down", Duration::from_secs(5), || !shared.link_up());
        for i in 2..500 {
            src.publish(m(i, 0.5, true));
        }
        let sim = PlcSimulator::start(addr).unwrap();
        wait_until("seq 499", Duration::from_secs(5), || sim.decoded().frame_seq == 499);
        assert!(shared.counters().reconnects >= 1);
        stop.store(true, Ordering::Release);
        let st = h.join().unwrap();
        // Every published measurement is accounted for.
        assert_eq!(st.measurements_sent + st.superseded, src.version());
        assert!(st.reconnects >= 1);
    }
}
