//! The watchdog's log of alarms raised and cleared. An alarm that comes and
//! goes again and again (a camera running late on a loaded host raises and
//! clears camera_stalled many times a second) is logged in full the first
//! time, with its recovery, then as one line with a count every `every`, and
//! once more when it has stayed away for `every`: the journal gets a few
//! lines a minute, not thousands, and no count is lost.

use crate::messages::AlarmCode;
use crate::supervisor::watchdog::Health;
use crate::telemetry::repeat::{Log, Repeated};
use std::time::Duration;

/// How often a repeating alarm gets a line.
pub const ALARM_LOG_EVERY: Duration = Duration::from_secs(10);

#[derive(Debug, Clone)]
struct Entry {
    repeated: Repeated,
    last_raised_ns: u64,
    /// The current episode's raise was logged (so its recovery is too).
    logged: bool,
}

/// What the supervisor logs of its alarm changes (one entry per alarm code:
/// no allocation after the start).
#[derive(Debug, Clone)]
pub struct AlarmLog {
    every_ns: u64,
    entries: [Entry; AlarmCode::ALL.len()],
}

impl AlarmLog {
    pub fn new(every: Duration) -> Self {
        let e = Entry { repeated: Repeated::new(every), last_raised_ns: 0, logged: false };
        AlarmLog { every_ns: every.as_nanos() as u64, entries: std::array::from_fn(|_| e.clone()) }
    }

    fn entry(&mut self, alarm: AlarmCode) -> &mut Entry {
        let i = AlarmCode::ALL.iter().position(|&a| a == alarm).expect("every alarm is in ALL");
        &mut self.entries[i]
    }

    /// `h` was raised at `now_ns`; what was logged, if anything.
    pub fn raised(&mut self, h: Health, now_ns: u64) -> Log {
        let every = Duration::from_nanos(self.every_ns);
        let e = self.entry(h.alarm);
        e.last_raised_ns = now_ns;
        let log = e.repeated.occurred(now_ns);
        e.logged = log != Log::Quiet;
        match log {
            Log::First => tracing::error!("watchdog: {}", h.describe()),
            Log::Again(n) => tracing::error!("watchdog: {}: raised {n} times in the last {every:?}", h.describe()),
            Log::Quiet => {}
        }
        log
    }

    /// `h` cleared: logged when its raise was. True if it logged.
    pub fn cleared(&mut self, h: Health) -> bool {
        let logged = std::mem::take(&mut self.entry(h.alarm).logged);
        if logged {
            tracing::warn!("watchdog: recovered from {}", h.describe());
        }
        logged
    }

    /// Once a loop: an alarm not raised for `every` ends its run of repeats,
    /// with a line for the raises not logged one by one. The alarm still
    /// shown (`current`) has not ended. Returns how many runs ended.
    pub fn tick(&mut self, current: AlarmCode, now_ns: u64) -> usize {
        let every_ns = self.every_ns;
        let mut ended = 0;
        for (alarm, e) in AlarmCode::ALL.iter().zip(self.entries.iter_mut()) {
            if *alarm == current || now_ns.saturating_sub(e.last_raised_ns) < every_ns {
                continue;
            }
            if let Some(total) = e.repeated.ended() {
                ended += 1;
                if total > 1 {
                    tracing::warn!(
                        "watchdog: {} raised {total} times in all, not again in the last {:?}",
                        alarm.name().replace('_', " "),
                        Duration::from_nanos(every_ns)
                    );
                }
            }
        }
        ended
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn camera() -> Health {
        Health { alarm: AlarmCode::CameraStalled, stalled_stage: None }
    }

    #[test]
    fn a_flapping_alarm_logs_once_then_a_count_per_period_then_its_end() {
        let mut log = AlarmLog::new(Duration::from_secs(10));
        let (mut lines, mut quiet) = (Vec::new(), 0);
        // Raised every 100 ms and cleared 50 ms later, for 25 s.
        for k in 0..250u64 {
            let t = k * 100 * MS;
            match log.raised(camera(), t) {
                Log::Quiet => quiet += 1,
                l => lines.push(l),
            }
            let recovery_logged = log.cleared(camera());
            assert_eq!(recovery_logged, k % 100 == 0, "raise {k}");
            assert_eq!(log.tick(AlarmCode::None, t + 50 * MS), 0, "not over yet");
        }
        assert_eq!(lines, [Log::First, Log::Again(100), Log::Again(100)]);
        assert_eq!(quiet, 247);
        // Quiet for 10 s: the run of repeats ends, once.
        let last = 249 * 100 * MS;
        assert_eq!(log.tick(AlarmCode::None, last + 9_000 * MS), 0);
        assert_eq!(log.tick(AlarmCode::None, last + 10_000 * MS), 1);
        assert_eq!(log.tick(AlarmCode::None, last + 20_000 * MS), 0);
        assert_eq!(log.raised(camera(), last + 30_000 * MS), Log::First, "a new episode is logged in full");
    }

    #[test]
    fn an_alarm_still_shown_does_not_end() {
        let mut log = AlarmLog::new(Duration::from_secs(10));
        assert_eq!(log.raised(camera(), 0), Log::First);
        assert_eq!(log.tick(AlarmCode::CameraStalled, 60_000 * MS), 0);
        assert!(log.cleared(camera()));
        assert_eq!(log.tick(AlarmCode::None, 60_001 * MS), 1);
    }
}
