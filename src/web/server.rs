//! The web server's thread: an axum router on a tokio current-thread
//! runtime, on a thread of its own at normal priority, kept off the cores
//! the real-time stages are pinned to when the machine has others. Three
//! tasks run beside the router: the live image's renderer (only while
//! somebody watches it), the status sampler, and the PLC read-back.

use super::actions::Lock;
use super::config::WebConfig;
use super::error::WebError;
use super::readback::{self, ReadBack};
use super::render::{self, Aids};
use super::routes;
use super::status::Sampler;
use super::view::ApplianceView;
use crate::rt::clock::monotonic_ns;
use crate::telemetry::view_frames::{ViewImage, ViewOverlay, ViewRefused};
use prometheus_client::registry::Registry;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;
use tokio::sync::watch;

/// The live image's period: at most 10 frames a second.
pub const FRAME_PERIOD: Duration = Duration::from_millis(100);
/// The status sampler's period.
pub const STATUS_PERIOD: Duration = Duration::from_millis(250);

/// One encoded frame of the live image.
pub struct Jpeg {
    pub seq: u64,
    pub bytes: axum::body::Bytes,
}

/// What every request handler and task shares (all on the web thread).
pub(super) struct WebState {
    pub registry: Registry,
    pub view: ApplianceView,
    /// The newest rendered frame; each MJPEG client holds a receiver.
    pub jpeg: watch::Sender<Option<Arc<Jpeg>>>,
    /// The newest status sample, as JSON; each SSE client holds a receiver.
    pub status: watch::Sender<Arc<String>>,
    pub aids: Mutex<Option<Aids>>,
    pub read_back: Arc<Mutex<ReadBack>>,
    pub lock: Mutex<Lock>,
    /// `/api/coverage`, as JSON (read once at start).
    pub coverage: String,
    /// True once the server is asked to stop: the streams end.
    pub stopping: watch::Receiver<bool>,
}

/// The running web server.
pub struct WebServer {
    addr: SocketAddr,
    stop: watch::Sender<bool>,
    thread: Option<JoinHandle<()>>,
}

impl WebServer {
    /// Listen on `cfg.listen` and serve the appliance `view` from a new
    /// thread named "web". `rt_cores`: the cores the stages are pinned to,
    /// which the web thread keeps off. Returns once the socket listens.
    pub fn start(cfg: &WebConfig, view: ApplianceView, rt_cores: Vec<usize>) -> Result<WebServer, WebError> {
        let listen = cfg.listen.ok_or(WebError::NoListen)?;
        let token = cfg.token_file.as_deref().map(super::actions::read_token).transpose()?;
        let listener = std::net::TcpListener::bind(listen).map_err(|source| WebError::Listen { listen, source })?;
        let socket = |what| move |source| WebError::Socket { what, source };
        listener.set_nonblocking(true).map_err(socket("the listening socket"))?;
        let addr = listener.local_addr().map_err(socket("the listening socket's address"))?;
        let (stop_tx, stopping) = watch::channel(false);
        let read_back_at = view.plc_registers.filter(|_| cfg.read_back_plc);
        let coverage = serde_json::to_string(&super::coverage::answer(&cfg.calibration, view.platform_box_px))
            .unwrap_or_else(|e| format!("{{\"verdict\": \"the coverage map: {e}\"}}"));
        let state = Arc::new(WebState {
            coverage,
            registry: super::metrics::registry(view.clone()),
            jpeg: watch::channel(None).0,
            status: watch::channel(Arc::new(String::from("{}"))).0,
            aids: Mutex::new(None),
            read_back: Arc::new(Mutex::new(ReadBack::default())),
            lock: Mutex::new(Lock::new(token)),
            stopping,
            view,
        });
        let tolerance = cfg.tolerance_deg;
        let thread = std::thread::Builder::new()
            .name("web".into())
            .spawn(move || {
                if crate::rt::thread::keep_off_cores(&rt_cores).is_none() && !rt_cores.is_empty() {
                    tracing::info!("web: every core runs a stage; the web thread shares them at normal priority");
                }
                let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                    Ok(rt) => rt,
                    Err(e) => return tracing::error!("web: no tokio runtime: {e}"),
                };
                rt.block_on(serve(listener, state, tolerance, read_back_at));
            })
            .map_err(socket("starting its thread"))?;
        Ok(WebServer { addr, stop: stop_tx, thread: Some(thread) })
    }

    /// Where it listens (the port chosen when `listen` asked for port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stop serving (the streams end) and wait for the thread.
    pub fn stop(mut self) {
        let _ = self.stop.send(true);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

async fn serve(
    listener: std::net::TcpListener,
    state: Arc<WebState>,
    tolerance_deg: f64,
    read_back_at: Option<(SocketAddr, crate::plc::registers::RegisterMapConfig)>,
) {
    let listener = match tokio::net::TcpListener::from_std(listener) {
        Ok(l) => l,
        Err(e) => return tracing::error!("web: {e}"),
    };
    let mut tasks = tokio::task::JoinSet::new();
    tasks.spawn(render_frames(state.clone()));
    tasks.spawn(sample_status(state.clone(), Sampler::new(state.view.clone(), tolerance_deg)));
    if let Some((addr, map)) = read_back_at {
        tasks.spawn(readback::run(addr, map, state.read_back.clone()));
    }
    let mut stopping = state.stopping.clone();
    let app = routes::router(state);
    let stopped = async move {
        let _ = stopping.wait_for(|s| *s).await;
    };
    if let Err(e) = axum::serve(listener, app).with_graceful_shutdown(stopped).await {
        tracing::error!("web: the server ended: {e}");
    }
    tasks.abort_all();
}

/// The live image: while an MJPEG client is connected, keep the frames
/// coming, take the newest with its overlay, draw and encode it.
async fn render_frames(state: Arc<WebState>) {
    let mut tick = tokio::time::interval(FRAME_PERIOD);
    let mut overlay: Option<ViewOverlay> = None;
    let mut refused: Option<ViewRefused> = None;
    let mut pending: Option<(ViewImage, u32)> = None;
    loop {
        tick.tick().await;
        if state.jpeg.receiver_count() == 0 {
            pending = None;
            continue;
        }
        let frames = &state.view.frames;
        frames.watch(monotonic_ns());
        if let Some(o) = frames.take_overlay() {
            overlay = Some(o);
        }
        if let Some(r) = frames.take_refused() {
            refused = Some(r);
        }
        if let Some(img) = frames.take_image(|i| ViewImage { pixels: i.pixels.clone(), ..*i }) {
            pending = Some((img, 0));
        }
        // Draw a frame once its overlay is in, or without one after a few ticks
        // (a frame that was dropped before the pose stage has none).
        let Some((img, waited)) = pending.take() else { continue };
        let matched = overlay.as_ref().is_some_and(|o| o.head.seq == img.seq);
        if !matched && waited < 3 {
            pending = Some((img, waited + 1));
            continue;
        }
        match render::render(&img, overlay.as_ref(), refused.as_ref(), &state.view.scene) {
            Ok(r) => {
                *state.aids.lock().unwrap_or_else(|e| e.into_inner()) = Some(r.aids);
                state.jpeg.send_replace(Some(Arc::new(Jpeg { seq: r.seq, bytes: r.jpeg.into() })));
            }
            Err(e) => tracing::warn!("web: the live image: {}", crate::rt::error_chain::chain(&e)),
        }
    }
}

/// The status sample every `STATUS_PERIOD`, for every SSE client.
async fn sample_status(state: Arc<WebState>, mut sampler: Sampler) {
    let mut tick = tokio::time::interval(STATUS_PERIOD);
    loop {
        tick.tick().await;
        let plc = match &state.view.plc_registers {
            Some((_, map)) => state.read_back.lock().unwrap_or_else(|e| e.into_inner()).block(map),
            None => (None, None),
        };
        let aids = *state.aids.lock().unwrap_or_else(|e| e.into_inner());
        let (mode, log) = {
            let l = state.lock.lock().unwrap_or_else(|e| e.into_inner());
            (l.mode(), l.log.iter().cloned().collect())
        };
        let s = sampler.sample(plc, aids, mode, log);
        match serde_json::to_string(&s) {
            Ok(json) => {
                state.status.send_replace(Arc::new(json));
            }
            Err(e) => tracing::warn!("web: the status sample: {e}"),
        }
    }
}
