//! The alarms that come from rates and streaks rather than from silence
//! (the watchdog's): deadlines missed (21) and frames dropped (22) over the
//! last second, an invalid streak (31), the classifier's cross-check
//! disagreeing with the measurement (32), and PLC link errors (50). The
//! supervisor asks once per tick; everything here is arithmetic on counters
//! the stages and the PLC writer already keep, in a fixed-size ring.

use crate::measure::classify::cross_check::Streaks;
use crate::messages::AlarmCode;
use crate::telemetry::accounting::Outcomes;
use serde::Deserialize;

/// `[alarms]` of rt-config.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlarmLimits {
    /// Alarm 22 when more than this fraction of the last second's captured
    /// frames were dropped because the pipeline was behind (stale, overrun).
    pub max_drop_rate: f64,
    /// Alarm 21 when more than this fraction of the last second's
    /// measurements came later than `[budgets] deadline_us`.
    pub max_deadline_miss_rate: f64,
    /// Alarm 31 when this many measurements in a row were invalid.
    pub invalid_streak: u64,
    /// Alarm 32 (with `[classifier] model`) when this many of the
    /// cross-check's compared frames in a row disagreed with the measured
    /// tilt; it clears when as many in a row agree.
    pub disagreement_streak: u64,
}

impl Default for AlarmLimits {
    fn default() -> Self {
        AlarmLimits { max_drop_rate: 0.1, max_deadline_miss_rate: 0.1, invalid_streak: 15, disagreement_streak: 3 }
    }
}

impl AlarmLimits {
    pub fn check(&self) -> Result<(), String> {
        for (name, v) in
            [("max_drop_rate", self.max_drop_rate), ("max_deadline_miss_rate", self.max_deadline_miss_rate)]
        {
            if !(0.0..1.0).contains(&v) {
                return Err(format!("alarms.{name} = {v}: must be at least 0 and below 1 (a fraction of the frames)"));
            }
        }
        if self.invalid_streak == 0 {
            return Err("alarms.invalid_streak = 0: must be at least 1 (measurements in a row)".into());
        }
        if self.disagreement_streak == 0 {
            return Err("alarms.disagreement_streak = 0: must be at least 1 (cross-checks in a row)".into());
        }
        Ok(())
    }
}

/// The rates are judged over this much of the recent past.
pub const RATE_WINDOW_NS: u64 = 1_000_000_000;
/// A rate is judged only once the window holds this many frames: one late
/// frame in the first few is no rate.
const MIN_FRAMES_FOR_A_RATE: u64 = 5;
/// Alarm 50 stays this long after the link is back, so a PLC scanning every
/// 100 ms or slower still reads it.
pub const PLC_LINK_ALARM_HOLD_NS: u64 = 2_000_000_000;
/// Ring slots: one every `RATE_WINDOW_NS / SLOTS`.
const SLOTS: usize = 10;

/// What the PLC writer tells about the link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkSignals {
    /// Failed requests so far (timeouts, I/O errors, exceptions).
    pub failures: u64,
    pub up: bool,
}

/// Which condition alarms are active now.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Active {
    pub deadline_missed: bool,
    pub frames_dropped: bool,
    pub invalid_streak: bool,
    pub classifier_disagrees: bool,
    pub plc_link_errors: bool,
}

impl Active {
    /// The active ones, most severe first (the order the alarm code takes them in).
    pub fn alarms(&self) -> impl Iterator<Item = AlarmCode> {
        [
            (self.deadline_missed, AlarmCode::DeadlineMissed),
            (self.frames_dropped, AlarmCode::FramesDropped),
            (self.invalid_streak, AlarmCode::InvalidStreak),
            (self.classifier_disagrees, AlarmCode::ClassifierDisagrees),
            (self.plc_link_errors, AlarmCode::PlcLinkErrors),
        ]
        .into_iter()
        .filter_map(|(on, a)| on.then_some(a))
    }
}

pub struct Conditions {
    limits: AlarmLimits,
    /// (time, counters) every `RATE_WINDOW_NS / SLOTS`, the oldest overwritten.
    ring: [(u64, Outcomes); SLOTS],
    filled: usize,
    next: usize,
    link_failures_seen: u64,
    /// Monotonic ns until which alarm 50 shows (0: not shown); while the
    /// link is down it is pushed forward.
    plc_alarm_until_ns: u64,
    /// Alarm 32 is up: it stays until the cross-check agrees often enough in a row.
    disagrees: bool,
}

impl Conditions {
    pub fn new(limits: AlarmLimits) -> Self {
        Conditions {
            limits,
            ring: [(0, Outcomes::default()); SLOTS],
            filled: 0,
            next: 0,
            link_failures_seen: 0,
            plc_alarm_until_ns: 0,
            disagrees: false,
        }
    }

    /// One look at the counters at `now_ns`; `cross_check`: the classifier's
    /// streaks, when it runs.
    pub fn check(
        &mut self,
        now: Outcomes,
        link: Option<LinkSignals>,
        cross_check: Option<Streaks>,
        now_ns: u64,
    ) -> Active {
        let newest_slot_ns = if self.filled == 0 { 0 } else { self.ring[(self.next + SLOTS - 1) % SLOTS].0 };
        if self.filled == 0 || now_ns.saturating_sub(newest_slot_ns) >= RATE_WINDOW_NS / SLOTS as u64 {
            self.ring[self.next] = (now_ns, now);
            self.next = (self.next + 1) % SLOTS;
            self.filled = (self.filled + 1).min(SLOTS);
        }
        // The oldest slot: up to a window ago.
        let (_, then) = self.ring[if self.filled < SLOTS { 0 } else { self.next }];
        let rate = |part: u64, whole: u64| (whole >= MIN_FRAMES_FOR_A_RATE).then(|| part as f64 / whole as f64);
        let dropped = rate(now.behind - then.behind, now.captured - then.captured);
        let late = rate(now.late - then.late, now.timed - then.timed);
        Active {
            deadline_missed: late.is_some_and(|r| r > self.limits.max_deadline_miss_rate),
            frames_dropped: dropped.is_some_and(|r| r > self.limits.max_drop_rate),
            invalid_streak: now.invalid_streak >= self.limits.invalid_streak,
            classifier_disagrees: cross_check.is_some_and(|s| self.disagreement(s)),
            plc_link_errors: link.is_some_and(|l| self.link_errors(l, now_ns)),
        }
    }

    /// Up after `disagreement_streak` disagreements in a row, down after as many agreements.
    fn disagreement(&mut self, s: Streaks) -> bool {
        let n = self.limits.disagreement_streak;
        if s.disagree >= n {
            self.disagrees = true;
        } else if s.agree >= n {
            self.disagrees = false;
        }
        self.disagrees
    }

    fn link_errors(&mut self, link: LinkSignals, now_ns: u64) -> bool {
        if link.failures != self.link_failures_seen || (!link.up && self.plc_alarm_until_ns != 0) {
            self.link_failures_seen = link.failures;
            self.plc_alarm_until_ns = now_ns + PLC_LINK_ALARM_HOLD_NS;
        }
        if self.plc_alarm_until_ns != 0 && now_ns >= self.plc_alarm_until_ns {
            self.plc_alarm_until_ns = 0;
        }
        self.plc_alarm_until_ns != 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// 30 fps for `frames`, with `behind` of every 10 dropped and `late` of every 10 late.
    fn run(c: &mut Conditions, o: &mut Outcomes, t: &mut u64, frames: u64, behind: u64, late: u64) -> Active {
        let mut a = Active::default();
        for i in 0..frames {
            *t += 33 * MS;
            o.captured += 1;
            if i % 10 < behind {
                o.behind += 1;
            } else {
                o.timed += 1;
                o.late += u64::from(i % 10 < late);
            }
            a = c.check(*o, None, None, *t);
        }
        a
    }

    #[test]
    fn rates_over_the_last_second_raise_and_clear_21_and_22() {
        let mut c = Conditions::new(AlarmLimits::default());
        let (mut o, mut t) = (Outcomes::default(), 0);
        assert_eq!(run(&mut c, &mut o, &mut t, 60, 0, 0), Active::default());
        let a = run(&mut c, &mut o, &mut t, 10, 5, 0);
        assert!(a.frames_dropped && !a.deadline_missed, "{a:?}");
        let a = run(&mut c, &mut o, &mut t, 20, 0, 5);
        assert!(a.deadline_missed, "{a:?}");
        // A second of good frames clears both.
        assert_eq!(run(&mut c, &mut o, &mut t, 35, 0, 0), Active::default());
    }

    #[test]
    fn the_invalid_streak_counts_in_a_row() {
        let mut c = Conditions::new(AlarmLimits { invalid_streak: 3, ..Default::default() });
        let o = Outcomes { invalid_streak: 2, ..Default::default() };
        assert!(!c.check(o, None, None, 0).invalid_streak);
        assert!(c.check(Outcomes { invalid_streak: 3, ..o }, None, None, MS).invalid_streak);
        assert!(!c.check(Outcomes { invalid_streak: 0, ..o }, None, None, 2 * MS).invalid_streak);
    }

    #[test]
    fn alarm_32_rises_after_the_streak_of_disagreements_and_falls_after_as_many_agreements() {
        let mut c = Conditions::new(AlarmLimits { disagreement_streak: 3, ..Default::default() });
        let o = Outcomes::default();
        let mut at = |disagree, agree| c.check(o, None, Some(Streaks { disagree, agree }), 0).classifier_disagrees;
        assert!(!at(2, 0));
        assert!(at(3, 0));
        assert!(at(0, 1) && at(0, 2), "one or two agreements do not clear it");
        assert!(!at(0, 3));
        assert!(!at(1, 0));
        assert!(!c.check(o, None, None, 0).classifier_disagrees, "no cross-check, no alarm 32");
    }

    #[test]
    fn plc_link_errors_show_until_the_link_has_been_back_for_the_hold() {
        let mut c = Conditions::new(AlarmLimits::default());
        let o = Outcomes::default();
        let at = |c: &mut Conditions, failures, up, t| {
            c.check(o, Some(LinkSignals { failures, up }), None, t).plc_link_errors
        };
        assert!(!at(&mut c, 0, true, 0));
        assert!(at(&mut c, 1, false, 10 * MS), "the first failure raises it");
        // Down for longer than the hold: still shown, so the PLC reads it when it is back.
        assert!(at(&mut c, 1, false, 10 * MS + 3 * PLC_LINK_ALARM_HOLD_NS));
        let back = 10 * MS + 3 * PLC_LINK_ALARM_HOLD_NS + MS;
        assert!(at(&mut c, 1, true, back));
        assert!(at(&mut c, 1, true, back + PLC_LINK_ALARM_HOLD_NS - 2 * MS));
        assert!(!at(&mut c, 1, true, back + PLC_LINK_ALARM_HOLD_NS + MS), "cleared after the hold");
        assert!(!c.check(o, None, None, back + 2 * PLC_LINK_ALARM_HOLD_NS).plc_link_errors, "no PLC link, no alarm");
    }

    #[test]
    fn the_limits_are_checked() {
        assert!(AlarmLimits::default().check().is_ok());
        let e = AlarmLimits { max_drop_rate: 1.5, ..Default::default() }.check().unwrap_err();
        assert!(e.contains("alarms.max_drop_rate"), "{e}");
        assert!(AlarmLimits { invalid_streak: 0, ..Default::default() }.check().is_err());
        assert!(AlarmLimits { disagreement_streak: 0, ..Default::default() }.check().is_err());
    }
}
