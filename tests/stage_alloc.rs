//! The real threaded pipeline (stage threads, iceoryx2 links, tracking on)
//! in steady state, under a counting global allocator that counts per stage
//! thread (by the thread's name, read without allocating), over a window of
//! seconds after warm-up, with a re-reference in the warm-up so its handover
//! is warm too.
//!
//! What it found, and pins: tiltcam's own code allocates nothing per frame;
//! iceoryx2 0.10 allocates exactly one block of about 14 KB per sample
//! *loaned* (`Rc::new` of the sample's shared state in `SampleMutUninit::new`,
//! sample_mut_uninit.rs:327, via chunk_mut_shared_state.rs:102; 0.10.0 is
//! the newest release), freed on the same thread when the sample is sent.
//! Receiving allocates nothing. So every stage makes at most one allocation
//! per frame, and none beyond it: anything else that allocated in a stage
//! loop fails here.
//! OpenCV's C++ allocations go through malloc, not this allocator:
//! tests/opencv_alloc.rs counts those.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tiltcam::app::config::AppConfig;
use tiltcam::messages::{StageId, STAGE_COUNT};
use tiltcam::supervisor::dispatch::ReReference;

static COUNTS: [AtomicU64; STAGE_COUNT] = [const { AtomicU64::new(0) }; STAGE_COUNT];
/// The largest block each stage asked for, from the moment `WATCH_SIZES` is set.
static LARGEST: [AtomicU64; STAGE_COUNT] = [const { AtomicU64::new(0) }; STAGE_COUNT];
static WATCH_SIZES: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

struct PerStage;

/// Which stage this thread is, from its pthread name (no allocation).
fn stage_of_this_thread() -> Option<usize> {
    let mut buf = [0u8; 16];
    // SAFETY: a 16-byte buffer, as pthread_getname_np requires at most.
    let rc = unsafe { libc::pthread_getname_np(libc::pthread_self(), buf.as_mut_ptr().cast(), buf.len()) };
    if rc != 0 {
        return None;
    }
    let len = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    let name = &buf[..len];
    StageId::ALL.iter().position(|s| s.name().as_bytes() == name)
}

fn note(size: usize) {
    if let Some(s) = stage_of_this_thread() {
        COUNTS[s].fetch_add(1, Ordering::Relaxed);
        if WATCH_SIZES.load(Ordering::Relaxed) {
            LARGEST[s].fetch_max(size as u64, Ordering::Relaxed);
        }
    }
}

unsafe impl GlobalAlloc for PerStage {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note(l.size());
        System.alloc(l)
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        note(l.size());
        System.alloc_zeroed(l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        note(n);
        System.realloc(p, l, n)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
}

#[global_allocator]
static ALLOC: PerStage = PerStage;

fn counts() -> [u64; STAGE_COUNT] {
    std::array::from_fn(|i| COUNTS[i].load(Ordering::Relaxed))
}

#[test]
fn stage_loops_allocate_only_iceoryx2s_one_block_per_loaned_sample() {
    let cfg = AppConfig::parse(tiltcam::app::DEMO_CONFIG, Path::new("demo.toml")).unwrap();
    let (calibration, source, reference) = tiltcam::app::source::build_source(&cfg).unwrap();
    let cam = calibration.model;
    let spec = tiltcam::pipeline::PipelineSpec {
        instance: format!("test-stage-alloc-{}", std::process::id()),
        camera: cam,
        vision: cfg.vision(),
        threads: cfg.threads.clone(),
        rt_policy: cfg.rt.policy,
        budgets: cfg.budgets.budgets(),
    };
    let running = tiltcam::pipeline::start(&spec, source, Arc::new(reference), None).unwrap();
    let shared = running.shared().clone();
    // Warm-up: the first keyframes, tracking, and one re-reference (its handover and
    // the stages' first use of the new state happen here, not in the window).
    std::thread::sleep(Duration::from_secs(2));
    let ctl = running.references().clone();
    let job = std::thread::spawn(move || {
        tiltcam::pipeline::rereference::run(ReReference::Teach, &ctl, None, Default::default())
    });
    job.join().unwrap().expect("the re-reference of the warm-up");
    std::thread::sleep(Duration::from_secs(2));

    let (before, frames_before) = (counts(), shared.accounting.snapshot());
    WATCH_SIZES.store(true, Ordering::Relaxed);
    std::thread::sleep(Duration::from_secs(4));
    let (after, frames_after) = (counts(), shared.accounting.snapshot());
    let report = running.join().unwrap();

    let frames = frames_after.captured - frames_before.captured;
    let keyframes: u64 =
        report.stages.iter().find(|r| r.stage == StageId::Capture).map(|r| r.frames_by_kind[0]).unwrap_or(0);
    eprintln!("window: {frames} frames ({keyframes} keyframes over the whole run); {frames_after:?}");
    assert!(frames >= 60, "only {frames} frames in the 4 s window: the pipeline did not run");
    assert!(keyframes >= 4, "the window must see keyframes as well as tracked frames");
    let mut per_stage = Vec::new();
    for s in 0..STAGE_COUNT {
        per_stage.push(format!(
            "{} {} (largest {} B)",
            StageId::ALL[s].name(),
            after[s] - before[s],
            LARGEST[s].load(Ordering::Relaxed)
        ));
    }
    eprintln!("allocations in the window: {}", per_stage.join(", "));
    // The counter counts stage threads at all (their start-up allocates: ports, buffers).
    assert!(before.iter().sum::<u64>() > 0, "the allocator saw no stage thread: are they named as StageId::name?");
    // At most one per frame (each stage loans at most one sample per frame:
    // its output or a drop marker), a few frames' slack at the window's edges.
    for s in 0..STAGE_COUNT {
        let n = after[s] - before[s];
        assert!(
            n <= frames + 3,
            "the {} stage allocated {n} times in {frames} frames: more than iceoryx2's one per loaned sample",
            StageId::ALL[s].name()
        );
        let largest = LARGEST[s].load(Ordering::Relaxed);
        assert!(
            largest <= 16 * 1024,
            "the {} stage allocated a block of {largest} bytes: larger than iceoryx2's per-loan Rc (~14 KB)",
            StageId::ALL[s].name()
        );
    }
    // The stages that send on every frame do allocate (iceoryx2's loan): if this
    // fails, iceoryx2 stopped allocating per loan — update this test and docs/testing.md.
    assert!(after[0] - before[0] >= frames / 2, "capture: {} allocations in {frames} frames", after[0] - before[0]);
}
