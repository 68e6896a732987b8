//! Fuzzed parsers (issue 17 item 7): every reader of outside input, fed
//! mutations of a valid input and arbitrary bytes, never panics or hangs and
//! refuses a bad input with an error that names the file (and, where the
//! input has them, the line or field).
//!
//! 500 cases per property here; `PROPTEST_CASES=10000 cargo test --release
//! --test fuzz_parsers` (bench/fuzz.sh) for the bench.

use proptest::prelude::*;
use proptest::test_runner::Config;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;
use tiltcam::app::config::AppConfig;
use tiltcam::camera::files::{camera_yaml_string, parse_camera_yaml, ros_camera_info_string};
use tiltcam::camera::CameraModel;
use tiltcam::dataset::truth::{parse_truth_csv, truth_csv_string, TruthRow};
use tiltcam::geometry::tilt::Tilt;
use tiltcam::plc::server::PlcSimulator;
use tiltcam::reference::file::{crc32, from_bytes, to_bytes, KeyframeFile};
use tiltcam::supervisor::control::{self, ControlRequest, ControlSocket};

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(500)
}

fn config() -> Config {
    Config { cases: cases(), failure_persistence: None, ..Config::default() }
}

/// One change to a text: a line dropped, a line's value replaced, text
/// inserted, the text cut short.
#[derive(Debug, Clone)]
enum Edit {
    DropLine(usize),
    ReplaceValue(usize, String),
    Insert(usize, String),
    Truncate(usize),
}

fn junk() -> impl Strategy<Value = String> {
    prop_oneof![
        Just(String::new()),
        "-?[0-9]{1,40}(\\.[0-9]{0,20})?(e-?[0-9]{1,4})?",
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-1".to_string()),
        Just("18446744073709551616".to_string()),
        Just("[".to_string()),
        Just("\"".to_string()),
        Just("true".to_string()),
        "\"[ -~]{0,20}\"",
        "\\[[0-9., ]{0,30}\\]",
        "[ -~]{0,40}",
        any::<String>(),
    ]
}

fn edits() -> impl Strategy<Value = Vec<Edit>> {
    let edit = prop_oneof![
        any::<usize>().prop_map(Edit::DropLine),
        (any::<usize>(), junk()).prop_map(|(i, s)| Edit::ReplaceValue(i, s)),
        (any::<usize>(), junk()).prop_map(|(i, s)| Edit::Insert(i, s)),
        any::<usize>().prop_map(Edit::Truncate),
    ];
    proptest::collection::vec(edit, 1..4)
}

/// `text` with `edits` applied (a value is what follows the line's first
/// `=` or `:`, or a comma-separated field of a CSV line).
fn apply(text: &str, edits: &[Edit]) -> String {
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    for e in edits {
        if lines.is_empty() {
            break;
        }
        let n = lines.len();
        match e {
            Edit::DropLine(i) => {
                lines.remove(i % n);
            }
            Edit::ReplaceValue(i, v) => {
                let l = &mut lines[i % n];
                *l = match l.find(['=', ':']) {
                    Some(at) => format!("{} {v}", &l[..=at]),
                    None => {
                        let mut f: Vec<&str> = l.split(',').collect();
                        let k = i / n % f.len();
                        f[k] = v;
                        f.join(",")
                    }
                };
            }
            Edit::Insert(i, v) => lines.insert(i % (n + 1), v.clone()),
            Edit::Truncate(i) => {
                let joined = lines.join("\n");
                let mut at = i % (joined.len() + 1);
                while !joined.is_char_boundary(at) {
                    at -= 1;
                }
                lines = joined[..at].lines().map(String::from).collect();
            }
        }
    }
    lines.join("\n") + "\n"
}

/// A refusal names the file first; `context` is shown on failure.
fn names_file(err: &str, file: &str, context: &str) -> Result<(), TestCaseError> {
    prop_assert!(
        err.starts_with(file),
        "the error does not start with the file name {file:?}: {err}\ninput:\n{context}"
    );
    prop_assert!(err.len() > file.len() + 3, "the error says nothing but the file: {err}");
    Ok(())
}

fn rt_configs() -> [(&'static str, String); 2] {
    let read = |f: &str| std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(f)).unwrap();
    [("demo.toml", read("rt-config/demo.toml")), ("plant-cell.toml", read("rt-config/plant-cell.toml"))]
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn rt_config_toml(which in 0usize..2, e in edits()) {
        let (name, text) = &rt_configs()[which];
        let t = apply(text, &e);
        if let Err(err) = AppConfig::parse(&t, Path::new(name)) {
            let msg = format!("{err:#}");
            names_file(&msg, name, &t)?;
        }
    }

    /// The register map section (`[plc.client.map]`, `[plc.server]`'s map) with arbitrary values.
    #[test]
    fn register_map_toml(base in junk(), order in junk(), version in junk(), extra in "[a-z_]{0,8}") {
        for section in ["[plc.client.map]", "[plc.server.map]"] {
            let t = format!(
                "[plc]\nmode = \"client\"\n[plc.client]\naddr = \"127.0.0.1:1502\"\n[plc.server]\nbind = \"127.0.0.1:1503\"\n{section}\nbase = {base}\nword_order = {order}\nversion = {version}\n{extra} = 1\n"
            );
            if let Err(err) = AppConfig::parse(&t, Path::new("map.toml")) {
                names_file(&format!("{err:#}"), "map.toml", &t)?;
            }
        }
    }

    #[test]
    fn camera_yaml_and_ros_camera_info(ros in any::<bool>(), e in edits()) {
        let cam = CameraModel::study();
        let text = if ros { ros_camera_info_string(&cam, "cam").unwrap() } else { camera_yaml_string(&cam).unwrap() };
        let t = apply(&text, &e);
        if let Err(err) = parse_camera_yaml(&t, "camera.yaml") {
            names_file(&err.to_string(), "camera.yaml", &t)?;
        }
    }

    #[test]
    fn camera_yaml_arbitrary_text(t in any::<String>()) {
        if let Err(err) = parse_camera_yaml(&t, "camera.yaml") {
            names_file(&err.to_string(), "camera.yaml", &t)?;
        }
    }

    #[test]
    fn truth_csv(e in edits()) {
        let rows: Vec<TruthRow> = (0..4)
            .map(|i| TruthRow::new(format!("img_{i:04}.png"), Tilt { tilt_x_deg: i as f64 * 0.5, tilt_y_deg: -1.25, yaw_deg: 0.1 }))
            .collect();
        let t = apply(&truth_csv_string(&rows), &e);
        if let Err(err) = parse_truth_csv(&t, "truth.csv") {
            let msg = err.to_string();
            names_file(&msg, "truth.csv", &t)?;
        }
    }

    #[test]
    fn truth_csv_arbitrary_text(t in any::<String>()) {
        if let Err(err) = parse_truth_csv(&t, "truth.csv") {
            names_file(&err.to_string(), "truth.csv", &t)?;
        }
    }

    /// A reference file with bytes changed, cut, or a count field set to
    /// anything; `fix_crc` recomputes the checksum so the parse goes past it.
    #[test]
    fn reference_tkf(
        changes in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        field in proptest::option::of((0usize..24, any::<u32>())),
        cut in proptest::option::of(any::<usize>()),
        fix_crc in any::<bool>(),
    ) {
        let mut b = valid_tkf().clone();
        let body = b.len() - 4;
        for (at, v) in &changes {
            b[at % body] = *v;
        }
        if let Some((k, v)) = field {
            // One of the header's first u32 fields (version, header size, …) or a later word.
            let at = (8 + 4 * k).min(body - 4);
            b[at..at + 4].copy_from_slice(&v.to_le_bytes());
        }
        if let Some(c) = cut {
            b.truncate(c % (b.len() + 1));
        }
        if fix_crc && b.len() >= 4 {
            let n = b.len() - 4;
            let crc = crc32(&b[..n]);
            b[n..].copy_from_slice(&crc.to_le_bytes());
        }
        let changed = !changes.is_empty() || field.is_some() || cut.is_some();
        match from_bytes(&b, "reference.tkf") {
            Ok(_) => prop_assert!(!changed || fix_crc || b == *valid_tkf(), "a changed file passed its checksum"),
            Err(err) => names_file(&err.to_string(), "reference.tkf", "")?,
        }
    }

    #[test]
    fn control_request_lines(line in any::<String>()) {
        match ControlRequest::parse(&line) {
            Ok(r) => prop_assert_eq!(ControlRequest::parse(r.line()), Ok(r)),
            Err(e) => prop_assert!(e.contains("unknown request") && e.contains("status"), "{}", e),
        }
    }
}

fn valid_tkf() -> &'static Vec<u8> {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let cam = CameraModel::study();
        let orb = tiltcam::measure::orb::OrbConfig::default();
        let renderer = tiltcam::source::synthetic::render::Renderer::new(
            &cam,
            &tiltcam::source::synthetic::SceneConfig::default(),
        );
        let keyframe = tiltcam::measure::reference::synthetic_reference(&renderer, &orb).unwrap();
        let b = to_bytes(&KeyframeFile { camera: cam, orb: orb.settings(), created: 1, note: "fuzz".into(), keyframe });
        from_bytes(&b, "reference.tkf").expect("the unchanged file reads");
        b
    })
}

/// The control socket over a real Unix socket: arbitrary bytes in, one
/// line out (`ok …` or `error …`), and the socket still answers after.
#[test]
fn control_socket_protocol() {
    let dir = std::env::temp_dir().join(format!("tiltcam-fuzz-control-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("c.sock");
    let sock = ControlSocket::bind(&path).unwrap();
    let requests = sock.requests();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let answering = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            while !stop.load(std::sync::atomic::Ordering::Acquire) {
                if let Ok(p) = requests.recv_timeout(Duration::from_millis(20)) {
                    p.answer(Ok("fuzz".into()));
                }
            }
        })
    };
    let input = proptest::collection::vec(any::<u8>(), 0..4096).boxed().prop_union(
        (
            proptest::sample::select(vec!["status", "re-reference", "force-keyframe", "re-reference --reload"]),
            "[ -~\n\r\t\u{0}]{0,64}",
        )
            .prop_map(|(r, tail)| format!("{r}{tail}").into_bytes())
            .boxed(),
    );
    let mut runner = proptest::test_runner::TestRunner::new(config());
    runner
        .run(&input, |bytes| {
            let mut c = std::os::unix::net::UnixStream::connect(&path).unwrap();
            c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            let _ = c.write_all(&bytes);
            let _ = c.shutdown(std::net::Shutdown::Write);
            let mut reply = String::new();
            let _ = c.read_to_string(&mut reply);
            prop_assert!(
                reply.is_empty()
                    || (reply.ends_with('\n') && (reply.starts_with("ok ") || reply.starts_with("error "))),
                "reply {reply:?} to {} bytes",
                bytes.len()
            );
            Ok(())
        })
        .unwrap();
    // Still answering, and a request line longer than any request is refused without reading it all.
    assert_eq!(control::send(&path, ControlRequest::Status).unwrap(), "fuzz");
    let mut c = std::os::unix::net::UnixStream::connect(&path).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let _ = c.write_all(&vec![b'x'; 1 << 20]);
    let mut reply = String::new();
    let _ = c.read_to_string(&mut reply);
    assert!(reply.starts_with("error "), "{reply:?}");
    stop.store(true, std::sync::atomic::Ordering::Release);
    answering.join().unwrap();
    drop(sock);
    std::fs::remove_dir_all(&dir).ok();
}

/// The Modbus TCP server: arbitrary frames (a well-formed MBAP header with
/// any function and data, a lying length, or plain bytes). Each gets a
/// response, an exception, or a closed connection; never a panic or a
/// hang; and a normal read is still served afterwards.
#[test]
fn modbus_server_requests() {
    let sim = PlcSimulator::start("127.0.0.1:0").unwrap();
    let addr = sim.local_addr();
    let frame = (any::<u16>(), any::<u8>(), any::<u8>(), proptest::collection::vec(any::<u8>(), 0..300), -3i32..4)
        .prop_map(|(tid, unit, func, data, lie)| {
            let len = (data.len() as i32 + 2 + lie).clamp(0, 0xffff) as u16;
            let mut f = Vec::with_capacity(8 + data.len());
            f.extend_from_slice(&tid.to_be_bytes());
            f.extend_from_slice(&[0, 0]);
            f.extend_from_slice(&len.to_be_bytes());
            f.push(unit);
            f.push(func);
            f.extend_from_slice(&data);
            f
        })
        .boxed()
        .prop_union(proptest::collection::vec(any::<u8>(), 0..600).boxed());
    let mut runner = proptest::test_runner::TestRunner::new(config());
    runner
        .run(&frame, |bytes| {
            let mut c = TcpStream::connect(addr).unwrap();
            // A server that waits longer than this for the rest of a frame it was told had ended hangs.
            c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            let _ = c.write_all(&bytes);
            let _ = c.shutdown(std::net::Shutdown::Write);
            let mut head = [0u8; 7];
            // A reply, if any, is an MBAP frame whose length matches what follows.
            if c.read_exact(&mut head).is_ok() {
                let len = u16::from_be_bytes([head[4], head[5]]) as usize;
                prop_assert!((2..=254).contains(&len), "reply length {len}");
                let mut rest = vec![0u8; len - 1];
                prop_assert!(c.read_exact(&mut rest).is_ok(), "a reply cut short");
            }
            Ok(())
        })
        .unwrap();
    // The server still serves the PLC: read the block's first 10 words.
    let mut c = TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    c.write_all(&[0, 1, 0, 0, 0, 6, 1, 3, 0, 0, 0, 10]).unwrap();
    let mut reply = [0u8; 9 + 20];
    c.read_exact(&mut reply).unwrap();
    assert_eq!(&reply[..9], &[0, 1, 0, 0, 0, 23, 1, 3, 20]);
}
