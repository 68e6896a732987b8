//! The stages of the pipeline, by name: what every per-stage array
//! (heartbeats, time stamps, reports) is indexed by.

/// One stage thread of the pipeline. The discriminant is the index into
/// every per-stage array; it never changes meaning within a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum StageId {
    Capture = 0,
    Undistort = 1,
    Orb = 2,
    Match = 3,
    Pose = 4,
    Track = 5,
    Writer = 6,
}

/// How many stages there are (the length of every per-stage array).
pub const STAGE_COUNT: usize = 7;

impl StageId {
    /// In pipeline order (the order of reports).
    pub const ALL: [StageId; STAGE_COUNT] = [
        StageId::Capture,
        StageId::Undistort,
        StageId::Orb,
        StageId::Match,
        StageId::Pose,
        StageId::Track,
        StageId::Writer,
    ];

    pub const fn index(self) -> usize {
        self as usize
    }

    pub fn from_index(i: usize) -> Option<StageId> {
        Self::ALL.get(i).copied()
    }

    /// The name in reports, logs and thread names.
    pub const fn name(self) -> &'static str {
        match self {
            StageId::Capture => "capture",
            StageId::Undistort => "undistort",
            StageId::Orb => "orb",
            StageId::Match => "match",
            StageId::Pose => "pose",
            StageId::Track => "track",
            StageId::Writer => "plc_writer",
        }
    }

    pub fn from_name(name: &str) -> Option<StageId> {
        Self::ALL.iter().copied().find(|s| s.name() == name)
    }
}

/// Per-stage arrays are indexed by the stage itself: `heartbeat[StageId::Orb]`.
impl<T> std::ops::Index<StageId> for [T; STAGE_COUNT] {
    type Output = T;
    fn index(&self, stage: StageId) -> &T {
        &self[stage.index()]
    }
}

impl<T> std::ops::IndexMut<StageId> for [T; STAGE_COUNT] {
    fn index_mut(&mut self, stage: StageId) -> &mut T {
        &mut self[stage.index()]
    }
}

impl std::fmt::Display for StageId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn indices_names_and_order_agree() {
        for (i, s) in StageId::ALL.iter().enumerate() {
            assert_eq!(s.index(), i);
            assert_eq!(StageId::from_index(i), Some(*s));
            assert_eq!(StageId::from_name(s.name()), Some(*s));
        }
        assert_eq!(StageId::from_index(STAGE_COUNT), None);
        assert_eq!(StageId::from_name("nope"), None);
    }
}
