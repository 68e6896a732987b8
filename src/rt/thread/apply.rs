//! Applying a [`ThreadSpec`] to the calling thread and reading back what the
//! kernel granted: CPU affinity, scheduling class and priority, the stack
//! prefault, the thread id; each refusal with the call, the errno and what
//! to change.

use super::errno::{errno_name, errno_text, last_errno};
use super::{RtGrant, StageOptions, ThreadSpec};
use std::fmt;

/// One refused request.
#[derive(Debug, Clone)]
pub(super) struct Refusal {
    what: String,
    call: &'static str,
    pub(super) errno: i32,
    hint: String,
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} refused: {} failed with {}", self.what, self.call, errno_text(self.errno))?;
        if !self.hint.is_empty() {
            write!(f, " — {}", self.hint)?;
        }
        Ok(())
    }
}

pub(super) struct Applied {
    pub(super) grant: RtGrant,
    pub(super) refusals: Vec<Refusal>,
}

/// Apply `spec` to the calling thread, read back what it got, prefault the stack.
pub(super) fn apply_to_current_thread(spec: &ThreadSpec, opts: &StageOptions) -> Applied {
    let mut refusals = Vec::new();
    let mut parts: Vec<String> = Vec::new();

    // --- affinity ---
    let allowed_before = current_affinity();
    let mut pinned = false;
    match spec.core {
        None => parts.push(format!("unpinned (cpus {})", fmt_cpus(allowed_before.as_deref().unwrap_or(&[])))),
        Some(core) => {
            let res = set_current_affinity(core);
            let now = current_affinity();
            pinned = res.is_ok() && now.as_deref() == Some(&[core][..]);
            match res {
                Ok(()) if pinned => parts.push(format!("pinned to core {core}")),
                Ok(()) => {
                    parts.push(format!("core {core} requested, affinity reads back {:?}", now));
                    refusals.push(Refusal {
                        what: format!("pinning to core {core}"),
                        call: "sched_getaffinity (read-back)",
                        errno: libc::EINVAL,
                        hint: "the affinity did not stick (a cpuset or another tool may override it)".into(),
                    });
                }
                Err(errno) => {
                    let online = online_cpus();
                    parts.push(format!("core {core} refused ({}), running unpinned", errno_name(errno)));
                    refusals.push(Refusal {
                        what: format!("pinning to core {core}"),
                        call: "sched_setaffinity",
                        errno,
                        hint: format!(
                            "core {core} is not online or not in this process's cpuset (online: {}, allowed: {})",
                            online.as_deref().unwrap_or("?"),
                            fmt_cpus(allowed_before.as_deref().unwrap_or(&[]))
                        ),
                    });
                }
            }
        }
    }

    // --- scheduling class ---
    let mut fifo = false;
    match spec.priority {
        Some(prio) => {
            let param = libc::sched_param { sched_priority: prio };
            // SAFETY: plain call on the calling thread with a valid param.
            let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
            let (pol, got) = current_sched();
            fifo = rc == 0 && pol == libc::SCHED_FIFO && got == prio;
            if fifo {
                parts.push(format!("SCHED_FIFO {prio}"));
            } else {
                let errno = if rc != 0 { rc } else { libc::EINVAL };
                parts.push(format!(
                    "SCHED_FIFO {prio} refused ({}), running {} {got}",
                    errno_name(errno),
                    policy_name(pol)
                ));
                let hint = if errno == libc::EPERM {
                    format!(
                        "needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {prio} (now {}; `ulimit -r`, systemd `LimitRTPRIO=`), \
                         and a cgroup with real-time budget",
                        rlimit_text(libc::RLIMIT_RTPRIO)
                    )
                } else {
                    String::new()
                };
                refusals.push(Refusal {
                    what: format!("SCHED_FIFO priority {prio}"),
                    call: "pthread_setschedparam",
                    errno,
                    hint,
                });
            }
        }
        None => {
            // Threads inherit the spawner's policy: a SCHED_OTHER stage spawned
            // from a FIFO thread would silently be FIFO. Reset explicitly.
            let (pol, _) = current_sched();
            if pol != libc::SCHED_OTHER {
                let param = libc::sched_param { sched_priority: 0 };
                // SAFETY: as above; lowering the policy is always permitted.
                unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param) };
            }
            let (pol, p) = current_sched();
            parts.push(format!("{} {p}", policy_name(pol)));
        }
    }

    // --- stack ---
    let prefault = opts.prefault_stack_bytes.min(opts.stack_bytes.saturating_sub(64 << 10));
    prefault_stack(prefault);
    parts.push(format!("stack {} KiB, {} KiB prefaulted", opts.stack_bytes >> 10, prefault >> 10));

    // SAFETY: gettid has no preconditions.
    let tid = unsafe { libc::syscall(libc::SYS_gettid) } as i32;
    parts.push(format!("tid {tid}"));

    Applied { grant: RtGrant { pinned, fifo, degraded: !refusals.is_empty(), tid, detail: parts.join("; ") }, refusals }
}

fn set_current_affinity(core: usize) -> Result<(), i32> {
    // CPU_SET on an index past CPU_SETSIZE would be out of bounds: no such CPU.
    if core >= libc::CPU_SETSIZE as usize {
        return Err(libc::EINVAL);
    }
    // SAFETY: cpu_set_t is plain data; CPU_ZERO/CPU_SET stay in bounds (checked above);
    // pid 0 = the calling thread.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_ZERO(&mut set);
        libc::CPU_SET(core, &mut set);
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(last_errno());
        }
    }
    Ok(())
}

/// Keep the calling (helper) thread off `rt_cores`, the cores real-time
/// stages are pinned to: its affinity becomes what it had less those. The
/// cores it may run on now; None when that would leave none (every core it
/// may use runs a stage: then it stays where it was, at SCHED_OTHER, which
/// any SCHED_FIFO stage preempts).
pub fn keep_off_cores(rt_cores: &[usize]) -> Option<Vec<usize>> {
    let allowed: Vec<usize> = current_affinity()?.into_iter().filter(|c| !rt_cores.contains(c)).collect();
    if allowed.is_empty() {
        return None;
    }
    // SAFETY: as in set_current_affinity; every index comes from CPU_ISSET's range.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_ZERO(&mut set);
        for &c in &allowed {
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return None;
        }
    }
    Some(allowed)
}

/// The calling thread's CPU affinity, as a sorted list of CPU numbers.
pub fn current_affinity() -> Option<Vec<usize>> {
    // SAFETY: sched_getaffinity fills the set we own; CPU_ISSET stays in bounds.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return None;
        }
        Some((0..libc::CPU_SETSIZE as usize).filter(|&c| libc::CPU_ISSET(c, &set)).collect())
    }
}

/// The calling thread's scheduling policy (`libc::SCHED_*`) and priority.
pub fn current_sched() -> (i32, i32) {
    let mut pol: libc::c_int = 0;
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: writes into locals we own.
    unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut pol, &mut param) };
    (pol, param.sched_priority)
}

pub fn policy_name(pol: i32) -> &'static str {
    match pol {
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        _ => "SCHED_?",
    }
}

fn online_cpus() -> Option<String> {
    std::fs::read_to_string("/sys/devices/system/cpu/online").ok().map(|s| s.trim().to_string())
}

fn fmt_cpus(cpus: &[usize]) -> String {
    // Compact ranges: [0,1,2,5] -> "0-2,5"
    let mut out = String::new();
    let mut i = 0;
    while i < cpus.len() {
        let start = cpus[i];
        let mut end = start;
        while i + 1 < cpus.len() && cpus[i + 1] == end + 1 {
            i += 1;
            end = cpus[i];
        }
        if !out.is_empty() {
            out.push(',');
        }
        if start == end {
            out.push_str(&start.to_string());
        } else {
            out.push_str(&format!("{start}-{end}"));
        }
        i += 1;
    }
    if out.is_empty() {
        out.push('?');
    }
    out
}

fn rlimit_text(res: libc::__rlimit_resource_t) -> String {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes into the struct we own.
    if unsafe { libc::getrlimit(res, &mut r) } != 0 {
        return "?".into();
    }
    if r.rlim_cur == libc::RLIM_INFINITY {
        "unlimited".into()
    } else {
        r.rlim_cur.to_string()
    }
}

/// Touch `bytes` of the calling thread's stack, in 16 KiB frames, so those
/// pages are resident before the real-time loop starts.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 << 10;
    if bytes == 0 {
        return;
    }
    let mut buf = [0u8; CHUNK];
    let mut i = 0;
    while i < CHUNK {
        // SAFETY: in-bounds write to a local array; volatile so it is not elided.
        unsafe { std::ptr::write_volatile(buf.as_mut_ptr().add(i), 1) };
        i += 4096;
    }
    std::hint::black_box(&mut buf);
    if bytes > CHUNK {
        prefault_stack(bytes - CHUNK);
    }
    // Keep the frame alive across the recursive call (no tail call).
    std::hint::black_box(&buf);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_are_compact_ranges() {
        assert_eq!(fmt_cpus(&[0, 1, 2, 5, 7, 8]), "0-2,5,7-8");
    }
}
