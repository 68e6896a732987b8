//! The classifier as a cross-check of the geometric measurement (issue 18,
//! item 5): two methods that fail differently. What `[classifier]` of
//! rt-config turns on, the rule by which one classified frame is compared
//! with the tilt the pipeline measured on the same frame, and the counters
//! the check's thread keeps for the supervisor (alarm 32) and the report.
//!
//! The rule, per checked frame:
//! - only a valid measurement is compared;
//! - only a frame whose measured tilt lies within [`COMPARE_WITHIN_DEG`] of
//!   a class's tilt is compared (the classes are points: 0°, x+1…x+10°,
//!   y+1…y+10°; a tilt between them, or beyond them, has no class to agree
//!   with);
//! - the two agree when the classifier's class is that class or one
//!   [`AGREE_WITHIN_DEG`] from it (a neighbour: the classifier's mistakes
//!   are to neighbouring classes), and disagree otherwise.
//!
//! The supervisor raises alarm 32 once `[alarms] disagreement_streak`
//! compared checks in a row disagreed, and clears it once as many in a row
//! agreed (`supervisor::conditions`).

use super::class_tilt;
use super::classifier::{Classifier, Verdict};
use crate::messages::Measurement;
use crate::rt::thread::current_thread_cpu_time_ns;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// A measured tilt this close (degrees, Euclidean) to a class's tilt is compared.
pub const COMPARE_WITHIN_DEG: f64 = 0.25;
/// The classifier's class agrees when its tilt is this close to the measured tilt's class.
pub const AGREE_WITHIN_DEG: f64 = 1.0 + 1e-6;

/// `[classifier]` of rt-config: the cross-check, off unless `model` is given.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CrossCheckConfig {
    /// A model directory written by `tiltcam classify train` (relative to the config file).
    pub model: Option<PathBuf>,
    /// Frames classified per second at most.
    pub rate_hz: f64,
}

impl Default for CrossCheckConfig {
    fn default() -> Self {
        CrossCheckConfig { model: None, rate_hz: 1.0 }
    }
}

impl CrossCheckConfig {
    pub fn check(&self) -> Result<(), String> {
        if !(self.rate_hz > 0.0 && self.rate_hz <= 30.0) {
            return Err(format!(
                "classifier.rate_hz = {}: must be above 0 and at most 30 (frames classified per second)",
                self.rate_hz
            ));
        }
        Ok(())
    }
}

/// One check's outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The measurement was invalid: nothing to compare with.
    Invalid,
    /// The measured tilt is not within `COMPARE_WITHIN_DEG` of any class.
    BetweenClasses,
    Agree,
    Disagree,
}

/// The class (index into `classes`) within `COMPARE_WITHIN_DEG` of the tilt, if any.
pub fn class_at(classes: &[String], tilt_x_deg: f64, tilt_y_deg: f64) -> Option<usize> {
    let i = super::nearest_class(classes, tilt_x_deg, tilt_y_deg)?;
    let (x, y) = class_tilt(&classes[i])?;
    ((x - tilt_x_deg).hypot(y - tilt_y_deg) <= COMPARE_WITHIN_DEG).then_some(i)
}

/// Compare the classifier's `classified` class with the measurement of the same frame.
pub fn compare(classes: &[String], classified: usize, m: &Measurement) -> Outcome {
    if !m.is_valid() {
        return Outcome::Invalid;
    }
    let Some(measured) = class_at(classes, m.tilt_x_deg, m.tilt_y_deg) else {
        return Outcome::BetweenClasses;
    };
    let tilt = |i: usize| classes.get(i).and_then(|c| class_tilt(c));
    match (tilt(classified), tilt(measured)) {
        (Some(a), Some(b)) if (a.0 - b.0).hypot(a.1 - b.1) <= AGREE_WITHIN_DEG => Outcome::Agree,
        _ => Outcome::Disagree,
    }
}

/// What the check's thread counts, read by the supervisor every tick and by
/// the report at the end. Atomics only: the supervisor never waits on it.
#[derive(Debug, Default)]
pub struct CrossCheckCounters {
    /// Frames classified.
    classified: AtomicU64,
    /// Frames not compared: their measurement invalid, or its tilt between classes.
    invalid: AtomicU64,
    between_classes: AtomicU64,
    /// Frames whose measurement never came (the pipeline dropped them).
    unmeasured: AtomicU64,
    agreed: AtomicU64,
    disagreed: AtomicU64,
    /// Compared checks in a row that disagreed / agreed (one resets the other).
    disagree_streak: AtomicU64,
    agree_streak: AtomicU64,
    /// Classifications that failed (an OpenCV error).
    errors: AtomicU64,
    /// Classifications whose class is the one nearest the frame's true tilt
    /// (synthetic and replayed frames carry it), of those with a truth.
    right_vs_truth: AtomicU64,
    with_truth: AtomicU64,
    /// CPU time of the classifications, ns in all.
    cpu_ns: AtomicU64,
}

/// What the supervisor reads (`supervisor::conditions`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Streaks {
    pub disagree: u64,
    pub agree: u64,
}

/// The counters at the end of a run (`tiltcam demo --json`: `cross_check`).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CrossCheckReport {
    pub classified: u64,
    pub compared: u64,
    pub agreed: u64,
    pub disagreed: u64,
    pub not_compared_invalid: u64,
    pub not_compared_between_classes: u64,
    pub unmeasured: u64,
    pub errors: u64,
    /// Of the classified frames that carried their true tilt: how many the
    /// classifier put in the class nearest to it.
    pub right_vs_truth: u64,
    pub with_truth: u64,
    /// Mean CPU time of one classification (SIFT, words, histogram, MLP), ms.
    pub mean_cpu_ms: f64,
}

impl CrossCheckCounters {
    /// One classified frame: `outcome` against its measurement (None: it
    /// was never measured), `right`: against its truth, if known.
    pub fn note(&self, outcome: Option<Outcome>, right: Option<bool>, cpu_ns: u64) {
        self.classified.fetch_add(1, Ordering::Relaxed);
        self.cpu_ns.fetch_add(cpu_ns, Ordering::Relaxed);
        if let Some(r) = right {
            self.with_truth.fetch_add(1, Ordering::Relaxed);
            self.right_vs_truth.fetch_add(u64::from(r), Ordering::Relaxed);
        }
        let (count, streak, other) = match outcome {
            None => (&self.unmeasured, None, None),
            Some(Outcome::Invalid) => (&self.invalid, None, None),
            Some(Outcome::BetweenClasses) => (&self.between_classes, None, None),
            Some(Outcome::Agree) => (&self.agreed, Some(&self.agree_streak), Some(&self.disagree_streak)),
            Some(Outcome::Disagree) => (&self.disagreed, Some(&self.disagree_streak), Some(&self.agree_streak)),
        };
        count.fetch_add(1, Ordering::Relaxed);
        if let (Some(s), Some(o)) = (streak, other) {
            o.store(0, Ordering::Release);
            s.fetch_add(1, Ordering::Release);
        }
    }

    /// A frame could not be classified.
    pub fn failed(&self) {
        self.errors.fetch_add(1, Ordering::Relaxed);
    }

    pub fn streaks(&self) -> Streaks {
        Streaks {
            disagree: self.disagree_streak.load(Ordering::Acquire),
            agree: self.agree_streak.load(Ordering::Acquire),
        }
    }

    pub fn report(&self) -> CrossCheckReport {
        let g = |a: &AtomicU64| a.load(Ordering::Acquire);
        let (agreed, disagreed, classified) = (g(&self.agreed), g(&self.disagreed), g(&self.classified));
        CrossCheckReport {
            classified,
            compared: agreed + disagreed,
            agreed,
            disagreed,
            not_compared_invalid: g(&self.invalid),
            not_compared_between_classes: g(&self.between_classes),
            unmeasured: g(&self.unmeasured),
            errors: g(&self.errors),
            right_vs_truth: g(&self.right_vs_truth),
            with_truth: g(&self.with_truth),
            mean_cpu_ms: if classified > 0 { g(&self.cpu_ns) as f64 / classified as f64 / 1e6 } else { 0.0 },
        }
    }
}

/// One check: classify a frame, compare with its measurement, count. What
/// the cross-check's thread runs per frame; allocates nothing (the
/// classifier's buffers are made with it; tests/classify_alloc.rs).
pub struct CrossChecker {
    classifier: Classifier,
    counters: Arc<CrossCheckCounters>,
}

impl CrossChecker {
    pub fn new(classifier: Classifier, counters: Arc<CrossCheckCounters>) -> Self {
        CrossChecker { classifier, counters }
    }

    pub fn classes(&self) -> &[String] {
        &self.classifier.model().info.classes
    }

    /// Classify `gray` (a frame of the model's camera) and compare the class
    /// with `measured`, the same frame's measurement (None: it never came).
    pub fn check(&mut self, gray: &[u8], measured: Option<&Measurement>) -> super::Result<(Verdict, Option<Outcome>)> {
        let cpu0 = current_thread_cpu_time_ns();
        let verdict = self.classifier.classify(gray).inspect_err(|_| self.counters.failed())?;
        let cpu_ns = current_thread_cpu_time_ns().saturating_sub(cpu0);
        let classes = &self.classifier.model().info.classes;
        let outcome = measured.map(|m| compare(classes, verdict.class, m));
        // Against the truth (synthetic and replayed frames), where it stands at a class.
        let right = measured
            .filter(|m| m.truth.known != 0)
            .and_then(|m| class_at(classes, m.truth.tilt_x_deg, m.truth.tilt_y_deg))
            .map(|c| c == verdict.class);
        self.counters.note(outcome, right, cpu_ns);
        Ok((verdict, outcome))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn classes() -> Vec<String> {
        crate::dataset::synth::classes21().into_iter().map(|(n, _)| n).collect()
    }

    fn measured(x: f64, y: f64) -> Measurement {
        Measurement { tilt_x_deg: x, tilt_y_deg: y, valid: 1, ..Default::default() }
    }

    #[test]
    fn only_valid_tilts_near_a_class_are_compared_and_a_neighbour_agrees() {
        let c = classes();
        let idx = |n: &str| c.iter().position(|x| x == n).unwrap();
        assert_eq!(compare(&c, idx("x+5"), &measured(5.1, 0.05)), Outcome::Agree);
        assert_eq!(compare(&c, idx("x+4"), &measured(5.1, 0.05)), Outcome::Agree, "a neighbour");
        assert_eq!(compare(&c, idx("x+3"), &measured(5.1, 0.05)), Outcome::Disagree);
        assert_eq!(compare(&c, idx("y+1"), &measured(0.0, 0.0)), Outcome::Agree, "0's neighbours are x+1 and y+1");
        assert_eq!(compare(&c, idx("y+1"), &measured(1.0, 0.0)), Outcome::Disagree, "x+1 and y+1 are 1.41° apart");
        // The mistake a cross-check exists for: the platform at +5°, the geometric method at 0°.
        assert_eq!(compare(&c, idx("x+5"), &measured(0.02, -0.01)), Outcome::Disagree);
        assert_eq!(compare(&c, idx("x+5"), &measured(4.5, 0.0)), Outcome::BetweenClasses);
        assert_eq!(compare(&c, idx("0"), &measured(0.0, -2.0)), Outcome::BetweenClasses, "no class at y-2");
        assert_eq!(compare(&c, idx("0"), &measured(3.0, 3.0)), Outcome::BetweenClasses);
        let invalid = Measurement { valid: 0, ..measured(0.0, 0.0) };
        assert_eq!(compare(&c, idx("x+9"), &invalid), Outcome::Invalid);
    }

    #[test]
    fn the_streaks_count_compared_checks_in_a_row() {
        let k = CrossCheckCounters::default();
        k.note(Some(Outcome::Disagree), Some(false), 1_000_000);
        k.note(Some(Outcome::BetweenClasses), None, 1_000_000);
        k.note(None, None, 1_000_000);
        k.note(Some(Outcome::Disagree), Some(true), 1_000_000);
        assert_eq!(k.streaks(), Streaks { disagree: 2, agree: 0 }, "checks not compared leave the streak");
        k.note(Some(Outcome::Agree), Some(true), 1_000_000);
        assert_eq!(k.streaks(), Streaks { disagree: 0, agree: 1 });
        k.failed();
        let r = k.report();
        assert_eq!((r.classified, r.compared, r.agreed, r.disagreed), (5, 3, 1, 2));
        assert_eq!((r.not_compared_between_classes, r.unmeasured, r.errors), (1, 1, 1));
        assert_eq!((r.right_vs_truth, r.with_truth), (2, 3));
        assert!((r.mean_cpu_ms - 1.0).abs() < 1e-9);
    }

    #[test]
    fn the_rate_is_checked() {
        assert!(CrossCheckConfig::default().check().is_ok());
        let e = CrossCheckConfig { rate_hz: 0.0, ..Default::default() }.check().unwrap_err();
        assert!(e.contains("classifier.rate_hz"), "{e}");
    }
}
