//! `tiltcam synth`: render a DATASET.md directory, and with `--board` the
//! photo of a chessboard on its level platform. (What `tiltcam eval`
//! and `eval-table` measure and report is `telemetry::eval` and
//! `telemetry::accuracy_table`.)

use crate::camera::chessboard::BoardSize;
use crate::dataset::board::BoardPlacement;
use crate::dataset::{write_synthetic_dataset, SynthKind, SynthOptions};
use anyhow::{anyhow, Result};
use std::path::Path;

fn offset2(s: &str) -> Result<[f64; 2], String> {
    super::commission::parse_list::<2>(s, "--board-offset (X,Y in millimetres on the platform, e.g. 40,-25)")
}

/// `tiltcam synth`'s commissioning board: a photo of a chessboard lying on
/// the level platform (board.png in the set), to teach the reference from
/// with `tiltcam reference --board`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SynthBoardArgs {
    /// Also write board.png: the level platform with a chessboard of WxH
    /// inner corners lying on it, its rows along the platform's x axis
    /// (9x6 with 30-mm squares fits the default scene, whole in view).
    #[arg(long, requires = "square", value_name = "WxH")]
    pub board: Option<BoardSize>,
    /// Side of one of the board's squares, millimetres.
    #[arg(long, requires = "board", value_name = "MM")]
    pub square: Option<f64>,
    /// Lay the board askew: turned this many degrees about the platform's
    /// normal (positive from +x towards +y).
    #[arg(long, requires = "board", allow_hyphen_values = true, default_value_t = 0.0, value_name = "DEG")]
    pub board_turn: f64,
    /// Centre of the board's corner grid on the platform, X,Y millimetres from the platform's centre.
    #[arg(long, requires = "board", value_parser = offset2, allow_hyphen_values = true, value_name = "X,Y")]
    pub board_offset: Option<[f64; 2]>,
}

impl SynthBoardArgs {
    pub fn placement(&self) -> Option<BoardPlacement> {
        Some(BoardPlacement {
            size: self.board?,
            square_mm: self.square?,
            turn_deg: self.board_turn,
            offset_mm: self.board_offset.unwrap_or([0.0; 2]),
        })
    }
}

/// `tiltcam synth`'s sensor noise: σ of the frames (gray levels), and how
/// many such frames the reference image is the mean of.
#[derive(Debug, Clone, Copy)]
pub struct SynthNoise {
    pub sigma: f64,
    pub reference_frames: u32,
}

#[allow(clippy::too_many_arguments)]
pub fn synth(
    out: &Path,
    kind: &str,
    count: Option<usize>,
    seed: u64,
    noise: SynthNoise,
    texture_seed: Option<u64>,
    overwrite: bool,
    board: &SynthBoardArgs,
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
        board: board.placement(),
        ..SynthOptions::default()
    };
    if let Some(t) = texture_seed {
        opts.scene.texture_seed = t;
    }
    let summary = write_synthetic_dataset(out, kind, &opts)?;
    println!("{summary}");
    Ok(())
}
