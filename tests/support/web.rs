//! A `tiltcam demo` serving its web page and `/metrics`, for the tests
//! that look at it from outside (Prometheus, a browser), and a small
//! HTTP/1.1 client to ask it things.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Child, Stdio};
use std::sync::mpsc;
use std::time::Duration;

/// The demo process; killed (and waited for) when dropped.
pub struct WebDemo {
    pub child: Child,
    /// Where its web server listens.
    pub addr: SocketAddr,
    /// Its stderr lines after the one that named the address.
    pub stderr: mpsc::Receiver<String>,
    /// Its stdout lines so far (the live rows with `every` > 0).
    pub stdout: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

impl WebDemo {
    /// `tiltcam demo --every EVERY --web 127.0.0.1:0 ARGS…` (a port of its
    /// own): returns once the demo says where it serves.
    pub fn start(name: &str, every: u64, args: &[&str]) -> WebDemo {
        let control = std::env::temp_dir().join(format!("tiltcam-{name}-{}.sock", std::process::id()));
        let mut child = super::tiltcam()
            .args(["demo", "--every", &every.to_string(), "--web", "127.0.0.1:0", "--control"])
            .arg(&control)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("tiltcam demo starts");
        let stdout = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let (out, rows) = (child.stdout.take().unwrap(), stdout.clone());
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                rows.lock().unwrap().push(line);
            }
        });
        let (tx, rx) = mpsc::channel();
        let err = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                eprintln!("demo: {line}");
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let marker = "web page and /metrics on http://";
        let addr = loop {
            let line = rx.recv_timeout(Duration::from_secs(120)).expect("the demo names its web address");
            if let Some(rest) = line.split(marker).nth(1) {
                break rest.trim_end_matches('/').parse().expect("a socket address");
            }
        };
        WebDemo { child, addr, stderr: rx, stdout }
    }

    pub fn get(&self, path: &str) -> Response {
        get(self.addr, path, &[])
    }
}

impl Drop for WebDemo {
    /// SIGTERM first: the demo ends cleanly (its shared-memory links freed);
    /// killed if it has not ended after 30 s.
    fn drop(&mut self) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        for _ in 0..300 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// An HTTP response: status, headers (names lower-case) and body.
#[derive(Debug)]
pub struct Response {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Response {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_str())
    }
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

/// GET `path` from `addr` (`Connection: close`; the whole body, no chunked
/// framing expected beyond what is decoded here).
pub fn get(addr: SocketAddr, path: &str, headers: &[(&str, &str)]) -> Response {
    request(addr, "GET", path, headers, b"")
}

/// One HTTP/1.1 request, `Connection: close`.
pub fn request(addr: SocketAddr, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Response {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(10)).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut req =
        format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n", body.len());
    for (n, v) in headers {
        req.push_str(&format!("{n}: {v}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).unwrap();
    s.write_all(body).unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).expect("read the response");
    let split = raw.windows(4).position(|w| w == b"\r\n\r\n").expect("a header block");
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let mut lines = head.lines();
    let status = lines.next().and_then(|l| l.split(' ').nth(1)).and_then(|c| c.parse().ok()).expect("a status");
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(n, v)| (n.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let mut body = raw[split + 4..].to_vec();
    if headers.iter().any(|(n, v)| n == "transfer-encoding" && v.contains("chunked")) {
        body = dechunk(&body);
    }
    Response { status, headers, body }
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = b.windows(2).position(|w| w == b"\r\n") {
        let size = usize::from_str_radix(String::from_utf8_lossy(&b[..eol]).trim(), 16).unwrap_or(0);
        if size == 0 {
            break;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + size]);
        b = &b[eol + 2 + size + 2..];
    }
    out
}

/// A loopback port nobody listens on now (for a peer that needs one given).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Percent-encode a query parameter's value.
pub fn urlencode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}
