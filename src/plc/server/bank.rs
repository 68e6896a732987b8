//! The holding registers a Modbus server serves, and how it answers each
//! request: reads, the write functions (6, 16, 22, 23) within the bank's
//! [`WritePolicy`], exceptions for everything else. Every request runs under
//! one short-held lock over the words, so a read is one consistent snapshot.

use crate::plc::registers::{offset, RegisterMapConfig, BLOCK_LEN, DATA_LEN, MAP_VERSION};
use crate::rt::clock::monotonic_ns;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};
use tokio_modbus::prelude::{ExceptionCode, Request, Response};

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
        b.regs.get_mut().unwrap()[0] = MAP_VERSION;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plc::registers::{encode, BlockInput};
    use std::borrow::Cow;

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
}
