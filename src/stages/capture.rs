//! The capture stage: takes each frame from the source straight into a loaned
//! shared-memory sample, stamps it with the source's monotonic timestamp and a
//! pipeline sequence number, and decides its kind: a keyframe (ORB +
//! matching) or a tracked frame (LK), by the keyframe policy
//! (`measure::policy`): at least every `[tracking] max_interval_frames`, at
//! once when the track or pose stage says the tracks degraded, when the PLC
//! forces one, or when a new reference starts.

use super::{finish, forward_drop, start_together, StageContext, StageReport};
use super::{Result, StageError, StageFailed};
use crate::measure::policy::KeyframePolicy;
use crate::measure::track::TrackingConfig;
use crate::messages::{DropReason, FrameHeader, MatchSet, StageId};
use crate::messages::{FRAME_KIND_KEYFRAME, FRAME_KIND_TRACKED};
use crate::rt::channel;
use crate::rt::clock::monotonic_ns;
use crate::source::{FrameSource, SourceError};
use crate::telemetry::repeat::Log;

/// How often a vanished camera is tried again.
const RETRY_EVERY: std::time::Duration = std::time::Duration::from_millis(200);
/// How often a camera that stays gone is logged again (with the count of attempts).
const GONE_LOG_EVERY: std::time::Duration = std::time::Duration::from_secs(10);

/// Counts of source events that are not frames (for the report).
#[derive(Debug, Default, Clone, Copy)]
pub struct SourceEvents {
    pub timeouts: u64,
    pub disconnects: u64,
    /// Frames the source skipped before capture (gaps in its own sequence:
    /// a camera or renderer that dropped frames because we were late).
    pub source_skipped: u64,
}

pub fn run(
    ctx: &StageContext,
    source: &mut dyn FrameSource,
    tracking: &TrackingConfig,
) -> Result<(StageReport, SourceEvents), StageFailed> {
    super::guarded(&ctx.shared, crate::messages::StageId::Capture, || run_loop(ctx, source, tracking))
}

fn run_loop(
    ctx: &StageContext,
    source: &mut dyn FrameSource,
    tracking: &TrackingConfig,
) -> Result<(StageReport, SourceEvents)> {
    let StageContext { shared, links, barrier, .. } = ctx;
    let (w, h) = (source.width(), source.height());
    let len = (w * h) as usize;
    let (_node, tx, drops) = start_together(shared, barrier, || {
        let node = channel::node("capture")?;
        let tx = links.frames_tx(&node, "raw", len)?;
        let drops = links.merged_tx::<MatchSet>(&node, "matches")?;
        Ok((node, tx, drops))
    })?;
    let mut report = StageReport::new(StageId::Capture).with_intervals(&shared.intervals);
    let mut events = SourceEvents::default();
    let mut seq: u64 = 0;
    let mut last_source_seq: Option<u64> = None;
    let mut policy = KeyframePolicy::new(tracking);
    // The reference epoch of the last frame (the first frame is a keyframe anyway).
    let mut last_epoch = shared.control.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
    // The camera gone: logged once, then a count every so often, and when it is back.
    let mut gone = crate::telemetry::repeat::Repeated::new(GONE_LOG_EVERY);
    let result = loop {
        shared.health.beat(StageId::Capture);
        if shared.should_stop() {
            break Ok(());
        }
        // loan_slice fills with zeros once; the source then writes every pixel.
        let mut sample = match tx.publisher.loan_slice(len) {
            Ok(s) => s,
            Err(source) => break Err(StageError::Loan { output: "raw", len, source }),
        };
        let got = source.next_frame(sample.payload_mut());
        let state = match &got {
            Err(SourceError::Timeout(_)) => crate::supervisor::health::SOURCE_TIMEOUT,
            Err(SourceError::Disconnected(_)) => crate::supervisor::health::SOURCE_DISCONNECTED,
            Err(SourceError::Corrupt(_)) => crate::supervisor::health::SOURCE_BAD_FRAME,
            _ => crate::supervisor::health::SOURCE_OK,
        };
        shared.health.source_state.store(state, std::sync::atomic::Ordering::Relaxed);
        if !matches!(got, Err(SourceError::Disconnected(_))) {
            if let Some(retries) = gone.ended() {
                tracing::warn!("camera back after {retries} reconnection attempts");
            }
        }
        match got {
            Ok(meta) => {
                if let Some(last) = last_source_seq {
                    events.source_skipped += meta.source_seq.saturating_sub(last + 1);
                }
                last_source_seq = Some(meta.source_seq);
                seq += 1;
                shared.accounting.captured();
                let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
                // A new reference (re-reference) starts with a keyframe: the tracks belong to the old one.
                let epoch = shared.control.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
                let new_epoch = epoch != last_epoch;
                last_epoch = epoch;
                let keyframe = policy.decide(seq, shared.control.keyframe_asks(new_epoch));
                let kind = if keyframe { FRAME_KIND_KEYFRAME } else { FRAME_KIND_TRACKED };
                let mut hdr = FrameHeader {
                    seq,
                    t_capture_ns: meta.t_capture_ns,
                    truth: meta.truth,
                    width: w,
                    height: h,
                    kind,
                    key_seq: policy.last_keyframe(),
                    ref_epoch: epoch,
                    ..Default::default()
                };
                hdr.stamps.t_in[StageId::Capture] = meta.t_capture_ns;
                // The web page's live image, when somebody watches (at most 10 a second).
                shared.handoffs.view.offer_image(seq, meta.t_capture_ns, w, h, sample.payload());
                // The classifier's cross-check, when on (at most [classifier] rate_hz a second).
                shared.handoffs.check.offer_image(seq, meta.t_capture_ns, w, h, sample.payload());
                hdr.stamps.t_out[StageId::Capture] = monotonic_ns();
                report.record_service(
                    hdr.stamps.t_out[StageId::Capture].saturating_sub(meta.t_capture_ns) / 1000,
                    hdr.stamps.t_out[StageId::Capture],
                );
                hdr.cpu_ns = crate::rt::thread::current_thread_cpu_time_ns().saturating_sub(cpu0);
                report.charge(kind, cpu0);
                *sample.user_header_mut() = hdr;
                let sent = match tx.delivered(sample.send()) {
                    Ok(true) => Ok(()),
                    Ok(false) => forward_drop(&drops, shared, &hdr, DropReason::Overrun),
                    Err(e) => Err(e.into()),
                };
                if let Err(e) = sent {
                    break Err(e);
                }
            }
            Err(SourceError::Timeout(_)) => events.timeouts += 1,
            Err(SourceError::Corrupt(_)) => {
                seq += 1;
                shared.accounting.captured();
                let hdr = FrameHeader {
                    seq,
                    t_capture_ns: monotonic_ns(),
                    width: w,
                    height: h,
                    kind: FRAME_KIND_TRACKED,
                    key_seq: policy.last_keyframe(),
                    ref_epoch: last_epoch,
                    ..Default::default()
                };
                if let Err(e) = forward_drop(&drops, shared, &hdr, DropReason::SourceError) {
                    break Err(e);
                }
            }
            Err(SourceError::EndOfStream) => break Ok(()),
            Err(SourceError::Disconnected(what)) => {
                events.disconnects += 1;
                match gone.occurred(monotonic_ns()) {
                    Log::First => tracing::error!("camera disconnected: {what}; retrying every {RETRY_EVERY:?}"),
                    Log::Again(n) => {
                        tracing::error!(
                            "camera still disconnected: {what}; {n} more attempts in the last {GONE_LOG_EVERY:?}"
                        )
                    }
                    Log::Quiet => {}
                }
                std::thread::sleep(RETRY_EVERY);
            }
            Err(e @ SourceError::Other(_)) => break Err(StageError::Source(e)),
        }
    };
    finish(shared, StageId::Capture);
    result.map(|_| (report.closed(), events))
}
