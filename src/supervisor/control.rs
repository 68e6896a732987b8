//! The appliance's local control socket and `tiltcam ctl`, its client: what a
//! technician at the industrial PC can ask the running appliance, the same
//! way the PLC can through its command word.
//!
//! One request per connection, one line each way (plain text, so `socat`
//! works too):
//!
//! | request | what | reply |
//! |---|---|---|
//! | `re-reference` | the platform as it is now becomes the level (PLC command 1) | `ok reference epoch …` |
//! | `re-reference --reload` | load `[reference] file` again | `ok reference epoch …` |
//! | `force-keyframe` | the next frame is a keyframe (PLC command 3) | `ok …` |
//! | `status` | the reference epoch and the newest measurement | `ok …` |
//! | `ack-alarms` | acknowledge alarms (PLC command 2; OPC UA's AckAlarms) | `ok …` |
//!
//! A failure answers `error <why>`. The socket is served by an ordinary
//! thread ("control"); the supervisor's dispatcher (`dispatch.rs`) carries
//! the requests out, never a stage.

use crossbeam::channel::{bounded, Receiver, RecvTimeoutError, Sender};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Where `tiltcam run` listens unless `[control] socket` or `--control` says otherwise.
pub const DEFAULT_SOCKET: &str = "/run/tiltcam/control.sock";

/// The longest request line read (the longest request is 22 bytes).
pub const MAX_REQUEST_BYTES: usize = 256;

/// The longest a request may take (a re-reference waits for keyframes).
pub const REPLY_TIMEOUT: Duration = Duration::from_secs(15);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlRequest {
    ReReference { reload: bool },
    ForceKeyframe,
    Status,
    AckAlarms,
}

impl ControlRequest {
    pub fn parse(line: &str) -> Result<Self, String> {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["re-reference"] => Ok(ControlRequest::ReReference { reload: false }),
            ["re-reference", "--reload"] => Ok(ControlRequest::ReReference { reload: true }),
            ["force-keyframe"] => Ok(ControlRequest::ForceKeyframe),
            ["status"] => Ok(ControlRequest::Status),
            ["ack-alarms"] => Ok(ControlRequest::AckAlarms),
            _ => Err(format!(
                "unknown request {line:?}: use re-reference [--reload], force-keyframe, ack-alarms or status"
            )),
        }
    }

    pub fn line(&self) -> &'static str {
        match self {
            ControlRequest::ReReference { reload: false } => "re-reference",
            ControlRequest::ReReference { reload: true } => "re-reference --reload",
            ControlRequest::ForceKeyframe => "force-keyframe",
            ControlRequest::Status => "status",
            ControlRequest::AckAlarms => "ack-alarms",
        }
    }
}

/// A request from the socket, and where its answer goes.
pub struct Pending {
    pub request: ControlRequest,
    reply: Sender<Result<String, String>>,
}

impl Pending {
    pub(crate) fn new(request: ControlRequest, reply: Sender<Result<String, String>>) -> Self {
        Pending { request, reply }
    }

    pub fn answer(self, r: Result<String, String>) {
        let _ = self.reply.try_send(r);
    }
}

/// The listening socket and its thread; stopped or dropped, it removes its file.
#[derive(Debug)]
pub struct ControlSocket {
    path: PathBuf,
    requests: Receiver<Pending>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// The control socket could not be set up, or `tiltcam ctl` got no answer:
/// each names the socket's path.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    #[error("{}: another tiltcam is listening there (give this one another --control path)", path.display())]
    InUse { path: PathBuf },
    /// `doing`: what failed on `path` (removing a stale socket, creating its folder, listening).
    #[error("{}: {doing}", path.display())]
    Setup {
        path: PathBuf,
        doing: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("starting the control socket thread")]
    Thread(#[source] std::io::Error),
    /// `error`: why the connection failed (in the message: it says what to do after it).
    #[error("{}: {error}: is the appliance running (tiltcam run / demo), with this control socket?", path.display())]
    NotRunning { path: PathBuf, error: std::io::Error },
    #[error("{}: no answer", path.display())]
    NoAnswer {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The appliance refused the request: its reason.
    #[error("{reason}")]
    Refused { reason: String },
    #[error("{}: unexpected answer {answer:?}", path.display())]
    Unexpected { path: PathBuf, answer: String },
}

impl ControlSocket {
    /// Listen on `path`. A socket file left by an appliance that died is
    /// replaced; one that a running appliance answers on is refused.
    pub fn bind(path: &Path) -> Result<Self, ControlError> {
        let setup = |path: &Path, doing| {
            let path = path.to_path_buf();
            move |source| ControlError::Setup { path, doing, source }
        };
        if path.exists() {
            if UnixStream::connect(path).is_ok() {
                return Err(ControlError::InUse { path: path.to_path_buf() });
            }
            std::fs::remove_file(path).map_err(setup(path, "removing the stale control socket"))?;
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(setup(dir, "creating the control socket's folder"))?;
        }
        let listener = UnixListener::bind(path).map_err(setup(path, "cannot listen for `tiltcam ctl`"))?;
        let (tx, rx) = bounded::<Pending>(4);
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let thread = std::thread::Builder::new()
            .name("control".into())
            .spawn(move || {
                for conn in listener.incoming() {
                    if st.load(Ordering::Acquire) {
                        break;
                    }
                    match conn {
                        Ok(c) => serve_one(c, &tx, &st),
                        Err(e) => tracing::warn!("control socket: {e}"),
                    }
                }
            })
            .map_err(ControlError::Thread)?;
        Ok(ControlSocket { path: path.to_path_buf(), requests: rx, stop, thread: Some(thread) })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The next request, if one is waiting (never blocks).
    pub fn try_next(&self) -> Option<Pending> {
        self.requests.try_recv().ok()
    }

    /// Where the requests arrive (for the dispatcher).
    pub fn requests(&self) -> Receiver<Pending> {
        self.requests.clone()
    }

    /// Stop listening: the thread ends after the request it is serving (a
    /// request still waiting for its answer is answered that the appliance
    /// is stopping), the socket file goes.
    pub fn stop(mut self) {
        self.end_thread();
    }

    fn end_thread(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            // The thread waits in accept(): a connection of our own wakes it.
            // (When the file was removed under us nothing can: it is left to the process's end.)
            if UnixStream::connect(&self.path).is_ok() {
                let _ = t.join();
            }
        }
        let _ = std::fs::remove_file(&self.path);
    }
}

impl Drop for ControlSocket {
    fn drop(&mut self) {
        self.end_thread();
    }
}

/// One connection: read its line, hand it over, write the answer.
fn serve_one(conn: UnixStream, tx: &Sender<Pending>, stop: &AtomicBool) {
    let _ = conn.set_read_timeout(Some(Duration::from_secs(2)));
    let _ = conn.set_write_timeout(Some(Duration::from_secs(2)));
    let Ok(reader) = conn.try_clone() else { return };
    // One line, read no further than the longest request could be: a client
    // sending without end never makes this thread buffer it.
    let mut bytes = Vec::new();
    let read = BufReader::new(reader.take(MAX_REQUEST_BYTES as u64)).read_until(b'\n', &mut bytes);
    let line = match (read, std::str::from_utf8(&bytes)) {
        (Err(e), _) => Err(format!("cannot read the request: {e}")),
        (Ok(_), _) if !bytes.ends_with(b"\n") && bytes.len() >= MAX_REQUEST_BYTES => {
            Err(format!("request longer than {MAX_REQUEST_BYTES} bytes"))
        }
        (Ok(_), Err(_)) => Err("the request is not UTF-8 text".to_string()),
        (Ok(_), Ok(l)) => Ok(l),
    };
    let answer = match line.and_then(|l| ControlRequest::parse(l.trim())) {
        Err(e) => Err(e),
        Ok(request) => {
            let (reply, answer) = bounded(1);
            if tx.try_send(Pending::new(request, reply)).is_err() {
                Err("busy: too many requests waiting".into())
            } else {
                wait_answer(&answer, stop)
            }
        }
    };
    let text = match answer {
        Ok(s) => format!("ok {s}\n"),
        Err(s) => format!("error {s}\n"),
    };
    let mut conn = conn;
    let _ = conn.write_all(text.as_bytes());
}

/// A channel of requests to the dispatcher, for a part of the appliance
/// that asks as an operator would (the OPC UA methods, the fault drill).
pub fn request_channel() -> (Sender<Pending>, Receiver<Pending>) {
    bounded(4)
}

/// Hand `request` to the dispatcher on `requests` and wait for its answer,
/// at most `REPLY_TIMEOUT` (a re-reference answers when the job is done).
pub fn ask(requests: &Sender<Pending>, request: ControlRequest) -> Result<String, String> {
    let (reply, answer) = bounded(1);
    match requests.try_send(Pending::new(request, reply)) {
        Ok(()) => {}
        Err(crossbeam::channel::TrySendError::Full(_)) => return Err("busy: too many requests waiting".into()),
        Err(crossbeam::channel::TrySendError::Disconnected(_)) => return Err("the appliance is stopping".into()),
    }
    match answer.recv_timeout(REPLY_TIMEOUT) {
        Ok(r) => r,
        Err(RecvTimeoutError::Timeout) => Err("no answer from the appliance in time".into()),
        Err(RecvTimeoutError::Disconnected) => Err("the appliance is stopping".into()),
    }
}

/// The answer to a request handed over, within `REPLY_TIMEOUT`; looks at
/// `stop` in between, so that stopping the socket never waits that long.
fn wait_answer(answer: &Receiver<Result<String, String>>, stop: &AtomicBool) -> Result<String, String> {
    let until = Instant::now() + REPLY_TIMEOUT;
    loop {
        match answer.recv_timeout(Duration::from_millis(50)) {
            Ok(r) => return r,
            Err(RecvTimeoutError::Disconnected) => return Err("no answer from the appliance in time".into()),
            Err(RecvTimeoutError::Timeout) if stop.load(Ordering::Acquire) => {
                return Err("the appliance is stopping".into())
            }
            Err(RecvTimeoutError::Timeout) if Instant::now() >= until => {
                return Err("no answer from the appliance in time".into())
            }
            Err(RecvTimeoutError::Timeout) => {}
        }
    }
}

/// `tiltcam ctl`: send one request, return the appliance's answer (Err on `error …`).
pub fn send(path: &Path, request: ControlRequest) -> Result<String, ControlError> {
    let no_answer = |source| ControlError::NoAnswer { path: path.to_path_buf(), source };
    let mut conn =
        UnixStream::connect(path).map_err(|error| ControlError::NotRunning { path: path.to_path_buf(), error })?;
    conn.set_read_timeout(Some(REPLY_TIMEOUT + Duration::from_secs(2))).map_err(no_answer)?;
    conn.write_all(format!("{}\n", request.line()).as_bytes()).map_err(no_answer)?;
    let mut line = String::new();
    BufReader::new(conn).read_line(&mut line).map_err(no_answer)?;
    let line = line.trim_end();
    match line.split_once(' ') {
        Some(("ok", rest)) => Ok(rest.to_string()),
        Some(("error", rest)) => Err(ControlError::Refused { reason: rest.to_string() }),
        _ if line == "ok" => Ok(String::new()),
        _ => Err(ControlError::Unexpected { path: path.to_path_buf(), answer: line.to_string() }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_parse_and_print_the_same() {
        for r in [
            ControlRequest::ReReference { reload: false },
            ControlRequest::ReReference { reload: true },
            ControlRequest::ForceKeyframe,
            ControlRequest::Status,
        ] {
            assert_eq!(ControlRequest::parse(r.line()), Ok(r));
        }
        assert!(ControlRequest::parse("reboot").unwrap_err().contains("unknown request"));
    }

    #[test]
    fn a_request_travels_to_the_loop_and_its_answer_back() {
        let dir = std::env::temp_dir().join(format!("tiltcam-control-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.sock");
        let sock = ControlSocket::bind(&path).unwrap();
        let client = std::thread::spawn({
            let p = path.clone();
            move || send(&p, ControlRequest::Status)
        });
        let pending = loop {
            if let Some(p) = sock.try_next() {
                break p;
            }
            std::thread::sleep(Duration::from_millis(1));
        };
        assert_eq!(pending.request, ControlRequest::Status);
        pending.answer(Ok("epoch 1".into()));
        assert_eq!(client.join().unwrap().unwrap(), "epoch 1");
        // A second appliance on the same path is refused; a stale file is replaced.
        assert!(ControlSocket::bind(&path).unwrap_err().to_string().contains("another tiltcam"));
        drop(sock);
        std::fs::write(&path, b"").unwrap();
        let again = ControlSocket::bind(&path).unwrap();
        drop(again);
        assert!(!path.exists(), "the socket file goes with the socket");
        std::fs::remove_dir_all(&dir).ok();
    }
}
