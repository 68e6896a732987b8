//! The figures an inclinometer's datasheet states, from per-image results:
//! per axis the offset (`bias_deg`), the sensitivity error (`scale_error`),
//! the cross-axis sensitivity (`cross_axis`), the non-linearity
//! (`linearity_deg`) and, on sets of repeated classes, the repeatability
//! (`repeatability_deg`). Pure functions over [`Sample`]s; `tiltcam eval`
//! fills them from the images it measured validly.
//!
//! Per axis the error is fitted by least squares as
//! `error = bias + scale_error · tilt_own + cross_axis · tilt_other`:
//! - `bias_deg` is the fit's intercept, the error at level (the datasheet's
//!   zero offset; on sets whose tilts are symmetric about level it is about
//!   the mean error);
//! - `scale_error` is the slope on the axis's own tilt (deg of error per
//!   deg of tilt: 0.001 is 0.1 % of reading);
//! - `cross_axis` is the slope on the other axis's tilt;
//! - `linearity_deg` is the largest |residual| after that fit;
//! - `repeatability_deg` is the pooled standard deviation of the errors
//!   within each class (one standard deviation; classes with one image add
//!   nothing), None without classes.
//!
//! A slope the set cannot tell (the tilts on that axis do not vary, or vary
//! only together with the other axis's) is None, and the fit goes on without it.

use nalgebra::{DMatrix, DVector};
use serde::Serialize;

/// One image measured validly: its true tilt, its error (measured − true),
/// and its class when the set has them (truth.csv's `class`).
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub tilt_deg: [f64; 2],
    pub error_deg: [f64; 2],
    pub class: Option<String>,
}

/// One axis's datasheet figures (see the module doc).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct AxisSheet {
    pub bias_deg: f64,
    pub scale_error: Option<f64>,
    pub cross_axis: Option<f64>,
    pub linearity_deg: f64,
    pub repeatability_deg: Option<f64>,
}

/// Both axes, and how many images they come from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Datasheet {
    pub images: usize,
    pub tilt_x: AxisSheet,
    pub tilt_y: AxisSheet,
}

/// A regressor whose spread is below this (degrees) is not a slope the set measures.
const MIN_SPREAD_DEG: f64 = 1e-6;

impl Datasheet {
    /// The datasheet of `samples`; all zeros (and no slopes) without any.
    pub fn of(samples: &[Sample]) -> Datasheet {
        Datasheet { images: samples.len(), tilt_x: axis_sheet(samples, 0), tilt_y: axis_sheet(samples, 1) }
    }
}

fn axis_sheet(samples: &[Sample], axis: usize) -> AxisSheet {
    let other = 1 - axis;
    let err: Vec<f64> = samples.iter().map(|s| s.error_deg[axis]).collect();
    let own: Vec<f64> = samples.iter().map(|s| s.tilt_deg[axis]).collect();
    let cross: Vec<f64> = samples.iter().map(|s| s.tilt_deg[other]).collect();
    let fit = linear_fit(&err, &[&own, &cross]);
    AxisSheet {
        bias_deg: fit.intercept,
        scale_error: fit.slopes[0],
        cross_axis: fit.slopes[1],
        linearity_deg: fit.max_abs_residual,
        repeatability_deg: repeatability(samples, axis),
    }
}

/// A least-squares fit `y = intercept + Σ slope_k · x_k` over the
/// regressors the data can tell apart (the others: None).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearFit {
    pub intercept: f64,
    pub slopes: Vec<Option<f64>>,
    pub max_abs_residual: f64,
}

/// Fit `y` on `xs`: a regressor is used if it varies and is not (within
/// rounding) a linear combination of those before it.
pub fn linear_fit(y: &[f64], xs: &[&[f64]]) -> LinearFit {
    let n = y.len();
    let mut slopes = vec![None; xs.len()];
    if n == 0 {
        return LinearFit { intercept: 0.0, slopes, max_abs_residual: 0.0 };
    }
    // Columns: the constant, then each regressor centred, kept if what is
    // left of it after the columns already kept still has a spread.
    let mut kept: Vec<usize> = Vec::new();
    let mut basis: Vec<Vec<f64>> = vec![vec![1.0 / (n as f64).sqrt(); n]];
    for (k, x) in xs.iter().enumerate() {
        let mut r: Vec<f64> = x.to_vec();
        for b in &basis {
            let d: f64 = r.iter().zip(b).map(|(a, b)| a * b).sum();
            r.iter_mut().zip(b).for_each(|(a, b)| *a -= d * b);
        }
        let norm = r.iter().map(|a| a * a).sum::<f64>().sqrt();
        if norm / (n as f64).sqrt() > MIN_SPREAD_DEG && kept.len() + 1 < n {
            r.iter_mut().for_each(|a| *a /= norm);
            basis.push(r);
            kept.push(k);
        }
    }
    let cols = 1 + kept.len();
    let a = DMatrix::from_fn(n, cols, |i, j| if j == 0 { 1.0 } else { xs[kept[j - 1]][i] });
    let b = DVector::from_column_slice(y);
    let coef = a.clone().svd(true, true).solve(&b, 1e-12).unwrap_or_else(|_| DVector::zeros(cols));
    for (j, &k) in kept.iter().enumerate() {
        slopes[k] = Some(coef[j + 1]);
    }
    let residual = b - a * &coef;
    LinearFit { intercept: coef[0], slopes, max_abs_residual: residual.amax() }
}

/// Pooled within-class standard deviation of the errors on `axis`
/// (`sqrt(Σ_classes Σ (e − mean_class)² / (N − classes))` over the classes
/// with at least two images). None when no class has two.
pub fn repeatability(samples: &[Sample], axis: usize) -> Option<f64> {
    let mut classes: std::collections::BTreeMap<&str, Vec<f64>> = std::collections::BTreeMap::new();
    for s in samples {
        if let Some(c) = s.class.as_deref().filter(|c| !c.is_empty()) {
            classes.entry(c).or_default().push(s.error_deg[axis]);
        }
    }
    let (mut sum_sq, mut dof) = (0.0, 0usize);
    for e in classes.values().filter(|e| e.len() >= 2) {
        let mean = e.iter().sum::<f64>() / e.len() as f64;
        sum_sq += e.iter().map(|v| (v - mean).powi(2)).sum::<f64>();
        dof += e.len() - 1;
    }
    (dof > 0).then(|| (sum_sq / dof as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(tx: f64, ty: f64, ex: f64, ey: f64, class: Option<&str>) -> Sample {
        Sample { tilt_deg: [tx, ty], error_deg: [ex, ey], class: class.map(String::from) }
    }

    #[test]
    fn an_exact_linear_error_gives_back_its_terms() {
        // error_x = 0.002 + 0.001·tx − 0.0012·ty; error_y = −0.001 + 0.0005·tx (no scale error)
        let grid = [-10.0, -4.0, 0.0, 3.0, 10.0];
        let mut s = Vec::new();
        for &tx in &grid {
            for &ty in &grid {
                s.push(sample(tx, ty, 0.002 + 0.001 * tx - 0.0012 * ty, -0.001 + 0.0005 * tx, None));
            }
        }
        let d = Datasheet::of(&s);
        assert_eq!(d.images, 25);
        let close = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() < 1e-12);
        assert!((d.tilt_x.bias_deg - 0.002).abs() < 1e-12);
        assert!(close(d.tilt_x.scale_error, 0.001) && close(d.tilt_x.cross_axis, -0.0012), "{d:?}");
        assert!((d.tilt_y.bias_deg + 0.001).abs() < 1e-12);
        // For y the own axis is ty, the other tx.
        assert!(close(d.tilt_y.scale_error, 0.0) && close(d.tilt_y.cross_axis, 0.0005), "{d:?}");
        assert!(d.tilt_x.linearity_deg < 1e-12 && d.tilt_y.linearity_deg < 1e-12);
        assert_eq!(d.tilt_x.repeatability_deg, None);
    }

    #[test]
    fn linearity_is_the_largest_residual_after_the_fit() {
        // y = 1 + 2x exactly except one point 0.5 above: the fit of 5 points
        // x = 0..4 with a bump at x = 2 moves the line up by 0.1 and leaves 0.4 there.
        let x = [0.0, 1.0, 2.0, 3.0, 4.0];
        let y: Vec<f64> = x.iter().map(|v| 1.0 + 2.0 * v + if *v == 2.0 { 0.5 } else { 0.0 }).collect();
        let f = linear_fit(&y, &[&x]);
        assert!((f.intercept - 1.1).abs() < 1e-12 && (f.slopes[0].unwrap() - 2.0).abs() < 1e-12, "{f:?}");
        assert!((f.max_abs_residual - 0.4).abs() < 1e-12, "{f:?}");
    }

    #[test]
    fn a_slope_the_set_cannot_tell_is_none() {
        // Only tilts about x: the cross-axis slope of x and the scale error of y are unknown.
        let s: Vec<Sample> = (0..=10).map(|k| sample(k as f64, 0.0, 0.001 * k as f64, 0.0003, None)).collect();
        let d = Datasheet::of(&s);
        assert!(d.tilt_x.scale_error.is_some_and(|v| (v - 0.001).abs() < 1e-12));
        assert_eq!(d.tilt_x.cross_axis, None);
        assert_eq!(d.tilt_y.scale_error, None);
        assert!((d.tilt_y.bias_deg - 0.0003).abs() < 1e-12);
        // Two regressors that move together: the second adds nothing and is None.
        let x = [0.0, 1.0, 2.0, 3.0];
        let f = linear_fit(&[0.0, 1.0, 2.0, 3.0], &[&x, &x]);
        assert_eq!(f.slopes[1], None);
        assert!((f.slopes[0].unwrap() - 1.0).abs() < 1e-12);
        // Nothing at all.
        assert_eq!(Datasheet::of(&[]), Datasheet::default());
    }

    #[test]
    fn repeatability_pools_the_spread_within_classes() {
        // Class a: errors 1, 3 (squares about the mean 2: 1 + 1); class b: 10, 10, 16
        // (mean 12: 4 + 4 + 16); a single-image class c adds nothing.
        // Pooled: sqrt((2 + 24) / (1 + 2)).
        let s = vec![
            sample(1.0, 0.0, 1.0, 0.0, Some("a")),
            sample(1.0, 0.0, 3.0, 0.0, Some("a")),
            sample(2.0, 0.0, 10.0, 0.0, Some("b")),
            sample(2.0, 0.0, 10.0, 0.0, Some("b")),
            sample(2.0, 0.0, 16.0, 0.0, Some("b")),
            sample(3.0, 0.0, 99.0, 0.0, Some("c")),
        ];
        let r = repeatability(&s, 0).unwrap();
        assert!((r - (26.0f64 / 3.0).sqrt()).abs() < 1e-12, "{r}");
        assert_eq!(repeatability(&s, 1), Some(0.0));
        assert_eq!(repeatability(&s[5..], 0), None);
        assert_eq!(Datasheet::of(&s).tilt_x.repeatability_deg, Some(r));
    }
}
