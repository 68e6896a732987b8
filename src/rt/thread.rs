//! Stage threads: one named std thread per pipeline stage, pinned to a core,
//! scheduled SCHED_FIFO at a configured priority, its stack prefaulted — and
//! an honest report of what the system actually granted.
//!
//! The settings are applied by the new thread to itself, read back with
//! `sched_getaffinity` / `pthread_getschedparam`, and sent to the spawner
//! *before* the stage body runs. Under [`RtPolicy::Require`] a refused request
//! is an error (the body never runs); under [`RtPolicy::BestEffort`] it is
//! logged once, from the spawning thread, and recorded in the [`RtGrant`] so
//! the latency report can say that the run was best-effort.
//!
//!
//! The spawning API is here; applying a spec to the calling thread is in
//! `thread/apply.rs`, errno names in `thread/errno.rs`, and per-thread and
//! per-process CPU time (for CPU-per-frame accounting) in `thread/cpu_time.rs`,
//! the policy read back while running in `thread/sched_watch.rs`.

mod apply;
mod cpu_time;
mod errno;
mod sched_watch;

pub use apply::{current_affinity, current_sched, keep_off_cores, policy_name, prefault_stack};
pub use cpu_time::{current_thread_cpu_time_ns, process_cpu_time_ns};
pub use errno::{errno_name, errno_text};
pub use sched_watch::{set_thread_sched, thread_sched, SchedWatch, WatchedThread};

use apply::{apply_to_current_thread, Applied};
use cpu_time::clock_ns;

use serde::{Deserialize, Serialize};
use std::fmt;
use std::sync::mpsc;
use std::thread::JoinHandle;

/// Real-time request for one stage thread, as written in rt-config.
///
/// ```toml
/// [threads.capture]
/// core = 1        # pin to CPU 1 (omit: run on any CPU)
/// priority = 80   # SCHED_FIFO 1..=99 (omit: SCHED_OTHER)
/// ```
#[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct ThreadSpec {
    /// CPU to pin the thread to; `None` = let the scheduler choose.
    pub core: Option<usize>,
    /// SCHED_FIFO priority 1..=99; `None` = SCHED_OTHER (also when the
    /// spawning thread itself is real-time: nothing is inherited).
    pub priority: Option<i32>,
}

/// What to do when the system refuses a real-time request (pinning,
/// SCHED_FIFO, memory locking).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum RtPolicy {
    /// A refusal is an error: the appliance does not start half real-time.
    Require,
    /// A refusal is logged and recorded, and the thread runs anyway.
    #[default]
    BestEffort,
}

/// What a stage thread actually got, read back from the kernel.
#[derive(Serialize, Clone, Debug, Default, PartialEq, Eq)]
pub struct RtGrant {
    /// The thread is pinned to exactly the requested core.
    pub pinned: bool,
    /// The thread runs SCHED_FIFO at exactly the requested priority.
    pub fifo: bool,
    /// Something that was requested was refused (only possible under
    /// BestEffort; the report should say "best-effort").
    pub degraded: bool,
    /// Kernel thread id (for `chrt -p`, `taskset -p`, `ps -L`).
    pub tid: i32,
    /// Human-readable account: what was asked, what was granted, and why not.
    pub detail: String,
}

/// Stack size and stack prefault for a stage thread.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StageOptions {
    /// Size of the thread's stack mapping.
    pub stack_bytes: usize,
    /// How much of it to touch before the body runs, so that the first
    /// frames do not take page faults. Clamped to `stack_bytes - 64 KiB`.
    pub prefault_stack_bytes: usize,
}

/// Default stack of a stage thread (with `mlockall(MCL_FUTURE)` in force the
/// whole mapping is locked and resident).
pub const STAGE_STACK_BYTES: usize = 4 << 20;
/// Default amount of stack prefaulted before the stage body runs.
pub const STAGE_STACK_PREFAULT_BYTES: usize = 256 << 10;

impl Default for StageOptions {
    fn default() -> Self {
        StageOptions { stack_bytes: STAGE_STACK_BYTES, prefault_stack_bytes: STAGE_STACK_PREFAULT_BYTES }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// The system refused a real-time request under `RtPolicy::Require`.
    #[error("thread '{thread}': {summary}")]
    Refused { thread: String, summary: String, errno: i32 },
    /// The request itself is wrong (not something the system refused).
    #[error("thread '{thread}': {message}")]
    InvalidSpec { thread: String, message: String },
    #[error("thread '{thread}': could not spawn: {source}{hint}")]
    Spawn { thread: String, source: std::io::Error, hint: &'static str },
    #[error("thread '{thread}' panicked: {message}")]
    Panicked { thread: String, message: String },
    #[error("{0}")]
    Memlock(String),
}

impl RtError {
    /// The errno behind a refusal, if there is one.
    pub fn errno(&self) -> Option<i32> {
        match self {
            RtError::Refused { errno, .. } => Some(*errno),
            RtError::Spawn { source, .. } => source.raw_os_error(),
            _ => None,
        }
    }
}

/// A running stage thread and what it was granted.
pub struct StageThread<T> {
    name: String,
    grant: RtGrant,
    handle: JoinHandle<Option<T>>,
}

impl<T> StageThread<T> {
    pub fn name(&self) -> &str {
        &self.name
    }

    /// What the thread got (read back from the kernel before its body ran).
    pub fn grant(&self) -> &RtGrant {
        &self.grant
    }

    pub fn thread(&self) -> &std::thread::Thread {
        self.handle.thread()
    }

    pub fn is_finished(&self) -> bool {
        self.handle.is_finished()
    }

    /// CPU time consumed by this thread so far (CLOCK for the thread via
    /// `pthread_getcpuclockid`), readable from any thread — the supervisor
    /// can account CPU per stage without the stage doing anything.
    pub fn cpu_time_ns(&self) -> Option<u64> {
        use std::os::unix::thread::JoinHandleExt;
        let pt = self.handle.as_pthread_t();
        let mut clk: libc::clockid_t = 0;
        // SAFETY: the pthread_t is valid until the JoinHandle is joined, and we hold it.
        if unsafe { libc::pthread_getcpuclockid(pt, &mut clk) } != 0 {
            return None;
        }
        clock_ns(clk)
    }

    /// Wait for the thread; a panic in the stage comes back as
    /// [`RtError::Panicked`] with the panic message.
    pub fn join(self) -> Result<T, RtError> {
        match self.handle.join() {
            Ok(Some(v)) => Ok(v),
            // The body is skipped only under Require with a refusal, and then no
            // StageThread is handed out.
            Ok(None) => Err(RtError::Panicked { thread: self.name, message: "stage body did not run".into() }),
            Err(payload) => Err(RtError::Panicked { thread: self.name, message: panic_message(&*payload) }),
        }
    }
}

impl<T> fmt::Debug for StageThread<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StageThread").field("name", &self.name).field("grant", &self.grant).finish()
    }
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "(non-string panic payload)".to_string()
    }
}

/// Spawn a stage thread with the default stack (see [`StageOptions`]).
///
/// Returns once the thread has applied `spec` to itself and reported what it
/// got; the body `f` then runs. Names longer than 15 bytes are truncated by
/// the kernel in `ps`/`top` (the full name stays in errors and the grant).
pub fn spawn_stage<F, T>(name: &str, spec: &ThreadSpec, policy: RtPolicy, f: F) -> Result<StageThread<T>, RtError>
where
    F: FnOnce() -> T + Send + 'static,
    T: Send + 'static,
{
    spawn_stage_with(name, spec, policy, StageOptions::default(), f)
}

/// [`spawn_stage`] with an explicit stack size and prefault amount.
pub fn spawn_stage_with<F, T>(
    name: &str,
    spec: &ThreadSpec,
    policy: RtPolicy,
    opts: StageOptions,
    f: F,
) -> Result<StageThread<T>, RtError>
where
    F: FnOnce() -> T + Send + 'static,
    T: Send + 'static,
{
    validate_spec(name, spec)?;
    let (tx, rx) = mpsc::sync_channel::<Applied>(1);
    let spec2 = spec.clone();
    let builder = std::thread::Builder::new().name(name.to_string()).stack_size(opts.stack_bytes);
    let handle = builder
        .spawn(move || {
            let applied = apply_to_current_thread(&spec2, &opts);
            let run = applied.refusals.is_empty() || policy == RtPolicy::BestEffort;
            let _ = tx.send(applied);
            if run {
                Some(f())
            } else {
                None
            }
        })
        .map_err(|source| RtError::Spawn {
            thread: name.to_string(),
            source,
            hint: " (if memory is locked with mlockall, RLIMIT_MEMLOCK may be too small for the thread's stack)",
        })?;

    let applied = match rx.recv() {
        Ok(a) => a,
        Err(_) => {
            // The thread died before reporting (a panic while applying settings).
            let message = match handle.join() {
                Err(p) => panic_message(&*p),
                Ok(_) => "exited before reporting its grant".into(),
            };
            return Err(RtError::Panicked { thread: name.to_string(), message });
        }
    };

    if !applied.refusals.is_empty() {
        let summary = applied.refusals.iter().map(|r| r.to_string()).collect::<Vec<_>>().join("; also ");
        match policy {
            RtPolicy::Require => {
                let _ = handle.join();
                return Err(RtError::Refused {
                    thread: name.to_string(),
                    summary: format!(
                        "{summary}. Fix the thread's entry in rt-config, give tiltcam the rights it needs, \
                         or set rt_policy = \"best_effort\""
                    ),
                    errno: applied.refusals[0].errno,
                });
            }
            RtPolicy::BestEffort => {
                tracing::warn!(thread = name, "running best-effort: {summary}");
            }
        }
    }
    Ok(StageThread { name: name.to_string(), grant: applied.grant, handle })
}

/// Apply `spec` to the calling thread, for threads that another module
/// spawns itself (the PLC writer runs its own tokio runtime thread). Under
/// `Require` a refusal is an error; under `BestEffort` it is logged and the
/// grant says `degraded`.
pub fn apply_current(name: &str, spec: &ThreadSpec, policy: RtPolicy) -> Result<RtGrant, RtError> {
    validate_spec(name, spec)?;
    let applied = apply_to_current_thread(spec, &StageOptions::default());
    if !applied.refusals.is_empty() {
        let summary = applied.refusals.iter().map(|r| r.to_string()).collect::<Vec<_>>().join("; also ");
        if policy == RtPolicy::Require {
            return Err(RtError::Refused { thread: name.to_string(), summary, errno: applied.refusals[0].errno });
        }
        tracing::warn!(thread = name, "running best-effort: {summary}");
    }
    Ok(applied.grant)
}

/// SCHED_FIFO at `priority` for the calling helper thread (the Modbus server
/// that stands for the PLC, the register observer) when the system allows it,
/// unpinned; refused quietly: these threads are not the pipeline's.
pub fn prefer_realtime(name: &str, priority: i32) {
    let applied =
        apply_to_current_thread(&ThreadSpec { core: None, priority: Some(priority) }, &StageOptions::default());
    if !applied.refusals.is_empty() {
        tracing::debug!(thread = name, "stays SCHED_OTHER: {}", applied.refusals[0]);
    }
}

fn validate_spec(name: &str, spec: &ThreadSpec) -> Result<(), RtError> {
    if let Some(p) = spec.priority {
        if !(1..=99).contains(&p) {
            return Err(RtError::InvalidSpec {
                thread: name.to_string(),
                message: format!(
                    "priority = {p} is not a SCHED_FIFO priority: use 1..=99 (higher runs first), \
                     or leave `priority` out for SCHED_OTHER"
                ),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(core: Option<usize>, priority: Option<i32>) -> ThreadSpec {
        ThreadSpec { core, priority }
    }

    #[test]
    fn pinned_fifo_thread_gets_core_and_priority() {
        let t = spawn_stage("rt-test-fifo", &spec(Some(0), Some(10)), RtPolicy::Require, || {
            (current_affinity(), current_sched(), std::thread::current().name().map(String::from))
        })
        .expect("as root, pinning to core 0 with SCHED_FIFO 10 must be granted");
        let g = t.grant().clone();
        assert!(g.pinned && g.fifo && !g.degraded, "{g:?}");
        assert!(g.detail.contains("pinned to core 0") && g.detail.contains("SCHED_FIFO 10"), "{}", g.detail);
        assert!(g.tid > 0);
        let (aff, (pol, prio), name) = t.join().unwrap();
        assert_eq!(aff, Some(vec![0]), "affinity seen from inside the thread");
        assert_eq!(pol, libc::SCHED_FIFO, "policy seen from inside: {}", policy_name(pol));
        assert_eq!(prio, 10);
        assert_eq!(name.as_deref(), Some("rt-test-fifo"));
    }

    #[test]
    fn impossible_core_under_require_is_an_error_naming_thread_and_errno() {
        let ran = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let ran2 = ran.clone();
        let err = spawn_stage("capture", &spec(Some(999), None), RtPolicy::Require, move || {
            ran2.store(true, std::sync::atomic::Ordering::SeqCst)
        })
        .unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("thread 'capture'"), "{msg}");
        assert!(msg.contains("core 999"), "{msg}");
        assert!(msg.contains("sched_setaffinity") && msg.contains("EINVAL"), "{msg}");
        assert!(msg.contains("best_effort"), "says how to run anyway: {msg}");
        assert_eq!(err.errno(), Some(libc::EINVAL));
        assert!(!ran.load(std::sync::atomic::Ordering::SeqCst), "the body must not run under Require");
    }

    #[test]
    fn impossible_core_under_best_effort_runs_unpinned() {
        let t = spawn_stage("orb", &spec(Some(999), None), RtPolicy::BestEffort, || 7 * 6).unwrap();
        let g = t.grant().clone();
        assert!(!g.pinned && !g.fifo && g.degraded, "{g:?}");
        assert!(g.detail.contains("core 999 refused (EINVAL)"), "{}", g.detail);
        assert_eq!(t.join().unwrap(), 42);
    }

    #[test]
    fn huge_core_index_is_a_refusal_not_a_panic() {
        let t = spawn_stage("huge", &spec(Some(1 << 20), None), RtPolicy::BestEffort, || ()).unwrap();
        assert!(!t.grant().pinned && t.grant().degraded);
        t.join().unwrap();
    }

    #[test]
    fn no_priority_means_sched_other_even_when_spawned_from_fifo() {
        let outer = spawn_stage("rt-parent", &spec(None, Some(5)), RtPolicy::Require, || {
            let child = spawn_stage("rt-child", &spec(None, None), RtPolicy::Require, current_sched).unwrap();
            (child.grant().clone(), child.join().unwrap())
        })
        .unwrap();
        assert!(outer.grant().fifo);
        let (g, (pol, prio)) = outer.join().unwrap();
        assert_eq!((pol, prio), (libc::SCHED_OTHER, 0), "child got {} {prio}", policy_name(pol));
        assert!(!g.fifo && !g.degraded && g.detail.contains("SCHED_OTHER"), "{g:?}");
    }

    #[test]
    fn priority_out_of_range_is_a_config_error_under_both_policies() {
        for policy in [RtPolicy::Require, RtPolicy::BestEffort] {
            for p in [0, 100, -3] {
                let err = spawn_stage("pose", &spec(None, Some(p)), policy, || ()).unwrap_err();
                assert!(matches!(err, RtError::InvalidSpec { .. }), "{err}");
                let msg = err.to_string();
                assert!(msg.contains("thread 'pose'") && msg.contains(&format!("priority = {p}")), "{msg}");
            }
        }
    }

    #[test]
    fn stage_panic_is_reported_on_join() {
        let t =
            spawn_stage("boom", &ThreadSpec::default(), RtPolicy::BestEffort, || -> u32 { panic!("lost the camera") })
                .unwrap();
        let msg = t.join().unwrap_err().to_string();
        assert!(msg.contains("'boom'") && msg.contains("lost the camera"), "{msg}");
    }

    #[test]
    fn custom_stack_and_prefault_clamped() {
        let opts = StageOptions { stack_bytes: 256 << 10, prefault_stack_bytes: 1 << 20 };
        let t = spawn_stage_with("small", &ThreadSpec::default(), RtPolicy::Require, opts, || 1).unwrap();
        assert!(t.grant().detail.contains("stack 256 KiB, 192 KiB prefaulted"), "{}", t.grant().detail);
        assert_eq!(t.join().unwrap(), 1);
    }

    #[test]
    fn stage_cpu_time_readable_from_outside() {
        let (spun_tx, spun_rx) = mpsc::channel::<()>();
        let (done_tx, done_rx) = mpsc::channel::<()>();
        let t = spawn_stage("spin", &ThreadSpec::default(), RtPolicy::BestEffort, move || {
            let t0 = current_thread_cpu_time_ns();
            while current_thread_cpu_time_ns() - t0 < 10_000_000 {
                std::hint::spin_loop();
            }
            spun_tx.send(()).unwrap();
            let _ = done_rx.recv();
        })
        .unwrap();
        spun_rx.recv().unwrap();
        let c = t.cpu_time_ns().expect("cpu clock of a live thread");
        assert!(c >= 10_000_000, "stage spun 10 ms of CPU, its clock read from outside says {c} ns");
        done_tx.send(()).unwrap();
        t.join().unwrap();
    }

    #[test]
    fn config_shapes() {
        let s: ThreadSpec = serde_json::from_str(r#"{"core": 1, "priority": 80}"#).unwrap();
        assert_eq!(s, spec(Some(1), Some(80)));
        let s: ThreadSpec = serde_json::from_str("{}").unwrap();
        assert_eq!(s, ThreadSpec::default());
        let e = serde_json::from_str::<ThreadSpec>(r#"{"priorty": 80}"#).unwrap_err().to_string();
        assert!(e.contains("priorty"), "a typo in rt-config must not be ignored: {e}");
        let p: RtPolicy = serde_json::from_str(r#""best_effort""#).unwrap();
        assert_eq!(p, RtPolicy::BestEffort);
        let p: RtPolicy = serde_json::from_str(r#""require""#).unwrap();
        assert_eq!(p, RtPolicy::Require);
        assert_eq!(RtPolicy::default(), RtPolicy::BestEffort);
    }
}
