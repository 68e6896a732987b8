//! A Modbus TCP server over a bank of holding registers (tokio-modbus).
//!
//! Used two ways:
//! - [`PlcSimulator`]: the built-in PLC for `tiltcam demo`. It behaves like an
//!   S7 `MB_SERVER`: the writer writes the block into its holding registers,
//!   and the demo reads back what arrived, how many writes and when.
//! - [`PlcServer`] over a [`RegisterBank`] that tiltcam fills itself
//!   ([`RegisterBank::store_block`]): server mode, where the PLC's `MB_CLIENT`
//!   polls. Every request is served under one short-held lock over the bank,
//!   so a read is always one consistent snapshot, never half old, half new.
//!   The only word the PLC may write there is `command` (offset 20).
//!
//! The server runs on its own OS thread with a tokio current-thread runtime;
//! it is never in the pipeline's path. Bind it to loopback unless the PLC is
//! really on another host: the address is always the caller's explicit choice.

use super::registers::{offset, RegisterMapConfig, BLOCK_LEN, DATA_LEN};
use crate::rt::clock::monotonic_ns;
use serde::Deserialize;
use std::io;
use std::net::{SocketAddr, ToSocketAddrs};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;
use tokio_modbus::prelude::{ExceptionCode, Request, Response};
use tokio_modbus::server::tcp::Server;

/// Protocol limits (Modbus application protocol v1.1b3).
const MAX_READ_REGS: u16 = 125;
const MAX_WRITE_REGS: u16 = 123;
const MAX_RW_WRITE_REGS: u16 = 121;

/// Which protocol addresses a peer may write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WritePolicy {
    /// Any address of the bank (the PLC simulator).
    Any,
    /// Only `first .. first + len` (server mode: the command word); writes
    /// touching anything else are refused with IllegalDataAddress.
    Only { first: u16, len: u16 },
    /// No writes at all (IllegalFunction).
    ReadOnly,
}

/// Holding registers covering protocol addresses `start .. start + len`.
pub struct RegisterBank {
    start: u16,
    policy: WritePolicy,
    regs: Mutex<Vec<u16>>,
    peer_writes: AtomicU64,
    last_peer_write_ns: AtomicU64,
    requests: AtomicU64,
    exceptions: AtomicU64,
}

impl RegisterBank {
    pub fn new(start: u16, len: u16, policy: WritePolicy) -> Self {
        assert!(
            len > 0 && start as u32 + len as u32 <= 0x1_0000,
            "register bank {start}+{len} exceeds the address space"
        );
        RegisterBank {
            start,
            policy,
            regs: Mutex::new(vec![0; len as usize]),
            peer_writes: AtomicU64::new(0),
            last_peer_write_ns: AtomicU64::new(0),
            requests: AtomicU64::new(0),
            exceptions: AtomicU64::new(0),
        }
    }

    /// The bank for tiltcam's server mode: exactly the v1 block at `map.base`,
    /// the PLC may write only the command word.
    pub fn for_server_mode(map: &RegisterMapConfig) -> Self {
        let mut b = RegisterBank::new(
            map.base,
            BLOCK_LEN as u16,
            WritePolicy::Only { first: map.addr(offset::COMMAND), len: 1 },
        );
        b.regs.get_mut().unwrap()[0] = super::registers::MAP_VERSION;
        b
    }

    pub fn start(&self) -> u16 {
        self.start
    }

    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        false
    }

    fn lock(&self) -> MutexGuard<'_, Vec<u16>> {
        // A panic while holding this lock cannot leave the words half-updated
        // in a way that matters more than a torn Modbus write would; keep serving.
        self.regs.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn range(&self, addr: u16, n: u16, len: usize) -> Result<std::ops::Range<usize>, ExceptionCode> {
        let first = (addr as usize).checked_sub(self.start as usize).ok_or(ExceptionCode::IllegalDataAddress)?;
        let end = first + n as usize;
        if end > len {
            return Err(ExceptionCode::IllegalDataAddress);
        }
        Ok(first..end)
    }

    fn may_write(&self, addr: u16, n: u16) -> Result<(), ExceptionCode> {
        match self.policy {
            WritePolicy::Any => Ok(()),
            WritePolicy::ReadOnly => Err(ExceptionCode::IllegalFunction),
            WritePolicy::Only { first, len } => {
                let (a, e) = (addr as u32, addr as u32 + n as u32);
                if a >= first as u32 && e <= first as u32 + len as u32 {
                    Ok(())
                } else {
                    Err(ExceptionCode::IllegalDataAddress)
                }
            }
        }
    }

    /// Copy of the whole bank (one consistent snapshot).
    pub fn snapshot(&self) -> Vec<u16> {
        self.lock().clone()
    }

    /// `n` words from protocol address `addr`, or None if out of the bank.
    pub fn read(&self, addr: u16, n: u16) -> Option<Vec<u16>> {
        let g = self.lock();
        let r = self.range(addr, n, g.len()).ok()?;
        Some(g[r].to_vec())
    }

    /// The v1 block at `base` (one consistent snapshot).
    pub fn block(&self, base: u16) -> Option<[u16; BLOCK_LEN]> {
        let g = self.lock();
        let r = self.range(base, BLOCK_LEN as u16, g.len()).ok()?;
        let mut out = [0u16; BLOCK_LEN];
        out.copy_from_slice(&g[r]);
        Some(out)
    }

    pub fn get(&self, addr: u16) -> Option<u16> {
        self.read(addr, 1).map(|v| v[0])
    }

    /// Local write (tiltcam's side, or the simulated PLC program's); not
    /// counted as a peer write. Returns false if out of the bank.
    pub fn set(&self, addr: u16, value: u16) -> bool {
        self.store(addr, &[value])
    }

    /// Local write of several words. Returns false if out of the bank.
    pub fn store(&self, addr: u16, words: &[u16]) -> bool {
        let mut g = self.lock();
        let len = g.len();
        match self.range(addr, words.len() as u16, len) {
            Ok(r) => {
                g[r].copy_from_slice(words);
                true
            }
            Err(_) => false,
        }
    }

    /// Server mode: publish a freshly encoded block at `base` in one step,
    /// leaving offset 20 (the PLC's command) as the PLC wrote it. Returns
    /// false if the block does not fit the bank.
    pub fn store_block(&self, base: u16, block: &[u16; BLOCK_LEN]) -> bool {
        let mut g = self.lock();
        let len = g.len();
        let Ok(r) = self.range(base, BLOCK_LEN as u16, len) else { return false };
        let w = &mut g[r];
        let cmd = offset::COMMAND as usize;
        w[..cmd].copy_from_slice(&block[..cmd]);
        w[cmd + 1..].copy_from_slice(&block[cmd + 1..]);
        true
    }

    /// Server mode: the data part only (offsets 0..=17), leaving 18..=21.
    pub fn store_data(&self, base: u16, block: &[u16; BLOCK_LEN]) -> bool {
        self.store(base, &block[..DATA_LEN])
    }

    /// Write requests (FC 6, 16, 22, 23) accepted from peers so far.
    pub fn writes_received(&self) -> u64 {
        self.peer_writes.load(Ordering::Acquire)
    }

    /// CLOCK_MONOTONIC ns of the last accepted peer write, None if none yet.
    pub fn last_write_ns(&self) -> Option<u64> {
        match self.last_peer_write_ns.load(Ordering::Acquire) {
            0 => None,
            t => Some(t),
        }
    }

    pub fn requests(&self) -> u64 {
        self.requests.load(Ordering::Relaxed)
    }

    /// Requests answered with an exception.
    pub fn exceptions(&self) -> u64 {
        self.exceptions.load(Ordering::Relaxed)
    }

    fn note_write(&self) {
        self.last_peer_write_ns.store(monotonic_ns().max(1), Ordering::Release);
        self.peer_writes.fetch_add(1, Ordering::AcqRel);
    }

    /// Serves one request. Public so tools can drive a bank without sockets.
    pub fn handle(&self, req: &Request<'_>) -> Result<Response, ExceptionCode> {
        self.requests.fetch_add(1, Ordering::Relaxed);
        let r = self.handle_inner(req);
        if r.is_err() {
            self.exceptions.fetch_add(1, Ordering::Relaxed);
        }
        r
    }

    fn handle_inner(&self, req: &Request<'_>) -> Result<Response, ExceptionCode> {
        match req {
            Request::ReadHoldingRegisters(addr, n) => {
                check_qty(*n, MAX_READ_REGS)?;
                let g = self.lock();
                let r = self.range(*addr, *n, g.len())?;
                Ok(Response::ReadHoldingRegisters(g[r].to_vec()))
            }
            Request::WriteSingleRegister(addr, v) => {
                self.may_write(*addr, 1)?;
                {
                    let mut g = self.lock();
                    let len = g.len();
                    let r = self.range(*addr, 1, len)?;
                    g[r.start] = *v;
                }
                self.note_write();
                Ok(Response::WriteSingleRegister(*addr, *v))
            }
            Request::WriteMultipleRegisters(addr, words) => {
                let n = u16::try_from(words.len()).map_err(|_| ExceptionCode::IllegalDataValue)?;
                check_qty(n, MAX_WRITE_REGS)?;
                self.may_write(*addr, n)?;
                {
                    let mut g = self.lock();
                    let len = g.len();
                    let r = self.range(*addr, n, len)?;
                    g[r].copy_from_slice(words);
                }
                self.note_write();
                Ok(Response::WriteMultipleRegisters(*addr, n))
            }
            Request::MaskWriteRegister(addr, and_mask, or_mask) => {
                self.may_write(*addr, 1)?;
                {
                    let mut g = self.lock();
                    let len = g.len();
                    let r = self.range(*addr, 1, len)?;
                    let cur = g[r.start];
                    g[r.start] = (cur & and_mask) | (or_mask & !and_mask);
                }
                self.note_write();
                Ok(Response::MaskWriteRegister(*addr, *and_mask, *or_mask))
            }
            Request::ReadWriteMultipleRegisters(raddr, rn, waddr, words) => {
                check_qty(*rn, MAX_READ_REGS)?;
                let wn = u16::try_from(words.len()).map_err(|_| ExceptionCode::IllegalDataValue)?;
                check_qty(wn, MAX_RW_WRITE_REGS)?;
                self.may_write(*waddr, wn)?;
                let out = {
                    let mut g = self.lock();
                    let len = g.len();
                    let rr = self.range(*raddr, *rn, len)?;
                    let wr = self.range(*waddr, wn, len)?;
                    // The write happens before the read (spec).
                    g[wr].copy_from_slice(words);
                    g[rr].to_vec()
                };
                self.note_write();
                Ok(Response::ReadWriteMultipleRegisters(out))
            }
            _ => Err(ExceptionCode::IllegalFunction),
        }
    }
}

fn check_qty(n: u16, max: u16) -> Result<(), ExceptionCode> {
    if n == 0 || n > max {
        Err(ExceptionCode::IllegalDataValue)
    } else {
        Ok(())
    }
}

#[derive(Clone)]
struct BankService(Arc<RegisterBank>);

impl tokio_modbus::server::Service for BankService {
    type Request = Request<'static>;
    type Response = Response;
    type Exception = ExceptionCode;
    type Future = std::future::Ready<Result<Response, ExceptionCode>>;

    fn call(&self, req: Self::Request) -> Self::Future {
        std::future::ready(self.0.handle(&req))
    }
}

/// Server mode settings (`[plc.server]` in rt-config).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlcServerConfig {
    /// Listen address. Loopback by default: serving the plant network is an
    /// explicit decision (e.g. "192.168.0.10:502").
    pub bind: String,
    /// Client IP addresses allowed to connect; empty = any.
    pub allow: Vec<std::net::IpAddr>,
    /// Most simultaneous connections; more are refused at accept.
    pub max_connections: usize,
    /// A connection that sends nothing for this long is closed (ms).
    pub idle_timeout_ms: u64,
}

impl Default for PlcServerConfig {
    fn default() -> Self {
        PlcServerConfig { bind: "127.0.0.1:502".into(), allow: Vec::new(), max_connections: 4, idle_timeout_ms: 10_000 }
    }
}

/// Who may connect, how many at once, how long they may stay silent.
#[derive(Debug, Clone, Default)]
pub struct ConnectionPolicy {
    pub allow: Vec<std::net::IpAddr>,
    /// 0 = unlimited.
    pub max_connections: usize,
    pub idle_timeout: Option<Duration>,
}

impl From<&PlcServerConfig> for ConnectionPolicy {
    fn from(c: &PlcServerConfig) -> Self {
        ConnectionPolicy {
            allow: c.allow.clone(),
            max_connections: c.max_connections,
            idle_timeout: (c.idle_timeout_ms > 0).then(|| Duration::from_millis(c.idle_timeout_ms)),
        }
    }
}

/// A served TCP stream that counts itself out of the active connections when
/// it ends, and ends itself when the peer stays silent past the idle timeout.
struct GuardedStream {
    inner: tokio::net::TcpStream,
    active: Arc<AtomicU64>,
    idle: Option<(Duration, std::pin::Pin<Box<tokio::time::Sleep>>)>,
}

impl Drop for GuardedStream {
    fn drop(&mut self) {
        self.active.fetch_sub(1, Ordering::AcqRel);
    }
}

impl tokio::io::AsyncRead for GuardedStream {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<io::Result<()>> {
        use std::task::Poll;
        let before = buf.filled().len();
        match std::pin::Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                if buf.filled().len() > before {
                    if let Some((d, sleep)) = self.idle.as_mut() {
                        let d = *d;
                        sleep.as_mut().reset(tokio::time::Instant::now() + d);
                    }
                }
                Poll::Ready(r)
            }
            Poll::Pending => {
                let expired = match self.idle.as_mut() {
                    Some((_, sleep)) => std::future::Future::poll(sleep.as_mut(), cx).is_ready(),
                    None => false,
                };
                if expired {
                    Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "modbus client idle past the timeout")))
                } else {
                    Poll::Pending
                }
            }
        }
    }
}

impl tokio::io::AsyncWrite for GuardedStream {
    fn poll_write(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<io::Result<usize>> {
        std::pin::Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_flush(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<io::Result<()>> {
        std::pin::Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<io::Result<()>> {
        std::pin::Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// A running Modbus TCP server over a [`RegisterBank`], on its own thread.
pub struct PlcServer {
    local_addr: SocketAddr,
    bank: Arc<RegisterBank>,
    connections: Arc<AtomicU64>,
    active: Arc<AtomicU64>,
    refused: Arc<AtomicU64>,
    stop_tx: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl PlcServer {
    /// Binds (synchronously, so errors and the chosen port come back here)
    /// and starts serving `bank`.
    pub fn start<A: ToSocketAddrs>(addr: A, bank: Arc<RegisterBank>) -> io::Result<Self> {
        Self::start_with_policy(addr, bank, ConnectionPolicy::default())
    }

    /// As [`Self::start`], refusing peers outside `policy.allow`, beyond
    /// `policy.max_connections`, and closing connections idle past the timeout.
    pub fn start_with_policy<A: ToSocketAddrs>(
        addr: A,
        bank: Arc<RegisterBank>,
        policy: ConnectionPolicy,
    ) -> io::Result<Self> {
        let listener = std::net::TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        let local_addr = listener.local_addr()?;
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let connections = Arc::new(AtomicU64::new(0));
        let active = Arc::new(AtomicU64::new(0));
        let refused = Arc::new(AtomicU64::new(0));
        let svc = BankService(bank.clone());
        let conns = connections.clone();
        let (act, refu) = (active.clone(), refused.clone());
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let thread = std::thread::Builder::new().name("plc-server".into()).spawn(move || {
            // It answers the PLC (server mode) or stands for it (the simulator):
            // a busy host must not make its replies late.
            crate::rt::thread::prefer_realtime("plc-server", SERVER_PRIORITY);
            let res: io::Result<()> = rt.block_on(async move {
                let listener = tokio::net::TcpListener::from_std(listener)?;
                let server = Server::new(listener);
                let on_connected = move |stream: tokio::net::TcpStream, peer: SocketAddr| {
                    let allowed = policy.allow.is_empty() || policy.allow.contains(&peer.ip());
                    let room = policy.max_connections == 0 || (act.load(Ordering::Acquire) as usize) < policy.max_connections;
                    let accepted = if allowed && room {
                        let _ = stream.set_nodelay(true);
                        conns.fetch_add(1, Ordering::Relaxed);
                        act.fetch_add(1, Ordering::AcqRel);
                        tracing::debug!(%peer, "modbus peer connected");
                        let idle = policy.idle_timeout.map(|d| (d, Box::pin(tokio::time::sleep(d))));
                        Some((svc.clone(), GuardedStream { inner: stream, active: act.clone(), idle }))
                    } else {
                        refu.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(%peer, allowed, "modbus peer refused ({})", if allowed { "connection limit" } else { "not in plc.server.allow" });
                        None
                    };
                    std::future::ready(Ok(accepted))
                };
                let on_error = |e: io::Error| tracing::debug!("modbus connection ended: {e}");
                server
                    .serve_until(&on_connected, on_error, async move {
                        let _ = stop_rx.await;
                    })
                    .await
                    .map(|_| ())
            });
            if let Err(e) = res {
                tracing::warn!("modbus server on {local_addr} stopped: {e}");
            }
            // Dropping the runtime here ends every connection task.
        })?;
        Ok(PlcServer { local_addr, bank, connections, active, refused, stop_tx: Some(stop_tx), thread: Some(thread) })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    pub fn bank(&self) -> &Arc<RegisterBank> {
        &self.bank
    }

    /// TCP connections accepted so far.
    pub fn connections(&self) -> u64 {
        self.connections.load(Ordering::Relaxed)
    }

    /// Connections open now.
    pub fn active_connections(&self) -> u64 {
        self.active.load(Ordering::Acquire)
    }

    /// Connections refused (not allowed, or over the limit).
    pub fn refused_connections(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }

    /// Stops listening, closes every connection, joins the thread.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        if let Some(tx) = self.stop_tx.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for PlcServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// SCHED_FIFO priority of the Modbus server thread: below the PLC writer (50)
/// and the stages, above everything ordinary.
pub const SERVER_PRIORITY: i32 = 40;

/// Holding registers the simulator offers beyond the block (an S7
/// `MB_HOLD_REG` is usually a little larger than the UDT).
const SIM_SPARE_WORDS: u16 = 42;

/// The built-in PLC for `tiltcam demo`: an `MB_SERVER` with holding registers
/// `0 .. base + 64`, which accepts writes anywhere in them.
pub struct PlcSimulator {
    server: PlcServer,
    map: RegisterMapConfig,
}

impl PlcSimulator {
    /// Start with the default map (base 0, ABCD), e.g. on "127.0.0.1:0".
    pub fn start<A: ToSocketAddrs>(addr: A) -> io::Result<Self> {
        Self::start_with(addr, RegisterMapConfig::default())
    }

    pub fn start_with<A: ToSocketAddrs>(addr: A, map: RegisterMapConfig) -> io::Result<Self> {
        map.validate().map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e))?;
        let len = (map.base as u32 + BLOCK_LEN as u32 + SIM_SPARE_WORDS as u32).min(0x1_0000) as u16;
        let bank = Arc::new(RegisterBank::new(0, len, WritePolicy::Any));
        Ok(PlcSimulator { server: PlcServer::start(addr, bank)?, map })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.server.local_addr()
    }

    pub fn map(&self) -> &RegisterMapConfig {
        &self.map
    }

    /// The v1 block as the PLC holds it now.
    pub fn block(&self) -> [u16; BLOCK_LEN] {
        self.server.bank().block(self.map.base).expect("simulator bank holds the block")
    }

    /// The block decoded with the configured word order.
    pub fn decoded(&self) -> super::registers::DecodedBlock {
        super::registers::decode(&self.block(), self.map.word_order).expect("full block")
    }

    /// All holding registers (from address 0).
    pub fn snapshot(&self) -> Vec<u16> {
        self.server.bank().snapshot()
    }

    pub fn writes_received(&self) -> u64 {
        self.server.bank().writes_received()
    }

    pub fn last_write_ns(&self) -> Option<u64> {
        self.server.bank().last_write_ns()
    }

    /// Time since the last write arrived.
    pub fn last_write_age(&self) -> Option<Duration> {
        self.last_write_ns().map(|t| Duration::from_nanos(monotonic_ns().saturating_sub(t)))
    }

    /// What the simulated PLC program does: e.g. place a command in offset 20.
    pub fn plc_write(&self, offset: u16, value: u16) {
        self.server.bank().set(self.map.addr(offset), value);
    }

    pub fn bank(&self) -> &Arc<RegisterBank> {
        self.server.bank()
    }

    pub fn connections(&self) -> u64 {
        self.server.connections()
    }

    pub fn stop(self) {
        self.server.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plc::registers::{encode, BlockInput, WordOrder};
    use std::borrow::Cow;
    use tokio_modbus::prelude::*;

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
    }

    #[test]
    fn bank_handles_requests_and_exceptions() {
        let b = RegisterBank::new(10, 5, WritePolicy::Any);
        assert_eq!(
            b.handle(&Request::WriteMultipleRegisters(11, Cow::Borrowed(&[1, 2, 3]))),
            Ok(Response::WriteMultipleRegisters(11, 3))
        );
        assert_eq!(
            b.handle(&Request::ReadHoldingRegisters(10, 5)),
            Ok(Response::ReadHoldingRegisters(vec![0, 1, 2, 3, 0]))
        );
        assert_eq!(b.handle(&Request::ReadHoldingRegisters(9, 1)), Err(ExceptionCode::IllegalDataAddress));
        assert_eq!(b.handle(&Request::ReadHoldingRegisters(14, 2)), Err(ExceptionCode::IllegalDataAddress));
        assert_eq!(b.handle(&Request::ReadHoldingRegisters(65535, 2)), Err(ExceptionCode::IllegalDataAddress));
        assert_eq!(b.handle(&Request::ReadHoldingRegisters(10, 0)), Err(ExceptionCode::IllegalDataValue));
        assert_eq!(b.handle(&Request::WriteSingleRegister(15, 1)), Err(ExceptionCode::IllegalDataAddress));
        assert_eq!(b.handle(&Request::ReadCoils(10, 1)), Err(ExceptionCode::IllegalFunction));
        assert_eq!(b.handle(&Request::ReadInputRegisters(10, 1)), Err(ExceptionCode::IllegalFunction));
        assert_eq!(
            b.handle(&Request::MaskWriteRegister(10, 0x00F0, 0x0005)),
            Ok(Response::MaskWriteRegister(10, 0x00F0, 0x0005))
        );
        assert_eq!(b.get(10), Some(0x0005));
        assert_eq!(
            b.handle(&Request::ReadWriteMultipleRegisters(10, 2, 13, Cow::Borrowed(&[9]))),
            Ok(Response::ReadWriteMultipleRegisters(vec![5, 1]))
        );
        assert_eq!(b.get(13), Some(9));
        assert_eq!(b.writes_received(), 3);
        assert!(b.last_write_ns().is_some());
        assert_eq!(b.exceptions(), 7);
    }

    #[test]
    fn server_mode_bank_only_lets_the_plc_write_the_command() {
        let map = RegisterMapConfig { base: 100, ..Default::default() };
        let b = RegisterBank::for_server_mode(&map);
        assert_eq!(b.get(100), Some(1));
        assert_eq!(b.handle(&Request::WriteSingleRegister(120, 2)), Ok(Response::WriteSingleRegister(120, 2)));
        assert_eq!(b.handle(&Request::WriteSingleRegister(103, 2)), Err(ExceptionCode::IllegalDataAddress));
        assert_eq!(
            b.handle(&Request::WriteMultipleRegisters(120, Cow::Borrowed(&[1, 1]))),
            Err(ExceptionCode::IllegalDataAddress)
        );
        // tiltcam's block update leaves the PLC's command alone.
        let mut blk = [0u16; BLOCK_LEN];
        encode(&BlockInput { heartbeat: 5, command_result: 3, ..Default::default() }, &map, &mut blk);
        assert!(b.store_block(100, &blk));
        let got = b.block(100).unwrap();
        assert_eq!(got[3], 5);
        assert_eq!(got[20], 2);
        assert_eq!(got[21], 3);
    }

    #[test]
    fn simulator_over_tcp_with_tokio_modbus_client() {
        let sim = PlcSimulator::start("127.0.0.1:0").unwrap();
        let addr = sim.local_addr();
        assert!(addr.ip().is_loopback());
        rt().block_on(async {
            let mut ctx = tcp::connect_slave(addr, Slave(1)).await.unwrap();
            let words: Vec<u16> = (1..=22).collect();
            ctx.write_multiple_registers(0, &words).await.unwrap().unwrap();
            assert_eq!(ctx.read_holding_registers(0, 22).await.unwrap().unwrap(), words);
            ctx.write_single_register(20, 7).await.unwrap().unwrap();
            assert_eq!(ctx.read_holding_registers(60, 10).await.unwrap(), Err(ExceptionCode::IllegalDataAddress));
            assert_eq!(ctx.read_coils(0, 1).await.unwrap(), Err(ExceptionCode::IllegalFunction));
            // The connection is still usable after exceptions.
            assert_eq!(ctx.read_holding_registers(20, 1).await.unwrap().unwrap(), vec![7]);
        });
        assert_eq!(sim.writes_received(), 2);
        assert_eq!(sim.block()[..3], [1, 2, 3]);
        assert_eq!(sim.block()[20], 7);
        assert!(sim.last_write_age().unwrap() < Duration::from_secs(5));
        assert_eq!(sim.connections(), 1);
        sim.stop();
        // Stopped means the port is closed.
        let r = rt().block_on(async { tokio::time::timeout(Duration::from_secs(2), tcp::connect(addr)).await });
        assert!(matches!(r, Ok(Err(_))), "server still accepting after stop");
    }

    #[test]
    fn reads_are_whole_block_snapshots() {
        let map = RegisterMapConfig { word_order: WordOrder::Abcd, ..Default::default() };
        let bank = Arc::new(RegisterBank::for_server_mode(&map));
        // Start from a uniform block (the fresh bank holds map_version = 1 in word 0).
        assert!(bank.store_block(0, &[0; BLOCK_LEN]));
        let server = PlcServer::start("127.0.0.1:0", bank.clone()).unwrap();
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stores = Arc::new(AtomicU64::new(0));
        let (b2, s2, n2) = (bank.clone(), stop.clone(), stores.clone());
        let updater = std::thread::spawn(move || {
            let mut k = 0u16;
            while !s2.load(Ordering::Relaxed) {
                k = k.wrapping_add(1);
                let blk = [k; BLOCK_LEN];
                b2.store_block(0, &blk);
                n2.fetch_add(1, Ordering::Relaxed);
            }
        });
        // The updater is busy before the reads start (the server thread may run
        // real-time and finish its reads before an ordinary thread is scheduled).
        while stores.load(Ordering::Relaxed) < 1000 {
            std::thread::yield_now();
        }
        let addr = server.local_addr();
        rt().block_on(async {
            let mut ctx = tcp::connect(addr).await.unwrap();
            for _ in 0..300 {
                let w = ctx.read_holding_registers(0, 20).await.unwrap().unwrap();
                assert!(w.iter().all(|&x| x == w[0]), "torn read: {w:?}");
            }
        });
        stop.store(true, Ordering::Relaxed);
        updater.join().unwrap();
        assert!(stores.load(Ordering::Relaxed) >= 1000);
        server.stop();
    }
}
