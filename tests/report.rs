//! Latency reports: the interval hand-over between real threads (and that it
//! allocates nothing on the stage side), the periodic reporter, and through
//! the binary: `demo --report`, `report`, `accept`, `check-system`. The
//! interval log is read back with the crate's reader and with HdrHistogram's
//! Java reference implementation (what HistogramLogAnalyzer uses); the plot
//! is rendered with rsvg-convert. Both peers are installed by
//! tests/peers/setup-peers.sh (tests/run.sh runs it); these tests never skip.

mod support;

use hdrhistogram::Histogram;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant, SystemTime};
use tiltcam::rt::clock::monotonic_ns;
use tiltcam::telemetry::hlog::{Hlog, HLOG_FILE};
use tiltcam::telemetry::interval::{interval_pair, stage_interval_pair};
use tiltcam::telemetry::new_histogram;
use tiltcam::telemetry::report::{Reporter, RunHistograms, Snapshot, StageHistograms, JSON_FILE, PLOT_FILE, TEXT_FILE};

// ---------------------------------------------------------------------------
// A global allocator that counts allocations made on threads that ask for it.
// ---------------------------------------------------------------------------

struct Counting;
thread_local! {
    static COUNT_THIS_THREAD: Cell<bool> = const { Cell::new(false) };
}
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

fn note() {
    if COUNT_THIS_THREAD.try_with(|c| c.get()).unwrap_or(false) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note();
        System.alloc(l)
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        note();
        System.alloc_zeroed(l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        note();
        System.realloc(p, l, n)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const HDR_JAR: &str = "/usr/share/java/hdrhistogram.jar";
const SETUP_HINT: &str = "run `bash tests/peers/setup-peers.sh` (tests/run.sh does)";

fn tmpdir(name: &str) -> PathBuf {
    support::fresh_dir(&format!("test-report-{name}"))
}

/// Per tag: (intervals, total count, max) as HdrHistogram's Java HistogramLogReader reads the log.
fn java_read(hlog: &Path) -> BTreeMap<String, (u64, u64, u64)> {
    assert!(Path::new(HDR_JAR).exists(), "{HDR_JAR} missing: {SETUP_HINT}");
    let script = support::repo_file("tests/peers/HlogCheck.java");
    let out = Command::new("java")
        .args(["-cp", HDR_JAR])
        .arg(&script)
        .arg(hlog)
        .output()
        .unwrap_or_else(|e| panic!("cannot run java: {e}; {SETUP_HINT}"));
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "Java HistogramLogReader failed on {}:\n{text}{}",
        hlog.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let mut m = BTreeMap::new();
    for l in text.lines().skip(1) {
        let mut it = l.split_whitespace();
        let tag = it.next().unwrap().to_string();
        let kv: BTreeMap<&str, u64> =
            it.map(|f| f.split_once('=').unwrap()).map(|(k, v)| (k, v.parse().unwrap())).collect();
        m.insert(tag, (kv["intervals"], kv["count"], kv["max"]));
    }
    m
}

// ---------------------------------------------------------------------------
// The interval hand-over and the reporter, with real threads
// ---------------------------------------------------------------------------

/// A stage thread records and polls 100 000 times while a reporter thread
/// keeps taking intervals: after warm-up the stage side makes no heap
/// allocation at all, and every value arrives exactly once.
#[test]
fn stage_side_of_the_interval_handover_does_not_allocate() {
    let (mut rec, col) = stage_interval_pair(monotonic_ns());
    let stop = Arc::new(AtomicBool::new(false));
    let stage = std::thread::spawn(move || {
        // warm-up: first record and first hand-over outside the counted window
        rec.data().service_us.saturating_record(1);
        let mut handed = 0u64;
        COUNT_THIS_THREAD.with(|c| c.set(true));
        for i in 0..100_000u64 {
            let d = rec.data();
            d.service_us.saturating_record(10 + i % 1000);
            d.wait_us.saturating_record(1 + i % 10);
            d.frames += 1;
            if rec.poll(monotonic_ns()) {
                handed += 1;
            }
            if i % 1000 == 0 {
                std::thread::sleep(Duration::from_micros(300));
            }
        }
        let in_loop = ALLOCATIONS.load(Ordering::Relaxed);
        // The counter does see this thread's allocations:
        let b = std::hint::black_box(Box::new([0u8; 64]));
        let after_box = ALLOCATIONS.load(Ordering::Relaxed);
        drop(b);
        COUNT_THIS_THREAD.with(|c| c.set(false));
        (rec, handed, in_loop, after_box)
    });
    let reporter = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut total = new_histogram();
            while !stop.load(Ordering::Acquire) {
                col.request_and_take(Duration::from_millis(20), |d, _, _| total.add(&d.service_us).unwrap());
                std::thread::sleep(Duration::from_millis(2));
            }
            col.take(|d, _, _| total.add(&d.service_us).unwrap());
            total
        })
    };
    let (mut rec, handed, in_loop, after_box) = stage.join().unwrap();
    stop.store(true, Ordering::Release);
    let mut total = reporter.join().unwrap();
    total.add(&rec.data().service_us).unwrap();
    assert_eq!(in_loop, 0, "the stage side allocated {in_loop} times in 100 000 record+poll rounds");
    assert_eq!(after_box, 1, "the counting allocator must count the stage thread's own allocations");
    assert!(handed >= 2, "the stage handed over only {handed} intervals while counted");
    assert_eq!(total.len(), 100_001);
}

/// Three "stages" (capture, orb, and the PLC writer's end to end) record for
/// ~0.8 s while the reporter writes a periodic report every 150 ms; the
/// final report then adds the rest. The interval log has several intervals
/// per tag and adds up exactly to the cumulative histograms, read by the
/// crate's reader and by the Java reference reader.
#[test]
fn reporter_writes_periodic_reports_and_a_final_one_that_adds_up() {
    let dir = tmpdir("periodic");
    let start_ns = monotonic_ns();
    let mut reporter = Reporter::create(&dir, SystemTime::now(), start_ns, Some(Duration::from_millis(150))).unwrap();
    let run_for = Duration::from_millis(800);
    let mut threads = Vec::new();
    for (name, base) in [("capture", 50u64), ("orb", 8000)] {
        let (mut rec, col) = stage_interval_pair(start_ns);
        reporter.add_stage(name, Some(col));
        threads.push(std::thread::spawn(move || {
            let (mut service, mut wait) = (new_histogram(), new_histogram());
            let t0 = Instant::now();
            let mut i = 0u64;
            while t0.elapsed() < run_for {
                let (s, w) = (base + i % 97, 3 + i % 5);
                service.saturating_record(s);
                wait.saturating_record(w);
                let d = rec.data();
                d.service_us.saturating_record(s);
                d.wait_us.saturating_record(w);
                d.frames += 1;
                rec.poll(monotonic_ns());
                i += 1;
                std::thread::sleep(Duration::from_millis(1));
            }
            StageHistograms { name: name.to_string(), service_us: service, wait_us: wait }
        }));
    }
    let (mut e2e_rec, e2e_col) = interval_pair(new_histogram(), new_histogram(), start_ns);
    reporter.set_e2e(e2e_col);
    let e2e_thread = std::thread::spawn(move || {
        let mut total = new_histogram();
        let t0 = Instant::now();
        let mut i = 0u64;
        while t0.elapsed() < run_for {
            total.saturating_record(12_000 + i % 3000);
            e2e_rec.data().saturating_record(12_000 + i % 3000);
            e2e_rec.poll(monotonic_ns());
            i += 1;
            std::thread::sleep(Duration::from_millis(2));
        }
        total
    });
    let snap = Snapshot { source: "reporter test".into(), ..Default::default() };
    let mut saw_periodic = false;
    while !threads.iter().all(|t| t.is_finished()) || !e2e_thread.is_finished() {
        if reporter.tick_if_due(monotonic_ns(), &snap).unwrap() && !saw_periodic {
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(dir.join(JSON_FILE)).unwrap()).unwrap();
            assert_eq!(v["complete"], false, "{v}");
            assert!(dir.join(TEXT_FILE).exists() && dir.join(PLOT_FILE).exists());
            saw_periodic = true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(reporter.ticks() >= 3, "only {} periodic reports in 0.8 s every 150 ms", reporter.ticks());
    let fin = RunHistograms {
        stages: threads.into_iter().map(|t| t.join().unwrap()).collect(),
        e2e_us: Some(e2e_thread.join().unwrap()),
        ..Default::default()
    };
    let meta = reporter.finish(monotonic_ns(), &snap, &fin).unwrap();
    assert!(meta.complete);
    assert_eq!(meta.stages["orb"].count, fin.stages[1].service_us.len());
    let log = Hlog::read(&dir.join(HLOG_FILE)).unwrap();
    let back = RunHistograms::from_hlog(&log).unwrap();
    for (a, b) in back.stages.iter().zip(&fin.stages) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.service_us, b.service_us, "{}: the log's intervals must add up to the final histogram", a.name);
        assert_eq!(a.wait_us, b.wait_us, "{}.wait", a.name);
    }
    assert_eq!(back.e2e_us, fin.e2e_us);
    let orb_intervals = log.intervals.iter().filter(|i| i.tag.as_deref() == Some("orb")).count();
    assert!(orb_intervals >= 3, "orb has {orb_intervals} intervals");
    // interval starts never go back in time, per tag
    let mut last: BTreeMap<String, Duration> = BTreeMap::new();
    for i in &log.intervals {
        let t = i.tag.clone().unwrap();
        assert!(last.get(&t).is_none_or(|l| *l <= i.start), "{t}: interval at {:?} after {:?}", i.start, last[&t]);
        last.insert(t, i.start);
    }
    let java = java_read(&dir.join(HLOG_FILE));
    assert_eq!(java["orb"], (orb_intervals as u64, fin.stages[1].service_us.len(), fin.stages[1].service_us.max()));
    assert_eq!(java["e2e"].1, fin.e2e_us.as_ref().unwrap().len());
    std::fs::remove_dir_all(&dir).ok();
}

/// The run's hand-over points and the report thread together, as the
/// appliance uses them: two stage threads and an end-to-end thread take
/// their recorders from one `RunIntervals` and record through
/// `record_wait` / `record_service` / `record` (no heap allocation on their
/// side, counted), while `LiveReport`'s own thread writes a report every
/// 100 ms with the accounting of the moment (frames in flight). `finish`
/// stops it and writes the final report: complete, exact, and the interval
/// log adds up to the cumulative histograms.
#[test]
fn live_report_thread_collects_from_the_run_intervals_and_finishes() {
    use tiltcam::messages::StageId;
    use tiltcam::telemetry::interval::RunIntervals;
    use tiltcam::telemetry::report::ReportPlan;
    use tiltcam::telemetry::FrameCounts;
    let dir = tmpdir("live");
    let intervals = Arc::new(RunIntervals::new(monotonic_ns()));
    let run_for = Duration::from_millis(700);
    let captured = Arc::new(AtomicU64::new(0));
    let measured = Arc::new(AtomicU64::new(0));
    let mut threads = Vec::new();
    for (stage, base) in [(StageId::Capture, 40u64), (StageId::Track, 600)] {
        let mut rec = intervals.take_stage_recorder(stage).unwrap();
        let (captured, measured) = (captured.clone(), measured.clone());
        threads.push(std::thread::spawn(move || {
            let (mut service, mut wait) = (new_histogram(), new_histogram());
            rec.record_service(base, monotonic_ns()); // warm-up, outside the counted window
            service.saturating_record(base);
            COUNT_THIS_THREAD.with(|c| c.set(true));
            let before = ALLOCATIONS.load(Ordering::Relaxed);
            let t0 = Instant::now();
            let mut i = 0u64;
            while t0.elapsed() < run_for {
                let (sv, w) = (base + i % 89, 2 + i % 7);
                service.saturating_record(sv);
                wait.saturating_record(w);
                rec.record_wait(w);
                rec.record_service(sv, monotonic_ns());
                if stage == StageId::Capture {
                    captured.fetch_add(1, Ordering::Relaxed);
                } else {
                    measured.fetch_add(1, Ordering::Relaxed);
                }
                i += 1;
                std::thread::sleep(Duration::from_micros(500));
            }
            let allocs = ALLOCATIONS.load(Ordering::Relaxed) - before;
            COUNT_THIS_THREAD.with(|c| c.set(false));
            (
                StageHistograms {
                    name: tiltcam::messages::StageId::ALL[stage].name().to_string(),
                    service_us: service,
                    wait_us: wait,
                },
                allocs,
            )
        }));
    }
    let mut e2e_rec = intervals.take_e2e_recorder().unwrap();
    let e2e_thread = std::thread::spawn(move || {
        let mut total = new_histogram();
        let t0 = Instant::now();
        let mut i = 0u64;
        while t0.elapsed() < run_for {
            total.saturating_record(1_500 + i % 400);
            e2e_rec.record(1_500 + i % 400, monotonic_ns());
            i += 1;
            std::thread::sleep(Duration::from_millis(1));
        }
        total
    });
    let plan = ReportPlan { dir: dir.clone(), every: Some(Duration::from_millis(100)) };
    let (c2, m2) = (captured.clone(), measured.clone());
    let stages = intervals.take_stage_collectors(&[StageId::Capture, StageId::Track]);
    let live =
        tiltcam::pipeline::report::start_live_report(&plan, stages, intervals.take_e2e_collector(), move || Snapshot {
            source: "live report test".into(),
            frames: FrameCounts {
                captured: c2.load(Ordering::Relaxed),
                measured: m2.load(Ordering::Relaxed).min(c2.load(Ordering::Relaxed)),
                ..Default::default()
            },
            ..Default::default()
        })
        .unwrap();
    // While the run goes on: periodic reports, marked as such.
    let t0 = Instant::now();
    let mut periodic = None;
    while t0.elapsed() < run_for && periodic.is_none() {
        std::thread::sleep(Duration::from_millis(20));
        if let Ok(text) = std::fs::read_to_string(dir.join(JSON_FILE)) {
            let v: serde_json::Value = serde_json::from_str(&text).unwrap();
            if v["stages"]["track"]["count"].as_u64().unwrap_or(0) > 0 {
                periodic = Some(v);
            }
        }
    }
    let v = periodic.expect("a periodic report while the stages ran");
    assert_eq!(v["complete"], false, "{v}");
    assert!(std::fs::read_to_string(dir.join(TEXT_FILE)).unwrap().contains("periodic"));
    let results: Vec<(StageHistograms, u64)> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    for (h, allocs) in &results {
        assert_eq!(*allocs, 0, "{}: the stage side allocated {allocs} times", h.name);
    }
    let fin = RunHistograms {
        stages: results.into_iter().map(|r| r.0).collect(),
        e2e_us: Some(e2e_thread.join().unwrap()),
        ..Default::default()
    };
    let n = captured.load(Ordering::Relaxed);
    let snap = Snapshot {
        source: "live report test".into(),
        frames: FrameCounts { captured: n, measured: n, ..Default::default() },
        ..Default::default()
    };
    let meta = live.finish(&snap, &fin).unwrap();
    assert!(meta.complete && meta.frames.accounting_exact, "{meta:?}");
    let log = Hlog::read(&dir.join(HLOG_FILE)).unwrap();
    let back = RunHistograms::from_hlog(&log).unwrap();
    for b in &fin.stages {
        let a = back.stages.iter().find(|a| a.name == b.name).unwrap();
        assert_eq!(a.service_us, b.service_us, "{}: the intervals add up to the final histogram", b.name);
        assert_eq!(a.wait_us, b.wait_us, "{}.wait", b.name);
        let k = log.intervals.iter().filter(|i| i.tag.as_deref() == Some(b.name.as_str())).count();
        assert!(k >= 3, "{}: {k} intervals in the log", b.name);
    }
    assert_eq!(back.e2e_us, fin.e2e_us);
    std::fs::remove_dir_all(&dir).ok();
}

/// rt-config/demo60.toml is demo.toml at 60 fps with a keyframe at least
/// every 2 s (keyframes under 1 % of frames: the p99 is a tracked frame's), and it loads.
#[test]
fn the_60_fps_demo_config_loads() {
    use tiltcam::app::config::AppConfig;
    let p = support::repo_file("rt-config/demo60.toml");
    let cfg = AppConfig::load(&p).unwrap();
    assert_eq!(cfg.source.fps, 60.0);
    assert!(cfg.tracking.enabled);
    assert_eq!(cfg.tracking.max_interval_frames, 120, "a keyframe at least every 2 s");
}

// ---------------------------------------------------------------------------
// Through the binary, on a real 3-second demo run
// ---------------------------------------------------------------------------

use support::tiltcam;

/// One `tiltcam demo --seconds 3 --every 0 --report DIR` for every test here.
fn demo_report() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tmpdir("demo");
        let out = tiltcam().args(["demo", "--seconds", "3", "--every", "0", "--report"]).arg(&dir).output().unwrap();
        assert!(
            out.status.success(),
            "demo --report failed:\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        dir
    })
}

fn json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join(JSON_FILE)).unwrap()).unwrap()
}

fn copy_report(name: &str) -> PathBuf {
    let d = tmpdir(name);
    for f in [JSON_FILE, TEXT_FILE, PLOT_FILE, HLOG_FILE] {
        std::fs::copy(demo_report().join(f), d.join(f)).unwrap();
    }
    d
}

#[test]
fn demo_report_has_every_file_and_the_documented_keys() {
    let dir = demo_report();
    let v = json(dir);
    let f = &v["frames"];
    let captured = f["captured"].as_u64().unwrap();
    let dropped: u64 = f["dropped"].as_object().unwrap().values().map(|x| x.as_u64().unwrap()).sum();
    assert!(captured > 30, "{v}");
    assert_eq!(captured, f["measured"].as_u64().unwrap() + dropped, "accounting");
    assert_eq!(v["complete"], true);
    assert!(v["best_effort"].is_boolean());
    for stage in ["capture", "undistort", "orb", "match", "pose"] {
        for k in ["p50_us", "p99_us", "p999_us", "max_us", "count"] {
            assert!(v["stages"][stage][k].is_u64(), "stages.{stage}.{k}: {v}");
        }
        assert!(v["stages"][stage]["count"].as_u64().unwrap() > 0, "stage {stage} measured nothing: {v}");
    }
    assert_eq!(v["stages"]["capture"]["count"].as_u64().unwrap(), captured);
    for k in ["p50_us", "p99_us", "p999_us", "max_us"] {
        assert!(v["e2e"][k].as_u64().unwrap() > 0, "e2e.{k}: {v}");
    }
    let p = |k: &str| v["e2e"][k].as_u64().unwrap();
    assert!(p("p50_us") <= p("p99_us") && p("p99_us") <= p("p999_us") && p("p999_us") <= p("max_us"));
    // the text report: a row per stage with count and six percentiles, and e2e
    let text = std::fs::read_to_string(dir.join(TEXT_FILE)).unwrap();
    for label in ["p50", "p90", "p99", "p99.9", "p99.99", "max", "accounting exact"] {
        assert!(text.contains(label), "{label} missing:\n{text}");
    }
    let e2e_row: Vec<u64> = text
        .lines()
        .find(|l| l.trim_start().starts_with("e2e "))
        .unwrap()
        .split_whitespace()
        .skip(1)
        .map(|x| x.parse().unwrap())
        .collect();
    assert_eq!(e2e_row, [p("count"), p("p50_us"), p("p90_us"), p("p99_us"), p("p999_us"), p("p9999_us"), p("max_us")]);
}

#[test]
fn demo_hlog_reads_back_with_the_crate_and_the_java_reader() {
    let dir = demo_report();
    let v = json(dir);
    let log = Hlog::read(&dir.join(HLOG_FILE)).unwrap();
    let merged = log.merged().unwrap();
    let java = java_read(&dir.join(HLOG_FILE));
    for (stage, s) in v["stages"].as_object().unwrap() {
        let count = s["count"].as_u64().unwrap();
        if count == 0 {
            continue;
        }
        let h: &Histogram<u64> = &merged[stage.as_str()];
        assert_eq!(h.len(), count, "{stage}");
        assert_eq!(h.value_at_quantile(0.99), s["p99_us"].as_u64().unwrap(), "{stage}");
        assert_eq!(java[stage.as_str()].1, count, "{stage}: Java reader count");
        assert_eq!(java[stage.as_str()].2, s["max_us"].as_u64().unwrap(), "{stage}: Java reader max");
        assert!(
            java.contains_key(&format!("{stage}.wait")) || stage == "capture",
            "{stage}.wait tag missing: {java:?}"
        );
    }
    assert_eq!(java["e2e"].1, v["e2e"]["count"].as_u64().unwrap());
    assert_eq!(java["e2e"].2, v["e2e"]["max_us"].as_u64().unwrap());
}

#[test]
fn report_command_renders_the_same_text_and_plot_again_and_the_plot_renders() {
    let dir = copy_report("rerender");
    let (text, svg) =
        (std::fs::read_to_string(dir.join(TEXT_FILE)).unwrap(), std::fs::read_to_string(dir.join(PLOT_FILE)).unwrap());
    std::fs::remove_file(dir.join(TEXT_FILE)).unwrap();
    std::fs::remove_file(dir.join(PLOT_FILE)).unwrap();
    let out = tiltcam().arg("report").arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8_lossy(&out.stdout), text);
    assert_eq!(std::fs::read_to_string(dir.join(TEXT_FILE)).unwrap(), text);
    assert_eq!(std::fs::read_to_string(dir.join(PLOT_FILE)).unwrap(), svg);
    // rsvg-convert renders it: a PNG of the SVG's size
    let png = dir.join("plot.png");
    let r = Command::new("rsvg-convert")
        .arg("-o")
        .arg(&png)
        .arg(dir.join(PLOT_FILE))
        .output()
        .unwrap_or_else(|e| panic!("rsvg-convert: {e}; {SETUP_HINT}"));
    assert!(r.status.success(), "rsvg-convert rejected the plot: {}", String::from_utf8_lossy(&r.stderr));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let (w, h) =
        (u32::from_be_bytes(bytes[16..20].try_into().unwrap()), u32::from_be_bytes(bytes[20..24].try_into().unwrap()));
    assert!(w >= 800 && h >= 400, "{w}x{h}");
    // a directory without a report is an error (exit 2), naming the file
    let empty = tmpdir("empty");
    let out = tiltcam().arg("report").arg(&empty).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("report.json"), "{}", String::from_utf8_lossy(&out.stderr));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&empty).ok();
}

#[test]
fn accept_passes_when_every_budget_holds_and_names_each_failure() {
    let dir = demo_report();
    let v = json(dir);
    let e2e_p99 = v["e2e"]["p99_us"].as_u64().unwrap();
    let orb_p99 = v["stages"]["orb"]["p99_us"].as_u64().unwrap();
    let dropped = v["frames"]["dropped"].as_object().unwrap().values().map(|x| x.as_u64().unwrap()).sum::<u64>();
    let accept = |args: &[String]| {
        let out = tiltcam().args(["accept", "--report"]).arg(dir).args(args).output().unwrap();
        (out.status.code(), String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr))
    };
    // budgets at the measured figures hold (limits are inclusive)
    let (code, text) = accept(&[
        "--max-e2e-p99-us".into(),
        e2e_p99.to_string(),
        "--max-stage-p99-us".into(),
        format!("orb={orb_p99}"),
        "--max-dropped".into(),
        dropped.to_string(),
    ]);
    assert_eq!(code, Some(0), "{text}");
    assert!(text.contains("ACCEPTED"), "{text}");
    // one below: each failing budget is named
    let (code, text) = accept(&[
        "--max-e2e-p99-us".into(),
        (e2e_p99 - 1).to_string(),
        "--max-stage-p99-us".into(),
        format!("orb={}", orb_p99 - 1),
        "--max-stage-p99-us".into(),
        "nosuchstage=5".into(),
    ]);
    assert_eq!(code, Some(1), "{text}");
    for name in [
        format!("e2e p99_us ≤ {}", e2e_p99 - 1),
        format!("stages.orb p99_us ≤ {}", orb_p99 - 1),
        "stages.nosuchstage".to_string(),
    ] {
        assert!(text.lines().any(|l| l.contains("FAIL") && l.contains(&name)), "{name} not named as failed:\n{text}");
    }
    assert!(text.contains("REJECTED: 3 of"), "{text}");
    // a budget file
    let b = tmpdir("budget");
    let file = b.join("budget.toml");
    std::fs::write(&file, format!("[e2e]\np99_us = {e2e_p99}\nmax_us = 60000000\n[stages.pose]\np99_us = 60000000\n[frames]\nmax_dropped = {dropped}\nmin_captured = 1\n")).unwrap();
    let (code, text) = accept(&["--budget".into(), file.display().to_string()]);
    assert_eq!(code, Some(0), "{text}");
    // the shipped example asks for 10 minutes of frames: a 3 s run fails it, by name
    let example = support::repo_file("rt-config/budget-example.toml");
    let (code, text) = accept(&["--budget".into(), example.display().to_string()]);
    assert_eq!(code, Some(1), "{text}");
    assert!(text.lines().any(|l| l.contains("FAIL") && l.contains("frames min_captured ≥ 36000")), "{text}");
    // a malformed budget file is an error (exit 2) naming file and line
    std::fs::write(&file, "[e2e]\np99_us = 10\np98_us = 3\n").unwrap();
    let (code, text) = accept(&["--budget".into(), file.display().to_string()]);
    assert_eq!(code, Some(2), "{text}");
    assert!(text.contains("budget.toml:3") && text.contains("p98_us"), "{text}");
    // no budget at all is an error, not an acceptance
    let (code, text) = accept(&[]);
    assert_eq!(code, Some(2), "{text}");
    std::fs::remove_dir_all(&b).ok();
}

#[test]
fn run_with_a_config_writes_the_report_too() {
    let dir = tmpdir("run");
    let report = dir.join("report");
    let cfg = support::repo_file("rt-config/demo.toml");
    let out = tiltcam()
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--seconds", "2", "--report"])
        .arg(&report)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v = json(&report);
    assert!(v["frames"]["captured"].as_u64().unwrap() > 0 && v["e2e"]["count"].as_u64().unwrap() > 0, "{v}");
    for f in [TEXT_FILE, PLOT_FILE, HLOG_FILE] {
        assert!(report.join(f).metadata().unwrap().len() > 100, "{f}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------------------
// check-system
// ---------------------------------------------------------------------------

#[test]
fn check_system_reports_the_facts_of_this_machine() {
    let out = tiltcam().args(["check-system", "--json"]).output().unwrap();
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    let checks = v["checks"].as_array().unwrap();
    let by_name = |n: &str| checks.iter().find(|c| c["name"] == n).unwrap_or_else(|| panic!("no {n} check: {v}"));
    for n in [
        "rt_scheduling",
        "rt_limits",
        "rt_throttling",
        "memlock",
        "shared_memory",
        "isolated_cores",
        "cpu_governor",
        "smt",
        "kernel",
        "v4l2",
    ] {
        let c = by_name(n);
        assert!(["ok", "warn", "fail"].contains(&c["verdict"].as_str().unwrap()), "{c}");
        assert!(!c["fact"].as_str().unwrap().is_empty(), "{c}");
        assert_eq!(c["advice"].as_str().unwrap().is_empty(), c["verdict"] == "ok", "advice exactly when not ok: {c}");
    }
    // exit 1 exactly when some check fails
    let any_fail = checks.iter().any(|c| c["verdict"] == "fail");
    assert_eq!(out.status.code(), Some(if any_fail { 1 } else { 0 }), "{v}");
    assert_eq!(
        v["verdict"],
        if any_fail {
            "fail"
        } else if checks.iter().any(|c| c["verdict"] == "warn") {
            "warn"
        } else {
            "ok"
        }
    );
    // the facts are this machine's
    let read = |p: &str| std::fs::read_to_string(p).map(|s| s.trim().to_string()).ok();
    assert_eq!(v["online_cpus"].as_str(), read("/sys/devices/system/cpu/online").as_deref());
    let runtime = read("/proc/sys/kernel/sched_rt_runtime_us").unwrap();
    let thr = by_name("rt_throttling")["fact"].as_str().unwrap().to_string();
    assert!(
        thr.contains(&runtime) || (runtime == "-1" && thr.contains("-1")),
        "{thr} vs sched_rt_runtime_us {runtime}"
    );
    let isolated = read("/sys/devices/system/cpu/isolated").unwrap_or_default();
    let iso = by_name("isolated_cores");
    assert_eq!(iso["verdict"] == "ok", !isolated.is_empty(), "{iso}");
    let governors = std::fs::read_dir("/sys/devices/system/cpu")
        .unwrap()
        .flatten()
        .filter(|e| e.path().join("cpufreq/scaling_governor").exists())
        .count();
    assert_eq!(by_name("cpu_governor")["fact"].as_str().unwrap().contains("no cpufreq interface"), governors == 0);
    let uname_v = String::from_utf8(Command::new("uname").arg("-v").output().unwrap().stdout).unwrap();
    assert!(v["kernel"].as_str().unwrap().contains(uname_v.trim()), "{} vs uname -v {uname_v}", v["kernel"]);
    let realtime = read("/sys/kernel/realtime").as_deref() == Some("1") || uname_v.contains("PREEMPT_RT");
    assert_eq!(by_name("kernel")["verdict"] == "ok", realtime);
    let videos = std::fs::read_dir("/dev")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("video"))
        .count();
    assert_eq!(v["v4l2_devices"].as_array().unwrap().len(), videos);
    // the probe thread's verdict agrees with a SCHED_FIFO request made here
    let here = {
        let param = libc::sched_param { sched_priority: 80 };
        std::thread::spawn(
            move || unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) } == 0,
        )
        .join()
        .unwrap()
    };
    assert_eq!(by_name("rt_scheduling")["verdict"] == "ok", here, "{}", by_name("rt_scheduling"));
    // the table form says the same
    let table = tiltcam().arg("check-system").output().unwrap();
    let t = String::from_utf8_lossy(&table.stdout);
    assert!(t.contains("rt_scheduling") && t.contains("verdict"), "{t}");
}
