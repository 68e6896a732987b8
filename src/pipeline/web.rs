//! What the web server is given of the running appliance: the stages'
//! shared state it may read, what its overlays are drawn with, where the
//! PLC's registers are, how its actions reach the supervisor (through the
//! control socket, as `tiltcam ctl` does), and the cores it keeps off.

use super::table::ThreadsConfig;
use crate::camera::CameraModel;
use crate::messages::StageId;
use crate::plc::client::WriterShared;
use crate::plc::registers::RegisterMapConfig;
use crate::reference::ReferenceKeyframe;
use crate::stages::Shared;
use crate::supervisor::control::{self, ControlRequest};
use crate::web::actions::{Action, ActionRunner};
use crate::web::render::Scene;
use crate::web::ApplianceView;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

/// What the web side is given, besides the stages' shared state.
pub(super) struct WebWiring<'a> {
    pub writer: &'a Arc<WriterShared>,
    pub has_plc: bool,
    pub has_opcua: bool,
    pub camera: &'a CameraModel,
    pub reference: &'a ReferenceKeyframe,
    pub plc_registers: Option<(SocketAddr, RegisterMapConfig)>,
    /// The control socket, if the appliance listens on one.
    pub control: Option<PathBuf>,
}

/// The platform's extent in its own frame (x0, y0, x1, y1): around the reference's features.
fn platform_extent(reference: &ReferenceKeyframe) -> [f64; 4] {
    let mut e = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in &reference.points {
        let (x, y) = (p[0] as f64, p[1] as f64);
        e = [e[0].min(x), e[1].min(y), e[2].max(x), e[3].max(y)];
    }
    if e[0].is_finite() {
        e
    } else {
        [0.0; 4]
    }
}

/// The platform's box on the sensor: around the reference's features, lens distortion put back.
fn platform_box_px(reference: &ReferenceKeyframe, cam: &CameraModel) -> Option<[f64; 4]> {
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in &reference.pixels {
        let (xd, yd) = cam.distort_normalized((p[0] as f64 - cam.cx) / cam.fx, (p[1] as f64 - cam.cy) / cam.fy);
        let (u, v) = (cam.fx * xd + cam.cx, cam.fy * yd + cam.cy);
        b = [b[0].min(u), b[1].min(v), b[2].max(u), b[3].max(v)];
    }
    b[0].is_finite().then_some(b)
}

/// The page's actions, as `tiltcam ctl` sends them to the control socket.
fn actions_through(socket: PathBuf) -> ActionRunner {
    Arc::new(move |a| {
        let request = match a {
            Action::ReReference => ControlRequest::ReReference { reload: false },
            Action::ForceKeyframe => ControlRequest::ForceKeyframe,
        };
        control::send(&socket, request).map_err(|e| crate::rt::error_chain::chain(&e))
    })
}

/// The web side's view of the stages' shared state and the PLC writer's.
pub(super) fn view(shared: &Arc<Shared>, w: WebWiring) -> ApplianceView {
    let epoch = shared.clone();
    ApplianceView {
        accounting: shared.accounting.clone(),
        latest: shared.handoffs.latest.clone(),
        writer: w.writer.clone(),
        has_plc: w.has_plc,
        has_opcua: w.has_opcua,
        latency: shared.intervals.live.clone(),
        reference_epoch: Arc::new(move || epoch.control.epoch()),
        frames: shared.handoffs.view.clone(),
        scene: Scene { camera: *w.camera, platform: platform_extent(w.reference) },
        plc_registers: w.plc_registers,
        actions: w.control.map(actions_through),
        texture: w.reference.texture,
        platform_box_px: platform_box_px(w.reference, w.camera),
    }
}

/// The cores a real-time thread is pinned to (`[threads.*] core` with a priority).
pub(super) fn rt_cores(threads: &ThreadsConfig) -> Vec<usize> {
    let mut cores: Vec<usize> = StageId::ALL
        .iter()
        .map(|&s| threads.stage(s))
        .chain([&threads.supervisor])
        .filter(|t| t.priority.is_some())
        .filter_map(|t| t.core)
        .collect();
    cores.sort_unstable();
    cores.dedup();
    cores
}
