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
//!
//! This file is the writer's face to the rest of tiltcam ([`PlcWriter`],
//! [`WriterShared`], [`WriterStats`]); its settings are in `client/config.rs`,
//! its loop in `client/writer_task.rs`.

mod config;
mod writer_task;

pub use config::PlcClientConfig;

use crate::messages::{AlarmCode, Measurement};
use crate::rt::latest::Latest;
use hdrhistogram::Histogram;
use std::io;
use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU32, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use writer_task::WriterTask;

/// Lowest / highest trackable end-to-end latency in µs (1 µs .. 60 s).
pub const E2E_LOWEST_US: u64 = 1;
pub const E2E_HIGHEST_US: u64 = 60_000_000;
pub const E2E_SIGFIG: u8 = 3;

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
    /// A re-reference is in progress (the pipeline's re-reference desk sets
    /// it): the level the tilt is measured from is being replaced.
    rereferencing: AtomicBool,
    /// Every alarm active now, not only the one shown: bit i is
    /// `AlarmCode::ALL[i]` (the supervisor sets it each tick).
    active_alarms: AtomicU16,
    /// The end-to-end interval recorder for the periodic reports, taken by the writer when it starts.
    e2e_interval: std::sync::Mutex<Option<crate::telemetry::interval::IntervalRecorder<Histogram<u64>>>>,
    /// Capture → acknowledgement (µs) of every measurement written, readable
    /// at any time (`/metrics`).
    pub e2e_live: crate::telemetry::live::LiveHistogram,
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

    /// Every alarm active now (the watchdog's, the conditions', the latched one).
    pub fn set_active_alarms(&self, alarms: impl Iterator<Item = AlarmCode>) {
        let mask = alarms.fold(0u16, |m, a| m | alarm_bit(a));
        self.active_alarms.store(mask, Ordering::Release);
    }

    /// The alarms active now, as `set_active_alarms` left them (see [`alarms_in`]).
    pub fn active_alarm_mask(&self) -> u16 {
        self.active_alarms.load(Ordering::Acquire)
    }

    /// From the start of a re-reference job to its answer.
    pub fn set_rereferencing(&self, on: bool) {
        self.rereferencing.store(on, Ordering::Release);
    }

    pub fn rereferencing(&self) -> bool {
        self.rereferencing.load(Ordering::Acquire)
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

const _: () = assert!(AlarmCode::ALL.len() <= 16, "the active-alarm mask is a u16: one bit per alarm");

/// `alarm`'s bit in an active-alarm mask (none for `AlarmCode::None`).
pub fn alarm_bit(alarm: AlarmCode) -> u16 {
    match AlarmCode::ALL.iter().position(|&a| a == alarm) {
        Some(i) if alarm != AlarmCode::None => 1 << i,
        _ => 0,
    }
}

/// The alarms of an active-alarm mask, in `AlarmCode::ALL`'s order.
pub fn alarms_in(mask: u16) -> impl Iterator<Item = AlarmCode> {
    AlarmCode::ALL.into_iter().filter(move |&a| alarm_bit(a) & mask != 0)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{InvalidReason, FRAME_KIND_TRACKED};
    use crate::plc::registers::{offset, COMMAND_RESULT_BUSY, STATUS_ALARM_ACTIVE, STATUS_DEGRADED, STATUS_VALID};
    use crate::plc::server::PlcSimulator;
    use crate::rt::clock::monotonic_ns;
    use std::net::SocketAddr;
    use std::time::Duration;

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
