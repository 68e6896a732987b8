//! SO(3) and SE(3): exponential and logarithm maps and rigid transforms.
//!
//! Conventions: a tangent vector of SE(3) is `ξ = [ω; ρ]` (rotation first,
//! then translation), and `Se3 { rot: R, t }` maps `X ↦ R·X + t`. Everything is
//! fixed-size and allocation-free, so it can run inside the per-frame solver.

use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3, Vector6};
use std::ops::Mul;

/// Below this angle (rad) the closed forms divide 0 by 0: use Taylor series.
/// At 1e-4 the truncated series are exact to ~1e-20, well beyond f64.
const SMALL_ANGLE: f64 = 1e-4;

/// `[ω]×`, the skew-symmetric matrix with `[ω]× · v = ω × v`.
#[inline]
pub fn so3_hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// Inverse of `so3_hat` for the antisymmetric part of `m`.
#[inline]
fn so3_vee_antisym(m: &Matrix3<f64>) -> Vector3<f64> {
    0.5 * Vector3::new(m[(2, 1)] - m[(1, 2)], m[(0, 2)] - m[(2, 0)], m[(1, 0)] - m[(0, 1)])
}

/// `sin θ / θ`, `(1 − cos θ)/θ²` and `(θ − sin θ)/θ³`: the coefficients of
/// Rodrigues' formula and of the SE(3) left Jacobian `V`.
#[inline]
fn rodrigues_coeffs(theta: f64) -> (f64, f64, f64) {
    let t2 = theta * theta;
    if theta < SMALL_ANGLE {
        (1.0 - t2 / 6.0 + t2 * t2 / 120.0, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0)
    } else {
        let s = theta.sin();
        // 1 − cos θ = 2 sin²(θ/2): no cancellation for small θ (matters for V⁻¹ in `log`).
        let h = (0.5 * theta).sin() / theta;
        (s / theta, 2.0 * h * h, (theta - s) / (t2 * theta))
    }
}

/// Rotation `exp([ω]×)` (Rodrigues). Exact for any |ω|, stable near 0.
pub fn so3_exp(w: &Vector3<f64>) -> Rotation3<f64> {
    let theta = w.norm();
    let (a, b, _) = rodrigues_coeffs(theta);
    let k = so3_hat(w);
    Rotation3::from_matrix_unchecked(Matrix3::identity() + k * a + k * k * b)
}

/// Rotation vector `ω` with `exp(ω) = R`, `|ω| ∈ [0, π]`.
///
/// Why three regimes: the usual `θ/(2 sin θ)·vee(R − Rᵀ)` loses all accuracy
/// as `sin θ → 0`. Near 0 a series is used; near π the axis is read from the
/// symmetric part `(R + Rᵀ)/2 = cos θ·I + (1 − cos θ)·n nᵀ` (well conditioned
/// there), and only its sign from the antisymmetric part.
pub fn so3_log(r: &Rotation3<f64>) -> Vector3<f64> {
    let m = r.matrix();
    let v = so3_vee_antisym(m); // = sin θ · n
    let s = v.norm();
    let c = ((m.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    // atan2 keeps θ accurate over the whole range (acos alone is poor near 0 and π).
    let theta = s.atan2(c);
    if theta < SMALL_ANGLE {
        // θ/sin θ ≈ 1 + θ²/6.
        return v * (1.0 + theta * theta / 6.0);
    }
    if c > -0.9 {
        return v * (theta / s);
    }
    // Near π: n nᵀ = (S − cos θ I)/(1 − cos θ); take the best-conditioned column.
    let sym = (m + m.transpose()) * 0.5;
    let nnt = (sym - Matrix3::identity() * c) / (1.0 - c);
    let mut i = 0;
    if nnt[(1, 1)] > nnt[(i, i)] {
        i = 1;
    }
    if nnt[(2, 2)] > nnt[(i, i)] {
        i = 2;
    }
    let mut n: Vector3<f64> = nnt.column(i).into_owned() / nnt[(i, i)].max(1e-300).sqrt();
    n /= n.norm();
    // v = sin θ · n with sin θ ≥ 0 fixes the sign (either is right at exactly π).
    if n.dot(&v) < 0.0 {
        n = -n;
    }
    n * theta
}

/// A rigid transform `X ↦ rot·X + t` (e.g. platform → camera).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Se3 {
    pub rot: Rotation3<f64>,
    pub t: Vector3<f64>,
}

impl Default for Se3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Se3 {
    #[inline]
    pub fn identity() -> Self {
        Se3 { rot: Rotation3::identity(), t: Vector3::zeros() }
    }

    #[inline]
    pub fn new(rot: Rotation3<f64>, t: Vector3<f64>) -> Self {
        Se3 { rot, t }
    }

    /// `exp(ξ)` for `ξ = [ω; ρ]`: `R = exp(ω)`, `t = V(ω)·ρ` with the SO(3)
    /// left Jacobian `V = I + B[ω]× + C[ω]×²`.
    pub fn exp(xi: &Vector6<f64>) -> Self {
        let w = Vector3::new(xi[0], xi[1], xi[2]);
        let rho = Vector3::new(xi[3], xi[4], xi[5]);
        let theta = w.norm();
        let (a, b, c) = rodrigues_coeffs(theta);
        let k = so3_hat(&w);
        let k2 = k * k;
        let rot = Rotation3::from_matrix_unchecked(Matrix3::identity() + k * a + k2 * b);
        let v = Matrix3::identity() + k * b + k2 * c;
        Se3 { rot, t: v * rho }
    }

    /// Inverse of `exp`: `ω = log(R)`, `ρ = V(ω)⁻¹·t`, with the closed form
    /// `V⁻¹ = I − ½[ω]× + D[ω]×²`, `D = (1 − A/(2B))/θ²`.
    pub fn log(&self) -> Vector6<f64> {
        let w = so3_log(&self.rot);
        let theta = w.norm();
        // Series below 0.1 rad (the closed form loses ~eps/θ² to cancellation;
        // the next series term is < 1e-16 there).
        let d = if theta < 0.1 {
            let t2 = theta * theta;
            1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2 * t2 * t2 / 1_209_600.0
        } else {
            let (a, b, _) = rodrigues_coeffs(theta);
            (1.0 - a / (2.0 * b)) / (theta * theta)
        };
        let k = so3_hat(&w);
        let vinv = Matrix3::identity() - k * 0.5 + k * k * d;
        let rho = vinv * self.t;
        Vector6::new(w.x, w.y, w.z, rho.x, rho.y, rho.z)
    }

    /// `self ∘ other`: apply `other` first, then `self`.
    #[inline]
    pub fn compose(&self, other: &Se3) -> Se3 {
        Se3 { rot: self.rot * other.rot, t: self.rot * other.t + self.t }
    }

    #[inline]
    pub fn inverse(&self) -> Se3 {
        let rt = self.rot.inverse();
        Se3 { rot: rt, t: -(rt * self.t) }
    }

    #[inline]
    pub fn transform(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rot * p + self.t
    }

    /// Homogeneous 4×4 matrix.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(self.rot.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.t);
        m
    }

    /// Re-orthonormalise the rotation (after many compositions rounding drifts).
    pub fn renormalized(&self) -> Se3 {
        Se3 { rot: so3_exp(&so3_log(&self.rot)), t: self.t }
    }
}

impl Mul for Se3 {
    type Output = Se3;
    #[inline]
    fn mul(self, rhs: Se3) -> Se3 {
        self.compose(&rhs)
    }
}

impl Mul<&Se3> for &Se3 {
    type Output = Se3;
    #[inline]
    fn mul(self, rhs: &Se3) -> Se3 {
        self.compose(rhs)
    }
}

impl Mul<Vector3<f64>> for Se3 {
    type Output = Vector3<f64>;
    #[inline]
    fn mul(self, rhs: Vector3<f64>) -> Vector3<f64> {
        self.transform(&rhs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn rot_close(a: &Rotation3<f64>, b: &Rotation3<f64>, tol: f64) -> bool {
        (a.matrix() - b.matrix()).abs().max() < tol
    }

    #[test]
    fn hat_is_cross_product() {
        let w = Vector3::new(0.3, -1.2, 2.0);
        let v = Vector3::new(-0.7, 0.1, 0.4);
        assert!((so3_hat(&w) * v - w.cross(&v)).norm() < 1e-15);
    }

    #[test]
    fn exp_matches_nalgebra_axis_angle() {
        let w = Vector3::new(0.4, -0.2, 1.1);
        let r = so3_exp(&w);
        let r2 = Rotation3::new(w);
        assert!(rot_close(&r, &r2, 1e-14));
    }

    #[test]
    fn log_at_identity_and_tiny_angles() {
        assert_eq!(so3_log(&Rotation3::identity()), Vector3::zeros());
        for &s in &[1e-12, 1e-9, 1e-6, 9.9e-5, 1.01e-4, 1e-3] {
            let w = Vector3::new(0.6, -0.8, 0.0) * s;
            let back = so3_log(&so3_exp(&w));
            assert!((back - w).norm() <= 1e-15 + 1e-10 * s, "s={s}: {back:?}");
        }
    }

    #[test]
    fn log_near_and_at_pi() {
        let n = Vector3::new(1.0, 2.0, -2.0) / 3.0;
        for &eps in &[0.3, 1e-2, 1e-4, 1e-6, 1e-9, 0.0] {
            let w = n * (std::f64::consts::PI - eps);
            let r = so3_exp(&w);
            let back = so3_log(&r);
            assert!(rot_close(&so3_exp(&back), &r, 1e-12), "eps={eps}");
            assert!(back.norm() <= std::f64::consts::PI + 1e-12);
            if eps > 1e-7 {
                // The sign is only defined away from exactly π.
                assert!((back - w).norm() < 1e-8, "eps={eps}: {back:?} vs {w:?}");
            }
        }
        // A rotation by π about x built by hand (trace = −1, antisymmetric part 0).
        let r = Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0));
        let back = so3_log(&r);
        assert!((back.norm() - std::f64::consts::PI).abs() < 1e-15);
        assert!(rot_close(&so3_exp(&back), &r, 1e-15));
    }

    #[test]
    fn compose_inverse_and_transform() {
        let a = Se3::exp(&Vector6::new(0.1, -0.4, 0.25, 0.3, -0.1, 0.8));
        let b = Se3::exp(&Vector6::new(-0.7, 0.2, 0.05, -0.2, 0.5, 0.1));
        let p = Vector3::new(0.2, -0.1, 0.05);
        // (a∘b)·p = a·(b·p)
        assert!(((a * b).transform(&p) - a.transform(&b.transform(&p))).norm() < 1e-15);
        let id = a * a.inverse();
        assert!(rot_close(&id.rot, &Rotation3::identity(), 1e-15) && id.t.norm() < 1e-15);
        assert!((a.matrix() * p.push(1.0) - a.transform(&p).push(1.0)).norm() < 1e-15);
        // Associativity.
        let c = Se3::exp(&Vector6::new(2.0, 0.1, -0.3, 0.0, 0.0, 1.0));
        let l = (a * b) * c;
        let r = a * (b * c);
        assert!(rot_close(&l.rot, &r.rot, 1e-14) && (l.t - r.t).norm() < 1e-14);
    }

    #[test]
    fn exp_of_pure_translation_and_one_parameter_subgroup() {
        let t = Se3::exp(&Vector6::new(0.0, 0.0, 0.0, 1.0, 2.0, 3.0));
        assert_eq!(t.t, Vector3::new(1.0, 2.0, 3.0));
        // exp(ξ)·exp(ξ) = exp(2ξ): exp is a group homomorphism on one-parameter subgroups.
        let xi = Vector6::new(0.3, 0.2, -0.5, 0.1, -0.4, 0.9);
        let a = Se3::exp(&xi) * Se3::exp(&xi);
        let b = Se3::exp(&(xi * 2.0));
        assert!(rot_close(&a.rot, &b.rot, 1e-14) && (a.t - b.t).norm() < 1e-14);
    }

    fn unit_axis() -> impl Strategy<Value = Vector3<f64>> {
        (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0)
            .prop_filter("non-zero axis", |(x, y, z)| x * x + y * y + z * z > 1e-3)
            .prop_map(|(x, y, z)| Vector3::new(x, y, z).normalize())
    }

    /// Angles spread over the whole range, plus the two delicate ends.
    fn angle() -> impl Strategy<Value = f64> {
        prop_oneof![
            0.0f64..std::f64::consts::PI,
            (-12.0f64..-3.0).prop_map(|e| 10f64.powf(e)),
            (-9.0f64..-0.5).prop_map(|e| std::f64::consts::PI - 10f64.powf(e)),
        ]
    }

    proptest! {
        #[test]
        fn so3_exp_log_round_trip(n in unit_axis(), theta in angle()) {
            let w = n * theta;
            let r = so3_exp(&w);
            // exp gives a proper rotation.
            let m = r.matrix();
            prop_assert!((m.transpose() * m - Matrix3::identity()).abs().max() < 1e-14);
            prop_assert!((m.determinant() - 1.0).abs() < 1e-14);
            let back = so3_log(&r);
            // θ ≥ π − 1e-9 in the strategy, so the sign of ω is still defined.
            prop_assert!((back - w).norm() < 1e-11, "θ={} back={:?} w={:?}", theta, back, w);
            prop_assert!(rot_close(&so3_exp(&back), &r, 1e-13));
        }

        #[test]
        fn se3_exp_log_round_trip(n in unit_axis(), theta in angle(),
                                  tx in -2.0f64..2.0, ty in -2.0f64..2.0, tz in -2.0f64..2.0) {
            let w = n * theta;
            let xi = Vector6::new(w.x, w.y, w.z, tx, ty, tz);
            let g = Se3::exp(&xi);
            let back = g.log();
            let g2 = Se3::exp(&back);
            prop_assert!(rot_close(&g2.rot, &g.rot, 1e-13));
            prop_assert!((g2.t - g.t).norm() < 1e-12);
            prop_assert!((back - xi).norm() < 1e-9, "{:?} vs {:?}", back, xi);
        }

        #[test]
        fn se3_inverse_composes_to_identity(n in unit_axis(), theta in angle(),
                                            tx in -2.0f64..2.0, ty in -2.0f64..2.0, tz in -2.0f64..2.0) {
            let w = n * theta;
            let g = Se3::exp(&Vector6::new(w.x, w.y, w.z, tx, ty, tz));
            let id = g.inverse() * g;
            prop_assert!(rot_close(&id.rot, &Rotation3::identity(), 1e-14));
            prop_assert!(id.t.norm() < 1e-14 * (1.0 + g.t.norm()) * 10.0);
        }
    }
}
