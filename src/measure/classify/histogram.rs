//! From visual words to one feature vector per image.
//!
//! - `bovw`: the study's frequency histogram, K bins over every keypoint
//!   of the image (where a word is is lost).
//! - `spatial`: one K-bin histogram per cell of a G×G grid over the
//!   platform's box in the reference image; keypoints outside the box are
//!   not counted. G²·K values.
//! - `pyramid`: the grids 1×1, 2×2, 4×4 … up to G×G side by side (a
//!   spatial pyramid, Lazebnik et al.), K·(1 + 4 + 16 + … + G²) values.
//!
//! Every histogram is divided by the number of keypoints it counted, so the
//! bins are frequencies and images with more keypoints are not "louder".

use super::{ClassifyError, Result};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// How the words of an image become its feature vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum FeatureKind {
    Bovw,
    Spatial { grid: usize },
    Pyramid { grid: usize },
}

impl FeatureKind {
    /// From the command line's `--features` and `--grid`.
    pub fn new(name: &str, grid: usize) -> Result<Self> {
        let needs_grid = |g: usize| {
            if g == 0 || g > 64 {
                Err(ClassifyError::Invalid(format!("--grid {g}: the grid has 1 to 64 cells a side")))
            } else {
                Ok(g)
            }
        };
        match name {
            "bovw" => Ok(FeatureKind::Bovw),
            "spatial" => Ok(FeatureKind::Spatial { grid: needs_grid(grid)? }),
            "pyramid" => {
                let g = needs_grid(grid)?;
                if !g.is_power_of_two() {
                    return Err(ClassifyError::Invalid(format!(
                        "--grid {g}: a pyramid's finest grid is a power of two (1, 2, 4, 8 …)"
                    )));
                }
                Ok(FeatureKind::Pyramid { grid: g })
            }
            _ => Err(ClassifyError::Invalid(format!("--features '{name}': use bovw, spatial or pyramid"))),
        }
    }

    /// The grids whose cells the vector holds, coarsest first.
    fn grids(self) -> impl Iterator<Item = usize> {
        let (first, last) = match self {
            FeatureKind::Bovw => (0, 0),
            FeatureKind::Spatial { grid } => (grid, grid),
            FeatureKind::Pyramid { grid } => (1, grid),
        };
        std::iter::successors(Some(first), move |&g| (g < last).then_some(g * 2)).filter(|&g| g > 0)
    }

    /// Values per image for a vocabulary of `k` words.
    pub fn len(self, k: usize) -> usize {
        match self {
            FeatureKind::Bovw => k,
            _ => self.grids().map(|g| g * g * k).sum(),
        }
    }

    /// Fill `out` (`self.len(k)` values) from an image's keypoint positions
    /// and their words; `platform_box` is x0, y0, x1, y1 in pixels.
    pub fn fill(self, k: usize, platform_box: [f32; 4], points: &[[f32; 2]], words: &[u16], out: &mut [f32]) {
        out.fill(0.0);
        if let FeatureKind::Bovw = self {
            for &w in words {
                out[w as usize] += 1.0;
            }
            scale(out, words.len());
            return;
        }
        let [x0, y0, x1, y1] = platform_box;
        let (bw, bh) = ((x1 - x0).max(1e-3), (y1 - y0).max(1e-3));
        let mut offset = 0;
        for g in self.grids() {
            let level = &mut out[offset..offset + g * g * k];
            let mut counted = 0;
            for (p, &w) in points.iter().zip(words) {
                let (u, v) = ((p[0] - x0) / bw, (p[1] - y0) / bh);
                if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
                    continue;
                }
                let cell = (v * g as f32) as usize * g + (u * g as f32) as usize;
                level[cell * k + w as usize] += 1.0;
                counted += 1;
            }
            scale(level, counted);
            offset += g * g * k;
        }
    }
}

fn scale(v: &mut [f32], n: usize) {
    if n > 0 {
        let s = 1.0 / n as f32;
        v.iter_mut().for_each(|x| *x *= s);
    }
}

impl fmt::Display for FeatureKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FeatureKind::Bovw => f.write_str("bovw"),
            FeatureKind::Spatial { grid } => write!(f, "spatial {grid}x{grid}"),
            FeatureKind::Pyramid { grid } => write!(f, "pyramid to {grid}x{grid}"),
        }
    }
}

impl FromStr for FeatureKind {
    type Err = ClassifyError;
    /// `bovw`, `spatial:8`, `pyramid:8` (the kind and its grid in one word).
    fn from_str(s: &str) -> Result<Self> {
        match s.split_once(':') {
            Some((name, g)) => FeatureKind::new(
                name,
                g.parse()
                    .map_err(|_| ClassifyError::Invalid(format!("'{s}': the grid after ':' is a whole number")))?,
            ),
            None => FeatureKind::new(s, 0),
        }
    }
}

/// Per-feature standardisation (zero mean, unit variance over the training
/// rows), as the MLP, KNN and SVM are fed; constant features get scale 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Standardizer {
    pub mean: Vec<f32>,
    /// 1 / standard deviation.
    pub inv_std: Vec<f32>,
}

impl Standardizer {
    /// Fit on `rows` (each `dim` long, concatenated).
    pub fn fit(rows: &[f32], dim: usize) -> Self {
        Self::fit_with_floor(rows, dim, 0.0)
    }

    /// Fit, with no feature's deviation below `floor` times the mean
    /// deviation over the features (0: no floor).
    pub fn fit_with_floor(rows: &[f32], dim: usize, floor: f64) -> Self {
        let n = (rows.len() / dim.max(1)).max(1) as f64;
        let mut mean = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for r in rows.chunks_exact(dim) {
            for (j, &v) in r.iter().enumerate() {
                mean[j] += v as f64;
                sq[j] += (v as f64) * (v as f64);
            }
        }
        let mut std = vec![0f64; dim];
        for j in 0..dim {
            mean[j] /= n;
            std[j] = (sq[j] / n - mean[j] * mean[j]).max(0.0).sqrt();
        }
        let least = floor * std.iter().sum::<f64>() / dim.max(1) as f64;
        let inv_std = std
            .iter()
            .map(|&s| {
                let s = s.max(least);
                if s > 1e-6 {
                    (1.0 / s) as f32
                } else {
                    1.0
                }
            })
            .collect();
        Standardizer { mean: mean.into_iter().map(|m| m as f32).collect(), inv_std }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Standardise one row in place.
    #[inline]
    pub fn apply(&self, row: &mut [f32]) {
        for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.inv_std) {
            *v = (*v - m) * s;
        }
    }

    /// Standardised copy of many rows.
    pub fn apply_all(&self, rows: &[f32]) -> Vec<f32> {
        let mut out = rows.to_vec();
        out.chunks_exact_mut(self.dim()).for_each(|r| self.apply(r));
        out
    }
}
