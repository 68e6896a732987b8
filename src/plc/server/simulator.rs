//! The built-in PLC for `tiltcam demo` and the tests: a [`PlcServer`] over a
//! bank that accepts writes anywhere, read back as the v1 block.

use super::{PlcServer, RegisterBank, WritePolicy};
use crate::plc::registers::{decode, DecodedBlock, RegisterMapConfig, BLOCK_LEN};
use crate::rt::clock::monotonic_ns;
use std::io;
use std::net::{SocketAddr, ToSocketAddrs};
use std::sync::Arc;
use std::time::Duration;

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
    pub fn decoded(&self) -> DecodedBlock {
        decode(&self.block(), self.map.word_order).expect("full block")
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
    use tokio_modbus::prelude::*;

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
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
}
