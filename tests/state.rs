//! State files (`docs/outputs.md`, "State files"): a run in simulated time
//! leaves `maps.state` (and with loop closure `graph.state`) in its last
//! generation; a resume from them gives back both grids' log-odds exactly
//! and the pose graph whole, so a run stopped and resumed goes on with the
//! same graph and closes loops against the nodes from before the stop. A
//! torn or damaged state file, or none (a checkpoint from before them),
//! leaves the resume to the PGM pictures as before.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use fusemap::config::Config;
use fusemap::control::DriveMode;
use fusemap::graph::EdgeKind;
use fusemap::hal::sample::{wrap_angle, Pose2, Stamp};
use fusemap::io::checkpoint;
use fusemap::io::state::{GRAPH_STATE, MAPS_STATE};
use fusemap::mapping::OccupancyGrid;
use fusemap::matching::relocalise::RelocaliseConfig;
use fusemap::pipeline::Pipeline;
use fusemap::runtime::simrun::{run_sim, SimOptions, SimOutcome};
use fusemap::sim::World;

use crate::rig;

fn out_dir(name: &str) -> PathBuf {
    static RUNS: AtomicUsize = AtomicUsize::new(0);
    let n = RUNS.fetch_add(1, Ordering::Relaxed);
    rig::out_dir("state", &format!("{name}-{n}"))
}

fn config(loops: bool) -> Config {
    let mut cfg = rig::sim_config();
    cfg.loops.enabled = loops;
    cfg.control.mode = DriveMode::WallFollow;
    cfg
}

fn sim(cfg: &Config, world: World, duration_s: f64, dir: &Path, resume: bool) -> SimOutcome {
    let opts = SimOptions {
        resume,
        ..rig::seeded(world, duration_s, 1, dir.to_path_buf())
    };
    run_sim(cfg, &opts).unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()))
}

/// Cells (with a value other than the prior) that differ between `a` and
/// `b`, and the cells `a` knows.
fn differing(a: &OccupancyGrid, b: &OccupancyGrid) -> (usize, usize) {
    let (mut diff, mut known) = (0, 0);
    a.for_each_known(|c, v| {
        known += 1;
        diff += usize::from(b.units(c) != v);
    });
    b.for_each_known(|c, _| diff += usize::from(a.units(c) == 0));
    (diff, known)
}

fn resumed(
    cfg: &Config,
    ckpt: &checkpoint::Checkpoint,
) -> (Pipeline, fusemap::pipeline::ResumeInfo) {
    let mut p = Pipeline::new(cfg.pipeline_config());
    let r = p
        .resume(ckpt, &RelocaliseConfig::default())
        .expect("resume");
    (p, r)
}

#[test]
fn a_resume_from_the_state_file_gives_both_grids_back_unit_for_unit() {
    let cfg = config(false);
    let dir = out_dir("exact");
    let o = sim(
        &cfg,
        World::default_world().expect("world"),
        60.0,
        &dir,
        false,
    );
    let ckpt = checkpoint::read(&dir).expect("checkpoint");
    assert!(ckpt.refused.is_empty(), "{:?}", ckpt.refused);
    assert!(
        ckpt.maps_state.is_some(),
        "the last generation has maps.state"
    );
    assert!(ckpt.graph_state.is_none(), "no graph without loop closure");
    let (p, r) = resumed(&cfg, &ckpt);
    assert!(r.exact_maps);
    let run = o.pipeline.mapper();
    for (name, a, b) in [
        ("m_l", run.laser_map(), p.mapper().laser_map()),
        ("m_f", run.fused_map(), p.mapper().fused_map()),
    ] {
        let (diff, known) = differing(a, b);
        assert!(known > 5_000, "{name}: {known} cells mapped");
        assert_eq!(diff, 0, "{name}: {diff} of {known} cells differ");
    }
    // The picture alone is not the state: the same classes, other values.
    let mut picture = ckpt.clone();
    picture.maps_state = None;
    let (q, r) = resumed(&cfg, &picture);
    assert!(!r.exact_maps);
    let (diff, known) = differing(run.laser_map(), q.mapper().laser_map());
    assert!(diff > 0, "from the PGM: {diff} of {known} cells differ");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Cuts the file behind `current/name` to half its length.
fn tear(dir: &Path, name: &str) {
    let p = dir.join("current").join(name);
    let bytes = std::fs::read(&p).expect("state file");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).expect("tear");
}

/// Flips one bit in the middle of the file behind `current/name`.
fn damage(dir: &Path, name: &str) {
    let p = dir.join("current").join(name);
    let mut bytes = std::fs::read(&p).expect("state file");
    let k = bytes.len() / 2;
    bytes[k] ^= 0x04;
    std::fs::write(&p, &bytes).expect("damage");
}

#[test]
fn a_torn_or_damaged_state_file_falls_back_to_the_pictures_with_a_warning() {
    let cfg = config(true);
    let dir = out_dir("torn");
    let world = World::default_world().expect("world");
    let o = sim(&cfg, world.clone(), 40.0, &dir, false);
    assert!(dir.join("current").join(GRAPH_STATE).is_file());
    tear(&dir, MAPS_STATE);
    damage(&dir, GRAPH_STATE);
    let ckpt = checkpoint::read(&dir).expect("the pictures still read");
    assert!(ckpt.maps_state.is_none() && ckpt.graph_state.is_none());
    assert_eq!(ckpt.refused.len(), 2, "{:?}", ckpt.refused);
    assert!(ckpt.refused[0].contains("maps.state") && ckpt.refused[0].contains("torn"));
    assert!(ckpt.refused[1].contains("graph.state") && ckpt.refused[1].contains("checksum"));
    let (p, r) = resumed(&cfg, &ckpt);
    assert!(!r.exact_maps);
    assert_eq!(r.graph_nodes, None);
    // The classes of the pictures (with loop closure, the maps redrawn at
    // the optimised poses), as a resume from them always gave.
    let (mut same, mut known) = (0, 0);
    let pictured = o.pipeline.output_mapper().laser_map();
    pictured.for_each_known(|c, v| {
        let class = pictured.classify_units(v);
        if class != fusemap::mapping::Occupancy::Unknown {
            known += 1;
            same += usize::from(p.mapper().laser_map().occupancy(c) == class);
        }
    });
    assert_eq!(same, known, "classes of the {known} known cells");
    // The daemon resumes from them too, and its next generation has whole
    // state files again.
    let before = o.pipeline.pose_count();
    let o2 = sim(&cfg, world, 10.0, &dir, true);
    assert!(o2.pipeline.pose_count() > before);
    let ckpt = checkpoint::read(&dir).expect("checkpoint");
    assert!(ckpt.refused.is_empty(), "{:?}", ckpt.refused);
    assert!(ckpt.maps_state.is_some());
    // A new graph, begun after the poses loaded from the pictures.
    let g = ckpt.graph_state.expect("graph.state");
    assert_eq!(g.first_scan, before);
    assert_eq!(g.first_scan + g.scans(), o2.pipeline.pose_count());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_checkpoint_from_before_state_files_still_resumes() {
    let cfg = config(false);
    let dir = out_dir("old");
    let world = World::default_world().expect("world");
    let o = sim(&cfg, world.clone(), 30.0, &dir, false);
    std::fs::remove_file(dir.join("current").join(MAPS_STATE)).expect("remove");
    let ckpt = checkpoint::read(&dir).expect("checkpoint");
    assert!(ckpt.maps_state.is_none());
    assert!(
        ckpt.refused.is_empty(),
        "a missing state file is no warning"
    );
    let (_, r) = resumed(&cfg, &ckpt);
    assert!(!r.exact_maps);
    assert!(r.laser_cells.0 > 100, "{:?}", r.laser_cells);
    let before = o.pipeline.pose_count();
    let o2 = sim(&cfg, world, 10.0, &dir, true);
    assert_eq!(o2.pipeline.loaded_poses(), before);
    assert!(o2.pipeline.pose_count() > before);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The true pose at `t` (the nearest sample at or before it).
fn truth_at(truth: &[(Stamp, Pose2)], t: Stamp) -> Pose2 {
    let i = truth.partition_point(|(s, _)| *s <= t);
    truth[i.saturating_sub(1).min(truth.len() - 1)].1
}

#[test]
fn with_loops_a_run_stopped_and_resumed_keeps_its_graph_and_closes_loops_against_it() {
    // The ring's outer lap takes about 260 s (tests/loops.rs): stopped
    // half-way, the loops at the lap's end close in the resumed run.
    let cfg = config(true);
    let dir = out_dir("ring");
    let world = rig::library_world("ring");
    let start = world.start();
    let o1 = sim(&cfg, world.clone(), 150.0, &dir, false);
    let ckpt = checkpoint::read(&dir).expect("checkpoint");
    let g = ckpt.graph_state.clone().expect("graph.state");
    let n1 = g.nodes.len();
    let b1 = o1
        .pipeline
        .loops()
        .and_then(|l| l.backend())
        .expect("inline");
    assert_eq!(n1, b1.node_count());
    assert_eq!(
        g.solution.poses.as_slice(),
        b1.estimates(),
        "the final solve's poses"
    );
    // Restored, the graph is the one the run ended with.
    let (p, r) = resumed(&cfg, &ckpt);
    assert_eq!(r.graph_nodes, Some(n1));
    let b = p.loops().and_then(|l| l.backend()).expect("inline");
    assert_eq!(b.estimates(), b1.estimates());
    assert_eq!(b.edges(), b1.edges());

    // On from where the robot stood.
    let last = o1.truth.last().expect("truth").1;
    let o2 = sim(
        &cfg,
        world.with_start(start.compose(&last)),
        150.0,
        &dir,
        true,
    );
    assert!(
        o2.pipeline.relocalisation().is_some_and(|r| r.accepted),
        "relocalised in the loaded map"
    );
    let b2 = o2
        .pipeline
        .loops()
        .and_then(|l| l.backend())
        .expect("inline");
    assert!(b2.node_count() > n1, "{} nodes after {n1}", b2.node_count());
    for k in 0..n1 {
        assert_eq!(
            b2.stamp(k),
            Some(g.nodes[k].stamp),
            "node {k} is the same node"
        );
    }
    // The resumed run's state holds the whole graph again, from its first
    // node: the writer of the new process was handed the restored graph.
    let again = checkpoint::read(&dir).expect("checkpoint");
    let g2 = again.graph_state.expect("graph.state");
    assert_eq!(g2.first_scan, 0);
    assert_eq!(g2.nodes.len(), b2.node_count());
    assert_eq!(g2.scans(), o2.pipeline.pose_count());
    let key = |n: &fusemap::loops::NodeInput| (n.stamp, n.online);
    assert!(g2.nodes[..n1].iter().map(key).eq(g.nodes.iter().map(key)));
    let across: Vec<_> = b2
        .edges()
        .iter()
        .filter(|e| e.kind == EdgeKind::Loop && e.from < n1 && e.to >= n1)
        .collect();
    assert!(
        !across.is_empty(),
        "loops from the resumed run to the nodes from before: {:?}",
        o2.summary.loops
    );
    // And they are true: the second run's truth, in the first's frame and
    // time (the trajectory's stamps go on from the checkpoint's last).
    let offset = ckpt.trajectory.last.expect("poses").0 .0;
    let truth2: Vec<(Stamp, Pose2)> = o2
        .truth
        .iter()
        .map(|(t, p)| (Stamp(t.0 + offset), last.compose(p)))
        .collect();
    for e in &across {
        let (ta, tb) = (b2.stamp(e.from).expect("a"), b2.stamp(e.to).expect("b"));
        let rel = truth_at(&o1.truth, ta).between(&truth_at(&truth2, tb));
        let off = (e.z.x_m - rel.x_m).hypot(e.z.y_m - rel.y_m);
        let turn = wrap_angle(e.z.theta_rad - rel.theta_rad).abs().to_degrees();
        assert!(
            off < 0.25 && turn < 2.5,
            "loop {} -> {}: {off} m, {turn}°",
            e.from,
            e.to
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn on_the_robots_threads_the_graph_handed_over_from_the_loop_thread_resumes_whole() {
    // `run` and `sim --real-time`: the back end on its own thread, the
    // frontend's hand-over built from what it sent and the solutions that
    // came back. Whatever the timing, the last generation's graph covers
    // exactly its trajectory and restores.
    let mut cfg = config(true);
    cfg.checkpoint_interval = std::time::Duration::from_secs(2);
    let dir = out_dir("threads");
    let opts = SimOptions {
        real_time: true,
        ..rig::seeded(World::default_world().expect("world"), 8.0, 1, dir.clone())
    };
    let o = run_sim(&cfg, &opts).expect("real-time run");
    let ckpt = checkpoint::read(&dir).expect("checkpoint");
    assert!(ckpt.refused.is_empty(), "{:?}", ckpt.refused);
    let g = ckpt.graph_state.clone().expect("graph.state");
    assert_eq!(g.first_scan + g.scans(), o.pipeline.pose_count());
    let b = o
        .pipeline
        .loops()
        .and_then(|l| l.backend())
        .expect("rejoined");
    assert_eq!(g.nodes.len(), b.node_count());
    // The first scan mapped is a node, whatever the machine's speed.
    assert!(b.node_count() >= 1, "{} nodes", b.node_count());
    let (p, r) = resumed(&cfg, &ckpt);
    assert!(r.exact_maps);
    assert_eq!(r.graph_nodes, Some(b.node_count()));
    let restored = p.loops().and_then(|l| l.backend()).expect("inline");
    assert_eq!(restored.estimates(), b.estimates());
    let _ = std::fs::remove_dir_all(&dir);
}
