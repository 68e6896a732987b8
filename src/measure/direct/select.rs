//! The pixels the direct method aligns: per cell of the reference image the
//! most textured pixel of the platform, with its point on the level plane,
//! its brightness and the block it belongs to (for the covariance).

use super::DirectConfig;
use crate::measure::error::{ensure, MeasureError, Result};
use crate::reference::ReferenceKeyframe;

/// Pixels this far (px) inside the platform's extent only: a window that
/// straddles the edge sees the floor once the platform tilts.
const EDGE_MARGIN_PX: f64 = 4.0;

/// The reference's pixels, picked once (`select`).
pub(super) struct Selection {
    /// Point on the level plane (x, y; z = 0), metres.
    pub plane_xy: Vec<[f64; 2]>,
    /// The reference's brightness there (gray levels).
    pub value: Vec<f32>,
    /// The block of the reference the pixel lies in.
    pub cluster: Vec<u16>,
    pub clusters: usize,
}

/// The reference's gradient (Sobel, gray levels per pixel) squared at (x, y), inside a 1-px border.
fn gradient_sq(img: &[f32], w: usize, x: usize, y: usize) -> f32 {
    let p = |dx: isize, dy: isize| img[(y as isize + dy) as usize * w + (x as isize + dx) as usize];
    let gx = (p(1, -1) + 2.0 * p(1, 0) + p(1, 1) - p(-1, -1) - 2.0 * p(-1, 0) - p(-1, 1)) / 8.0;
    let gy = (p(-1, 1) + 2.0 * p(0, 1) + p(1, 1) - p(-1, -1) - 2.0 * p(0, -1) - p(1, -1)) / 8.0;
    gx * gx + gy * gy
}

/// Pick the pixels of `img` (the rectified reference, blurred as the frames
/// will be) by `cfg`, on `reference`'s plane.
pub(super) fn select(reference: &ReferenceKeyframe, img: &[f32], cfg: &DirectConfig) -> Result<Selection> {
    let (w, h) = (reference.width as usize, reference.height as usize);
    let k = &reference.intrinsics;
    let plane = &reference.plane;
    // The extent, shrunk by the edge margin at the platform's distance.
    let margin = EDGE_MARGIN_PX * plane.t_ref.norm() / k.fx;
    let on_platform = |x: usize, y: usize| -> Option<[f64; 2]> {
        let p = plane.back_project(k, x as f64, y as f64)?;
        match plane.extent {
            None => Some([p.x, p.y]),
            Some([x0, x1, y0, y1]) => {
                (p.x >= x0 + margin && p.x <= x1 - margin && p.y >= y0 + margin && p.y <= y1 - margin)
                    .then_some([p.x, p.y])
            }
        }
    };
    let cell = cfg.cell_px as usize;
    // Each cell's best pixel on the platform: (gradient², x, y, its point on the plane).
    let mut best: Vec<(f32, usize, usize, [f64; 2])> = Vec::new();
    // Two pixels from the image's edge: the frame's samples and their differences stay inside.
    let border = 2;
    for cy in (border..h - border).step_by(cell) {
        for cx in (border..w - border).step_by(cell) {
            let mut top: Option<(f32, usize, usize)> = None;
            for y in cy..(cy + cell).min(h - border) {
                for x in cx..(cx + cell).min(w - border) {
                    let g = gradient_sq(img, w, x, y);
                    if top.is_none_or(|t| g > t.0) {
                        top = Some((g, x, y));
                    }
                }
            }
            if let Some((g, x, y)) = top {
                if let Some(p) = on_platform(x, y) {
                    best.push((g, x, y, p));
                }
            }
        }
    }
    ensure!(!best.is_empty(), MeasureError::NoPlatformPixel { part: "[direct]" });
    let mut g: Vec<f32> = best.iter().map(|b| b.0).collect();
    let p90 = g.len() * 9 / 10;
    let floor = *g.select_nth_unstable_by(p90, |a, b| a.total_cmp(b)).1;
    // Shares are of the gradient, the values squared.
    let threshold = floor * cfg.min_gradient_share * cfg.min_gradient_share;
    let cols = w.div_ceil(cfg.cluster_px as usize);
    let mut s = Selection { plane_xy: Vec::new(), value: Vec::new(), cluster: Vec::new(), clusters: 0 };
    for &(_, x, y, p) in best.iter().filter(|b| b.0 >= threshold && b.0 > 0.0) {
        s.plane_xy.push(p);
        s.value.push(img[y * w + x]);
        let c = (y / cfg.cluster_px as usize) * cols + x / cfg.cluster_px as usize;
        s.cluster.push(c as u16);
    }
    s.clusters = cols * h.div_ceil(cfg.cluster_px as usize);
    ensure!(
        s.plane_xy.len() >= 100,
        MeasureError::TooFewPoints {
            part: "[direct]",
            what: "textured pixels",
            found: s.plane_xy.len(),
            need: 100,
            hint: "the platform's texture is too weak for the direct method; set [direct] enabled = false"
        }
    );
    Ok(s)
}
