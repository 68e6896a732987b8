//! The keyframe policy: which frames are keyframes (ORB + matching against
//! the reference, refined) and which are tracked (LK from the last pose).
//! One policy for the appliance's capture stage and for
//! `Chain::measure_next` (tiltcam eval, the tests), so both decide alike.
//!
//! A frame is a keyframe when tracking is off, when something asks for one
//! (the tracks degraded and no keyframe answered yet, the PLC forces one, a
//! new reference starts), or when `[tracking] max_interval_frames` frames
//! passed since the last. The policy is a few integers on the caller's
//! stack: deciding allocates nothing and takes no lock (the capture stage
//! decides every frame).
//!
//! In the appliance the keyframe that answers a request is still in flight
//! while later frames are captured: a request waits for that keyframe's
//! outcome instead of asking again every frame, and is issued again after
//! `KEYFRAME_REISSUE_FRAMES` frames in case its answer was lost.

use super::pose::PoseOutcome;
use super::track::{TrackStats, TrackingConfig};

/// Frames after which a keyframe request still unanswered is issued again.
pub const KEYFRAME_REISSUE_FRAMES: u64 = 30;

/// What asks for a keyframe at one frame, besides the interval.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct KeyframeAsks {
    /// Tracking cannot go on: the smallest frame seq a keyframe must have to
    /// answer the request (0: no request).
    pub wanted: u64,
    /// A one-shot request for this very frame (the PLC's command 3, `tiltcam
    /// ctl force-keyframe`, or no pose yet to track from).
    pub forced: bool,
    /// The frame is the first against a new reference (a re-reference): the
    /// tracks belong to the old one.
    pub new_reference: bool,
}

/// Where a sequence of frames stands against the policy.
#[derive(Debug, Clone, Copy)]
pub struct KeyframePolicy {
    tracking: bool,
    max_interval_frames: u32,
    /// Tracked frames since the last keyframe.
    since_keyframe: u32,
    /// Seq of the newest keyframe decided (0: none yet).
    last_keyframe: u64,
}

impl KeyframePolicy {
    pub fn new(cfg: &TrackingConfig) -> Self {
        KeyframePolicy {
            tracking: cfg.enabled,
            max_interval_frames: cfg.max_interval_frames,
            since_keyframe: 0,
            last_keyframe: 0,
        }
    }

    /// Decide the kind of frame `seq` (frames in increasing seq order):
    /// true for a keyframe.
    pub fn decide(&mut self, seq: u64, asks: KeyframeAsks) -> bool {
        let asked = asks.forced || asks.new_reference || request_open(asks.wanted, seq, self.last_keyframe);
        let keyframe = !self.tracking || asked || self.since_keyframe + 1 >= self.max_interval_frames;
        if keyframe {
            self.since_keyframe = 0;
            self.last_keyframe = seq;
        } else {
            self.since_keyframe += 1;
        }
        keyframe
    }

    /// Seq of the newest keyframe decided (0: none yet).
    pub fn last_keyframe(&self) -> u64 {
        self.last_keyframe
    }
}

/// Is a keyframe request still open at frame `seq`? `wanted` is the
/// smallest seq that answers it (0: none), `last_keyframe` the newest
/// keyframe decided so far. A keyframe at or after `wanted` answers it
/// (while it is measured, later frames do not ask again); after
/// `KEYFRAME_REISSUE_FRAMES` frames without an answer the request is open
/// again.
pub fn request_open(wanted: u64, seq: u64, last_keyframe: u64) -> bool {
    wanted != 0 && (last_keyframe < wanted || seq >= last_keyframe + KEYFRAME_REISSUE_FRAMES)
}

/// Has a keyframe newer than the one the tracks were seeded from been
/// decided recently enough that its outcome is still coming? Then the
/// tracker need not ask: that keyframe seeds the tracks, or asks again
/// itself if it fails. `key_seq`: the newest keyframe when frame `seq` was
/// captured; `seeded_from`: the keyframe the tracks come from.
pub fn keyframe_on_its_way(key_seq: u64, seeded_from: u64, seq: u64) -> bool {
    key_seq > seeded_from && seq < key_seq + KEYFRAME_REISSUE_FRAMES
}

/// After tracking one frame: are the tracks lost, or too few to go on?
pub fn tracks_lost(cfg: &TrackingConfig, stats: &TrackStats) -> bool {
    stats.lost || too_few_tracks(cfg, stats.tracked)
}

/// Too few tracks to go on (a lost view tracks none): what `tracks_lost`
/// decided for a frame, as seen downstream from its track count.
pub fn too_few_tracks(cfg: &TrackingConfig, tracked: usize) -> bool {
    tracked < cfg.min_tracks
}

/// After measuring a frame: does tracking need a keyframe next? A tracked
/// frame whose pose degraded (`TrackingConfig::degraded`) or a keyframe
/// measured invalid.
pub fn pose_degraded(cfg: &TrackingConfig, tracked: bool, outcome: &PoseOutcome) -> bool {
    if tracked {
        cfg.degraded(outcome)
    } else {
        !outcome.valid
    }
}

/// The pose stage's feedback after measuring a frame with `tracks` pairs:
/// ask for a keyframe? Not for a tracked frame with too few tracks: the
/// track stage saw that itself and asked, unless a keyframe was already on
/// its way (`keyframe_on_its_way`); asking again here would draw a second
/// keyframe for the same gap (at start-up, frames captured while the first
/// keyframe is measured have no tracks yet).
pub fn pose_asks_keyframe(cfg: &TrackingConfig, tracked: bool, tracks: usize, outcome: &PoseOutcome) -> bool {
    let track_stage_decided = tracked && too_few_tracks(cfg, tracks);
    !track_stage_decided && pose_degraded(cfg, tracked, outcome)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(enabled: bool, max_interval_frames: u32) -> KeyframePolicy {
        KeyframePolicy::new(&TrackingConfig { enabled, max_interval_frames, ..TrackingConfig::default() })
    }

    #[test]
    fn without_tracking_every_frame_is_a_keyframe() {
        let mut p = policy(false, 10);
        assert!((1..=20).all(|seq| p.decide(seq, KeyframeAsks::default())));
    }

    #[test]
    fn the_interval_bounds_the_frames_between_keyframes() {
        let mut p = policy(true, 4);
        let kinds: Vec<bool> = (1..=9).map(|seq| p.decide(seq, KeyframeAsks::default())).collect();
        assert_eq!(kinds, [false, false, false, true, false, false, false, true, false]);
        assert_eq!(p.last_keyframe(), 8);
    }

    #[test]
    fn a_request_is_answered_once_and_issued_again_when_no_answer_comes() {
        let mut p = policy(true, 1000);
        let want = KeyframeAsks { wanted: 1, ..Default::default() };
        // The first frame answers the request of the start; while its outcome is out, no more.
        assert!(p.decide(1, want));
        assert!(!p.decide(2, want));
        assert!((3..1 + KEYFRAME_REISSUE_FRAMES).all(|seq| !p.decide(seq, want)));
        // No answer after KEYFRAME_REISSUE_FRAMES: asked again.
        assert!(p.decide(1 + KEYFRAME_REISSUE_FRAMES, want));
        // A request after the newest keyframe is answered at once.
        let later = KeyframeAsks { wanted: 40, ..Default::default() };
        assert!(p.decide(40, later));
    }

    #[test]
    fn forced_and_new_reference_frames_are_keyframes() {
        let mut p = policy(true, 1000);
        assert!(!p.decide(1, KeyframeAsks::default()));
        assert!(p.decide(2, KeyframeAsks { forced: true, ..Default::default() }));
        assert!(!p.decide(3, KeyframeAsks::default()));
        assert!(p.decide(4, KeyframeAsks { new_reference: true, ..Default::default() }));
    }

    #[test]
    fn the_pose_stage_leaves_too_few_tracks_to_the_track_stage() {
        let cfg = TrackingConfig::default();
        let invalid = PoseOutcome::default();
        assert!(!invalid.valid);
        assert!(!pose_asks_keyframe(&cfg, true, 0, &invalid), "no tracks yet: the track stage decided");
        assert!(pose_asks_keyframe(&cfg, true, cfg.min_tracks, &invalid), "enough tracks, yet no pose");
        assert!(pose_asks_keyframe(&cfg, false, 0, &invalid), "a keyframe measured invalid");
    }

    #[test]
    fn a_keyframe_on_its_way_holds_the_trackers_request() {
        assert!(keyframe_on_its_way(10, 5, 12));
        assert!(!keyframe_on_its_way(10, 10, 12), "the tracks already come from it");
        assert!(!keyframe_on_its_way(10, 5, 10 + KEYFRAME_REISSUE_FRAMES), "too long without an outcome");
    }
}
