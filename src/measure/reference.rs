//! Building a reference keyframe from an image of the level platform: its
//! ORB features, each back-projected onto the platform plane, the background
//! left out.

use crate::camera::{CameraModel, Intrinsics};
use crate::dataset::{Dataset, PngLoader};
use crate::measure::chain::VisionConfig;
use crate::measure::error::{MeasureError, Result};
use crate::measure::orb::{OrbConfig, OrbExtractor};
use crate::measure::undistort::Undistorter;
use crate::messages::{Keypoint, MAX_FEATURES};
use crate::reference::{PlanePose, ReferenceKeyframe, MIN_REFERENCE_FEATURES};

/// Commissioning on the synthetic cell: the level platform rendered under
/// nominal light without noise, and its reference keyframe.
pub fn synthetic_reference(
    renderer: &crate::source::synthetic::render::Renderer,
    orb: &OrbConfig,
) -> Result<ReferenceKeyframe> {
    use crate::geometry::tilt::Tilt;
    use crate::source::synthetic::render::FrameParams;
    let cam = renderer.camera();
    let mut level = vec![0u8; (cam.width * cam.height) as usize];
    renderer.render(&FrameParams::clean(Tilt::default()), &mut level);
    build_reference(cam, &level, renderer.scene().plane_pose(), orb)
}

/// Undistort the level platform's image and build the reference keyframe.
pub fn build_reference(
    cam: &CameraModel,
    distorted: &[u8],
    plane: PlanePose,
    orb: &OrbConfig,
) -> Result<ReferenceKeyframe> {
    let und = Undistorter::new(cam)?;
    let mut rect = vec![0u8; und.pixels()];
    und.apply(distorted, &mut rect)?;
    let mut ex = OrbExtractor::for_reference(orb)?;
    let mut kf = from_undistorted(&rect, cam.width, cam.height, &cam.intrinsics(), plane, &mut ex)?;
    kf.sensor_image = distorted.to_vec();
    Ok(kf)
}

/// Build from the undistorted image of the level platform.
pub fn from_undistorted(
    undistorted: &[u8],
    width: u32,
    height: u32,
    k: &Intrinsics,
    plane: PlanePose,
    orb: &mut OrbExtractor,
) -> Result<ReferenceKeyframe> {
    extract(undistorted, undistorted, width, height, k, plane, orb)
}

/// The same reference with its features extracted from `sensor_image`
/// by `orb`, an extractor on sensor frames (`OrbExtractor::on_sensor_frames`:
/// keypoints come out undistorted), so their descriptors see the lens as
/// keyframes on sensor frames do. None without a sensor image.
pub fn with_sensor_features(
    reference: &ReferenceKeyframe,
    orb: &mut OrbExtractor,
) -> Result<Option<ReferenceKeyframe>> {
    if reference.sensor_image.len() != reference.image.len() {
        return Ok(None);
    }
    let mut r = extract(
        &reference.sensor_image,
        &reference.image,
        reference.width,
        reference.height,
        &reference.intrinsics,
        reference.plane,
        orb,
    )?;
    r.sensor_image = reference.sensor_image.clone();
    r.texture = reference.texture;
    Ok(Some(r))
}

/// Features from `features_from` (keypoints in undistorted pixels), the image kept `undistorted`.
fn extract(
    features_from: &[u8],
    undistorted: &[u8],
    width: u32,
    height: u32,
    k: &Intrinsics,
    plane: PlanePose,
    orb: &mut OrbExtractor,
) -> Result<ReferenceKeyframe> {
    let mut kps = vec![Keypoint::default(); MAX_FEATURES];
    let mut desc = vec![[0u8; 32]; MAX_FEATURES];
    let n = orb.extract(features_from, width, height, &mut kps, &mut desc)?;
    let mut r = ReferenceKeyframe {
        plane,
        intrinsics: *k,
        width,
        height,
        pixels: Vec::with_capacity(n),
        points: Vec::with_capacity(n),
        descriptors: Vec::with_capacity(n),
        image: undistorted.to_vec(),
        sensor_image: Vec::new(),
        texture: None,
    };
    for i in 0..n {
        let Some(p) = plane.back_project(k, kps[i].x as f64, kps[i].y as f64) else { continue };
        if !plane.inside(&p) {
            continue; // background: it does not tilt with the platform, it must not vote
        }
        r.pixels.push([kps[i].x, kps[i].y]);
        r.points.push([p.x as f32, p.y as f32, 0.0]);
        r.descriptors.push(desc[i]);
    }
    if r.len() < MIN_REFERENCE_FEATURES {
        return Err(MeasureError::TooFewReferenceFeatures { found: r.len(), need: MIN_REFERENCE_FEATURES });
    }
    Ok(r)
}

/// The reference keyframe of a dataset: reference.yaml's plane and its image.
pub fn dataset_reference(ds: &Dataset, vision: &VisionConfig) -> Result<ReferenceKeyframe> {
    let r = &ds.reference;
    let mut img = vec![0u8; ds.frame_len()];
    PngLoader::new().load_gray(&ds.reference_image_path(), &mut img)?;
    let plane = PlanePose::from_rvec_tvec(r.plane_rvec, r.plane_tvec, r.pivot, r.platform_extent);
    build_reference(&ds.camera, &img, plane, &vision.orb)
        .map_err(|e| MeasureError::DatasetReference { path: ds.reference_image_path(), source: Box::new(e) })
}
