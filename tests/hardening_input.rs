//! Bad input and the systemd set-up: absurd poses and empty or broken logs
//! in replay, configuration values out of range, the log format under
//! journald, the units' sandbox, and what the repository ignores. Each test
//! runs the real binary or the library on input an outside audit tried.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fusemap-hardening-{}-{}", name, std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// Runs `fusemapd` with `args` and the environment changes `env` (a `None`
/// value removes the variable), without a terminal.
fn fusemapd(args: &[&str], env: &[(&str, Option<&str>)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_fusemapd"));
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

// ------------------------------------------------------------ the repository

#[test]
fn gitignore_covers_the_default_outputs_of_sim_and_replay() {
    let ignore = std::fs::read_to_string(repo(".gitignore")).expect(".gitignore");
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
    let readme = std::fs::read_to_string(repo("README.md")).expect("README");
    for unit in UNITS {
        let body = std::fs::read_to_string(repo(&format!("config/{unit}"))).expect("unit");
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
    let dir = scratch("units");
    // verify checks that the binary exists: point the units at the one built.
    let bin = env!("CARGO_BIN_EXE_fusemapd");
    for unit in UNITS {
        let body = std::fs::read_to_string(repo(&format!("config/{unit}"))).expect("unit");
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

// ------------------------------------------------------------------- config

/// A config whose devices are /dev/null (a character device) unless given.
fn robot_toml(dir: &Path, extra: &str) -> PathBuf {
    let out = dir.join("maps");
    let p = dir.join("robot.toml");
    std::fs::write(
        &p,
        format!(
            "[base]\ndevice = \"/dev/null\"\n[laser]\ndevice = \"/dev/null\"\n[output]\ndir = \"{}\"\n{extra}",
            out.display()
        ),
    )
    .expect("config");
    p
}

#[test]
fn check_config_refuses_a_device_that_is_not_a_character_device_and_an_unwritable_output_dir() {
    let dir = scratch("check-config");
    let good = robot_toml(&dir, "");
    let r = fusemapd(&["check-config", good.to_str().expect("path")], &[]);
    assert!(r.status.success(), "{}", text(&r.stderr));

    let regular = dir.join("ttyFAKE");
    std::fs::write(&regular, b"").expect("file");
    let bad_dev = dir.join("bad-dev.toml");
    std::fs::write(
        &bad_dev,
        format!(
            "[base]\ndevice = \"{}\"\n[laser]\ndevice = \"/dev/null\"\n",
            regular.display()
        ),
    )
    .expect("config");
    let r = fusemapd(&["check-config", bad_dev.to_str().expect("path")], &[]);
    let err = text(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(
        err.contains("base.device") && err.contains("not a character device"),
        "{err}"
    );
    let r = fusemapd(
        &[
            "check-config",
            "--no-devices",
            bad_dev.to_str().expect("path"),
        ],
        &[],
    );
    assert!(
        r.status.success(),
        "--no-devices checks values only: {}",
        text(&r.stderr)
    );

    let bad_out = dir.join("bad-out.toml");
    std::fs::write(
        &bad_out,
        format!(
            "[base]\ndevice = \"/dev/null\"\n[laser]\ndevice = \"/dev/null\"\n[output]\ndir = \"{}\"\n",
            regular.display()
        ),
    )
    .expect("config");
    let r = fusemapd(&["check-config", bad_out.to_str().expect("path")], &[]);
    let err = text(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(
        err.contains("output.dir") && err.contains("not a directory"),
        "{err}"
    );
}

#[test]
fn check_config_refuses_a_matcher_cell_of_zero_naming_its_line() {
    let dir = scratch("matcher-zero");
    let cfg = robot_toml(&dir, "[matcher]   # the scan matcher\ncell_size_m = 0.0\n");
    let r = fusemapd(
        &["check-config", "--no-devices", cfg.to_str().expect("path")],
        &[],
    );
    let err = text(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("line 8: key `matcher.cell_size_m`"), "{err}");
}

#[test]
fn run_refuses_a_duration_it_cannot_represent_without_panicking() {
    let dir = scratch("duration");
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
