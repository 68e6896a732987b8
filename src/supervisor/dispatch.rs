//! The commands the running appliance takes, carried out on the supervisor
//! thread (never on a stage's): the PLC's command word (register offset 20,
//! answered in offset 21), `tiltcam ctl` on the control socket, and the
//! OPC UA server's methods (the same requests, on a channel of their own).
//!
//! | PLC | `tiltcam ctl` | what |
//! |---|---|---|
//! | 3 | `force-keyframe` | the next captured frame is a keyframe |
//! | 2 | `ack-alarms` | acknowledge alarms: the latched one goes (the watchdog's clear by themselves when the fault does; a failed re-reference's alarm 43 stays until acknowledged) |
//! | 1 | `re-reference [--reload]` | the platform as it is now becomes the level (or `[reference] file` is loaded again) |
//! | — | `status` | the reference epoch and the newest measurement |
//!
//! A re-reference needs the pipeline, which this layer cannot reach: it goes
//! on a channel to the pipeline's re-reference desk, which answers whoever
//! asked when the job is done; the PLC sees BUSY until then. Any other PLC
//! command is refused and logged, never acted on.

use super::control::{ControlRequest, Pending};
use super::health::LatchedAlarm;
use crate::messages::{AlarmCode, Measurement};
use crate::plc::client::WriterShared;
use crate::plc::registers::{
    COMMAND_ACK_ALARMS, COMMAND_FORCE_KEYFRAME, COMMAND_RESULT_DONE, COMMAND_RESULT_REFUSED, COMMAND_RE_REFERENCE,
};
use crossbeam::channel::{Receiver, Sender, TrySendError};
use std::sync::Arc;

/// What the dispatcher needs of the running pipeline (supervisor/ sits below
/// stages/ and pipeline/ and cannot name them; their shared state implements it).
pub trait PipelineControl: Send + Sync {
    /// The next captured frame is a keyframe.
    fn force_keyframe(&self);
    /// The reference epoch new frames are measured against.
    fn reference_epoch(&self) -> u32;
    /// The newest measurement published, if any.
    fn newest_measurement(&self) -> Option<Measurement>;
}

/// What to re-reference from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReReference {
    /// The platform as it is now becomes the level.
    Teach,
    /// Load `[reference] file` again.
    Reload,
}

impl ReReference {
    pub fn name(self) -> &'static str {
        match self {
            ReReference::Teach => "teach",
            ReReference::Reload => "reload",
        }
    }
}

/// Who asked for a re-reference, to be answered when it is done.
pub enum Asker {
    /// The PLC's command word (offset 20): answered in offset 21.
    Plc,
    /// `tiltcam ctl`: answered on its connection.
    Socket(Pending),
}

impl Asker {
    /// "plc" or "ctl", for the run's records.
    pub fn name(&self) -> &'static str {
        match self {
            Asker::Plc => "plc",
            Asker::Socket(_) => "ctl",
        }
    }

    /// Answer: the PLC with DONE or REFUSED in its result word, `tiltcam
    /// ctl` with the text.
    pub fn answer(self, r: Result<String, String>, writer: &WriterShared) {
        match self {
            Asker::Plc => {
                if let Err(e) = &r {
                    tracing::warn!("PLC re-reference refused: {e}");
                }
                writer.complete_command(if r.is_ok() { COMMAND_RESULT_DONE } else { COMMAND_RESULT_REFUSED });
            }
            Asker::Socket(p) => p.answer(r),
        }
    }
}

/// A re-reference asked for, on its way to the pipeline.
pub struct ReReferenceAsk {
    pub asker: Asker,
    pub request: ReReference,
}

/// Carries the commands out; `poll` once per supervisor tick.
pub struct Dispatcher {
    pub writer: Arc<WriterShared>,
    pub alarms: Arc<LatchedAlarm>,
    pub pipeline: Arc<dyn PipelineControl>,
    /// Requests from the control socket, if there is one.
    pub control: Option<Receiver<Pending>>,
    /// Requests from the OPC UA server's methods, if it runs.
    pub opcua: Option<Receiver<Pending>>,
    /// Requests from the fault drill (`--inject-faults`), if it runs.
    pub drill: Option<Receiver<Pending>>,
    /// To the pipeline's re-reference desk.
    pub rereference: Sender<ReReferenceAsk>,
}

impl Dispatcher {
    /// Carry out the PLC's command and the control socket's request waiting, if any.
    pub fn poll(&mut self) {
        if let Some(cmd) = self.writer.take_command() {
            self.plc_command(cmd);
        }
        if let Some(p) = self.control.as_ref().and_then(|c| c.try_recv().ok()) {
            self.socket_request(p);
        }
        if let Some(p) = self.opcua.as_ref().and_then(|c| c.try_recv().ok()) {
            self.socket_request(p);
        }
        if let Some(p) = self.drill.as_ref().and_then(|c| c.try_recv().ok()) {
            self.socket_request(p);
        }
    }

    fn plc_command(&self, cmd: u16) {
        match cmd {
            COMMAND_FORCE_KEYFRAME => {
                self.pipeline.force_keyframe();
                self.writer.complete_command(COMMAND_RESULT_DONE);
            }
            COMMAND_ACK_ALARMS => {
                self.acknowledge_alarms();
                self.writer.complete_command(COMMAND_RESULT_DONE);
            }
            COMMAND_RE_REFERENCE => self.ask_rereference(Asker::Plc, ReReference::Teach),
            other => {
                tracing::warn!(command = other, "PLC command refused (unknown)");
                self.writer.complete_command(COMMAND_RESULT_REFUSED);
            }
        }
    }

    /// The latched alarm goes, in the next block if it is the one shown;
    /// what it was.
    fn acknowledge_alarms(&self) -> AlarmCode {
        let latched = self.alarms.current();
        self.alarms.acknowledge();
        if latched != AlarmCode::None && self.writer.alarm() == latched {
            self.writer.set_alarm(AlarmCode::None);
        }
        latched
    }

    fn socket_request(&self, p: Pending) {
        match p.request {
            ControlRequest::ReReference { reload } => {
                let what = if reload { ReReference::Reload } else { ReReference::Teach };
                self.ask_rereference(Asker::Socket(p), what);
            }
            ControlRequest::ForceKeyframe => {
                self.pipeline.force_keyframe();
                p.answer(Ok("the next frame is a keyframe".into()));
            }
            ControlRequest::AckAlarms => {
                let latched = self.acknowledge_alarms();
                p.answer(Ok(format!("alarms acknowledged (latched: {})", latched.name())));
            }
            ControlRequest::Status => {
                let line = status_line(self.pipeline.reference_epoch(), self.pipeline.newest_measurement().as_ref());
                p.answer(Ok(line));
            }
        }
    }

    fn ask_rereference(&self, asker: Asker, request: ReReference) {
        match self.rereference.try_send(ReReferenceAsk { asker, request }) {
            Ok(()) => {}
            Err(TrySendError::Full(a)) => {
                a.asker.answer(Err("busy: too many re-references waiting".into()), &self.writer)
            }
            Err(TrySendError::Disconnected(a)) => a.asker.answer(Err("the appliance is stopping".into()), &self.writer),
        }
    }
}

/// `tiltcam ctl status`: the reference epoch and the newest measurement.
pub fn status_line(epoch: u32, m: Option<&Measurement>) -> String {
    match m {
        None => format!("reference epoch {epoch}; no measurement yet"),
        Some(m) if m.is_valid() => format!(
            "reference epoch {epoch}; frame {} tilt x {:+.4}° y {:+.4}° (σ {:.4}° / {:.4}°), valid",
            m.seq, m.tilt_x_deg, m.tilt_y_deg, m.sigma_x_deg, m.sigma_y_deg
        ),
        Some(m) => format!("reference epoch {epoch}; frame {} invalid ({})", m.seq, m.reason().name()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

    #[derive(Default)]
    struct FakePipeline {
        forced: AtomicBool,
        epoch: AtomicU32,
    }

    impl PipelineControl for FakePipeline {
        fn force_keyframe(&self) {
            self.forced.store(true, Ordering::SeqCst);
        }
        fn reference_epoch(&self) -> u32 {
            self.epoch.load(Ordering::SeqCst)
        }
        fn newest_measurement(&self) -> Option<Measurement> {
            None
        }
    }

    #[test]
    fn a_status_line_says_the_epoch_and_the_newest_measurement() {
        assert_eq!(status_line(3, None), "reference epoch 3; no measurement yet");
        let m = Measurement { seq: 7, valid: 1, tilt_x_deg: 0.5, ..Default::default() };
        assert!(status_line(1, Some(&m)).contains("frame 7 tilt x +0.5000°"), "{}", status_line(1, Some(&m)));
    }

    #[test]
    fn a_re_reference_goes_to_the_pipeline_and_a_full_queue_is_refused() {
        let pipeline = Arc::new(FakePipeline::default());
        let (tx, rx) = crossbeam::channel::bounded(1);
        let d = Dispatcher {
            writer: WriterShared::new(),
            alarms: Arc::new(LatchedAlarm::default()),
            pipeline: pipeline.clone(),
            control: None,
            opcua: None,
            drill: None,
            rereference: tx,
        };
        d.plc_command(COMMAND_FORCE_KEYFRAME);
        assert!(pipeline.forced.load(Ordering::SeqCst));
        d.plc_command(COMMAND_RE_REFERENCE);
        let ask = rx.try_recv().expect("the re-reference on its way");
        assert_eq!(ask.request, ReReference::Teach);
        assert_eq!(ask.asker.name(), "plc");
        let (reply, answer) = crossbeam::channel::bounded(1);
        d.ask_rereference(Asker::Plc, ReReference::Teach);
        let p = Pending::new(ControlRequest::ReReference { reload: true }, reply);
        d.socket_request(p);
        assert!(answer.try_recv().unwrap().unwrap_err().contains("busy"), "the queue holds one");
    }
}
