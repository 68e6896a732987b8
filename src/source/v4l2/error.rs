//! Why a camera could not be opened or configured, each message naming the
//! device and what to check; and the errno → error mapping of open and the
//! ioctls.

use crate::source::SourceError;
use std::io;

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

pub(super) fn open_error(path: &str, e: io::Error) -> V4l2Error {
    match e.raw_os_error() {
        Some(libc::ENOENT) | Some(libc::ENODEV) | Some(libc::ENXIO) => V4l2Error::NoDevice { path: path.into() },
        Some(libc::EACCES) | Some(libc::EPERM) => V4l2Error::PermissionDenied { path: path.into() },
        Some(libc::EBUSY) => V4l2Error::Busy { path: path.into() },
        _ => V4l2Error::Io { path: path.into(), what: "open", source: e },
    }
}

pub(super) fn io_err(path: &str, what: &'static str, e: io::Error) -> V4l2Error {
    match e.raw_os_error() {
        Some(libc::EBUSY) => V4l2Error::Busy { path: path.into() },
        Some(libc::ENODEV) => V4l2Error::NoDevice { path: path.into() },
        Some(libc::ENOTTY) => V4l2Error::NotV4l2 { path: path.into(), what },
        _ => V4l2Error::Io { path: path.into(), what, source: e },
    }
}
