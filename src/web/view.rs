//! What the web side reads of the running appliance: shared, lock-free
//! state only (atomic counters, latest-value slots, live histograms), each
//! read when a scrape or a page asks; and what it may ask the appliance to do.

use super::actions::ActionRunner;
use super::render::Scene;
use crate::messages::Measurement;
use crate::plc::client::WriterShared;
use crate::plc::registers::RegisterMapConfig;
use crate::rt::latest::Latest;
use crate::telemetry::live::LiveLatency;
use crate::telemetry::view_frames::ViewFrames;
use crate::telemetry::Accounting;
use std::net::SocketAddr;
use std::sync::Arc;

/// A read of a value the layers above own (the pipeline's reference epoch):
/// a closure over their shared state, so this layer needs none of their types.
pub type Probe<T> = Arc<dyn Fn() -> T + Send + Sync>;

/// The appliance as the web side sees it.
#[derive(Clone)]
pub struct ApplianceView {
    /// Frames captured, measured, dropped and refused, by reason and kind.
    pub accounting: Arc<Accounting>,
    /// The newest measurement (what the PLC writer takes too).
    pub latest: Arc<Latest<Measurement>>,
    /// The PLC link: its state and counters, the alarm the PLC is shown,
    /// the end-to-end latency.
    pub writer: Arc<WriterShared>,
    /// Is there a PLC link at all (client or simulator)?
    pub has_plc: bool,
    /// Does the OPC UA server run (its publish latency is in `latency`)?
    pub has_opcua: bool,
    /// Each stage's service time and each frame's CPU, live.
    pub latency: Arc<LiveLatency>,
    /// The reference epoch new frames are measured against.
    pub reference_epoch: Probe<u32>,
    /// The live image's frames and overlays.
    pub frames: Arc<ViewFrames>,
    /// What the overlays are drawn with.
    pub scene: Scene,
    /// Where the register block can be read back (the PLC, the simulator or server mode).
    pub plc_registers: Option<(SocketAddr, RegisterMapConfig)>,
    /// Carries out the page's actions (None: the appliance takes none, e.g. no control socket).
    pub actions: Option<ActionRunner>,
    /// The accuracy the reference's texture allows (the texture check),
    /// when the reference carries it.
    pub texture: Option<crate::reference::TextureBound>,
    /// The platform's box on the sensor (x0, y0, x1, y1 px) where the
    /// reference saw it (None: the reference has no features).
    pub platform_box_px: Option<[f64; 4]>,
}
