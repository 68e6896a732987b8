//! `tiltcam demo` / `tiltcam run`: rt-config and the command line made into
//! the appliance's spec (`crate::pipeline::Appliance` starts, runs and ends
//! it), the live rows while it runs, and Ctrl-C.

use super::config::{AppConfig, PlcMode};
use crate::camera::files::Calibration;
use crate::messages::Measurement;
use crate::pipeline::cross_check::CrossCheckSpec;
use crate::pipeline::{Appliance, ApplianceReport, ApplianceSpec, PipelineSpec, PlcLink};
use crate::plc::client::{PlcClientConfig, WriterShared};
use crate::plc::server::PlcServerConfig;
use anyhow::{anyhow, Result};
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
    /// `--web ADDR`: serve the page and `/metrics` here (instead of `[web] listen`).
    pub web: Option<SocketAddr>,
    /// `--web-token FILE`: the Edit mode token (instead of `[web] token_file`).
    pub web_token: Option<std::path::PathBuf>,
    /// `--opcua URL`: the OPC UA server's endpoint (instead of `[opcua] endpoint`).
    pub opcua: Option<String>,
    /// `--opcua-users FILE`, `--opcua-pki DIR` (demo): instead of `[opcua] users_file` and `pki_dir`.
    pub opcua_users: Option<std::path::PathBuf>,
    pub opcua_pki: Option<std::path::PathBuf>,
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

/// Writer settings when rt-config has no `[plc.client]`: the defaults, with
/// the timing tied to the camera — a block at least every frame period, and a
/// measurement older than three periods goes out invalid (never stale as fresh).
fn default_client(addr: SocketAddr, fps: f64) -> PlcClientConfig {
    let period = Duration::from_secs_f64(1.0 / fps);
    PlcClientConfig { max_quiet_period: period, stale_after: period * 3, ..PlcClientConfig::new(addr) }
}

/// Where the writer sends: `--plc`, else `[plc] mode`.
fn plc_link(cfg: &AppConfig, opts: &RunOptions) -> PlcLink {
    let fps = cfg.source.fps;
    if let Some(addr) = opts.plc_override {
        let mut c = cfg.plc.client.clone().unwrap_or_else(|| default_client(addr, fps));
        c.addr = addr;
        return PlcLink::Client(c);
    }
    match cfg.plc.mode {
        PlcMode::Off => PlcLink::Off,
        PlcMode::Client => cfg.plc.client.clone().map_or(PlcLink::Off, PlcLink::Client),
        PlcMode::Simulator => {
            // The address is the simulator's, once it listens.
            let loopback = SocketAddr::from(([127, 0, 0, 1], 0));
            PlcLink::Simulator(cfg.plc.client.clone().unwrap_or_else(|| default_client(loopback, fps)))
        }
    }
}

/// Server mode: the PLC's MB_CLIENT polls tiltcam (rt-config `[plc.server]` or `--serve`).
fn server_config(cfg: &AppConfig, opts: &RunOptions) -> Option<PlcServerConfig> {
    match (opts.serve, &cfg.plc.server) {
        (Some(addr), c) => Some(PlcServerConfig { bind: addr.to_string(), ..c.clone().unwrap_or_default() }),
        (None, c) => c.clone(),
    }
}

/// The appliance as `cfg` and `opts` say, for a source that `calibration` describes.
pub fn appliance_spec(cfg: &AppConfig, opts: &RunOptions, calibration: Calibration) -> ApplianceSpec {
    ApplianceSpec {
        pipeline: PipelineSpec {
            instance: opts.instance.clone().unwrap_or_else(|| format!("p{}", std::process::id())),
            camera: calibration.model,
            vision: cfg.vision(),
            threads: cfg.threads.clone(),
            rt_policy: cfg.rt.policy,
            budgets: cfg.budgets.budgets(),
        },
        fps: cfg.source.fps,
        plc: plc_link(cfg, opts),
        server: server_config(cfg, opts),
        report: opts.report.clone(),
        faults: opts.faults.clone(),
        control: opts.control.clone().or_else(|| cfg.control.socket.clone().map(|p| cfg.resolve(&p))),
        reference_file: cfg.reference.file.as_ref().map(|f| cfg.resolve(f)),
        seconds: opts.seconds,
        lock_memory: cfg.rt.lock_memory,
        alarms: cfg.alarms,
        web: Some(crate::web::WebConfig {
            listen: opts.web.or(cfg.web.listen),
            token_file: opts.web_token.clone().or_else(|| cfg.web.token_file.as_ref().map(|f| cfg.resolve(f))),
            calibration: calibration.coverage,
            ..cfg.web.clone()
        }),
        cross_check: None,
        opcua: Some(crate::opcua::OpcuaConfig {
            endpoint: opts.opcua.clone().or_else(|| cfg.opcua.endpoint.clone()),
            users_file: opts.opcua_users.clone().or_else(|| cfg.opcua.users_file.as_ref().map(|f| cfg.resolve(f))),
            pki_dir: opts.opcua_pki.clone().unwrap_or_else(|| cfg.resolve(&cfg.opcua.pki_dir)),
            ..cfg.opcua.clone()
        }),
    }
}

/// `[classifier] model`: the cross-check's model, read now so that a bad
/// one stops the start with the file named.
fn cross_check_spec(cfg: &AppConfig) -> Result<Option<CrossCheckSpec>> {
    let Some(dir) = cfg.classifier.model.as_ref().map(|m| cfg.resolve(m)) else { return Ok(None) };
    let model = crate::measure::classify::model_file::load(&dir)
        .map_err(|e| anyhow!("[classifier] model = {:?}: {e}", dir.display().to_string()))?;
    Ok(Some(CrossCheckSpec { model, model_dir: dir, rate_hz: cfg.classifier.rate_hz }))
}

/// Run the appliance until `seconds` pass, the source ends, or Ctrl-C.
pub fn run_appliance(cfg: &AppConfig, opts: &RunOptions) -> Result<ApplianceReport> {
    install_signal_handlers();
    let (calibration, source, mut reference) = super::source::build_source(cfg)?;
    let cam = calibration.model;
    let mut spec = appliance_spec(cfg, opts, calibration);
    // The page's texture check on the synthetic cell (a taught reference carries its own).
    let web_listens = spec.web.as_ref().is_some_and(|w| w.listen.is_some());
    if web_listens && reference.texture.is_none() && matches!(cfg.source.kind, super::config::SourceKind::Synthetic) {
        match super::texture_check::synthetic_cell_bound(&cam, &reference, cfg.source.noise, &cfg.vision().refine) {
            Ok(b) => reference.texture = Some(b),
            Err(e) => eprintln!("tiltcam: no texture check on the page: {e:#}"),
        }
    }
    spec.cross_check = cross_check_spec(cfg)?;
    // A token file others may read refuses the start before anything runs.
    if let Some(f) = spec.web.as_ref().and_then(|w| w.listen.and(w.token_file.as_ref())) {
        crate::web::actions::read_token(f)?;
    }
    let mut appliance = Appliance::start(spec, source, Arc::new(reference))?;
    let mut rows = LiveRows::new(opts.every, appliance.writer().clone(), appliance.has_plc());
    appliance.run(&INTERRUPTED, |m| rows.show(m));
    Ok(appliance.finish()?)
}

/// The live rows: every `every`-th measurement, true against measured tilt
/// and its end-to-end latency.
struct LiveRows {
    every: u64,
    writer: Arc<WriterShared>,
    has_plc: bool,
    seen: u64,
    /// A row waits until the PLC acknowledged its measurement, so it can show the true end-to-end latency.
    pending: Option<Measurement>,
}

impl LiveRows {
    fn new(every: u64, writer: Arc<WriterShared>, has_plc: bool) -> Self {
        if every > 0 {
            println!(
                "{:>7} {:>8} {:>8}  {:>8} {:>8}  {:>7} {:>7}  {:>6} {:>5} {:>7}",
                "seq", "true_x", "true_y", "meas_x", "meas_y", "err_x", "err_y", "valid", "inl", "e2e_ms"
            );
        }
        LiveRows { every, writer, has_plc, seen: 0, pending: None }
    }

    fn show(&mut self, m: &Measurement) {
        self.seen += 1;
        if self.every > 0 && (self.seen - 1).is_multiple_of(self.every) {
            if let Some(p) = self.pending.take() {
                print_row(&p, None);
            }
            self.pending = Some(*m);
        }
        if let Some(p) = self.pending {
            let (seq, e2e_us) = self.writer.counters().last_acked;
            if seq >= p.seq || !self.has_plc {
                print_row(&p, (seq == p.seq).then_some(e2e_us));
                self.pending = None;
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
