//! What the PLC holds, read back from it once a second over Modbus TCP (on
//! the web thread's runtime, over a connection of its own): the page shows
//! the register block the PLC program sees, not what tiltcam meant to write.

use super::status::RegisterBlock;
use crate::plc::registers::{decode, RegisterMapConfig, BLOCK_LEN};
use crate::rt::clock::monotonic_ns;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::time::timeout;
use tokio_modbus::client::{tcp, Reader};

/// How often the block is read.
pub const EVERY: Duration = Duration::from_secs(1);
const REQUEST_TIMEOUT: Duration = Duration::from_millis(500);

/// The newest read: the words (with when they were read, monotonic ns) or why it failed.
#[derive(Debug, Default)]
pub struct ReadBack {
    pub words: Option<(Vec<u16>, u64)>,
    pub error: Option<String>,
}

impl ReadBack {
    /// For the page: the decoded block and its age, and the last error.
    pub fn block(&self, map: &RegisterMapConfig) -> (Option<RegisterBlock>, Option<String>) {
        let block = self.words.as_ref().and_then(|(w, t)| {
            let b = decode(w, map.word_order).ok()?;
            Some(RegisterBlock::of(w, &b, monotonic_ns().saturating_sub(*t) as f64 / 1e9))
        });
        (block, self.error.clone())
    }
}

/// Read the block at `addr` every `EVERY` into `out`, for as long as the runtime runs.
pub async fn run(addr: SocketAddr, map: RegisterMapConfig, out: Arc<Mutex<ReadBack>>) {
    let mut ctx = None;
    let mut tick = tokio::time::interval(EVERY);
    loop {
        tick.tick().await;
        if ctx.is_none() {
            match timeout(REQUEST_TIMEOUT, tokio::net::TcpStream::connect(addr)).await {
                Ok(Ok(s)) => ctx = Some(tcp::attach(s)),
                Ok(Err(e)) => {
                    out.lock().unwrap_or_else(|e| e.into_inner()).error = Some(format!("{addr}: {e}"));
                    continue;
                }
                Err(_) => {
                    out.lock().unwrap_or_else(|e| e.into_inner()).error = Some(format!("{addr}: connect timed out"));
                    continue;
                }
            }
        }
        let c = ctx.as_mut().expect("connected above");
        let got = timeout(REQUEST_TIMEOUT, c.read_holding_registers(map.base, BLOCK_LEN as u16)).await;
        let mut o = out.lock().unwrap_or_else(|e| e.into_inner());
        match got {
            Ok(Ok(Ok(words))) => {
                o.words = Some((words, monotonic_ns()));
                o.error = None;
            }
            // A refused or timed-out read leaves the connection out of step: drop it.
            Ok(Ok(Err(code))) => {
                o.error = Some(format!("{addr}: the PLC refused the read: {code:?}"));
                ctx = None;
            }
            Ok(Err(e)) => {
                o.error = Some(format!("{addr}: {e}"));
                ctx = None;
            }
            Err(_) => {
                o.error = Some(format!("{addr}: the read timed out"));
                ctx = None;
            }
        }
    }
}
