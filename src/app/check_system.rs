//! `tiltcam check-system`: what this host allows a hard-latency appliance —
//! real-time scheduling (tried on a throwaway thread), its limits and
//! throttling, the memory-lock limit, isolated cores, the CPU frequency
//! governor, the kernel's preemption model, shared memory for the links, and
//! the V4L2 cameras with their formats. Each fact gets a verdict (ok / warn /
//! fail) and, when it is not ok, what to change (deploy/RT-TUNING.md has the
//! details). Exit 0 unless some check fails.

use crate::rt::thread::{spawn_stage, RtPolicy, ThreadSpec};
use crate::source::v4l2::{list_devices, DeviceInfo};
use anyhow::Result;
use serde::Serialize;
use std::path::Path;
use std::process::ExitCode;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    Ok,
    Warn,
    Fail,
}

impl Level {
    fn word(self) -> &'static str {
        match self {
            Level::Ok => "ok",
            Level::Warn => "warn",
            Level::Fail => "FAIL",
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub name: &'static str,
    pub verdict: Level,
    /// What was found.
    pub fact: String,
    /// What to do about it (empty when ok).
    pub advice: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct SystemReport {
    pub kernel: String,
    pub online_cpus: String,
    pub checks: Vec<Check>,
    pub v4l2_devices: Vec<DeviceInfo>,
    pub verdict: Level,
}

/// The SCHED_FIFO priority the probe asks for: the highest one the shipped
/// rt-configs use (capture, 80).
pub const PROBE_PRIORITY: i32 = 80;

fn read(p: &str) -> Option<String> {
    std::fs::read_to_string(p).ok().map(|s| s.trim().to_string())
}

fn check(name: &'static str, verdict: Level, fact: impl Into<String>, advice: impl Into<String>) -> Check {
    let advice = if verdict == Level::Ok { String::new() } else { advice.into() };
    Check { name, verdict, fact: fact.into(), advice }
}

/// Effective capabilities of this process (CapEff of /proc/self/status).
fn cap_eff() -> u64 {
    read("/proc/self/status")
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("CapEff:")).and_then(|l| u64::from_str_radix(l[7..].trim(), 16).ok())
        })
        .unwrap_or(0)
}
const CAP_IPC_LOCK: u32 = 14;
const CAP_SYS_NICE: u32 = 23;

fn has_cap(cap: u32) -> bool {
    cap_eff() & (1u64 << cap) != 0
}

fn rlimit(res: libc::__rlimit_resource_t) -> (Option<u64>, Option<u64>) {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes into the struct we own.
    unsafe { libc::getrlimit(res, &mut r) };
    let f = |v: libc::rlim_t| if v == libc::RLIM_INFINITY { None } else { Some(v) };
    (f(r.rlim_cur), f(r.rlim_max))
}

fn limit_text(v: Option<u64>) -> String {
    v.map(|v| v.to_string()).unwrap_or_else(|| "unlimited".into())
}

fn uname() -> (String, String, String) {
    // SAFETY: uname fills the struct we own; the fields are NUL-terminated.
    unsafe {
        let mut u: libc::utsname = std::mem::zeroed();
        if libc::uname(&mut u) != 0 {
            return Default::default();
        }
        let s = |a: &[libc::c_char]| std::ffi::CStr::from_ptr(a.as_ptr()).to_string_lossy().into_owned();
        (s(&u.sysname), s(&u.release), s(&u.version))
    }
}

fn cmdline_param(cmdline: &str, key: &str) -> Option<String> {
    cmdline.split_whitespace().find_map(|w| w.strip_prefix(key).and_then(|r| r.strip_prefix('=')).map(str::to_string))
}

fn rt_checks(out: &mut Vec<Check>) {
    // A throwaway thread asks for SCHED_FIFO and reads back what it got.
    let probe = spawn_stage(
        "rt-probe",
        &ThreadSpec { core: None, priority: Some(PROBE_PRIORITY) },
        RtPolicy::BestEffort,
        || (),
    );
    match probe {
        Ok(t) => {
            let g = t.grant().clone();
            let _ = t.join();
            out.push(check(
                "rt_scheduling",
                if g.fifo { Level::Ok } else { Level::Fail },
                if g.fifo { format!("SCHED_FIFO {PROBE_PRIORITY} granted to a probe thread") } else { format!("SCHED_FIFO {PROBE_PRIORITY} refused: {}", g.detail) },
                "give tiltcam CAP_SYS_NICE or LimitRTPRIO=99 (deploy/tiltcam.service does both), or run with policy = \"best_effort\" and accept the report saying so",
            ));
        }
        Err(e) => out.push(check(
            "rt_scheduling",
            Level::Fail,
            format!("the probe thread could not start: {e}"),
            "see the error",
        )),
    }
    let (soft, hard) = rlimit(libc::RLIMIT_RTPRIO);
    let nice = has_cap(CAP_SYS_NICE);
    let enough = nice || soft.is_none_or(|s| s >= PROBE_PRIORITY as u64);
    out.push(check(
        "rt_limits",
        if enough { Level::Ok } else { Level::Warn },
        format!("RLIMIT_RTPRIO soft {} hard {}; CAP_SYS_NICE {}", limit_text(soft), limit_text(hard), if nice { "yes" } else { "no" }),
        format!("SCHED_FIFO {PROBE_PRIORITY} needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {PROBE_PRIORITY} (systemd LimitRTPRIO=, /etc/security/limits.conf rtprio)"),
    ));
    let runtime = read("/proc/sys/kernel/sched_rt_runtime_us").and_then(|s| s.parse::<i64>().ok());
    let period = read("/proc/sys/kernel/sched_rt_period_us").and_then(|s| s.parse::<i64>().ok());
    out.push(match (runtime, period) {
        (Some(-1), _) => check(
            "rt_throttling",
            Level::Warn,
            "sched_rt_runtime_us = -1: real-time threads are never throttled",
            "a runaway SCHED_FIFO thread can starve its core for good; keep it only on cores isolated for tiltcam, with the watchdog on",
        ),
        (Some(r), Some(p)) if p > 0 => {
            let share = r as f64 / p as f64;
            check(
                "rt_throttling",
                if share >= 0.9 { Level::Ok } else { Level::Warn },
                format!("real-time threads may use {r} µs of every {p} µs ({:.0} % of a core)", share * 100.0),
                "less than 90 % of a core for real-time threads: raise /proc/sys/kernel/sched_rt_runtime_us (default 950000)",
            )
        }
        _ => check("rt_throttling", Level::Warn, "/proc/sys/kernel/sched_rt_runtime_us is not readable", "check that /proc is mounted"),
    });
}

fn memory_checks(out: &mut Vec<Check>) {
    let (soft, _) = rlimit(libc::RLIMIT_MEMLOCK);
    let ipc = has_cap(CAP_IPC_LOCK);
    out.push(check(
        "memlock",
        if soft.is_none() || ipc { Level::Ok } else { Level::Warn },
        format!(
            "RLIMIT_MEMLOCK {}; CAP_IPC_LOCK {}",
            soft.map(|b| format!("{} KiB", b / 1024)).unwrap_or_else(|| "unlimited".into()),
            if ipc { "yes" } else { "no" }
        ),
        "mlockall(MCL_CURRENT|MCL_FUTURE) locks the whole process (stacks, heap, the shared-memory links): set LimitMEMLOCK=infinity or give CAP_IPC_LOCK (deploy/tiltcam.service does both)",
    ));
    let shm = Path::new("/dev/shm");
    // SAFETY: statvfs fills the struct we own; the path is NUL-terminated.
    let free = unsafe {
        let mut s: libc::statvfs = std::mem::zeroed();
        (libc::statvfs(c"/dev/shm".as_ptr(), &mut s) == 0).then(|| s.f_bavail as u64 * s.f_frsize as u64)
    };
    let writable = shm.is_dir() && {
        let p = shm.join(format!("tiltcam-check-{}", std::process::id()));
        let ok = std::fs::write(&p, b"x").is_ok();
        let _ = std::fs::remove_file(&p);
        ok
    };
    out.push(check(
        "shared_memory",
        if writable && free.is_some_and(|f| f >= 64 << 20) {
            Level::Ok
        } else if writable {
            Level::Warn
        } else {
            Level::Fail
        },
        format!(
            "/dev/shm {}, {} free",
            if writable { "writable" } else { "NOT writable" },
            free.map(|f| format!("{} MiB", f >> 20)).unwrap_or_else(|| "?".into())
        ),
        "the iceoryx2 links live in /dev/shm: it must be a writable tmpfs with room for the frame queues (tens of MiB)",
    ));
}

fn cpu_checks(out: &mut Vec<Check>, cmdline: &str) {
    let isolated = read("/sys/devices/system/cpu/isolated").unwrap_or_default();
    let nohz = read("/sys/devices/system/cpu/nohz_full").filter(|s| !s.is_empty() && s != "(null)");
    let mut fact = format!("isolated: {}", if isolated.is_empty() { "none".to_string() } else { isolated.clone() });
    fact += &format!("; nohz_full: {}", nohz.clone().unwrap_or_else(|| "none".into()));
    for k in ["isolcpus", "nohz_full", "rcu_nocbs", "irqaffinity"] {
        if let Some(v) = cmdline_param(cmdline, k) {
            fact += &format!("; cmdline {k}={v}");
        }
    }
    out.push(check(
        "isolated_cores",
        if isolated.is_empty() { Level::Warn } else { Level::Ok },
        fact,
        "no core is kept for tiltcam: boot with isolcpus=, nohz_full= and rcu_nocbs= on the stage cores and pin the stages there (deploy/RT-TUNING.md)",
    ));

    let mut governors: Vec<(String, String)> = Vec::new();
    if let Ok(rd) = std::fs::read_dir("/sys/devices/system/cpu") {
        for e in rd.flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            if n.strip_prefix("cpu").is_some_and(|r| !r.is_empty() && r.chars().all(|c| c.is_ascii_digit())) {
                if let Some(g) = read(&format!("/sys/devices/system/cpu/{n}/cpufreq/scaling_governor")) {
                    governors.push((n, g));
                }
            }
        }
    }
    governors.sort_by_key(|(n, _)| n[3..].parse::<u32>().unwrap_or(0));
    out.push(if governors.is_empty() {
        check(
            "cpu_governor",
            Level::Warn,
            "no cpufreq interface (/sys/devices/system/cpu/cpu*/cpufreq absent): a VM, or the firmware controls the frequency",
            "on the appliance, fix the frequency in the BIOS (no C-states beyond C1, turbo off or locked, OS power management off) or load a cpufreq driver and use the performance governor",
        )
    } else {
        let all_perf = governors.iter().all(|(_, g)| g == "performance");
        let list = governors.iter().map(|(n, g)| format!("{n} {g}")).collect::<Vec<_>>().join(", ");
        check("cpu_governor", if all_perf { Level::Ok } else { Level::Warn }, list, "set the performance governor on every core (cpupower frequency-set -g performance): frequency changes add latency")
    });

    let smt = read("/sys/devices/system/cpu/smt/active");
    out.push(match smt.as_deref() {
        Some("0") => check("smt", Level::Ok, "SMT (hyper-threading) off", ""),
        Some("1") => check(
            "smt",
            Level::Warn,
            "SMT (hyper-threading) on",
            "a sibling thread shares the core's execution units with a stage: switch SMT off in the BIOS or with nosmt",
        ),
        _ => check("smt", Level::Ok, "no SMT control (/sys/devices/system/cpu/smt absent: not supported here)", ""),
    });
}

fn kernel_check(out: &mut Vec<Check>, version: &str, realtime: bool) {
    let (verdict, fact) = if realtime || version.contains("PREEMPT_RT") {
        (Level::Ok, format!("PREEMPT_RT kernel ({version})"))
    } else if version.contains("PREEMPT") {
        (Level::Warn, format!("preemptible but not PREEMPT_RT ({version})"))
    } else {
        (Level::Warn, format!("not a real-time kernel ({version})"))
    };
    out.push(check(
        "kernel",
        verdict,
        fact,
        "for bounded tails install a PREEMPT_RT kernel (Debian 12: linux-image-rt-amd64) and boot it",
    ));
}

fn camera_check(out: &mut Vec<Check>, devices: &[DeviceInfo]) {
    let usable: Vec<String> = devices
        .iter()
        .filter(|d| d.capture && d.formats.iter().any(|f| f.usable))
        .map(|d| format!("{} ({})", d.path.display(), d.card))
        .collect();
    let fact = if devices.is_empty() {
        "no /dev/video* nodes".to_string()
    } else {
        format!(
            "{} V4L2 node(s), usable cameras: {}",
            devices.len(),
            if usable.is_empty() { "none".into() } else { usable.join(", ") }
        )
    };
    out.push(check(
        "v4l2",
        if usable.is_empty() { Level::Warn } else { Level::Ok },
        fact,
        "no camera tiltcam can capture from (GREY or YUYV with streaming I/O): only the synthetic and replay sources can run here; check the cable, the driver, and the udev rule (deploy/99-tiltcam-camera.rules)",
    ));
}

/// Gather every check.
pub fn gather() -> SystemReport {
    let (sys, release, version) = uname();
    let cmdline = read("/proc/cmdline").unwrap_or_default();
    let mut checks = Vec::new();
    rt_checks(&mut checks);
    memory_checks(&mut checks);
    cpu_checks(&mut checks, &cmdline);
    kernel_check(&mut checks, &version, read("/sys/kernel/realtime").as_deref() == Some("1"));
    let devices = list_devices();
    camera_check(&mut checks, &devices);
    let verdict = checks.iter().map(|c| c.verdict).max().unwrap_or(Level::Ok);
    SystemReport {
        kernel: format!("{sys} {release} {version}"),
        online_cpus: read("/sys/devices/system/cpu/online").unwrap_or_else(|| "?".into()),
        checks,
        v4l2_devices: devices,
        verdict,
    }
}

impl SystemReport {
    pub fn print(&self) {
        println!("tiltcam check-system — what this host allows");
        println!("kernel  {}", self.kernel);
        println!("cpus    online {}", self.online_cpus);
        println!();
        for c in &self.checks {
            println!("  {:<5} {:<15} {}", c.verdict.word(), c.name, c.fact);
            if !c.advice.is_empty() {
                println!("  {:<5} {:<15} -> {}", "", "", c.advice);
            }
        }
        if !self.v4l2_devices.is_empty() {
            println!();
            println!("V4L2 devices");
            for d in &self.v4l2_devices {
                println!(
                    "  {}  {} [{}] {}{}",
                    d.path.display(),
                    d.card,
                    d.driver,
                    d.bus,
                    if d.capture { "" } else { "  (no streaming capture)" }
                );
                if let Some(e) = &d.error {
                    println!("      error: {e}");
                }
                for f in &d.formats {
                    let sizes: Vec<String> = f.sizes.iter().map(|s| s.to_string()).collect();
                    println!(
                        "      {} {:<24} {}{}",
                        f.fourcc,
                        f.description,
                        if f.usable { "usable  " } else { "unusable" },
                        if sizes.is_empty() { String::new() } else { format!("  {}", sizes.join(", ")) }
                    );
                }
            }
        }
        let n = |l: Level| self.checks.iter().filter(|c| c.verdict == l).count();
        println!();
        println!(
            "verdict {} ({} ok, {} warn, {} fail)",
            self.verdict.word(),
            n(Level::Ok),
            n(Level::Warn),
            n(Level::Fail)
        );
    }
}

/// `tiltcam check-system` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct CheckSystemArgs {
    /// One JSON object on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn check_system_command(a: &CheckSystemArgs) -> Result<ExitCode> {
    check_system(a.json)
}

/// `tiltcam check-system [--json]`.
pub fn check_system(json: bool) -> Result<ExitCode> {
    let r = gather();
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        r.print();
    }
    Ok(if r.verdict == Level::Fail { ExitCode::from(1) } else { ExitCode::SUCCESS })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cmdline_params() {
        let c = "BOOT_IMAGE=/vmlinuz root=/dev/sda1 isolcpus=nohz,domain,2-3 nohz_full=2-3 quiet";
        assert_eq!(cmdline_param(c, "isolcpus").as_deref(), Some("nohz,domain,2-3"));
        assert_eq!(cmdline_param(c, "nohz_full").as_deref(), Some("2-3"));
        assert_eq!(cmdline_param(c, "rcu_nocbs"), None);
    }

    #[test]
    fn kernel_verdicts() {
        let mut v = Vec::new();
        kernel_check(&mut v, "#1 SMP PREEMPT_RT Debian 6.1.76-1", false);
        kernel_check(&mut v, "#1 SMP PREEMPT_DYNAMIC Debian 6.1.76-1", false);
        kernel_check(&mut v, "#1 SMP Debian 6.1.76-1", false);
        kernel_check(&mut v, "#1 SMP Debian 6.1.76-1", true);
        assert_eq!(v.iter().map(|c| c.verdict).collect::<Vec<_>>(), [Level::Ok, Level::Warn, Level::Warn, Level::Ok]);
        assert!(v[0].advice.is_empty() && v[1].advice.contains("PREEMPT_RT"));
        assert!(v[1].fact.contains("preemptible"));
    }
}
