//! Running the appliance: build the source and the reference, start the
//! pipeline and the PLC writer (and the built-in PLC simulator when asked),
//! watch the measurements, and sum everything up at the end.

use super::config::{AppConfig, PlcMode, SourceKind};
use crate::camera::CameraModel;
use crate::measure::reference::synthetic_reference;
use crate::messages::Measurement;
use crate::messages::StageId;
use crate::pipeline::{self, PipelineSpec};
use crate::plc::client::{PlcClientConfig, PlcWriter, WriterShared, WriterStats};
use crate::plc::registers::{decode, DecodedBlock};
use crate::plc::server::PlcSimulator;
use crate::reference::ReferenceKeyframe;
use crate::rt::clock::monotonic_ns;
use crate::source::synthetic::profile::TiltProfile;
use crate::source::synthetic::render::Renderer;
use crate::source::synthetic::{SceneConfig, SyntheticOptions, SyntheticSource};
use crate::source::FrameSource;
use crate::telemetry::{Axes, ErrorStats, Percentiles};
use anyhow::{anyhow, bail, Context, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// How a run is watched and bounded.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    pub seconds: Option<f64>,
    /// Print a live row every N measurements (0: none).
    pub every: u64,
    /// Send to this PLC (client mode) instead of what the config says.
    pub plc_override: Option<SocketAddr>,
    /// Name space for the shared-memory links (unique per process by default).
    pub instance: Option<String>,
    /// Also serve the registers (server mode) on this address, for a PLC that polls.
    pub serve: Option<SocketAddr>,
    /// Inject these faults while running, and report on each (`--inject-faults`).
    pub faults: Option<crate::faults::FaultPlan>,
    /// Listen for `tiltcam ctl` here (instead of `[control] socket`).
    pub control: Option<std::path::PathBuf>,
    /// `--report DIR`: latency reports periodically while running and at the end.
    pub report: Option<crate::telemetry::report::ReportPlan>,
}

/// `tiltcam ctl status`: the reference epoch and the newest measurement.
fn status_line(shared: &crate::stages::Shared, m: Option<&Measurement>) -> String {
    let epoch = shared.control.reference_epoch.load(Ordering::Acquire);
    match m {
        None => format!("reference epoch {epoch}; no measurement yet"),
        Some(m) if m.is_valid() => format!(
            "reference epoch {epoch}; frame {} tilt x {:+.4}° y {:+.4}° (σ {:.4}° / {:.4}°), valid",
            m.seq, m.tilt_x_deg, m.tilt_y_deg, m.sigma_x_deg, m.sigma_y_deg
        ),
        Some(m) => format!("reference epoch {epoch}; frame {} invalid ({})", m.seq, m.reason().name()),
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct StageSummary {
    pub p50_us: u64,
    pub p99_us: u64,
    pub p999_us: u64,
    pub max_us: u64,
    pub count: u64,
    pub wait_p99_us: u64,
    /// The thread's CPU over the run, and its mean per frame of each kind it handled (µs).
    pub cpu_ms: f64,
    pub cpu_us_per_keyframe: f64,
    pub cpu_us_per_tracked: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PlcSummary {
    pub mode: String,
    pub addr: String,
    pub writes: u64,
    pub measurements_sent: u64,
    pub superseded: u64,
    pub timeouts: u64,
    pub errors: u64,
    pub reconnects: u64,
    pub last_heartbeat: u16,
    /// What the PLC (simulator) holds at the end, decoded.
    pub received: Option<ReceivedBlock>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ReceivedBlock {
    pub writes_received: u64,
    pub heartbeat: u16,
    pub frame_seq: u32,
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    pub valid: bool,
}

/// The run's summary (`tiltcam demo --json`).
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub source: String,
    pub seconds: f64,
    pub frames: crate::telemetry::FrameCounts,
    pub source_skipped: u64,
    pub valid_with_truth: u64,
    pub rms_deg: Axes,
    pub max_abs_deg: Axes,
    pub mean_abs_deg: Axes,
    pub valid_but_wrong: u64,
    /// Capture → registers acknowledged by the PLC, µs.
    pub e2e_us: Percentiles,
    /// Capture → pose stage done, µs.
    pub pipeline_us: Percentiles,
    pub fps: f64,
    pub best_effort: bool,
    pub rt_grants: BTreeMap<String, String>,
    pub stages: BTreeMap<String, StageSummary>,
    /// Thread CPU per frame of all pipeline stage threads (see `CpuPerFrame`).
    pub cpu_ms_per_frame: CpuPerFrame,
    /// Tracking between keyframes on (`[tracking] enabled`; `--no-tracking` turns it off).
    pub tracking: bool,
    /// Keyframes the match stage matched, and those matched near a prior
    /// pose (the last measurement's; `[matching] prior_radius_px`).
    pub keyframes_matched: u64,
    pub keyframes_matched_near_prior: u64,
    /// Frames by kind: the capture stage's decision, and the measurements (valid or not) of each kind.
    pub frame_kinds: BTreeMap<String, KindSummary>,
    pub plc: Option<PlcSummary>,
    /// Alarms the watchdog raised during the run (when, and when they cleared).
    pub supervisor: crate::supervisor::SupervisorStats,
    /// Server mode: blocks published for polling PLCs, commands received.
    pub served_blocks: Option<u64>,
    /// `--inject-faults`: every fault, when the registers showed it and its recovery.
    pub faults: Option<crate::faults::campaign::CampaignReport>,
    /// Every re-reference asked for during the run, and how it went.
    pub rereferences: Vec<super::rereference::Record>,
    /// Valid measurements against a re-referenced level: not compared with
    /// the synthetic truth (which stays against the scene's level).
    pub valid_after_rereference: u64,
    /// The raw histograms, for the latency report (`--report DIR`); not in the JSON summary.
    #[serde(skip)]
    pub histograms: crate::telemetry::report::RunHistograms,
}

/// Thread CPU time per frame, ms.
#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct CpuPerFrame {
    /// Every stage thread's CPU over the whole run (idle loops included) / captured frames.
    pub mean: f64,
    /// The stage work attributed to each kind / frames of that kind (means).
    pub keyframe: f64,
    pub tracked: f64,
    /// Per measured frame, the CPU its stages spent on it (`FrameHeader::cpu_ns`):
    /// median and p99 by kind. What a frame costs, unmoved by a few slow ones.
    pub keyframe_median: f64,
    pub keyframe_p99: f64,
    pub tracked_median: f64,
    pub tracked_p99: f64,
}

/// One frame kind (keyframe / tracked) in the summary.
#[derive(Debug, Clone, Serialize, Default)]
pub struct KindSummary {
    /// Frames the capture stage made of this kind.
    pub captured: u64,
    /// Measurements of this kind published (valid or not), and the valid ones.
    pub measurements: u64,
    pub valid: u64,
    pub rms_deg: Axes,
    pub max_abs_deg: Axes,
    /// Capture → pose stage done, µs.
    pub pipeline_us: Percentiles,
    /// Mean stage CPU per frame of this kind, and the median per measured frame.
    pub cpu_ms_per_frame: f64,
    pub cpu_ms_median: f64,
}

/// Per-kind accumulators of the run's measurements.
struct KindStats {
    errors: ErrorStats,
    latency: hdrhistogram::Histogram<u64>,
    measurements: u64,
    valid: u64,
}

impl KindStats {
    fn new() -> Self {
        KindStats {
            errors: ErrorStats::default(),
            latency: crate::telemetry::new_histogram(),
            measurements: 0,
            valid: 0,
        }
    }
    fn add(&mut self, m: &Measurement, against_truth: bool) {
        self.measurements += 1;
        self.latency.saturating_record(m.t_measured_ns.saturating_sub(m.t_capture_ns) / 1000);
        if m.is_valid() {
            self.valid += 1;
            if m.truth.known == 1 && against_truth {
                self.errors.add(m.tilt_x_deg - m.truth.tilt_x_deg, m.tilt_y_deg - m.truth.tilt_y_deg);
            }
        }
    }
}

fn print_row(m: &Measurement, e2e_us: Option<u32>) {
    let t = m.truth;
    println!(
        "{:>7} {:>8.3} {:>8.3}  {:>8.3} {:>8.3}  {:>7.3} {:>7.3}  {:>6} {:>5} {:>7}",
        m.seq,
        t.tilt_x_deg,
        t.tilt_y_deg,
        m.tilt_x_deg,
        m.tilt_y_deg,
        m.tilt_x_deg - t.tilt_x_deg,
        m.tilt_y_deg - t.tilt_y_deg,
        if m.is_valid() { "yes" } else { m.reason().name() },
        m.inliers,
        e2e_us.map(|u| format!("{:.2}", u as f64 / 1000.0)).unwrap_or_else(|| "-".into())
    );
}

/// Set by SIGINT/SIGTERM: stop cleanly, still print the summary.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

fn profile_named(name: &str) -> Result<TiltProfile> {
    let usage = || {
        anyhow!("source.profile = {name:?}: use \"demo\", \"level\" or \"constant:X,Y\" (a platform held at tilt X, Y degrees)")
    };
    match name {
        "demo" => Ok(TiltProfile::demo()),
        "level" => Ok(TiltProfile::static_level()),
        other => {
            let (x, y) = other.strip_prefix("constant:").and_then(|xy| xy.split_once(',')).ok_or_else(usage)?;
            let (x, y): (f64, f64) = (x.trim().parse().map_err(|_| usage())?, y.trim().parse().map_err(|_| usage())?);
            if x.abs() > 15.0 || y.abs() > 15.0 {
                bail!("source.profile = {name:?}: the synthetic cell renders tilts up to 15°");
            }
            Ok(TiltProfile::constant(crate::geometry::tilt::Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: 0.0 }))
        }
    }
}

/// The run's measurements, summed up as they come (the main loop and the
/// final drain alike). Errors against the synthetic truth count only for
/// the first reference: after a re-reference the level is wherever the
/// platform was, and the truth is still against the scene's level.
struct Tally {
    errors: ErrorStats,
    valid_but_wrong: u64,
    pipeline_us: hdrhistogram::Histogram<u64>,
    kinds: [KindStats; 2],
    /// Valid measurements against a later reference (not compared with the truth).
    after_rereference: u64,
}

impl Tally {
    fn new() -> Self {
        Tally {
            errors: ErrorStats::default(),
            valid_but_wrong: 0,
            pipeline_us: crate::telemetry::new_histogram(),
            kinds: [KindStats::new(), KindStats::new()],
            after_rereference: 0,
        }
    }

    fn note(&mut self, m: &Measurement) {
        self.pipeline_us.saturating_record(m.t_measured_ns.saturating_sub(m.t_capture_ns) / 1000);
        let first_reference = m.ref_epoch <= 1;
        self.kinds[(m.kind as usize).min(1)].add(m, first_reference);
        if !m.is_valid() {
            return;
        }
        if !first_reference {
            self.after_rereference += 1;
            return;
        }
        let t = m.truth;
        if t.known == 1 {
            let (ex, ey) = (m.tilt_x_deg - t.tilt_x_deg, m.tilt_y_deg - t.tilt_y_deg);
            self.errors.add(ex, ey);
            if ex.abs() > 0.5 || ey.abs() > 0.5 || t.expect_invalid == 1 {
                self.valid_but_wrong += 1;
            }
        }
    }
}

/// The source and the reference keyframe it is measured against.
pub fn build_source(cfg: &AppConfig) -> Result<(CameraModel, Box<dyn FrameSource>, ReferenceKeyframe)> {
    let vision = cfg.vision();
    match cfg.source.kind {
        SourceKind::Synthetic => {
            let cam = cfg.camera_model()?;
            let scene = SceneConfig::default();
            let renderer = Arc::new(Renderer::new(&cam, &scene));
            // The commissioned reference when one is given, else the cell's level image.
            let reference = match super::commission::commissioned_reference(cfg, &cam)? {
                Some(r) => r,
                None => synthetic_reference(&renderer, &vision.orb)?,
            };
            let opts = SyntheticOptions {
                fps: cfg.source.fps,
                noise_sigma: cfg.source.noise,
                seed: cfg.source.seed,
                ..Default::default()
            };
            let src = SyntheticSource::with_renderer(renderer, profile_named(&cfg.source.profile)?, opts)
                .map_err(|e| anyhow!("{e}"))?;
            Ok((cam, Box::new(src), reference))
        }
        SourceKind::Replay => {
            let dir = cfg.resolve(cfg.source.dir.as_ref().expect("checked at load"));
            // A recording measured against the commissioned reference, when one is given.
            super::replay::open(&dir, cfg.source.fps, cfg.source.looping, &vision.orb, |cam| {
                super::commission::commissioned_reference(cfg, cam)
            })
        }
        SourceKind::V4l2 => super::commission::v4l2_source(cfg),
    }
}

struct PlcSetup {
    mode: String,
    sim: Option<PlcSimulator>,
    client: Option<PlcClientConfig>,
}

/// Writer settings when rt-config has no `[plc.client]`: the defaults, with
/// the timing tied to the camera — a block at least every frame period, and a
/// measurement older than three periods goes out invalid (never stale as fresh).
fn default_client(addr: SocketAddr, fps: f64) -> PlcClientConfig {
    let period = Duration::from_secs_f64(1.0 / fps);
    PlcClientConfig { max_quiet_period: period, stale_after: period * 3, ..PlcClientConfig::new(addr) }
}

fn plc_setup(cfg: &AppConfig, opts: &RunOptions) -> Result<PlcSetup> {
    if let Some(addr) = opts.plc_override {
        let mut c = cfg.plc.client.clone().unwrap_or_else(|| default_client(addr, cfg.source.fps));
        c.addr = addr;
        return Ok(PlcSetup { mode: "client".into(), sim: None, client: Some(c) });
    }
    match cfg.plc.mode {
        PlcMode::Off => Ok(PlcSetup { mode: "off".into(), sim: None, client: None }),
        PlcMode::Client => Ok(PlcSetup { mode: "client".into(), sim: None, client: cfg.plc.client.clone() }),
        PlcMode::Simulator => {
            let sim = PlcSimulator::start("127.0.0.1:0").context("starting the built-in PLC simulator on loopback")?;
            let mut c = cfg.plc.client.clone().unwrap_or_else(|| default_client(sim.local_addr(), cfg.source.fps));
            c.addr = sim.local_addr();
            Ok(PlcSetup { mode: "simulator".into(), sim: Some(sim), client: Some(c) })
        }
    }
}

/// Run the appliance until `seconds` pass, the source ends, or Ctrl-C.
pub fn run_appliance(cfg: &AppConfig, opts: &RunOptions) -> Result<Summary> {
    install_signal_handlers();
    let (cam, source, reference) = build_source(cfg)?;
    // Fault injection wraps the camera (the other faults act on the running parts).
    let fault_switch = Arc::new(crate::faults::FaultSwitch::default());
    let source: Box<dyn FrameSource> = match &opts.faults {
        Some(_) => Box::new(crate::faults::source::FaultySource::new(source, fault_switch.clone())),
        None => source,
    };
    let source_name = source.describe();
    let reference = Arc::new(reference);
    eprintln!("tiltcam: {source_name}; reference keyframe: {} platform features", reference.len());
    let locked = if cfg.rt.lock_memory {
        crate::rt::memory::lock_memory(cfg.rt.policy).map_err(|e| anyhow!("{e}"))?
    } else {
        false
    };
    let mut plc = plc_setup(cfg, opts)?;

    let spec = PipelineSpec {
        instance: opts.instance.clone().unwrap_or_else(|| format!("p{}", std::process::id())),
        camera: cam,
        vision: cfg.vision(),
        threads: cfg.threads.clone(),
        rt_policy: cfg.rt.policy,
        budgets: cfg.budgets.budgets(),
    };
    let (tap_tx, tap_rx) = crossbeam::channel::bounded::<Measurement>(1024);
    let running = pipeline::start(&spec, source, reference, Some(tap_tx))?;

    let writer_shared = WriterShared::new();
    let writer_stop = Arc::new(AtomicBool::new(false));
    let writer_grant = Arc::new(std::sync::Mutex::new(None));
    if opts.report.is_some() {
        if let Some(r) = running.shared().intervals.take_e2e_recorder() {
            writer_shared.set_e2e_interval(r);
        }
    }
    let writer = match &plc.client {
        Some(c) => {
            let (ts, pol, g) = (cfg.threads.plc_writer.clone(), cfg.rt.policy, writer_grant.clone());
            Some(
                PlcWriter::spawn_with(
                    c.clone(),
                    running.shared().handoffs.latest.clone(),
                    writer_shared.clone(),
                    writer_stop.clone(),
                    move || {
                        *g.lock().unwrap() = Some(crate::rt::thread::apply_current("plc_writer", &ts, pol));
                    },
                )
                .context("starting the PLC writer")?,
            )
        }
        None => None,
    };

    // Periodic latency reports (`--report DIR`): the stages hand their interval
    // histograms to a report thread of its own (no file I/O on a stage thread).
    let live_report = match &opts.report {
        Some(plan) => {
            use crate::messages::*;
            let mut stages = vec![StageId::Capture, StageId::Undistort, StageId::Orb, StageId::Match, StageId::Pose];
            if cfg.vision().tracking.enabled {
                stages.push(StageId::Track);
            }
            let sh = running.shared().clone();
            let e2e = if plc.client.is_some() { sh.intervals.take_e2e_collector() } else { None };
            let grants: Vec<(String, crate::rt::thread::RtGrant)> = running.grants();
            let best_effort = grants.iter().any(|(_, g)| g.degraded) || (cfg.rt.lock_memory && !locked);
            let rt_grants: BTreeMap<String, String> = grants.into_iter().map(|(n, g)| (n, g.detail)).collect();
            let source = source_name.clone();
            let stage_collectors = sh.intervals.take_stage_collectors(&stages);
            Some(super::report_cmd::start_live_report(plan, stage_collectors, e2e, move || {
                crate::telemetry::report::Snapshot {
                    source: source.clone(),
                    frames: sh.accounting.snapshot(),
                    best_effort,
                    rt_grants: rt_grants.clone(),
                }
            })?)
        }
        None => None,
    };

    // Server mode: the PLC's MB_CLIENT polls tiltcam (rt-config [plc.server] or --serve).
    let server_cfg = match (opts.serve, &cfg.plc.server) {
        (Some(addr), c) => {
            Some(crate::plc::server::PlcServerConfig { bind: addr.to_string(), ..c.clone().unwrap_or_default() })
        }
        (None, c) => c.clone(),
    };
    let server_mode = match server_cfg {
        Some(sc) => {
            let mut serve_cfg = crate::plc::serve::ServeConfig::new(sc);
            if let Some(c) = &plc.client {
                serve_cfg.map = c.map;
                serve_cfg.stale_after = c.stale_after;
            }
            let sm = crate::plc::serve::ServerMode::start(
                serve_cfg,
                running.shared().handoffs.latest.clone(),
                writer_shared.clone(),
            )
            .context("starting server mode")?;
            eprintln!("tiltcam: serving the registers (Modbus TCP server mode) on {}", sm.local_addr());
            Some(sm)
        }
        None => None,
    };

    // The supervisor: watchdog over the stages and the camera, alarms to the PLC.
    let supervisor_stop = Arc::new(AtomicBool::new(false));
    let supervisor = {
        use crate::messages::*;
        let mut watched = [false; STAGE_COUNT];
        for s in [StageId::Capture, StageId::Undistort, StageId::Orb, StageId::Match, StageId::Pose] {
            watched[s] = true;
        }
        watched[StageId::Track] = cfg.vision().tracking.enabled;
        let spec = crate::supervisor::SupervisorSpec {
            frame_period_ns: (1e9 / cfg.source.fps) as u64,
            base_status: 0,
            thread: cfg.threads.supervisor.clone(),
            rt_policy: cfg.rt.policy,
        };
        crate::supervisor::spawn(
            spec,
            running.shared().health.clone(),
            running.shared().accounting.clone(),
            running.shared().alarms.clone(),
            writer_shared.clone(),
            supervisor_stop.clone(),
            watched,
        )
        .context("starting the supervisor")?
    };

    // Fault injection: the register observer reads what the PLC sees; the
    // campaign takes the simulator (to take it away and bring it back).
    let mut faults = match &opts.faults {
        Some(plan) => {
            let (addr, map) = match (&plc.client, &server_mode) {
                (Some(c), _) => (c.addr, c.map),
                (None, Some(sm)) => (sm.local_addr(), plc.client.as_ref().map(|c| c.map).unwrap_or_default()),
                (None, None) => bail!(
                    "--inject-faults needs a PLC link to watch: plc.mode = \"simulator\" or \"client\", or --serve"
                ),
            };
            let observer = crate::faults::observer::Observer::spawn(addr, map, Duration::from_millis(2))
                .context("starting the register observer")?;
            let setup = crate::faults::campaign::CampaignSetup {
                plan: plan.clone(),
                switch: fault_switch.clone(),
                shared: running.shared().clone(),
                sim: plc.sim.take(),
                frame_period_ns: (1e9 / cfg.source.fps) as u64,
                run_ends_ns: opts.seconds.map(|s| monotonic_ns() + (s * 1e9) as u64),
            };
            Some((crate::faults::campaign::Campaign::start(setup).context("starting the fault injector")?, observer))
        }
        None => None,
    };

    // Re-reference (PLC command 1, `tiltcam ctl re-reference`) and the control socket.
    let reference_file = cfg.reference.file.as_ref().map(|f| cfg.resolve(f));
    let mut rereference =
        super::rereference::Desk::new(running.references().clone(), writer_shared.clone(), reference_file);
    let control = match opts.control.clone().or_else(|| cfg.control.socket.clone().map(|p| cfg.resolve(&p))) {
        Some(path) => match super::control::ControlSocket::bind(&path) {
            Ok(c) => {
                eprintln!(
                    "tiltcam: control socket {} (tiltcam ctl --socket {} re-reference | force-keyframe | status)",
                    path.display(),
                    path.display()
                );
                Some(c)
            }
            Err(e) => {
                eprintln!("tiltcam: warning: no control socket: {e:#}");
                None
            }
        },
        None => None,
    };

    let t_start = monotonic_ns();
    let deadline = opts.seconds.map(|s| t_start + (s * 1e9) as u64);
    let mut tally = Tally::new();
    let mut seen = 0u64;
    let mut pending_row: Option<Measurement> = None;
    if opts.every > 0 {
        println!(
            "{:>7} {:>8} {:>8}  {:>8} {:>8}  {:>7} {:>7}  {:>6} {:>5} {:>7}",
            "seq", "true_x", "true_y", "meas_x", "meas_y", "err_x", "err_y", "valid", "inl", "e2e_ms"
        );
    }
    loop {
        let now = monotonic_ns();
        if INTERRUPTED.load(Ordering::SeqCst) || deadline.is_some_and(|d| now >= d) || running.capture_done() {
            break;
        }
        // PLC commands. 3 forces a keyframe (the capture stage takes the flag
        // on its next frame); 2 acknowledges alarms (the watchdog's clear by
        // themselves when the fault does; a failed re-reference's alarm 43
        // stays until acknowledged); 1 re-references: the writer shows BUSY
        // until the job answers. Any other value is refused and logged, never acted on.
        if let Some(cmd) = writer_shared.take_command() {
            use crate::plc::registers::{
                COMMAND_ACK_ALARMS, COMMAND_FORCE_KEYFRAME, COMMAND_RESULT_DONE, COMMAND_RESULT_REFUSED,
                COMMAND_RE_REFERENCE,
            };
            match cmd {
                COMMAND_FORCE_KEYFRAME => {
                    running.shared().control.force_keyframe();
                    writer_shared.complete_command(COMMAND_RESULT_DONE);
                }
                COMMAND_ACK_ALARMS => {
                    // The latched alarm goes, in the next block if it is the one shown.
                    let latched = running.shared().alarms.current();
                    running.shared().alarms.acknowledge();
                    if latched != crate::messages::AlarmCode::None && writer_shared.alarm() == latched {
                        writer_shared.set_alarm(crate::messages::AlarmCode::None);
                    }
                    writer_shared.complete_command(COMMAND_RESULT_DONE);
                }
                COMMAND_RE_REFERENCE => {
                    rereference.ask(super::rereference::Asker::Plc, super::rereference::Request::Teach)
                }
                other => {
                    tracing::warn!(command = other, "PLC command refused (unknown)");
                    writer_shared.complete_command(COMMAND_RESULT_REFUSED);
                }
            }
        }
        if let Some(p) = control.as_ref().and_then(|c| c.try_next()) {
            use super::control::ControlRequest;
            match p.request {
                ControlRequest::ReReference { reload } => {
                    let what =
                        if reload { super::rereference::Request::Reload } else { super::rereference::Request::Teach };
                    rereference.ask(super::rereference::Asker::Socket(p), what);
                }
                ControlRequest::ForceKeyframe => {
                    running.shared().control.force_keyframe();
                    p.answer(Ok("the next frame is a keyframe".into()));
                }
                ControlRequest::Status => {
                    let m = running.shared().handoffs.latest.newer_than(0).map(|(_, m)| m);
                    p.answer(Ok(status_line(running.shared(), m.as_ref())));
                }
            }
        }
        rereference.poll();
        let Ok(m) = tap_rx.recv_timeout(Duration::from_millis(50)) else { continue };
        seen += 1;
        if let Some((c, _)) = &mut faults {
            c.note_measurement(&m);
        }
        tally.note(&m);
        if opts.every > 0 && (seen - 1).is_multiple_of(opts.every) {
            if let Some(p) = pending_row.take() {
                print_row(&p, None);
            }
            pending_row = Some(m);
        }
        // A row waits until the PLC acknowledged its measurement, so it can show the true end-to-end latency.
        if let Some(p) = pending_row {
            let (seq, e2e_us) = writer_shared.counters().last_acked;
            if seq >= p.seq || plc.client.is_none() {
                print_row(&p, (seq == p.seq).then_some(e2e_us));
                pending_row = None;
            }
        }
    }
    // The campaign ends first (clearing any fault in force), then the supervisor: the end of the run is not a camera fault.
    let mut tail: Vec<Measurement> = Vec::new();
    let fault_report = match faults.take() {
        Some((mut campaign, observer)) => {
            tail.extend(tap_rx.try_iter());
            tail.iter().for_each(|m| campaign.note_measurement(m));
            let seen = observer.finish();
            let end = campaign.finish(&seen);
            plc.sim = end.sim;
            Some(end.report)
        }
        None => None,
    };
    supervisor_stop.store(true, Ordering::SeqCst);
    let supervisor_stats = supervisor.join().map_err(|_| anyhow!("the supervisor thread panicked"))?;
    let report = running.join()?;
    let elapsed_s = (monotonic_ns() - t_start) as f64 / 1e9;
    let serve_stats = server_mode.map(|s| s.stop());
    // Measurements still in the tap after the pipeline drained.
    for m in tail.into_iter().chain(tap_rx.try_iter()) {
        tally.note(&m);
    }
    let rereferences = rereference.finish();
    let Tally { errors, valid_but_wrong, pipeline_us, kinds, after_rereference } = tally;
    // Let the writer put the last measurement on the wire, then stop it.
    std::thread::sleep(Duration::from_millis(50));
    writer_stop.store(true, Ordering::SeqCst);
    let writer_stats: Option<WriterStats> = match writer {
        Some(h) => Some(h.join().map_err(|_| anyhow!("the PLC writer thread panicked"))?),
        None => None,
    };
    let mut grants: BTreeMap<String, String> =
        report.grants.iter().map(|(n, g)| (n.clone(), g.detail.clone())).collect();
    let mut best_effort = report.best_effort || (cfg.rt.lock_memory && !locked);
    if let Some(g) = writer_grant.lock().unwrap().take() {
        match g {
            Ok(g) => {
                best_effort |= g.degraded;
                grants.insert("plc_writer".into(), g.detail);
            }
            Err(e) => bail!("{e}"),
        }
    }
    if cfg.rt.lock_memory {
        grants.insert(
            "memory".into(),
            if locked { "mlockall granted".into() } else { "mlockall refused: running best-effort".into() },
        );
    }

    let received = plc.sim.as_ref().map(|sim| -> Result<ReceivedBlock> {
        let words = sim.snapshot();
        let b: DecodedBlock = decode(&words, plc.client.as_ref().map(|c| c.map.word_order).unwrap_or_default())
            .map_err(|e| anyhow!("the PLC simulator holds a block that does not decode: {e:?}"))?;
        Ok(ReceivedBlock {
            writes_received: sim.writes_received(),
            heartbeat: b.heartbeat,
            frame_seq: b.frame_seq,
            tilt_x_deg: b.tilt_x_real as f64,
            tilt_y_deg: b.tilt_y_real as f64,
            valid: b.valid(),
        })
    });
    let received = received.transpose()?;
    if let Some(sim) = plc.sim {
        sim.stop();
    }

    let mut stages = BTreeMap::new();
    let mut cpu_total_ns = 0u64;
    let mut cpu_kind_ns = [0u64; 2];
    let mut captured_kind = [0u64; 2];
    for r in &report.stages {
        let p = Percentiles::of(&r.service_us);
        cpu_total_ns += r.cpu_ns;
        cpu_kind_ns[0] += r.cpu_by_kind_ns[0];
        cpu_kind_ns[1] += r.cpu_by_kind_ns[1];
        if r.stage == StageId::Capture {
            captured_kind = r.frames_by_kind;
        }
        stages.insert(
            r.stage.name().to_string(),
            StageSummary {
                p50_us: p.p50,
                p99_us: p.p99,
                p999_us: p.p999,
                max_us: p.max,
                count: p.count,
                wait_p99_us: Percentiles::of(&r.wait_us).p99,
                cpu_ms: r.cpu_ns as f64 / 1e6,
                cpu_us_per_keyframe: r.cpu_by_kind_ns[0] as f64 / 1e3 / r.frames_by_kind[0].max(1) as f64,
                cpu_us_per_tracked: r.cpu_by_kind_ns[1] as f64 / 1e3 / r.frames_by_kind[1].max(1) as f64,
            },
        );
    }
    let frames = report.frames;
    let histograms = crate::telemetry::report::RunHistograms::from_stage_reports(
        &report.stages,
        writer_stats.as_ref().map(|w| &w.e2e_us),
    );
    // CPU per measured frame over its stages, by kind (ms): median and p99.
    let frame_cpu_ms = |k: usize, q: f64| {
        histograms
            .frame_cpu_us
            .get(crate::telemetry::report::FRAME_KIND_NAMES[k])
            .map_or(0.0, |h| h.value_at_quantile(q) as f64 / 1e3)
    };
    let plc_summary = match (&plc.client, &writer_stats) {
        (Some(c), Some(w)) => Some(PlcSummary {
            mode: plc.mode.clone(),
            addr: c.addr.to_string(),
            writes: w.written,
            measurements_sent: w.measurements_sent,
            superseded: w.superseded,
            timeouts: w.timeouts,
            errors: w.errors,
            reconnects: w.reconnects,
            last_heartbeat: w.last_heartbeat,
            received,
        }),
        _ => None,
    };
    let summary = Summary {
        source: source_name,
        seconds: elapsed_s,
        source_skipped: report.source_events.source_skipped,
        valid_with_truth: errors.count(),
        rms_deg: errors.rms(),
        max_abs_deg: errors.max_abs(),
        mean_abs_deg: errors.mean_abs(),
        valid_but_wrong,
        e2e_us: writer_stats.as_ref().map(|w| Percentiles::of(&w.e2e_us)).unwrap_or_default(),
        pipeline_us: Percentiles::of(&pipeline_us),
        fps: frames.captured as f64 / elapsed_s.max(1e-9),
        cpu_ms_per_frame: CpuPerFrame {
            mean: cpu_total_ns as f64 / 1e6 / frames.captured.max(1) as f64,
            keyframe: cpu_kind_ns[0] as f64 / 1e6 / captured_kind[0].max(1) as f64,
            tracked: cpu_kind_ns[1] as f64 / 1e6 / captured_kind[1].max(1) as f64,
            keyframe_median: frame_cpu_ms(0, 0.5),
            keyframe_p99: frame_cpu_ms(0, 0.99),
            tracked_median: frame_cpu_ms(1, 0.5),
            tracked_p99: frame_cpu_ms(1, 0.99),
        },
        tracking: cfg.tracking.enabled,
        keyframes_matched: report.stages.iter().map(|r| r.keyframes_measured).sum(),
        keyframes_matched_near_prior: report.stages.iter().map(|r| r.keyframes_guided).sum(),
        frame_kinds: ["keyframe", "tracked"]
            .iter()
            .enumerate()
            .map(|(k, name)| {
                let st = &kinds[k];
                (
                    name.to_string(),
                    KindSummary {
                        captured: captured_kind[k],
                        measurements: st.measurements,
                        valid: st.valid,
                        rms_deg: st.errors.rms(),
                        max_abs_deg: st.errors.max_abs(),
                        pipeline_us: Percentiles::of(&st.latency),
                        cpu_ms_per_frame: cpu_kind_ns[k] as f64 / 1e6 / captured_kind[k].max(1) as f64,
                        cpu_ms_median: frame_cpu_ms(k, 0.5),
                    },
                )
            })
            .collect(),
        frames,
        best_effort,
        rt_grants: grants,
        stages,
        plc: plc_summary,
        supervisor: supervisor_stats,
        served_blocks: serve_stats.map(|s| s.blocks),
        faults: fault_report,
        rereferences,
        valid_after_rereference: after_rereference,
        histograms,
    };
    if let Some(l) = live_report {
        super::report_cmd::finish_live_report(l, &summary)?;
    }
    Ok(summary)
}

impl Summary {
    /// The human summary printed at the end of a run.
    pub fn print(&self) {
        let f = &self.frames;
        println!();
        println!("== tiltcam summary: {} for {:.1} s", self.source, self.seconds);
        println!(
            "frames    captured {}  measured {}  dropped {} {:?}  (accounted: {})",
            f.captured,
            f.measured,
            f.dropped_total(),
            f.dropped,
            if f.balanced() { "exact" } else { "MISMATCH" }
        );
        if self.source_skipped > 0 {
            println!("          the source skipped {} frames before capture (we were late)", self.source_skipped);
        }
        println!("accuracy  rms x {:.4}°  y {:.4}°   max |err| x {:.4}°  y {:.4}°   over {} valid frames, valid-but-wrong {}",
            self.rms_deg.tilt_x, self.rms_deg.tilt_y, self.max_abs_deg.tilt_x, self.max_abs_deg.tilt_y, self.valid_with_truth, self.valid_but_wrong);
        if self.valid_after_rereference > 0 {
            println!("          {} valid frames after a re-reference are not compared with the truth (it stays against the scene's level)", self.valid_after_rereference);
        }
        for r in &self.rereferences {
            println!(
                "reference {} ({}, asked by {}): {}",
                if r.ok { "re-referenced" } else { "NOT re-referenced" },
                r.request,
                r.asked_by,
                r.message
            );
        }
        let e = &self.e2e_us;
        println!(
            "latency   capture→PLC ack  p50 {} µs  p99 {} µs  p99.9 {} µs  max {} µs ({} writes)",
            e.p50, e.p99, e.p999, e.max, e.count
        );
        let p = &self.pipeline_us;
        println!("          capture→pose     p50 {} µs  p99 {} µs  max {} µs", p.p50, p.p99, p.max);
        for (name, s) in &self.stages {
            println!(
                "  {:<10} p50 {:>6} µs  p99 {:>6} µs  max {:>6} µs  queue p99 {:>6} µs  cpu {:>8.1} ms  per keyframe {:>6.0} µs  per tracked {:>5.0} µs",
                name, s.p50_us, s.p99_us, s.max_us, s.wait_p99_us, s.cpu_ms, s.cpu_us_per_keyframe, s.cpu_us_per_tracked
            );
        }
        let c = &self.cpu_ms_per_frame;
        println!(
            "rate      {:.1} fps, {:.2} ms CPU per frame (pipeline threads; keyframe {:.2} ms, tracked {:.2} ms)",
            self.fps, c.mean, c.keyframe, c.tracked
        );
        println!(
            "cpu       per measured frame over its stages: keyframe median {:.2} ms (p99 {:.2}), tracked median {:.2} ms (p99 {:.2})",
            c.keyframe_median, c.keyframe_p99, c.tracked_median, c.tracked_p99
        );
        println!("kinds     tracking {}", if self.tracking { "on" } else { "off (ORB + matching on every frame)" });
        println!(
            "          {} of {} keyframes matched near the prior pose, the rest in the motion envelope",
            self.keyframes_matched_near_prior, self.keyframes_matched
        );
        for (name, k) in &self.frame_kinds {
            println!(
                "  {:<9} captured {:>6}  measured {:>6} valid {:>6}  rms x {:.4}° y {:.4}°  capture→pose p50 {} µs p99 {} µs  cpu {:.2} ms/frame (median {:.2})",
                name, k.captured, k.measurements, k.valid, k.rms_deg.tilt_x, k.rms_deg.tilt_y, k.pipeline_us.p50, k.pipeline_us.p99, k.cpu_ms_per_frame, k.cpu_ms_median
            );
        }
        if let Some(plc) = &self.plc {
            println!(
                "plc       {} {}: {} writes, {} timeouts, {} errors, {} reconnects, heartbeat {}",
                plc.mode, plc.addr, plc.writes, plc.timeouts, plc.errors, plc.reconnects, plc.last_heartbeat
            );
            if let Some(r) = &plc.received {
                println!(
                    "          the PLC holds frame {} tilt ({:.3}°, {:.3}°) valid={} heartbeat {} after {} writes",
                    r.frame_seq, r.tilt_x_deg, r.tilt_y_deg, r.valid, r.heartbeat, r.writes_received
                );
            }
        }
        println!(
            "real-time {}",
            if self.best_effort {
                "BEST-EFFORT (some request refused, see rt_grants)"
            } else {
                "granted as configured"
            }
        );
    }
}
