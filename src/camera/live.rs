//! Live calibration: which frames of a video to keep as calibration views.
//! A view is taken when the whole board is found, has held still for a few
//! frames (no motion blur, no rolling-shutter skew), and adds something the
//! views so far do not have (a new part of the image, or a clearly different
//! pose). It stops when the views cover the image well enough.
//!
//! [`ViewSelector`] is pure (corners in, decision out) so it is tested
//! without a camera; [`LiveSession`] adds the board detection on frames, and
//! `tiltcam calibrate --live` feeds it from the V4L2 camera.

use super::calibration::{Coverage, View};
use super::chessboard::BoardError;
use super::chessboard::{find_corners, BoardSize, GrayImage};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveConfig {
    /// Consecutive frames the board must hold still.
    pub steady_frames: usize,
    /// Largest corner motion between two frames that still counts as still, px.
    pub steady_px: f32,
    /// A view is new when its corners are on average this far (px) from
    /// every view taken so far, or when it covers a cell no view covered.
    pub novel_px: f32,
    /// Stop when at least `min_views` are taken and the coverage reaches
    /// `target_coverage`, or at `max_views`.
    pub min_views: usize,
    pub target_coverage: f64,
    pub max_views: usize,
}

impl LiveConfig {
    /// Defaults for an image of this size (novelty: 5 % of the diagonal).
    pub fn for_image(width: u32, height: u32) -> Self {
        let diag = ((width * width + height * height) as f32).sqrt();
        LiveConfig {
            steady_frames: 5,
            steady_px: 0.75,
            novel_px: 0.05 * diag,
            min_views: 12,
            target_coverage: 0.8,
            max_views: 40,
        }
    }
}

/// What one frame did.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// No (whole) board in the frame.
    NoBoard,
    /// The board moved this much (px, largest corner motion) since the last frame.
    Moving { px: f32 },
    /// Still for `frames` of the `needed` frames.
    Steadying { frames: usize, needed: usize },
    /// Still, but too like a view already taken: move it somewhere new.
    AlreadyHave,
    /// Taken as view number `views`; coverage now `coverage`.
    Taken { views: usize, coverage: f64 },
    /// Enough views with enough coverage (or the cap reached).
    Done,
}

pub struct ViewSelector {
    cfg: LiveConfig,
    board: BoardSize,
    previous: Option<Vec<[f32; 2]>>,
    steady: usize,
    /// Set once a steady pose was judged, until the board moves again.
    judged: bool,
    views: Vec<Vec<[f32; 2]>>,
    coverage: Coverage,
}

fn max_motion(a: &[[f32; 2]], b: &[[f32; 2]]) -> f32 {
    a.iter().zip(b).map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()).fold(0.0, f32::max)
}

fn mean_distance(a: &[[f32; 2]], b: &[[f32; 2]]) -> f32 {
    // OpenCV may number the same board from the other end: take the nearer ordering.
    let n = a.len();
    let fwd: f32 = a.iter().zip(b).map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()).sum();
    let rev: f32 =
        a.iter().zip(b.iter().rev()).map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()).sum();
    fwd.min(rev) / n.max(1) as f32
}

/// Mean corner distance after removing the translation (centroids put on
/// each other): how differently the board is tilted or scaled.
fn shape_distance(a: &[[f32; 2]], b: &[[f32; 2]]) -> f32 {
    let centroid = |v: &[[f32; 2]]| {
        let n = v.len().max(1) as f32;
        let s = v.iter().fold([0.0f32; 2], |s, p| [s[0] + p[0], s[1] + p[1]]);
        [s[0] / n, s[1] / n]
    };
    let (ca, cb) = (centroid(a), centroid(b));
    let shift = |v: &[[f32; 2]], c: [f32; 2]| v.iter().map(|p| [p[0] - c[0], p[1] - c[1]]).collect::<Vec<_>>();
    mean_distance(&shift(a, ca), &shift(b, cb))
}

impl ViewSelector {
    pub fn new(width: u32, height: u32, board: BoardSize, cfg: LiveConfig) -> Self {
        ViewSelector {
            cfg,
            board,
            previous: None,
            steady: 0,
            judged: false,
            views: Vec::new(),
            coverage: Coverage::new(width, height),
        }
    }

    pub fn done(&self) -> bool {
        self.views.len() >= self.cfg.max_views
            || (self.views.len() >= self.cfg.min_views && self.coverage.fraction() >= self.cfg.target_coverage)
    }

    /// Decide on one frame: its board corners, or None when no board was found.
    pub fn offer(&mut self, corners: Option<&[[f32; 2]]>) -> Step {
        if self.done() {
            return Step::Done;
        }
        let Some(c) = corners.filter(|c| c.len() == (self.board.cols * self.board.rows) as usize) else {
            self.previous = None;
            self.steady = 0;
            self.judged = false;
            return Step::NoBoard;
        };
        let motion = self.previous.as_deref().map(|p| max_motion(p, c));
        self.previous = Some(c.to_vec());
        match motion {
            Some(m) if m <= self.cfg.steady_px => self.steady += 1,
            Some(m) => {
                self.steady = 0;
                self.judged = false;
                return Step::Moving { px: m };
            }
            None => {
                self.steady = 0;
                self.judged = false;
                return Step::Steadying { frames: 0, needed: self.cfg.steady_frames };
            }
        }
        if self.steady < self.cfg.steady_frames {
            return Step::Steadying { frames: self.steady, needed: self.cfg.steady_frames };
        }
        if self.judged {
            return Step::AlreadyHave;
        }
        self.judged = true;
        let new_cells =
            self.coverage.cells_of(c, self.board.cols, self.board.rows).into_iter().any(|i| self.coverage.hits[i] == 0);
        // new when elsewhere in the image, or when its shape (the board's
        // tilt to the camera) differs from that of every view nearby
        let far = self
            .views
            .iter()
            .all(|v| mean_distance(v, c) >= self.cfg.novel_px || shape_distance(v, c) >= 0.5 * self.cfg.novel_px);
        if !(new_cells || far) {
            return Step::AlreadyHave;
        }
        self.views.push(c.to_vec());
        self.coverage.add(c, self.board.cols, self.board.rows);
        if self.done() {
            return Step::Done;
        }
        Step::Taken { views: self.views.len(), coverage: self.coverage.fraction() }
    }

    pub fn views(&self) -> &[Vec<[f32; 2]>] {
        &self.views
    }
    pub fn coverage(&self) -> &Coverage {
        &self.coverage
    }
    pub fn config(&self) -> &LiveConfig {
        &self.cfg
    }
}

/// Board detection + view selection on gray frames.
pub struct LiveSession {
    pub selector: ViewSelector,
    board: BoardSize,
    width: u32,
    height: u32,
    frames: u64,
}

impl LiveSession {
    pub fn new(width: u32, height: u32, board: BoardSize, cfg: LiveConfig) -> Self {
        LiveSession { selector: ViewSelector::new(width, height, board, cfg), board, width, height, frames: 0 }
    }

    /// Detect the board in one frame (`width*height` gray bytes) and decide.
    pub fn feed(&mut self, gray: &[u8]) -> Result<Step, BoardError> {
        self.frames += 1;
        let img = GrayImage {
            width: self.width,
            height: self.height,
            pixels: gray[..(self.width * self.height) as usize].to_vec(),
        };
        let corners = find_corners(&img, self.board, true)?;
        Ok(self.selector.offer(corners.as_deref()))
    }

    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The views taken so far, named by their order.
    pub fn views(&self) -> Vec<View> {
        self.selector
            .views()
            .iter()
            .enumerate()
            .map(|(i, c)| View { name: format!("live{:02}", i + 1), corners: c.clone() })
            .collect()
    }

    /// One progress line for a step.
    pub fn progress(&self, step: &Step) -> String {
        let s = &self.selector;
        let have = format!(
            "{} views, coverage {:.0} % (target {} views, {:.0} %)",
            s.views().len(),
            s.coverage().fraction() * 100.0,
            s.config().min_views,
            s.config().target_coverage * 100.0
        );
        match step {
            Step::NoBoard => format!("no board in view — hold the whole board in the image · {have}"),
            Step::Moving { px } => format!("board moving ({px:.1} px/frame) — hold it still · {have}"),
            Step::Steadying { frames, needed } => format!("holding still {frames}/{needed} · {have}"),
            Step::AlreadyHave => {
                format!("already have a view like this — move the board to a new place or angle · {have}")
            }
            Step::Taken { .. } => format!("view taken · {have}"),
            Step::Done => format!("done · {have}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const B: BoardSize = BoardSize { cols: 3, rows: 2 };

    /// A 3x2 board's corners: top-left at (x, y), 60 px spacing.
    fn board_at(x: f32, y: f32) -> Vec<[f32; 2]> {
        let mut v = Vec::new();
        for j in 0..2 {
            for i in 0..3 {
                v.push([x + 60.0 * i as f32, y + 60.0 * j as f32]);
            }
        }
        v
    }

    fn cfg() -> LiveConfig {
        LiveConfig {
            steady_frames: 3,
            steady_px: 0.5,
            novel_px: 30.0,
            min_views: 3,
            target_coverage: 0.4,
            max_views: 10,
        }
    }

    #[test]
    fn a_view_is_taken_only_after_the_board_held_still() {
        let mut s = ViewSelector::new(600, 400, B, cfg());
        assert_eq!(s.offer(None), Step::NoBoard);
        let a = board_at(10.0, 10.0);
        assert_eq!(s.offer(Some(&a)), Step::Steadying { frames: 0, needed: 3 });
        // moving: 5 px per frame
        assert_eq!(s.offer(Some(&board_at(15.0, 10.0))), Step::Moving { px: 5.0 });
        let b = board_at(15.2, 10.0);
        assert_eq!(s.offer(Some(&b)), Step::Steadying { frames: 1, needed: 3 });
        assert_eq!(s.offer(Some(&board_at(15.3, 10.1))), Step::Steadying { frames: 2, needed: 3 });
        assert!(matches!(s.offer(Some(&board_at(15.3, 10.0))), Step::Taken { views: 1, .. }));
        // staying there takes nothing more
        assert_eq!(s.offer(Some(&board_at(15.3, 10.0))), Step::AlreadyHave);
        assert_eq!(s.views().len(), 1);
        // losing the board resets the steadiness
        assert_eq!(s.offer(None), Step::NoBoard);
        assert_eq!(s.offer(Some(&board_at(15.3, 10.0))), Step::Steadying { frames: 0, needed: 3 });
    }

    #[test]
    fn a_still_board_like_a_taken_view_is_refused_and_coverage_ends_it() {
        let mut s = ViewSelector::new(600, 400, B, cfg());
        let hold = |s: &mut ViewSelector, c: &[[f32; 2]]| {
            let mut last = Step::NoBoard;
            for _ in 0..4 {
                last = s.offer(Some(c));
            }
            s.offer(None);
            last
        };
        assert!(matches!(hold(&mut s, &board_at(10.0, 10.0)), Step::Taken { views: 1, .. }));
        // 10 px away, no new cell: refused
        assert_eq!(hold(&mut s, &board_at(20.0, 12.0)), Step::AlreadyHave);
        // the same board numbered from the other end is the same view
        let mut rev = board_at(10.0, 10.0);
        rev.reverse();
        assert_eq!(hold(&mut s, &rev), Step::AlreadyHave);
        // at the same place but tilted (its far edge shorter): a new view
        let mut tilted = board_at(10.0, 10.0);
        for p in tilted.iter_mut().take(3) {
            p[0] = 10.0 + (p[0] - 10.0) * 0.2 + 48.0;
        }
        assert!(matches!(hold(&mut s, &tilted), Step::Taken { views: 2, .. }));
        // elsewhere in the image: taken, coverage grows
        assert!(matches!(hold(&mut s, &board_at(400.0, 10.0)), Step::Taken { views: 3, .. }));
        let c2 = s.coverage().fraction();
        assert!(c2 > 0.0 && c2 < 0.4, "{c2}");
        assert!(matches!(hold(&mut s, &board_at(10.0, 250.0)), Step::Taken { views: 4, .. }));
        assert!(!s.done(), "4 views but coverage {:.2} < 0.4", s.coverage().fraction());
        // a big board reaching the image's corners completes the coverage
        let big: Vec<[f32; 2]> =
            vec![[0.0, 0.0], [300.0, 0.0], [600.0, 0.0], [0.0, 400.0], [300.0, 400.0], [600.0, 400.0]];
        assert_eq!(hold(&mut s, &big), Step::Done);
        assert!(s.done());
        assert_eq!(s.offer(Some(&big)), Step::Done);
    }

    #[test]
    fn the_cap_ends_a_session_even_without_coverage() {
        let mut c = cfg();
        c.max_views = 2;
        c.target_coverage = 1.0;
        let mut s = ViewSelector::new(600, 400, B, c);
        for (x, y) in [(10.0, 10.0), (300.0, 200.0)] {
            for _ in 0..4 {
                s.offer(Some(&board_at(x, y)));
            }
            s.offer(None);
        }
        assert!(s.done());
        assert_eq!(s.views().len(), 2);
    }
}
