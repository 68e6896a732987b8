//! The direct (photometric) alignment of keyframes, on rendered frames of
//! known tilt: it is used on clean frames and measures them at least as well
//! as the refined points alone; glare over part of the platform is weighed
//! out rather than pulling the tilt; and a view that is not the platform is
//! never made valid by it.

mod support;

use std::sync::Arc;
use support::rendered::frames;
use tiltcam::camera::CameraModel;
use tiltcam::measure::chain::{Chain, VisionConfig};
use tiltcam::measure::direct::DirectConfig;
use tiltcam::measure::reference::synthetic_reference;
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;
use tiltcam::telemetry::ErrorStats;

fn chains(direct: bool) -> (Renderer, Chain) {
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    let vision =
        VisionConfig { direct: DirectConfig { enabled: direct, ..DirectConfig::default() }, ..VisionConfig::default() };
    let reference = Arc::new(synthetic_reference(&renderer, &vision.orb).unwrap());
    let chain = Chain::new(&cam, reference, &vision).unwrap();
    (renderer, chain)
}

#[test]
fn the_direct_alignment_is_used_and_measures_at_least_as_well_as_the_points() {
    let (renderer, mut direct) = chains(true);
    let (_, mut points) = chains(false);
    let (mut with, mut without) = (ErrorStats::default(), ErrorStats::default());
    let mut used = 0;
    let set = frames(&renderer, 24, 5150);
    for (i, (tilt, img)) in set.iter().enumerate() {
        let d = direct.measure(img, i as u64).unwrap();
        let p = points.measure(img, i as u64).unwrap();
        assert!(
            d.outcome.valid && p.outcome.valid,
            "frame {i} {tilt:?}: invalid ({} / {})",
            d.outcome.reason,
            p.outcome.reason
        );
        assert!(p.refine.direct.is_none(), "frame {i}: the direct alignment ran while disabled");
        let report = d.refine.direct.expect("the direct alignment runs on every refined keyframe");
        used += report.used as usize;
        let (ex, ey) = (d.outcome.tilt_x_deg - tilt.tilt_x_deg, d.outcome.tilt_y_deg - tilt.tilt_y_deg);
        assert!(ex.abs() < 0.05 && ey.abs() < 0.05, "frame {i}: {tilt:?} measured with an error of ({ex}, {ey})");
        with.add(ex, ey);
        without.add(p.outcome.tilt_x_deg - tilt.tilt_x_deg, p.outcome.tilt_y_deg - tilt.tilt_y_deg);
    }
    let (d, p) = (with.rms(), without.rms());
    eprintln!("direct: rms {d:?} ({used}/{} used); points alone: rms {p:?}", set.len());
    assert!(used * 10 >= set.len() * 9, "the direct measurement was used on only {used} of {} clean frames", set.len());
    // The sum over both axes: one axis may trade a little against the other.
    assert!(
        d.tilt_x + d.tilt_y <= p.tilt_x + p.tilt_y,
        "the direct alignment ({d:?}) measures worse than the points alone ({p:?})"
    );
}

#[test]
fn glare_over_part_of_the_platform_is_weighed_out() {
    let (renderer, mut chain) = chains(true);
    let cam = renderer.camera();
    let w = cam.width as usize;
    let mut stats = ErrorStats::default();
    for (i, (tilt, mut img)) in frames(&renderer, 8, 808).into_iter().enumerate() {
        // A saturated patch over a sixth of the view, right of centre.
        for (k, p) in img.iter_mut().enumerate() {
            let (x, y) = (k % w, k / w);
            if x > w / 2 && x < w / 2 + w / 4 && y > cam.height as usize / 3 && y < cam.height as usize * 2 / 3 + 20 {
                *p = 255;
            }
        }
        let r = chain.measure(&img, i as u64).unwrap();
        if !r.outcome.valid {
            continue;
        }
        let (ex, ey) = (r.outcome.tilt_x_deg - tilt.tilt_x_deg, r.outcome.tilt_y_deg - tilt.tilt_y_deg);
        if let Some(d) = r.refine.direct.filter(|d| d.used) {
            assert!(
                d.inlier_share < 0.97,
                "frame {i}: the glare was not weighed out (inlier share {})",
                d.inlier_share
            );
        }
        stats.add(ex, ey);
    }
    let rms = stats.rms();
    eprintln!("glare: rms {rms:?} over {} valid of 8", stats.count());
    assert!(stats.count() >= 6, "only {} of 8 frames with glare were measured", stats.count());
    assert!(rms.tilt_x <= 0.01 && rms.tilt_y <= 0.01, "glare pulls the tilt: rms {rms:?}");
}
