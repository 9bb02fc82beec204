//! The soak benchmark's instruments, on a short run: memory sampled in
//! simulated time, the series a long run must not keep, and the report.

use std::time::Duration;

use fusemap::runtime::simrun::{run_sim, SimOptions, TRUTH_PERIOD};
use fusemap::sim::World;
use fusemap::soak::{run_soak, SoakOptions};

use crate::rig;

#[test]
fn memory_is_sampled_in_simulated_time_and_commands_are_kept_only_when_asked() {
    let world = World::default_world().expect("world");
    let opts = SimOptions {
        keep_commands: false,
        memory_every: Some(Duration::from_secs(5)),
        ..SimOptions::new(
            world,
            Duration::from_secs(30),
            rig::out_dir("soak", "sampled"),
        )
    };
    let o = run_sim(&rig::sim_config(), &opts).expect("sim");
    assert!(o.commands.is_empty(), "{} commands kept", o.commands.len());
    // 0, 5, ... 25 s (and 30 s if the last sample lands on the end).
    assert!(
        (6..=7).contains(&o.memory.len()),
        "{} samples: {:?}",
        o.memory.len(),
        o.memory
    );
    for w in o.memory.windows(2) {
        let dt = w[1].sim_s - w[0].sim_s;
        assert!((dt - 5.0).abs() < 0.05, "samples {dt} s apart");
    }
    assert!(o.memory.iter().all(|m| m.rss_bytes > 1 << 20));
    // The true trajectory is kept every 100 ms, and still scores the run.
    let span = o.truth.last().expect("truth").0.since(o.truth[0].0);
    let expected = span.as_secs_f64() / TRUTH_PERIOD.as_secs_f64() + 1.0;
    assert!(
        (o.truth.len() as f64 - expected).abs() <= 1.0,
        "{} true poses over {span:?}",
        o.truth.len()
    );
    let sim = o.summary.sim.expect("sim report");
    assert!(
        sim.poses_compared as usize + 3 >= o.trajectory.len(),
        "{} of {} poses scored",
        sim.poses_compared,
        o.trajectory.len()
    );
    let _ = std::fs::remove_dir_all(&opts.out_dir);
}

#[test]
fn a_short_soak_reports_its_samples_and_a_slope_and_writes_soak_json() {
    let dir = rig::out_dir("soak", "report");
    let opts = SoakOptions {
        world_name: "default".into(),
        world: World::default_world().expect("world"),
        duration: Duration::from_secs(60),
        every: Duration::from_secs(10),
        seed: 2,
        out_dir: dir.clone(),
        progress: false,
        stop: None,
        command: "test".into(),
    };
    let r = run_soak(&rig::sim_config(), &opts).expect("soak");
    assert!(r.samples.len() >= 6, "{} samples", r.samples.len());
    assert!(
        (r.sim_hours * 3600.0 - 60.0).abs() < 1.0,
        "{} h",
        r.sim_hours
    );
    assert!(
        (r.warm_up_h * 3600.0 - 15.0).abs() < 1.0,
        "{} h",
        r.warm_up_h
    );
    assert!(r.rss_peak_mib >= r.rss_first_mib && r.rss_peak_mib >= r.rss_last_mib);
    assert!(r.slope_mib_per_h.is_finite());
    assert!(r.journal_mib_per_h > 0.0 && r.maps_mib > 0.0, "{r:?}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("soak.json")).expect("soak.json"))
            .expect("json");
    assert_eq!(
        json["samples"].as_array().map(Vec::len),
        Some(r.samples.len())
    );
    assert!(r.table().contains("MiB/h"), "{}", r.table());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_long_run_holds_only_a_recent_window_of_the_trajectory_and_writes_every_pose() {
    use fusemap::pipeline::RECENT_POSES;
    let world = World::default_world().expect("world");
    let opts = SimOptions {
        keep_commands: false,
        end_when_explored: false,
        load_trajectories: false,
        ..SimOptions::new(
            world,
            Duration::from_secs(240),
            rig::out_dir("soak", "bounded"),
        )
    };
    let o = run_sim(&rig::sim_config(), &opts).expect("sim");
    let scans = o.summary.mapping.scans;
    assert!(
        scans > 3 * RECENT_POSES as u64,
        "{scans} scans: long enough to outgrow the window"
    );
    // In memory: the window, nothing waiting for the writer.
    assert!(
        o.pipeline.poses_held() <= RECENT_POSES,
        "{} poses held after {scans} scans",
        o.pipeline.poses_held()
    );
    assert_eq!(o.pipeline.pose_count(), scans);
    assert!(
        o.trajectory.is_empty() && o.truth.is_empty(),
        "left on disk"
    );
    // On disk: every pose, in order, the last the pipeline's last.
    let written =
        fusemap::io::tum::read(&opts.out_dir.join("trajectory.tum")).expect("trajectory.tum");
    assert_eq!(written.len() as u64, scans);
    assert!(written.windows(2).all(|w| w[0].0 < w[1].0));
    let (t, p) = o.pipeline.last_pose().expect("a pose");
    let (wt, wp) = *written.last().expect("poses");
    assert!((wt.0 - t.0).abs() <= 500, "{wt:?} {t:?}");
    assert!((wp.x_m - p.x_m).abs() < 1e-5 && (wp.y_m - p.y_m).abs() < 1e-5);
    // The truth likewise, every 100 ms of the run.
    let truth = fusemap::io::tum::read(&opts.out_dir.join("truth.tum")).expect("truth.tum");
    let expected = 240.0 / TRUTH_PERIOD.as_secs_f64();
    assert!(
        (truth.len() as f64 - expected).abs() <= 2.0,
        "{} true poses",
        truth.len()
    );
    let sim = o.summary.sim.expect("sim report");
    assert!(
        sim.poses_compared + 3 >= scans,
        "{} of {scans} scored",
        sim.poses_compared
    );
    let _ = std::fs::remove_dir_all(&opts.out_dir);
}
