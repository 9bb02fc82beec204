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
        /// Line rate the mock LMS starts at (9600, 19200, 38400, 500000).
        #[arg(long, default_value_t = 9600)]
        baud: u32,
    },
    /// Run the daemon on the robot: real serial ports, one config file.
    Run {
        /// The robot's TOML file (e.g. config/magellan-pro.toml).
        #[arg(long)]
        config: PathBuf,
        /// Output directory; default: the config's output.dir.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Stop after this many seconds (default: run until SIGTERM/SIGINT).
        #[arg(long)]
        duration: Option<f64>,
        /// Continue the checkpoint in the output directory (maps and
        /// trajectory kept, the robot found again in the laser map); a new
        /// map when there is none.
        #[arg(long)]
        resume: bool,
    },
    /// Run the daemon against the simulated robot (in simulated time).
    Sim {
        /// World file (TOML); default: the embedded corridor, lab and glass door.
        #[arg(long)]
        world: Option<PathBuf>,
        /// Simulated seconds to run (default: once around the default world).
        #[arg(long, default_value_t = 600.0)]
        duration: f64,
        /// Output directory.
        #[arg(long, default_value = "sim-out")]
        out: PathBuf,
        /// Robot configuration; default: the embedded config/sim.toml.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seed for every noise source.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Odometry noise of the simulated base (relative, per 5 ms step).
        #[arg(long, default_value_t = 0.02)]
        odometry_noise: f64,
    },
    /// Check a configuration file (values, devices, output directory) and
    /// exit.
    CheckConfig {
        /// The robot's TOML file.
        file: PathBuf,
        /// Only check the values, not the machine: neither that the serial
        /// devices are character devices nor that output.dir is writable.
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
    /// Replay a CARMEN log (plain or .gz) through the mapping pipeline.
    Replay {
        /// The log.
        log: PathBuf,
        /// Ignore odometry: constant-velocity prediction (laser only).
        #[arg(long)]
        no_odometry: bool,
        /// Output directory.
        #[arg(long, default_value = "replay-out")]
        out: PathBuf,
        /// Laser readings at or beyond this are "no return", metres.
        #[arg(long, value_name = "M")]
        laser_max_range: Option<f32>,
        /// Sonar readings at or beyond this are "no echo", metres.
        #[arg(long, value_name = "M", default_value_t = 5.0)]
        sonar_max_range: f32,
        /// Stop at the first malformed line (otherwise skip and count it).
        #[arg(long)]
        strict: bool,
        /// The map's extent: odometry poses farther than this from the
        /// origin on either axis are left out, metres (default: the
        /// `[mapping.grid] max_extent_m` default).
        #[arg(long, value_name = "M")]
        max_extent: Option<f64>,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum MockDevice {
    /// The Magellan Pro base (RFLEX: odometry, sonar, bumpers, battery).
    Rflex,
    /// The SICK LMS 291 laser (telegrams, baud switching, B0 scans).
    Lms,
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
        cfg.check_output_dir()?;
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

#[allow(clippy::too_many_arguments)]
fn replay(
    log: PathBuf,
    no_odometry: bool,
    out: PathBuf,
    laser_max_range: Option<f32>,
    sonar_max_range: f32,
    strict: bool,
    max_extent: Option<f64>,
) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    let mut opts = fusemap::replay::ReplayOptions::new(&log, &out);
    opts.pipeline.use_odometry = !no_odometry;
    if let Some(m) = max_extent {
        let limit = fusemap::mapping::grid::MAX_EXTENT_LIMIT_M;
        if !(m.is_finite() && m > 0.0 && m <= limit) {
            anyhow::bail!("--max-extent: expected metres in (0, {limit}], got {m}");
        }
        opts.pipeline.mapper.grid.max_extent_m = m;
    }
    opts.laser_max_range_m = laser_max_range;
    opts.sonar_max_range_m = sonar_max_range;
    opts.strict = strict;
    opts.progress = std::io::stderr().is_terminal();
    let stop = fusemap::replay::stop_on_signals()?;
    let s = fusemap::replay::run(&opts, &stop)
        .with_context(|| format!("replaying {}", log.display()))?;
    let mut doubts = String::new();
    if s.stamps_backwards > 0 {
        doubts += &format!(", {} stamps going backwards", s.stamps_backwards);
    }
    if s.refused_poses > 0 {
        doubts += &format!(", {} odometry poses refused", s.refused_poses);
    }
    if s.scans_beyond_extent > 0 {
        doubts += &format!(", {} scans beyond the map", s.scans_beyond_extent);
    }
    println!(
        "{} scans in {:.2} s ({:.0}x real time), match p50 {:.2} ms p99 {:.2} ms, {} poor matches, {} malformed and {} unknown lines{doubts}{}; wrote {} and summary.json",
        s.scans,
        s.wall_time_s,
        s.real_time_factor,
        s.match_latency_p50_ms,
        s.match_latency_p99_ms,
        s.poor_matches,
        s.malformed_lines,
        s.unknown_lines,
        if s.interrupted { " (interrupted)" } else { "" },
        s.files.join(", ")
    );
    Ok(())
}

fn run(
    config: &std::path::Path,
    out: Option<PathBuf>,
    duration: Option<f64>,
    resume: bool,
) -> anyhow::Result<()> {
    // Everything is checked before anything moves.
    let duration = duration.map(run_duration).transpose()?;
    let cfg = fusemap::config::Config::load(config)?;
    cfg.check_devices()?;
    let out_dir = out.unwrap_or_else(|| cfg.output_dir.clone());
    fusemap::config::check_writable_dir(&out_dir)
        .map_err(|e| anyhow::anyhow!("output directory {}: {e}", out_dir.display()))?;
    let opts = fusemap::runtime::daemon::RunOptions {
        base_path: cfg.base_device.clone(),
        laser_path: cfg.laser.device.clone(),
        out_dir,
        duration,
        notify: true,
        resume,
    };
    let stop = fusemap::runtime::daemon::StopFlag::from_shared(fusemap::replay::stop_on_signals()?);
    let s = fusemap::runtime::daemon::run(&cfg, &opts, stop)?;
    println!(
        "ran {:.0} s: {} scans mapped, {} poor matches, {} base and {} laser outages, {} loop overruns; maps in {}",
        s.wall_time_s,
        s.mapping.scans,
        s.mapping.poor_matches,
        s.devices.base_outages,
        s.devices.laser_outages,
        s.mapping.timing.overruns + s.control.timing.overruns,
        opts.out_dir.display()
    );
    Ok(())
}

/// The longest `run --duration`: ten years (a longer run is one without
/// `--duration`).
const MAX_RUN_DURATION_S: f64 = 10.0 * 365.25 * 86_400.0;

/// `run --duration` as a `Duration`, refused unless in (0, ten years].
fn run_duration(d: f64) -> anyhow::Result<std::time::Duration> {
    if !(d.is_finite() && d > 0.0 && d <= MAX_RUN_DURATION_S) {
        anyhow::bail!(
            "--duration: expected seconds in (0, {MAX_RUN_DURATION_S}] (ten years), got {d}; \
             leave it out to run until stopped"
        );
    }
    std::time::Duration::try_from_secs_f64(d).map_err(|e| anyhow::anyhow!("--duration {d}: {e}"))
}

fn sim(
    world: Option<PathBuf>,
    duration: f64,
    out: PathBuf,
    config: Option<PathBuf>,
    seed: u64,
    odometry_noise: f64,
) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    if !(0.0..=0.5).contains(&odometry_noise) {
        anyhow::bail!("--odometry-noise: expected a fraction in [0, 0.5], got {odometry_noise}");
    }
    if !(duration.is_finite() && duration > 0.0 && duration <= 86_400.0) {
        anyhow::bail!("--duration: expected seconds in (0, 86400], got {duration}");
    }
    let cfg = match &config {
        Some(p) => fusemap::config::Config::load(p)?,
        None => fusemap::config::Config::from_toml_str(
            fusemap::runtime::simrun::SIM_CONFIG_TOML,
            "<embedded config/sim.toml>",
        )?,
    };
    let world = match &world {
        Some(p) => fusemap::sim::World::load(p)?,
        None => fusemap::sim::World::default_world()?,
    };
    let opts = fusemap::runtime::simrun::SimOptions {
        world,
        duration: std::time::Duration::from_secs_f64(duration),
        out_dir: out.clone(),
        seed,
        sim: fusemap::sim::SimConfig {
            seed,
            ..fusemap::sim::SimConfig::default()
        },
        odometry_noise_frac: odometry_noise,
        progress: std::io::stderr().is_terminal(),
        cut_laser_at: None,
        bump_at: None,
        stop: Some(fusemap::replay::stop_on_signals()?),
    };
    let o = fusemap::runtime::simrun::run_sim(&cfg, &opts)?;
    let s = &o.summary;
    let sim = s.sim.clone().unwrap_or_default();
    println!(
        "simulated {:.0} s in {:.1} s: {} scans, trajectory error rms {:.3} m max {:.3} m, wall distance {:.2} ± {:.2} m, {} collisions, {} loop overruns, {} dropped",
        sim.sim_time_s,
        s.wall_time_s,
        s.mapping.scans,
        sim.trajectory_rms_m,
        sim.trajectory_max_m,
        sim.true_wall_distance.mean_m,
        sim.true_wall_distance.std_m,
        sim.collisions,
        s.mapping.timing.overruns + s.control.timing.overruns,
        s.dropped.mapping_queue + s.dropped.control_sonar
    );
    println!("wrote {} files to {}", o.files.len(), out.display());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging();
    let result = match cli.command {
        Cmd::Mock {
            device,
            link,
            seed,
            baud,
        } => match device {
            MockDevice::Rflex => fusemap::tools::serve_mock_rflex(&link, seed),
            MockDevice::Lms => fusemap::tools_lms::serve_mock_lms(&link, seed, baud),
        },
        Cmd::CheckConfig { file, no_devices } => check_config(&file, no_devices),
        Cmd::Run {
            config,
            out,
            duration,
            resume,
        } => run(&config, out, duration, resume),
        Cmd::Sim {
            world,
            duration,
            out,
            config,
            seed,
            odometry_noise,
        } => sim(world, duration, out, config, seed, odometry_noise),
        Cmd::Eval {
            trajectory,
            relations,
            window,
            offset,
        } => fusemap::io::eval::run_eval(&trajectory, &relations, window, offset)
            .with_context(|| format!("evaluating {}", trajectory.display()))
            .map(|report| println!("{report}")),
        Cmd::Replay {
            log,
            no_odometry,
            out,
            laser_max_range,
            sonar_max_range,
            strict,
            max_extent,
        } => replay(
            log,
            no_odometry,
            out,
            laser_max_range,
            sonar_max_range,
            strict,
            max_extent,
        ),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("fusemapd: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
