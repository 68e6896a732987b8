//! The whole appliance: the stage threads and every part around them (the
//! PLC simulator and writer, the latency reporter, server mode, the
//! re-reference desk, the control socket, the supervisor, the fault
//! campaign), started from the thread table (`table.rs`), watched while the
//! run goes on, and ended in order, each part within its time.

use super::error::ApplianceError;
use super::plc::{self, PlcLink};
use super::rereference::Desk;
use super::shutdown::Shutdown;
use super::stages::{Running, StageStarter};
use super::table::{self, Part, PartsWanted, ThreadEntry};
use crate::faults::campaign::Campaign;
use crate::faults::observer::Observer;
use crate::faults::FaultSwitch;
use crate::messages::{Measurement, StageId, STAGE_COUNT};
use crate::plc::client::{PlcWriter, WriterShared, WriterStats};
use crate::plc::serve::{ServeConfig, ServerMode};
use crate::plc::server::PlcSimulator;
use crate::reference::ReferenceKeyframe;
use crate::rt::clock::monotonic_ns;
use crate::rt::thread::{spawn_stage, RtError, RtGrant, SchedWatch, StageThread};
use crate::source::FrameSource;
use crate::supervisor::control::ControlSocket;
use crate::supervisor::dispatch::Dispatcher;
use crate::supervisor::{Supervisor, SupervisorStats};
use crate::telemetry::report::{LiveReport, Snapshot};
use crate::telemetry::summary::{Summary, SummaryInputs, Tally};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;
type Result<T, E = ApplianceError> = std::result::Result<T, E>;

pub use super::spec::{ApplianceReport, ApplianceSpec};

/// How long a failed run waits at most for alarm 23 to reach the PLC
/// before it stops (the whole end must stay within 1 s of the failure).
const FAILURE_SHOWN_WITHIN: Duration = Duration::from_millis(300);

type WriterGrant = Arc<Mutex<Option<Result<RtGrant, RtError>>>>;

/// The running appliance.
pub struct Appliance {
    rows: Vec<ThreadEntry>,
    source_name: String,
    seconds: Option<f64>,
    tracking: bool,
    lock_memory: bool,
    locked: bool,
    plc: PlcLink,
    running: Running,
    tap: crossbeam::channel::Receiver<Measurement>,
    tally: Tally,
    writer_shared: Arc<WriterShared>,
    writer: Option<JoinHandle<WriterStats>>,
    writer_stop: Arc<AtomicBool>,
    writer_grant: WriterGrant,
    sim: Option<PlcSimulator>,
    live_report: Option<LiveReport>,
    server: Option<ServerMode>,
    desk: Desk,
    control: Option<ControlSocket>,
    supervisor: StageThread<SupervisorStats>,
    supervisor_stop: Arc<AtomicBool>,
    faults: Option<(Campaign, Observer)>,
    web: Option<crate::web::WebServer>,
    cross_check: Option<super::cross_check::CrossCheck>,
    opcua: Option<crate::opcua::OpcuaServer>,
    t_start: u64,
}

/// The stages the watchdog expects heartbeats from, and the latency report
/// reports: the track stage only gets frames with tracking on.
fn stages_at_work(tracking: bool) -> Vec<StageId> {
    let mut stages = vec![StageId::Capture, StageId::Undistort, StageId::Orb, StageId::Match, StageId::Pose];
    if tracking {
        stages.push(StageId::Track);
    }
    stages
}

impl Appliance {
    /// Start every part of the table, in its order; returns when the stages
    /// take frames and every part runs.
    pub fn start(
        spec: ApplianceSpec,
        source: Box<dyn FrameSource>,
        reference: Arc<ReferenceKeyframe>,
    ) -> Result<Appliance> {
        let ApplianceSpec {
            pipeline,
            fps,
            mut plc,
            server,
            report,
            faults,
            control,
            reference_file,
            seconds,
            lock_memory,
            alarms,
            web,
            cross_check,
            opcua,
        } = spec;
        if faults.is_some() && plc.client().is_none() && server.is_none() {
            return Err(ApplianceError::FaultsWithoutPlc);
        }
        // Fault injection wraps the camera (the other faults act on the running parts).
        let fault_switch = Arc::new(FaultSwitch::default());
        let pace = cross_check.as_ref().map(|c| (alarms.disagreement_streak, c.rate_hz));
        let wrong_reference = (source.tilt_hold(), pace, reference_file.is_some());
        let source: Box<dyn FrameSource> = match &faults {
            Some(_) => Box::new(crate::faults::source::FaultySource::new(source, fault_switch.clone())),
            None => source,
        };
        let source_name = source.describe();
        eprintln!("tiltcam: {source_name}; reference keyframe: {} platform features", reference.len());
        let policy = pipeline.rt_policy;
        let locked = match lock_memory {
            true => crate::rt::memory::lock_memory(policy)?,
            false => false,
        };
        let wanted = PartsWanted {
            simulator: matches!(plc, PlcLink::Simulator(_)),
            writer: plc.client().map(|c| c.connect_timeout.max(c.request_timeout)),
            reporter: report.is_some(),
            server: server.is_some(),
            control: control.is_some(),
            web: web.as_ref().is_some_and(|w| w.listen.is_some()),
            cross_check: cross_check.is_some(),
            opcua: opcua.as_ref().is_some_and(|o| o.endpoint.is_some()),
            faults: faults.as_ref().map(|f| f.duration),
        };
        let rows = table::table(&pipeline.threads, &wanted);
        let tracking = pipeline.vision.tracking.enabled;
        let frame_period_ns = (1e9 / fps) as u64;

        let (tap_tx, tap) = crossbeam::channel::bounded::<Measurement>(1024);
        let web_reference = reference.clone();
        let mut stages = StageStarter::prepare(&pipeline, source, reference, Some(tap_tx))?;
        let shared = stages.shared().clone();
        let writer_shared = WriterShared::new();
        if report.is_some() {
            if let Some(r) = shared.intervals.take_e2e_recorder() {
                writer_shared.set_e2e_interval(r);
            }
        }
        let (writer_stop, supervisor_stop) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(false)));
        let writer_grant: WriterGrant = Arc::new(Mutex::new(None));
        let (ask_tx, ask_rx) = crossbeam::channel::bounded(4);
        let (mut sim, mut writer, mut live_report, mut server_mode) = (None, None, None, None);
        let (mut desk, mut control_socket, mut supervisor, mut campaign) = (None, None, None, None);
        // Set once every thread's grant is known; the supervisor reads it (status bit 3, alarm 60).
        let best_effort = Arc::new(AtomicBool::new(false));
        let (mut web_server, mut checker, mut opcua_server) = (None, None, None);
        let mut cross_check = cross_check;
        let (opcua_tx, opcua_rx) = crate::supervisor::control::request_channel();
        let (drill_tx, drill_rx) = crate::supervisor::control::request_channel();
        for row in &rows {
            match row.part {
                Part::PlcSimulator => {
                    let s = PlcSimulator::start("127.0.0.1:0")
                        .map_err(ApplianceError::part("the built-in PLC simulator on loopback"))?;
                    if let PlcLink::Simulator(c) = &mut plc {
                        c.addr = s.local_addr();
                    }
                    sim = Some(s);
                }
                Part::Stage(_) => stages.spawn(row)?,
                Part::PlcWriter => {
                    let c = plc.client().expect("a writer row only with a PLC link").clone();
                    let (ts, g) = (row.thread.clone(), writer_grant.clone());
                    let setup = move || {
                        *g.lock().unwrap_or_else(|e| e.into_inner()) =
                            Some(crate::rt::thread::apply_current("plc_writer", &ts, policy));
                    };
                    let latest = shared.handoffs.latest.clone();
                    let w = PlcWriter::spawn_with(c, latest, writer_shared.clone(), writer_stop.clone(), setup)
                        .map_err(ApplianceError::part("the PLC writer"))?;
                    writer = Some(w);
                }
                Part::Reporter => {
                    let plan = report.as_ref().expect("a reporter row only with --report");
                    let e2e = if plc.client().is_some() { shared.intervals.take_e2e_collector() } else { None };
                    let grants = stages.grants();
                    let best_effort = grants.iter().any(|(_, g)| g.degraded) || (lock_memory && !locked);
                    let rt_grants: BTreeMap<String, String> = grants.into_iter().map(|(n, g)| (n, g.detail)).collect();
                    let (sh, source) = (shared.clone(), source_name.clone());
                    let collectors = shared.intervals.take_stage_collectors(&stages_at_work(tracking));
                    let snapshot = move || Snapshot {
                        source: source.clone(),
                        frames: sh.accounting.snapshot(),
                        best_effort,
                        rt_grants: rt_grants.clone(),
                    };
                    live_report = Some(super::report::start_live_report(plan, collectors, e2e, snapshot)?);
                }
                Part::Server => {
                    let mut serve = ServeConfig::new(server.clone().expect("a server row only in server mode"));
                    if let Some(c) = plc.client() {
                        serve.map = c.map;
                        serve.stale_after = c.stale_after;
                    }
                    let sm = ServerMode::start(serve, shared.handoffs.latest.clone(), writer_shared.clone())
                        .map_err(ApplianceError::part("server mode"))?;
                    eprintln!("tiltcam: serving the registers (Modbus TCP server mode) on {}", sm.local_addr());
                    server_mode = Some(sm);
                }
                Part::ReReference => {
                    let file = reference_file.clone();
                    desk = Some(Desk::new(stages.references().clone(), writer_shared.clone(), file, ask_rx.clone()));
                }
                Part::Control => {
                    let path = control.as_ref().expect("a control row only with a socket path");
                    match ControlSocket::bind(path) {
                        Ok(c) => {
                            eprintln!(
                                "tiltcam: control socket {} (tiltcam ctl --socket {} re-reference | force-keyframe | status)",
                                path.display(),
                                path.display()
                            );
                            control_socket = Some(c);
                        }
                        Err(e) => {
                            eprintln!("tiltcam: warning: no control socket: {}", crate::rt::error_chain::chain(&e))
                        }
                    }
                }
                Part::CrossCheck => {
                    let spec = cross_check.take().expect("a cross-check row only with [classifier] model");
                    let dir = spec.model_dir.display().to_string();
                    let cores = super::web::rt_cores(&pipeline.threads);
                    let c = super::cross_check::CrossCheck::start(spec, &pipeline.camera, &shared, cores)?;
                    eprintln!("tiltcam: classifier cross-check from {dir} (alarm 32 when it disagrees)");
                    checker = Some(c);
                }
                Part::Supervisor => {
                    let mut watched = [false; STAGE_COUNT];
                    for s in stages_at_work(tracking) {
                        watched[s] = true;
                    }
                    let dispatch = Dispatcher {
                        writer: writer_shared.clone(),
                        alarms: shared.alarms.clone(),
                        pipeline: shared.clone(),
                        control: control_socket.as_ref().map(ControlSocket::requests),
                        opcua: wanted.opcua.then(|| opcua_rx.clone()),
                        drill: faults.is_some().then(|| drill_rx.clone()),
                        rereference: ask_tx.clone(),
                    };
                    // Best-effort if any thread started so far, or the memory lock, was refused
                    // (the writer applies its settings on its own thread: give it a moment).
                    let give_up = monotonic_ns() + 200_000_000;
                    while writer.is_some()
                        && writer_grant.lock().unwrap_or_else(|e| e.into_inner()).is_none()
                        && monotonic_ns() < give_up
                    {
                        std::thread::sleep(Duration::from_millis(1));
                    }
                    let writer_degraded = writer_grant
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .as_ref()
                        .is_some_and(|g| g.as_ref().map_or(true, |g| g.degraded));
                    let degraded =
                        stages.grants().iter().any(|(_, g)| g.degraded) || (lock_memory && !locked) || writer_degraded;
                    let sup = Supervisor {
                        frame_period_ns,
                        best_effort: best_effort.clone(),
                        limits: alarms,
                        plc_client: plc.client().is_some(),
                        health: shared.health.clone(),
                        accounting: shared.accounting.clone(),
                        latched: shared.alarms.clone(),
                        writer: writer_shared.clone(),
                        watched,
                        dispatch: Some(dispatch),
                        cross_check: checker.as_ref().map(|c: &super::cross_check::CrossCheck| c.counters().clone()),
                        rt_watch: SchedWatch::new(stages.grants().iter().map(|(n, g)| (n.as_str(), g))),
                    };
                    let stop = supervisor_stop.clone();
                    let t = spawn_stage(row.name, &row.thread, policy, move || sup.run(&stop))?;
                    best_effort.store(degraded || t.grant().degraded, Ordering::Release);
                    supervisor = Some(t);
                }
                Part::Web => {
                    let cfg = web.as_ref().expect("a web row only with [web] listen");
                    let plc_registers = match (plc.client(), &server_mode) {
                        (Some(c), _) => Some((c.addr, c.map)),
                        (None, Some(sm)) => Some((sm.local_addr(), Default::default())),
                        (None, None) => None,
                    };
                    let wiring = super::web::WebWiring {
                        writer: &writer_shared,
                        has_plc: plc.client().is_some(),
                        has_opcua: opcua.is_some(),
                        camera: &pipeline.camera,
                        reference: &web_reference,
                        plc_registers,
                        control: control_socket.as_ref().and(control.clone()),
                    };
                    let view = super::web::view(&shared, wiring);
                    let w = crate::web::WebServer::start(cfg, view, super::web::rt_cores(&pipeline.threads))
                        .map_err(ApplianceError::Web)?;
                    eprintln!("tiltcam: web page and /metrics on http://{}/", w.local_addr());
                    web_server = Some(w);
                }
                Part::Opcua => {
                    let cfg = opcua.as_ref().expect("an opcua row only with [opcua] endpoint");
                    let rt_cores = super::web::rt_cores(&pipeline.threads);
                    let inputs = super::opcua::inputs(&shared, &writer_shared, opcua_tx.clone(), rt_cores);
                    let o = crate::opcua::OpcuaServer::start(cfg, inputs).map_err(ApplianceError::Opcua)?;
                    eprintln!("tiltcam: OPC UA server on {}", o.url());
                    opcua_server = Some(o);
                }
                Part::Faults => {
                    // The observer reads what the PLC sees; the campaign takes the simulator.
                    let registers = match (plc.client(), &server_mode) {
                        (Some(c), _) => (c.addr, c.map),
                        (None, Some(sm)) => (sm.local_addr(), Default::default()),
                        (None, None) => unreachable!("checked before anything started"),
                    };
                    campaign = Some(super::fault_drill::start(super::fault_drill::DrillStart {
                        plan: faults.clone().expect("a faults row only with --inject-faults"),
                        registers,
                        seconds,
                        frame_period_ns,
                        switch: fault_switch.clone(),
                        shared: shared.clone(),
                        sim: sim.take(),
                        requests: drill_tx.clone(),
                        realtime: SchedWatch::new(stages.grants().iter().map(|(n, g)| (n.as_str(), g))),
                        wrong_reference: wrong_reference.clone(),
                    })?);
                }
            }
        }
        Ok(Appliance {
            source_name,
            seconds,
            tracking,
            lock_memory,
            locked,
            plc,
            running: stages.running()?,
            tap,
            tally: Tally::default(),
            writer_shared,
            writer,
            writer_stop,
            writer_grant,
            sim,
            live_report,
            server: server_mode,
            desk: desk.ok_or_else(|| ApplianceError::MissingRow("re-reference"))?,
            control: control_socket,
            supervisor: supervisor.ok_or_else(|| ApplianceError::MissingRow("supervisor"))?,
            supervisor_stop,
            faults: campaign,
            web: web_server,
            cross_check: checker,
            opcua: opcua_server,
            rows,
            t_start: monotonic_ns(),
        })
    }

    /// The PLC writer's shared state (the live view reads what the PLC acknowledged).
    pub fn writer(&self) -> &Arc<WriterShared> {
        &self.writer_shared
    }

    /// Is there a PLC link (a writer) at all?
    pub fn has_plc(&self) -> bool {
        self.plc.client().is_some()
    }

    /// Run until `seconds` pass, the source ends or `interrupted` is set:
    /// take up re-references, and sum up every measurement as it comes
    /// (`on_measurement` sees each too).
    pub fn run(&mut self, interrupted: &AtomicBool, mut on_measurement: impl FnMut(&Measurement)) {
        let deadline = self.seconds.map(|s| self.t_start + (s * 1e9) as u64);
        loop {
            let now = monotonic_ns();
            if interrupted.load(Ordering::SeqCst) || deadline.is_some_and(|d| now >= d) || self.running.capture_done() {
                break;
            }
            self.desk.poll();
            let Ok(m) = self.tap.recv_timeout(Duration::from_millis(50)) else { continue };
            if let Some((c, _)) = &mut self.faults {
                c.note_measurement(&m);
            }
            self.tally.note(&m);
            on_measurement(&m);
        }
        if self.running.health().failed_stage().is_some() {
            self.let_the_plc_see_the_failure();
        }
    }

    /// A stage failed: before anything stops, let a block with alarm 23
    /// reach the PLC (the supervisor raises it within a tick, the writer's
    /// next write carries it), within `FAILURE_SHOWN_WITHIN` at most.
    fn let_the_plc_see_the_failure(&self) {
        let give_up = monotonic_ns() + FAILURE_SHOWN_WITHIN.as_nanos() as u64;
        let wait = |done: &dyn Fn() -> bool| {
            while !done() && monotonic_ns() < give_up {
                std::thread::sleep(Duration::from_millis(1));
            }
        };
        let w = &self.writer_shared;
        wait(&|| w.alarm() == crate::messages::AlarmCode::StageFailed);
        let written = w.counters().written;
        match self.writer.is_some() {
            true => wait(&|| w.counters().written > written),
            // Server mode: the PLC polls.
            false => wait(&|| false),
        }
        // Whoever reads the registers (a polling PLC, the drill's observer) a few polls more.
        std::thread::sleep(Duration::from_millis(10));
    }

    /// End every part, in order, each within its time; the run's report.
    /// The campaign ends first (clearing any fault in force), then the
    /// supervisor (the end of the run is not a camera fault), the stages
    /// (they drain what is in flight), server mode, the re-reference desk,
    /// the writer (after the last measurement is on the wire), the
    /// simulator (after the summary read what it holds), the reporter (it
    /// writes the final report from the summary) and the control socket.
    pub fn finish(self) -> Result<ApplianceReport> {
        let Appliance {
            rows,
            source_name,
            tracking,
            lock_memory,
            locked,
            plc,
            running,
            tap,
            mut tally,
            writer,
            writer_stop,
            writer_grant,
            mut sim,
            live_report,
            server,
            desk,
            control,
            supervisor,
            supervisor_stop,
            faults,
            web,
            cross_check,
            opcua,
            t_start,
            ..
        } = self;
        let row = |part: Part| rows.iter().find(|r| r.part == part).cloned().expect("every running part has its row");
        let mut end = Shutdown::default();
        let mut tail: Vec<Measurement> = Vec::new();
        let mut fault_report = None;
        if let Some(w) = web {
            end.within(&row(Part::Web), move || w.stop());
        }
        let cross_check = cross_check.and_then(|c| end.within(&row(Part::CrossCheck), move || c.stop()));
        let opcua_report = opcua.and_then(|o| {
            let url = o.url().to_string();
            end.within(&row(Part::Opcua), move || o.stop()).map(|st| super::opcua::OpcuaReport::new(url, &st))
        });
        if let Some((mut campaign, observer)) = faults {
            tail.extend(tap.try_iter());
            tail.iter().for_each(|m| campaign.note_measurement(m));
            let ended = end.within(&row(Part::Faults), move || {
                let seen = observer.finish();
                campaign.finish(&seen)
            });
            if let Some(e) = ended {
                sim = e.sim;
                fault_report = Some(e.report);
            }
        }
        supervisor_stop.store(true, Ordering::SeqCst);
        let grant = supervisor.grant().detail.clone();
        let supervisor_stats = match end.within(&row(Part::Supervisor), move || supervisor.join()) {
            Some(Ok(st)) => SupervisorStats { rt_grant: grant, ..st },
            Some(Err(e)) => {
                end.failed(e.to_string());
                SupervisorStats::default()
            }
            None => SupervisorStats::default(),
        };
        let health = running.health();
        let (partial, failures) = running.join_partly();
        // The drill's own stage_error ends the run as a real failure would, but it is no failure of the run.
        let drill_failure = super::fault_drill::injected_failure(fault_report.as_ref(), &health, &failures);
        let pipeline = match failures.is_empty() || drill_failure.is_some() {
            true => Ok(partial),
            false => Err(super::error::PipelineError::Failed { failures }),
        };
        let elapsed_s = (monotonic_ns() - t_start) as f64 / 1e9;
        let served = server.and_then(|sm| end.within(&row(Part::Server), move || sm.stop()));
        // Measurements still in the tap after the pipeline drained.
        for m in tail.into_iter().chain(tap.try_iter()) {
            tally.note(&m);
        }
        let rereferences = end.within(&row(Part::ReReference), move || desk.finish()).unwrap_or_default();
        // Let the writer put the last measurement on the wire, then stop it.
        std::thread::sleep(Duration::from_millis(50));
        writer_stop.store(true, Ordering::SeqCst);
        let writer_stats: Option<WriterStats> = match writer {
            Some(h) => match end.within(&row(Part::PlcWriter), move || h.join()) {
                Some(Ok(w)) => Some(w),
                Some(Err(_)) => {
                    end.failed("the PLC writer thread panicked".into());
                    None
                }
                None => None,
            },
            None => None,
        };
        let summary = (|| -> Result<Summary> {
            let report = pipeline?;
            let mut grants: BTreeMap<String, String> =
                report.grants.iter().map(|(n, g)| (n.clone(), g.detail.clone())).collect();
            let mut best_effort = report.best_effort || (lock_memory && !locked);
            if let Some(g) = writer_grant.lock().unwrap_or_else(|e| e.into_inner()).take() {
                let g = g?;
                best_effort |= g.degraded;
                grants.insert("plc_writer".into(), g.detail);
            }
            if lock_memory {
                let memory = if locked { "mlockall granted" } else { "mlockall refused: running best-effort" };
                grants.insert("memory".into(), memory.into());
            }
            let order = plc.client().map(|c| c.map.word_order).unwrap_or_default();
            let received = sim.as_ref().map(|sim| plc::received_block(sim, order)).transpose()?;
            let plc_summary = match (plc.client(), &writer_stats) {
                (Some(c), Some(w)) => Some(plc::summary(plc.mode(), c, w, received)),
                _ => None,
            };
            Ok(Summary::build(SummaryInputs {
                source: source_name,
                seconds: elapsed_s,
                frames: report.frames,
                stages: &report.stages,
                source_skipped: report.source_events.source_skipped,
                tally,
                e2e_us: writer_stats.as_ref().map(|w| &w.e2e_us),
                best_effort,
                rt_grants: grants,
                tracking,
                plc: plc_summary,
                rereferences,
            }))
        })();
        if let Some(sim) = sim {
            end.within(&row(Part::PlcSimulator), move || sim.stop());
        }
        // The final latency report needs the summary; without one the report thread is left to the process's end.
        let written = match (&summary, live_report) {
            (Ok(s), Some(live)) => {
                let (snap, histograms) = (s.snapshot(), s.histograms.clone());
                end.within(&row(Part::Reporter), move || super::report::finish_live_report(live, &snap, &histograms))
            }
            _ => None,
        };
        if let Some(c) = control {
            end.within(&row(Part::Control), move || c.stop());
        }
        let summary = summary?;
        end.finish()?;
        if let Some(w) = written {
            w?;
        }
        if let (Some(f), Some(at)) = (fault_report.as_mut(), health.failed_at_ns().filter(|_| drill_failure.is_some()))
        {
            f.note_run_ended((monotonic_ns().saturating_sub(at)) as f64 / 1e6);
        }
        Ok(ApplianceReport {
            summary,
            stage_failure: drill_failure,
            supervisor: supervisor_stats,
            served_blocks: served.map(|s| s.blocks),
            faults: fault_report,
            cross_check,
            opcua: opcua_report,
        })
    }
}
