//! What the subcommands do (src/main.rs only parses arguments).

pub mod appliance;
pub mod check_system;
pub mod commission;
pub mod config;
pub mod eval;
pub mod replay;
pub mod report_cmd;

use anyhow::{Context, Result};
use appliance::{run_appliance, RunOptions, Summary};
use config::AppConfig;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("TILTCAM_LOG").unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

/// The demo's own configuration: rt-config/demo.toml, built into the binary
/// so `tiltcam demo` works from anywhere.
pub const DEMO_CONFIG: &str = include_str!("../../rt-config/demo.toml");

pub struct DemoOptions {
    pub seconds: Option<f64>,
    pub json: Option<PathBuf>,
    pub plc: Option<SocketAddr>,
    pub fps: f64,
    pub every: u64,
    /// Write the latency report into this directory at the end.
    pub report: Option<PathBuf>,
    /// ORB + matching on every frame (`[tracking] enabled = false`), for comparison.
    pub no_tracking: bool,
    /// Also serve the registers (server mode) here.
    pub serve: Option<SocketAddr>,
}

fn finish(summary: &Summary, json: Option<&Path>, report: Option<&Path>) -> Result<ExitCode> {
    summary.print();
    if let Some(p) = json {
        std::fs::write(p, serde_json::to_string_pretty(summary)? + "\n").with_context(|| format!("{}: cannot write the JSON summary", p.display()))?;
        eprintln!("summary written to {}", p.display());
    }
    if let Some(dir) = report {
        report_cmd::write_run_report(dir, summary)?;
    }
    Ok(if summary.frames.balanced() { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

pub fn demo(o: DemoOptions) -> Result<ExitCode> {
    let mut cfg = AppConfig::parse(DEMO_CONFIG, Path::new("rt-config/demo.toml (built in)"))?;
    cfg.path = None;
    cfg.source.fps = o.fps;
    if o.no_tracking {
        cfg.tracking.enabled = false;
    }
    let summary = run_appliance(&cfg, &RunOptions { seconds: o.seconds, every: o.every, plc_override: o.plc, instance: None, serve: o.serve })?;
    finish(&summary, o.json.as_deref(), o.report.as_deref())
}

pub fn run(config: &Path, seconds: Option<f64>, json: Option<PathBuf>, every: u64, report: Option<PathBuf>) -> Result<ExitCode> {
    let cfg = AppConfig::load(config)?;
    let summary = run_appliance(&cfg, &RunOptions { seconds, every, plc_override: None, instance: None, serve: None })?;
    finish(&summary, json.as_deref(), report.as_deref())
}

pub fn synth(out: &Path, kind: &str, count: Option<usize>, seed: u64, noise: f64, force: bool) -> Result<ExitCode> {
    eval::synth(out, kind, count, seed, noise, force)?;
    Ok(ExitCode::SUCCESS)
}

pub fn eval(dataset: &Path, json: bool, config: Option<&Path>, method: &str, screening: bool) -> Result<ExitCode> {
    let method: eval::Method = method.parse().map_err(|e: String| anyhow::anyhow!("--method: {e}"))?;
    let vision = match config {
        Some(p) => AppConfig::load(p)?.vision(),
        None => AppConfig::parse(DEMO_CONFIG, Path::new("rt-config/demo.toml (built in)"))?.vision(),
    };
    let report = eval::evaluate(dataset, &vision, method, screening)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        report.print_table();
    }
    Ok(ExitCode::SUCCESS)
}
