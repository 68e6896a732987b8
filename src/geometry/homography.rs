//! Plane-to-image homographies and the pose they imply.
//!
//! `fit_homography*`: normalised DLT (Hartley), least squares over any number
//! of weighted pairs; `AᵀA` is accumulated in a fixed 9×9 and its smallest
//! eigenvector taken, so nothing is allocated whatever the number of points.
//! `homography_4pt`: the minimal solver for RANSAC, closed form through the
//! projective bases of the two quadruples. `pose_from_plane_homography`:
//! `H ~ [r1 r2 t]` for points on `z = 0` in normalised image coordinates.

use nalgebra::{Matrix3, Point2, SMatrix, SymmetricEigen, Vector3};

use super::se3::Se3;

/// Relative size under which a configuration is taken as degenerate
/// (collinear points, zero spread). Scale-free: compared with the spread².
const DEGENERATE_RATIO: f64 = 1e-9;

/// `x > 0` and finite (false for NaN): the guard used before every division.
#[inline]
pub(crate) fn positive_finite(x: f64) -> bool {
    x > 0.0 && x.is_finite()
}

/// Twice the signed area of the triangle (a, b, c).
#[inline]
pub(crate) fn cross2(a: &Point2<f64>, b: &Point2<f64>, c: &Point2<f64>) -> f64 {
    (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x)
}

/// Hartley's normalising similarity of one point set: centroid to the origin,
/// mean distance √2. Returned with the 2×2 scatter's eigenvalue ratio
/// (min/max), which is ~0 when the points are collinear.
fn hartley<I: Iterator<Item = (Point2<f64>, f64)> + Clone>(it: I) -> Option<(Matrix3<f64>, f64)> {
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for (p, w) in it.clone() {
        sw += w;
        sx += w * p.x;
        sy += w * p.y;
    }
    if !positive_finite(sw) {
        return None;
    }
    let (cx, cy) = (sx / sw, sy / sw);
    let (mut sd, mut cxx, mut cxy, mut cyy) = (0.0, 0.0, 0.0, 0.0);
    for (p, w) in it {
        let (dx, dy) = (p.x - cx, p.y - cy);
        sd += w * (dx * dx + dy * dy).sqrt();
        cxx += w * dx * dx;
        cxy += w * dx * dy;
        cyy += w * dy * dy;
    }
    let mean_dist = sd / sw;
    if !positive_finite(mean_dist) {
        return None;
    }
    // Eigenvalues of the 2×2 scatter, closed form.
    let tr = cxx + cyy;
    let disc = ((cxx - cyy) * (cxx - cyy) + 4.0 * cxy * cxy).sqrt();
    let (l_max, l_min) = (0.5 * (tr + disc), 0.5 * (tr - disc));
    let ratio = if l_max > 0.0 { (l_min / l_max).max(0.0) } else { 0.0 };
    let s = std::f64::consts::SQRT_2 / mean_dist;
    Some((Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0), ratio))
}

#[inline]
fn apply(t: &Matrix3<f64>, p: &Point2<f64>) -> Point2<f64> {
    // Similarities only: no division needed.
    Point2::new(t[(0, 0)] * p.x + t[(0, 2)], t[(1, 1)] * p.y + t[(1, 2)])
}

#[inline]
fn similarity_inverse(t: &Matrix3<f64>) -> Matrix3<f64> {
    let s = t[(0, 0)];
    Matrix3::new(1.0 / s, 0.0, -t[(0, 2)] / s, 0.0, 1.0 / s, -t[(1, 2)] / s, 0.0, 0.0, 1.0)
}

/// Map a point through a homography (None at infinity).
#[inline]
pub fn transfer(h: &Matrix3<f64>, p: &Point2<f64>) -> Option<Point2<f64>> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    if q.z.abs() < 1e-300 {
        return None;
    }
    Some(Point2::new(q.x / q.z, q.y / q.z))
}

/// Least-squares homography `dst ~ H·src` over weighted pairs `(src, dst, w)`
/// (normalised DLT). Pairs with `w <= 0` are ignored: that is how a mask is
/// applied. The iterator is walked three times, hence `Clone` (slices' and
/// zips' iterators are cheap to clone). Returns `H` scaled to unit Frobenius
/// norm, or None with fewer than 4 effective pairs or collinear points.
pub fn fit_homography_iter<I>(pairs: I) -> Option<Matrix3<f64>>
where
    I: Iterator<Item = (Point2<f64>, Point2<f64>, f64)> + Clone,
{
    let used = pairs.clone().filter(|(s, d, w)| *w > 0.0 && w.is_finite() && finite(s) && finite(d));
    if used.clone().count() < 4 {
        return None;
    }
    let (ts, rs) = hartley(used.clone().map(|(s, _, w)| (s, w)))?;
    let (td, rd) = hartley(used.clone().map(|(_, d, w)| (d, w)))?;
    if rs < DEGENERATE_RATIO || rd < DEGENERATE_RATIO {
        return None;
    }
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (s, d, w) in used {
        let s = apply(&ts, &s);
        let d = apply(&td, &d);
        // The two DLT rows of (x, y, 1) -> (u, v, 1):
        //   [0 0 0  -x -y -1   v x  v y  v]
        //   [x y 1   0  0  0  -u x -u y -u]
        let a1 = SMatrix::<f64, 9, 1>::from_column_slice(&[0.0, 0.0, 0.0, -s.x, -s.y, -1.0, d.y * s.x, d.y * s.y, d.y]);
        let a2 = SMatrix::<f64, 9, 1>::from_column_slice(&[s.x, s.y, 1.0, 0.0, 0.0, 0.0, -d.x * s.x, -d.x * s.y, -d.x]);
        ata.syger(w, &a1, &a1, 1.0);
        ata.syger(w, &a2, &a2, 1.0);
    }
    // syger fills the lower triangle only; mirror it for the eigen-solver.
    ata.fill_upper_triangle_with_lower_triangle();
    let eig = SymmetricEigen::new(ata);
    let (mut i_min, mut l_min, mut l_max) = (0, f64::INFINITY, 0.0f64);
    for (i, &l) in eig.eigenvalues.iter().enumerate() {
        if l < l_min {
            l_min = l;
            i_min = i;
        }
        l_max = l_max.max(l);
    }
    // A second (near-)null direction means the fit is not unique.
    let l_second =
        eig.eigenvalues.iter().enumerate().filter(|(i, _)| *i != i_min).map(|(_, &l)| l).fold(f64::INFINITY, f64::min);
    if !positive_finite(l_max) || l_second < 1e-12 * l_max {
        return None;
    }
    let h = eig.eigenvectors.column(i_min);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let hm = similarity_inverse(&td) * hn * ts;
    let n = hm.norm();
    if !positive_finite(n) {
        return None;
    }
    Some(hm / n)
}

#[inline]
fn finite(p: &Point2<f64>) -> bool {
    p.x.is_finite() && p.y.is_finite()
}

/// Slice form of [`fit_homography_iter`]; `weights` (same length) optional.
pub fn fit_homography(src: &[Point2<f64>], dst: &[Point2<f64>], weights: Option<&[f64]>) -> Option<Matrix3<f64>> {
    if src.len() != dst.len() || weights.is_some_and(|w| w.len() != src.len()) {
        return None;
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    fit_homography_iter(src.iter().zip(dst.iter()).enumerate().map(move |(i, (s, d))| (*s, *d, w(i))))
}

/// True when no three of the four points are (nearly) collinear.
pub(crate) fn quad_is_generic(p: &[Point2<f64>; 4]) -> bool {
    let mut spread2 = 0.0f64;
    for i in 0..4 {
        for j in i + 1..4 {
            spread2 = spread2.max((p[i] - p[j]).norm_squared());
        }
    }
    if !positive_finite(spread2) {
        return false;
    }
    let lim = DEGENERATE_RATIO.sqrt() * 1e-1 * spread2; // |area| ≥ 1e-5.5 · spread²
    cross2(&p[0], &p[1], &p[2]).abs() > lim
        && cross2(&p[0], &p[1], &p[3]).abs() > lim
        && cross2(&p[0], &p[2], &p[3]).abs() > lim
        && cross2(&p[1], &p[2], &p[3]).abs() > lim
}

/// A homography keeps the orientation of every triangle of a quadruple, or
/// flips all of them; a mix means the line at infinity passes between the
/// points, which no camera looking at a plane in front of it can produce.
pub(crate) fn quads_orientation_consistent(a: &[Point2<f64>; 4], b: &[Point2<f64>; 4]) -> bool {
    const T: [(usize, usize, usize); 4] = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)];
    let s0 = cross2(&a[0], &a[1], &a[2]) * cross2(&b[0], &b[1], &b[2]);
    T.iter().all(|&(i, j, k)| (cross2(&a[i], &a[j], &a[k]) * cross2(&b[i], &b[j], &b[k])) * s0 > 0.0)
}

/// The homography taking the canonical projective basis
/// (e1, e2, e3, e1+e2+e3) to the four points.
fn projective_basis(p: &[Point2<f64>; 4]) -> Option<Matrix3<f64>> {
    let m = Matrix3::new(p[0].x, p[1].x, p[2].x, p[0].y, p[1].y, p[2].y, 1.0, 1.0, 1.0);
    let l = m.lu().solve(&Vector3::new(p[3].x, p[3].y, 1.0))?;
    if l.iter().any(|v| v.abs() < 1e-12 || !v.is_finite()) {
        return None;
    }
    Some(Matrix3::from_columns(&[m.column(0) * l.x, m.column(1) * l.y, m.column(2) * l.z]))
}

/// Exact homography of four pairs (`dst_i ~ H·src_i`), unit Frobenius norm.
/// None when three points of either quadruple are collinear.
pub fn homography_4pt(src: &[Point2<f64>; 4], dst: &[Point2<f64>; 4]) -> Option<Matrix3<f64>> {
    if !quad_is_generic(src) || !quad_is_generic(dst) {
        return None;
    }
    let bs = projective_basis(src)?;
    let bd = projective_basis(dst)?;
    let h = bd * bs.try_inverse()?;
    let n = h.norm();
    if !positive_finite(n) {
        return None;
    }
    Some(h / n)
}

/// Pose (platform → camera) from a homography taking platform-plane points
/// `(x, y)` (z = 0) to normalised image coordinates: `H ~ [r1 r2 t]`.
///
/// The scale is the geometric mean of |h1| and |h2|; its sign is chosen so
/// that `t_z > 0`, i.e. the platform's origin (a point of the plane, inside
/// the platform) is in front of the camera. `[r1 r2 r1×r2]` is projected onto
/// SO(3) by SVD (closest rotation in Frobenius norm).
pub fn pose_from_plane_homography(h: &Matrix3<f64>) -> Option<Se3> {
    let h1 = h.column(0).into_owned();
    let h2 = h.column(1).into_owned();
    let h3 = h.column(2).into_owned();
    let (n1, n2) = (h1.norm(), h2.norm());
    if !positive_finite(n1 * n2) {
        return None;
    }
    let mut s = 1.0 / (n1 * n2).sqrt();
    if h3.z * s < 0.0 {
        s = -s;
    }
    let r1 = h1 * s;
    let r2 = h2 * s;
    let r3 = r1.cross(&r2);
    let m = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        // Reflection: flip the axis of the smallest singular value.
        let mut u2 = u;
        let j = (0..3).min_by(|&a, &b| svd.singular_values[a].total_cmp(&svd.singular_values[b])).unwrap_or(2);
        u2.column_mut(j).neg_mut();
        r = u2 * vt;
    }
    let t = h3 * s;
    if !t.iter().all(|v| v.is_finite()) || !r.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(Se3 { rot: nalgebra::Rotation3::from_matrix_unchecked(r), t })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se3::so3_exp;

    fn some_h() -> Matrix3<f64> {
        Matrix3::new(1.2, 0.1, 0.3, -0.2, 0.9, -0.1, 0.05, -0.08, 1.0)
    }

    fn grid() -> impl Iterator<Item = Point2<f64>> + Clone {
        (0..7).flat_map(|i| (0..5).map(move |j| Point2::new(-0.25 + 0.08 * i as f64, -0.2 + 0.1 * j as f64)))
    }

    fn same_up_to_scale(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        let a = a / a.norm();
        let b = b / b.norm();
        (a - b).norm().min((a + b).norm())
    }

    #[test]
    fn dlt_recovers_an_exact_homography() {
        let h = some_h();
        let it = grid().map(|p| (p, transfer(&h, &p).unwrap(), 1.0));
        let est = fit_homography_iter(it).unwrap();
        assert!(same_up_to_scale(&est, &h) < 1e-12, "{est}");
    }

    #[test]
    fn dlt_ignores_masked_pairs() {
        let h = some_h();
        let mut src = [Point2::origin(); 12];
        let mut dst = [Point2::origin(); 12];
        let mut w = [1.0; 12];
        for (i, p) in grid().take(12).enumerate() {
            src[i] = p;
            dst[i] = transfer(&h, &p).unwrap();
        }
        dst[3] = Point2::new(40.0, -7.0); // a gross outlier ...
        w[3] = 0.0; // ... masked out
        let est = fit_homography(&src, &dst, Some(&w)).unwrap();
        assert!(same_up_to_scale(&est, &h) < 1e-12);
        assert!(fit_homography(&src, &dst, None).is_some_and(|e| same_up_to_scale(&e, &h) > 1e-6));
    }

    #[test]
    fn four_point_solver_is_exact() {
        let h = some_h();
        let src = [Point2::new(-0.2, -0.1), Point2::new(0.22, -0.15), Point2::new(0.18, 0.19), Point2::new(-0.1, 0.12)];
        let dst = src.map(|p| transfer(&h, &p).unwrap());
        let est = homography_4pt(&src, &dst).unwrap();
        assert!(same_up_to_scale(&est, &h) < 1e-12);
        for (s, d) in src.iter().zip(dst.iter()) {
            assert!((transfer(&est, s).unwrap() - d).norm() < 1e-12);
        }
        assert!(quads_orientation_consistent(&src, &dst));
    }

    #[test]
    fn degenerate_configurations_are_refused() {
        // Three of four collinear.
        let src = [Point2::new(0.0, 0.0), Point2::new(1.0, 1.0), Point2::new(2.0, 2.0), Point2::new(0.0, 1.0)];
        let dst = [Point2::new(0.0, 0.0), Point2::new(1.0, 0.0), Point2::new(1.0, 1.0), Point2::new(0.0, 1.0)];
        assert!(homography_4pt(&src, &dst).is_none());
        assert!(homography_4pt(&dst, &src).is_none());
        // All on a line, many points.
        let line: Vec<Point2<f64>> = (0..20).map(|i| Point2::new(i as f64 * 0.01, 0.5 - i as f64 * 0.02)).collect();
        let img: Vec<Point2<f64>> = line.iter().map(|p| transfer(&some_h(), p).unwrap()).collect();
        assert!(fit_homography(&line, &img, None).is_none());
        // Too few, and all the same point.
        assert!(fit_homography(&line[..3], &img[..3], None).is_none());
        let same = [Point2::new(0.1, 0.1); 6];
        assert!(fit_homography(&same, &same, None).is_none());
        // Mismatched lengths.
        assert!(fit_homography(&line[..5], &img[..6], None).is_none());
    }

    #[test]
    fn pose_from_an_exact_plane_homography() {
        let r = so3_exp(&Vector3::new(2.6, 0.2, -0.1));
        let t = Vector3::new(0.02, -0.05, 0.85);
        let h = Matrix3::from_columns(&[r.matrix().column(0).into_owned(), r.matrix().column(1).into_owned(), t]);
        for scale in [3.7, -0.02] {
            let pose = pose_from_plane_homography(&(h * scale)).unwrap();
            assert!((pose.rot.matrix() - r.matrix()).abs().max() < 1e-12);
            assert!((pose.t - t).norm() < 1e-12);
        }
    }
}
