//! The PLC link against real peers nobody on the team wrote:
//! - a pymodbus 3.16 TCP server as the PLC (tests/peers/pymodbus_plc.py), which
//!   tiltcam's writer writes into and which decodes the v1 map on its own;
//! - mbpoll as the PLC's Modbus client, polling tiltcam's built-in server.
//!
//! Real sockets on 127.0.0.1 only; every wait is bounded. The peers are
//! installed by `tests/peers/setup-peers.sh`; without them these tests fail
//! (they never skip). `TILTCAM_PEER_PYTHON` overrides the Python interpreter.

mod support;

use serde_json::Value;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tiltcam::messages::AlarmCode;
use tiltcam::messages::{InvalidReason, Measurement, FRAME_KIND_KEYFRAME, FRAME_KIND_TRACKED};
use tiltcam::plc::registers::{
    self, offset, BlockInput, RegisterMapConfig, WordOrder, BLOCK_LEN, COMMAND_FORCE_KEYFRAME, COMMAND_RESULT_BUSY,
    COMMAND_RESULT_DONE, STATUS_KEYFRAME, STATUS_TRACKING, STATUS_VALID,
};
use tiltcam::plc::{
    LinkState, PlcClientConfig, PlcServer, PlcSimulator, PlcWriter, RegisterBank, WriterShared, WriterStats,
};
use tiltcam::rt::clock::monotonic_ns;
use tiltcam::rt::latest::Latest;

use support::pyplc::{free_port, wait_until, PyPlc, SETUP_HINT};

/// Alarm 60: shown from the start where the host refuses real-time (advisory:
/// the measurements are good), until the PLC acknowledges alarms.
const BEST_EFFORT: u16 = AlarmCode::RealtimeUnavailable as u16;

fn mbpoll() -> PathBuf {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .map(|d| d.join("mbpoll"))
        .find(|p| p.is_file())
        .unwrap_or_else(|| panic!("mbpoll not found in PATH: {SETUP_HINT}"))
}

fn u(v: &Value, k: &str) -> i64 {
    v[k].as_i64().unwrap_or_else(|| panic!("field {k} missing in {v}"))
}
fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("field {k} missing in {v}"))
}

/// The v1 table's own arithmetic, as the PLC programmer would write it.
fn centideg(x: f64) -> i64 {
    (x * 100.0).round().clamp(-32768.0, 32767.0) as i64
}
fn millideg(x: f64) -> i64 {
    (x * 1000.0).round().clamp(0.0, 65535.0) as i64
}

struct Running {
    src: Arc<Latest<Measurement>>,
    shared: Arc<WriterShared>,
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<WriterStats>,
}

impl Running {
    fn start(cfg: PlcClientConfig) -> Running {
        let src = Arc::new(Latest::new(Measurement::default()));
        let shared = WriterShared::new();
        let stop = Arc::new(AtomicBool::new(false));
        let handle = PlcWriter::spawn(cfg, src.clone(), shared.clone(), stop.clone()).unwrap();
        Running { src, shared, stop, handle }
    }
    fn finish(self) -> WriterStats {
        self.stop.store(true, Ordering::Release);
        self.handle.join().unwrap()
    }
}

fn test_cfg(addr: SocketAddr, map: RegisterMapConfig) -> PlcClientConfig {
    PlcClientConfig {
        // Generous: a loaded CI machine must not turn a slow reply into a
        // timeout in tests that count writes exactly.
        request_timeout: Duration::from_millis(1000),
        connect_timeout: Duration::from_millis(1000),
        backoff_min: Duration::from_millis(20),
        backoff_max: Duration::from_millis(200),
        max_quiet_period: Duration::from_millis(50),
        stale_after: Duration::from_secs(10),
        command_poll_interval: Some(Duration::from_millis(20)),
        map,
        ..PlcClientConfig::new(addr)
    }
}

fn meas(seq: u64, x: f64, y: f64, kind: u8, reason: Option<InvalidReason>) -> Measurement {
    Measurement {
        seq,
        t_capture_ns: monotonic_ns(),
        t_measured_ns: monotonic_ns(),
        tilt_x_deg: x,
        tilt_y_deg: y,
        sigma_x_deg: 0.0042,
        sigma_y_deg: 0.0117,
        inliers: (seq % 1000) as u16 + 3,
        valid: reason.is_none() as u8,
        invalid_reason: reason.map_or(0, |r| r.code()),
        kind,
        ..Default::default()
    }
}

/// Publishes each measurement, waits until pymodbus holds it, and checks
/// every field as Python decodes it.
fn run_sequence(plc: &mut PyPlc, map: RegisterMapConfig) {
    let w = Running::start(test_cfg(plc.addr(), map));
    let seqs = [
        meas(1001, 1.23, -0.45, FRAME_KIND_KEYFRAME, None),
        meas(1002, -5.678, -9.999, FRAME_KIND_TRACKED, None),
        meas(1003, 50.0, 50.0, FRAME_KIND_TRACKED, Some(InvalidReason::TooFewInliers)),
        meas((1u64 << 32) + 5, 0.005, -0.004, FRAME_KIND_KEYFRAME, None),
        meas(1006, 400.0, -0.0149, FRAME_KIND_TRACKED, None),
        meas(1007, 0.0, 0.0, FRAME_KIND_KEYFRAME, Some(InvalidReason::HighSigma)),
    ];
    let mut last_valid = seqs[0];
    let mut prev_hb: Option<(i64, i64)> = None;
    for mut m in seqs {
        // Stamped at publish, so e2e is publish -> write acknowledged by pymodbus.
        m.t_capture_ns = monotonic_ns();
        w.src.publish(m);
        if m.is_valid() {
            last_valid = m;
        }
        let mut d = Value::Null;
        wait_until(&format!("seq {} in pymodbus", m.seq), Duration::from_secs(10), || {
            d = plc.decoded(map.word_order, map.base);
            u(&d, "frame_seq") == (m.seq as u32) as i64
        });
        let shown = if m.is_valid() { m } else { last_valid };
        assert_eq!(u(&d, "map_version"), 1, "{d}");
        let st = u(&d, "status") as u16;
        assert_eq!(st & STATUS_VALID != 0, m.is_valid(), "{d}");
        let kind_bit = if m.kind == FRAME_KIND_KEYFRAME { STATUS_KEYFRAME } else { STATUS_TRACKING };
        assert_eq!(st & (STATUS_KEYFRAME | STATUS_TRACKING), kind_bit, "{d}");
        assert_eq!(u(&d, "alarm_code"), 0, "{d}");
        assert_eq!(u(&d, "tilt_x_centideg"), centideg(shown.tilt_x_deg), "{d}");
        assert_eq!(u(&d, "tilt_y_centideg"), centideg(shown.tilt_y_deg), "{d}");
        assert_eq!(f(&d, "tilt_x_real"), shown.tilt_x_deg as f32 as f64, "{d}");
        assert_eq!(f(&d, "tilt_y_real"), shown.tilt_y_deg as f32 as f64, "{d}");
        assert_eq!(u(&d, "sigma_x_millideg"), millideg(shown.sigma_x_deg), "{d}");
        assert_eq!(u(&d, "sigma_y_millideg"), millideg(shown.sigma_y_deg), "{d}");
        assert_eq!(u(&d, "invalid_reason"), m.invalid_reason as i64, "{d}");
        assert_eq!(u(&d, "inliers"), m.inliers as i64, "{d}");
        let lat = u(&d, "latency_us");
        assert!(lat > 0 && lat < 10_000_000, "latency_us {lat}");
        assert_eq!(d["reserved"], serde_json::json!([0, 0]));
        // Heartbeat moves with every write, and only with writes.
        let (hb, writes) = (u(&d, "heartbeat"), u(&d, "writes"));
        if let Some((hb0, w0)) = prev_hb {
            assert_eq!((hb - hb0).rem_euclid(65536), writes - w0, "heartbeat vs writes: {d}");
        }
        prev_hb = Some((hb, writes));
        // tiltcam's decoder reads the same thing.
        let (_, regs) = plc.dump();
        let ours = registers::decode(&regs[map.base as usize..map.base as usize + BLOCK_LEN], map.word_order).unwrap();
        if ours.heartbeat as i64 == hb {
            assert_eq!(ours.frame_seq as i64, u(&d, "frame_seq"));
            assert_eq!(ours.tilt_x_real as f64, f(&d, "tilt_x_real"));
            assert_eq!(ours.tilt_y_centideg as i64, u(&d, "tilt_y_centideg"));
            assert_eq!(ours.latency_us as i64, lat);
        }
    }
    let stats = w.finish();
    let d = plc.decoded(map.word_order, map.base);
    assert_eq!(u(&d, "status") as u16 & STATUS_VALID, 0, "orderly stop leaves valid clear: {d}");
    assert_eq!(u(&d, "heartbeat"), stats.written as i64 % 65536, "{d}");
    assert_eq!(stats.timeouts + stats.errors + stats.exceptions, 0, "{stats:?}");
    assert_eq!(stats.measurements_sent, 6);
    assert_eq!(stats.e2e_us.len(), 6);
    eprintln!(
        "{:?} base {}: {} writes, e2e publish->ack p50 {} us, max {} us",
        map.word_order,
        map.base,
        stats.written,
        stats.e2e_us.value_at_quantile(0.5),
        stats.e2e_us.max()
    );
}

#[test]
fn writer_into_pymodbus_plc_round_trips_every_field() {
    let mut plc = PyPlc::start(free_port());
    // Default map (base 0, ABCD as an S7 expects)...
    run_sequence(&mut plc, RegisterMapConfig::default());
    let (w_abcd, _) = plc.dump();
    // ...and a moved, word-swapped block in the same PLC.
    run_sequence(&mut plc, RegisterMapConfig { base: 30, word_order: WordOrder::Cdab, ..Default::default() });
    let (w_total, regs) = plc.dump();
    assert!(w_total > w_abcd);
    // The writer only ever writes its data words: 18..29 and 48.. untouched,
    // and so is the command word.
    assert!(regs[18..30].iter().all(|&x| x == 0), "{regs:?}");
    assert!(regs[48..].iter().all(|&x| x == 0), "{regs:?}");
}

#[test]
fn writer_command_handshake_with_pymodbus_plc() {
    let mut plc = PyPlc::start(free_port());
    let w = Running::start(test_cfg(plc.addr(), RegisterMapConfig::default()));
    wait_until("link up", Duration::from_secs(10), || w.shared.link_up());
    plc.set(offset::COMMAND, COMMAND_FORCE_KEYFRAME);
    let mut got = None;
    wait_until("command picked up", Duration::from_secs(10), || {
        got = w.shared.take_command();
        got.is_some()
    });
    assert_eq!(got, Some(COMMAND_FORCE_KEYFRAME));
    wait_until("result busy", Duration::from_secs(10), || plc.dump().1[21] == COMMAND_RESULT_BUSY);
    // Cyclic writes go on and leave the PLC's command word alone.
    let (w0, _) = plc.dump();
    wait_until("cyclic writes", Duration::from_secs(10), || plc.dump().0 >= w0 + 5);
    assert_eq!(plc.dump().1[20], COMMAND_FORCE_KEYFRAME);
    w.shared.complete_command(COMMAND_RESULT_DONE);
    wait_until("command cleared, result done", Duration::from_secs(10), || {
        let r = plc.dump().1;
        r[20] == 0 && r[21] == COMMAND_RESULT_DONE
    });
    let stats = w.finish();
    assert_eq!((stats.commands_received, stats.commands_completed), (1, 1));
}

#[test]
fn writer_survives_pymodbus_plc_going_away_and_coming_back() {
    let port = free_port();
    let mut plc = PyPlc::start(port);
    let w = Running::start(test_cfg(plc.addr(), RegisterMapConfig::default()));
    w.src.publish(meas(1, 0.5, 0.25, FRAME_KIND_KEYFRAME, None));
    wait_until("first write", Duration::from_secs(10), || u(&plc.decoded(WordOrder::Abcd, 0), "frame_seq") == 1);
    let before = w.shared.counters();
    assert_eq!(before.reconnects, 0);

    let t_kill = Instant::now();
    plc.kill();
    wait_until("writer notices the PLC is gone", Duration::from_secs(10), || w.shared.link_state() == LinkState::Down);
    let down_after = t_kill.elapsed();
    let written_down = w.shared.counters().written;

    // Keep publishing through the outage: the publisher never waits for the link.
    const N: u64 = 3000;
    let mut slow = 0u32;
    let mut worst = Duration::ZERO;
    for i in 0..N {
        let m = meas(10 + i, 0.01 * i as f64, -0.5, FRAME_KIND_TRACKED, None);
        let t = Instant::now();
        w.src.publish(m);
        let dt = t.elapsed();
        worst = worst.max(dt);
        if dt > Duration::from_millis(1) {
            slow += 1;
        }
        if i % 16 == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    let last_seq = 10 + N - 1;
    assert_eq!(w.src.version(), N + 1, "every publish call returned");
    assert!(slow as u64 <= N / 100, "{slow} of {N} publish calls took > 1 ms (worst {worst:?})");
    assert_eq!(w.shared.counters().written, written_down, "nothing can have been written while the PLC was gone");

    let mut plc = PyPlc::start(port);
    let back_after = wait_until("writes resume on the restarted PLC", Duration::from_secs(10), || {
        u(&plc.decoded(WordOrder::Abcd, 0), "frame_seq") == last_seq as i64
    });
    let d = plc.decoded(WordOrder::Abcd, 0);
    assert_eq!(u(&d, "tilt_x_centideg"), centideg(0.01 * (N - 1) as f64));
    assert!(u(&d, "status") as u16 & STATUS_VALID != 0);
    let after = w.shared.counters();
    assert!(after.reconnects > before.reconnects, "{before:?} -> {after:?}");
    assert!(after.written > before.written);
    let stats = w.finish();
    assert_eq!(stats.measurements_sent + stats.superseded, N + 1, "every measurement accounted for: {stats:?}");
    eprintln!(
        "outage noticed {down_after:?} after the kill; writes resumed {back_after:?} after the PLC was back \
         (backoff max 200 ms); publish worst {worst:?}, {slow} of {N} > 1 ms; stats {{ written {}, superseded {}, \
         errors {}, timeouts {}, connect_failures {}, reconnects {} }}",
        stats.written, stats.superseded, stats.errors, stats.timeouts, stats.connect_failures, stats.reconnects
    );
}

#[test]
fn writer_recovers_from_a_hung_pymodbus_plc() {
    let mut plc = PyPlc::start(free_port());
    let cfg = PlcClientConfig {
        request_timeout: Duration::from_millis(100),
        ..test_cfg(plc.addr(), RegisterMapConfig::default())
    };
    let w = Running::start(cfg);
    w.src.publish(meas(1, 1.0, 1.0, FRAME_KIND_KEYFRAME, None));
    wait_until("first write", Duration::from_secs(10), || u(&plc.decoded(WordOrder::Abcd, 0), "frame_seq") == 1);
    // The PLC stops answering for 1.5 s (its replies come late, on connections
    // the writer has already given up).
    plc.stall(1.5);
    let t_stall = Instant::now();
    w.src.publish(meas(2, 2.0, 2.0, FRAME_KIND_TRACKED, None));
    wait_until("a request timeout", Duration::from_secs(10), || w.shared.counters().timeouts >= 1);
    // While hung, the newest measurement keeps changing.
    for s in 3..=50 {
        w.src.publish(meas(s, s as f64 * 0.1, -(s as f64) * 0.1, FRAME_KIND_TRACKED, None));
        std::thread::sleep(Duration::from_millis(5));
    }
    wait_until("stall over", Duration::from_secs(10), || t_stall.elapsed() > Duration::from_millis(1600));
    wait_until("newest measurement lands after the stall", Duration::from_secs(10), || {
        u(&plc.decoded(WordOrder::Abcd, 0), "frame_seq") == 50
    });
    // Let late replies to abandoned requests drain; the block stays the newest one.
    std::thread::sleep(Duration::from_millis(300));
    let d = plc.decoded(WordOrder::Abcd, 0);
    assert_eq!(u(&d, "frame_seq"), 50, "{d}");
    assert_eq!(u(&d, "tilt_x_centideg"), 500, "{d}");
    assert_eq!(f(&d, "tilt_y_real"), -5.0f32 as f64, "{d}");
    let stats = w.finish();
    assert!(stats.timeouts >= 1 && stats.reconnects >= 1, "{stats:?}");
    eprintln!("hung PLC: {} timeouts, {} reconnects, {} writes", stats.timeouts, stats.reconnects, stats.written);
}

/// mbpoll's `[i]: <value>` lines (first value on each line).
fn mbpoll_values(args: &[&str], port: u16) -> Result<Vec<(u32, String)>, String> {
    let out = Command::new(mbpoll())
        .args(["-m", "tcp", "-a", "1", "-0", "-1", "-o", "2"])
        .args(args.iter().take_while(|a| **a != "--write"))
        .args(["127.0.0.1", "-p", &port.to_string()])
        .args(args.iter().skip_while(|a| **a != "--write").skip(1))
        .output()
        .expect("run mbpoll");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    if !out.status.success() {
        return Err(format!("mbpoll {args:?} failed ({}): {stderr}", out.status));
    }
    Ok(stdout
        .lines()
        .filter_map(|l| {
            let l = l.trim();
            let rest = l.strip_prefix('[')?;
            let (idx, val) = rest.split_once("]:")?;
            Some((idx.trim().parse().ok()?, val.split_whitespace().next()?.to_string()))
        })
        .collect())
}

fn as_u16s(v: &[(u32, String)]) -> Vec<u16> {
    v.iter().map(|(_, s)| s.parse::<u32>().unwrap_or_else(|_| panic!("mbpoll value {s:?}")) as u16).collect()
}

#[test]
fn mbpoll_polls_tiltcam_server_mode() {
    let map = RegisterMapConfig::default();
    let bank = Arc::new(RegisterBank::for_server_mode(&map));
    let server = PlcServer::start("127.0.0.1:0", bank.clone()).unwrap();
    assert!(server.local_addr().ip().is_loopback());
    let port = server.local_addr().port();
    let m = meas(77_000_123, -3.21, 8.765, FRAME_KIND_TRACKED, None);
    let mut block = [0u16; BLOCK_LEN];
    registers::encode(
        &BlockInput {
            measurement: m,
            heartbeat: 40_000,
            latency_us: 12_345,
            alarm_code: AlarmCode::RealtimeUnavailable.code(),
            ..Default::default()
        },
        &map,
        &mut block,
    );
    assert!(bank.store_block(map.base, &block));

    // The exact command line from the brief.
    let got = as_u16s(&mbpoll_values(&["-r", "0", "-c", "22", "-t", "4"], port).unwrap());
    assert_eq!(got, block.to_vec(), "mbpoll read != bank");
    assert_eq!(got[4] as i16, -321);
    // mbpoll's own big-endian float and int32 decoding agree with the map.
    let floats = mbpoll_values(&["-r", "6", "-c", "2", "-t", "4:float", "-B"], port).unwrap();
    assert_eq!(floats.len(), 2);
    let fx: f64 = floats[0].1.parse().unwrap();
    let fy: f64 = floats[1].1.parse().unwrap();
    assert!((fx - -3.21).abs() < 1e-5 && (fy - 8.765).abs() < 1e-5, "{floats:?}");
    let ints = mbpoll_values(&["-r", "12", "-c", "2", "-t", "4:int", "-B"], port).unwrap();
    assert_eq!(ints[0].1.parse::<i64>().unwrap(), 77_000_123);
    assert_eq!(ints[1].1.parse::<i64>().unwrap(), 12_345);

    // The PLC writes a command: it lands; tiltcam's next block update keeps it.
    assert_eq!(bank.writes_received(), 0);
    mbpoll_values(&["-r", "20", "-t", "4", "--write", "2"], port).unwrap();
    assert_eq!(bank.writes_received(), 1);
    assert_eq!(bank.get(20), Some(2));
    assert!(bank.store_block(map.base, &block));
    assert_eq!(as_u16s(&mbpoll_values(&["-r", "20", "-c", "1"], port).unwrap()), vec![2]);

    // Anything else is refused with an exception, and nothing changes.
    let e = mbpoll_values(&["-r", "4", "-t", "4", "--write", "1"], port).unwrap_err();
    assert!(e.to_lowercase().contains("illegal data address"), "{e}");
    let e = mbpoll_values(&["-r", "20", "-c", "5"], port).unwrap_err();
    assert!(e.to_lowercase().contains("illegal data address"), "{e}");
    let e = mbpoll_values(&["-r", "0", "-c", "1", "-t", "0"], port).unwrap_err();
    assert!(e.to_lowercase().contains("illegal function"), "{e}");
    assert_eq!(bank.block(map.base).unwrap()[4], block[4]);
    assert_eq!(bank.writes_received(), 1);
    server.stop();
}

#[test]
fn mbpoll_reads_the_demo_simulator_fed_by_the_writer() {
    let sim = PlcSimulator::start("127.0.0.1:0").unwrap();
    let port = sim.local_addr().port();
    let w = Running::start(PlcClientConfig {
        max_quiet_period: Duration::from_secs(5),
        ..test_cfg(sim.local_addr(), RegisterMapConfig::default())
    });
    let m = meas(4242, 0.37, -2.5, FRAME_KIND_KEYFRAME, None);
    w.src.publish(m);
    wait_until("seq 4242 in the simulator", Duration::from_secs(10), || sim.decoded().frame_seq == 4242);
    // With a long quiet period and no new measurement, the block is still.
    let block = sim.block();
    let writes = sim.writes_received();
    let got = as_u16s(&mbpoll_values(&["-r", "0", "-c", "22", "-t", "4"], port).unwrap());
    if sim.writes_received() == writes {
        assert_eq!(got, block.to_vec());
    }
    let d = registers::decode(&got, WordOrder::Abcd).unwrap();
    assert_eq!(d.frame_seq, 4242);
    assert_eq!((d.tilt_x_centideg, d.tilt_y_centideg), (37, -250));
    assert_eq!((d.tilt_x_real, d.tilt_y_real), (0.37f32, -2.5f32));
    assert!(d.valid());
    assert!(sim.last_write_age().unwrap() < Duration::from_secs(10));
    let stats = w.finish();
    assert_eq!(sim.writes_received(), stats.written);
    sim.stop();
}

/// Server mode end to end: tiltcam publishes into its own Modbus server and
/// mbpoll, as the PLC's MB_CLIENT, reads what was measured and sends a command.
#[test]
fn server_mode_serves_measurements_and_commands_to_mbpoll() {
    use tiltcam::plc::serve::{ServeConfig, ServerMode};
    use tiltcam::plc::server::PlcServerConfig;
    let latest = Arc::new(Latest::new(Measurement::default()));
    let shared = WriterShared::new();
    let cfg = ServeConfig {
        stale_after: Duration::from_secs(30),
        ..ServeConfig::new(PlcServerConfig { bind: "127.0.0.1:0".into(), ..Default::default() })
    };
    let serve = ServerMode::start(cfg, latest.clone(), shared.clone()).unwrap();
    let port = serve.local_addr().port();
    let m = Measurement {
        seq: 4242,
        t_capture_ns: monotonic_ns(),
        tilt_x_deg: -3.21,
        tilt_y_deg: 7.5,
        sigma_x_deg: 0.004,
        sigma_y_deg: 0.005,
        inliers: 180,
        valid: 1,
        kind: FRAME_KIND_KEYFRAME,
        ..Default::default()
    };
    latest.publish(m);
    wait_until("the block is served", Duration::from_secs(5), || {
        mbpoll_values(&["-r", "0", "-c", "22", "-t", "4"], port)
            .map(|v| as_u16s(&v)[12..14] == [0, 4242])
            .unwrap_or(false)
    });
    let words = as_u16s(&mbpoll_values(&["-r", "0", "-c", "22", "-t", "4"], port).unwrap());
    let b = tiltcam::plc::registers::decode(&words, tiltcam::plc::registers::WordOrder::Abcd).unwrap();
    assert!(b.valid());
    assert_eq!((b.tilt_x_centideg, b.tilt_y_centideg, b.inliers, b.frame_seq), (-321, 750, 180, 4242));
    assert!((b.tilt_x_real as f64 + 3.21).abs() < 1e-5 && (b.tilt_y_real as f64 - 7.5).abs() < 1e-5);
    // The heartbeat keeps moving without new measurements (quiet-period refresh).
    let hb0 = b.heartbeat;
    std::thread::sleep(Duration::from_millis(300));
    let hb1 = as_u16s(&mbpoll_values(&["-r", "3", "-c", "1", "-t", "4"], port).unwrap())[0];
    assert!(hb1.wrapping_sub(hb0) >= 2, "heartbeat {hb0} -> {hb1}");
    // The PLC writes command 3 (force keyframe): the application gets it once, BUSY meanwhile, DONE after.
    mbpoll_values(&["-r", "20", "-t", "4", "--write", "3"], port).unwrap();
    wait_until("the command reaches the application", Duration::from_secs(5), || shared.take_command() == Some(3));
    assert_eq!(
        as_u16s(&mbpoll_values(&["-r", "21", "-c", "1", "-t", "4"], port).unwrap())[0],
        3,
        "command_result BUSY"
    );
    shared.complete_command(1);
    wait_until("the command word is cleared", Duration::from_secs(5), || {
        mbpoll_values(&["-r", "20", "-c", "2", "-t", "4"], port).map(|v| as_u16s(&v) == [0, 1]).unwrap_or(false)
    });
    // Writing anything but the command word is refused.
    assert!(mbpoll_values(&["-r", "4", "-t", "4", "--write", "1"], port).is_err());
    let st = serve.stop();
    assert!(st.blocks >= 3 && st.commands == 1, "{st:?}");
}

#[test]
fn server_mode_enforces_its_allowlist_connection_limit_and_idle_timeout() {
    use std::io::Read;
    use tiltcam::plc::serve::{ServeConfig, ServerMode};
    use tiltcam::plc::server::PlcServerConfig;
    let latest = Arc::new(Latest::new(Measurement::default()));
    // Only 127.0.0.2 may connect: mbpoll from 127.0.0.1 is refused.
    let only_other =
        PlcServerConfig { bind: "127.0.0.1:0".into(), allow: vec!["127.0.0.2".parse().unwrap()], ..Default::default() };
    let serve = ServerMode::start(ServeConfig::new(only_other), latest.clone(), WriterShared::new()).unwrap();
    assert!(mbpoll_values(&["-r", "0", "-c", "1", "-t", "4"], serve.local_addr().port()).is_err());
    assert!(serve.server().refused_connections() >= 1);
    serve.stop();
    // One connection at most, idle ones closed after 300 ms.
    let limited =
        PlcServerConfig { bind: "127.0.0.1:0".into(), max_connections: 1, idle_timeout_ms: 300, ..Default::default() };
    let serve = ServerMode::start(ServeConfig::new(limited), latest, WriterShared::new()).unwrap();
    let port = serve.local_addr().port();
    // A connection left open takes the only slot; the PLC's read closes it and is served.
    let mut zombie = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    wait_until("the idle connection is counted", Duration::from_secs(5), || serve.server().active_connections() == 1);
    assert!(mbpoll_values(&["-r", "0", "-c", "1", "-t", "4"], port).is_ok(), "the PLC gets in at the limit");
    zombie.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    assert_eq!(zombie.read(&mut [0u8; 8]).unwrap_or(0), 0, "the idle connection made room");
    assert_eq!(serve.server().evicted_connections(), 1);
    // With room to spare, an idle connection is closed after the idle timeout.
    wait_until("the slot is free again", Duration::from_secs(5), || serve.server().active_connections() == 0);
    let mut idle = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    idle.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let t0 = Instant::now();
    let n = idle.read(&mut [0u8; 8]).unwrap_or(0);
    assert_eq!(n, 0, "the idle connection is closed by the server");
    assert!(t0.elapsed() < Duration::from_secs(4));
    wait_until("the slot is free again", Duration::from_secs(5), || serve.server().active_connections() == 0);
    assert!(mbpoll_values(&["-r", "0", "-c", "1", "-t", "4"], port).is_ok());
    serve.stop();
}

/// 64 connections opened and left idle ("zombies", as S7 plants know them)
/// against server mode's default limit of 4: the PLC's next read, by mbpoll,
/// is served; each zombie beyond the limit closed the one idle longest.
#[test]
fn the_plc_gets_in_past_64_idle_connections() {
    use tiltcam::plc::serve::{ServeConfig, ServerMode};
    use tiltcam::plc::server::PlcServerConfig;
    let latest = Arc::new(Latest::new(Measurement::default()));
    let cfg = PlcServerConfig { bind: "127.0.0.1:0".into(), ..Default::default() };
    let limit = cfg.max_connections as u64;
    let serve = ServerMode::start(ServeConfig::new(cfg), latest, WriterShared::new()).unwrap();
    let port = serve.local_addr().port();
    let mut zombies = Vec::new();
    for _ in 0..64 {
        zombies.push(std::net::TcpStream::connect(("127.0.0.1", port)).unwrap());
    }
    wait_until("64 connections accepted", Duration::from_secs(5), || serve.server().connections() == 64);
    wait_until("all but the limit evicted", Duration::from_secs(5), || serve.server().active_connections() == limit);
    let t0 = Instant::now();
    let read = mbpoll_values(&["-r", "0", "-c", "1", "-t", "4"], port);
    eprintln!(
        "mbpoll's read past 64 idle connections took {} ms (mbpoll's own start included)",
        t0.elapsed().as_millis()
    );
    assert_eq!(read.map(|v| v.len()), Ok(1), "the PLC's read is served");
    assert_eq!(serve.server().evicted_connections(), 64 + 1 - limit);
    assert_eq!(serve.server().refused_connections(), 0);
    drop(zombies);
    serve.stop();
}

/// Appliances run one at a time: two real-time pipelines on the same two cores would measure each other.
static APPLIANCE: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The appliance (demo config) on its own thread, with faults injected; its summary when done.
fn appliance_with_faults(
    name: &str,
    plan: &str,
    seconds: f64,
    adjust: impl FnOnce(&mut tiltcam::app::config::AppConfig, &mut tiltcam::app::appliance::RunOptions),
) -> std::thread::JoinHandle<tiltcam::pipeline::ApplianceReport> {
    use tiltcam::app::appliance::{run_appliance, RunOptions};
    let mut cfg =
        tiltcam::app::config::AppConfig::parse(tiltcam::app::DEMO_CONFIG, std::path::Path::new("demo.toml")).unwrap();
    let plan = tiltcam::faults::FaultPlan {
        count: Some(plan.split(',').count()),
        ..tiltcam::faults::FaultPlan::parse(plan, 2.5, 0.8).unwrap()
    };
    let mut opts = RunOptions {
        seconds: Some(seconds),
        instance: Some(format!("peer-{name}-{}", std::process::id())),
        faults: Some(plan),
        ..Default::default()
    };
    adjust(&mut cfg, &mut opts);
    std::thread::spawn(move || run_appliance(&cfg, &opts).unwrap())
}

fn assert_faults_shown_in_time(run: &tiltcam::pipeline::ApplianceReport) {
    let (s, report) = (&run.summary, run.faults.as_ref().expect("a fault report"));
    report.print();
    assert!(s.frames.balanced(), "{:?}", s.frames);
    assert_eq!(s.valid_but_wrong, 0);
    for r in &report.faults {
        let p = r.visible_after_periods.unwrap_or_else(|| panic!("{} never showed: {r:?}", r.fault.name()));
        assert!(p <= 2.0 && r.ok, "{} shown after {p:.2} periods: {r:?}", r.fault.name());
    }
    assert!(report.injected >= 1 && report.all_passed(), "passed {}/{}", report.passed, report.injected);
}

/// Client mode against the pymodbus PLC: camera and stage faults show in the
/// PLC's own registers (read back over Modbus by the observer) within two
/// frame periods; then the PLC is killed for 2 s and started again on the
/// same port, and the writes resume within 1 s of its return.
#[test]
fn injected_faults_reach_the_pymodbus_plc_and_writes_resume_after_it_returns() {
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let port = free_port();
    let plc = PyPlc::start(port);
    let addr = plc.addr();
    // Faults at 1.25, 3.75 and 6.25 s; the PLC goes away at 9 s, back at 11 s.
    let run = appliance_with_faults("pymodbus", "camera_stall,black_frames,stage_stall", 14.0, |_, o| {
        o.plc_override = Some(addr)
    });
    std::thread::sleep(Duration::from_secs(9));
    plc.kill();
    std::thread::sleep(Duration::from_secs(2));
    let mut plc = PyPlc::start(port);
    let resumed =
        wait_until("the writer's first block in the restarted PLC", Duration::from_secs(5), || plc.dump().0 > 0);
    eprintln!("writes resumed {} ms after the pymodbus PLC came back", resumed.as_millis());
    assert!(resumed <= Duration::from_secs(1), "writes resumed only after {resumed:?}");
    let s = run.join().unwrap();
    assert_faults_shown_in_time(&s);
    let p = s.summary.plc.as_ref().unwrap();
    assert!(p.reconnects >= 1, "{p:?}");
}

/// Server mode: the appliance serves the registers and mbpoll, as the PLC's
/// MB_CLIENT, polls them during a camera stall: it reads the alarm code and
/// the valid bit cleared, and healthy values again afterwards.
#[test]
fn mbpoll_sees_the_camera_stall_alarm_in_server_mode() {
    let port = free_port();
    let serve: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    // One camera stall at 1.25 s for 0.8 s; the observer reads the server too.
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let run = appliance_with_faults("serve", "camera_stall", 4.0, |c, o| {
        c.plc.mode = tiltcam::app::config::PlcMode::Off;
        o.serve = Some(serve);
    });
    let mut saw_alarm = false;
    let mut healthy_after = false;
    while !run.is_finished() {
        if let Ok(v) = mbpoll_values(&["-r", "0", "-c", "4", "-t", "4"], port) {
            let w = as_u16s(&v);
            let (status, alarm) = (w[1], w[2]);
            if alarm == AlarmCode::CameraStalled.code() && status & STATUS_VALID == 0 {
                saw_alarm = true;
            } else if saw_alarm && (alarm == 0 || alarm == BEST_EFFORT) && status & STATUS_VALID != 0 {
                healthy_after = true;
            }
        }
        std::thread::sleep(Duration::from_millis(40));
    }
    let s = run.join().unwrap();
    assert!(saw_alarm, "mbpoll never read alarm {} with valid clear", AlarmCode::CameraStalled.code());
    assert!(healthy_after, "mbpoll never read healthy values after the stall");
    assert_faults_shown_in_time(&s);
}

/// PLC command 1 (re-reference) through the pymodbus PLC's own command word:
/// BUSY, then DONE, and the platform (held at 2.0° / -1.5°) reads ≈ 0 from
/// then on, valid throughout. Asked again while the camera sends black
/// frames (nothing can be measured), it is refused with alarm 43, which
/// stays (the measurements valid again, against the level taught first)
/// until the PLC acknowledges alarms (command 2).
#[test]
fn plc_command_re_references_and_a_failed_one_raises_alarm_43_until_acknowledged() {
    use tiltcam::app::appliance::{run_appliance, RunOptions};
    use tiltcam::plc::registers::{COMMAND_ACK_ALARMS, COMMAND_RESULT_REFUSED, COMMAND_RE_REFERENCE};
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let mut plc = PyPlc::start(free_port());
    let mut cfg =
        tiltcam::app::config::AppConfig::parse(tiltcam::app::DEMO_CONFIG, std::path::Path::new("demo.toml")).unwrap();
    cfg.source.profile = "constant:2.0,-1.5".into();
    // Black frames from 6 s to 9 s of the run.
    let plan = tiltcam::faults::FaultPlan {
        count: Some(1),
        ..tiltcam::faults::FaultPlan::parse("black_frames", 12.0, 3.0).unwrap()
    };
    let opts = RunOptions {
        seconds: Some(13.0),
        instance: Some(format!("peer-reref-{}", std::process::id())),
        plc_override: Some(plc.addr()),
        faults: Some(plan),
        ..Default::default()
    };
    let t0 = Instant::now();
    let run = std::thread::spawn(move || run_appliance(&cfg, &opts).unwrap());
    let order = WordOrder::Abcd;
    let reads = |plc: &mut PyPlc, x: f64, y: f64, tol: f64| {
        let d = plc.decoded(order, 0);
        u(&d, "status") as u16 & STATUS_VALID != 0
            && (f(&d, "tilt_x_real") - x).abs() < tol
            && (f(&d, "tilt_y_real") - y).abs() < tol
    };
    wait_until("the PLC reads the tilted platform", Duration::from_secs(5), || reads(&mut plc, 2.0, -1.5, 0.1));

    plc.set(offset::COMMAND, COMMAND_RE_REFERENCE);
    let mut saw_busy = false;
    wait_until("re-reference DONE", Duration::from_secs(4), || {
        let r = plc.dump().1;
        saw_busy |= r[21] == COMMAND_RESULT_BUSY;
        r[20] == 0 && r[21] == COMMAND_RESULT_DONE
    });
    eprintln!("re-reference done {:.2} s into the run (BUSY seen: {saw_busy})", t0.elapsed().as_secs_f64());
    wait_until("the PLC reads the new level", Duration::from_secs(3), || reads(&mut plc, 0.0, 0.0, 0.06));
    assert!(matches!(u(&plc.decoded(order, 0), "alarm_code") as u16, 0 | BEST_EFFORT));

    // Into the black frames (the PLC reads invalid, no features): the second re-reference cannot measure anything.
    wait_until("the black frames", Duration::from_secs(10), || {
        let d = plc.decoded(order, 0);
        u(&d, "status") as u16 & STATUS_VALID == 0 && u(&d, "invalid_reason") == InvalidReason::NoFeatures.code() as i64
    });
    eprintln!("black frames seen {:.2} s into the test", t0.elapsed().as_secs_f64());
    plc.set(offset::COMMAND, COMMAND_RE_REFERENCE);
    wait_until("re-reference REFUSED", Duration::from_secs(5), || {
        let r = plc.dump().1;
        r[20] == 0 && r[21] == COMMAND_RESULT_REFUSED
    });
    wait_until("alarm 43", Duration::from_secs(1), || {
        u(&plc.decoded(order, 0), "alarm_code") == AlarmCode::ReReferenceFailed.code() as i64
    });
    // The frames clear: valid again against the first taught level, the alarm stays.
    wait_until("valid after the black frames", Duration::from_secs(6), || reads(&mut plc, 0.0, 0.0, 0.06));
    assert_eq!(
        u(&plc.decoded(order, 0), "alarm_code"),
        AlarmCode::ReReferenceFailed.code() as i64,
        "alarm 43 is latched"
    );
    plc.set(offset::COMMAND, COMMAND_ACK_ALARMS);
    wait_until("alarms acknowledged", Duration::from_secs(3), || {
        let d = plc.decoded(order, 0);
        u(&d, "alarm_code") == 0 && plc.dump().1[21] == COMMAND_RESULT_DONE
    });

    let run = run.join().unwrap();
    let s = &run.summary;
    assert!(s.frames.balanced(), "{:?}", s.frames);
    assert_eq!(s.valid_but_wrong, 0);
    let oks: Vec<bool> = s.rereferences.iter().map(|r| r.ok).collect();
    assert_eq!(oks, [true, false], "{:?}", s.rereferences);
    assert!(s.rereferences[1].message.contains("cannot be measured"), "{}", s.rereferences[1].message);
    assert!(s.rereferences.iter().all(|r| r.asked_by == "plc"));
}
