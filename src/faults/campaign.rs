//! The fault campaign: a thread that injects the plan's faults in turn into
//! the running appliance (report.rs holds each one against what the
//! registers showed and what the pipeline measured).

use super::observer::Seen;
use super::report::{alarm_codes_seen, judge, status_bits_seen, Measured, Window};
pub use super::report::{CampaignReport, FaultRecord};
use super::{FaultKind, FaultPlan, FaultSwitch};
use crate::messages::Measurement;
use crate::messages::StageId;
use crate::plc::server::PlcSimulator;
use crate::rt::clock::monotonic_ns;
use crate::rt::thread::set_thread_sched;
use crate::stages::Shared;
use crate::supervisor::control::{ask, ControlRequest, Pending};
use crossbeam::channel::Sender;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// What the campaign works on.
pub struct CampaignSetup {
    pub plan: FaultPlan,
    pub switch: Arc<FaultSwitch>,
    pub shared: Arc<Shared>,
    /// The built-in PLC simulator, taken away and brought back for `plc_away`
    /// (None: a real PLC, which the campaign cannot unplug; that fault is skipped).
    pub sim: Option<PlcSimulator>,
    pub frame_period_ns: u64,
    /// When the run will end (monotonic ns), if it is bounded: no fault starts
    /// that could not run its course and recover before then.
    pub run_ends_ns: Option<u64>,
    /// To the supervisor's dispatcher: the drill asks for re-references and
    /// acknowledges alarms as an operator would (`tiltcam ctl`'s requests).
    pub requests: crossbeam::channel::Sender<crate::supervisor::control::Pending>,
    /// The threads granted SCHED_FIFO (`rt_lost` takes one's away).
    pub realtime: crate::rt::thread::SchedWatch,
    /// The synthetic cell's platform hold (None: a camera or a recording),
    /// the cross-check's pace (None: no `[classifier] model`), and whether
    /// `[reference] file` is set: what `wrong_reference` needs.
    pub hold: Option<Arc<crate::source::synthetic::TiltHold>>,
    pub cross_check: Option<super::wrong_reference::CrossCheckPace>,
    pub reference_file: bool,
}

/// The running campaign.
pub struct Campaign {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<(Vec<Window>, Option<PlcSimulator>, Vec<u64>)>,
    plan: FaultPlan,
    frame_period_ns: u64,
    t0_ns: u64,
    /// Every measurement the pipeline published, for the report.
    measured: Vec<Measured>,
}

/// The campaign's result: the report, and the simulator back for the run's summary.
pub struct CampaignEnd {
    pub report: CampaignReport,
    pub sim: Option<PlcSimulator>,
}

impl Campaign {
    pub fn start(setup: CampaignSetup) -> std::io::Result<Campaign> {
        let stop = Arc::new(AtomicBool::new(false));
        let (plan, period) = (setup.plan.clone(), setup.frame_period_ns);
        let setup_seconds = setup.run_ends_ns.map(|end| end.saturating_sub(monotonic_ns()) as f64 / 1e9);
        let st = stop.clone();
        let t0_ns = monotonic_ns();
        let thread =
            std::thread::Builder::new().name("fault-injector".into()).spawn(move || inject(setup, st, t0_ns))?;
        let room = super::observer::record_room(setup_seconds, period, 1.0);
        Ok(Campaign { stop, thread, plan, frame_period_ns: period, t0_ns, measured: Vec::with_capacity(room) })
    }

    /// Every measurement the pipeline published (the appliance's tap).
    pub fn note_measurement(&mut self, m: &Measurement) {
        self.measured.push(Measured {
            seq: m.seq as u32,
            t_capture_ns: m.t_capture_ns,
            valid: m.is_valid(),
            spoilt: m.truth.expect_invalid == 1,
        });
    }

    /// Stop (clearing any fault in force) and hold every fault against `seen`.
    pub fn finish(self, seen: &[Seen]) -> CampaignEnd {
        self.stop.store(true, Ordering::SeqCst);
        let (windows, sim, rss) = self.thread.join().unwrap_or_else(|_| (Vec::new(), None, Vec::new()));
        let faults: Vec<FaultRecord> =
            windows.iter().map(|w| judge(w, seen, &self.measured, self.frame_period_ns, self.t0_ns)).collect();
        let worst = |f: &dyn Fn(&FaultRecord) -> Option<f64>| {
            faults.iter().filter_map(f).fold(None, |a: Option<f64>, x| Some(a.map_or(x, |a| a.max(x))))
        };
        let two_periods_ms = (2 * self.frame_period_ns) as f64 / 1e6;
        let report = CampaignReport {
            plan: self.plan,
            frame_period_ms: self.frame_period_ns as f64 / 1e6,
            passed: faults.iter().filter(|r| r.ok).count(),
            injected: faults.iter().filter(|r| r.skipped.is_none()).count(),
            // Of the faults whose target is two frame periods (wrong_reference has the cross-check's pace).
            worst_visible_periods: worst(&|r| {
                r.visible_after_periods.filter(|_| r.visible_within_ms <= two_periods_ms)
            }),
            worst_recovery_ms: worst(&|r| r.recovered_after_ms),
            worst_writes_resumed_ms: worst(&|r| r.writes_resumed_after_ms),
            rss_kb_first: rss.first().copied().unwrap_or(0),
            rss_kb_last: rss.last().copied().unwrap_or(0),
            rss_kb_max: rss.iter().copied().max().unwrap_or(0),
            rss_kb: rss,
            register_blocks_seen: seen.len(),
            alarm_codes_seen: alarm_codes_seen(seen),
            status_bits_seen: status_bits_seen(seen),
            faults,
        };
        CampaignEnd { report, sim }
    }
}

/// Resident set size of this process, kB (/proc/self/statm; 0 if unreadable).
pub fn rss_kb() -> u64 {
    let page_kb = 4; // x86_64 and aarch64 Debian kernels: 4 KiB pages
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|v| v.parse::<u64>().ok()))
        .map_or(0, |p| p * page_kb)
}

/// Sleep until `t_ns` or until asked to stop; false when stopped.
pub(super) fn sleep_until(t_ns: u64, stop: &AtomicBool) -> bool {
    loop {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let now = monotonic_ns();
        if now >= t_ns {
            return true;
        }
        std::thread::sleep(Duration::from_nanos((t_ns - now).min(5_000_000)));
    }
}

/// The injector thread.
fn inject(mut s: CampaignSetup, stop: Arc<AtomicBool>, t0_ns: u64) -> (Vec<Window>, Option<PlcSimulator>, Vec<u64>) {
    let mut windows = Vec::new();
    let mut rss = Vec::new();
    let plan = s.plan.clone();
    for i in 0..plan.count.unwrap_or(usize::MAX) {
        let fault = plan.faults[i % plan.faults.len()];
        let start = t0_ns + (plan.first_after + plan.every * i as u32).as_nanos() as u64;
        let course = match (fault, s.cross_check) {
            (FaultKind::WrongReference, Some(pace)) => pace.course(plan.duration),
            _ => plan.duration.max(plan.plc_away),
        };
        let needs = course.as_nanos() as u64 + 1_000_000_000;
        if s.run_ends_ns.is_some_and(|end| start + needs > end) || !sleep_until(start, &stop) {
            break;
        }
        rss.push(rss_kb());
        let injected_ns = monotonic_ns();
        let mut w = Window {
            fault,
            injected_ns,
            onset_ns: injected_ns,
            cleared_ns: 0,
            plc_back_ns: 0,
            plc_written_ns: 0,
            visible_within_ns: 2 * s.frame_period_ns,
            skipped: None,
            problem: None,
        };
        tracing::warn!("fault injection: {} for {:.1} s", fault.name(), plan.duration.as_secs_f64());
        let end = injected_ns + plan.duration.as_nanos() as u64;
        match fault {
            k if k.is_camera() => {
                s.switch.set_camera(Some(k));
                sleep_until(end, &stop);
                w.onset_ns = s.switch.onset_ns().unwrap_or(injected_ns);
                s.switch.set_camera(None);
            }
            FaultKind::StageStall => {
                let stage = plan.stage;
                s.shared.health.stall_until_ns[stage].store(end, Ordering::Relaxed);
                // The stage stops at the top of its loop, within one input wait:
                // its last heartbeat is when it stopped making progress (the onset).
                sleep_until(injected_ns + 2 * crate::stages::IDLE_WAIT.as_nanos() as u64, &stop);
                w.onset_ns = s.shared.health.heartbeat_ns[stage].load(Ordering::Relaxed).max(injected_ns);
                sleep_until(end, &stop);
                s.shared.health.stall_until_ns[stage].store(0, Ordering::Relaxed);
            }
            FaultKind::SlowStage => {
                let h = &s.shared.health;
                h.slow_by_ns.store(3 * s.frame_period_ns, Ordering::Relaxed);
                h.slow_until_ns[StageId::Undistort].store(end, Ordering::Relaxed);
                sleep_until(end, &stop);
                h.slow_until_ns[StageId::Undistort].store(0, Ordering::Relaxed);
            }
            FaultKind::StageError => {
                // The stage fails at its next turn; the appliance ends the run.
                let h = &s.shared.health;
                h.inject_error[plan.stage].store(true, Ordering::Release);
                while h.failed_at_ns().is_none() && monotonic_ns() < end && !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(1));
                }
                match h.failed_at_ns() {
                    Some(at) => {
                        w.onset_ns = at;
                        w.cleared_ns = at;
                    }
                    None => w.problem = Some(format!("the {} stage did not fail at its next turn", plan.stage.name())),
                }
                // Nothing runs after a failed stage: the run ends.
                windows.push(w);
                break;
            }
            FaultKind::RereferenceBlind => {
                s.switch.set_camera(Some(FaultKind::BlackFrames));
                // The desk averages the newest frames: let them all be black.
                sleep_until(injected_ns + BLIND_FRAMES * s.frame_period_ns, &stop);
                let answer = ask(&s.requests, ControlRequest::ReReference { reload: false });
                // The desk latches alarm 43 before it answers: the refusal is the onset.
                w.onset_ns = monotonic_ns();
                if let Ok(said) = answer {
                    w.problem = Some(format!("a re-reference on black frames was accepted: {said}"));
                }
                sleep_until(end, &stop);
                s.switch.set_camera(None);
                acknowledge(&s.requests, &mut w);
            }
            FaultKind::RtLost => rt_lost(&s, plan.stage, end, &stop, &mut w),
            FaultKind::CpuHog => {
                // Small stacks: under mlockall every stack page is resident, and
                // the C library keeps a joined thread's stack for reuse.
                let hog = || std::thread::Builder::new().name("cpu-hog".into()).stack_size(HOG_STACK);
                let hogs: Vec<_> = (0..available_cores()).filter_map(|_| hog().spawn(move || spin_until(end)).ok()).collect();
                sleep_until(end, &stop);
                for h in hogs {
                    let _ = h.join();
                }
            }
            FaultKind::PlcAway => match s.sim.take() {
                Some(sim) => {
                    let addr = sim.local_addr();
                    sim.stop();
                    let back = injected_ns + plan.plc_away.as_nanos() as u64;
                    sleep_until(back, &stop);
                    let (restarted, back_ns) = restart_simulator(addr);
                    w.plc_back_ns = back_ns;
                    if let Some(sim) = &restarted {
                        // When the writer's first block reaches the PLC again.
                        let give_up = back_ns + 5_000_000_000;
                        while sim.writes_received() == 0 && monotonic_ns() < give_up && !stop.load(Ordering::Relaxed) {
                            std::thread::sleep(Duration::from_millis(1));
                        }
                        if sim.writes_received() > 0 {
                            w.plc_written_ns = sim.last_write_ns().unwrap_or(0);
                        }
                    } else {
                        w.skipped = Some(format!("the simulator could not listen on {addr} again"));
                    }
                    s.sim = restarted;
                }
                None => w.skipped = Some("plc_away needs the built-in PLC simulator (plc.mode = \"simulator\"); a real PLC has to be unplugged by hand".into()),
            },
            FaultKind::WrongReference => {
                let parts = super::wrong_reference::WrongReferenceParts {
                    hold: s.hold.as_ref(),
                    pace: s.cross_check,
                    reference_file: s.reference_file,
                    requests: &s.requests,
                    latched: &s.shared.alarms,
                };
                match super::wrong_reference::missing(&parts, plan.every, plan.duration) {
                    Some(why) => w.skipped = Some(why),
                    None => super::wrong_reference::inject(&parts, &mut w, plan.duration, &stop),
                }
                w.visible_within_ns = s.cross_check.map_or(0, |p| p.visible_within().as_nanos() as u64);
            }
            _ => unreachable!("every fault kind is handled"),
        }
        // A stall the stage ends itself at its deadline: over then, not when
        // this thread, which may wake late, got round to clearing it (sooner
        // if the run stopped first). A slow stage's last slow frame runs past
        // its deadline, and the other faults end when cleared here.
        w.cleared_ns = match fault {
            FaultKind::StageStall => end.min(monotonic_ns()),
            FaultKind::WrongReference if w.cleared_ns != 0 => w.cleared_ns,
            _ => monotonic_ns(),
        };
        if stop.load(Ordering::Relaxed) && w.skipped.is_none() {
            w.skipped = Some("the run ended during this fault".into());
        }
        windows.push(w);
    }
    // Never leave a fault behind.
    s.switch.set_camera(None);
    if let Some(hold) = &s.hold {
        hold.release();
    }
    s.shared.health.stall_until_ns[plan.stage].store(0, Ordering::Relaxed);
    s.shared.health.slow_until_ns[StageId::Undistort].store(0, Ordering::Relaxed);
    rss.push(rss_kb());
    (windows, s.sim, rss)
}

/// Frame periods of black before the blind re-reference is asked for.
const BLIND_FRAMES: u64 = 5;

/// The operator acknowledges alarms (PLC command 2, `tiltcam ctl ack-alarms`).
fn acknowledge(requests: &Sender<Pending>, w: &mut Window) {
    if let Err(e) = ask(requests, ControlRequest::AckAlarms) {
        w.problem.get_or_insert(format!("acknowledging alarms was refused: {e}"));
    }
}

/// `rt_lost`: the stage's thread runs SCHED_OTHER until `end`, then gets
/// its SCHED_FIFO back, and the operator acknowledges alarm 60.
fn rt_lost(s: &CampaignSetup, stage: StageId, end: u64, stop: &AtomicBool, w: &mut Window) {
    let Some(t) = s.realtime.threads().iter().find(|t| t.name == stage.name()) else {
        w.skipped = Some(format!("the {} stage was not granted SCHED_FIFO: no real-time to lose", stage.name()));
        return;
    };
    if let Err(e) = set_thread_sched(t.tid, libc::SCHED_OTHER, 0) {
        w.skipped =
            Some(format!("the {} stage (tid {}) could not be lowered to SCHED_OTHER: {e}", stage.name(), t.tid));
        return;
    }
    sleep_until(end, stop);
    if let Err(e) = set_thread_sched(t.tid, libc::SCHED_FIFO, t.priority) {
        w.problem = Some(format!("the {} stage did not get SCHED_FIFO {} back: {e}", stage.name(), t.priority));
    }
    acknowledge(&s.requests, w);
}

/// A CPU hog's stack: it only spins.
const HOG_STACK: usize = 64 * 1024;

fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

/// A CPU hog: ordinary (non-real-time) threads busy until `end_ns`.
fn spin_until(end_ns: u64) {
    let mut x = 0u64;
    while monotonic_ns() < end_ns {
        for _ in 0..10_000 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
    }
}

/// The PLC comes back on the same port (retrying while the old socket lingers).
fn restart_simulator(addr: std::net::SocketAddr) -> (Option<PlcSimulator>, u64) {
    for _ in 0..100 {
        if let Ok(sim) = PlcSimulator::start(addr) {
            return (Some(sim), monotonic_ns());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    (None, monotonic_ns())
}
