//! `/metrics`: the appliance in OpenMetrics text, for a fleet's Prometheus.
//!
//! A custom `Collector` (prometheus-client) reads every value when
//! Prometheus scrapes: the frame accounting's atomic counters, the newest
//! measurement's latest-value slot, the PLC writer's counters and the live
//! histograms (`telemetry::live`). Nothing is recorded into a
//! prometheus-client metric (those lock on every observation), so a stage
//! does not do anything for `/metrics` beyond its atomic adds.
//!
//! Names follow Prometheus' conventions: the `tiltcam_` prefix, base units
//! (seconds, degrees), `_total` on counters (the encoder adds it), one label
//! per dimension (`reason`, `kind`, `stage`, `axis`).

use super::view::ApplianceView;
use crate::messages::{AlarmCode, DropReason, InvalidReason, StageId, FRAME_KIND_KEYFRAME, FRAME_KIND_TRACKED};
use crate::plc::client::LinkState;
use crate::rt::clock::monotonic_ns;
use crate::telemetry::live::{LiveCounts, BUCKETS_US};
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeLabelSet, MetricEncoder, NoLabelSet};
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::{Registry, Unit};
use std::fmt::Error;

/// The frame kinds as labels (index: FRAME_KIND_*).
const KINDS: [(u8, &str); 2] = [(FRAME_KIND_KEYFRAME, "keyframe"), (FRAME_KIND_TRACKED, "tracked")];

/// The collector over one running appliance.
pub struct ApplianceCollector {
    view: ApplianceView,
}

impl std::fmt::Debug for ApplianceCollector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ApplianceCollector")
    }
}

/// A registry holding the appliance's collector: what `/metrics` encodes.
pub fn registry(view: ApplianceView) -> Registry {
    let mut r = Registry::default();
    r.register_collector(Box::new(ApplianceCollector { view }));
    r
}

/// The exposition formats `/metrics` speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// OpenMetrics 1.0 text (ends with `# EOF`): what Prometheus asks for first.
    OpenMetrics,
    /// Prometheus' text format 0.0.4, for clients that do not ask for
    /// OpenMetrics (curl, `promtool check metrics`).
    PrometheusText,
}

impl Format {
    /// The format an `Accept` header asks for.
    pub fn from_accept(accept: &str) -> Format {
        match accept.contains("application/openmetrics-text") {
            true => Format::OpenMetrics,
            false => Format::PrometheusText,
        }
    }

    pub fn content_type(self) -> &'static str {
        match self {
            Format::OpenMetrics => "application/openmetrics-text; version=1.0.0; charset=utf-8",
            Format::PrometheusText => "text/plain; version=0.0.4; charset=utf-8",
        }
    }
}

/// The whole exposition in `format`.
pub fn exposition(registry: &Registry, format: Format) -> Result<String, Error> {
    let mut out = String::with_capacity(16 * 1024);
    match format {
        Format::OpenMetrics => prometheus_client::encoding::text::encode(&mut out, registry)?,
        Format::PrometheusText => prometheus_client::encoding::prometheus_text::encode(&mut out, registry)?,
    }
    Ok(out)
}

fn counter(m: &mut MetricEncoder, v: u64) -> Result<(), Error> {
    m.encode_counter::<NoLabelSet, u64, u64>(&v, None)
}

fn counter_of(enc: &mut DescriptorEncoder, name: &str, help: &str, v: u64) -> Result<(), Error> {
    counter(&mut enc.encode_descriptor(name, help, None, MetricType::Counter)?, v)
}

fn gauge_of(enc: &mut DescriptorEncoder, name: &str, help: &str, unit: Option<&Unit>, v: f64) -> Result<(), Error> {
    enc.encode_descriptor(name, help, unit, MetricType::Gauge)?.encode_gauge(&v)
}

/// A histogram in seconds from live counts in µs.
fn histogram(m: &mut MetricEncoder, c: &LiveCounts) -> Result<(), Error> {
    let mut buckets = [(0.0, 0u64); BUCKETS_US.len() + 1];
    for (i, b) in buckets.iter_mut().enumerate() {
        let bound = BUCKETS_US.get(i).map_or(f64::INFINITY, |&us| us as f64 / 1e6);
        *b = (bound, c.per_bucket[i]);
    }
    m.encode_histogram::<NoLabelSet>(c.sum_us as f64 / 1e6, c.count, &buckets, None)
}

/// A histogram without labels, in seconds, from live counts in µs.
fn histogram_of(enc: &mut DescriptorEncoder, name: &str, help: &str, c: &LiveCounts) -> Result<(), Error> {
    histogram(&mut enc.encode_descriptor(name, help, Some(&Unit::Seconds), MetricType::Histogram)?, c)
}

fn family<'a, S: EncodeLabelSet>(m: &'a mut MetricEncoder, labels: &'a S) -> Result<MetricEncoder<'a>, Error> {
    m.encode_family(labels)
}

impl ApplianceCollector {
    fn frames(&self, enc: &mut DescriptorEncoder) -> Result<(), Error> {
        let a = &self.view.accounting;
        counter_of(enc, "tiltcam_frames_captured", "Frames the camera delivered.", a.snapshot_captured())?;
        let mut m = enc.encode_descriptor(
            "tiltcam_frames",
            "Frames that reached the pose stage (measured or not), by kind: keyframe (ORB + matching) or tracked (LK).",
            None,
            MetricType::Counter,
        )?;
        let by_kind = a.by_kind();
        for (k, name) in KINDS {
            counter(&mut family(&mut m, &[("kind", name)])?, by_kind[k as usize])?;
        }
        let mut m = enc.encode_descriptor(
            "tiltcam_frames_dropped",
            "Frames dropped before they were measured, by reason.",
            None,
            MetricType::Counter,
        )?;
        for r in DropReason::ALL.iter().skip(1) {
            counter(&mut family(&mut m, &[("reason", r.name())])?, a.dropped_for(*r))?;
        }
        counter_of(enc, "tiltcam_measurements_valid", "Measurements sent valid.", a.measured_count())?;
        let mut m = enc.encode_descriptor(
            "tiltcam_measurements_invalid",
            "Measurements refused by the pose stage, by reason (the PLC's invalid_reason).",
            None,
            MetricType::Counter,
        )?;
        for r in InvalidReason::ALL.iter().skip(1).filter(|r| **r != InvalidReason::Dropped) {
            counter(&mut family(&mut m, &[("reason", r.name())])?, a.invalid_for(*r))?;
        }
        Ok(())
    }

    fn measurement(&self, enc: &mut DescriptorEncoder) -> Result<(), Error> {
        let newest = self.view.latest.newer_than(0).map(|(_, m)| m);
        let m = newest.unwrap_or_default();
        let deg = Unit::Other("degrees".into());
        let mut g = enc.encode_descriptor(
            "tiltcam_tilt",
            "The newest measurement's tilt about the platform's x and y axes, against the level reference.",
            Some(&deg),
            MetricType::Gauge,
        )?;
        for (axis, v) in [("x", m.tilt_x_deg), ("y", m.tilt_y_deg)] {
            family(&mut g, &[("axis", axis)])?.encode_gauge(&v)?;
        }
        let mut g = enc.encode_descriptor(
            "tiltcam_tilt_sigma",
            "One standard deviation of the newest measurement's tilt.",
            Some(&deg),
            MetricType::Gauge,
        )?;
        for (axis, v) in [("x", m.sigma_x_deg), ("y", m.sigma_y_deg)] {
            family(&mut g, &[("axis", axis)])?.encode_gauge(&v)?;
        }
        gauge_of(enc, "tiltcam_measurement_valid", "1 when the newest measurement is valid.", None, m.valid as f64)?;
        gauge_of(
            enc,
            "tiltcam_measurement_invalid_reason",
            "The newest measurement's invalid_reason code (0: valid).",
            None,
            m.invalid_reason as f64,
        )?;
        let age = match newest {
            Some(m) => monotonic_ns().saturating_sub(m.t_capture_ns) as f64 / 1e9,
            None => f64::NAN,
        };
        gauge_of(
            enc,
            "tiltcam_measurement_age",
            "Time since the newest measurement's frame was captured.",
            Some(&Unit::Seconds),
            age,
        )?;
        gauge_of(
            enc,
            "tiltcam_reference_epoch",
            "The reference epoch frames are measured against: 1 at start, +1 per re-reference.",
            None,
            (self.view.reference_epoch)() as f64,
        )
    }

    fn alarms(&self, enc: &mut DescriptorEncoder) -> Result<(), Error> {
        let now = self.view.writer.alarm();
        gauge_of(enc, "tiltcam_alarm_code", "The alarm the PLC is shown (0: none).", None, now.code() as f64)?;
        let mut g = enc.encode_descriptor(
            "tiltcam_alarm_active",
            "1 for the alarm the PLC is shown, 0 for every other.",
            None,
            MetricType::Gauge,
        )?;
        for a in AlarmCode::ALL.iter().skip(1) {
            family(&mut g, &[("alarm", a.name())])?.encode_gauge(&((*a == now) as u8 as f64))?;
        }
        Ok(())
    }

    fn latency(&self, enc: &mut DescriptorEncoder) -> Result<(), Error> {
        let mut h = enc.encode_descriptor(
            "tiltcam_stage_service",
            "Each stage's service time per frame (in to out).",
            Some(&Unit::Seconds),
            MetricType::Histogram,
        )?;
        for s in StageId::ALL.iter().filter(|s| **s != StageId::Writer) {
            histogram(&mut family(&mut h, &[("stage", s.name())])?, &self.view.latency.stage_service[*s].read())?;
        }
        let mut h = enc.encode_descriptor(
            "tiltcam_frame_cpu",
            "CPU time each measured frame took over every stage, by kind.",
            Some(&Unit::Seconds),
            MetricType::Histogram,
        )?;
        for (k, name) in KINDS {
            histogram(&mut family(&mut h, &[("kind", name)])?, &self.view.latency.frame_cpu[k as usize].read())?;
        }
        if self.view.has_plc {
            histogram_of(
                enc,
                "tiltcam_end_to_end_latency",
                "Capture to the PLC's acknowledgement of the write, per measurement.",
                &self.view.writer.e2e_live.read(),
            )?;
        }
        if self.view.has_opcua {
            histogram_of(
                enc,
                "tiltcam_opcua_publish_latency",
                "Capture to the value handed to the OPC UA server's subscriptions, per measurement.",
                &self.view.latency.opcua_publish.read(),
            )?;
        }
        Ok(())
    }

    fn plc(&self, enc: &mut DescriptorEncoder) -> Result<(), Error> {
        if !self.view.has_plc {
            return Ok(());
        }
        let w = &self.view.writer;
        gauge_of(enc, "tiltcam_plc_link_up", "1 while the link to the PLC is up.", None, w.link_up() as u8 as f64)?;
        let state = w.link_state();
        let mut g = enc.encode_descriptor(
            "tiltcam_plc_link_state",
            "1 for the PLC link's state now (connecting, up, down, stopped).",
            None,
            MetricType::Gauge,
        )?;
        for (s, name) in [
            (LinkState::Connecting, "connecting"),
            (LinkState::Up, "up"),
            (LinkState::Down, "down"),
            (LinkState::Stopped, "stopped"),
        ] {
            family(&mut g, &[("state", name)])?.encode_gauge(&((s == state) as u8 as f64))?;
        }
        let c = w.counters();
        counter_of(enc, "tiltcam_plc_writes", "Register blocks the PLC acknowledged.", c.written)?;
        counter_of(enc, "tiltcam_plc_timeouts", "Writes to the PLC that timed out.", c.timeouts)?;
        counter_of(enc, "tiltcam_plc_errors", "Writes to the PLC that failed (I/O error or exception).", c.errors)?;
        counter_of(enc, "tiltcam_plc_reconnects", "Connections to the PLC made again after a loss.", c.reconnects)?;
        counter_of(
            enc,
            "tiltcam_plc_superseded",
            "Measurements replaced by a newer one before they could be written.",
            c.superseded,
        )
    }
}

impl Collector for ApplianceCollector {
    fn encode(&self, mut enc: DescriptorEncoder) -> Result<(), Error> {
        enc.encode_descriptor("tiltcam_build", "The running tiltcam's version.", None, MetricType::Info)?
            .encode_info(&[("version", env!("CARGO_PKG_VERSION"))])?;
        self.frames(&mut enc)?;
        self.measurement(&mut enc)?;
        self.alarms(&mut enc)?;
        self.latency(&mut enc)?;
        self.plc(&mut enc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::Measurement;
    use std::sync::Arc;

    fn view() -> ApplianceView {
        ApplianceView {
            accounting: Default::default(),
            latest: Arc::new(crate::rt::latest::Latest::new(Measurement::default())),
            writer: crate::plc::client::WriterShared::new(),
            has_plc: true,
            has_opcua: true,
            latency: Default::default(),
            reference_epoch: Arc::new(|| 3),
            frames: Default::default(),
            scene: crate::web::render::Scene { camera: crate::camera::CameraModel::study(), platform: [0.0; 4] },
            plc_registers: None,
            actions: None,
            texture: None,
            platform_box_px: None,
        }
    }

    #[test]
    fn the_exposition_reads_the_shared_state_when_asked() {
        let v = view();
        let r = registry(v.clone());
        for _ in 0..7 {
            v.accounting.captured();
        }
        v.accounting.dropped(DropReason::Stale);
        v.accounting.ended_as(FRAME_KIND_TRACKED);
        v.latest.publish(Measurement { tilt_x_deg: 1.25, valid: 1, ..Default::default() });
        v.latency.stage_service[StageId::Orb].record(2_500);
        v.writer.e2e_live.record(40_000);
        v.latency.opcua_publish.record(1_200);
        let text = exposition(&r, Format::OpenMetrics).unwrap();
        for line in [
            "tiltcam_frames_captured_total 7",
            "tiltcam_frames_dropped_total{reason=\"stale\"} 1",
            "tiltcam_frames_total{kind=\"tracked\"} 1",
            "tiltcam_tilt_degrees{axis=\"x\"} 1.25",
            "tiltcam_measurement_valid 1.0",
            "tiltcam_reference_epoch 3.0",
            "tiltcam_stage_service_seconds_bucket{le=\"0.003\",stage=\"orb\"} 1",
            "tiltcam_stage_service_seconds_count{stage=\"orb\"} 1",
            "tiltcam_end_to_end_latency_seconds_bucket{le=\"+Inf\"} 1",
            "tiltcam_opcua_publish_latency_seconds_bucket{le=\"0.0015\"} 1",
            "tiltcam_build_info{version=\"",
            "tiltcam_alarm_active{alarm=\"camera_stalled\"} 0",
        ] {
            assert!(text.contains(line), "no {line:?} in\n{text}");
        }
        assert!(text.ends_with("# EOF\n"));
        // Read again later: the values moved, nothing was registered twice.
        v.accounting.captured();
        assert!(exposition(&r, Format::OpenMetrics).unwrap().contains("tiltcam_frames_captured_total 8"));
        let text = exposition(&r, Format::PrometheusText).unwrap();
        assert!(
            text.contains("# TYPE tiltcam_frames_captured_total counter\ntiltcam_frames_captured_total 8"),
            "{text}"
        );
        assert!(!text.contains("# EOF"));
        // Without the OPC UA server, no histogram of it.
        let off = exposition(&registry(ApplianceView { has_opcua: false, ..view() }), Format::PrometheusText).unwrap();
        assert!(!off.contains("tiltcam_opcua_publish_latency"), "{off}");
    }
}
