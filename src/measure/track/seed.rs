//! Seeding the tracker from a keyframe: which platform points it follows
//! (its own grid, or the keyframe's LM inliers spread over the image), each
//! placed by the keyframe's pose, and in frame mode the keyframe's image as
//! the first template.

use super::{SeedPoints, TrackMode, Tracker};
use crate::geometry::Se3;
use crate::measure::error::{MeasureError, Result};
use crate::messages::Correspondence;
use opencv::core::{Mat, Point2f};

/// Grid for spreading the seeded points.
const SEED_GRID: (usize, usize) = (8, 6);

impl Tracker {
    /// Seed from a keyframe: its refined pose, its pairs and the LM inlier
    /// mask; `image` is the keyframe's rectified image (needed in frame mode).
    /// `seed_points = "grid"`: the tracker's grid points the pose puts in the
    /// image (the pairs are not needed); else at most `max_tracks` inliers,
    /// spread over an 8x6 grid.
    pub fn seed(&mut self, pairs: &[Correspondence], inliers: &[bool], pose: &Se3, image: Option<&[u8]>) -> Result<()> {
        self.points.clear();
        self.last_px.clear();
        self.ref_jac.clear();
        self.ref_pt.clear();
        self.seeded = false;
        let (gc, gr) = SEED_GRID;
        let mut cells = [0u16; SEED_GRID.0 * SEED_GRID.1];
        let cap = self.cfg.max_tracks;
        // seed_points = "grid": the tracker's own points, placed by the keyframe's pose
        // (taken out of self for the loop, a move, and put back).
        let (grid, grid_mask) = (std::mem::take(&mut self.grid), std::mem::take(&mut self.grid_mask));
        let (pairs, inliers) = match self.cfg.seed_points {
            SeedPoints::Grid => (&grid[..], &grid_mask[..]),
            SeedPoints::KeyframeInliers => (pairs, inliers),
        };
        let n = pairs.len().min(inliers.len()).min(self.taken.len());
        self.taken[..n].fill(false);
        // Round robin over the grid cells: the r-th point of every cell before the (r+1)-th of any.
        'rounds: for round in 0..cap as u16 {
            let before = self.points.len();
            for i in 0..n {
                if self.points.len() >= cap {
                    break 'rounds;
                }
                if !inliers[i] || self.taken[i] {
                    continue;
                }
                let c = &pairs[i];
                let cx = ((c.u / self.width as f32 * gc as f32) as usize).min(gc - 1);
                let cy = ((c.v / self.height as f32 * gr as f32) as usize).min(gr - 1);
                let cell = &mut cells[cy * gc + cx];
                if *cell != round {
                    continue;
                }
                if self.push_track(pose, [c.x, c.y, c.z]) {
                    *cell += 1;
                    self.taken[i] = true;
                }
            }
            if self.points.len() == before {
                break;
            }
        }
        (self.grid, self.grid_mask) = (grid, grid_mask);
        if self.cfg.mode == TrackMode::Frame {
            let img = image.ok_or(MeasureError::Misuse {
                part: "track",
                problem: "frame-to-frame tracking needs the keyframe's image",
            })?;
            let m = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, img)?;
            let win = self.win();
            // With derivatives: it is the next frame's template.
            super::tracker::lk_pyramid(&m, &mut self.prev_pyr, win, self.cfg.pyramid_levels, false)?;
        }
        self.set_point_count(self.points.len())?;
        // Tile j now belongs to another track.
        self.tile_affine.fill([f32::NAN; 4]);
        self.seeded = !self.points.is_empty();
        Ok(())
    }

    /// Add platform point `p` as a track if the keyframe's `pose` puts it
    /// inside the image; false if it does not.
    fn push_track(&mut self, pose: &Se3, p: [f32; 3]) -> bool {
        // The keyframe's position of the point: where its pose puts it.
        let Some(q) = self.project(pose, &p) else { return false };
        if !self.inside(q) {
            return false;
        }
        // The reference pixel of the point: where the level pose puts it.
        let Some(rp) = self.project(&self.ref_pose, &p) else { return false };
        let Some(jr) = self.jacobian(&self.ref_pose, &p) else { return false };
        self.points.push(p);
        self.ref_jac.push(jr);
        self.ref_pt.push(Point2f::new(rp[0], rp[1]));
        self.last_px.push(q);
        true
    }

    /// Forget the seed (the next frames cannot be tracked until a keyframe seeds again).
    pub fn reset(&mut self) {
        self.points.clear();
        self.seeded = false;
    }
}
