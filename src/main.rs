//! `fusemapd`: the fusemap daemon's command line.
//!
//! Thin by design: parse arguments, set up logging, then call into the
//! library. Policy lives here (which subcommand, which defaults); mechanism
//! lives in `fusemap` and `fusemap-hal`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};

/// Online map building for a Magellan Pro by fusing laser and sonar.
#[derive(Parser, Debug)]
#[command(name = "fusemapd", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run a mock device on a pseudo-terminal, for testing other software.
    Mock {
        /// Which device to emulate.
        device: MockDevice,
        /// Where to put the symlink to the pseudo-terminal (e.g. /tmp/rflex).
        #[arg(long)]
        link: PathBuf,
        /// Seed for the mock's noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Check a configuration file (values and devices) and exit.
    CheckConfig {
        /// The robot's TOML file.
        file: PathBuf,
        /// Only check the values, not that the serial devices exist.
        #[arg(long)]
        no_devices: bool,
    },
    /// Score a trajectory against ground-truth relations (Kümmerle et al. 2009).
    Eval {
        /// Estimated trajectory: a TUM file or a CARMEN log.
        trajectory: PathBuf,
        /// Relations file (`t1 t2 x y z roll pitch yaw` per line).
        relations: PathBuf,
        /// Largest time difference between a relation and a pose, seconds.
        #[arg(long, default_value_t = 0.0)]
        window: f64,
        /// Seconds added to the relation timestamps.
        #[arg(long, default_value_t = 0.0)]
        offset: f64,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum MockDevice {
    /// The Magellan Pro base (RFLEX: odometry, sonar, bumpers, battery).
    Rflex,
}

fn init_logging() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

fn check_config(file: &std::path::Path, no_devices: bool) -> anyhow::Result<()> {
    let cfg = fusemap::config::Config::load(file)?;
    if !no_devices {
        cfg.check_devices()?;
    }
    println!(
        "{}: ok (robot {}, base {}, laser {} at {} baud, {} beams)",
        file.display(),
        cfg.robot_name,
        cfg.base_device.display(),
        cfg.laser.device.display(),
        cfg.laser.baud.bps(),
        cfg.laser.variant.beam_count()
    );
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging();
    let result = match cli.command {
        Cmd::Mock { device, link, seed } => match device {
            MockDevice::Rflex => fusemap::tools::serve_mock_rflex(&link, seed),
        },
        Cmd::CheckConfig { file, no_devices } => check_config(&file, no_devices),
        Cmd::Eval {
            trajectory,
            relations,
            window,
            offset,
        } => fusemap::io::eval::run_eval(&trajectory, &relations, window, offset)
            .with_context(|| format!("evaluating {}", trajectory.display()))
            .map(|report| println!("{report}")),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("fusemapd: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
