//! The `tiltcam` command line. Only argument parsing lives here; the work is
//! in the library (src/app).

use clap::{Parser, Subcommand};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "tiltcam", version, about = "Vision inclinometer for assembly platforms: camera -> tilt -> PLC (Modbus TCP)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The whole appliance on the built-in synthetic camera and PLC simulator,
    /// with live rows (true vs measured tilt, latency) and a summary.
    Demo {
        /// Stop after this many seconds (default: run until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
        /// Write the summary as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Send to an external PLC (Modbus TCP server) instead of the built-in simulator.
        #[arg(long, value_name = "HOST:PORT")]
        plc: Option<SocketAddr>,
        /// Frames per second of the synthetic camera.
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// Print a live row every N frames (0: no live rows).
        #[arg(long, default_value_t = 15)]
        every: u64,
    },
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
    },
    /// Render a DATASET.md dataset with the synthetic camera.
    Synth {
        #[arg(long)]
        out: PathBuf,
        /// classes21: the study's 21 classes (0, x+1..x+10, y+1..y+10); continuous: uniform tilts in ±10°.
        #[arg(long, default_value = "continuous")]
        kind: String,
        /// continuous: number of images (default 200); classes21: images PER CLASS (default 10, so 210).
        #[arg(long)]
        count: Option<usize>,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Sensor noise σ, gray levels.
        #[arg(long, default_value_t = 2.0)]
        noise: f64,
        /// Replace a dataset already in --out (its images are removed first).
        #[arg(long)]
        force: bool,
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
    },
}

fn main() -> ExitCode {
    tiltcam::app::init_logging();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo { seconds, json, plc, fps, every } => tiltcam::app::demo(tiltcam::app::DemoOptions { seconds, json, plc, fps, every }),
        Command::Run { config, seconds, json, every } => tiltcam::app::run(&config, seconds, json, every),
        Command::Synth { out, kind, count, seed, noise, force } => tiltcam::app::synth(&out, &kind, count, seed, noise, force),
        Command::Eval { dataset, json, config } => tiltcam::app::eval(&dataset, json, config.as_deref()),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("tiltcam: {e:#}");
            ExitCode::from(2)
        }
    }
}
