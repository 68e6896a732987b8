//! What ends a stage, with its cause kept as a typed error (iceoryx2's, the
//! frame source's, the measurement library's) so the log and the run's
//! error show the whole chain, and a caller can match on the kind.

use crate::measure::MeasureError;
use crate::messages::StageId;
use crate::rt::channel::ChannelError;
use crate::source::SourceError;

/// Why a stage's loop stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// Creating or using one of the stage's links (the link is named in it).
    #[error(transparent)]
    Channel(#[from] ChannelError),
    /// No shared-memory sample for an output image: every sample of the
    /// link is held (a downstream stage keeps them, or has stopped).
    #[error("no shared-memory sample of {len} bytes to loan for the {output} image")]
    Loan {
        output: &'static str,
        len: usize,
        #[source]
        source: iceoryx2::port::LoanError,
    },
    /// The frame source failed in a way it cannot recover from.
    #[error("the frame source")]
    Source(#[source] SourceError),
    /// The measurement library (crate::measure) refused or failed.
    #[error(transparent)]
    Measure(#[from] MeasureError),
    /// `--inject-faults stage_error`.
    #[error("an injected error (fault stage_error)")]
    Injected,
    #[error("panicked: {message}")]
    Panicked { message: String },
    /// This stage set up, but another did not: all stop before the first frame.
    #[error("another stage failed to start")]
    PeerFailedToStart,
}

/// A stage that failed, and why.
#[derive(Debug, thiserror::Error)]
#[error("the {} stage", stage.name())]
pub struct StageFailed {
    pub stage: StageId,
    #[source]
    pub source: StageError,
}

pub use crate::rt::error_chain::chain;
