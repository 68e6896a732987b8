//! The good-to-track points of the reference platform: one minimum-eigenvalue
//! corner per grid cell, clear of the platform's edges. The refiner picks its
//! points with it, and the tracker its grid (`seed_points = "grid"`).

use crate::measure::error::{ensure, MeasureError, Result};
use crate::reference::ReferenceKeyframe;
use opencv::core::{self, Mat, Point, Scalar, Size};
use opencv::imgproc;
use opencv::prelude::*;

/// Reference pixels and platform points of the picked points.
pub(crate) type PickedPoints = (Vec<[f64; 2]>, Vec<[f32; 3]>);

/// The good-to-track points of the reference platform (`rect`, its rectified
/// image): the image is cut into square cells about as many as `points` over
/// the platform, and each cell gives its strongest minimum-eigenvalue corner,
/// if at least `min_quality` of the strongest cell's. Only pixels at least
/// `margin` px inside the platform are candidates (an LK window's half and
/// a margin), so no window straddles the platform's edge.
pub(crate) fn pick_points(
    rect: &Mat,
    reference: &ReferenceKeyframe,
    points: usize,
    margin: i32,
    min_quality: f64,
) -> Result<PickedPoints> {
    let (w, h) = (rect.cols(), rect.rows());
    let k = reference.intrinsics;
    let plane = &reference.plane;
    let mut on_platform = Mat::new_rows_cols_with_default(h, w, core::CV_8U, Scalar::all(0.0))?;
    for v in 0..h {
        for u in 0..w {
            if plane.back_project(&k, u as f64, v as f64).is_some_and(|p| plane.inside(&p)) {
                *on_platform.at_2d_mut::<u8>(v, u)? = 255;
            }
        }
    }
    // (With the high-pass, the caller's margin keeps a window's local mean
    // off the floor too: the floor does not move with the platform.)
    let kernel = imgproc::get_structuring_element(
        imgproc::MORPH_RECT,
        Size::new(2 * margin + 1, 2 * margin + 1),
        Point::new(-1, -1),
    )?;
    let mut mask = Mat::default();
    // Constant 0 border: the image edge counts as off the platform.
    imgproc::erode(&on_platform, &mut mask, &kernel, Point::new(-1, -1), 1, core::BORDER_CONSTANT, Scalar::all(0.0))?;
    let area = core::count_non_zero(&mask)? as f64;
    ensure!(area > 0.0, MeasureError::NoPlatformInterior { part: "refine" });
    let mut eig = Mat::default();
    imgproc::corner_min_eigen_val(rect, &mut eig, 5, 3, core::BORDER_REFLECT_101)?;
    let mb = mask.data_bytes()?;
    let eb = eig.data_typed::<f32>()?;
    let (wu, hu) = (w as usize, h as usize);
    // Grow the cell until the cells touching the platform are no more than asked for.
    let mut cell = (area / points as f64).sqrt().max(4.0);
    let mut best: Vec<(f32, usize)>;
    loop {
        let c = cell.ceil() as usize;
        let (gx, gy) = (wu.div_ceil(c), hu.div_ceil(c));
        best = vec![(0.0, usize::MAX); gx * gy];
        for v in 0..hu {
            for u in 0..wu {
                let i = v * wu + u;
                if mb[i] == 0 {
                    continue;
                }
                let b = &mut best[(v / c) * gx + u / c];
                if b.1 == usize::MAX || eb[i] > b.0 {
                    *b = (eb[i], i);
                }
            }
        }
        if best.iter().filter(|b| b.1 != usize::MAX).count() <= points {
            break;
        }
        cell *= 1.01;
    }
    let strongest = best.iter().filter(|b| b.1 != usize::MAX).map(|b| b.0).fold(0.0f32, f32::max);
    let floor = strongest * min_quality as f32;
    let (mut px, mut pts) = (Vec::new(), Vec::new());
    for &(e, i) in &best {
        if i == usize::MAX || e < floor || e <= 0.0 {
            continue;
        }
        let (u, v) = ((i % wu) as f64, (i / wu) as f64);
        let Some(p) = plane.back_project(&k, u, v) else { continue };
        px.push([u, v]);
        pts.push([p.x as f32, p.y as f32, 0.0]);
    }
    Ok((px, pts))
}
