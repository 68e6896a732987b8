//! The supervisor: the watchdog over the stages' heartbeats and the camera,
//! the alarms and status bits it shows the PLC, and systemd's watchdog.
pub mod health;
pub mod watchdog;

use crate::messages::AlarmCode;
use crate::plc::client::WriterShared;
use crate::rt::clock::monotonic_ns;
use crate::rt::notify::Notifier;
use crate::supervisor::health::{LatchedAlarm, StageHealth};
use crate::telemetry::accounting::Accounting;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;
use watchdog::{Health, Watchdog};

/// One alarm episode, for the run's report.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FaultEvent {
    pub alarm: String,
    /// Monotonic ns when the watchdog raised it, and when it cleared (0: still active).
    pub raised_ns: u64,
    pub cleared_ns: u64,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SupervisorStats {
    /// What the supervisor thread was granted (pinning, SCHED_FIFO).
    pub rt_grant: String,
    pub checks: u64,
    pub watchdog_pings: u64,
    pub faults: Vec<FaultEvent>,
}

/// What the supervisor thread needs.
pub struct SupervisorSpec {
    pub frame_period_ns: u64,
    /// Status bits always set (e.g. degraded when running best-effort).
    pub base_status: u16,
    /// `[threads.supervisor]` and the rt policy.
    pub thread: crate::rt::thread::ThreadSpec,
    pub rt_policy: crate::rt::thread::RtPolicy,
}

/// The supervisor thread: the watchdog every few ms, the alarm and status
/// bits to the PLC writer, and systemd's watchdog fed only while healthy.
pub fn spawn(
    spec: SupervisorSpec,
    health: Arc<StageHealth>,
    accounting: Arc<Accounting>,
    latched: Arc<LatchedAlarm>,
    writer: Arc<WriterShared>,
    stop: Arc<AtomicBool>,
    watched: [bool; crate::messages::STAGE_COUNT],
) -> std::io::Result<JoinHandle<SupervisorStats>> {
    std::thread::Builder::new().name("supervisor".into()).spawn(move || {
        let rt_grant = match crate::rt::thread::apply_current("supervisor", &spec.thread, spec.rt_policy) {
            Ok(g) => g.detail,
            Err(e) => {
                // Required real-time refused: the pipeline's own threads refuse the same way and stop the run.
                tracing::error!("supervisor: {e}");
                e.to_string()
            }
        };
        let mut st = SupervisorStats { rt_grant, ..Default::default() };
        let notifier = Notifier::from_env();
        let ping_every = crate::rt::notify::watchdog_interval();
        let mut last_ping = 0u64;
        let mut wd = Watchdog::new(spec.frame_period_ns, watchdog::SILENT_PERIODS, 25_000_000, watched, monotonic_ns());
        // Look often enough that a fault is seen well inside two periods.
        let tick = Duration::from_nanos((spec.frame_period_ns / 8).clamp(1_000_000, 10_000_000));
        let mut current = Health { alarm: AlarmCode::None, stalled_stage: None };
        if let Some(n) = &notifier {
            let _ = n.ready();
        }
        while !stop.load(Ordering::Relaxed) {
            std::thread::sleep(tick);
            let now = monotonic_ns();
            let pipeline = wd.check(&health, &accounting, now);
            // An application alarm (a failed re-reference) shows while the
            // watchdog has nothing worse; it does not starve systemd's watchdog.
            let h = match latched.current() {
                a if pipeline.healthy() && a != AlarmCode::None => Health { alarm: a, stalled_stage: None },
                _ => pipeline,
            };
            st.checks += 1;
            if h != current {
                if !h.healthy() {
                    tracing::error!("watchdog: {}", h.describe());
                    st.faults.push(FaultEvent { alarm: h.alarm.name().into(), raised_ns: now, cleared_ns: 0 });
                } else {
                    tracing::warn!("watchdog: recovered from {}", current.describe());
                }
                if !current.healthy() {
                    if let Some(f) =
                        st.faults.iter_mut().rev().find(|f| f.cleared_ns == 0 && f.alarm == current.alarm.name())
                    {
                        f.cleared_ns = now;
                    }
                }
                current = h;
                writer.set_alarm(h.alarm);
                writer.set_extra_status(spec.base_status | crate::plc::registers::alarm_status_bits(h.alarm));
            }
            if pipeline.healthy() {
                if let (Some(n), Some(every)) = (&notifier, ping_every) {
                    if now.saturating_sub(last_ping) >= every.as_nanos() as u64 {
                        let _ = n.watchdog();
                        last_ping = now;
                        st.watchdog_pings += 1;
                    }
                }
            }
        }
        if let Some(n) = &notifier {
            let _ = n.stopping();
        }
        st
    })
}
