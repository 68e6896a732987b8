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
use nalgebra::Point2;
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
        let ray = cam.intrinsics().normalize(&Point2::new(p[0] as f64, p[1] as f64)).to_homogeneous();
        // a unit-depth ray is always in front of the camera
        let Some(px) = cam.project_distorted(&ray) else { continue };
        b = [b[0].min(px.x), b[1].min(px.y), b[2].max(px.x), b[3].max(px.y)];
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::PlanePose;

    /// The box is the one the hand-written formula (normalise, distort, back
    /// to pixels) gave before `platform_box_px` called the camera model.
    #[test]
    fn platform_box_is_the_distorted_box_of_the_reference_pixels() {
        let mut cam = CameraModel::study();
        cam.dist = [-0.25, 3.84, 1.5e-3, -2.0e-3, 0.4];
        let pixels = vec![[12.5, 20.0], [690.0, 33.25], [352.18, 197.85], [40.0, 380.0], [701.0, 390.5]];
        let n = pixels.len();
        let reference = ReferenceKeyframe {
            plane: PlanePose::from_rvec_tvec([2.7, 0.0, 0.0], [0.0, 0.0, 0.9], [0.0; 3], None),
            intrinsics: cam.intrinsics(),
            width: cam.width,
            height: cam.height,
            pixels: pixels.clone(),
            points: vec![[0.0; 3]; n],
            descriptors: vec![[0; 32]; n],
            image: Vec::new(),
            sensor_image: Vec::new(),
            texture: None,
        };
        let mut expected = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for p in &pixels {
            let (x, y) = ((p[0] as f64 - cam.cx) / cam.fx, (p[1] as f64 - cam.cy) / cam.fy);
            let (xd, yd) = cam.distort_normalized(x, y);
            let (u, v) = (cam.fx * xd + cam.cx, cam.fy * yd + cam.cy);
            expected = [expected[0].min(u), expected[1].min(v), expected[2].max(u), expected[3].max(v)];
        }
        assert_eq!(platform_box_px(&reference, &cam), Some(expected));
        let empty = ReferenceKeyframe { pixels: Vec::new(), ..reference };
        assert_eq!(platform_box_px(&empty, &cam), None);
    }
}
