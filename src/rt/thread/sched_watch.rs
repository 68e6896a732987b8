//! Real-time kept, not only granted: the threads that were granted
//! SCHED_FIFO at start, whose policy the supervisor reads back while the
//! appliance runs. Someone running `chrt -o -p 0 <tid>`, or a management
//! agent resetting priorities, would otherwise leave a stage running
//! best-effort with nothing telling the PLC.

use super::RtGrant;

/// One thread granted SCHED_FIFO.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WatchedThread {
    pub name: String,
    pub tid: i32,
    /// Its SCHED_FIFO priority, as granted.
    pub priority: i32,
}

/// The threads to watch, made once at start; `lost` allocates nothing.
#[derive(Debug, Clone, Default)]
pub struct SchedWatch {
    threads: Vec<WatchedThread>,
}

impl SchedWatch {
    /// Every thread of `grants` that runs SCHED_FIFO now (the others have nothing to lose).
    pub fn new<'a>(grants: impl IntoIterator<Item = (&'a str, &'a RtGrant)>) -> Self {
        let threads = grants
            .into_iter()
            .filter(|(_, g)| g.fifo && g.tid > 0)
            .filter_map(|(name, g)| match thread_sched(g.tid) {
                Some((libc::SCHED_FIFO, priority)) => {
                    Some(WatchedThread { name: name.to_string(), tid: g.tid, priority })
                }
                _ => None,
            })
            .collect();
        SchedWatch { threads }
    }

    pub fn threads(&self) -> &[WatchedThread] {
        &self.threads
    }

    /// The first watched thread that no longer runs SCHED_FIFO at its
    /// priority. A thread that has ended (the run is stopping) is not lost.
    pub fn lost(&self) -> Option<&WatchedThread> {
        self.threads.iter().find(|t| thread_sched(t.tid).is_some_and(|s| s != (libc::SCHED_FIFO, t.priority)))
    }
}

/// The policy (`libc::SCHED_*`) and priority of thread `tid` of this
/// process; None when it has ended.
pub fn thread_sched(tid: i32) -> Option<(i32, i32)> {
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: plain syscalls on a thread id; `param` is ours to write.
    let policy = unsafe { libc::sched_getscheduler(tid) };
    if policy < 0 || unsafe { libc::sched_getparam(tid, &mut param) } != 0 {
        return None;
    }
    Some((policy, param.sched_priority))
}

/// Set thread `tid`'s policy and priority (the fault drill's `rt_lost`
/// takes a stage's real-time away and gives it back).
pub fn set_thread_sched(tid: i32, policy: i32, priority: i32) -> std::io::Result<()> {
    let param = libc::sched_param { sched_priority: priority };
    // SAFETY: a syscall on a thread id with a parameter we own.
    match unsafe { libc::sched_setscheduler(tid, policy, &param) } {
        0 => Ok(()),
        _ => Err(std::io::Error::last_os_error()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_that_loses_sched_fifo_is_found_and_one_that_ended_is_not() {
        let tid = || unsafe { libc::gettid() };
        let (tx, rx) = std::sync::mpsc::channel();
        let (go, wait) = std::sync::mpsc::channel::<()>();
        let t = std::thread::spawn(move || {
            tx.send(tid()).unwrap();
            let _ = wait.recv();
        });
        let child = rx.recv().unwrap();
        if set_thread_sched(child, libc::SCHED_FIFO, 10).is_err() {
            eprintln!("SCHED_FIFO refused here (not root): nothing to watch");
            assert!(SchedWatch::new([("t", &RtGrant { fifo: true, tid: child, ..Default::default() })])
                .lost()
                .is_none());
            go.send(()).unwrap();
            t.join().unwrap();
            return;
        }
        let grant = RtGrant { fifo: true, tid: child, ..Default::default() };
        let watch = SchedWatch::new([("t", &grant)]);
        assert_eq!(watch.threads(), [WatchedThread { name: "t".into(), tid: child, priority: 10 }]);
        assert!(watch.lost().is_none());
        set_thread_sched(child, libc::SCHED_OTHER, 0).unwrap();
        assert_eq!(watch.lost().map(|t| t.tid), Some(child));
        set_thread_sched(child, libc::SCHED_FIFO, 10).unwrap();
        assert!(watch.lost().is_none());
        go.send(()).unwrap();
        t.join().unwrap();
        assert!(watch.lost().is_none(), "an ended thread is not lost");
    }
}
