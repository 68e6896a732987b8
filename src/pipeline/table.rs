//! The appliance's threads, in one table: what runs, under which thread
//! name, where (`[threads.*]` of rt-config: core and SCHED_FIFO priority),
//! and how long its end may take once it is asked to stop. The pipeline
//! starts the parts in the table's order and ends each within its time;
//! one that does not end in time is named in the run's error.

use crate::messages::StageId;
use crate::rt::thread::ThreadSpec;
use serde::Deserialize;
use std::time::Duration;

/// `[threads.*]` of rt-config: where each stage runs and at what priority.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ThreadsConfig {
    pub capture: ThreadSpec,
    pub undistort: ThreadSpec,
    pub orb: ThreadSpec,
    #[serde(rename = "match")]
    pub matcher: ThreadSpec,
    pub pose: ThreadSpec,
    pub track: ThreadSpec,
    pub plc_writer: ThreadSpec,
    /// The watchdog: light, but it must run on time to raise an alarm within two periods.
    pub supervisor: ThreadSpec,
}

impl ThreadsConfig {
    pub fn stage(&self, stage: StageId) -> &ThreadSpec {
        match stage {
            StageId::Capture => &self.capture,
            StageId::Undistort => &self.undistort,
            StageId::Orb => &self.orb,
            StageId::Match => &self.matcher,
            StageId::Pose => &self.pose,
            StageId::Track => &self.track,
            StageId::Writer => &self.plc_writer,
        }
    }
}

/// A part of the appliance that runs on a thread (or a few) of its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    /// A pipeline stage: one thread, pinned and real-time as configured.
    Stage(StageId),
    /// The built-in PLC simulator on loopback (`plc.mode = "simulator"`).
    PlcSimulator,
    /// The PLC writer: every measurement to the PLC over Modbus TCP.
    PlcWriter,
    /// The periodic latency reports (`--report DIR`).
    Reporter,
    /// Server mode: the registers for a PLC that polls.
    Server,
    /// The re-reference desk: a job thread of its own while a re-reference
    /// is in progress (PLC command 1, `tiltcam ctl re-reference`).
    ReReference,
    /// The control socket of `tiltcam ctl`.
    Control,
    /// The watchdog, the alarms and the commands.
    Supervisor,
    /// The web page and `/metrics` (`[web] listen`, `--web`).
    Web,
    /// The classifier's cross-check (`[classifier] model`): low priority,
    /// off the stages' cores.
    CrossCheck,
    /// The OPC UA server (`[opcua] endpoint`, `--opcua`).
    Opcua,
    /// Fault injection (`--inject-faults`) and the register observer that
    /// watches what the PLC is shown.
    Faults,
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq)]
pub struct ThreadEntry {
    pub part: Part,
    /// The thread's name, as `ps -L` and the report show it.
    pub name: &'static str,
    /// Core and priority; the helper threads run unpinned at SCHED_OTHER.
    pub thread: ThreadSpec,
    /// How long the part may take to end once asked to stop.
    pub end_within: Duration,
}

/// The stages in start order: capture last, so that every link it feeds
/// has its reader when the first frame goes out.
pub const STAGE_START_ORDER: [StageId; 6] =
    [StageId::Undistort, StageId::Orb, StageId::Match, StageId::Pose, StageId::Track, StageId::Capture];

/// A stage drains what is in flight and sees its upstream end within its
/// input wait; one that has not ended after this is stuck.
pub const STAGE_END_WITHIN: Duration = Duration::from_secs(5);

/// What every helper part may take beyond its own longest wait (a request
/// timeout, a fault's duration) to end.
pub const END_MARGIN: Duration = Duration::from_secs(2);

/// Which parts besides the stages run, and their longest own waits.
#[derive(Debug, Clone, Default)]
pub struct PartsWanted {
    pub simulator: bool,
    /// The writer's longest wait on the PLC (connect or request timeout), if it runs.
    pub writer: Option<Duration>,
    pub reporter: bool,
    pub server: bool,
    pub control: bool,
    pub web: bool,
    pub cross_check: bool,
    pub opcua: bool,
    /// The longest a fault lasts, if faults are injected (a CPU hog runs to its end).
    pub faults: Option<Duration>,
}

/// The stage rows: what `pipeline::start` starts.
pub fn stage_rows(threads: &ThreadsConfig) -> Vec<ThreadEntry> {
    STAGE_START_ORDER
        .iter()
        .map(|&s| ThreadEntry {
            part: Part::Stage(s),
            name: s.name(),
            thread: threads.stage(s).clone(),
            end_within: STAGE_END_WITHIN,
        })
        .collect()
}

/// The whole appliance, in start order: the simulator (the writer needs
/// its address), the stages, the writer, the reporter (it reports the
/// stages' grants), server mode, the re-reference desk, the control socket,
/// the classifier's cross-check (the supervisor reads its streaks), the
/// supervisor (its dispatcher reads the control socket's requests and
/// hands re-references to the desk), the web server (it shows what they
/// all share), the OPC UA server (the same, and its methods go to the
/// dispatcher), and the fault campaign last (it
/// watches the PLC link and acts on the running parts).
pub fn table(threads: &ThreadsConfig, wanted: &PartsWanted) -> Vec<ThreadEntry> {
    let helper = |part, name, end_within| ThreadEntry { part, name, thread: ThreadSpec::default(), end_within };
    let mut rows = Vec::new();
    if wanted.simulator {
        rows.push(helper(Part::PlcSimulator, "plc-simulator", END_MARGIN));
    }
    rows.extend(stage_rows(threads));
    if let Some(wait) = wanted.writer {
        rows.push(ThreadEntry {
            part: Part::PlcWriter,
            name: "plc-writer",
            thread: threads.plc_writer.clone(),
            end_within: wait + END_MARGIN,
        });
    }
    if wanted.reporter {
        rows.push(helper(Part::Reporter, "report", END_MARGIN));
    }
    if wanted.server {
        rows.push(helper(Part::Server, "plc-serve", END_MARGIN));
    }
    let rereference = super::rereference::Timeouts::default().longest();
    rows.push(helper(Part::ReReference, "re-reference", rereference + END_MARGIN));
    if wanted.control {
        rows.push(helper(Part::Control, "control", END_MARGIN));
    }
    if wanted.cross_check {
        // It ends after the classification in progress and its wait for a measurement.
        rows.push(helper(Part::CrossCheck, "cross-check", END_MARGIN + Duration::from_secs(1)));
    }
    rows.push(ThreadEntry {
        part: Part::Supervisor,
        name: "supervisor",
        thread: threads.supervisor.clone(),
        end_within: END_MARGIN,
    });
    if wanted.web {
        rows.push(helper(Part::Web, "web", END_MARGIN));
    }
    if wanted.opcua {
        rows.push(helper(Part::Opcua, "opcua", END_MARGIN));
    }
    if let Some(longest) = wanted.faults {
        rows.push(helper(Part::Faults, "fault-injector", longest + END_MARGIN));
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stages_start_capture_last_and_take_their_thread_settings() {
        let threads =
            ThreadsConfig { orb: ThreadSpec { core: Some(1), priority: Some(70) }, ..ThreadsConfig::default() };
        let rows = stage_rows(&threads);
        assert_eq!(rows.len(), 6);
        assert_eq!(rows.last().unwrap().part, Part::Stage(StageId::Capture));
        let orb = rows.iter().find(|r| r.name == "orb").unwrap();
        assert_eq!(orb.thread.core, Some(1));
    }

    #[test]
    fn only_the_parts_wanted_run_in_dependency_order() {
        let wanted = PartsWanted {
            simulator: true,
            writer: Some(Duration::from_millis(1000)),
            control: true,
            cross_check: true,
            faults: Some(Duration::from_secs(3)),
            ..PartsWanted::default()
        };
        let rows = table(&ThreadsConfig::default(), &wanted);
        let names: Vec<&str> = rows.iter().map(|r| r.name).collect();
        assert_eq!(
            names,
            [
                "plc-simulator",
                "undistort",
                "orb",
                "match",
                "pose",
                "track",
                "capture",
                "plc-writer",
                "re-reference",
                "control",
                "cross-check",
                "supervisor",
                "fault-injector"
            ]
        );
        let writer = rows.iter().find(|r| r.part == Part::PlcWriter).unwrap();
        assert_eq!(writer.end_within, Duration::from_millis(1000) + END_MARGIN);
        let least: Vec<Part> = table(&ThreadsConfig::default(), &PartsWanted::default())
            .iter()
            .map(|r| r.part)
            .filter(|p| !matches!(p, Part::Stage(_)))
            .collect();
        assert_eq!(least, [Part::ReReference, Part::Supervisor], "always: the commands and their desk");
    }
}
