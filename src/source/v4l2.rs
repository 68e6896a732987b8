//! A V4L2 camera (v4l crate, mmap streaming) behind [`FrameSource`].
//!
//! Format negotiation prefers GREY (8-bit luma, copied as is), then YUYV (the
//! Y plane is every other byte). MJPEG-only cameras are refused with a clear
//! message for now. Each frame is stamped with the driver's buffer timestamp
//! (CLOCK_MONOTONIC for every vb2-based driver, UVC included) and its driver
//! sequence number; gaps in the sequence are counted.
//!
//! The pixel conversions are pure functions ([`grey_to_gray`],
//! [`yuyv_to_gray`]) so they are tested without a camera.
//!
//! Notes on the v4l 0.14 crate that shape this file:
//! - `mmap::Stream::next()` re-queues the previous buffer before dequeuing. If a
//!   dequeue times out, that buffer is still queued and the next `next()`
//!   fails with EINVAL. After a timeout we therefore first `dequeue()` the
//!   outstanding buffer (losing that one frame, visible as a sequence gap);
//!   after any other stream error the stream is torn down and re-created.
//! - `Format`/`Capabilities` conversions in v4l `expect()`/`unwrap()` on values
//!   they do not know (a new colorspace, a non-UTF-8 card name): the
//!   negotiation runs under `catch_unwind` so that becomes an error, not a
//!   crash.
//! - `Stream`'s `Drop` panics if VIDIOC_STREAMOFF fails with anything but
//!   ENODEV; nothing to do about that from outside.

use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use v4l::buffer::Type as BufType;
use v4l::io::mmap::Stream as MmapStream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, FourCC};

use crate::rt::clock::monotonic_ns;
use crate::source::{FrameMeta, FrameSource, SourceError};

// ---------------------------------------------------------------------------
// Pixel conversion (pure, allocation-free)
// ---------------------------------------------------------------------------

/// Why a buffer could not be converted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    #[error("truncated buffer: {got} bytes, {needed} needed for {width}x{height} with stride {stride}")]
    Truncated { needed: usize, got: usize, width: usize, height: usize, stride: usize },
    #[error("stride {stride} is shorter than a row ({row} bytes)")]
    BadStride { stride: usize, row: usize },
    #[error("output buffer holds {got} bytes, {needed} needed")]
    OutputTooSmall { needed: usize, got: usize },
}

/// Bytes a strided image occupies: full strides for all rows but the last,
/// which needs only its pixels (drivers may omit the final row's padding).
fn strided_len(stride: usize, row: usize, height: usize) -> usize {
    if height == 0 {
        0
    } else {
        stride * (height - 1) + row
    }
}

fn check(src: &[u8], stride: usize, row: usize, w: usize, h: usize, out: &[u8]) -> Result<(), ConvertError> {
    if out.len() < w * h {
        return Err(ConvertError::OutputTooSmall { needed: w * h, got: out.len() });
    }
    if h > 1 && stride < row {
        return Err(ConvertError::BadStride { stride, row });
    }
    let needed = strided_len(stride, row, h);
    if src.len() < needed {
        return Err(ConvertError::Truncated { needed, got: src.len(), width: w, height: h, stride });
    }
    Ok(())
}

/// GREY (8-bit luma) with `stride` bytes per line → tightly packed
/// `width*height` gray in `out`.
pub fn grey_to_gray(
    src: &[u8],
    stride: usize,
    width: usize,
    height: usize,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    check(src, stride, width, width, height, out)?;
    if stride == width {
        out[..width * height].copy_from_slice(&src[..width * height]);
        return Ok(());
    }
    for y in 0..height {
        let s = &src[y * stride..y * stride + width];
        out[y * width..(y + 1) * width].copy_from_slice(s);
    }
    Ok(())
}

/// YUYV 4:2:2 (Y0 U Y1 V …) with `stride` bytes per line → the Y plane,
/// tightly packed, in `out`.
pub fn yuyv_to_gray(
    src: &[u8],
    stride: usize,
    width: usize,
    height: usize,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    let row = 2 * width;
    check(src, stride, row, width, height, out)?;
    for y in 0..height {
        let s = &src[y * stride..y * stride + row];
        let o = &mut out[y * width..(y + 1) * width];
        for (d, px) in o.iter_mut().zip(s.chunks_exact(2)) {
            *d = px[0];
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Timestamps and sequence numbers (pure)
// ---------------------------------------------------------------------------

const V4L2_BUF_FLAG_ERROR: u32 = 0x0000_0040;
const V4L2_BUF_FLAG_TIMESTAMP_MASK: u32 = 0x0000_e000;
const V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x0000_2000;

/// The capture time of a buffer in CLOCK_MONOTONIC ns, from the driver's
/// `timeval`, or `now_ns` when the driver gave none (zero), says it is not
/// monotonic (COPY / UNKNOWN timestamp type), or gave one that cannot be on
/// our clock (in the future, or more than 10 s old). The flag says whether
/// the fallback was used.
pub fn capture_time_ns(sec: i64, usec: i64, buf_flags: u32, now_ns: u64) -> (u64, bool) {
    let monotonic = buf_flags & V4L2_BUF_FLAG_TIMESTAMP_MASK == V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC;
    if !monotonic || sec < 0 || usec < 0 || (sec == 0 && usec == 0) {
        return (now_ns, true);
    }
    let t = sec as u64 * 1_000_000_000 + usec as u64 * 1_000;
    if t > now_ns + 1_000_000 || now_ns.saturating_sub(t) > 10_000_000_000 {
        return (now_ns, true);
    }
    (t, false)
}

/// Extends the driver's 32-bit sequence to 64 bits and finds gaps.
#[derive(Debug, Default, Clone, Copy)]
pub struct SeqTracker {
    last: Option<u32>,
    seq64: u64,
}

/// What one sequence number says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeqStep {
    pub seq: u64,
    /// Frames the driver produced that we never saw (0 = contiguous).
    pub missed: u64,
    /// The driver's number did not advance (or went back): not trusted, we
    /// counted on by one.
    pub anomaly: bool,
}

impl SeqTracker {
    pub fn step(&mut self, driver_seq: u32) -> SeqStep {
        let Some(last) = self.last else {
            self.last = Some(driver_seq);
            self.seq64 = driver_seq as u64;
            return SeqStep { seq: self.seq64, missed: 0, anomaly: false };
        };
        self.last = Some(driver_seq);
        let delta = driver_seq.wrapping_sub(last);
        if delta == 0 || delta > u32::MAX / 2 {
            self.seq64 += 1;
            return SeqStep { seq: self.seq64, missed: 0, anomaly: true };
        }
        self.seq64 += delta as u64;
        SeqStep { seq: self.seq64, missed: delta as u64 - 1, anomaly: false }
    }
}

// ---------------------------------------------------------------------------
// Errors at open time
// ---------------------------------------------------------------------------

/// Why a camera could not be opened or configured. Every message names the
/// device and says what to check.
#[derive(Debug, thiserror::Error)]
pub enum V4l2Error {
    #[error("`{path}`: no such device — is the camera plugged in? Check `ls /dev/video*` and `v4l2-ctl --list-devices`, and the `device` in rt-config")]
    NoDevice { path: String },
    #[error("`{path}`: permission denied — add the service user to the `video` group (`ls -l {path}`), or check the udev rule in deploy/")]
    PermissionDenied { path: String },
    #[error("`{path}`: device busy — another program holds the camera (`fuser -v {path}`); stop it, or is a second tiltcam running?")]
    Busy { path: String },
    #[error("`{path}`: {what} failed: {source} — check `dmesg | tail` and `v4l2-ctl -d {path} --all`")]
    Io { path: String, what: &'static str, source: io::Error },
    #[error("`{path}` ({card}, driver {driver}) is not a video capture device with streaming I/O (capabilities {caps}) — UVC cameras also expose a metadata node: try the other /dev/videoN from `v4l2-ctl --list-devices`")]
    NotCapture { path: String, card: String, driver: String, caps: String },
    #[error("`{path}` offers only MJPEG/JPEG (formats: {offered}); MJPEG-only cameras are not supported yet — use a camera that offers GREY or YUYV")]
    MjpegOnly { path: String, offered: String },
    #[error("`{path}` offers no usable pixel format (formats: {offered}); tiltcam needs GREY or YUYV")]
    NoUsableFormat { path: String, offered: String },
    #[error("`{path}`: asked for {want_w}x{want_h} {fourcc}, the driver chose {got_w}x{got_h} {got_fourcc} — sizes it offers for {fourcc}: {offered}; set `width`/`height` in rt-config to one of them")]
    SizeRefused {
        path: String,
        fourcc: String,
        want_w: u32,
        want_h: u32,
        got_w: u32,
        got_h: u32,
        got_fourcc: String,
        offered: String,
    },
    #[error("`{path}` is not a V4L2 device ({what} answered ENOTTY) — check the `device` in rt-config; `v4l2-ctl --list-devices` lists the cameras")]
    NotV4l2 { path: String, what: &'static str },
    #[error("`{path}`: {inner}")]
    BadRequest {
        path: String,
        #[source]
        inner: BadRequest,
    },
    #[error("`{path}`: the v4l crate could not represent what the driver reported ({message}) — `v4l2-ctl -d {path} --all` shows it")]
    Unrepresentable { path: String, message: String },
}

#[derive(Debug, thiserror::Error)]
pub enum BadRequest {
    #[error("fps must be > 0")]
    ZeroFps,
    #[error("width and height must be > 0")]
    ZeroSize,
    #[error("buffers must be 2..=32")]
    Buffers,
}

impl From<V4l2Error> for SourceError {
    fn from(e: V4l2Error) -> Self {
        match e {
            V4l2Error::NoDevice { .. } => SourceError::Disconnected(e.to_string()),
            e => SourceError::Other(e.to_string()),
        }
    }
}

fn open_error(path: &str, e: io::Error) -> V4l2Error {
    match e.raw_os_error() {
        Some(libc::ENOENT) | Some(libc::ENODEV) | Some(libc::ENXIO) => V4l2Error::NoDevice { path: path.into() },
        Some(libc::EACCES) | Some(libc::EPERM) => V4l2Error::PermissionDenied { path: path.into() },
        Some(libc::EBUSY) => V4l2Error::Busy { path: path.into() },
        _ => V4l2Error::Io { path: path.into(), what: "open", source: e },
    }
}

fn io_err(path: &str, what: &'static str, e: io::Error) -> V4l2Error {
    match e.raw_os_error() {
        Some(libc::EBUSY) => V4l2Error::Busy { path: path.into() },
        Some(libc::ENODEV) => V4l2Error::NoDevice { path: path.into() },
        Some(libc::ENOTTY) => V4l2Error::NotV4l2 { path: path.into(), what },
        _ => V4l2Error::Io { path: path.into(), what, source: e },
    }
}

// ---------------------------------------------------------------------------
// The source
// ---------------------------------------------------------------------------

/// What to ask the camera for.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct V4l2Config {
    /// Device node, e.g. "/dev/video0" or a udev symlink.
    pub device: PathBuf,
    pub width: u32,
    pub height: u32,
    /// Frames per second requested (VIDIOC_S_PARM).
    pub fps: u32,
    /// mmap buffers (2..=32; 4 is a good default: enough slack, little latency).
    #[serde(default = "default_buffers")]
    pub buffers: u32,
    /// How long `next_frame` waits for a frame before `SourceError::Timeout`.
    #[serde(default = "default_timeout_ms")]
    pub timeout_ms: u64,
}

fn default_buffers() -> u32 {
    4
}
fn default_timeout_ms() -> u64 {
    1000
}

impl V4l2Config {
    pub fn new(device: impl Into<PathBuf>, width: u32, height: u32, fps: u32) -> Self {
        V4l2Config {
            device: device.into(),
            width,
            height,
            fps,
            buffers: default_buffers(),
            timeout_ms: default_timeout_ms(),
        }
    }
}

/// Pixel formats this source can convert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum PixelFormat {
    Grey,
    Yuyv,
}

impl PixelFormat {
    pub fn fourcc(self) -> FourCC {
        match self {
            PixelFormat::Grey => FourCC::new(b"GREY"),
            PixelFormat::Yuyv => FourCC::new(b"YUYV"),
        }
    }
    fn bytes_per_pixel(self) -> u32 {
        match self {
            PixelFormat::Grey => 1,
            PixelFormat::Yuyv => 2,
        }
    }
}

/// Choose among the formats a camera offers: GREY, then YUYV; MJPEG-only and
/// anything else are refused.
pub fn choose_format(offered: &[[u8; 4]]) -> Result<PixelFormat, FormatRefusal> {
    if offered.contains(b"GREY") {
        return Ok(PixelFormat::Grey);
    }
    if offered.contains(b"YUYV") {
        return Ok(PixelFormat::Yuyv);
    }
    if !offered.is_empty() && offered.iter().all(|f| f == b"MJPG" || f == b"JPEG") {
        return Err(FormatRefusal::MjpegOnly);
    }
    Err(FormatRefusal::NoneUsable)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FormatRefusal {
    MjpegOnly,
    NoneUsable,
}

/// Frame counters, shared with whoever wants them (the supervisor) through
/// [`V4l2Source::counters`]; relaxed atomics, free to update per frame.
#[derive(Debug, Default)]
pub struct V4l2Counters {
    /// Frames handed out.
    pub frames: AtomicU64,
    /// Times the driver sequence jumped.
    pub sequence_gaps: AtomicU64,
    /// Frames lost in those jumps (driver dropped them, or we were late).
    pub frames_missed: AtomicU64,
    /// Buffers refused: truncated, flagged erroneous, empty.
    pub corrupt: AtomicU64,
    pub timeouts: AtomicU64,
    /// Frames stamped with `monotonic_ns()` because the driver's stamp was unusable.
    pub timestamp_fallbacks: AtomicU64,
    /// Driver sequence numbers that did not advance.
    pub sequence_anomalies: AtomicU64,
    /// Stream re-creations after errors.
    pub restarts: AtomicU64,
}

/// A plain copy of [`V4l2Counters`].
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct V4l2Stats {
    pub frames: u64,
    pub sequence_gaps: u64,
    pub frames_missed: u64,
    pub corrupt: u64,
    pub timeouts: u64,
    pub timestamp_fallbacks: u64,
    pub sequence_anomalies: u64,
    pub restarts: u64,
}

impl V4l2Counters {
    pub fn snapshot(&self) -> V4l2Stats {
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        V4l2Stats {
            frames: l(&self.frames),
            sequence_gaps: l(&self.sequence_gaps),
            frames_missed: l(&self.frames_missed),
            corrupt: l(&self.corrupt),
            timeouts: l(&self.timeouts),
            timestamp_fallbacks: l(&self.timestamp_fallbacks),
            sequence_anomalies: l(&self.sequence_anomalies),
            restarts: l(&self.restarts),
        }
    }
}

fn bump(a: &AtomicU64, n: u64) {
    a.fetch_add(n, Ordering::Relaxed);
}

/// What the stream needs before the next dequeue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StreamState {
    Ok,
    /// A dequeue timed out: one buffer is still queued; dequeue it first.
    OutstandingBuffer,
    /// An error left the queue in an unknown state: re-create the stream.
    Restart,
}

pub struct V4l2Source {
    path: String,
    // Field order matters: the stream must be dropped before the device.
    stream: Option<MmapStream<'static>>,
    dev: Device,
    format: PixelFormat,
    width: u32,
    height: u32,
    stride: usize,
    period_ns: u64,
    buffers: u32,
    timeout: Duration,
    state: StreamState,
    seq: SeqTracker,
    counters: Arc<V4l2Counters>,
    card: String,
}

impl V4l2Source {
    /// Open the camera, negotiate format, size and frame rate, and set up mmap
    /// streaming (started on the first `next_frame`).
    pub fn open(cfg: &V4l2Config) -> Result<Self, V4l2Error> {
        let path = cfg.device.display().to_string();
        if cfg.fps == 0 {
            return Err(V4l2Error::BadRequest { path, inner: BadRequest::ZeroFps });
        }
        if cfg.width == 0 || cfg.height == 0 {
            return Err(V4l2Error::BadRequest { path, inner: BadRequest::ZeroSize });
        }
        if !(2..=32).contains(&cfg.buffers) {
            return Err(V4l2Error::BadRequest { path, inner: BadRequest::Buffers });
        }
        let p2 = path.clone();
        let cfg2 = cfg.clone();
        match std::panic::catch_unwind(move || Self::open_inner(&p2, &cfg2)) {
            Ok(r) => r,
            Err(payload) => {
                let message = payload
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "panic".into());
                Err(V4l2Error::Unrepresentable { path, message })
            }
        }
    }

    fn open_inner(path: &str, cfg: &V4l2Config) -> Result<Self, V4l2Error> {
        let dev = Device::with_path(&cfg.device).map_err(|e| open_error(path, e))?;

        let caps = dev.query_caps().map_err(|e| io_err(path, "VIDIOC_QUERYCAP", e))?;
        let need = v4l::capability::Flags::VIDEO_CAPTURE | v4l::capability::Flags::STREAMING;
        if !caps.capabilities.contains(need) {
            return Err(V4l2Error::NotCapture {
                path: path.into(),
                card: caps.card.clone(),
                driver: caps.driver.clone(),
                caps: caps.capabilities.to_string(),
            });
        }

        let descs = dev.enum_formats().map_err(|e| io_err(path, "VIDIOC_ENUM_FMT", e))?;
        let offered: Vec<[u8; 4]> = descs.iter().map(|d| d.fourcc.repr).collect();
        let offered_text = || {
            if descs.is_empty() {
                "none".to_string()
            } else {
                descs.iter().map(|d| d.fourcc.to_string()).collect::<Vec<_>>().join(", ")
            }
        };
        let format = match choose_format(&offered) {
            Ok(f) => f,
            Err(FormatRefusal::MjpegOnly) => {
                return Err(V4l2Error::MjpegOnly { path: path.into(), offered: offered_text() })
            }
            Err(FormatRefusal::NoneUsable) => {
                return Err(V4l2Error::NoUsableFormat { path: path.into(), offered: offered_text() })
            }
        };

        let want = v4l::Format::new(cfg.width, cfg.height, format.fourcc());
        let got = dev.set_format(&want).map_err(|e| io_err(path, "VIDIOC_S_FMT", e))?;
        if got.width != cfg.width || got.height != cfg.height || got.fourcc != format.fourcc() {
            let offered = dev
                .enum_framesizes(format.fourcc())
                .map(|v| v.iter().map(|s| s.size.to_string()).collect::<Vec<_>>().join(", "))
                .unwrap_or_else(|_| "?".into());
            return Err(V4l2Error::SizeRefused {
                path: path.into(),
                fourcc: format.fourcc().to_string(),
                want_w: cfg.width,
                want_h: cfg.height,
                got_w: got.width,
                got_h: got.height,
                got_fourcc: got.fourcc.to_string(),
                offered,
            });
        }
        let row = cfg.width * format.bytes_per_pixel();
        let stride = if got.stride >= row { got.stride } else { row } as usize;

        // Frame rate: not every driver implements S_PARM; then the nominal rate stands.
        let nominal_ns = 1_000_000_000 / cfg.fps as u64;
        let period_ns = match dev.set_params(&v4l::video::capture::Parameters::with_fps(cfg.fps)) {
            Ok(p) if p.interval.numerator > 0 && p.interval.denominator > 0 => {
                let ns = p.interval.numerator as u64 * 1_000_000_000 / p.interval.denominator as u64;
                if ns.abs_diff(nominal_ns) * 100 > nominal_ns {
                    tracing::warn!(
                        device = path,
                        "asked for {} fps, the camera runs {}/{} s per frame ({:.2} fps); budgets assume the actual rate",
                        cfg.fps,
                        p.interval.numerator,
                        p.interval.denominator,
                        1e9 / ns as f64
                    );
                }
                ns
            }
            Ok(_) => nominal_ns,
            Err(e) => {
                tracing::warn!(
                    device = path,
                    "cannot set the frame rate (VIDIOC_S_PARM: {e}); assuming {} fps",
                    cfg.fps
                );
                nominal_ns
            }
        };

        let stream = Self::make_stream(path, &dev, cfg.buffers, Duration::from_millis(cfg.timeout_ms))?;
        tracing::info!(
            device = path,
            card = %caps.card,
            "camera: {}x{} {} stride {} at {:.2} fps, {} mmap buffers",
            cfg.width,
            cfg.height,
            format.fourcc(),
            stride,
            1e9 / period_ns as f64,
            cfg.buffers
        );
        Ok(V4l2Source {
            path: path.into(),
            stream: Some(stream),
            dev,
            format,
            width: cfg.width,
            height: cfg.height,
            stride,
            period_ns,
            buffers: cfg.buffers,
            timeout: Duration::from_millis(cfg.timeout_ms),
            state: StreamState::Ok,
            seq: SeqTracker::default(),
            counters: Arc::new(V4l2Counters::default()),
            card: caps.card,
        })
    }

    fn make_stream(
        path: &str,
        dev: &Device,
        buffers: u32,
        timeout: Duration,
    ) -> Result<MmapStream<'static>, V4l2Error> {
        let mut s = MmapStream::with_buffers(dev, BufType::VideoCapture, buffers)
            .map_err(|e| io_err(path, "VIDIOC_REQBUFS/mmap", e))?;
        s.set_timeout(timeout);
        Ok(s)
    }

    pub fn pixel_format(&self) -> PixelFormat {
        self.format
    }

    /// Bytes per line the driver uses.
    pub fn stride(&self) -> usize {
        self.stride
    }

    pub fn counters(&self) -> Arc<V4l2Counters> {
        self.counters.clone()
    }

    pub fn stats(&self) -> V4l2Stats {
        self.counters.snapshot()
    }

    fn stream_error(&mut self, what: &str, e: io::Error) -> SourceError {
        if e.kind() == io::ErrorKind::TimedOut {
            bump(&self.counters.timeouts, 1);
            if self.state == StreamState::Ok {
                self.state = StreamState::OutstandingBuffer;
            }
            return SourceError::Timeout(self.timeout.as_millis() as u64);
        }
        if e.raw_os_error() == Some(libc::ENODEV) {
            self.state = StreamState::Restart;
            return SourceError::Disconnected(format!(
                "`{}`: camera gone (ENODEV) — cable, hub or power? `dmesg | tail`",
                self.path
            ));
        }
        self.state = StreamState::Restart;
        SourceError::Other(format!("`{}`: {what}: {e}", self.path))
    }
}

impl FrameSource for V4l2Source {
    fn width(&self) -> u32 {
        self.width
    }
    fn height(&self) -> u32 {
        self.height
    }
    fn period_ns(&self) -> u64 {
        self.period_ns
    }

    fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, SourceError> {
        let (w, h) = (self.width as usize, self.height as usize);
        if out.len() < w * h {
            return Err(SourceError::Other(format!(
                "output buffer holds {} bytes, a {w}x{h} frame needs {}",
                out.len(),
                w * h
            )));
        }

        // Recover the queue after an earlier failure (fault path, may allocate).
        match self.state {
            StreamState::Ok => {}
            StreamState::OutstandingBuffer => {
                let stream = self.stream.as_mut().expect("stream present outside Restart");
                match CaptureStream::dequeue(stream) {
                    Ok(_) => self.state = StreamState::Ok,
                    Err(e) => return Err(self.stream_error("VIDIOC_DQBUF", e)),
                }
            }
            StreamState::Restart => {
                self.stream = None; // STREAMOFF, munmap, REQBUFS 0
                let s = Self::make_stream(&self.path, &self.dev, self.buffers, self.timeout)
                    .map_err(|e| SourceError::Disconnected(e.to_string()))?;
                self.stream = Some(s);
                self.state = StreamState::Ok;
                bump(&self.counters.restarts, 1);
            }
        }

        let stream = self.stream.as_mut().expect("stream present");
        let (buf, meta) = match CaptureStream::next(stream) {
            Ok(x) => x,
            Err(e) => return Err(self.stream_error("VIDIOC_QBUF/DQBUF", e)),
        };
        let now = monotonic_ns();
        let flags: u32 = meta.flags.into();
        let step = self.seq.step(meta.sequence);
        if step.missed > 0 {
            bump(&self.counters.sequence_gaps, 1);
            bump(&self.counters.frames_missed, step.missed);
        }
        if step.anomaly {
            bump(&self.counters.sequence_anomalies, 1);
        }
        #[allow(clippy::unnecessary_cast)] // time_t is i32 on 32-bit targets
        let (t_capture_ns, fallback) =
            capture_time_ns(meta.timestamp.sec as i64, meta.timestamp.usec as i64, flags, now);
        if fallback {
            bump(&self.counters.timestamp_fallbacks, 1);
        }

        if flags & V4L2_BUF_FLAG_ERROR != 0 {
            bump(&self.counters.corrupt, 1);
            return Err(SourceError::Corrupt(format!(
                "driver flagged frame {} as erroneous (V4L2_BUF_FLAG_ERROR)",
                step.seq
            )));
        }
        let used = (meta.bytesused as usize).min(buf.len());
        if used == 0 {
            bump(&self.counters.corrupt, 1);
            return Err(SourceError::Corrupt(format!("frame {}: empty buffer (bytesused = 0)", step.seq)));
        }
        let data = &buf[..used];
        let r = match self.format {
            PixelFormat::Grey => grey_to_gray(data, self.stride, w, h, out),
            PixelFormat::Yuyv => yuyv_to_gray(data, self.stride, w, h, out),
        };
        if let Err(e) = r {
            bump(&self.counters.corrupt, 1);
            return Err(SourceError::Corrupt(format!("frame {}: {e}", step.seq)));
        }
        bump(&self.counters.frames, 1);
        Ok(FrameMeta { source_seq: step.seq, t_capture_ns, ..Default::default() })
    }

    fn describe(&self) -> String {
        format!(
            "v4l2 {} ({}, {}x{} {}, {:.1} fps)",
            self.path,
            self.card,
            self.width,
            self.height,
            self.format.fourcc(),
            1e9 / self.period_ns as f64
        )
    }
}

// ---------------------------------------------------------------------------
// Device listing (for check-system)
// ---------------------------------------------------------------------------

#[derive(Debug, Clone, Serialize)]
pub struct DeviceInfo {
    pub path: PathBuf,
    pub card: String,
    pub driver: String,
    pub bus: String,
    /// Video capture with streaming I/O (what tiltcam needs).
    pub capture: bool,
    pub formats: Vec<FormatInfo>,
    /// Why the node could not be inspected (permission, busy, …).
    pub error: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct FormatInfo {
    pub fourcc: String,
    pub description: String,
    pub compressed: bool,
    pub emulated: bool,
    /// tiltcam can use it (GREY or YUYV).
    pub usable: bool,
    pub sizes: Vec<FrameSizeInfo>,
}

#[derive(Debug, Clone, Serialize)]
pub enum FrameSizeInfo {
    Discrete { width: u32, height: u32, fps: Vec<f64> },
    Stepwise { min_width: u32, max_width: u32, step_width: u32, min_height: u32, max_height: u32, step_height: u32 },
}

impl std::fmt::Display for FrameSizeInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameSizeInfo::Discrete { width, height, fps } => {
                write!(f, "{width}x{height}")?;
                if !fps.is_empty() {
                    let v: Vec<String> = fps.iter().map(|x| format!("{x:.0}")).collect();
                    write!(f, " @ {} fps", v.join("/"))?;
                }
                Ok(())
            }
            FrameSizeInfo::Stepwise { min_width, max_width, step_width, min_height, max_height, step_height } => {
                write!(f, "{min_width}x{min_height}..{max_width}x{max_height} step {step_width}/{step_height}")
            }
        }
    }
}

/// Every /dev/video* node with its formats, sizes and frame rates. Empty
/// when there is no camera (or no V4L2 at all).
pub fn list_devices() -> Vec<DeviceInfo> {
    let mut nodes: Vec<PathBuf> = match std::fs::read_dir("/dev") {
        Ok(rd) => rd
            .flatten()
            .filter(|e| e.file_name().to_str().is_some_and(|n| n.starts_with("video")))
            .map(|e| e.path())
            .collect(),
        Err(_) => return Vec::new(),
    };
    nodes.sort();
    nodes
        .into_iter()
        .map(|p| {
            std::panic::catch_unwind(|| inspect(&p)).unwrap_or_else(|_| DeviceInfo {
                path: p.clone(),
                card: String::new(),
                driver: String::new(),
                bus: String::new(),
                capture: false,
                formats: Vec::new(),
                error: Some("the v4l crate could not represent what the driver reported".into()),
            })
        })
        .collect()
}

fn inspect(path: &Path) -> DeviceInfo {
    let p = path.display().to_string();
    let mut info = DeviceInfo {
        path: path.to_path_buf(),
        card: String::new(),
        driver: String::new(),
        bus: String::new(),
        capture: false,
        formats: Vec::new(),
        error: None,
    };
    let dev = match Device::with_path(path) {
        Ok(d) => d,
        Err(e) => {
            info.error = Some(open_error(&p, e).to_string());
            return info;
        }
    };
    match dev.query_caps() {
        Ok(c) => {
            info.capture =
                c.capabilities.contains(v4l::capability::Flags::VIDEO_CAPTURE | v4l::capability::Flags::STREAMING);
            info.card = c.card;
            info.driver = c.driver;
            info.bus = c.bus;
        }
        Err(e) => {
            info.error = Some(io_err(&p, "VIDIOC_QUERYCAP", e).to_string());
            return info;
        }
    }
    if !info.capture {
        return info;
    }
    for d in dev.enum_formats().unwrap_or_default() {
        let mut sizes = Vec::new();
        for s in dev.enum_framesizes(d.fourcc).unwrap_or_default() {
            match s.size {
                v4l::framesize::FrameSizeEnum::Discrete(ds) => {
                    let fps = dev
                        .enum_frameintervals(d.fourcc, ds.width, ds.height)
                        .unwrap_or_default()
                        .into_iter()
                        .filter_map(|fi| match fi.interval {
                            v4l::frameinterval::FrameIntervalEnum::Discrete(fr) if fr.numerator > 0 => {
                                Some(fr.denominator as f64 / fr.numerator as f64)
                            }
                            _ => None,
                        })
                        .collect();
                    sizes.push(FrameSizeInfo::Discrete { width: ds.width, height: ds.height, fps });
                }
                v4l::framesize::FrameSizeEnum::Stepwise(sw) => sizes.push(FrameSizeInfo::Stepwise {
                    min_width: sw.min_width,
                    max_width: sw.max_width,
                    step_width: sw.step_width,
                    min_height: sw.min_height,
                    max_height: sw.max_height,
                    step_height: sw.step_height,
                }),
            }
        }
        let r = d.fourcc.repr;
        info.formats.push(FormatInfo {
            fourcc: d.fourcc.to_string(),
            description: d.description.clone(),
            compressed: d.flags.contains(v4l::format::description::Flags::COMPRESSED),
            emulated: d.flags.contains(v4l::format::description::Flags::EMULATED),
            usable: &r == b"GREY" || &r == b"YUYV",
            sizes,
        });
    }
    info
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A strided test image: pixel (x, y) = (x + 7y) mod 256, padding bytes 0xEE.
    fn grey_image(w: usize, h: usize, stride: usize) -> Vec<u8> {
        let mut v = vec![0xEE; stride * h];
        for y in 0..h {
            for x in 0..w {
                v[y * stride + x] = ((x + 7 * y) % 256) as u8;
            }
        }
        v
    }

    fn expected(w: usize, h: usize) -> Vec<u8> {
        (0..h).flat_map(|y| (0..w).map(move |x| ((x + 7 * y) % 256) as u8)).collect()
    }

    /// YUYV with Y as above, U = 0x80 | x, V = 0x40, padding 0xEE.
    fn yuyv_image(w: usize, h: usize, stride: usize) -> Vec<u8> {
        let mut v = vec![0xEE; stride * h];
        for y in 0..h {
            for x in 0..w {
                v[y * stride + 2 * x] = ((x + 7 * y) % 256) as u8;
                v[y * stride + 2 * x + 1] = if x % 2 == 0 { 0x80 } else { 0x40 };
            }
        }
        v
    }

    #[test]
    fn grey_tight_and_strided() {
        for (w, h, stride) in [(8, 4, 8), (7, 5, 16), (1, 1, 1), (13, 3, 64), (640, 2, 704)] {
            let src = grey_image(w, h, stride);
            let mut out = vec![0u8; w * h];
            grey_to_gray(&src, stride, w, h, &mut out).unwrap();
            assert_eq!(out, expected(w, h), "{w}x{h} stride {stride}");
        }
    }

    #[test]
    fn grey_last_row_without_padding_is_accepted() {
        let (w, h, stride) = (5, 3, 8);
        let src = grey_image(w, h, stride);
        let short = &src[..stride * (h - 1) + w];
        let mut out = vec![0u8; w * h];
        grey_to_gray(short, stride, w, h, &mut out).unwrap();
        assert_eq!(out, expected(w, h));
    }

    #[test]
    fn grey_truncated_is_an_error() {
        let (w, h, stride) = (6, 4, 8);
        let src = grey_image(w, h, stride);
        let mut out = vec![0u8; w * h];
        let e = grey_to_gray(&src[..stride * (h - 1) + w - 1], stride, w, h, &mut out).unwrap_err();
        assert_eq!(e, ConvertError::Truncated { needed: 30, got: 29, width: 6, height: 4, stride: 8 });
        assert!(e.to_string().contains("truncated"));
    }

    #[test]
    fn yuyv_takes_the_y_plane() {
        for (w, h, stride) in [(8, 4, 16), (7, 5, 14), (7, 5, 20), (1, 1, 2), (640, 2, 1280), (3, 3, 64)] {
            let src = yuyv_image(w, h, stride);
            let mut out = vec![0u8; w * h];
            yuyv_to_gray(&src, stride, w, h, &mut out).unwrap();
            assert_eq!(out, expected(w, h), "{w}x{h} stride {stride}");
        }
    }

    #[test]
    fn yuyv_truncated_and_bad_stride() {
        let (w, h, stride) = (4, 3, 8);
        let src = yuyv_image(w, h, stride);
        let mut out = vec![0u8; w * h];
        assert!(matches!(
            yuyv_to_gray(&src[..src.len() - 1], stride, w, h, &mut out),
            Err(ConvertError::Truncated { needed: 24, got: 23, .. })
        ));
        assert_eq!(yuyv_to_gray(&src, 6, w, h, &mut out), Err(ConvertError::BadStride { stride: 6, row: 8 }));
        let mut small = vec![0u8; w * h - 1];
        assert!(matches!(yuyv_to_gray(&src, stride, w, h, &mut small), Err(ConvertError::OutputTooSmall { .. })));
    }

    #[test]
    fn conversion_writes_only_the_frame() {
        let (w, h) = (3, 2);
        let src = grey_image(w, h, 4);
        let mut out = vec![0x55u8; w * h + 4];
        grey_to_gray(&src, 4, w, h, &mut out).unwrap();
        assert_eq!(&out[..w * h], &expected(w, h)[..]);
        assert_eq!(&out[w * h..], &[0x55; 4]);
        grey_to_gray(&[], 0, 0, 0, &mut []).unwrap();
    }

    #[test]
    fn timestamps() {
        let now = 100_000_000_000u64; // 100 s
        let mono = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC;
        assert_eq!(capture_time_ns(99, 500_000, mono, now), (99_500_000_000, false));
        assert_eq!(capture_time_ns(0, 0, mono, now), (now, true), "zero = no stamp");
        assert_eq!(capture_time_ns(99, 0, 0x4000, now), (now, true), "COPY timestamps are not on our clock");
        assert_eq!(capture_time_ns(99, 0, 0, now), (now, true), "UNKNOWN timestamp type");
        assert_eq!(capture_time_ns(200, 0, mono, now), (now, true), "in the future");
        assert_eq!(capture_time_ns(50, 0, mono, now), (now, true), "too old to be a live frame");
        // Other flag bits do not matter.
        assert_eq!(capture_time_ns(99, 1, mono | 0x1 | 0x10000, now), (99_000_001_000, false));
    }

    #[test]
    fn sequence_gaps_wraps_and_anomalies() {
        let mut t = SeqTracker::default();
        assert_eq!(t.step(10), SeqStep { seq: 10, missed: 0, anomaly: false });
        assert_eq!(t.step(11), SeqStep { seq: 11, missed: 0, anomaly: false });
        assert_eq!(t.step(14), SeqStep { seq: 14, missed: 2, anomaly: false });
        assert_eq!(t.step(14), SeqStep { seq: 15, missed: 0, anomaly: true });
        assert_eq!(t.step(3), SeqStep { seq: 16, missed: 0, anomaly: true }, "went back");
        assert_eq!(t.step(4), SeqStep { seq: 17, missed: 0, anomaly: false });

        let mut t = SeqTracker::default();
        t.step(u32::MAX - 1);
        assert_eq!(t.step(u32::MAX).seq, u32::MAX as u64);
        assert_eq!(t.step(1), SeqStep { seq: u32::MAX as u64 + 2, missed: 1, anomaly: false }, "wrap past 2^32");
    }

    #[test]
    fn format_preference() {
        assert_eq!(choose_format(&[*b"YUYV", *b"MJPG", *b"GREY"]), Ok(PixelFormat::Grey));
        assert_eq!(choose_format(&[*b"MJPG", *b"YUYV"]), Ok(PixelFormat::Yuyv));
        assert_eq!(choose_format(&[*b"MJPG"]), Err(FormatRefusal::MjpegOnly));
        assert_eq!(choose_format(&[*b"MJPG", *b"JPEG"]), Err(FormatRefusal::MjpegOnly));
        assert_eq!(choose_format(&[*b"RGB3"]), Err(FormatRefusal::NoneUsable));
        assert_eq!(choose_format(&[]), Err(FormatRefusal::NoneUsable));
    }

    #[test]
    fn missing_device_names_path_and_what_to_check() {
        let cfg = V4l2Config::new("/dev/video-tiltcam-missing-0", 640, 480, 30);
        let e = V4l2Source::open(&cfg).err().expect("no such device here");
        assert!(matches!(e, V4l2Error::NoDevice { .. }), "{e:?}");
        let msg = e.to_string();
        assert!(msg.contains("`/dev/video-tiltcam-missing-0`: no such device"), "{msg}");
        assert!(
            msg.contains("plugged in") && msg.contains("ls /dev/video*") && msg.contains("v4l2-ctl --list-devices"),
            "{msg}"
        );
        let se: SourceError = e.into();
        assert!(se.to_string().contains("/dev/video-tiltcam-missing-0"), "{se}");
    }

    #[test]
    fn non_video_node_is_refused_with_a_message() {
        // /dev/null opens but answers no V4L2 ioctl.
        let e = V4l2Source::open(&V4l2Config::new("/dev/null", 640, 480, 30)).err().unwrap();
        let msg = e.to_string();
        assert!(matches!(e, V4l2Error::NotV4l2 { .. }), "{e:?}");
        assert!(msg.contains("`/dev/null` is not a V4L2 device") && msg.contains("VIDIOC_QUERYCAP"), "{msg}");
    }

    #[test]
    fn bad_requests_are_refused_before_opening() {
        let mut c = V4l2Config::new("/dev/video0", 640, 480, 0);
        assert!(V4l2Source::open(&c).err().unwrap().to_string().contains("fps must be > 0"));
        c.fps = 30;
        c.buffers = 1;
        assert!(V4l2Source::open(&c).err().unwrap().to_string().contains("buffers"));
    }

    #[test]
    fn list_devices_is_empty_without_cameras() {
        let has_nodes = std::fs::read_dir("/dev")
            .map(|rd| rd.flatten().any(|e| e.file_name().to_string_lossy().starts_with("video")))
            .unwrap_or(false);
        let list = list_devices();
        if !has_nodes {
            assert!(list.is_empty());
        }
        assert_eq!(
            FrameSizeInfo::Discrete { width: 640, height: 480, fps: vec![30.0, 60.0] }.to_string(),
            "640x480 @ 30/60 fps"
        );
    }

    #[test]
    fn config_defaults() {
        let c: V4l2Config =
            serde_json::from_str(r#"{"device": "/dev/video0", "width": 1280, "height": 720, "fps": 60}"#).unwrap();
        assert_eq!(c, V4l2Config::new("/dev/video0", 1280, 720, 60));
        assert_eq!((c.buffers, c.timeout_ms), (4, 1000));
    }
}
