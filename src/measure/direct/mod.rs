//! The study's direct (photometric) method: the reference's own pixels,
//! aligned with the frame, as the last step of a keyframe's measurement.
//!
//! Points tracked by LK carry the texture only through a few hundred small
//! windows; the direct method uses every well-textured pixel of the
//! platform. Each such pixel of the reference, picked once, is a point on
//! the level plane with a brightness. Per keyframe, from the refined pose:
//! Gauss–Newton on SE(3) and the frame's photometry (gain, offset, and a
//! a quadratic gain field across the image for vignetting and uneven light), minimising the robust
//! difference between the frame at the pose's projection of each point and
//! the reference's brightness there. Robust weights (Huber, then Tukey's
//! biweight once the scale is known) let occluders and glare go.
//!
//! The tilt's σ comes from the cluster-robust ("sandwich") covariance over
//! blocks of the reference: neighbouring pixels' residuals are correlated
//! (blur, interpolation), and a covariance that treated them as independent
//! would claim a precision the frame does not hold.
//!
//! Where each part is:
//! - `config.rs`: `[direct]`, checked at start-up;
//! - `select.rs`: the pixels picked on the reference;
//! - `align.rs`: `DirectAligner`, the Gauss–Newton and its covariance.

mod align;
mod config;
mod select;

pub use align::{DirectAligner, DirectResult};
pub use config::DirectConfig;
