//! Re-reference while running: "the platform is level now" (PLC command 1,
//! `tiltcam ctl re-reference`), or "load the reference file again" (`tiltcam
//! ctl re-reference --reload`, after `tiltcam reference` made a new one).
//!
//! The job runs on its own ordinary thread, never on a stage's: it asks the
//! pipeline for one keyframe's image and measured pose
//! (crate::reference::live), builds the new reference keyframe from them,
//! checks its texture, installs it (`ReferenceControl::install`: the stages
//! change over with the next frame, without stopping), and waits for the
//! first valid measurement against it. If none comes, the previous reference
//! is put back. On success the new reference is written to `[reference]
//! file` (the previous file kept as `.prev`), so a restart keeps the new level.
//!
//! The asks come from the supervisor's dispatcher (`supervisor::dispatch`)
//! on a channel; the desk runs one job at a time and answers whoever asked.

use super::reference::InstallError;
use super::reference::ReferenceControl;
use crate::measure::orb::OrbExtractor;
use crate::measure::MeasureError;
use crate::plc::client::WriterShared;
use crate::reference::file::{write_keyframe, KeyframeFile};
use crate::reference::live::SnapshotPose;
use crate::reference::teach::check_texture;
use crate::reference::{PlanePose, ReferenceKeyframe};
use crate::rt::error_chain::chain;
use crate::supervisor::dispatch::{Asker, ReReference, ReReferenceAsk};
use crate::telemetry::summary::ReReferenceRecord;
use crossbeam::channel::Receiver;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const NOTHING_TO_RELOAD: &str =
    "nothing to reload: this appliance has no [reference] file (the synthetic cell's reference is made at start)";

/// Why a re-reference did not take effect (the previous reference stays).
#[derive(Debug, thiserror::Error)]
pub enum ReReferenceError {
    #[error("starting the re-reference thread")]
    Spawn(#[source] std::io::Error),
    #[error("the re-reference thread panicked")]
    Panicked,
    #[error("{NOTHING_TO_RELOAD}")]
    NothingToReload,
    /// The reference file to reload, or the one written.
    #[error(transparent)]
    File(#[from] crate::camera::files::FileError),
    #[error("the new reference is too weak, the previous one stays: {}", advice.join("; "))]
    TooWeak { advice: Vec<String> },
    #[error(transparent)]
    Install(#[from] InstallError),
    /// `back`: whether the previous reference could be put back.
    #[error("no valid measurement against the new reference within {:.1} s: {back}", within.as_secs_f64())]
    NotMeasured { within: Duration, back: String },
    /// `last`: what the last attempt saw.
    #[error("the platform cannot be measured now ({last}): re-reference needs a clear, valid view; the previous reference stays")]
    NoView { last: String },
    #[error("keyframe {seq} has no valid pose")]
    NoPose { seq: u64 },
    #[error(transparent)]
    Measure(#[from] MeasureError),
    #[error("building the reference from the keyframe to teach from")]
    Teach(#[source] MeasureError),
    #[error("keeping the previous reference as {}", prev.display())]
    KeepPrevious {
        prev: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

type Result<T, E = ReReferenceError> = std::result::Result<T, E>;

/// A re-reference that took effect.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub epoch: u32,
    pub features: usize,
    /// Share of the 4x4 platform grid that holds features.
    pub spread: f64,
    /// Teach: the tilt the platform had against the previous level (now zero).
    pub previous_tilt: Option<(f64, f64)>,
    /// Teach: the keyframe taught from.
    pub keyframe_seq: Option<u64>,
    /// Where the new reference was written, if anywhere.
    pub saved: Option<PathBuf>,
    pub took_ms: f64,
}

impl Outcome {
    /// One line for the log and `tiltcam ctl`.
    pub fn describe(&self) -> String {
        let mut s = format!(
            "reference epoch {}: {} platform features, spread {:.0} %",
            self.epoch,
            self.features,
            self.spread * 100.0
        );
        if let (Some(seq), Some((x, y))) = (self.keyframe_seq, self.previous_tilt) {
            s += &format!(
                ", taught from keyframe {seq}, which the previous level measured at tilt x {x:+.4}° y {y:+.4}° (now 0)"
            );
        }
        match &self.saved {
            Some(p) => s += &format!(", saved to {}", p.display()),
            None => s += ", not saved (no [reference] file: the synthetic cell's reference lives in memory)",
        }
        s + &format!(", {:.0} ms", self.took_ms)
    }
}

/// Timing of the job.
#[derive(Debug, Clone, Copy)]
pub struct Timeouts {
    /// For one keyframe's snapshot to come back measured.
    pub snapshot: Duration,
    /// Keyframes tried before giving up (one may be invalid: a passing arm, glare).
    pub attempts: u32,
    /// For the first valid measurement against the new reference.
    pub first_valid: Duration,
}

impl Timeouts {
    /// The longest a job waits: every keyframe attempt, then the first valid measurement.
    pub fn longest(&self) -> Duration {
        self.snapshot * self.attempts.max(1) + self.first_valid
    }
}

impl Default for Timeouts {
    fn default() -> Self {
        Timeouts { snapshot: Duration::from_secs(1), attempts: 3, first_valid: Duration::from_secs(2) }
    }
}

/// A job in progress.
pub struct Job {
    pub request: ReReference,
    handle: JoinHandle<Result<Outcome>>,
}

impl Job {
    pub fn start(
        request: ReReference,
        ctl: Arc<ReferenceControl>,
        file: Option<PathBuf>,
        timeouts: Timeouts,
    ) -> Result<Job> {
        let handle = std::thread::Builder::new()
            .name("re-reference".into())
            .spawn(move || run(request, &ctl, file.as_deref(), timeouts))
            .map_err(ReReferenceError::Spawn)?;
        Ok(Job { request, handle })
    }

    pub fn is_finished(&self) -> bool {
        self.handle.is_finished()
    }

    pub fn join(self) -> Result<Outcome> {
        self.handle.join().map_err(|_| ReReferenceError::Panicked)?
    }
}

/// The whole job, on the caller's thread.
pub fn run(request: ReReference, ctl: &ReferenceControl, file: Option<&Path>, timeouts: Timeouts) -> Result<Outcome> {
    let t0 = Instant::now();
    let previous = ctl.current();
    let (new, taught) = match request {
        ReReference::Teach => {
            let (image, sp) = snapshot(ctl, timeouts)?;
            (teach(ctl, &previous, &image, &sp)?, Some(sp))
        }
        ReReference::Reload => {
            let path = file.ok_or(ReReferenceError::NothingToReload)?;
            let kff = crate::reference::file::read_keyframe(path)?;
            kff.check_camera(ctl.camera(), &path.display().to_string())?;
            (kff.keyframe, None)
        }
    };
    let tex = check_texture(&new);
    if !tex.ok() {
        return Err(ReReferenceError::TooWeak { advice: tex.advice });
    }
    let new = Arc::new(new);
    let epoch = ctl.install(new.clone())?;
    if !wait_measured(ctl, epoch, timeouts.first_valid) {
        let back = ctl
            .install(previous.clone())
            .map(|e| format!("the previous reference is back (epoch {e})"))
            .unwrap_or_else(|e| format!("putting the previous reference back failed too: {e}"));
        return Err(ReReferenceError::NotMeasured { within: timeouts.first_valid, back });
    }
    ctl.collect_retired();
    let saved = match (request, file) {
        (ReReference::Teach, Some(path)) => {
            save(path, ctl, &new, taught.as_ref())?;
            Some(path.to_path_buf())
        }
        (ReReference::Reload, Some(path)) => Some(path.to_path_buf()),
        _ => None,
    };
    Ok(Outcome {
        epoch,
        features: tex.features,
        spread: tex.spread(),
        previous_tilt: taught.map(|s| (s.tilt_x_deg, s.tilt_y_deg)),
        keyframe_seq: taught.map(|s| s.seq),
        saved,
        took_ms: t0.elapsed().as_secs_f64() * 1e3,
    })
}

/// One keyframe's image (rectified, or the sensor's with `[orb]
/// sensor_frames`) and its valid pose: force a keyframe and
/// take it, trying again when it is not measured validly.
fn snapshot(ctl: &ReferenceControl, t: Timeouts) -> Result<(Vec<u8>, SnapshotPose)> {
    let sh = ctl.shared();
    let mut last = String::from("no keyframe came");
    for _ in 0..t.attempts.max(1) {
        sh.handoffs.snapshot.request();
        sh.control.force_keyframe();
        let until = Instant::now() + t.snapshot;
        let got = loop {
            if let Some(s) = sh.handoffs.snapshot.take() {
                break Some(s);
            }
            if Instant::now() >= until || sh.should_stop() {
                break None;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        match got {
            Some((img, sp)) if sp.pose.is_some() => return Ok((img, sp)),
            Some((_, sp)) => last = format!("keyframe {} was not measured validly", sp.seq),
            None => {
                sh.handoffs.snapshot.cancel();
                last = format!("no keyframe was measured within {:.1} s", t.snapshot.as_secs_f64());
            }
        }
    }
    Err(ReReferenceError::NoView { last })
}

/// The new reference from a keyframe and its measured pose: that pose is the
/// new level; the keyframe's features, back-projected through it, are the
/// new reference features (in the platform's own frame, as before: the
/// platform extent and pivot carry over).
pub fn teach(
    ctl: &ReferenceControl,
    previous: &ReferenceKeyframe,
    image: &[u8],
    sp: &SnapshotPose,
) -> Result<ReferenceKeyframe> {
    let pose = sp.pose.ok_or(ReReferenceError::NoPose { seq: sp.seq })?;
    let plane =
        PlanePose { r_ref: pose.rot, t_ref: pose.t, pivot: previous.plane.pivot, extent: previous.plane.extent };
    let cam = ctl.camera();
    if !ctl.vision().orb.sensor_frames {
        let mut orb = OrbExtractor::for_reference(&ctl.vision().orb)?;
        return Ok(crate::measure::reference::from_undistorted(
            image,
            cam.width,
            cam.height,
            &cam.intrinsics(),
            plane,
            &mut orb,
        )?);
    }
    // Keyframes on sensor frames: the snapshot is the sensor image, rectified
    // here (off the stage threads) as commissioning does; the sensor image
    // stays with the reference (what tracking on sensor frames follows).
    crate::measure::reference::build_reference(cam, image, plane, &ctl.vision().orb).map_err(ReReferenceError::Teach)
}

/// Has a valid measurement against `epoch` come out within `timeout`?
fn wait_measured(ctl: &ReferenceControl, epoch: u32, timeout: Duration) -> bool {
    let until = Instant::now() + timeout;
    while Instant::now() < until && !ctl.shared().should_stop() {
        if ctl.shared().control.measured_epoch.load(Ordering::Acquire) >= epoch {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    ctl.shared().control.measured_epoch.load(Ordering::Acquire) >= epoch
}

/// Write the taught reference over `path`, keeping the previous file as `<path>.prev`.
fn save(path: &Path, ctl: &ReferenceControl, kf: &ReferenceKeyframe, taught: Option<&SnapshotPose>) -> Result<()> {
    let note = match taught {
        Some(s) => format!("re-referenced live, keyframe {}", s.seq),
        None => "re-referenced".into(),
    };
    let f = KeyframeFile {
        camera: *ctl.camera(),
        orb: ctl.vision().orb.settings(),
        created: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0),
        note,
        keyframe: kf.clone(),
    };
    if path.exists() {
        let prev = PathBuf::from(format!("{}.prev", path.display()));
        // Whole or absent like the reference itself: a crash mid-copy never leaves half a .prev.
        let keep = std::fs::read(path).and_then(|b| crate::rt::files::write_atomic(&prev, &b));
        keep.map_err(|source| ReReferenceError::KeepPrevious { prev, source })?;
    }
    write_keyframe(path, &f)?;
    Ok(())
}

/// The appliance's re-reference desk: one job at a time, its answer to
/// whoever asked, alarm 43 (ReReferenceFailed, latched until the PLC
/// acknowledges alarms or a re-reference succeeds) when it fails.
pub struct Desk {
    ctl: Arc<ReferenceControl>,
    writer: Arc<WriterShared>,
    file: Option<PathBuf>,
    asks: Receiver<ReReferenceAsk>,
    pub timeouts: Timeouts,
    job: Option<(Job, Asker, Instant)>,
    /// The newest `MAX_REREFERENCE_RECORDS`: a PLC that re-references every
    /// shift for a year keeps a bounded list.
    records: std::collections::VecDeque<ReReferenceRecord>,
}

/// Re-reference records a run keeps for its summary (the newest).
pub const MAX_REREFERENCE_RECORDS: usize = 64;

/// Append `r`, dropping the oldest once `cap` are held.
fn push_capped<T>(list: &mut std::collections::VecDeque<T>, r: T, cap: usize) {
    if list.len() >= cap {
        list.pop_front();
    }
    list.push_back(r);
}

impl Desk {
    pub fn new(
        ctl: Arc<ReferenceControl>,
        writer: Arc<WriterShared>,
        file: Option<PathBuf>,
        asks: Receiver<ReReferenceAsk>,
    ) -> Self {
        let records = std::collections::VecDeque::with_capacity(MAX_REREFERENCE_RECORDS);
        Desk { ctl, writer, file, asks, timeouts: Timeouts::default(), job: None, records }
    }

    /// Start a re-reference, or refuse it while one is in progress.
    pub fn ask(&mut self, asker: Asker, request: ReReference) {
        // Requests that cannot be carried out are refused without an alarm:
        // nothing was tried, the reference in force is untouched.
        if self.job.is_some() {
            asker.answer(Err("a re-reference is already in progress".into()), &self.writer);
            return;
        }
        if request == ReReference::Reload && self.file.is_none() {
            asker.answer(Err(NOTHING_TO_RELOAD.into()), &self.writer);
            return;
        }
        match Job::start(request, self.ctl.clone(), self.file.clone(), self.timeouts) {
            Ok(job) => {
                tracing::info!(?request, "re-reference started");
                self.writer.set_rereferencing(true);
                self.job = Some((job, asker, Instant::now()));
            }
            Err(e) => asker.answer(Err(chain(&e)), &self.writer),
        }
    }

    /// Take up what was asked and answer a finished job (called by the appliance's loop).
    pub fn poll(&mut self) {
        while let Ok(a) = self.asks.try_recv() {
            self.ask(a.asker, a.request);
        }
        self.answer_finished();
    }

    fn answer_finished(&mut self) {
        if self.job.as_ref().is_some_and(|(j, _, _)| j.is_finished()) {
            let (job, asker, t0) = self.job.take().expect("checked");
            let request = job.request;
            let result = job.join();
            let asked_by = asker.name();
            let epoch = self.ctl.shared().control.reference_epoch.load(Ordering::Acquire);
            let (ok, message) = match &result {
                Ok(o) => (true, o.describe()),
                Err(e) => (false, format!("re-reference failed: {}", chain(e))),
            };
            eprintln!("tiltcam: {message}");
            let alarm = crate::messages::AlarmCode::ReReferenceFailed;
            if ok {
                self.ctl.shared().alarms.clear(alarm);
            } else {
                self.ctl.shared().alarms.latch(alarm);
                // Into the next block at once (the supervisor would show it
                // within its tick), unless a worse alarm is up: the PLC reads
                // the alarm no later than the refusal.
                if self.writer.alarm_code() == 0 {
                    self.writer.set_alarm(alarm);
                }
            }
            let record = ReReferenceRecord {
                asked_by,
                request: request.name(),
                ok,
                epoch,
                message: message.clone(),
                took_ms: t0.elapsed().as_secs_f64() * 1e3,
            };
            push_capped(&mut self.records, record, MAX_REREFERENCE_RECORDS);
            // After the alarm of a failure, so that no one sees NORMAL in between.
            self.writer.set_rereferencing(false);
            asker.answer(if ok { Ok(message) } else { Err(message) }, &self.writer);
        }
    }

    /// Wait for a job in progress and answer it (asks still queued are
    /// refused: the appliance is stopping); the run's newest records.
    pub fn finish(mut self) -> Vec<ReReferenceRecord> {
        while let Ok(a) = self.asks.try_recv() {
            a.asker.answer(Err("the appliance is stopping".into()), &self.writer);
        }
        while self.job.is_some() {
            self.answer_finished();
            std::thread::sleep(Duration::from_millis(5));
        }
        self.ctl.collect_retired();
        self.records.into()
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_record_list_keeps_the_newest() {
        let mut list = std::collections::VecDeque::new();
        for k in 0..100 {
            super::push_capped(&mut list, k, 64);
        }
        assert_eq!(list.len(), 64);
        assert_eq!((list.front(), list.back()), (Some(&36), Some(&99)));
    }
}
