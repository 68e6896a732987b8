//! `tiltcam crash-drill`: `tiltcam run` killed with SIGKILL at random
//! moments — during its start, in steady state, during a re-reference
//! (asked over the control socket), during its shutdown (after SIGTERM) —
//! and started again each time as the shipped unit starts it ([`mod@unit`]).
//! After every kill the files the appliance writes must parse; every
//! restart must measure validly within `valid_within`; no run may find the
//! shared memory of an earlier one still in /dev/shm, nor the iceoryx2 root
//! holding more than one run's files.

mod checks;
mod commission;
pub mod unit;

use crate::supervisor::control::{self, ControlRequest};
use anyhow::{Context, Result};
use checks::FileCheck;
use rand::{Rng, SeedableRng};
use std::collections::BTreeSet;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, ExitCode};
use std::time::{Duration, Instant};
use unit::UnitMirror;

pub struct DrillOptions {
    /// Kills (the phases in turn), then one run stopped cleanly.
    pub kills: usize,
    /// The staging root the unit's paths move under (default: a fresh folder in /tmp).
    pub root: Option<PathBuf>,
    pub seed: u64,
    /// Also write the figures as JSON here.
    pub json: Option<PathBuf>,
    /// A restart must measure validly within this.
    pub valid_within: Duration,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Start,
    Steady,
    ReReference,
    Shutdown,
    /// The last run: SIGTERM, and it must end by itself.
    CleanStop,
}

/// A re-reference is killed within this of being asked (it waits for a keyframe
/// measured validly and writes the reference: some kills come after its answer).
const REREFERENCE_WINDOW_MS: u64 = 2500;

const PHASES: [Phase; 4] = [Phase::Start, Phase::Steady, Phase::ReReference, Phase::Shutdown];

/// One start of `tiltcam run` and how it ended.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Cycle {
    pub n: usize,
    pub phase: Phase,
    /// READY=1 on the notify socket, after the start.
    pub ready_ms: Option<u64>,
    /// The first valid measurement the control socket reported, after the start.
    pub valid_ms: Option<u64>,
    /// SIGKILL, after the start (None: it ended by itself first).
    pub killed_ms: Option<u64>,
    /// Re-reference phase: the answer, if it came before the kill.
    pub rereference: Option<String>,
    /// Shutdown phases: it had ended by itself (after SIGTERM) before the kill; its exit code.
    pub exit_code: Option<i32>,
    /// Start phase after an earlier kill: that kill's restart measured, then
    /// stopped with SIGTERM (its exit code) before the start that is killed.
    pub stopped_before_start_kill: Option<i32>,
    /// Shared-memory files this run mapped.
    pub shm_files: usize,
    /// Files of earlier runs still in /dev/shm once this run measured.
    pub earlier_shm_left: usize,
    /// Files in the iceoryx2 root once this run measured.
    pub ipc_root_files: usize,
    /// The written files after this run ended.
    pub files: FileCheck,
}

impl Cycle {
    /// This cycle's first run is the restart after a kill, watched until it
    /// measures: every cycle but the very first start.
    fn restart_measured(&self) -> bool {
        self.phase != Phase::Start || self.n > 1
    }
}

#[derive(Debug, serde::Serialize)]
pub struct DrillReport {
    pub root: PathBuf,
    pub seed: u64,
    pub valid_within_ms: u64,
    pub not_mirrored: Vec<String>,
    pub cycles: Vec<Cycle>,
    pub failures: Vec<String>,
}

fn ms(d: Duration) -> u64 {
    d.as_millis() as u64
}

fn kill(child: &Child, signal: libc::c_int) {
    // SAFETY: kill(2) on our own child's pid, which has not been waited for.
    unsafe { libc::kill(child.id() as libc::pid_t, signal) };
}

/// A run being watched: READY=1, valid measurements, its shared memory.
struct Watch<'a> {
    child: Child,
    t0: Instant,
    notify: &'a UnixDatagram,
    socket: &'a Path,
    ready: Option<Duration>,
    valid: Option<Duration>,
    shm: BTreeSet<String>,
    exited: Option<std::process::ExitStatus>,
}

impl Watch<'_> {
    /// Look once: notifications, the newest measurement, the mapped files.
    fn poll(&mut self) {
        let mut buf = [0u8; 256];
        while let Ok(n) = self.notify.recv(&mut buf) {
            if self.ready.is_none() && buf[..n].split(|&b| b == b'\n').any(|l| l == b"READY=1") {
                self.ready = Some(self.t0.elapsed());
            }
        }
        if self.exited.is_none() {
            self.exited = self.child.try_wait().ok().flatten();
        }
        if self.exited.is_some() {
            return;
        }
        self.shm.extend(checks::mapped_shm(self.child.id()));
        if self.valid.is_none() {
            let status = control::send(self.socket, ControlRequest::Status).unwrap_or_default();
            if status.ends_with(", valid") {
                self.valid = Some(self.t0.elapsed());
            }
        }
    }

    /// Poll until `until` after the start, or until `done` holds.
    fn poll_until(&mut self, until: Duration, done: impl Fn(&Self) -> bool) {
        while self.t0.elapsed() < until && !done(self) && self.exited.is_none() {
            self.poll();
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// SIGTERM, and the unit's TimeoutStopSec (15 s) to end by itself (then
    /// SIGKILL, as systemd would): the exit code, None if it had to be killed.
    fn stop_cleanly(&mut self) -> Option<i32> {
        self.poll();
        if self.exited.is_none() {
            kill(&self.child, libc::SIGTERM);
            let at = self.t0.elapsed() + Duration::from_secs(15);
            self.poll_until(at, |_| false);
            if self.sigkill().is_some() {
                return None;
            }
        }
        self.exited.and_then(|s| s.code())
    }

    fn sigkill(&mut self) -> Option<u64> {
        self.poll();
        if self.exited.is_some() {
            return None;
        }
        kill(&self.child, libc::SIGKILL);
        let at = ms(self.t0.elapsed());
        self.exited = self.child.wait().ok();
        Some(at)
    }
}

pub fn crash_drill(o: DrillOptions) -> Result<ExitCode> {
    let root = match &o.root {
        Some(r) => r.clone(),
        None => std::env::temp_dir().join(format!("tiltcam-crash-drill-{}", std::process::id())),
    };
    std::fs::create_dir_all(&root).with_context(|| format!("{}: cannot create the drill's root", root.display()))?;
    let root = root.canonicalize()?;
    let unit = UnitMirror::new(unit::SHIPPED_UNIT, &root)?;
    unit.make_directories()?;
    let cell = commission::prepare_cell(&unit)?;
    let exe = std::env::current_exe().context("finding this tiltcam binary")?;
    let notify_path = root.join("notify.sock");
    let _ = std::fs::remove_file(&notify_path);
    let notify = UnixDatagram::bind(&notify_path).with_context(|| format!("{}: cannot bind", notify_path.display()))?;
    notify.set_nonblocking(true)?;
    let journal = root.join("journal.log");
    println!(
        "crash drill: {} kills of `tiltcam {}` under {} (journal: {})",
        o.kills,
        unit.args.join(" "),
        root.display(),
        journal.display()
    );
    println!("not mirrored (need systemd or a namespace): {}", unit.not_mirrored.join(", "));

    let mut rng = rand::rngs::SmallRng::seed_from_u64(o.seed);
    let mut report = DrillReport {
        root: root.clone(),
        seed: o.seed,
        valid_within_ms: ms(o.valid_within),
        not_mirrored: unit.not_mirrored.clone(),
        cycles: Vec::new(),
        failures: Vec::new(),
    };
    let mut earlier_shm: BTreeSet<String> = BTreeSet::new();
    let mut ipc_baseline: Option<usize> = None;
    let mut typical_valid = Duration::from_millis(1500);
    let ipc_root = unit.runtime_dir.join("iceoryx2");
    for n in 0..=o.kills {
        let phase = if n == o.kills { Phase::CleanStop } else { PHASES[n % PHASES.len()] };
        // What the killed run sent after the last look is not this run's READY=1.
        let mut stale = [0u8; 256];
        while notify.recv(&mut stale).is_ok() {}
        let mut w = Watch {
            child: unit.command(&exe, &notify_path, &journal)?.spawn().context("starting tiltcam run")?,
            t0: Instant::now(),
            notify: &notify,
            socket: &cell.control_socket,
            ready: None,
            valid: None,
            shm: BTreeSet::new(),
            exited: None,
        };
        let mut cycle = Cycle {
            n: n + 1,
            phase,
            ready_ms: None,
            valid_ms: None,
            killed_ms: None,
            rereference: None,
            exit_code: None,
            stopped_before_start_kill: None,
            shm_files: 0,
            earlier_shm_left: 0,
            ipc_root_files: 0,
            files: FileCheck::default(),
        };
        let deadline = Duration::from_secs(20);
        if phase == Phase::Start {
            if n > 0 {
                // This run is the restart after the last kill: it must measure
                // too. Then a clean stop, and the start that is killed.
                w.poll_until(deadline, |w| w.valid.is_some());
                cycle.ready_ms = w.ready.map(ms);
                cycle.valid_ms = w.valid.map(ms);
                if w.valid.is_some() {
                    cycle.earlier_shm_left = checks::still_there(&earlier_shm);
                    cycle.ipc_root_files = checks::count_files(&ipc_root);
                }
                cycle.stopped_before_start_kill = Some(w.stop_cleanly().unwrap_or(-1));
                earlier_shm.append(&mut w.shm);
                w = Watch {
                    child: unit.command(&exe, &notify_path, &journal)?.spawn().context("starting tiltcam run")?,
                    t0: Instant::now(),
                    ready: None,
                    valid: None,
                    shm: BTreeSet::new(),
                    exited: None,
                    ..w
                };
            }
            let at = typical_valid.mul_f64(rng.gen_range(0.0..1.0));
            w.poll_until(at, |_| false);
            cycle.killed_ms = w.sigkill();
        } else {
            w.poll_until(deadline, |w| w.valid.is_some());
            if let Some(v) = w.valid {
                typical_valid = v;
                cycle.earlier_shm_left = checks::still_there(&earlier_shm);
                cycle.ipc_root_files = checks::count_files(&ipc_root);
            }
            match phase {
                Phase::Steady => {
                    let at = w.t0.elapsed() + Duration::from_millis(rng.gen_range(200..2000));
                    w.poll_until(at, |_| false);
                    cycle.killed_ms = w.sigkill();
                }
                Phase::ReReference => {
                    let sock = cell.control_socket.clone();
                    let ask =
                        std::thread::spawn(move || control::send(&sock, ControlRequest::ReReference { reload: false }));
                    let at = w.t0.elapsed() + Duration::from_millis(rng.gen_range(0..REREFERENCE_WINDOW_MS));
                    w.poll_until(at, |_| false);
                    cycle.killed_ms = w.sigkill();
                    let answer = ask.join().map_err(|_| anyhow::anyhow!("the re-reference thread panicked"))?;
                    cycle.rereference = Some(match answer {
                        Ok(a) => format!("ok {a}"),
                        Err(e) => format!("cut: {e}"),
                    });
                }
                Phase::Shutdown | Phase::CleanStop => {
                    if phase == Phase::Shutdown {
                        kill(&w.child, libc::SIGTERM);
                        let at = w.t0.elapsed() + Duration::from_millis(rng.gen_range(0..400));
                        w.poll_until(at, |_| false);
                        cycle.killed_ms = w.sigkill();
                        cycle.exit_code = w.exited.and_then(|s| s.code());
                    } else {
                        cycle.exit_code = w.stop_cleanly();
                    }
                }
                Phase::Start => unreachable!(),
            }
        }
        if phase != Phase::Start {
            cycle.ready_ms = w.ready.map(ms);
            cycle.valid_ms = w.valid.map(ms);
        }
        cycle.shm_files = w.shm.len();
        cycle.files = checks::check_files(&cell.reference, &unit.state_dir.join("report"));
        judge(&mut report.failures, &cycle, o.valid_within, &mut ipc_baseline);
        if phase == Phase::CleanStop {
            let mut left = checks::left_of(&w.shm);
            left.extend(checks::left_of(&earlier_shm));
            if !left.is_empty() {
                report.failures.push(format!(
                    "run {}: {} shared-memory files left after the clean stop: {}",
                    n + 1,
                    left.len(),
                    left.join(", ")
                ));
            }
        }
        earlier_shm.extend(w.shm);
        print_cycle(&cycle);
        report.cycles.push(cycle);
    }
    print_summary(&report);
    if let Some(p) = &o.json {
        crate::rt::files::write_atomic(p, (serde_json::to_string_pretty(&report)? + "\n").as_bytes())
            .with_context(|| format!("{}: cannot write the drill's figures", p.display()))?;
    }
    Ok(if report.failures.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

/// What the drill requires of one cycle.
fn judge(failures: &mut Vec<String>, c: &Cycle, valid_within: Duration, ipc_baseline: &mut Option<usize>) {
    let n = c.n;
    if c.restart_measured() {
        match c.valid_ms {
            None => failures.push(format!("run {n}: no valid measurement")),
            Some(v) if v > ms(valid_within) => {
                failures.push(format!("run {n}: first valid measurement {v} ms after the start"))
            }
            Some(_) => {}
        }
        if c.earlier_shm_left > 0 {
            failures.push(format!("run {n}: {} shared-memory files of earlier runs in /dev/shm", c.earlier_shm_left));
        }
        match *ipc_baseline {
            None if c.valid_ms.is_some() => *ipc_baseline = Some(c.ipc_root_files),
            Some(b) if c.ipc_root_files > b => {
                failures.push(format!("run {n}: {} files in the iceoryx2 root, one run has {b}", c.ipc_root_files))
            }
            _ => {}
        }
    }
    for b in &c.files.broken {
        failures.push(format!("after run {n}: {b}"));
    }
    if c.phase == Phase::CleanStop && c.exit_code != Some(0) {
        failures.push(format!("run {n}: the clean stop ended with {:?}, not 0", c.exit_code));
    }
    if c.stopped_before_start_kill.is_some_and(|e| e != 0) {
        failures.push(format!(
            "run {n}: the stop before the start kill ended with {:?}, not 0",
            c.stopped_before_start_kill
        ));
    }
}

fn opt(v: Option<u64>) -> String {
    v.map(|v| v.to_string()).unwrap_or_else(|| "-".into())
}

fn print_cycle(c: &Cycle) {
    if c.n == 1 {
        println!(
            "{:>3} {:<12} {:>8} {:>8} {:>9} {:>4} {:>9} {:>8} {:>6} {:>7} {:>8}  re-reference",
            "run",
            "killed in",
            "ready_ms",
            "valid_ms",
            "killed_ms",
            "exit",
            "shm_files",
            "old_shm",
            "ipc",
            "whole",
            "partial"
        );
    }
    let phase = serde_json::to_value(c.phase).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
    println!(
        "{:>3} {:<12} {:>8} {:>8} {:>9} {:>4} {:>9} {:>8} {:>6} {:>7} {:>8}  {}",
        c.n,
        phase,
        opt(c.ready_ms),
        opt(c.valid_ms),
        opt(c.killed_ms),
        c.exit_code.map(|e| e.to_string()).unwrap_or_else(|| "-".into()),
        c.shm_files,
        c.earlier_shm_left,
        c.ipc_root_files,
        if c.files.broken.is_empty() { c.files.whole.to_string() } else { format!("{}!", c.files.broken.len()) },
        c.files.partial_temporaries,
        c.rereference.as_deref().unwrap_or("")
    );
}

fn print_summary(r: &DrillReport) {
    let mut valid: Vec<u64> = r.cycles.iter().filter(|c| c.restart_measured()).filter_map(|c| c.valid_ms).collect();
    valid.sort_unstable();
    let kills = r.cycles.iter().filter(|c| c.killed_ms.is_some()).count();
    let pct = |q: f64| valid.get(((valid.len() as f64 - 1.0) * q).round() as usize).copied();
    println!(
        "restarts measuring: {} of {} within {} ms (median {} ms, max {} ms); SIGKILLs delivered: {kills}; files checked whole: {}, broken: {}; earlier runs' shm left: {}",
        valid.iter().filter(|&&v| v <= r.valid_within_ms).count(),
        r.cycles.iter().filter(|c| c.restart_measured()).count(),
        r.valid_within_ms,
        opt(pct(0.5)),
        opt(pct(1.0)),
        r.cycles.iter().map(|c| c.files.whole).sum::<usize>(),
        r.cycles.iter().map(|c| c.files.broken.len()).sum::<usize>(),
        r.cycles.iter().map(|c| c.earlier_shm_left).max().unwrap_or(0),
    );
    if r.failures.is_empty() {
        println!("crash drill PASSED");
    } else {
        println!("crash drill FAILED:");
        for f in &r.failures {
            println!("  {f}");
        }
    }
}
