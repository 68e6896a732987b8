//! CPU time of a thread or of the whole process, for CPU-per-frame
//! accounting.

pub(super) fn clock_ns(clk: libc::clockid_t) -> Option<u64> {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own.
    if unsafe { libc::clock_gettime(clk, &mut ts) } != 0 {
        return None;
    }
    Some(ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64)
}

/// CPU time consumed by the calling thread (CLOCK_THREAD_CPUTIME_ID), ns.
#[inline]
pub fn current_thread_cpu_time_ns() -> u64 {
    clock_ns(libc::CLOCK_THREAD_CPUTIME_ID).unwrap_or(0)
}

/// CPU time consumed by the whole process, all threads (CLOCK_PROCESS_CPUTIME_ID), ns.
#[inline]
pub fn process_cpu_time_ns() -> u64 {
    clock_ns(libc::CLOCK_PROCESS_CPUTIME_ID).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_time_counts_this_thread_and_the_process() {
        // Spin until this thread's CPU clock has advanced 10 ms (robust on a
        // loaded machine), and check the wall clock and process clock agree.
        // Process clock read first and last, so its interval encloses the thread's.
        let p0 = process_cpu_time_ns();
        let t0 = current_thread_cpu_time_ns();
        let start = std::time::Instant::now();
        let mut x = 0u64;
        while current_thread_cpu_time_ns() - t0 < 10_000_000 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            assert!(start.elapsed() < std::time::Duration::from_secs(10), "thread CPU clock does not advance");
        }
        let dt = current_thread_cpu_time_ns() - t0;
        let dp = process_cpu_time_ns() - p0;
        // (dp is read after dt, so dp >= dt holds unless the clocks disagree.)
        assert!(start.elapsed().as_nanos() as u64 >= dt - 1_000_000, "thread cpu {dt} ns exceeds wall time");
        assert!(dp >= dt, "process cpu {dp} < thread cpu {dt}");
    }
}
