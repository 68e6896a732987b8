//! The live image: a frame as the sensor delivered it, with what the
//! appliance made of it drawn over it (the platform's outline and axes at
//! the measured pose, the points the fit kept and refused, the tilt), and
//! the commissioning aids measured on the platform's box (focus, exposure),
//! encoded as JPEG. Runs on the web thread only.

use super::error::WebError;
use crate::camera::CameraModel;
use crate::measure::track::PointReason;
use crate::messages::InvalidReason;
use crate::telemetry::view_frames::{ViewImage, ViewOverlay, ViewRefused};
use nalgebra::{Matrix3, Vector3};
use opencv::core::{Mat, Point, Scalar, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use serde::Serialize;

/// What is drawn from: the camera (to project with its distortion) and the
/// platform's extent in its own frame (x0, y0, x1, y1, metres; z = 0).
#[derive(Debug, Clone)]
pub struct Scene {
    pub camera: CameraModel,
    pub platform: [f64; 4],
}

/// Focus and exposure on the platform's box (the whole frame without a pose).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Aids {
    /// Mean squared gray-level step between neighbours: higher is sharper.
    pub focus: f64,
    /// Share of pixels at 250 or more, and at 5 or less.
    pub clipped_bright: f64,
    pub clipped_dark: f64,
    /// Where they were measured: x0, y0, x1, y1 (sensor pixels).
    pub region: [u32; 4],
    /// The live image's points by what became of them, in `PointReason::ALL`'s order.
    pub points: [u32; 6],
}

/// Each `PointReason`'s colour (r, g, b), in `PointReason::ALL`'s order (the
/// page's legend takes them from `/api/point_reasons`).
pub const REASON_RGB: [(f64, f64, f64); 6] = [
    (40.0, 220.0, 80.0),   // kept
    (240.0, 50.0, 50.0),   // fit outlier
    (230.0, 80.0, 230.0),  // lost by LK
    (60.0, 220.0, 230.0),  // forward-backward
    (255.0, 150.0, 40.0),  // patch differs
    (200.0, 200.0, 200.0), // left the image
];

/// A `PointReason` as the page's legend lists it: its name and the colour the overlay draws it in.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReasonColour {
    pub name: &'static str,
    /// CSS: `rgb(r, g, b)`.
    pub colour: String,
}

/// Every `PointReason` in `PointReason::ALL`'s order (that of `Aids::points`), for `/api/point_reasons`.
pub fn reason_colours() -> Vec<ReasonColour> {
    let colour = |r: PointReason| {
        let (red, green, blue) = REASON_RGB[r as usize];
        format!("rgb({red}, {green}, {blue})")
    };
    PointReason::ALL.iter().map(|&r| ReasonColour { name: r.name(), colour: colour(r) }).collect()
}

/// One rendered frame.
pub struct Rendered {
    pub seq: u64,
    pub jpeg: Vec<u8>,
    pub aids: Aids,
}

const JPEG_QUALITY: i32 = 80;

fn bgr(r: f64, g: f64, b: f64) -> Scalar {
    Scalar::new(b, g, r, 0.0)
}

impl Scene {
    /// Sensor pixel of a platform point (x, y, z metres) at `pose`.
    fn project(&self, pose: &([f64; 9], [f64; 3]), p: [f64; 3]) -> Option<Point> {
        let r = Matrix3::from_row_slice(&pose.0);
        let c = r * Vector3::from(p) + Vector3::from(pose.1);
        let px = self.camera.project_distorted(&c)?;
        (px.x.is_finite() && px.y.is_finite()).then(|| Point::new(px.x.round() as i32, px.y.round() as i32))
    }

    /// Sensor pixel of an undistorted pixel (where the fit's pairs are).
    fn distort(&self, u: f32, v: f32) -> Point {
        let c = &self.camera;
        let (xd, yd) = c.distort_normalized((u as f64 - c.cx) / c.fx, (v as f64 - c.cy) / c.fy);
        Point::new((c.fx * xd + c.cx).round() as i32, (c.fy * yd + c.cy).round() as i32)
    }

    /// The platform's corners at `pose`, in sensor pixels.
    fn outline(&self, pose: &([f64; 9], [f64; 3])) -> Option<[Point; 4]> {
        let [x0, y0, x1, y1] = self.platform;
        Some([
            self.project(pose, [x0, y0, 0.0])?,
            self.project(pose, [x1, y0, 0.0])?,
            self.project(pose, [x1, y1, 0.0])?,
            self.project(pose, [x0, y1, 0.0])?,
        ])
    }
}

/// Focus and exposure of `img` inside `region` (clamped to the frame).
pub fn aids(img: &ViewImage, region: [i64; 4]) -> Aids {
    let (w, h) = (img.width as i64, img.height as i64);
    let x0 = region[0].clamp(0, w - 1) as usize;
    let y0 = region[1].clamp(0, h - 1) as usize;
    let x1 = region[2].clamp(x0 as i64 + 1, w - 1) as usize;
    let y1 = region[3].clamp(y0 as i64 + 1, h - 1) as usize;
    let (mut energy, mut bright, mut dark, mut n) = (0u64, 0u64, 0u64, 0u64);
    for y in y0..y1 {
        let row = &img.pixels[y * img.width as usize..];
        let below = &img.pixels[(y + 1) * img.width as usize..];
        for x in x0..x1 {
            let p = row[x] as i64;
            let (dx, dy) = (row[x + 1] as i64 - p, below[x] as i64 - p);
            energy += (dx * dx + dy * dy) as u64;
            bright += (p >= 250) as u64;
            dark += (p <= 5) as u64;
            n += 1;
        }
    }
    let n = n.max(1) as f64;
    Aids {
        focus: energy as f64 / n,
        clipped_bright: bright as f64 / n,
        clipped_dark: dark as f64 / n,
        region: [x0 as u32, y0 as u32, x1 as u32, y1 as u32],
        points: [0; 6],
    }
}

/// Draw `overlay` and the tracks `refused` (each when it is this frame's) over `img` and encode it.
pub fn render(
    img: &ViewImage,
    overlay: Option<&ViewOverlay>,
    refused: Option<&ViewRefused>,
    scene: &Scene,
) -> Result<Rendered, WebError> {
    let gray = Mat::new_rows_cols_with_data::<u8>(img.height as i32, img.width as i32, &img.pixels)
        .map_err(|source| WebError::Render { what: "the frame as an image", source })?;
    let mut out = Mat::default();
    imgproc::cvt_color_def(&gray, &mut out, imgproc::COLOR_GRAY2BGR)?;
    let overlay = overlay.filter(|o| o.head.seq == img.seq);
    let outline = overlay.and_then(|o| o.head.pose.as_ref()).and_then(|p| scene.outline(p));
    let region = match &outline {
        Some(c) => [
            c.iter().map(|p| p.x).min().unwrap_or(0) as i64,
            c.iter().map(|p| p.y).min().unwrap_or(0) as i64,
            c.iter().map(|p| p.x).max().unwrap_or(0) as i64,
            c.iter().map(|p| p.y).max().unwrap_or(0) as i64,
        ],
        None => [0, 0, img.width as i64, img.height as i64],
    };
    let mut aids = aids(img, region);
    let (green, red, amber, blue, white) = (
        bgr(40.0, 220.0, 80.0),
        bgr(240.0, 50.0, 50.0),
        bgr(250.0, 180.0, 30.0),
        bgr(60.0, 140.0, 255.0),
        bgr(255.0, 255.0, 255.0),
    );
    let line = |m: &mut Mat, a: Point, b: Point, c: Scalar, t: i32| imgproc::line(m, a, b, c, t, imgproc::LINE_AA, 0);
    let text = |m: &mut Mat, s: &str, at: Point, c: Scalar| {
        imgproc::put_text(m, s, at, imgproc::FONT_HERSHEY_SIMPLEX, 0.55, c, 1, imgproc::LINE_AA, false)
    };
    let colour = |r: PointReason| {
        let (r, g, b) = REASON_RGB[r as usize];
        bgr(r, g, b)
    };
    if let Some(o) = overlay {
        // The tracks the tracker refused (crosses, by reason), then the points the
        // fit was given: kept (green circles) and refused as outliers (red dots).
        if let Some(r) = refused.filter(|r| r.seq == img.seq) {
            for &([u, v], why) in &r.refusals.points {
                let at = scene.distort(u, v);
                imgproc::draw_marker(&mut out, at, colour(why), imgproc::MARKER_TILTED_CROSS, 6, 1, imgproc::LINE_8)?;
            }
            for (n, &c) in aids.points.iter_mut().zip(&r.refusals.counts) {
                *n += c;
            }
        }
        for p in &o.points {
            let kept = p.reason == PointReason::Kept;
            let fill = if kept { 1 } else { -1 };
            imgproc::circle(&mut out, scene.distort(p.u, p.v), 2, colour(p.reason), fill, imgproc::LINE_8, 0)?;
        }
        if let (Some(c), Some(pose)) = (&outline, &o.head.pose) {
            for i in 0..4 {
                line(&mut out, c[i], c[(i + 1) % 4], amber, 2)?;
            }
            // The platform's axes from its centre, a third of its size long.
            let [x0, y0, x1, y1] = scene.platform;
            let (cx, cy, len) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0, (x1 - x0).abs().min((y1 - y0).abs()) / 3.0);
            if let Some(origin) = scene.project(pose, [cx, cy, 0.0]) {
                for (axis, colour, name) in
                    [([len, 0.0, 0.0], red, "x"), ([0.0, len, 0.0], green, "y"), ([0.0, 0.0, -len], blue, "z")]
                {
                    if let Some(end) = scene.project(pose, [cx + axis[0], cy + axis[1], axis[2]]) {
                        line(&mut out, origin, end, colour, 2)?;
                        text(&mut out, name, end + Point::new(4, -4), colour)?;
                    }
                }
            }
        }
        let h = &o.head;
        let status = match h.valid {
            true => format!("#{}  tilt x {:+.3}  y {:+.3} deg", h.seq, h.tilt_x_deg, h.tilt_y_deg),
            false => format!(
                "#{}  INVALID: {}",
                h.seq,
                InvalidReason::from_code(h.invalid_reason).map_or("unknown", |r| r.name())
            ),
        };
        text(&mut out, &status, Point::new(8, 20), if h.valid { white } else { red })?;
        let kept = o.points.iter().filter(|p| p.reason == PointReason::Kept).count() as u32;
        aids.points[PointReason::Kept as usize] = kept;
        aids.points[PointReason::FitOutlier as usize] = o.pairs.saturating_sub(kept);
        // The legend: each reason in its colour with its count, bottom left.
        let mut y = img.height as i32 - 10;
        for why in PointReason::ALL.iter().rev() {
            let line = format!("{} {}", aids.points[*why as usize], why.name());
            text(&mut out, &line, Point::new(8, y), colour(*why))?;
            y -= 18;
        }
    } else {
        text(&mut out, &format!("#{}  (no measurement of this frame)", img.seq), Point::new(8, 20), amber)?;
    }
    let mut jpeg = Vector::<u8>::new();
    let params = Vector::<i32>::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, JPEG_QUALITY]);
    imgcodecs::imencode(".jpg", &out, &mut jpeg, &params)
        .map_err(|source| WebError::Render { what: "JPEG encoding", source })?;
    Ok(Rendered { seq: img.seq, jpeg: jpeg.to_vec(), aids })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telemetry::view_frames::OverlayHead;

    #[test]
    fn focus_and_exposure_are_measured_in_the_region() {
        let (w, h) = (8u32, 6u32);
        // Left half black, right half white: one sharp edge, half the pixels clipped each way.
        let pixels = (0..h).flat_map(|_| (0..w).map(|x| if x < 4 { 0 } else { 255 })).collect();
        let img = ViewImage { seq: 1, width: w, height: h, pixels, ..Default::default() };
        let a = aids(&img, [0, 0, 8, 6]);
        assert!(a.clipped_bright > 0.3 && a.clipped_dark > 0.3, "{a:?}");
        assert!(a.focus > 0.0);
        let flat = aids(&img, [0, 0, 3, 6]);
        assert_eq!(flat.focus, 0.0, "no edge inside x 0..3: {flat:?}");
    }

    #[test]
    fn the_legend_lists_every_reason_in_its_overlay_colour() {
        let legend = reason_colours();
        let names: Vec<&str> = legend.iter().map(|r| r.name).collect();
        assert_eq!(names, ["kept", "fit outlier", "lost by LK", "forward-backward", "patch differs", "left the image"]);
        assert_eq!((legend[0].colour.as_str(), legend[5].colour.as_str()), ("rgb(40, 220, 80)", "rgb(200, 200, 200)"));
    }

    #[test]
    fn a_frame_encodes_as_jpeg_with_its_overlay() {
        let cam = CameraModel::study();
        let (w, h) = (cam.width, cam.height);
        let img = ViewImage { seq: 5, width: w, height: h, pixels: vec![128; (w * h) as usize], ..Default::default() };
        // The platform 0.5 m straight ahead of the camera.
        let pose = ([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.5]);
        let head = OverlayHead { seq: 5, valid: true, pose: Some(pose), ..Default::default() };
        let overlay = ViewOverlay { head, ..Default::default() };
        let scene = Scene { camera: cam, platform: [-0.05, -0.05, 0.05, 0.05] };
        let r = render(&img, Some(&overlay), None, &scene).unwrap();
        assert_eq!(&r.jpeg[..2], &[0xFF, 0xD8], "a JPEG starts with SOI");
        let [x0, _, x1, _] = r.aids.region;
        assert!(
            x0 < cam.cx as u32 && cam.cx as u32 > 0 && x1 > cam.cx as u32,
            "the box is around the centre: {:?}",
            r.aids
        );
    }
}
