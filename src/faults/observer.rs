//! The register observer: what the PLC sees, read the way a PLC program
//! would — over Modbus TCP, from the PLC's holding registers (client mode)
//! or from tiltcam's server (server mode) — every few milliseconds, on its
//! own connection and thread. It keeps every change of the block (valid bit,
//! alarm, reason, heartbeat, frame number) with the time it was seen.

use crate::plc::registers::{decode, RegisterMapConfig, BLOCK_LEN};
use crate::rt::clock::monotonic_ns;
use serde::Serialize;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;
use tokio::time::timeout;
use tokio_modbus::prelude::*;

/// One change of the block as the observer saw it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Seen {
    pub t_ns: u64,
    /// false: the registers could not be read (the PLC is away).
    pub reachable: bool,
    pub valid: bool,
    pub alarm: u16,
    /// The whole status word (offset 1).
    pub status: u16,
    pub reason: u16,
    pub heartbeat: u16,
    pub frame_seq: u32,
}

impl Seen {
    /// Does this block tell the PLC something is wrong with the measurement?
    /// (An advisory alarm, e.g. running best-effort, does not.)
    pub fn shows_fault(&self) -> bool {
        self.reachable && (!self.valid || (self.alarm != 0 && !self.advisory()))
    }
    /// A valid measurement and no alarm but an advisory one.
    pub fn healthy(&self) -> bool {
        self.reachable && self.valid && (self.alarm == 0 || self.advisory())
    }
    fn advisory(&self) -> bool {
        crate::messages::AlarmCode::from_code(self.alarm).is_some_and(|a| a.is_advisory())
    }
}

/// Room for a run's record of `per_frame` entries a frame: all of a bounded
/// run's taken at its start, so the record never regrows under mlockall (a
/// regrowth there shows as a step in resident memory). Unbounded runs start
/// with room for ten minutes at 30 fps and grow.
pub fn record_room(seconds: Option<f64>, frame_period_ns: u64, per_frame: f64) -> usize {
    let fps = 1e9 / frame_period_ns.max(1) as f64;
    let frames = seconds.unwrap_or(600.0).max(1.0) * fps.max(30.0);
    // A few extra minutes: the run's end, its start-up and the faults' alarms.
    ((frames + 180.0 * fps) * per_frame).min(1e8) as usize
}

pub struct Observer {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<Vec<Seen>>,
}

impl Observer {
    /// Poll the block at `map.base` on `addr` every `every`, with room for
    /// `room` changes (see [`record_room`]) taken at the start.
    pub fn spawn(addr: SocketAddr, map: RegisterMapConfig, every: Duration, room: usize) -> std::io::Result<Observer> {
        let stop = Arc::new(AtomicBool::new(false));
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let st = stop.clone();
        let thread = std::thread::Builder::new().name("register-observer".into()).spawn(move || {
            // Like a PLC's scan, its timing must not depend on the host's load.
            crate::rt::thread::prefer_realtime("register-observer", crate::plc::server::SERVER_PRIORITY);
            rt.block_on(observe(addr, map, every, st, room))
        })?;
        Ok(Observer { stop, thread })
    }

    /// Stop and hand over what was seen, in time order.
    pub fn finish(self) -> Vec<Seen> {
        self.stop.store(true, Ordering::SeqCst);
        self.thread.join().unwrap_or_default()
    }
}

async fn observe(
    addr: SocketAddr,
    map: RegisterMapConfig,
    every: Duration,
    stop: Arc<AtomicBool>,
    room: usize,
) -> Vec<Seen> {
    let mut seen: Vec<Seen> = Vec::with_capacity(room);
    let mut ctx: Option<client::Context> = None;
    let request_timeout = Duration::from_millis(100);
    while !stop.load(Ordering::Relaxed) {
        if ctx.is_none() {
            match timeout(Duration::from_millis(200), tokio::net::TcpStream::connect(addr)).await {
                Ok(Ok(s)) => {
                    let _ = s.set_nodelay(true);
                    ctx = Some(tcp::attach(s));
                }
                _ => {
                    note_unreachable(&mut seen);
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    continue;
                }
            }
        }
        let c = ctx.as_mut().expect("connected above");
        match timeout(request_timeout, c.read_holding_registers(map.base, BLOCK_LEN as u16)).await {
            Ok(Ok(Ok(words))) => {
                if let Ok(b) = decode(&words, map.word_order) {
                    let s = Seen {
                        t_ns: monotonic_ns(),
                        reachable: true,
                        valid: b.valid(),
                        alarm: b.alarm_code,
                        status: b.status,
                        reason: b.invalid_reason,
                        heartbeat: b.heartbeat,
                        frame_seq: b.frame_seq,
                    };
                    let changed = seen.last().is_none_or(|l| {
                        (l.reachable, l.status, l.alarm, l.reason, l.heartbeat, l.frame_seq)
                            != (s.reachable, s.status, s.alarm, s.reason, s.heartbeat, s.frame_seq)
                    });
                    if changed {
                        seen.push(s);
                    }
                }
            }
            // A refused or timed-out read leaves the context out of step: drop it.
            _ => {
                ctx = None;
                note_unreachable(&mut seen);
            }
        }
        tokio::time::sleep(every).await;
    }
    seen
}

fn note_unreachable(seen: &mut Vec<Seen>) {
    if seen.last().is_none_or(|l| l.reachable) {
        seen.push(Seen {
            t_ns: monotonic_ns(),
            reachable: false,
            valid: false,
            alarm: 0,
            status: 0,
            reason: 0,
            heartbeat: 0,
            frame_seq: 0,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plc::registers::{encode, BlockInput};
    use crate::plc::server::PlcSimulator;

    #[test]
    fn the_observer_sees_each_change_of_the_block_and_the_plc_going_away() {
        let sim = PlcSimulator::start("127.0.0.1:0").unwrap();
        let addr = sim.local_addr();
        let obs = Observer::spawn(addr, RegisterMapConfig::default(), Duration::from_millis(2), 1024).unwrap();
        let mut words = [0u16; BLOCK_LEN];
        let mut put = |hb: u16, valid: bool, alarm: u16| {
            let mut m = crate::messages::Measurement {
                seq: hb as u64,
                valid: valid as u8,
                t_capture_ns: 1,
                ..Default::default()
            };
            m.invalid_reason = if valid { 0 } else { 8 };
            encode(
                &BlockInput {
                    measurement: m,
                    last_valid: None,
                    heartbeat: hb,
                    extra_status: 0,
                    alarm_code: alarm,
                    latency_us: 0,
                    command_result: 0,
                },
                &RegisterMapConfig::default(),
                &mut words,
            );
            sim.bank().store_data(0, &words);
            std::thread::sleep(Duration::from_millis(60));
        };
        put(1, true, 0);
        put(2, false, 10);
        put(3, true, 0);
        sim.stop();
        std::thread::sleep(Duration::from_millis(100));
        let seen = obs.finish();
        let hb: Vec<u16> = seen.iter().filter(|s| s.reachable).map(|s| s.heartbeat).collect();
        assert!(hb.ends_with(&[1, 2, 3]), "{seen:?}");
        let fault = seen.iter().find(|s| s.heartbeat == 2).unwrap();
        assert!(fault.shows_fault() && fault.alarm == 10 && !fault.valid);
        assert!(seen.iter().find(|s| s.heartbeat == 3).unwrap().healthy());
        assert!(!seen.last().unwrap().reachable, "the simulator stopped: {:?}", seen.last());
    }
}
