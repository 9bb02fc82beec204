//! `fusemapd`: the fusemap daemon's command line.
//!
//! Thin by design: parse arguments, set up logging, then call into the
//! library. Policy lives here (which subcommand, which defaults); mechanism
//! lives in `fusemap` and `fusemap-hal`.
//!
//! Logging goes to stderr in one of three forms: under systemd, when stderr
//! is the journal stream that `JOURNAL_STREAM` names, each line starts with
//! its syslog priority as sd-daemon(3) describes (`<3>` error, `<4>`
//! warning, `<6>` info, `<7>` debug and trace) and carries no timestamp (the
//! journal stamps it); on a terminal, with colour unless `NO_COLOR` is set
//! to anything; anywhere else, plain with timestamps. `RUST_LOG` sets the
//! filter; one that does not parse is reported and `info` used instead.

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
    Run(RunArgs),
    /// Run the daemon against the simulated robot (in simulated time).
    Sim(SimArgs),
    /// Benchmarks: many runs, one table.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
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
    /// Score a trajectory against ground-truth relations (Kümmerle et al. 2009),
    /// or with --absolute against reference poses.
    Eval {
        /// Estimated trajectory: a TUM file or a CARMEN log.
        trajectory: PathBuf,
        /// Relations file (`t1 t2 x y z roll pitch yaw` per line); with
        /// --absolute, reference poses (a TUM file or a CARMEN log).
        relations: PathBuf,
        /// The second file holds poses: score the absolute error after the
        /// rigid 2D alignment that minimises it (--offset does not apply).
        #[arg(long)]
        absolute: bool,
        /// Largest time difference between a relation and a pose, seconds.
        #[arg(long, default_value_t = 0.0)]
        window: f64,
        /// Seconds added to the relation timestamps.
        #[arg(long, default_value_t = 0.0)]
        offset: f64,
    },
    /// Replay a CARMEN log (plain or .gz) through the mapping pipeline.
    Replay(ReplayArgs),
}

/// The arguments of `run`.
#[derive(clap::Args, Debug)]
struct RunArgs {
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
    #[command(flatten)]
    record: RecordArgs,
}

/// The arguments of `sim`.
#[derive(clap::Args, Debug)]
struct SimArgs {
    /// A library world's name (see --list-worlds) or a world file
    /// (TOML); default: the embedded corridor, lab and glass door.
    #[arg(long, value_name = "NAME|FILE")]
    world: Option<String>,
    /// List the library's worlds and exit.
    #[arg(long)]
    list_worlds: bool,
    /// Simulated seconds to run (default: once around the default world).
    #[arg(long, default_value_t = 600.0)]
    duration: f64,
    /// Output directory.
    #[arg(long, default_value = "sim-out")]
    out: PathBuf,
    /// Robot configuration; default: the embedded config/sim.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The laser's range unit over the config's `laser.units`: mm (the
    /// robot's, 8.18 m range) or cm (81.8 m).
    #[arg(long, value_enum, value_name = "mm|cm")]
    laser_units: Option<LaserUnits>,
    /// Seed for every noise source.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Odometry noise of the simulated base (relative, per 5 ms step).
    #[arg(long, default_value_t = 0.02)]
    odometry_noise: f64,
    /// Run on the robot's threads in real time (the same wiring as
    /// `run`, against the mocks) instead of in simulated time.
    #[arg(long)]
    real_time: bool,
    #[command(flatten)]
    record: RecordArgs,
}

/// The arguments of `replay`.
#[derive(clap::Args, Debug)]
struct ReplayArgs {
    /// The log.
    log: PathBuf,
    /// Ignore odometry: constant-velocity prediction (laser only).
    #[arg(long)]
    no_odometry: bool,
    /// No loop closure: the paper's incremental matcher alone (no pose
    /// is revised; trajectory.tum holds the online estimates).
    #[arg(long)]
    no_loop_closure: bool,
    /// Loop closure on (off by default, see docs/loops.md).
    #[arg(long, conflicts_with = "no_loop_closure")]
    loop_closure: bool,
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
    /// The robot's TOML file whose mapping and matcher settings to
    /// replay with (a recorded run replays exactly with its own).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write the scans, sonar, odometry, poses, transforms and maps as
    /// an MCAP file that Foxglove opens.
    #[arg(long, value_name = "FILE")]
    mcap: Option<PathBuf>,
}

/// The arguments of `bench sim`.
#[derive(clap::Args, Debug)]
struct BenchSimArgs {
    /// `all` (the library) or names and world files, comma-separated.
    #[arg(long, default_value = "all", value_name = "all|NAME,…")]
    worlds: String,
    /// Seeds: `1-5`, `1,3,7`, or a mix.
    #[arg(long, default_value = "1-5")]
    seeds: String,
    /// Simulated seconds per run.
    #[arg(long, default_value_t = 300.0)]
    duration: f64,
    /// Robot configuration; default: the embedded config/sim.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The laser's range unit over the config's `laser.units`: mm (the
    /// robot's, 8.18 m range) or cm (81.8 m).
    #[arg(long, value_enum, value_name = "mm|cm")]
    laser_units: Option<LaserUnits>,
    /// Output directory: one directory per run, and bench.json.
    #[arg(long, default_value = "bench-out")]
    out: PathBuf,
    /// Runs at once; default: the number of cores.
    #[arg(long)]
    jobs: Option<usize>,
    /// Odometry noise of the simulated base (relative, per 5 ms step).
    #[arg(long, default_value_t = 0.02)]
    odometry_noise: f64,
}

/// The arguments of `bench soak`.
#[derive(clap::Args, Debug)]
struct SoakArgs {
    /// Simulated hours.
    #[arg(long, default_value_t = 24.0)]
    hours: f64,
    /// A library world's name or a world file; default: the embedded one.
    #[arg(long)]
    world: Option<String>,
    /// Simulated minutes between memory samples.
    #[arg(long, default_value_t = 10.0)]
    every_min: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Robot configuration; default: the embedded config/sim.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long, default_value = "soak-out")]
    out: PathBuf,
}

/// Recording and live view flags of `run` and `sim` (over the config's
/// `[record]` and `[live]`).
#[derive(clap::Args, Debug, Clone, Default)]
struct RecordArgs {
    /// Record the raw sensor stream as a CARMEN log in DIR/run-NNNN/
    /// (`fusemapd replay DIR/run-NNNN` gives the run's trajectory again).
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    /// Write the run as an MCAP file that Foxglove opens.
    #[arg(long, value_name = "FILE")]
    mcap: Option<PathBuf>,
    /// Serve the live view (Foxglove WebSocket) on ADDR (default: the
    /// config's `live.listen`, 127.0.0.1:8765).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "")]
    live: Option<String>,
}

impl RecordArgs {
    /// The config's recording settings with these flags over them.
    fn apply(
        &self,
        mut r: fusemap::record::RecordOptions,
    ) -> anyhow::Result<fusemap::record::RecordOptions> {
        if let Some(d) = &self.record {
            r.carmen_dir = Some(d.clone());
        }
        if let Some(f) = &self.mcap {
            r.mcap = Some(f.clone());
        }
        if let Some(a) = &self.live {
            let mut live = r.live.unwrap_or_default();
            if !a.trim().is_empty() {
                live.listen = a.trim().parse().map_err(|e| {
                    anyhow::anyhow!("--live {a}: expected ADDRESS:PORT such as 127.0.0.1:8765: {e}")
                })?;
            }
            r.live = Some(live);
        }
        Ok(r)
    }
}

#[derive(Subcommand, Debug)]
enum BenchCmd {
    /// Every world x seed through the simulator (as `sim`), in parallel; a
    /// table on stdout and DIR/bench.json.
    Sim(BenchSimArgs),
    /// One long simulated run that samples the resident memory; the slope
    /// after the warm-up on stdout and DIR/soak.json.
    Soak(SoakArgs),
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum MockDevice {
    /// The Magellan Pro base (RFLEX: odometry, sonar, bumpers, battery).
    Rflex,
    /// The SICK LMS 291 laser (telegrams, baud switching, B0 scans).
    Lms,
}

/// Where stderr goes, which decides the log's form.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum LogSink {
    /// The journal: priority prefixes, no timestamps, no colour.
    Journal,
    /// A terminal that may have colour.
    Terminal,
    /// A file, a pipe, a terminal with `NO_COLOR`.
    Plain,
}

impl LogSink {
    fn detect() -> LogSink {
        use std::io::IsTerminal;
        let no_color = std::env::var_os("NO_COLOR").is_some_and(|v| !v.is_empty());
        if stderr_is_journal() {
            LogSink::Journal
        } else if std::io::stderr().is_terminal() && !no_color {
            LogSink::Terminal
        } else {
            LogSink::Plain
        }
    }

    /// What starts an error line of our own (not through `tracing`).
    fn error_prefix(self) -> &'static str {
        match self {
            LogSink::Journal => "<3>",
            _ => "",
        }
    }
}

/// True when `JOURNAL_STREAM` (`device:inode`) names the file stderr is:
/// systemd sets it for a service whose output goes to the journal, and a
/// child whose stderr was redirected inherits the variable but not the
/// stream, so the variable alone is not enough.
fn stderr_is_journal() -> bool {
    use std::os::fd::AsFd;
    use std::os::unix::fs::MetadataExt;
    let Some(var) = std::env::var_os("JOURNAL_STREAM") else {
        return false;
    };
    let Some((dev, ino)) = var.to_str().and_then(|v| v.split_once(':')) else {
        return false;
    };
    let (Ok(dev), Ok(ino)) = (dev.trim().parse::<u64>(), ino.trim().parse::<u64>()) else {
        return false;
    };
    let Ok(fd) = std::io::stderr().as_fd().try_clone_to_owned() else {
        return false;
    };
    std::fs::File::from(fd)
        .metadata()
        .is_ok_and(|m| m.dev() == dev && m.ino() == ino)
}

/// Formats each event as the inner format does, then writes every line of
/// it after the event's syslog priority (`<N>`), so the journal files each
/// line (a multi-line message too) at the event's level.
struct JournalPriority<F>(F);

impl<S, N, F> tracing_subscriber::fmt::FormatEvent<S, N> for JournalPriority<F>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
    N: for<'a> tracing_subscriber::fmt::FormatFields<'a> + 'static,
    F: tracing_subscriber::fmt::FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &tracing_subscriber::fmt::FmtContext<'_, S, N>,
        mut writer: tracing_subscriber::fmt::format::Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        let priority = match *event.metadata().level() {
            tracing::Level::ERROR => 3,
            tracing::Level::WARN => 4,
            tracing::Level::INFO => 6,
            _ => 7,
        };
        let mut text = String::new();
        self.0.format_event(
            ctx,
            tracing_subscriber::fmt::format::Writer::new(&mut text),
            event,
        )?;
        for line in text.lines() {
            writeln!(writer, "<{priority}>{line}")?;
        }
        Ok(())
    }
}

/// Sets up logging on stderr for `sink` at `default` (a level) unless
/// `RUST_LOG` says otherwise; returns the sink for our own messages.
fn init_logging(sink: LogSink, default: &str) -> LogSink {
    use tracing_subscriber::EnvFilter;
    let (filter, bad) = match std::env::var("RUST_LOG") {
        Ok(v) if !v.trim().is_empty() => match EnvFilter::try_new(&v) {
            Ok(f) => (f, None),
            Err(e) => (EnvFilter::new(default), Some(format!("{v:?}: {e}"))),
        },
        Ok(_) | Err(std::env::VarError::NotPresent) => (EnvFilter::new(default), None),
        Err(std::env::VarError::NotUnicode(v)) => (
            EnvFilter::new(default),
            Some(format!("{v:?}: not valid UTF-8")),
        ),
    };
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match sink {
        LogSink::Journal => builder
            .with_ansi(false)
            .event_format(JournalPriority(
                tracing_subscriber::fmt::format()
                    .without_time()
                    .with_level(false)
                    .with_ansi(false),
            ))
            .init(),
        LogSink::Terminal => builder.with_ansi(true).init(),
        LogSink::Plain => builder.with_ansi(false).init(),
    }
    if let Some(bad) = bad {
        tracing::warn!("RUST_LOG {bad}; logging at {default} instead");
    }
    sink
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

fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    let mut opts = fusemap::replay::ReplayOptions::new(&args.log, &args.out);
    if let Some(c) = &args.config {
        opts.pipeline = fusemap::config::Config::load(c)?.pipeline_config();
    }
    opts.mcap = args.mcap;
    opts.pipeline.use_odometry = !args.no_odometry;
    if args.no_loop_closure {
        opts.pipeline.loops.enabled = false;
    } else if args.loop_closure {
        opts.pipeline.loops.enabled = true;
    }
    if let Some(m) = args.max_extent {
        let limit = fusemap::mapping::grid::MAX_EXTENT_LIMIT_M;
        if !(m.is_finite() && m > 0.0 && m <= limit) {
            anyhow::bail!("--max-extent: expected metres in (0, {limit}], got {m}");
        }
        opts.pipeline.mapper.grid.max_extent_m = m;
    }
    opts.laser_max_range_m = args.laser_max_range;
    opts.sonar_max_range_m = args.sonar_max_range;
    opts.strict = args.strict;
    opts.progress = std::io::stderr().is_terminal();
    let stop = fusemap::runtime::signals::stop_on_signals("writing what the replay has so far")?;
    let s = fusemap::replay::run(&opts, &stop)
        .with_context(|| format!("replaying {}", args.log.display()))?;
    let mut doubts = String::new();
    if s.stamps_backwards > 0 {
        doubts += &format!(", {} stamps going backwards", s.stamps_backwards);
    }
    if s.odometry_disagreements > 0 {
        doubts += &format!(
            ", {} scans disagreeing with the odometry",
            s.odometry_disagreements
        );
    }
    if s.lookalikes_set_aside > 0 {
        doubts += &format!(", {} look-alike poses set aside", s.lookalikes_set_aside);
    }
    if s.refused_poses > 0 {
        doubts += &format!(", {} odometry poses refused", s.refused_poses);
    }
    if s.scans_beyond_extent > 0 {
        doubts += &format!(", {} scans beyond the map", s.scans_beyond_extent);
    }
    if let Some(l) = &s.loops {
        doubts += &format!(
            ", loops: {} tried, {} accepted, {} rejected, {} optimisations ({:.1} ms max)",
            l.loops_tried,
            l.loops_accepted,
            l.loops_rejected,
            l.optimisations,
            l.optimisation_ms_max
        );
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

fn run(args: RunArgs) -> anyhow::Result<()> {
    // Everything is checked before anything moves.
    let duration = args.duration.map(run_duration).transpose()?;
    let cfg = fusemap::config::Config::load(&args.config)?;
    let record = args.record.apply(cfg.record.clone())?;
    cfg.check_devices()?;
    let out_dir = args.out.unwrap_or_else(|| cfg.output_dir.clone());
    fusemap::config::check_writable_dir(&out_dir)
        .map_err(|e| anyhow::anyhow!("output directory {}: {e}", out_dir.display()))?;
    let opts = fusemap::runtime::daemon::RunOptions {
        base_path: cfg.base_device.clone(),
        laser_path: cfg.laser.device.clone(),
        out_dir,
        duration,
        notify: true,
        resume: args.resume,
        record,
    };
    let stop = fusemap::runtime::StopFlag::from_shared(fusemap::runtime::signals::stop_on_signals(
        "stopping the robot, then writing the maps",
    )?);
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

/// `--odometry-noise` and `--duration` of `sim` and `bench sim`.
fn check_sim_args(duration: f64, odometry_noise: f64) -> anyhow::Result<()> {
    if !(0.0..=0.5).contains(&odometry_noise) {
        anyhow::bail!("--odometry-noise: expected a fraction in [0, 0.5], got {odometry_noise}");
    }
    if !(duration.is_finite() && duration > 0.0 && duration <= 86_400.0) {
        anyhow::bail!("--duration: expected seconds in (0, 86400], got {duration}");
    }
    Ok(())
}

/// `--laser-units` of `sim` and `bench sim`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum LaserUnits {
    Mm,
    Cm,
}

/// `--config FILE`, or the embedded config/sim.toml, with `--laser-units`
/// over it; with where it came from.
fn sim_config(
    config: Option<&std::path::Path>,
    units: Option<LaserUnits>,
) -> anyhow::Result<(fusemap::config::Config, String)> {
    let (mut cfg, mut source) = sim_config_file(config)?;
    if let Some(u) = units {
        cfg.laser.unit = match u {
            LaserUnits::Mm => fusemap::hal::lms2xx::message::Unit::Mm,
            LaserUnits::Cm => fusemap::hal::lms2xx::message::Unit::Cm,
        };
        source.push_str(match u {
            LaserUnits::Mm => " with --laser-units mm",
            LaserUnits::Cm => " with --laser-units cm",
        });
    }
    Ok((cfg, source))
}

fn sim_config_file(
    config: Option<&std::path::Path>,
) -> anyhow::Result<(fusemap::config::Config, String)> {
    Ok(match config {
        Some(p) => (fusemap::config::Config::load(p)?, p.display().to_string()),
        None => {
            let source = "<embedded config/sim.toml>";
            (
                fusemap::config::Config::from_toml_str(
                    fusemap::runtime::simrun::SIM_CONFIG_TOML,
                    source,
                )?,
                source.to_string(),
            )
        }
    })
}

fn list_worlds() -> anyhow::Result<()> {
    let lib = fusemap::sim::World::library()?;
    let w = lib.iter().map(|(n, _)| n.len()).max().unwrap_or(0);
    for (name, world) in &lib {
        println!("{name:<w$}  {}", world.name());
    }
    Ok(())
}

fn sim(args: SimArgs) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    if args.list_worlds {
        return list_worlds();
    }
    check_sim_args(args.duration, args.odometry_noise)?;
    let (cfg, _) = sim_config(args.config.as_deref(), args.laser_units)?;
    let record = args.record.apply(cfg.record.clone())?;
    let world = match &args.world {
        Some(s) => fusemap::sim::World::by_name_or_path(s)?,
        None => fusemap::sim::World::default_world()?,
    };
    let seed = args.seed;
    let opts = fusemap::runtime::simrun::SimOptions {
        seed,
        sim: fusemap::sim::SimConfig {
            seed,
            ..fusemap::sim::SimConfig::default()
        },
        odometry_noise_frac: args.odometry_noise,
        progress: std::io::stderr().is_terminal(),
        stop: Some(fusemap::runtime::signals::stop_on_signals(
            "writing what the simulation has so far",
        )?),
        real_time: args.real_time,
        record,
        keep_commands: false,
        ..fusemap::runtime::simrun::SimOptions::new(
            world,
            std::time::Duration::from_secs_f64(args.duration),
            args.out.clone(),
        )
    };
    let o = fusemap::runtime::simrun::run_sim(&cfg, &opts)?;
    println!("{}", sim_line(&o.summary));
    println!("wrote {} files to {}", o.files.len(), args.out.display());
    Ok(())
}

/// The one line `sim` prints at the end: what the run did and how well.
/// The exploration's end when exploring, the followed wall's distance when
/// following (only one of the two means anything in a run).
fn sim_line(s: &fusemap::runtime::summary::RunSummary) -> String {
    let sim = s.sim.clone().unwrap_or_default();
    let mut line = format!(
        "simulated {:.0} s in {:.1} s: {} scans, trajectory error rms {:.3} m max {:.3} m",
        sim.sim_time_s, s.wall_time_s, s.mapping.scans, sim.trajectory_rms_m, sim.trajectory_max_m,
    );
    if s.mapping.scans > 0 && s.mapping.weakly_constrained_scans > 0 {
        line += &format!(
            " ({:.0} % of the scans weakly constrained)",
            100.0 * s.mapping.weakly_constrained_scans as f64 / s.mapping.scans as f64
        );
    }
    if let Some(e) = &s.explore {
        line += &match (e.state.as_str(), e.explored_after_s) {
            ("explored", Some(t)) if e.stats.home_reached => {
                format!(", explored and back at the start after {t:.0} s")
            }
            ("explored", Some(t)) => format!(", explored after {t:.0} s (the start not reached)"),
            (state, _) => format!(", exploration not finished ({state})"),
        };
    }
    if sim.true_wall_distance.samples > 0 {
        line += &format!(
            ", wall distance {:.2} ± {:.2} m",
            sim.true_wall_distance.mean_m, sim.true_wall_distance.std_m
        );
    }
    line += &format!(
        ", {} collisions, coverage {:.1} % (95 % at {}), {} loop overruns, {} dropped",
        sim.collisions,
        sim.coverage.final_pct,
        sim.coverage
            .t95_s
            .map_or_else(|| "-".to_string(), |t| format!("{t:.0} s")),
        s.mapping.timing.overruns + s.control.timing.overruns,
        s.dropped.mapping_queue + s.dropped.control_sonar
    );
    line
}

fn bench_sim(args: BenchSimArgs) -> anyhow::Result<()> {
    check_sim_args(args.duration, args.odometry_noise)?;
    let (cfg, config_source) = sim_config(args.config.as_deref(), args.laser_units)?;
    let worlds = fusemap::bench::parse_worlds(&args.worlds)?;
    let seeds = fusemap::bench::parse_seeds(&args.seeds)?;
    let jobs = match args.jobs {
        Some(0) => anyhow::bail!("--jobs: expected at least 1"),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let out = args.out;
    let opts = fusemap::bench::BenchOptions {
        worlds,
        seeds,
        duration: std::time::Duration::from_secs_f64(args.duration),
        out_dir: out.clone(),
        jobs,
        odometry_noise_frac: args.odometry_noise,
        config_source,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        progress: true,
        stop: Some(fusemap::runtime::signals::stop_on_signals(
            "finishing the running simulations, starting no more",
        )?),
    };
    let report = fusemap::bench::run_bench(&cfg, &opts)?;
    print!("{}", report.table());
    println!(
        "{} runs in {:.0} s ({} at once){}; wrote {}",
        report.runs.len(),
        report.wall_time_s,
        report.jobs,
        if report.interrupted {
            ", interrupted"
        } else {
            ""
        },
        out.join("bench.json").display()
    );
    let failed = report.runs.iter().filter(|r| r.error.is_some()).count();
    if failed > 0 {
        anyhow::bail!("{failed} of {} runs failed", report.runs.len());
    }
    Ok(())
}

fn bench_soak(args: SoakArgs) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    let (hours, every_min) = (args.hours, args.every_min);
    if !(hours.is_finite() && hours > 0.0 && hours <= 24.0 * 365.0) {
        anyhow::bail!("--hours: expected more than 0 and at most a year, got {hours}");
    }
    if !(every_min.is_finite() && every_min >= 0.1 && every_min <= hours * 60.0) {
        anyhow::bail!("--every-min: expected 0.1 to the run's length in minutes, got {every_min}");
    }
    check_sim_args(hours * 3600.0, 0.02)?;
    let (cfg, _) = sim_config(args.config.as_deref(), None)?;
    let (world_name, world) = match &args.world {
        Some(s) => (s.clone(), fusemap::sim::World::by_name_or_path(s)?),
        None => ("default".to_string(), fusemap::sim::World::default_world()?),
    };
    let out = args.out;
    let opts = fusemap::soak::SoakOptions {
        world_name,
        world,
        duration: std::time::Duration::from_secs_f64(hours * 3600.0),
        every: std::time::Duration::from_secs_f64(every_min * 60.0),
        seed: args.seed,
        out_dir: out.clone(),
        progress: std::io::stderr().is_terminal(),
        stop: Some(fusemap::runtime::signals::stop_on_signals(
            "ending the soak, reporting what it measured",
        )?),
        command: std::env::args().collect::<Vec<_>>().join(" "),
    };
    let report = fusemap::soak::run_soak(&cfg, &opts)?;
    print!("{}", report.table());
    println!("wrote {}", out.join("soak.json").display());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Many runs at once would interleave their device messages: a bench
    // logs warnings and errors only, unless RUST_LOG says otherwise.
    let level = match cli.command {
        Cmd::Bench { .. } => "warn",
        _ => "info",
    };
    let sink = init_logging(LogSink::detect(), level);
    let result = match cli.command {
        Cmd::Mock {
            device,
            link,
            seed,
            baud,
        } => match device {
            MockDevice::Rflex => fusemap::mockpty::serve_mock_rflex(&link, seed),
            MockDevice::Lms => fusemap::mockpty::lms::serve_mock_lms(&link, seed, baud),
        },
        Cmd::CheckConfig { file, no_devices } => check_config(&file, no_devices),
        Cmd::Run(args) => run(args),
        Cmd::Sim(args) => sim(args),
        Cmd::Bench {
            what: BenchCmd::Sim(args),
        } => bench_sim(args),
        Cmd::Bench {
            what: BenchCmd::Soak(args),
        } => bench_soak(args),
        Cmd::Eval {
            trajectory,
            relations,
            absolute: true,
            window,
            ..
        } => fusemap::io::eval::run_absolute(&trajectory, &relations, window)
            .with_context(|| format!("evaluating {}", trajectory.display()))
            .map(|report| println!("{report}")),
        Cmd::Eval {
            trajectory,
            relations,
            window,
            offset,
            ..
        } => fusemap::io::eval::run_eval(&trajectory, &relations, window, offset)
            .with_context(|| format!("evaluating {}", trajectory.display()))
            .map(|report| println!("{report}")),
        Cmd::Replay(args) => replay(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{}fusemapd: error: {e:#}", sink.error_prefix());
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::sim_line;
    use fusemap::runtime::summary::{ExploreReport, RunSummary};

    #[test]
    fn the_sim_line_says_how_exploring_ended_and_leaves_out_the_wall_distance_it_did_not_measure() {
        let mut s = RunSummary::default();
        s.mapping.scans = 100;
        s.mapping.weakly_constrained_scans = 4;
        let mut e = ExploreReport {
            state: "explored".into(),
            explored_after_s: Some(124.2),
            ..ExploreReport::default()
        };
        e.stats.home_reached = true;
        s.explore = Some(e.clone());
        let line = sim_line(&s);
        assert!(
            line.contains("explored and back at the start after 124 s"),
            "{line}"
        );
        assert!(
            line.contains("4 % of the scans weakly constrained"),
            "{line}"
        );
        assert!(!line.contains("wall distance"), "{line}");
        e.stats.home_reached = false;
        s.explore = Some(e);
        assert!(sim_line(&s).contains("the start not reached"));
        s.explore = Some(ExploreReport {
            state: "returning".into(),
            ..ExploreReport::default()
        });
        assert!(sim_line(&s).contains("exploration not finished (returning)"));
        // Following the wall: no exploration, the wall distance measured.
        s.explore = None;
        let mut sim = fusemap::runtime::summary::SimReport::default();
        sim.true_wall_distance.samples = 10;
        sim.true_wall_distance.mean_m = 0.81;
        s.sim = Some(sim);
        let line = sim_line(&s);
        assert!(line.contains("wall distance 0.81"), "{line}");
        assert!(!line.contains("explored"), "{line}");
    }
}
