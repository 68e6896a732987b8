//! The tilt convention of DATASET.md.
//!
//! `R_rel = R_ref^T · R_t = Rz(yaw) · Ry(tilt_y) · Rx(tilt_x)`; with
//! `g = R_rel^T · e_z`, `tilt_x = atan2(g_y, g_z)` and
//! `tilt_y = atan2(-g_x, sqrt(g_y² + g_z²))`. Angles in degrees.

use nalgebra::{Rotation3, Vector3};

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Tilt {
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    pub yaw_deg: f64,
}

/// `Rz(yaw) · Ry(tilt_y) · Rx(tilt_x)`: the platform's motion in its own
/// reference axes.
pub fn relative_rotation(t: &Tilt) -> Rotation3<f64> {
    let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), t.tilt_x_deg.to_radians());
    let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), t.tilt_y_deg.to_radians());
    let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), t.yaw_deg.to_radians());
    rz * ry * rx
}

/// Tilt (and yaw) of `R_rel`, as a dual-axis inclinometer would read it.
pub fn tilt_of_relative(r_rel: &Rotation3<f64>) -> Tilt {
    let g = r_rel.transpose() * Vector3::z();
    let tilt_x = g.y.atan2(g.z);
    let tilt_y = (-g.x).atan2((g.y * g.y + g.z * g.z).sqrt());
    // Yaw: remove the tilt part, what is left is a rotation about z.
    let m = r_rel.matrix();
    let yaw = m[(1, 0)].atan2(m[(0, 0)]);
    Tilt { tilt_x_deg: tilt_x.to_degrees(), tilt_y_deg: tilt_y.to_degrees(), yaw_deg: yaw.to_degrees() }
}

/// Tilt of the platform seen with rotation `r_t` (platform → camera), given
/// the level reference rotation `r_ref`.
pub fn tilt_between(r_ref: &Rotation3<f64>, r_t: &Rotation3<f64>) -> Tilt {
    tilt_of_relative(&(r_ref.transpose() * r_t))
}

/// Pose of the tilted platform (platform → camera): `R_t = R_ref · R_rel`,
/// `t_t = t_ref + R_ref · (p − R_rel · p)` for pivot `p` (DATASET.md).
pub fn tilted_pose(
    r_ref: &Rotation3<f64>,
    t_ref: &Vector3<f64>,
    pivot: &Vector3<f64>,
    tilt: &Tilt,
) -> (Rotation3<f64>, Vector3<f64>) {
    let r_rel = relative_rotation(tilt);
    (r_ref * r_rel, t_ref + r_ref * (pivot - r_rel * pivot))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_through_the_convention() {
        for &(x, y, z) in &[(0.0, 0.0, 0.0), (3.25, -0.125, 0.01), (-10.0, 10.0, 5.0), (7.0, -2.0, -30.0)] {
            let t = Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: z };
            let back = tilt_of_relative(&relative_rotation(&t));
            assert!((back.tilt_x_deg - x).abs() < 1e-9, "{t:?} -> {back:?}");
            assert!((back.tilt_y_deg - y).abs() < 1e-9, "{t:?} -> {back:?}");
            assert!((back.yaw_deg - z).abs() < 1e-9, "{t:?} -> {back:?}");
        }
    }

    #[test]
    fn yaw_does_not_change_the_tilt_reading() {
        let a = Tilt { tilt_x_deg: 4.0, tilt_y_deg: -6.0, yaw_deg: 0.0 };
        let b = Tilt { yaw_deg: 25.0, ..a };
        let ta = tilt_of_relative(&relative_rotation(&a));
        let tb = tilt_of_relative(&relative_rotation(&b));
        assert!((ta.tilt_x_deg - tb.tilt_x_deg).abs() < 1e-9);
        assert!((ta.tilt_y_deg - tb.tilt_y_deg).abs() < 1e-9);
    }

    #[test]
    fn pivot_stays_put() {
        let r_ref = Rotation3::from_euler_angles(2.5, 0.1, -0.3);
        let t_ref = Vector3::new(0.01, -0.02, 0.8);
        let p = Vector3::new(0.05, -0.03, 0.0);
        let (r, t) = tilted_pose(&r_ref, &t_ref, &p, &Tilt { tilt_x_deg: 5.0, tilt_y_deg: -3.0, yaw_deg: 1.0 });
        let before = r_ref * p + t_ref;
        let after = r * p + t;
        assert!((before - after).norm() < 1e-12);
    }
}
