//! The `tiltcam` command line. Only argument parsing lives here; the work is
//! in the library (src/app).

use clap::{Parser, Subcommand};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "tiltcam",
    version,
    about = "Vision inclinometer for assembly platforms: camera -> tilt -> PLC (Modbus TCP)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum CtlRequest {
    /// The platform as it is now becomes the level reference (as PLC command 1):
    /// the next keyframe, measured validly, is taught; the previous reference
    /// stays if that fails. Saved to `[reference] file` when there is one.
    ReReference {
        /// Load `[reference] file` again instead (after `tiltcam reference` made a new one).
        #[arg(long)]
        reload: bool,
    },
    /// The next frame is a keyframe (as PLC command 3).
    ForceKeyframe,
    /// Acknowledge the alarms (as PLC command 2): a latched alarm goes.
    AckAlarms,
    /// The reference epoch and the newest measurement.
    Status,
}

#[derive(Subcommand)]
enum Command {
    /// The whole appliance on the built-in synthetic camera and PLC simulator,
    /// with live rows (true vs measured tilt, latency) and a summary.
    Demo(tiltcam::app::DemoOptions),
    /// Run the appliance from an rt-config file.
    Run {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        seconds: Option<f64>,
        #[arg(long)]
        json: Option<PathBuf>,
        /// Print a live row every N frames (0: none).
        #[arg(long, default_value_t = 0)]
        every: u64,
        /// Write the latency report (report.txt/.json/.hlog/.svg) into this directory every 10 s and at the end.
        #[arg(long, value_name = "DIR")]
        report: Option<PathBuf>,
        /// Listen for `tiltcam ctl` on this Unix socket (instead of `[control] socket`).
        #[arg(long, value_name = "PATH")]
        control: Option<PathBuf>,
        /// Serve the web page and /metrics on this address (instead of `[web] listen`).
        #[arg(long, value_name = "ADDR:PORT")]
        web: Option<SocketAddr>,
        /// The web page's Edit mode token file (instead of `[web] token_file`; chmod 600).
        #[arg(long, value_name = "FILE")]
        web_token: Option<PathBuf>,
        /// Serve OPC UA on this endpoint (instead of `[opcua] endpoint`).
        #[arg(long, value_name = "URL")]
        opcua: Option<String>,
        #[command(flatten)]
        faults: tiltcam::faults::FaultArgs,
    },
    /// Kill `tiltcam run` with SIGKILL at random moments (start, steady state, re-reference,
    /// shutdown), restarting it each time as deploy/tiltcam.service would under a staging root;
    /// checks every restart measures validly in time, no crash leaves shared memory or a
    /// half-written file, and prints the figures.
    CrashDrill {
        /// Kills (the four moments in turn), then one run stopped cleanly.
        #[arg(long, default_value_t = 20)]
        kills: usize,
        /// The staging root for the unit's paths (etc/, var/lib/, run/); default a new folder in /tmp.
        #[arg(long, value_name = "DIR")]
        root: Option<PathBuf>,
        /// Seed of the kill moments.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// A restart must measure validly within this many seconds.
        #[arg(long, default_value_t = 3.0, value_name = "S")]
        valid_within: f64,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Print the PLC register map: offsets, types, status bits, alarm codes, invalid reasons, commands.
    Registers {
        /// As JSON (the same data), for tools and the PLC programmer's checks.
        #[arg(long)]
        json: bool,
    },
    /// Ask the running appliance (its control socket): re-reference, force a keyframe, status.
    Ctl {
        /// The appliance's control socket (`[control] socket`; `tiltcam demo` uses /tmp/tiltcam-demo.sock).
        #[arg(long, value_name = "PATH", default_value = tiltcam::supervisor::control::DEFAULT_SOCKET)]
        socket: PathBuf,
        #[command(subcommand)]
        request: CtlRequest,
    },
    /// Render a DATASET.md dataset with the synthetic camera.
    Synth {
        #[arg(long)]
        out: PathBuf,
        /// continuous: tilts uniform in ±10°; classes21: the study's 21 classes (0, x+1..x+10,
        /// y+1..y+10); hard: continuous under hard conditions, one case per image in turn (light
        /// gain 0.6–1.4 / offset / vignetting / noise σ 1–5 on all, plus defocus, motion blur,
        /// vibration, a robot arm over 5–40 % of the view hiding at most half the platform, glare, all combined); refuse: frames that
        /// must be refused, marked expect=invalid (covered lens, black, saturated, another scene, no
        /// platform, 60–80 % of the platform hidden). truth.csv's `case` column names each one.
        #[arg(long, default_value = "continuous")]
        kind: String,
        /// continuous: number of images (default 200); classes21: images PER CLASS (default 10, so 210);
        /// hard, refuse: images PER CASE (default 15 and 10: 105 and 60).
        #[arg(long)]
        count: Option<usize>,
        /// Seed of everything that varies per image; the same seed renders the same set.
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Sensor noise σ, gray levels (continuous, classes21 and the reference image's frames; hard and refuse draw their own).
        #[arg(long, default_value_t = 2.0)]
        noise: f64,
        /// The reference image is the mean of this many frames of the level
        /// platform (as `tiltcam reference --image A --image B …` averages
        /// them at commissioning); 1: a single frame.
        #[arg(long, default_value_t = tiltcam::dataset::synth::DEFAULT_REFERENCE_FRAMES)]
        reference_frames: u32,
        /// Another platform and floor: the seed of their textures (the reference is rendered from them too).
        #[arg(long)]
        texture_seed: Option<u64>,
        /// Replace a dataset already in --out (its images are removed first).
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        board: tiltcam::app::eval::SynthBoardArgs,
    },
    /// Measure every image of a DATASET.md directory and report the errors.
    Eval {
        #[arg(long)]
        dataset: PathBuf,
        /// One JSON object on stdout instead of the table.
        #[arg(long)]
        json: bool,
        /// rt-config whose [orb], [matching] and [pose] sections to use.
        #[arg(long)]
        config: Option<PathBuf>,
        /// pnp (tiltcam's), or a baseline: epipolar (essential matrix + recoverPose), homography.
        #[arg(long, default_value = "pnp")]
        method: String,
        /// Use the matches unscreened (no ratio test, no NMS) to measure what screening brings.
        #[arg(long)]
        no_screening: bool,
        /// Also write one CSV row per image here: truth, measured, error, σ, valid, reason, inliers.
        #[arg(long, value_name = "FILE.csv")]
        per_image: Option<PathBuf>,
        /// Measure against this keyframe file (`tiltcam reference`'s reference.tkf, as the appliance
        /// loads `[reference] file`) instead of reference.yaml's plane pose; the truth stays the dataset's.
        #[arg(long, value_name = "FILE.tkf")]
        reference: Option<PathBuf>,
    },
    /// The accuracy table (method × set → RMS, max, valid, invalid, valid_but_wrong, time):
    /// renders the sets into a temporary directory, measures each with each method, writes markdown.
    EvalTable {
        /// Write the markdown here (e.g. docs/accuracy.md); default: stdout.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also write every measured report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Images per set (classes21, hard and refuse round to whole classes / cases); about
        /// a minute at the default on 2 cores.
        #[arg(long, default_value_t = 60)]
        count: usize,
        /// Seed of the rendered sets (as `tiltcam synth --seed`).
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Comma-separated sets: continuous, classes21, hard, refuse; continuous-sN / classes21-sN at noise σ N.
        #[arg(long, default_value = "continuous,continuous-s3,classes21,hard,refuse")]
        sets: String,
        /// Comma-separated methods: pnp, homography, epipolar, each optionally with -unscreened.
        #[arg(long, default_value = "pnp,pnp-unscreened,homography,epipolar")]
        methods: String,
        /// rt-config whose [orb], [matching] and [pose] sections to use.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Render the sets into this directory and keep them (default: a temporary one, removed).
        #[arg(long)]
        keep: Option<PathBuf>,
    },
    /// Calibrate the camera from chessboard views (Zhang's method): a folder
    /// of images, or live from the V4L2 camera.
    Calibrate(tiltcam::app::calibrate::CalibrateArgs),
    /// Teach the level reference: the platform plane's pose (from a
    /// chessboard on the level platform, or given) and its reference keyframe.
    Reference(tiltcam::app::commission::ReferenceArgs),
    /// Render a latency report again (report.txt, report.svg) from its report.json and report.hlog.
    Report(tiltcam::app::report_cmd::ReportArgs),
    /// The acceptance test: exit 0 when every latency/accounting budget holds
    /// in a report, 1 otherwise, naming each budget that failed.
    Accept(tiltcam::app::report_cmd::AcceptArgs),
    /// What this host allows: real-time scheduling, memlock, isolated cores,
    /// CPU governor, PREEMPT_RT, V4L2 cameras — each with a verdict and advice.
    CheckSystem(tiltcam::app::check_system::CheckSystemArgs),
    /// Make the OPC UA server's certificate and private key in `[opcua] pki_dir`
    /// (an install step; an existing pair is kept).
    OpcuaCert(tiltcam::app::opcua_cert::OpcuaCertArgs),
    /// The study's classification method (SIFT, visual words, MLP) and its baselines:
    /// train a model, cross-validate every model, sweep the vocabulary size.
    Classify(tiltcam::app::classify::ClassifyArgs),
}

fn main() -> ExitCode {
    let _logs = tiltcam::app::init_logging();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(o) => tiltcam::app::demo(o),
        Command::CrashDrill { kills, root, seed, valid_within, json } => {
            tiltcam::app::crash_drill::crash_drill(tiltcam::app::crash_drill::DrillOptions {
                kills,
                root,
                seed,
                json,
                valid_within: std::time::Duration::from_secs_f64(valid_within),
            })
        }
        Command::Run { config, seconds, json, every, report, control, web, web_token, opcua, faults } => {
            tiltcam::app::run(
                &config,
                tiltcam::app::RunArgs { seconds, json, every, report, control, web, web_token, opcua },
                &faults,
            )
        }
        Command::Registers { json } => {
            let map = tiltcam::plc::map::register_map();
            if json {
                println!("{}", serde_json::to_string_pretty(&map).expect("the map serializes"));
            } else {
                print!("{}", map.text());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Ctl { socket, request } => {
            use tiltcam::supervisor::control::ControlRequest;
            let r = match request {
                CtlRequest::ReReference { reload } => ControlRequest::ReReference { reload },
                CtlRequest::ForceKeyframe => ControlRequest::ForceKeyframe,
                CtlRequest::AckAlarms => ControlRequest::AckAlarms,
                CtlRequest::Status => ControlRequest::Status,
            };
            tiltcam::app::ctl(&socket, r)
        }
        Command::Synth { out, kind, count, seed, noise, reference_frames, texture_seed, force, board } => {
            tiltcam::app::synth(
                &out,
                &kind,
                count,
                seed,
                tiltcam::app::eval::SynthNoise { sigma: noise, reference_frames },
                texture_seed,
                force,
                &board,
            )
        }
        Command::Eval { dataset, json, config, method, no_screening, per_image, reference } => tiltcam::app::eval(
            &dataset,
            json,
            config.as_deref(),
            &method,
            !no_screening,
            per_image.as_deref(),
            reference.as_deref(),
        ),
        Command::EvalTable { out, json, count, seed, sets, methods, config, keep } => {
            tiltcam::app::eval_table(tiltcam::app::EvalTableArgs {
                out,
                json,
                count,
                seed,
                sets,
                methods,
                config,
                keep,
            })
        }
        Command::Calibrate(a) => tiltcam::app::calibrate::calibrate_command(&a),
        Command::Reference(a) => tiltcam::app::commission::reference_command(&a),
        Command::Report(a) => tiltcam::app::report_cmd::report_command(&a),
        Command::Accept(a) => tiltcam::app::report_cmd::accept_command(&a),
        Command::CheckSystem(a) => tiltcam::app::check_system::check_system_command(&a),
        Command::OpcuaCert(a) => tiltcam::app::opcua_cert::opcua_cert_command(&a),
        Command::Classify(a) => tiltcam::app::classify::classify_command(&a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("tiltcam: {e:#}");
            ExitCode::from(2)
        }
    }
}
