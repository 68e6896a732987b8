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

//!
//! This file is the TCP side; the bank's request handling is in
//! `server/bank.rs`, the demo's PLC in `server/simulator.rs`.

mod bank;
mod connections;
mod simulator;

pub use bank::{RegisterBank, WritePolicy};
pub use simulator::PlcSimulator;

use serde::Deserialize;
use std::io;
use std::net::{SocketAddr, ToSocketAddrs};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;
use tokio_modbus::prelude::{ExceptionCode, Request, Response};
use tokio_modbus::server::tcp::Server;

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
    /// Most simultaneous connections; at the limit a new one (from an
    /// allowed address) closes the one idle longest, so a PLC always gets in
    /// past connections left open by others ("zombies").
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

/// A running Modbus TCP server over a [`RegisterBank`], on its own thread.
pub struct PlcServer {
    local_addr: SocketAddr,
    bank: Arc<RegisterBank>,
    connections: Arc<AtomicU64>,
    active: Arc<AtomicU64>,
    refused: Arc<AtomicU64>,
    slots: Arc<connections::Slots>,
    stop_tx: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl PlcServer {
    /// Binds (synchronously, so errors and the chosen port come back here)
    /// and starts serving `bank`.
    pub fn start<A: ToSocketAddrs>(addr: A, bank: Arc<RegisterBank>) -> io::Result<Self> {
        Self::start_with_policy(addr, bank, ConnectionPolicy::default())
    }

    /// As [`Self::start`], refusing peers outside `policy.allow`, closing the
    /// longest idle connection to make room beyond `policy.max_connections`,
    /// and closing connections idle past the timeout.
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
        let slots = Arc::new(connections::Slots::default());
        let (act, refu, slo) = (active.clone(), refused.clone(), slots.clone());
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
                    let accepted = if allowed {
                        let full = policy.max_connections != 0 && slo.open() >= policy.max_connections;
                        if full {
                            slo.evict_longest_idle(&peer);
                        }
                        let _ = stream.set_nodelay(true);
                        conns.fetch_add(1, Ordering::Relaxed);
                        tracing::debug!(%peer, "modbus peer connected");
                        Some((svc.clone(), connections::GuardedStream::new(stream, &slo, &act, policy.idle_timeout)))
                    } else {
                        refu.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(%peer, "modbus peer refused (not in plc.server.allow)");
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
        Ok(PlcServer {
            local_addr,
            bank,
            connections,
            active,
            refused,
            slots,
            stop_tx: Some(stop_tx),
            thread: Some(thread),
        })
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

    /// Connections refused (not in the allow list).
    pub fn refused_connections(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }

    /// Connections closed to make room for a new one (the longest idle at the limit).
    pub fn evicted_connections(&self) -> u64 {
        self.slots.evicted()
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plc::registers::{RegisterMapConfig, WordOrder, BLOCK_LEN};
    use tokio_modbus::prelude::*;

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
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
