//! The pymodbus PLC stand-in (tests/peers/pymodbus_plc.py) driven over
//! stdin/stdout, for the test files that need a real PLC peer.

use serde_json::Value;
use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver};
use std::time::{Duration, Instant};
use tiltcam::plc::registers::WordOrder;

pub const SETUP_HINT: &str =
    "run tests/peers/setup-peers.sh (creates .venv-peers with pymodbus==3.16.1 and installs mbpoll)";

pub fn peer_python() -> PathBuf {
    let p = match std::env::var_os("TILTCAM_PEER_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => super::repo().join(".venv-peers/bin/python"),
    };
    assert!(p.exists(), "peer Python {} not found: {SETUP_HINT}", p.display());
    p
}

pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

pub fn wait_until(what: &str, limit: Duration, mut f: impl FnMut() -> bool) -> Duration {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < limit, "timed out after {limit:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(3));
    }
    t0.elapsed()
}

/// The pymodbus PLC, driven over stdin/stdout.
pub struct PyPlc {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<String>,
    port: u16,
}

impl PyPlc {
    pub fn start(port: u16) -> PyPlc {
        let py = peer_python();
        let script = super::repo().join("tests/peers/pymodbus_plc.py");
        let mut child = Command::new(&py)
            .arg(&script)
            .args(["--host", "127.0.0.1", "--port", &port.to_string(), "--size", "64"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {} {}: {e}; {SETUP_HINT}", py.display(), script.display()));
        let stdin = child.stdin.take().unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut plc = PyPlc { child, stdin, lines, port };
        match plc.lines.recv_timeout(Duration::from_secs(20)) {
            Ok(l) if l == format!("READY {port}") => {}
            Ok(l) => panic!("pymodbus PLC said {l:?} instead of READY"),
            Err(_) => {
                let status = plc.child.try_wait().ok().flatten();
                panic!("pymodbus PLC did not come up on port {port} (exit: {status:?}); if pymodbus is missing, {SETUP_HINT}")
            }
        }
        plc
    }

    pub fn addr(&self) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], self.port))
    }

    pub fn ask(&mut self, cmd: &str, reply: &str) -> String {
        writeln!(self.stdin, "{cmd}").unwrap();
        self.stdin.flush().unwrap();
        let l = self.lines.recv_timeout(Duration::from_secs(10)).unwrap_or_else(|_| panic!("no reply to {cmd:?}"));
        assert!(l.starts_with(reply), "reply to {cmd:?} was {l:?}");
        l[reply.len()..].trim().to_string()
    }

    /// (write requests received, holding registers 0..64)
    pub fn dump(&mut self) -> (u64, Vec<u16>) {
        let r = self.ask("dump", "REGS");
        let mut it = r.split_whitespace().map(|t| t.parse::<u64>().unwrap());
        let writes = it.next().unwrap();
        (writes, it.map(|v| v as u16).collect())
    }

    /// The v1 block at `base` as decoded by Python.
    pub fn decoded(&mut self, order: WordOrder, base: u16) -> Value {
        let o = match order {
            WordOrder::Abcd => "abcd",
            WordOrder::Cdab => "cdab",
        };
        serde_json::from_str(&self.ask(&format!("decode {o} {base}"), "DECODED")).unwrap()
    }

    pub fn set(&mut self, addr: u16, value: u16) {
        self.ask(&format!("set {addr} {value}"), "OK");
    }

    pub fn stall(&mut self, secs: f64) {
        self.ask(&format!("stall {secs}"), "OK");
    }

    /// Hard kill, like pulling the PLC's plug.
    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for PyPlc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
