//! `tiltcam synth`: render a DATASET.md directory. (What `tiltcam eval`
//! and `eval-table` measure and report is `telemetry::eval` and
//! `telemetry::accuracy_table`.)

use crate::dataset::{write_synthetic_dataset, SynthKind, SynthOptions};
use anyhow::{anyhow, Result};
use std::path::Path;

/// `tiltcam synth`'s sensor noise: σ of the frames (gray levels), and how
/// many such frames the reference image is the mean of.
#[derive(Debug, Clone, Copy)]
pub struct SynthNoise {
    pub sigma: f64,
    pub reference_frames: u32,
}

pub fn synth(
    out: &Path,
    kind: &str,
    count: Option<usize>,
    seed: u64,
    noise: SynthNoise,
    texture_seed: Option<u64>,
    overwrite: bool,
) -> Result<()> {
    let kind: SynthKind = kind.parse().map_err(|e: String| anyhow!("--kind: {e}"))?;
    anyhow::ensure!(
        noise.reference_frames >= 1,
        "--reference-frames {}: the reference is the mean of at least 1 frame",
        noise.reference_frames
    );
    let mut opts = SynthOptions {
        count,
        seed,
        noise_sigma: noise.sigma,
        reference_frames: noise.reference_frames,
        overwrite,
        ..SynthOptions::default()
    };
    if let Some(t) = texture_seed {
        opts.scene.texture_seed = t;
    }
    let summary = write_synthetic_dataset(out, kind, &opts)?;
    println!("{summary}");
    Ok(())
}
