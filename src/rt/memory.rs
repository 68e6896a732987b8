//! Memory for a hard-latency process: lock it (no paging, no first-touch
//! faults in the loop) and prefault what will be used.

use super::thread::{errno_name, errno_text, RtError, RtPolicy};

/// `mlockall(MCL_CURRENT | MCL_FUTURE)`: every page mapped now and later stays
/// resident, and new mappings are populated when they are made, not on first
/// touch. Call once at start-up, before spawning the stage threads.
///
/// Returns `Ok(true)` when memory is locked. When the system refuses: under
/// `Require` an error saying what to change; under `BestEffort` a warning and
/// `Ok(false)` (record it: the run is best-effort).
pub fn lock_memory(policy: RtPolicy) -> Result<bool, RtError> {
    // SAFETY: plain syscall.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        return Ok(true);
    }
    let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
    let hint = match errno {
        libc::ENOMEM | libc::EPERM | libc::EAGAIN => format!(
            "RLIMIT_MEMLOCK is {} (`ulimit -l`): run with CAP_IPC_LOCK, or raise it \
             (systemd `LimitMEMLOCK=infinity`, or `memlock` in /etc/security/limits.conf)",
            memlock_limit_text()
        ),
        _ => String::new(),
    };
    let msg = format!(
        "locking memory refused: mlockall(MCL_CURRENT|MCL_FUTURE) failed with {}{}{}",
        errno_text(errno),
        if hint.is_empty() { "" } else { " — " },
        hint
    );
    match policy {
        RtPolicy::Require => Err(RtError::Memlock(format!("{msg}; or set rt_policy = \"best_effort\""))),
        RtPolicy::BestEffort => {
            tracing::warn!(errno = errno_name(errno), "running best-effort: {msg}");
            Ok(false)
        }
    }
}

/// Undo [`lock_memory`] (`munlockall`). For tests and orderly shutdown.
pub fn unlock_memory() {
    // SAFETY: plain syscall.
    unsafe { libc::munlockall() };
}

/// Bytes currently locked in this process (`VmLck` of /proc/self/status).
pub fn locked_memory_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmLck:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// RLIMIT_MEMLOCK soft limit in bytes; `None` = unlimited.
pub fn memlock_limit() -> Option<u64> {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes into the struct we own.
    unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut r) };
    if r.rlim_cur == libc::RLIM_INFINITY {
        None
    } else {
        #[allow(clippy::unnecessary_cast)]
        Some(r.rlim_cur as u64)
    }
}

fn memlock_limit_text() -> String {
    match memlock_limit() {
        None => "unlimited".into(),
        Some(b) => format!("{} KiB", b / 1024),
    }
}

const PAGE: usize = 4096;

/// Touch every page of `buf` (read and write back the same byte), so a buffer
/// allocated at start-up is resident before the loop uses it. Contents are
/// kept.
pub fn prefault_buffer(buf: &mut [u8]) {
    let mut i = 0;
    while i < buf.len() {
        // SAFETY: i < buf.len(); volatile so the touch is not optimised away.
        unsafe {
            let p = buf.as_mut_ptr().add(i);
            std::ptr::write_volatile(p, std::ptr::read_volatile(p));
        }
        i += PAGE;
    }
    if let Some(last) = buf.len().checked_sub(1) {
        // SAFETY: last is in bounds.
        unsafe {
            let p = buf.as_mut_ptr().add(last);
            std::ptr::write_volatile(p, std::ptr::read_volatile(p));
        }
    }
}

/// Grow the calling thread's malloc arena by `bytes`, touch it and give it back
/// to malloc (not to the kernel), so later allocations up to that size on
/// this thread take no page faults and no syscalls. Also stops glibc from
/// trimming the heap or serving large blocks with fresh mmaps, which would
/// fault again. Process-wide malloc tuning: call from the thread that will
/// allocate (typically main, before the stage threads are spawned), only in
/// the appliance (`run`), not in tools that load big datasets.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub fn prefault_heap(bytes: usize) {
    // SAFETY: mallopt takes plain ints; malloc/free pair on a block we own.
    unsafe {
        libc::mallopt(libc::M_TRIM_THRESHOLD, -1);
        libc::mallopt(libc::M_MMAP_MAX, 0);
        let p = libc::malloc(bytes) as *mut u8;
        if p.is_null() {
            return;
        }
        prefault_buffer(std::slice::from_raw_parts_mut(p, bytes));
        libc::free(p as *mut libc::c_void);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CHILD_ENV: &str = "TILTCAM_MLOCK_TEST_CHILD";

    /// mlockall affects the whole process, and MCL_FUTURE would make other
    /// tests' large mappings fail or populate: lock in a child process that
    /// runs only `lock_memory_child`.
    #[test]
    fn lock_memory_locks_and_reports_it() {
        let module = module_path!().split_once("::").map(|x| x.1).unwrap_or(module_path!());
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", &format!("{module}::lock_memory_child"), "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, "1")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "child failed:\n{text}");
        assert!(text.contains("VmLck after mlockall"), "child did not run the lock test:\n{text}");
    }

    #[test]
    fn lock_memory_child() {
        if std::env::var_os(CHILD_ENV).is_none() {
            return; // only meaningful in the child process started above
        }
        let before = locked_memory_bytes().unwrap_or(0);
        let locked = lock_memory(RtPolicy::Require).expect("as root, mlockall must succeed");
        assert!(locked);
        let during = locked_memory_bytes().expect("VmLck readable");
        // A mapping made after the lock is locked too (MCL_FUTURE).
        let mut v = vec![1u8; 4 << 20];
        prefault_buffer(&mut v);
        let after_alloc = locked_memory_bytes().unwrap();
        unlock_memory();
        println!("VmLck after mlockall: {before} -> {during} -> {after_alloc} bytes");
        assert!(during > before, "VmLck {during} after mlockall, {before} before");
        assert!(after_alloc >= during + (4 << 20) - 4096, "new mapping not locked: {during} -> {after_alloc}");
    }

    #[test]
    fn prefault_buffer_keeps_contents() {
        let mut v: Vec<u8> = (0..3 * PAGE + 17).map(|i| (i % 251) as u8).collect();
        prefault_buffer(&mut v);
        assert!(v.iter().enumerate().all(|(i, &b)| b == (i % 251) as u8));
        prefault_buffer(&mut []);
    }

    #[test]
    fn memlock_limit_reads() {
        // Root may have any limit; it only must not fail.
        let _ = memlock_limit();
        assert!(!memlock_limit_text().is_empty());
    }
}
