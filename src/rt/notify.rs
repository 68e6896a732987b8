//! systemd service notifications (the `sd_notify` protocol): `READY=1` when
//! the appliance is up, `WATCHDOG=1` pings within `WatchdogSec=`,
//! `STATUS=…`, `STOPPING=1`. One datagram per message to the Unix socket
//! named by `$NOTIFY_SOCKET` (a path, or `@name` for the abstract namespace).
//! Sending never allocates; outside systemd there is no socket and
//! [`Notifier::from_env`] is `None`.
//!
//! deploy/tiltcam.service is `Type=notify` with `WatchdogSec=`: the
//! supervisor must send [`Notifier::ready`] once the pipeline runs and
//! [`Notifier::watchdog`] every [`watchdog_interval`] while every stage's
//! heartbeat is fresh (the supervisor work, issue 4).

use std::io;
use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

pub struct Notifier {
    sock: UnixDatagram,
    addr: SocketAddr,
}

impl Notifier {
    /// The notifier systemd asked for, if any (`$NOTIFY_SOCKET`).
    pub fn from_env() -> Option<Notifier> {
        let s = std::env::var("NOTIFY_SOCKET").ok()?;
        match Notifier::new(&s) {
            Ok(n) => Some(n),
            Err(e) => {
                tracing::warn!("NOTIFY_SOCKET={s:?} is not usable: {e}");
                None
            }
        }
    }

    /// A notifier for `socket`: a filesystem path, or `@name` (abstract).
    pub fn new(socket: &str) -> io::Result<Notifier> {
        let addr = match socket.strip_prefix('@') {
            Some(name) => SocketAddr::from_abstract_name(name.as_bytes())?,
            None => SocketAddr::from_pathname(socket)?,
        };
        let sock = UnixDatagram::unbound()?;
        // Never block the supervisor on a manager that does not read: a
        // message that finds the queue full is dropped (the next ping follows).
        sock.set_nonblocking(true)?;
        Ok(Notifier { sock, addr })
    }

    /// Send one message (`KEY=VALUE` lines).
    pub fn notify(&self, state: &str) -> io::Result<()> {
        self.sock.send_to_addr(state.as_bytes(), &self.addr).map(|_| ())
    }

    pub fn ready(&self) -> io::Result<()> {
        self.notify("READY=1")
    }

    pub fn watchdog(&self) -> io::Result<()> {
        self.notify("WATCHDOG=1")
    }

    pub fn stopping(&self) -> io::Result<()> {
        self.notify("STOPPING=1")
    }
}

/// How often to send `WATCHDOG=1`: half of systemd's `WatchdogSec=`
/// (`$WATCHDOG_USEC`), when the watchdog is meant for this process
/// (`$WATCHDOG_PID`, when set, is our pid). None: no watchdog.
pub fn watchdog_interval() -> Option<Duration> {
    parse_watchdog(
        std::env::var("WATCHDOG_USEC").ok().as_deref(),
        std::env::var("WATCHDOG_PID").ok().as_deref(),
        std::process::id(),
    )
}

fn parse_watchdog(usec: Option<&str>, pid: Option<&str>, my_pid: u32) -> Option<Duration> {
    if let Some(p) = pid {
        if p.trim().parse::<u32>().ok()? != my_pid {
            return None;
        }
    }
    let us: u64 = usec?.trim().parse().ok().filter(|&u| u > 0)?;
    Some(Duration::from_micros(us / 2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_reach_a_path_socket_and_an_abstract_one() {
        let path = std::env::temp_dir().join(format!("tiltcam-notify-{}.sock", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let rx = UnixDatagram::bind(&path).unwrap();
        let n = Notifier::new(path.to_str().unwrap()).unwrap();
        n.ready().unwrap();
        n.notify("STATUS=measuring\nWATCHDOG=1").unwrap();
        let mut buf = [0u8; 256];
        let k = rx.recv(&mut buf).unwrap();
        assert_eq!(&buf[..k], b"READY=1");
        let k = rx.recv(&mut buf).unwrap();
        assert_eq!(&buf[..k], b"STATUS=measuring\nWATCHDOG=1");
        std::fs::remove_file(&path).ok();

        let name = format!("tiltcam-notify-test-{}", std::process::id());
        let rx = UnixDatagram::bind_addr(&SocketAddr::from_abstract_name(name.as_bytes()).unwrap()).unwrap();
        let n = Notifier::new(&format!("@{name}")).unwrap();
        n.watchdog().unwrap();
        let k = rx.recv(&mut buf).unwrap();
        assert_eq!(&buf[..k], b"WATCHDOG=1");
    }

    #[test]
    fn a_missing_socket_is_an_error_not_a_hang() {
        let n = Notifier::new("/nonexistent/tiltcam/notify.sock").unwrap();
        assert!(n.ready().is_err());
    }

    #[test]
    fn watchdog_interval_is_half_of_watchdogsec_for_this_pid() {
        assert_eq!(parse_watchdog(Some("2000000"), None, 7), Some(Duration::from_secs(1)));
        assert_eq!(parse_watchdog(Some("2000000"), Some("7"), 7), Some(Duration::from_secs(1)));
        assert_eq!(parse_watchdog(Some("2000000"), Some("8"), 7), None, "meant for another process");
        assert_eq!(parse_watchdog(None, None, 7), None);
        assert_eq!(parse_watchdog(Some("0"), None, 7), None);
        assert_eq!(parse_watchdog(Some("x"), None, 7), None);
    }
}
