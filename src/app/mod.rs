//! What the subcommands do (src/main.rs only parses arguments).

pub mod appliance;
pub mod calibrate;
pub mod check_system;
pub mod classify;
pub mod classify_table;
pub mod commission;
pub mod config;
pub mod crash_drill;
pub mod eval;
pub mod opcua_cert;
pub mod replay;
pub mod report_cmd;
pub mod source;
pub mod texture_check;

use crate::measure::baseline::Method;
use crate::pipeline::ApplianceReport;
use crate::supervisor::control;
use crate::telemetry::accuracy_table as table;
use anyhow::{Context, Result};
use appliance::{run_appliance, RunOptions};
use config::AppConfig;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Logs go to stderr through a logger thread: a thread that logs (the
/// priority-85 supervisor, a stage) only puts the line in a queue and never
/// waits on the pipe or the journal. A full queue drops lines rather than
/// wait. Keep the guard until the process ends: dropping it writes out what
/// is queued.
pub fn init_logging() -> tracing_appender::non_blocking::WorkerGuard {
    let filter = tracing_subscriber::EnvFilter::try_from_env("TILTCAM_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let (writer, guard) = tracing_appender::non_blocking::NonBlockingBuilder::default()
        .thread_name("logger")
        .lossy(true)
        .finish(std::io::stderr());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(writer).try_init();
    guard
}

/// The demo's own configuration: rt-config/demo.toml, built into the binary
/// so `tiltcam demo` works from anywhere.
pub const DEMO_CONFIG: &str = include_str!("../../rt-config/demo.toml");

#[derive(clap::Args, Debug)]
pub struct DemoOptions {
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Write the summary as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Send to an external PLC (Modbus TCP server) instead of the built-in simulator.
    #[arg(long, value_name = "HOST:PORT")]
    pub plc: Option<SocketAddr>,
    /// Frames per second of the synthetic camera.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Print a live row every N frames (0: no live rows).
    #[arg(long, default_value_t = 15)]
    pub every: u64,
    /// Write the latency report (report.txt/.json/.hlog/.svg) into this directory every 10 s and at the end.
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
    /// ORB + matching on every frame, no tracking between keyframes (for comparison).
    #[arg(long)]
    pub no_tracking: bool,
    /// Also serve the registers as a Modbus TCP server (server mode) on this address, for a PLC that polls.
    #[arg(long, value_name = "ADDR:PORT")]
    pub serve: Option<SocketAddr>,
    /// Listen for `tiltcam ctl` (re-reference, force-keyframe, status) on this Unix socket.
    #[arg(long, value_name = "PATH", default_value = "/tmp/tiltcam-demo.sock")]
    pub control: PathBuf,
    /// Serve the web page and /metrics (OpenMetrics) on this address, e.g. 127.0.0.1:8080.
    #[arg(long, value_name = "ADDR:PORT")]
    pub web: Option<SocketAddr>,
    /// The web page's Edit mode token, in a file only its owner may read (chmod 600).
    #[arg(long, value_name = "FILE")]
    pub web_token: Option<PathBuf>,
    /// Render the synthetic cell with this camera calibration (camera.yaml from
    /// `tiltcam calibrate`) instead of the built-in model; the page then shows its coverage map.
    #[arg(long, value_name = "FILE")]
    pub camera: Option<PathBuf>,
    #[command(flatten)]
    pub faults: crate::faults::FaultArgs,
    /// Serve OPC UA on this endpoint, e.g. opc.tcp://127.0.0.1:4840 (port 0: any free port).
    #[arg(long, value_name = "URL")]
    pub opcua: Option<String>,
    /// The OPC UA users allowed to call the methods: `name:password` lines, chmod 600.
    #[arg(long, value_name = "FILE")]
    pub opcua_users: Option<PathBuf>,
    /// The OPC UA server's certificate store (`tiltcam opcua-cert --pki DIR`; made at the start when empty).
    #[arg(long, value_name = "DIR", default_value = "/tmp/tiltcam-demo-pki")]
    pub opcua_pki: PathBuf,
}

fn finish(run: &ApplianceReport, json: Option<&Path>, report: Option<&Path>) -> Result<ExitCode> {
    run.summary.print();
    if let Some(o) = &run.opcua {
        let p = &o.publish_us;
        println!(
            "          capture→OPC UA   p50 {} µs  p99 {} µs  max {} µs ({} published, {} superseded; {})",
            p.p50, p.p99, p.max, o.published, o.superseded, o.url
        );
    }
    if let Some(f) = &run.faults {
        f.print();
    }
    if let Some(cause) = &run.stage_failure {
        eprintln!("tiltcam: the drill's stage_error ended the run: {cause}");
    }
    if let Some(p) = json {
        crate::rt::files::write_atomic(p, (serde_json::to_string_pretty(run)? + "\n").as_bytes())
            .with_context(|| format!("{}: cannot write the JSON summary", p.display()))?;
        eprintln!("summary written to {}", p.display());
    }
    // The latency report itself was written by the appliance (periodically, and at the end).
    if let Some(dir) = report {
        if let Some(f) = &run.faults {
            let p = dir.join("faults.json");
            crate::rt::files::write_atomic(&p, (serde_json::to_string_pretty(f)? + "\n").as_bytes())
                .with_context(|| format!("{}: cannot write the fault report", p.display()))?;
            eprintln!("fault report written to {}", p.display());
        }
    }
    // With --inject-faults the exit status is the drill's verdict; its own
    // stage_error is judged there (alarm 23 in time, the run ended within 1 s).
    let faults_ok = run.faults.as_ref().is_none_or(|f| f.all_passed());
    Ok(if run.summary.frames.balanced() && faults_ok { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

/// `--report DIR`: a report every `DEFAULT_REPORT_EVERY` while running, and at the end.
fn report_plan(dir: Option<&Path>) -> Option<crate::telemetry::report::ReportPlan> {
    dir.map(|d| crate::telemetry::report::ReportPlan {
        dir: d.to_path_buf(),
        every: Some(crate::telemetry::report::DEFAULT_REPORT_EVERY),
    })
}

pub fn demo(o: DemoOptions) -> Result<ExitCode> {
    let mut cfg = AppConfig::parse(DEMO_CONFIG, Path::new("rt-config/demo.toml (built in)"))?;
    cfg.path = None;
    cfg.source.fps = o.fps;
    if o.camera.is_some() {
        cfg.camera.file = o.camera.clone();
    }
    if o.no_tracking {
        cfg.tracking.enabled = false;
    }
    let faults = o.faults.plan()?;
    let summary = run_appliance(
        &cfg,
        &RunOptions {
            seconds: o.seconds,
            every: o.every,
            plc_override: o.plc,
            instance: None,
            serve: o.serve,
            faults,
            control: Some(o.control),
            report: report_plan(o.report.as_deref()),
            web: o.web,
            web_token: o.web_token,
            opcua: o.opcua,
            opcua_users: o.opcua_users,
            opcua_pki: Some(o.opcua_pki),
        },
    )?;
    finish(&summary, o.json.as_deref(), o.report.as_deref())
}

/// `tiltcam run`'s arguments besides the config file.
pub struct RunArgs {
    pub seconds: Option<f64>,
    pub json: Option<PathBuf>,
    pub every: u64,
    pub report: Option<PathBuf>,
    pub control: Option<PathBuf>,
    pub web: Option<SocketAddr>,
    pub web_token: Option<PathBuf>,
    pub opcua: Option<String>,
}

pub fn run(config: &Path, a: RunArgs, faults: &crate::faults::FaultArgs) -> Result<ExitCode> {
    let RunArgs { seconds, json, every, report, control, web, web_token, opcua } = a;
    let cfg = AppConfig::load(config)?;
    let faults = faults.plan()?;
    let summary = run_appliance(
        &cfg,
        &RunOptions {
            seconds,
            every,
            plc_override: None,
            instance: None,
            serve: None,
            faults,
            control,
            report: report_plan(report.as_deref()),
            web,
            web_token,
            opcua,
            opcua_users: None,
            opcua_pki: None,
        },
    )?;
    finish(&summary, json.as_deref(), report.as_deref())
}

/// `tiltcam ctl`: 0 when the appliance did it, 1 when it refused, 2 when it cannot be reached.
pub fn ctl(socket: &Path, request: control::ControlRequest) -> Result<ExitCode> {
    match control::send(socket, request) {
        Ok(answer) => {
            println!("{answer}");
            Ok(ExitCode::SUCCESS)
        }
        Err(e @ control::ControlError::NotRunning { .. }) => {
            eprintln!("tiltcam ctl: {e}");
            Ok(ExitCode::from(2))
        }
        Err(e) => {
            eprintln!("tiltcam ctl: {request}: {:#}", anyhow::Error::from(e), request = request.line());
            Ok(ExitCode::from(1))
        }
    }
}

#[allow(clippy::too_many_arguments)]
pub fn synth(
    out: &Path,
    kind: &str,
    count: Option<usize>,
    seed: u64,
    noise: eval::SynthNoise,
    texture_seed: Option<u64>,
    force: bool,
    board: &eval::SynthBoardArgs,
) -> Result<ExitCode> {
    eval::synth(out, kind, count, seed, noise, texture_seed, force, board)?;
    Ok(ExitCode::SUCCESS)
}

fn eval_vision(config: Option<&Path>) -> Result<crate::measure::chain::VisionConfig> {
    Ok(match config {
        Some(p) => AppConfig::load(p)?.vision(),
        None => AppConfig::parse(DEMO_CONFIG, Path::new("rt-config/demo.toml (built in)"))?.vision(),
    })
}

pub fn eval(
    dataset: &Path,
    json: bool,
    config: Option<&Path>,
    method: &str,
    screening: bool,
    per_image: Option<&Path>,
    reference: Option<&Path>,
) -> Result<ExitCode> {
    let method: Method = method.parse().map_err(|e: String| anyhow::anyhow!("--method: {e}"))?;
    let vision = eval_vision(config)?;
    let report = crate::telemetry::eval::evaluate_against(dataset, &vision, method, screening, reference)?;
    if let Some(p) = per_image {
        crate::telemetry::per_image::write_csv(p, &report.per_image)?;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        report.print_table();
    }
    Ok(ExitCode::SUCCESS)
}

/// `tiltcam eval-table`'s arguments.
pub struct EvalTableArgs {
    pub out: Option<PathBuf>,
    pub json: Option<PathBuf>,
    pub count: usize,
    pub seed: u64,
    pub sets: String,
    pub methods: String,
    pub config: Option<PathBuf>,
    pub keep: Option<PathBuf>,
}

pub fn eval_table(a: EvalTableArgs) -> Result<ExitCode> {
    let list = |s: &str| s.split(',').map(str::trim).filter(|x| !x.is_empty()).map(String::from).collect::<Vec<_>>();
    let sets = list(&a.sets)
        .iter()
        .map(|k| k.parse())
        .collect::<Result<Vec<table::TableSet>, String>>()
        .map_err(|e| anyhow::anyhow!("--sets: {e}"))?;
    let methods = list(&a.methods)
        .iter()
        .map(|m| m.parse())
        .collect::<Result<Vec<table::MethodRun>, String>>()
        .map_err(|e| anyhow::anyhow!("--methods: {e} (add -unscreened for no screening)"))?;
    // the command as given, so the document says how to make it again
    let command = std::iter::once("tiltcam".to_string()).chain(std::env::args().skip(1)).collect::<Vec<_>>().join(" ");
    let opts = table::TableOptions {
        sets,
        count: a.count,
        seed: a.seed,
        methods,
        vision: eval_vision(a.config.as_deref())?,
        keep: a.keep,
        command,
        progress: true,
    };
    let table = table::accuracy_table(&opts)?;
    let md = table.markdown();
    match &a.out {
        Some(p) => {
            if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).with_context(|| format!("--out: cannot create {}", dir.display()))?;
            }
            std::fs::write(p, &md).with_context(|| format!("--out: cannot write {}", p.display()))?;
            eprintln!("eval-table: wrote {} ({:.0} s)", p.display(), table.seconds);
        }
        None => print!("{md}"),
    }
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&table)? + "\n")
            .with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}
