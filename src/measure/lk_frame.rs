//! OpenCV's LK at full resolution only, without building a pyramid: the
//! image in a zero-bordered buffer (as OpenCV lays out pyramid levels) and
//! its Scharr derivatives computed only in the windows LK reads, passed to
//! `calcOpticalFlowPyrLK` as one-level pyramids. The track stage's backward
//! pass and the keyframe refiner's template use them.

use crate::measure::error::{MeasureError, Result};
use opencv::core::{self, Mat, Point2f, Vector};
use opencv::prelude::*;

/// An image at full resolution only, as LK's "pyramid" with one level: the
/// image (the tracker's frame, photometry adjusted, or the refiner's
/// template mosaic) written into the interior of a zero-bordered buffer,
/// and the Scharr derivatives LK needs of its first image, computed only in
/// the windows it reads. Passing these as 1- and 2-element
/// pyramids makes LK run at full resolution without building (or
/// allocating) anything.
pub(crate) struct FullRes {
    /// The frame: a `w`×`h` view into a buffer with a `border`-px zero border.
    pub(crate) img: Mat,
    /// Scharr derivatives (dx, dy as i16 pairs, CV_16SC2), same layout.
    pub(crate) deriv: Mat,
    /// `[img]`: the frame as LK's next image.
    pub(crate) next: Vector<Mat>,
    /// `[img, deriv]`: the frame as LK's template (the backward pass).
    pub(crate) prev: Vector<Mat>,
}

/// Rows 0..`h` of the `w`-px wide 8-bit view `m` (the interior of a
/// `bordered` buffer) as one mutable slice, and its row step: pixel (x, y)
/// is element y·step + x.
pub(crate) fn view_rows_mut(m: &mut Mat, w: usize, h: usize) -> Result<(&mut [u8], usize)> {
    if !(m.typ() == core::CV_8UC1 && m.cols() as usize >= w && m.rows() as usize >= h && h > 0) {
        return Err(MeasureError::NotAView { width: w, height: h });
    }
    let step = m.step1(0)?;
    // SAFETY: a view into a live buffer whose rows 0..h span (h-1)*step + w bytes from its first element.
    let rows = unsafe { std::slice::from_raw_parts_mut(m.data_mut(), (h - 1) * step + w) };
    Ok((rows, step))
}

/// `view_rows_mut`, read only.
pub(crate) fn view_rows(m: &Mat, w: usize, h: usize) -> Result<(&[u8], usize)> {
    if !(m.typ() == core::CV_8UC1 && m.cols() as usize >= w && m.rows() as usize >= h && h > 0) {
        return Err(MeasureError::NotAView { width: w, height: h });
    }
    let step = m.step1(0)?;
    // SAFETY: as view_rows_mut.
    let rows = unsafe { std::slice::from_raw_parts(m.data(), (h - 1) * step + w) };
    Ok((rows, step))
}

/// A `w`×`h` view into a new zero-filled buffer of type `typ` with a `b`-px
/// border on every side (as OpenCV lays out its pyramid levels). The view
/// keeps the buffer alive (reference count) and is marked a submatrix, so
/// buildOpticalFlowPyramid can take it as its level 0 without a copy.
pub(crate) fn bordered(w: i32, h: i32, b: i32, typ: i32) -> Result<Mat> {
    let mut m = Mat::new_rows_cols_with_default(h + 2 * b, w + 2 * b, typ, core::Scalar::all(0.0))?;
    let mut roi = Mat::roi_mut(&mut m, core::Rect::new(b, b, w, h))?;
    Ok(roi.adjust_roi(0, 0, 0, 0)?)
}

/// Another header on `m`'s data (no copy): adjustROI by nothing returns a
/// copy of the header, sharing the buffer and its reference count.
pub(crate) fn shared_header(m: &mut Mat) -> Result<Mat> {
    Ok(m.adjust_roi(0, 0, 0, 0)?)
}

impl FullRes {
    pub(crate) fn new(w: i32, h: i32, border: i32) -> Result<Self> {
        let mut img = bordered(w, h, border, core::CV_8UC1)?;
        let mut deriv = bordered(w, h, border, core::CV_16SC2)?;
        let mut next = Vector::new();
        next.push(shared_header(&mut img)?);
        let mut prev = Vector::new();
        prev.push(shared_header(&mut img)?);
        prev.push(shared_header(&mut deriv)?);
        Ok(FullRes { img, deriv, next, prev })
    }
}

/// Scharr derivatives of `img` (a `w`×`h` CV_8UC1 view) into `deriv` (the
/// same size, CV_16SC2: dx, dy) in the window LK reads around each point of
/// `pts` (window `win`, plus one pixel for its interpolation and one for
/// rounding): the very values OpenCV's calcScharrDeriv gives there
/// (vertical 3·10·3 smoothing then a horizontal difference for dx, and the
/// transpose for dy; reflect-101 at the image edges), for a few thousand
/// pixels instead of the whole frame. Pixels outside the image are left as
/// they are (the zero border).
pub(crate) fn scharr_windows(img: &Mat, deriv: &mut Mat, pts: &[Point2f], win: i32) -> Result<()> {
    let (w, h) = (img.cols(), img.rows());
    let matching = w >= 2
        && h >= 2
        && deriv.cols() == w
        && deriv.rows() == h
        && deriv.typ() == core::CV_16SC2
        && img.typ() == core::CV_8UC1;
    if !matching {
        return Err(MeasureError::Misuse {
            part: "scharr_windows",
            problem: "image and derivative buffers do not match",
        });
    }
    let (s, ds) = (img.step1(0)?, deriv.step1(0)?);
    // SAFETY: both are views into live buffers whose rows 0..h span
    // (h-1)*step + width elements from the view's first element.
    let src = unsafe { std::slice::from_raw_parts(img.data(), (h as usize - 1) * s + w as usize) };
    let dst = unsafe {
        std::slice::from_raw_parts_mut(deriv.data_mut().cast::<i16>(), (h as usize - 1) * ds + 2 * w as usize)
    };
    let reflect = |i: i32, n: i32| {
        if i < 0 {
            1
        } else if i >= n {
            n - 2
        } else {
            i
        }
    };
    let half = (win - 1) as f32 * 0.5;
    // One window row: vertical smoothing (t0) and difference (t1) of the
    // columns x0-1 ..= x1, then the horizontal passes.
    const MAX_W: usize = 31 + 3 + 2;
    let (mut t0, mut t1) = ([0i32; MAX_W], [0i32; MAX_W]);
    for p in pts {
        if !(p.x.is_finite() && p.y.is_finite()) {
            continue;
        }
        // LK reads the window from floor(p - half) on, win + 1 pixels wide (bilinear).
        let (x0, y0) = ((p.x - half).floor() as i32 - 1, (p.y - half).floor() as i32 - 1);
        let (x1, y1) = ((x0 + win + 3).min(w), (y0 + win + 3).min(h));
        let (x0, y0) = (x0.max(0), y0.max(0));
        if x0 >= x1 || y0 >= y1 {
            continue;
        }
        let n = (x1 - x0) as usize;
        for y in y0..y1 {
            let (r0, r1, r2) = (reflect(y - 1, h) as usize * s, y as usize * s, reflect(y + 1, h) as usize * s);
            if x0 >= 1 && x1 < w {
                // Inside the image: the columns x0-1 ..= x1 straight from the rows.
                let c = (x0 - 1) as usize;
                let (a, b, d) =
                    (&src[r0 + c..r0 + c + n + 2], &src[r1 + c..r1 + c + n + 2], &src[r2 + c..r2 + c + n + 2]);
                for k in 0..n + 2 {
                    t0[k] = 3 * (a[k] as i32 + d[k] as i32) + 10 * b[k] as i32;
                    t1[k] = d[k] as i32 - a[k] as i32;
                }
            } else {
                // At the left or right edge: reflect-101 columns.
                for k in 0..n + 2 {
                    let x = reflect(x0 - 1 + k as i32, w) as usize;
                    t0[k] = 3 * (src[r0 + x] as i32 + src[r2 + x] as i32) + 10 * src[r1 + x] as i32;
                    t1[k] = src[r2 + x] as i32 - src[r0 + x] as i32;
                }
            }
            let row = &mut dst[y as usize * ds + 2 * x0 as usize..y as usize * ds + 2 * x1 as usize];
            for k in 0..n {
                row[2 * k] = (t0[k + 2] - t0[k]) as i16;
                row[2 * k + 1] = (3 * (t1[k] + t1[k + 2]) + 10 * t1[k + 1]) as i16;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::Size;
    use opencv::video;

    /// The windowed Scharr derivatives are exactly OpenCV's (buildOpticalFlowPyramid's level-0 derivatives), edges included.
    #[test]
    fn scharr_windows_match_opencv() {
        let (w, h, win) = (67i32, 41i32, 9i32);
        let mut img = vec![0u8; (w * h) as usize];
        let mut s = 12345u32;
        for v in img.iter_mut() {
            s = s.wrapping_mul(1_103_515_245).wrapping_add(12345);
            *v = (s >> 16) as u8;
        }
        let m = Mat::new_rows_cols_with_data::<u8>(h, w, &img).unwrap();
        let mut pyr: Vector<Mat> = Vector::new();
        video::build_optical_flow_pyramid(
            &m,
            &mut pyr,
            Size::new(win, win),
            0,
            true,
            core::BORDER_REFLECT_101,
            core::BORDER_CONSTANT,
            false,
        )
        .unwrap();
        let want = pyr.get(1).unwrap();
        let mut full = FullRes::new(w, h, win + 1).unwrap();
        m.copy_to(&mut full.img).unwrap();
        // Windows at the corners, the edges and inside; a sentinel marks what is not written.
        let pts = [
            Point2f::new(0.2, 0.7),
            Point2f::new(66.5, 40.9),
            Point2f::new(33.3, 20.1),
            Point2f::new(5.0, 39.5),
            Point2f::new(60.7, 1.2),
        ];
        let sentinel = core::Vec2s::from([i16::MIN, i16::MIN]);
        full.deriv.set_to(&core::Scalar::all(i16::MIN as f64), &core::no_array()).unwrap();
        scharr_windows(&full.img, &mut full.deriv, &pts, win).unwrap();
        let mut compared = 0;
        for y in 0..h {
            for x in 0..w {
                let got = *full.deriv.at_2d::<core::Vec2s>(y, x).unwrap();
                if got != sentinel {
                    assert_eq!(got, *want.at_2d::<core::Vec2s>(y, x).unwrap(), "at ({x}, {y})");
                    compared += 1;
                }
            }
        }
        // Every pixel LK reads for each point (its window and one more for the interpolation) was written.
        let half = (win - 1) as f32 * 0.5;
        for p in &pts {
            let (x0, y0) = ((p.x - half).floor() as i32, (p.y - half).floor() as i32);
            for y in y0.max(0)..(y0 + win + 1).min(h) {
                for x in x0.max(0)..(x0 + win + 1).min(w) {
                    assert_ne!(
                        *full.deriv.at_2d::<core::Vec2s>(y, x).unwrap(),
                        sentinel,
                        "({x}, {y}) of the window at {p:?} not written"
                    );
                }
            }
        }
        assert!(compared >= 3 * 81, "{compared} pixels compared");
        // The border of the derivative buffer stays zero.
        let mut whole = shared_header(&mut full.deriv).unwrap();
        let _ = whole.adjust_roi(win + 1, win + 1, win + 1, win + 1).unwrap();
        assert_eq!(*whole.at_2d::<core::Vec2s>(0, 0).unwrap(), core::Vec2s::default());
    }
}
