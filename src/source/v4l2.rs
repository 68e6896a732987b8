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
//!
//! This file is the source itself; beside it in `v4l2/`: the pixel
//! conversions, the buffer timestamps and sequence numbers, the format
//! choice, the open-time errors and the device listing.

mod convert;
mod devices;
mod error;
mod format;
mod stamps;

pub use convert::{grey_to_gray, yuyv_to_gray, ConvertError};
pub use devices::{list_devices, DeviceInfo, FormatInfo, FrameSizeInfo};
pub use error::{BadRequest, V4l2Error};
pub use format::{choose_format, FormatRefusal, PixelFormat};
pub use stamps::{capture_time_ns, SeqStep, SeqTracker};

use error::{io_err, open_error};
use stamps::V4L2_BUF_FLAG_ERROR;

use std::io;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use v4l::buffer::Type as BufType;
use v4l::io::mmap::Stream as MmapStream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::Device;

use crate::rt::clock::monotonic_ns;
use crate::source::{FrameMeta, FrameSource, SourceError};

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

#[cfg(test)]
mod tests {
    use super::*;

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
    fn config_defaults() {
        let c: V4l2Config =
            serde_json::from_str(r#"{"device": "/dev/video0", "width": 1280, "height": 720, "fps": 60}"#).unwrap();
        assert_eq!(c, V4l2Config::new("/dev/video0", 1280, 720, 60));
        assert_eq!((c.buffers, c.timeout_ms), (4, 1000));
    }
}
