//! The accuracy a reference's texture allows (`measure::texture_bound`), at
//! commissioning and for the synthetic cell: the sensor noise measured from
//! frames of the still platform, the bound, its comparison with the
//! synthetic cell's rendered texture laid on the same platform, and what a
//! plant engineer can do about a weak one.

use crate::camera::CameraModel;
use crate::geometry::tilt::Tilt;
use crate::measure::noise::{single_image_sigma, temporal_sigma};
use crate::measure::refine::RefineConfig;
use crate::measure::texture_bound::{texture_bound, Noise};
use crate::reference::{ReferenceKeyframe, TextureBound};
use crate::source::synthetic::render::{FrameParams, Renderer};
use crate::source::synthetic::SceneConfig;
use anyhow::{anyhow, Result};

/// A bound this many times the rendered texture's is a weak texture.
const WEAK_FACTOR: f64 = 2.0;

/// One frame's noise from `frames` of the still platform: their spread per
/// pixel, or with one frame an estimate from that image (`noise`).
pub fn measured_noise(frames: &[&[u8]], width: usize, height: usize) -> Result<Noise> {
    let sigma = match frames {
        [one] => single_image_sigma(one, width, height),
        many => temporal_sigma(many),
    }
    .ok_or_else(|| anyhow!("cannot measure the sensor noise: every pixel of the reference image is clipped"))?;
    // A noiseless image (a rendered one) still has the rounding to 8 bits.
    Ok(Noise { sigma: sigma.max((1.0f64 / 12.0).sqrt()), frames: frames.len() as u32 })
}

/// The synthetic cell's texture laid on `kf`'s platform, as `cam` sees it
/// from the same pose, without noise: a random texture of known richness.
fn rendered_texture(kf: &ReferenceKeyframe, cam: &CameraModel) -> Option<Vec<u8>> {
    let extent = kf.plane.extent.or_else(|| features_extent(kf))?;
    let r = kf.plane.r_ref.scaled_axis();
    let scene = SceneConfig {
        plane_rvec: [r.x, r.y, r.z],
        plane_tvec: [kf.plane.t_ref.x, kf.plane.t_ref.y, kf.plane.t_ref.z],
        pivot: [kf.plane.pivot.x, kf.plane.pivot.y, kf.plane.pivot.z],
        platform_extent: extent,
        ..SceneConfig::default()
    };
    let renderer = Renderer::try_new(cam, &scene).ok()?;
    let mut img = vec![0u8; (cam.width * cam.height) as usize];
    renderer.render(&FrameParams::clean(Tilt::default()), &mut img);
    Some(img)
}

/// Around the reference's features, when no extent is given.
fn features_extent(kf: &ReferenceKeyframe) -> Option<[f64; 4]> {
    let mut e = [f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY];
    for p in &kf.points {
        e = [e[0].min(p[0] as f64), e[1].max(p[0] as f64), e[2].min(p[1] as f64), e[3].max(p[1] as f64)];
    }
    (e[0] < e[1] && e[2] < e[3]).then_some(e)
}

/// The bound for `kf` with `noise`, with the rendered texture's beside it
/// (only on a sensor image: the renderer draws what the sensor sees).
pub fn bound_of(
    kf: &ReferenceKeyframe,
    cam: &CameraModel,
    refine: &RefineConfig,
    noise: Noise,
) -> Result<TextureBound> {
    let speckle = if kf.sensor_image.len() == kf.image.len() { rendered_texture(kf, cam) } else { None };
    Ok(texture_bound(kf, cam, refine, noise, speckle.as_deref())?)
}

/// What `tiltcam reference` prints of the bound, and what to do about it.
pub fn lines(b: &TextureBound) -> Vec<String> {
    let noise = match b.frames {
        0 => format!("noise σ {:.2} gray levels (reference rendered without noise)", b.noise_sigma),
        1 => format!("noise σ {:.2} gray levels, estimated from the one image", b.noise_sigma),
        n => format!("noise σ {:.2} gray levels, from the spread of the {n} frames", b.noise_sigma),
    };
    let mut out = vec![
        format!(
            "bound     the texture allows tilt σ ≥ {:.4}° x, {:.4}° y over the refined points ({noise})",
            b.points_deg[0], b.points_deg[1]
        ),
        format!(
            "          and ≥ {:.4}° x, {:.4}° y over every pixel of the platform (the direct method's best)",
            b.platform_deg[0], b.platform_deg[1]
        ),
    ];
    if let Some(s) = b.speckle_deg {
        let ratio = (b.platform_deg[0] / s[0]).max(b.platform_deg[1] / s[1]);
        if ratio > WEAK_FACTOR {
            out.push(format!(
                "advice    texture weak ({ratio:.1}× the bound of a random texture here): a speckle label over the platform, as fine as the synthetic cell's texture, would bring it to {:.4}° x, {:.4}° y",
                s[0], s[1]
            ));
        } else {
            out.push(format!(
                "          a random texture as fine as the synthetic cell's would allow {:.4}° x, {:.4}° y here: this texture is rich enough",
                s[0], s[1]
            ));
        }
    }
    if b.frames == 1 {
        out.push(
            "advice    give --image several frames of the still platform: their spread measures the noise, and their mean lowers the reference's".into(),
        );
    }
    out
}

/// Level frames rendered to measure the synthetic cell's noise.
const SYNTHETIC_NOISE_FRAMES: u64 = 8;

/// The bound for the synthetic cell's reference (rendered without noise):
/// its sensor noise measured, as at commissioning, from level frames
/// rendered with the cell's `noise_sigma`.
pub fn synthetic_cell_bound(
    cam: &CameraModel,
    reference: &ReferenceKeyframe,
    noise_sigma: f64,
    refine: &RefineConfig,
) -> Result<TextureBound> {
    let renderer = Renderer::try_new(cam, &SceneConfig::default()).map_err(|e| anyhow!("{e}"))?;
    let frames: Vec<Vec<u8>> = (0..SYNTHETIC_NOISE_FRAMES)
        .map(|seed| {
            let mut img = vec![0u8; (cam.width * cam.height) as usize];
            let p = FrameParams { noise_sigma, noise_seed: seed + 1, ..FrameParams::clean(Tilt::default()) };
            renderer.render(&p, &mut img);
            img
        })
        .collect();
    let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    let measured = measured_noise(&refs, cam.width as usize, cam.height as usize)?;
    bound_of(reference, cam, refine, Noise { frames: 0, ..measured })
}
