//! The writer's loop on its tokio runtime: connect with backoff, write the
//! block when there is something new (or the quiet period is up, or the
//! supervision changed), run the command handshake, and count every
//! outcome into [`WriterStats`] and [`WriterShared`].

use super::{latency_us, LinkState, PlcClientConfig, WriterShared, WriterStats};
use crate::messages::{AlarmCode, InvalidReason, Measurement};
use crate::plc::registers::{
    encode, offset, BlockInput, TiltValue, BLOCK_LEN, COMMAND_NONE, COMMAND_RESULT_BUSY, DATA_LEN,
};
use crate::rt::clock::monotonic_ns;
use crate::rt::latest::Latest;
use hdrhistogram::Histogram;
use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::time::{timeout, Instant};
use tokio_modbus::client::Context;
use tokio_modbus::prelude::*;

/// How often the idle writer looks at the shutdown flag and the command
/// completion slot.
const IDLE_SLICE: Duration = Duration::from_millis(20);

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
        reference_moved: 0,
        _pad: [0; 5],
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

pub(super) struct WriterTask {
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
    pub(super) fn new(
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

    pub(super) async fn run(mut self) -> WriterStats {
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
                self.shared.e2e_live.record(e2e);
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
