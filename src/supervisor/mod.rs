//! The supervisor: the watchdog over the stages' heartbeats and the camera,
//! the alarms and status bits it shows the PLC, systemd's watchdog, and the
//! commands the appliance takes while running (the PLC's command word and
//! the control socket of `tiltcam ctl`).
pub mod alarm_log;
pub mod conditions;
pub mod control;
pub mod dispatch;
pub mod health;
pub mod watchdog;

use crate::messages::AlarmCode;
use crate::plc::client::WriterShared;
use crate::rt::clock::monotonic_ns;
use crate::rt::notify::Notifier;
use crate::supervisor::health::{LatchedAlarm, StageHealth};
use crate::telemetry::accounting::Accounting;
use dispatch::Dispatcher;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use watchdog::{Health, Watchdog};

/// One alarm episode, for the run's report.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FaultEvent {
    pub alarm: &'static str,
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
    /// The newest `MAX_FAULT_EVENTS` alarm episodes, oldest first: an
    /// appliance that runs for a year keeps a bounded log.
    pub faults: heapless::Deque<FaultEvent, MAX_FAULT_EVENTS>,
    /// Episodes in all, those that no longer fit in `faults` included.
    pub fault_episodes: u64,
}

/// Alarm episodes the supervisor keeps for the report.
pub const MAX_FAULT_EVENTS: usize = 256;

impl SupervisorStats {
    /// `alarm` was raised at `now_ns`: a new episode (the oldest goes when the log is full).
    fn raised(&mut self, alarm: AlarmCode, now_ns: u64) {
        if self.faults.is_full() {
            self.faults.pop_front();
        }
        let _ = self.faults.push_back(FaultEvent { alarm: alarm.name(), raised_ns: now_ns, cleared_ns: 0 });
        self.fault_episodes += 1;
    }

    /// `alarm` cleared at `now_ns`: its open episode ends.
    fn cleared(&mut self, alarm: AlarmCode, now_ns: u64) {
        if let Some(f) = self.faults.iter_mut().rev().find(|f| f.cleared_ns == 0 && f.alarm == alarm.name()) {
            f.cleared_ns = now_ns;
        }
    }
}

/// The supervisor thread: the watchdog every few ms, the alarm and status
/// bits to the PLC writer, the commands of the PLC and the control socket
/// (`dispatch.rs`), and systemd's watchdog fed only while healthy. The
/// pipeline starts its thread (`[threads.supervisor]`) and stops it.
pub struct Supervisor {
    pub frame_period_ns: u64,
    /// A real-time request was refused: status bit 3 (degraded) for the
    /// whole run, and alarm 60 latched at start until the PLC acknowledges.
    /// Set by whoever starts the threads once their grants are known.
    pub best_effort: Arc<AtomicBool>,
    /// When the rate and streak alarms are raised.
    pub limits: conditions::AlarmLimits,
    /// tiltcam writes to the PLC (client mode): its link errors raise alarm 50.
    pub plc_client: bool,
    pub health: Arc<StageHealth>,
    pub accounting: Arc<Accounting>,
    pub latched: Arc<LatchedAlarm>,
    pub writer: Arc<WriterShared>,
    /// The stages the watchdog expects heartbeats from.
    pub watched: [bool; crate::messages::STAGE_COUNT],
    /// Carries out the PLC's commands and `tiltcam ctl`'s requests.
    pub dispatch: Option<Dispatcher>,
    /// The classifier's cross-check, when it runs (alarm 32).
    pub cross_check: Option<Arc<crate::measure::classify::cross_check::CrossCheckCounters>>,
    /// The threads granted SCHED_FIFO: one that loses it while running sets
    /// status bit 3 while it lasts and latches alarm 60.
    pub rt_watch: crate::rt::thread::SchedWatch,
}

impl Supervisor {
    /// The thread's body, until `stop` is set. (`SupervisorStats::rt_grant`
    /// is for whoever started the thread to fill in.)
    pub fn run(mut self, stop: &AtomicBool) -> SupervisorStats {
        let mut st = SupervisorStats::default();
        let notifier = Notifier::from_env();
        let ping_every = crate::rt::notify::watchdog_interval();
        let mut last_ping = 0u64;
        let period = self.frame_period_ns;
        let mut wd = Watchdog::new(period, watchdog::SILENT_PERIODS, 25_000_000, self.watched, monotonic_ns());
        // Look often enough that a fault is seen well inside two periods.
        let tick = Duration::from_nanos((period / 8).clamp(1_000_000, 10_000_000));
        let mut current = Health { alarm: AlarmCode::None, stalled_stage: None };
        let mut conditions = conditions::Conditions::new(self.limits);
        let (mut started_best_effort, mut rt_lost, mut last_rt_check) = (false, false, 0u64);
        let mut alarm_log = alarm_log::AlarmLog::new(alarm_log::ALARM_LOG_EVERY);
        if let Some(n) = &notifier {
            let _ = n.ready();
        }
        while !stop.load(Ordering::Relaxed) {
            std::thread::sleep(tick);
            let now = monotonic_ns();
            if !started_best_effort && self.best_effort.load(Ordering::Acquire) {
                started_best_effort = true;
                self.latched.latch(AlarmCode::RealtimeUnavailable);
                tracing::warn!("running best-effort: status bit 3 (degraded) set, alarm 60 raised until acknowledged");
            }
            // Once a frame period: seen within two, at two syscalls per thread.
            if now.saturating_sub(last_rt_check) >= period {
                last_rt_check = now;
                match (self.rt_watch.lost(), rt_lost) {
                    (Some(t), false) => {
                        rt_lost = true;
                        self.latched.latch(AlarmCode::RealtimeUnavailable);
                        tracing::warn!(
                            thread = t.name.as_str(),
                            tid = t.tid,
                            "a thread lost SCHED_FIFO {} while running: status bit 3 (degraded) while it lasts, alarm 60 until acknowledged",
                            t.priority
                        );
                    }
                    (None, true) => {
                        rt_lost = false;
                        tracing::info!(
                            "every real-time thread runs SCHED_FIFO again (alarm 60 stays until acknowledged)"
                        );
                    }
                    _ => {}
                }
            }
            let base_status = match started_best_effort || rt_lost {
                true => crate::plc::registers::STATUS_DEGRADED,
                false => 0,
            };
            let pipeline = wd.check(&self.health, &self.accounting, now);
            let link = self.plc_client.then(|| {
                let c = self.writer.counters();
                conditions::LinkSignals { failures: c.timeouts + c.errors, up: self.writer.link_up() }
            });
            let streaks = self.cross_check.as_ref().map(|c| c.streaks());
            let active = conditions.check(self.accounting.outcomes(), link, streaks, now);
            let latched = self.latched.current();
            let (h, status) = verdict(pipeline, active, latched, base_status);
            self.writer.set_active_alarms([pipeline.alarm, latched].into_iter().chain(active.alarms()));
            st.checks += 1;
            if h != current {
                if !current.healthy() {
                    alarm_log.cleared(current);
                    st.cleared(current.alarm, now);
                }
                if !h.healthy() {
                    alarm_log.raised(h, now);
                    st.raised(h.alarm, now);
                }
                current = h;
                self.writer.set_alarm(h.alarm);
            }
            alarm_log.tick(current.alarm, now);
            self.writer.set_extra_status(status);
            if pipeline.healthy() {
                if let (Some(n), Some(every)) = (&notifier, ping_every) {
                    if now.saturating_sub(last_ping) >= every.as_nanos() as u64 {
                        let _ = n.watchdog();
                        last_ping = now;
                        st.watchdog_pings += 1;
                    }
                }
            }
            if let Some(d) = &mut self.dispatch {
                d.poll();
            }
        }
        if let Some(n) = &notifier {
            let _ = n.stopping();
        }
        st
    }
}

/// The alarm the PLC is shown and the status bits: the watchdog's verdict
/// first (the pipeline or the camera is not working), then the pipeline
/// falling behind (21, 22), a failed re-reference (43, latched), an invalid
/// streak (31), the classifier disagreeing (32), PLC link errors (50),
/// running best-effort (60, latched).
/// The status bits are those of every active alarm, not only the one shown.
/// Only the watchdog's verdict starves systemd's watchdog.
fn verdict(pipeline: Health, active: conditions::Active, latched: AlarmCode, base_status: u16) -> (Health, u16) {
    use crate::plc::registers::alarm_status_bits;
    let mut status = base_status | alarm_status_bits(pipeline.alarm) | alarm_status_bits(latched);
    for a in active.alarms() {
        status |= alarm_status_bits(a);
    }
    if !pipeline.healthy() {
        return (pipeline, status);
    }
    let (advisory, operator) = match latched {
        AlarmCode::None => (None, None),
        a if a.is_advisory() => (Some(a), None),
        a => (None, Some(a)),
    };
    let behind = |a: &AlarmCode| matches!(a, AlarmCode::DeadlineMissed | AlarmCode::FramesDropped);
    let shown = active
        .alarms()
        .find(behind)
        .or(operator)
        .or_else(|| active.alarms().find(|a| !behind(a)))
        .or(advisory)
        .unwrap_or(AlarmCode::None);
    (Health { alarm: shown, stalled_stage: None }, status)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plc::registers::{STATUS_DEADLINE_MISSED, STATUS_DEGRADED, STATUS_REFERENCE_MISSING};

    #[test]
    fn the_alarm_shown_is_the_most_severe_and_the_bits_are_all_of_them() {
        let healthy = Health { alarm: AlarmCode::None, stalled_stage: None };
        let none = conditions::Active::default();
        assert_eq!(verdict(healthy, none, AlarmCode::None, 0), (healthy, 0));
        let streak = conditions::Active { invalid_streak: true, plc_link_errors: true, ..none };
        assert_eq!(verdict(healthy, streak, AlarmCode::None, 0).0.alarm, AlarmCode::InvalidStreak);
        assert_eq!(verdict(healthy, streak, AlarmCode::ReReferenceFailed, 0).0.alarm, AlarmCode::ReReferenceFailed);
        let behind = conditions::Active { frames_dropped: true, ..streak };
        let (h, bits) = verdict(healthy, behind, AlarmCode::RealtimeUnavailable, STATUS_DEGRADED);
        assert_eq!((h.alarm, bits), (AlarmCode::FramesDropped, STATUS_DEGRADED | STATUS_DEADLINE_MISSED));
        let camera = Health { alarm: AlarmCode::CameraStalled, stalled_stage: None };
        let (h, bits) = verdict(camera, behind, AlarmCode::ReReferenceFailed, 0);
        assert_eq!(h, camera);
        assert_eq!(
            bits,
            crate::plc::registers::STATUS_CAMERA_FAULT | STATUS_DEADLINE_MISSED | STATUS_REFERENCE_MISSING
        );
        let link = conditions::Active { plc_link_errors: true, ..none };
        assert_eq!(verdict(healthy, link, AlarmCode::None, 0).0.alarm, AlarmCode::PlcLinkErrors);
        // Running best-effort is shown only when nothing else is.
        assert_eq!(verdict(healthy, link, AlarmCode::RealtimeUnavailable, 0).0.alarm, AlarmCode::PlcLinkErrors);
        assert_eq!(verdict(healthy, streak, AlarmCode::RealtimeUnavailable, 0).0.alarm, AlarmCode::InvalidStreak);
        assert_eq!(verdict(healthy, none, AlarmCode::RealtimeUnavailable, 0).0.alarm, AlarmCode::RealtimeUnavailable);
    }

    #[test]
    fn the_alarm_log_keeps_the_newest_episodes_and_counts_them_all() {
        let mut st = SupervisorStats::default();
        for t in 0..(MAX_FAULT_EVENTS as u64 + 10) {
            st.raised(AlarmCode::CameraStalled, 10 * t);
            st.cleared(AlarmCode::CameraStalled, 10 * t + 5);
        }
        assert_eq!(st.fault_episodes, MAX_FAULT_EVENTS as u64 + 10);
        assert_eq!(st.faults.len(), MAX_FAULT_EVENTS);
        assert_eq!(st.faults.front().unwrap().raised_ns, 100, "the 10 oldest went");
        assert!(st.faults.iter().all(|f| f.cleared_ns == f.raised_ns + 5));
        st.raised(AlarmCode::StageStalled, 1);
        assert_eq!(st.faults.back().unwrap().cleared_ns, 0, "still active");
    }
}
