//! Bad input and the systemd set-up: absurd poses and empty or broken logs
//! in replay, configuration values out of range, the log format under
//! journald, the units' sandbox, and what the repository ignores. Each test
//! runs the real binary or the library on input an outside audit tried.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::rig;

/// Runs `fusemapd` with `args` and the environment changes `env` (a `None`
/// value removes the variable), without a terminal.
fn fusemapd(args: &[&str], env: &[(&str, Option<&str>)]) -> Output {
    let mut cmd = rig::fusemapd();
    cmd.args(args).env_remove("JOURNAL_STREAM");
    for (k, v) in env {
        match v {
            Some(v) => cmd.env(k, v),
            None => cmd.env_remove(k),
        };
    }
    cmd.output().expect("fusemapd runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Runs `fusemapd replay LOG --out OUT` and `extra`: what it returned and
/// its stderr.
fn replay_into(log: &Path, out: &Path, extra: &[&str]) -> (Output, String) {
    let mut args = vec![
        "replay",
        log.to_str().expect("path"),
        "--out",
        out.to_str().expect("path"),
    ];
    args.extend_from_slice(extra);
    let r = fusemapd(&args, &[]);
    let err = text(&r.stderr);
    (r, err)
}

// ------------------------------------------------------------ the repository

#[test]
fn gitignore_covers_the_default_outputs_of_sim_and_replay() {
    let ignore = std::fs::read_to_string(rig::repo(".gitignore")).expect(".gitignore");
    let lines: Vec<&str> = ignore.lines().map(str::trim).collect();
    for sub in ["sim", "replay"] {
        let help = text(&fusemapd(&[sub, "--help"], &[]).stdout);
        // clap writes the default as `[default: sim-out]`.
        let default = help
            .split("[default: ")
            .find_map(|rest| {
                let v = rest.split(']').next()?;
                v.ends_with("-out").then(|| v.to_string())
            })
            .unwrap_or_else(|| panic!("no default output directory in `{sub} --help`:\n{help}"));
        let entry = format!("/{default}");
        assert!(
            lines.contains(&entry.as_str()),
            ".gitignore lacks {entry} (the default --out of `fusemapd {sub}`)"
        );
    }
}

// ------------------------------------------------------------- systemd units

const UNITS: [&str; 2] = ["fusemapd.service", "fusemapd@.service"];

#[test]
fn units_name_no_missing_unit_and_document_an_installed_file() {
    let readme = std::fs::read_to_string(rig::repo("README.md")).expect("README");
    for unit in UNITS {
        let body = std::fs::read_to_string(rig::repo(&format!("config/{unit}"))).expect("unit");
        let directives: Vec<&str> = body
            .lines()
            .map(str::trim)
            .filter(|l| !l.starts_with('#'))
            .collect();
        for bad in ["dev-serial.device", "network-online.target"] {
            assert!(
                !directives.iter().any(|l| l.contains(bad)),
                "{unit} still names {bad}"
            );
        }
        for doc in directives
            .iter()
            .filter_map(|l| l.strip_prefix("Documentation="))
        {
            for url in doc.split_whitespace() {
                let path = url
                    .strip_prefix("file://")
                    .unwrap_or_else(|| panic!("{unit}: {url} is not a file the install puts"));
                assert!(
                    readme.contains(path),
                    "{unit}: Documentation={url}, but README's install steps never install {path}"
                );
            }
        }
    }
}

/// The overall exposure `systemd-analyze security` prints for a unit.
fn exposure(out: &str) -> Option<f64> {
    let line = out.lines().find(|l| l.contains("Overall exposure level"))?;
    let after = line.rsplit(": ").next()?;
    after.split_whitespace().next()?.parse().ok()
}

#[test]
fn units_verify_and_score_at_most_2_in_systemd_analyze_security() {
    let Ok(v) = Command::new("systemd-analyze").arg("--version").output() else {
        eprintln!("systemd-analyze is not installed here: skipped (the units' comments list why each line is safe)");
        return;
    };
    assert!(v.status.success());
    let dir = rig::scratch("hardening", "units");
    // verify checks that the binary exists: point the units at the one built.
    let bin = rig::FUSEMAPD;
    for unit in UNITS {
        let body = std::fs::read_to_string(rig::repo(&format!("config/{unit}"))).expect("unit");
        std::fs::write(dir.join(unit), body.replace("/usr/local/bin/fusemapd", bin))
            .expect("write unit");
    }
    for name in ["fusemapd.service", "fusemapd@magellan-pro.service"] {
        let path = format!("./{name}");
        let verify = Command::new("systemd-analyze")
            .args(["verify", &path])
            .current_dir(&dir)
            .output()
            .expect("systemd-analyze verify");
        assert!(
            verify.status.success() && verify.stderr.is_empty(),
            "systemd-analyze verify {name}: {}{}",
            text(&verify.stdout),
            text(&verify.stderr)
        );
        let sec = Command::new("systemd-analyze")
            .args(["security", "--offline=yes", &path])
            .current_dir(&dir)
            .output()
            .expect("systemd-analyze security");
        let out = text(&sec.stdout);
        let score = exposure(&out)
            .unwrap_or_else(|| panic!("no exposure level for {name}:\n{out}{}", text(&sec.stderr)));
        assert!(score <= 2.0, "{name} scores {score} (> 2.0):\n{out}");
    }
}

// ------------------------------------------------------------- replay input

/// A 10 × 8 m room with a box and a pillar, so scans pin the pose.
fn room_range(x: f64, y: f64, a: f64) -> f64 {
    let segs = rig::walls(&[
        ((0.0, 0.0), (10.0, 0.0)),
        ((10.0, 0.0), (10.0, 8.0)),
        ((10.0, 8.0), (0.0, 8.0)),
        ((0.0, 8.0), (0.0, 0.0)),
        ((6.0, 5.5), (7.5, 5.5)),
        ((7.5, 5.5), (7.5, 6.5)),
        ((2.0, 1.0), (2.4, 1.0)),
        ((2.4, 1.0), (2.4, 1.4)),
    ]);
    // Nothing within the laser's 80 m: 80 m.
    rig::range_at(&segs, (x, y), a, rig::Hits::PastOrigin).min(80.0)
}

/// One FLASER line (181 beams, 1°) seen from (x, y, θ), with that pose as
/// both the laser pose and the odometry, stamped `t` seconds.
fn flaser_at(x: f64, y: f64, theta: f64, t: f64) -> String {
    let mut s = String::from("FLASER 181");
    for i in 0..181 {
        let a = theta + (f64::from(i) - 90.0).to_radians();
        s += &format!(" {:.3}", room_range(x, y, a));
    }
    s += &format!(" {x:.4} {y:.4} {theta:.5} {x:.4} {y:.4} {theta:.5} {t:.6} host {t:.6}");
    s
}

/// The robot's straight run through the room: scan k at (2 + 0.05 k, 4).
fn room_log(scans: usize) -> Vec<String> {
    (0..scans)
        .map(|k| flaser_at(2.0 + 0.05 * k as f64, 4.0, 0.0, 100.0 + 0.2 * k as f64))
        .collect()
}

fn write_lines(path: &Path, lines: &[String]) {
    std::fs::write(path, lines.join("\n") + "\n").expect("log");
}

fn summary(out: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(out.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).expect("json")
}

fn tum_positions(out: &Path) -> Vec<(f64, f64)> {
    std::fs::read_to_string(out.join("trajectory.tum"))
        .expect("trajectory")
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let v: Vec<f64> = l
                .split_whitespace()
                .filter_map(|t| t.parse().ok())
                .collect();
            (v[1], v[2])
        })
        .collect()
}

#[test]
fn replay_refuses_an_absurd_pose_with_a_warning_naming_its_line_and_maps_on() {
    let dir = rig::scratch("hardening", "absurd-pose");
    let log = dir.join("absurd.log");
    let mut lines = room_log(40);
    // Line 21: a FLASER whose poses say 100 km on both axes (as a corrupt
    // log did: the grid's dense index asked for ~16 GB and aborted).
    lines[20] = flaser_at(2.0 + 0.05 * 20.0, 4.0, 0.0, 104.0).replace(
        " 3.0000 4.0000 0.00000 3.0000 4.0000 0.00000",
        " 100000.0 100000.0 0.0 100000.0 100000.0 0.0",
    );
    assert!(lines[20].contains("100000.0"), "{}", lines[20]);
    write_lines(&log, &lines);
    let out = dir.join("out");
    let (r, err) = replay_into(&log, &out, &[]);
    assert!(r.status.success(), "replay failed ({:?}): {err}", r.status);
    assert!(
        err.lines()
            .any(|l| l.contains("line 21") && l.contains("beyond the map's extent")),
        "no warning naming line 21:\n{err}"
    );
    let s = summary(&out);
    assert_eq!(s["scans"], 40);
    assert_eq!(s["refused_poses"], 1);
    assert_eq!(s["scans_beyond_extent"], 0);
    for (x, y) in tum_positions(&out) {
        assert!(
            x.abs() < 20.0 && y.abs() < 20.0,
            "pose ({x}, {y}) in the trajectory"
        );
    }
}

#[test]
fn replay_refuses_a_jump_longer_than_the_extent() {
    let dir = rig::scratch("hardening", "jump");
    let log = dir.join("jump.log");
    let mut lines = room_log(30);
    // Inside a 50 m extent, but 60 m from the pose before it.
    lines[10] = lines[10].replace(
        " 2.5000 4.0000 0.00000 2.5000 4.0000 0.00000",
        " 2.5 4.0 0.0 -40.0 -40.0 0.0",
    );
    assert!(lines[10].contains("-40.0"), "{}", lines[10]);
    write_lines(&log, &lines);
    let out = dir.join("out");
    let (r, err) = replay_into(&log, &out, &["--max-extent", "50"]);
    assert!(r.status.success(), "{err}");
    assert!(
        err.lines()
            .any(|l| l.contains("line 11") && l.contains("jumps")),
        "no jump warning naming line 11:\n{err}"
    );
    assert_eq!(summary(&out)["refused_poses"], 1);
    let r = fusemapd(&["replay", "x.log", "--max-extent", "nan"], &[]);
    assert_eq!(r.status.code(), Some(1), "{}", text(&r.stderr));
}

#[test]
fn the_mapper_never_allocates_for_a_pose_beyond_its_extent() {
    use fusemap::hal::sample::{BeamStatus, LaserScan, Pose2, Stamp};
    use fusemap::mapping::{Mapper, MapperConfig};
    let mut mapper = Mapper::new(MapperConfig::default());
    let ranges: Vec<f32> = (0..181)
        .map(|i| room_range(3.0, 4.0, (f64::from(i) - 90.0).to_radians()) as f32)
        .collect();
    let scan = LaserScan {
        stamp: Stamp(0),
        mount: Pose2::IDENTITY,
        angle_min_rad: -std::f64::consts::FRAC_PI_2,
        angle_increment_rad: std::f64::consts::PI / 180.0,
        max_range_m: 80.0,
        status: vec![BeamStatus::Valid; ranges.len()],
        ranges_m: ranges,
    };
    mapper.integrate_laser(&scan, &Pose2::new(3.0, 4.0, 0.0));
    let laser = mapper.laser_map().memory_bytes();
    let fused = mapper.fused_map().memory_bytes();
    // Far, but with cell indices inside i32 (the ray walk's own limit).
    for p in [
        Pose2::new(1e5, 1e5, 0.3),
        Pose2::new(-3e6, 2e6, 1.0),
        Pose2::new(1e7, -1e7, 2.0),
    ] {
        mapper.integrate_laser(&scan, &p);
    }
    assert_eq!(mapper.laser_map().memory_bytes(), laser);
    assert_eq!(mapper.fused_map().memory_bytes(), fused);
    // Refused whole, before any cell is walked.
    assert_eq!(mapper.stats().out_of_extent, 3);
}

#[test]
fn replay_of_a_file_without_scans_or_an_empty_log_exits_1_saying_what_it_found() {
    let dir = rig::scratch("hardening", "no-scans");
    let empty = dir.join("empty.log");
    std::fs::write(&empty, b"").expect("empty");
    let blank = dir.join("blank.log");
    std::fs::write(&blank, b"\n\n  \n").expect("blank");
    let odom_only = dir.join("odom.log");
    std::fs::write(
        &odom_only,
        "# a comment\nODOM 1 2 0.1 0 0 0 5.0 h 5.0\nPARAM a b\n",
    )
    .expect("odom");
    for (log, says) in [
        (Path::new("/etc/passwd"), "unknown messages"),
        (empty.as_path(), "empty"),
        (blank.as_path(), "blank lines"),
        (odom_only.as_path(), "1 ODOM, 1 PARAM, 1 comment"),
    ] {
        let out = dir.join("out");
        let (r, err) = replay_into(log, &out, &[]);
        assert_eq!(r.status.code(), Some(1), "{}: {err}", log.display());
        assert!(
            err.contains("no laser scans") || err.contains("empty"),
            "{err}"
        );
        assert!(
            err.contains(says),
            "{}: expected {says:?} in {err}",
            log.display()
        );
        assert!(!out.exists(), "nothing written for {}", log.display());
    }
}

#[test]
fn replay_refuses_an_unwritable_out_before_reading_the_log() {
    let dir = rig::scratch("hardening", "bad-out");
    let file = dir.join("a-file");
    std::fs::write(&file, b"x").expect("file");
    for out in [file.clone(), file.join("sub")] {
        // The log does not exist: an error about it would mean it was read first.
        let (r, err) = replay_into(Path::new("/nonexistent/fusemap.log"), &out, &[]);
        assert_eq!(r.status.code(), Some(1), "{err}");
        assert!(err.contains("--out"), "{err}");
        assert!(
            !err.contains("opening") && !err.contains("No such file"),
            "the log was opened first: {err}"
        );
    }
}

#[test]
fn replay_counts_and_warns_about_timestamps_going_backwards() {
    let dir = rig::scratch("hardening", "backwards");
    let log = dir.join("back.log");
    let mut lines = room_log(30);
    // Line 16 claims to be 50 s older than the scans around it.
    lines[15] = flaser_at(2.75, 4.0, 0.0, 53.0);
    write_lines(&log, &lines);
    let out = dir.join("out");
    let (r, err) = replay_into(&log, &out, &[]);
    assert!(r.status.success(), "{err}");
    assert!(
        err.lines()
            .any(|l| l.contains("line 16") && l.contains("back")),
        "no warning naming line 16:\n{err}"
    );
    assert!(
        text(&r.stdout).contains("1 stamps going backwards"),
        "{}",
        text(&r.stdout)
    );
    let s = summary(&out);
    assert_eq!(s["stamps_backwards"], 1);
    // The span of the log, not last minus first (which the stamp at line 16
    // does not change) nor anything negative.
    let span = s["log_duration_s"].as_f64().expect("duration");
    assert!((span - (105.8 - 53.0)).abs() < 1e-6, "{span}");
    assert!(s["real_time_factor"].as_f64().expect("factor") >= 0.0);
}

#[test]
fn odometry_interpolates_between_stamps_292_years_apart() {
    use fusemap::hal::sample::Pose2;
    use fusemap::io::carmen::{parse_stamp, OdometryTrack};
    let (a, b) = (
        parse_stamp("-9000000000.0").expect("stamp"),
        parse_stamp("9000000000.0").expect("stamp"),
    );
    let track = OdometryTrack::new(vec![
        (a, Pose2::new(0.0, 0.0, 0.0)),
        (b, Pose2::new(10.0, 2.0, 0.0)),
    ]);
    let mid = track
        .at(parse_stamp("0").expect("stamp"))
        .expect("inside the track");
    assert!(
        (mid.x_m - 5.0).abs() < 1e-9 && (mid.y_m - 1.0).abs() < 1e-9,
        "{mid:?}"
    );
}

// ------------------------------------------------------------------- config

/// Writes the config `path`: the base on `base_device`, the laser on
/// /dev/null (a character device), the output in `output_dir` when given,
/// then the lines `extra`.
fn device_toml(path: &Path, base_device: &Path, output_dir: Option<&Path>, extra: &str) {
    let mut text = format!(
        "[base]\ndevice = \"{}\"\n[laser]\ndevice = \"/dev/null\"\n",
        base_device.display()
    );
    if let Some(out) = output_dir {
        text += &format!("[output]\ndir = \"{}\"\n", out.display());
    }
    text += extra;
    std::fs::write(path, text).expect("config");
}

/// A config whose devices are /dev/null (a character device) unless given.
fn robot_toml(dir: &Path, extra: &str) -> PathBuf {
    let p = dir.join("robot.toml");
    device_toml(&p, Path::new("/dev/null"), Some(&dir.join("maps")), extra);
    p
}

/// Runs `fusemapd check-config` with `args` then `cfg`: what it returned
/// and its stderr.
fn check_config(args: &[&str], cfg: &Path) -> (Output, String) {
    let mut all = vec!["check-config"];
    all.extend_from_slice(args);
    all.push(cfg.to_str().expect("path"));
    let r = fusemapd(&all, &[]);
    let err = text(&r.stderr);
    (r, err)
}

#[test]
fn check_config_refuses_a_device_that_is_not_a_character_device_and_an_unwritable_output_dir() {
    let dir = rig::scratch("hardening", "check-config");
    let good = robot_toml(&dir, "");
    let (r, _) = check_config(&[], &good);
    assert!(r.status.success(), "{}", text(&r.stderr));

    let regular = dir.join("ttyFAKE");
    std::fs::write(&regular, b"").expect("file");
    let bad_dev = dir.join("bad-dev.toml");
    device_toml(&bad_dev, &regular, None, "");
    let (r, err) = check_config(&[], &bad_dev);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(
        err.contains("base.device") && err.contains("not a character device"),
        "{err}"
    );
    let (r, _) = check_config(&["--no-devices"], &bad_dev);
    assert!(
        r.status.success(),
        "--no-devices checks values only: {}",
        text(&r.stderr)
    );

    let bad_out = dir.join("bad-out.toml");
    device_toml(&bad_out, Path::new("/dev/null"), Some(&regular), "");
    let (r, err) = check_config(&[], &bad_out);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(
        err.contains("output.dir") && err.contains("not a directory"),
        "{err}"
    );
}

#[test]
fn check_config_refuses_a_matcher_cell_of_zero_naming_its_line() {
    let dir = rig::scratch("hardening", "matcher-zero");
    let cfg = robot_toml(&dir, "[matcher]   # the scan matcher\ncell_size_m = 0.0\n");
    let (r, err) = check_config(&["--no-devices"], &cfg);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("line 8: key `matcher.cell_size_m`"), "{err}");
}

#[test]
fn run_refuses_a_duration_it_cannot_represent_without_panicking() {
    let dir = rig::scratch("hardening", "duration");
    let cfg = robot_toml(&dir, "");
    for d in ["1e20", "inf", "-1", "0"] {
        let arg = format!("--duration={d}");
        let r = fusemapd(&["run", "--config", cfg.to_str().expect("path"), &arg], &[]);
        let err = text(&r.stderr);
        assert_eq!(r.status.code(), Some(1), "--duration {d}: {err}");
        assert!(
            err.contains("--duration") && !err.contains("panicked"),
            "{err}"
        );
    }
}

// ------------------------------------------------------------------ logging

/// Runs `fusemapd` with stderr into a file, that file named by
/// `JOURNAL_STREAM` as systemd names the journal's stream (or a wrong
/// inode when `matching` is false); returns stderr.
fn under_journald(args: &[&str], rust_log: &str, matching: bool) -> (Option<i32>, String) {
    use std::os::unix::fs::MetadataExt;
    let dir = rig::scratch(
        "hardening",
        &format!("journal-{}", args.len() + usize::from(matching)),
    );
    let path = dir.join("stderr");
    let file = std::fs::File::create(&path).expect("stderr file");
    let m = file.metadata().expect("stat");
    let stream = format!("{}:{}", m.dev(), m.ino() + u64::from(!matching));
    let status = rig::fusemapd()
        .args(args)
        .env("JOURNAL_STREAM", stream)
        .env("RUST_LOG", rust_log)
        .stdout(std::process::Stdio::null())
        .stderr(file)
        .status()
        .expect("fusemapd runs");
    (
        status.code(),
        std::fs::read_to_string(&path).expect("stderr"),
    )
}

#[test]
fn under_journald_every_line_carries_its_priority_and_no_timestamp() {
    let dir = rig::scratch("hardening", "journal-log");
    let log = dir.join("one-bad-line.log");
    let mut lines = room_log(12);
    lines.insert(3, "ODOM 1 2".to_string());
    write_lines(&log, &lines);
    let out = dir.join("out");
    let args = [
        "replay",
        log.to_str().expect("path"),
        "--out",
        out.to_str().expect("path"),
    ];
    let (code, err) = under_journald(&args, "debug", true);
    assert_eq!(code, Some(0), "{err}");
    let lines: Vec<&str> = err.lines().collect();
    assert!(!lines.is_empty());
    for l in &lines {
        let prio = l
            .strip_prefix('<')
            .and_then(|r| r.split_once('>'))
            .map(|(p, _)| p);
        assert!(
            matches!(prio, Some("3" | "4" | "6" | "7")),
            "no priority: {l:?}"
        );
        let rest = &l[3..];
        assert!(
            !rest.starts_with(|c: char| c.is_ascii_digit()) && !rest.contains("Z "),
            "a timestamp: {l:?}"
        );
        assert!(!l.contains('\u{1b}'), "colour in the journal: {l:?}");
    }
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("<4>") && l.contains("line 4")),
        "{err}"
    );
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("<6>") && l.contains("replaying")),
        "{err}"
    );
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("<7>") && l.contains("read the log")),
        "{err}"
    );

    // Our own error line too.
    let (code, err) = under_journald(
        &[
            "replay",
            "/etc/passwd",
            "--out",
            out.to_str().expect("path"),
        ],
        "info",
        true,
    );
    assert_eq!(code, Some(1));
    assert!(
        err.lines().any(|l| l.starts_with("<3>fusemapd: error:")),
        "{err}"
    );

    // JOURNAL_STREAM naming another file (a child's redirected stderr):
    // the plain format, with timestamps.
    let (_, err) = under_journald(&args, "info", false);
    assert!(err.lines().all(|l| !l.starts_with('<')), "{err}");
    assert!(
        err.lines()
            .any(|l| l.starts_with(|c: char| c.is_ascii_digit())),
        "{err}"
    );
}

#[test]
fn an_invalid_rust_log_is_reported_not_ignored() {
    let r = fusemapd(
        &["replay", "/nonexistent.log"],
        &[("RUST_LOG", Some("fusemap=loud"))],
    );
    let err = text(&r.stderr);
    assert!(
        err.contains("RUST_LOG") && err.contains("fusemap=loud") && err.contains("info"),
        "{err}"
    );
    let r = fusemapd(
        &["replay", "/nonexistent.log"],
        &[("RUST_LOG", Some("warn"))],
    );
    assert!(!text(&r.stderr).contains("RUST_LOG"), "{}", text(&r.stderr));
}

#[test]
fn no_color_turns_colour_off_on_a_terminal() {
    // `script` gives the child a terminal; without NO_COLOR the warning of
    // a bad RUST_LOG comes in colour, with it in plain text.
    if Command::new("script").arg("--version").output().is_err() {
        eprintln!("script (util-linux) is not installed: skipped");
        return;
    }
    let bin = rig::FUSEMAPD;
    let run = |no_color: Option<&str>| {
        let mut cmd = Command::new("script");
        cmd.args([
            "-q",
            "-e",
            "-c",
            &format!("{bin} replay /nonexistent.log"),
            "/dev/null",
        ])
        .env("RUST_LOG", "fusemap=loud")
        .env_remove("JOURNAL_STREAM")
        .env_remove("NO_COLOR");
        if let Some(v) = no_color {
            cmd.env("NO_COLOR", v);
        }
        text(&cmd.output().expect("script").stdout)
    };
    let coloured = run(None);
    assert!(coloured.contains("RUST_LOG"), "{coloured}");
    assert!(
        coloured.contains('\u{1b}'),
        "a terminal without NO_COLOR gets colour: {coloured:?}"
    );
    let plain = run(Some("1"));
    assert!(plain.contains("RUST_LOG"), "{plain}");
    assert!(!plain.contains('\u{1b}'), "NO_COLOR=1: {plain:?}");
    // An empty NO_COLOR does not count (no-color.org).
    assert!(run(Some("")).contains('\u{1b}'));
}

#[test]
fn replay_and_sim_remove_the_temp_files_a_killed_run_left() {
    let dir = rig::scratch("hardening", "stale-temps");
    let log = dir.join("x.log");
    let mut lines = String::new();
    for i in 0..30 {
        let t = 100.0 + f64::from(i) * 0.2;
        let ranges: Vec<String> = (0..181).map(|_| "3.0".to_string()).collect();
        lines.push_str(&format!(
            "FLASER 181 {} 0.0 0.0 0.0 0.0 0.0 0.0 {t:.3} host {t:.3}\n",
            ranges.join(" ")
        ));
    }
    std::fs::write(&log, lines).expect("log");
    for sub in ["replay", "sim"] {
        let out = dir.join(format!("out-{sub}"));
        std::fs::create_dir_all(out.join("gen/00000007.4000000000.1.tmp")).expect("half gen");
        std::fs::write(out.join("laser.pgm.4000000000.2.tmp"), b"half").expect("temp");
        let args: Vec<String> = match sub {
            "replay" => vec!["replay".into(), log.display().to_string()],
            _ => vec!["sim".into(), "--duration".into(), "5".into()],
        };
        let mut argv: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = out.display().to_string();
        argv.extend(["--out", o.as_str()]);
        let r = fusemapd(&argv, &[]);
        assert!(r.status.success(), "{sub}: {}", text(&r.stderr));
        assert!(!out.join("laser.pgm.4000000000.2.tmp").exists(), "{sub}");
        assert!(!out.join("gen/00000007.4000000000.1.tmp").exists(), "{sub}");
        assert!(
            out.join("current").is_dir(),
            "{sub}: a generation was written"
        );
    }
}
