//! `wrong_reference`: the mistake the classifier's cross-check exists for,
//! made for real in the running appliance. The synthetic cell's platform is
//! held at +5° and a re-reference is asked for there, as an operator would
//! (`tiltcam ctl re-reference`): the geometric method then reads 0° and
//! stays valid, while the classifier still sees x+5° and disagrees (alarm
//! 32, status bit 9). Afterwards the platform is levelled, a re-reference
//! taught there again (the fault is over), the platform kept level until
//! the cross-check agrees again, the hold released, and what the drill
//! latched acknowledged.
//!
//! Frames rendered from the hold until the level is taught back carry
//! `Truth::reference_moved`: measured against a level the drill moved on
//! purpose, they are counted apart and not held against the scene's level.

use super::report::Window;
use crate::messages::AlarmCode;
use crate::rt::clock::monotonic_ns;
use crate::source::synthetic::TiltHold;
use crate::supervisor::control::{ask, ControlRequest, Pending};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

/// Where the drill stands the platform (x, y degrees): a class of the model (x+5).
pub const WRONG_LEVEL_DEG: (f64, f64) = (5.0, 0.0);
/// After the platform moves, before the re-reference: the synthetic camera
/// renders a few frames ahead, and the taught keyframe must show the new tilt.
const SETTLE: Duration = Duration::from_millis(250);
/// What the slot allows each re-reference (a keyframe measured, then the first valid measurement).
const TEACH_ALLOWANCE: Duration = Duration::from_millis(600);

/// The cross-check's pace: `[alarms] disagreement_streak` checks at `[classifier] rate_hz`.
#[derive(Debug, Clone, Copy)]
pub struct CrossCheckPace {
    pub streak: u64,
    pub rate_hz: f64,
}

impl CrossCheckPace {
    /// How soon alarm 32 must show once the reference is wrong (the target
    /// this fault is judged on, in place of two frame periods): `streak`
    /// disagreeing checks, plus one check's interval for the first frame
    /// measured against the new reference to be picked. The same holds for
    /// the alarm to go once the level is taught back.
    pub fn visible_within(&self) -> Duration {
        Duration::from_secs_f64((self.streak + 1) as f64 / self.rate_hz)
    }

    /// The fault's whole course: two re-references, alarm 32 shown and held
    /// at least `duration`, then gone again.
    pub fn course(&self, duration: Duration) -> Duration {
        (SETTLE + TEACH_ALLOWANCE) * 2 + duration.max(self.visible_within()) + self.visible_within()
    }
}

/// What the fault needs from the appliance; each None says why it is skipped.
pub(super) struct WrongReferenceParts<'a> {
    pub hold: Option<&'a Arc<TiltHold>>,
    pub pace: Option<CrossCheckPace>,
    /// `[reference] file`: a taught reference is saved over it.
    pub reference_file: bool,
    pub requests: &'a crossbeam::channel::Sender<Pending>,
    pub latched: &'a crate::supervisor::health::LatchedAlarm,
}

/// Why the fault cannot run here, if it cannot.
pub(super) fn missing(parts: &WrongReferenceParts, every: Duration, duration: Duration) -> Option<String> {
    let Some(pace) = parts.pace else {
        return Some("wrong_reference needs the classifier's cross-check ([classifier] model): without it nothing sees a wrong reference".into());
    };
    if parts.hold.is_none() {
        return Some("wrong_reference needs the synthetic cell (source.kind = \"synthetic\") to stand the platform at +5°; a real platform has to be tilted by hand".into());
    }
    if parts.reference_file {
        return Some("wrong_reference would save its wrong reference over [reference] file (every taught reference is written there); run the drill without one".into());
    }
    let course = pace.course(duration);
    (course > every).then(|| {
        format!(
            "wrong_reference needs {:.1} s ({} checks at {} Hz to show alarm 32, as many to clear it, two re-references): longer than --fault-every {:.1} s",
            course.as_secs_f64(),
            pace.streak,
            pace.rate_hz,
            every.as_secs_f64()
        )
    })
}

/// Make the mistake, hold it, put everything back. `w.onset_ns` becomes the
/// moment the wrong reference was in force (the desk answers once a frame
/// was measured against it), `w.cleared_ns` the moment the level was taught back.
pub(super) fn inject(parts: &WrongReferenceParts, w: &mut Window, duration: Duration, stop: &AtomicBool) {
    let (Some(hold), Some(pace)) = (parts.hold, parts.pace) else { return };
    let latched_before = parts.latched.current();
    hold.mark_reference_moved(true);
    hold.hold(WRONG_LEVEL_DEG.0, WRONG_LEVEL_DEG.1);
    super::campaign::sleep_until(monotonic_ns() + SETTLE.as_nanos() as u64, stop);
    match ask(parts.requests, ControlRequest::ReReference { reload: false }) {
        Ok(answer) => tracing::info!("wrong_reference: taught at +5°: {answer}"),
        Err(e) => w.skipped = Some(format!("the re-reference at +5° was refused: {e}")),
    }
    w.onset_ns = monotonic_ns();
    let held = duration.max(pace.visible_within());
    super::campaign::sleep_until(w.onset_ns + held.as_nanos() as u64, stop);
    // Put things back, even when stopping: the level, taught there again.
    hold.hold(0.0, 0.0);
    std::thread::sleep(SETTLE);
    let mut taught = Err(String::new());
    for _ in 0..3 {
        taught = ask(parts.requests, ControlRequest::ReReference { reload: false });
        if taught.is_ok() {
            break;
        }
    }
    match taught {
        // From here every frame rendered is measured against the scene's level again.
        Ok(_) => hold.mark_reference_moved(false),
        // Its frames stay marked: they are measured against the wrong level.
        Err(e) => tracing::error!(
            "wrong_reference: the level could not be taught back ({e}); the appliance measures against +5°"
        ),
    }
    w.cleared_ns = monotonic_ns();
    // Level until the cross-check agrees again: under a moving profile its
    // checks between two classes compare nothing, and alarm 32 would stay.
    super::campaign::sleep_until(w.cleared_ns + pace.visible_within().as_nanos() as u64, stop);
    hold.release();
    let latched = parts.latched.current();
    if latched != AlarmCode::None && latched != latched_before {
        if let Err(e) = ask(parts.requests, ControlRequest::AckAlarms) {
            tracing::warn!("wrong_reference: alarm {} not acknowledged: {e}", latched.name());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_target_is_the_cross_checks_streak_plus_one_check_and_a_short_slot_is_refused() {
        let pace = CrossCheckPace { streak: 3, rate_hz: 4.0 };
        assert_eq!(pace.visible_within(), Duration::from_secs(1));
        let (tx, _rx) = crossbeam::channel::bounded(1);
        let latched = crate::supervisor::health::LatchedAlarm::default();
        let hold = Arc::new(TiltHold::default());
        let parts = WrongReferenceParts {
            hold: Some(&hold),
            pace: Some(pace),
            reference_file: false,
            requests: &tx,
            latched: &latched,
        };
        let (slot, three) = (Duration::from_secs(10), Duration::from_secs(3));
        assert_eq!(missing(&parts, slot, three), None);
        let why = missing(&parts, Duration::from_secs(5), three).unwrap();
        assert!(why.contains("--fault-every 5.0"), "{why}");
        // The defaults (3 checks at 1 Hz): 4 s to show, 4 s to clear, two re-references: a 10 s slot holds them.
        let slow = WrongReferenceParts { pace: Some(CrossCheckPace { streak: 3, rate_hz: 1.0 }), ..parts };
        assert_eq!(missing(&slow, slot, three), None);
        assert!(missing(&slow, Duration::from_secs(9), three).is_some());
        let camera = WrongReferenceParts { hold: None, ..slow };
        assert!(missing(&camera, slot, three).unwrap().contains("synthetic"));
        let blind = WrongReferenceParts { pace: None, ..camera };
        assert!(missing(&blind, slot, three).unwrap().contains("[classifier] model"));
    }
}
