//! The planning worker: exploration's planner, off the control thread.
//!
//! Owns the planner's own mirror of the fused map m_f, the cells' classes
//! only (two bits a cell: a [`ClassGrid`], brought up to date from the
//! tile deltas the mapping loop hands over about once a second: copies of
//! what changed, never the whole map), the navigation grid built
//! from it, and one [`Explorer`] step per tick: the newest pose from the
//! mapping loop and the controller's stuck count in, a [`Plan`] out through
//! a latest-value channel to the control loop. A plan costs milliseconds
//! (a distance transform and a Dijkstra search over the known floor), far
//! more than a control step may, hence its own loop: a thread at
//! `control.plan_period_ms` on the robot, a deterministic step in
//! simulated time. `tick(now)` never sleeps, blocks or touches the disk.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::Receiver;

use super::stats::LoopStats;
use super::workers::{NavDelta, PoseEstimate};
use crate::control::explore::{ExploreInput, ExploreParams, ExploreStats, Explorer};
use crate::control::navgrid::NavGrid;
use crate::control::{ControlConfig, ExploreState, Plan};
use crate::hal::latest::{LatestReceiver, LatestSender};
use crate::hal::sample::Stamp;
use crate::mapping::grid::{ClassGrid, GridParams};
use crate::stats::Histogram;

/// What the control loop tells the planner.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ControlFeedback {
    /// Times the progress monitor found the robot getting nowhere.
    pub stuck_events: u64,
}

/// The exploration planner's parameters from the control config.
pub fn explore_params(cfg: &ControlConfig) -> ExploreParams {
    ExploreParams {
        radius_m: cfg.robot_radius_m,
        frontier_min_m: cfg.frontier_min_m,
        goal_timeout: Duration::from_secs_f64(cfg.goal_timeout_s),
        home_tolerance_m: cfg.home_tolerance_m,
        ..ExploreParams::default()
    }
}

/// The planning loop.
pub struct ExploreWorker {
    explorer: Explorer,
    mirror: ClassGrid,
    inbox: Receiver<NavDelta>,
    pose: LatestReceiver<PoseEstimate>,
    last_pose: Option<PoseEstimate>,
    feedback: LatestReceiver<ControlFeedback>,
    stuck_events: u64,
    plan_tx: LatestSender<Arc<Plan>>,
    pub last_plan: Option<Arc<Plan>>,
    pub stats: LoopStats,
    pub period: Duration,
    /// Time to build the navigation grid and plan, per tick.
    plan_time: Histogram,
    given_up_seen: usize,
}

impl ExploreWorker {
    pub fn new(
        params: ExploreParams,
        grid: &GridParams,
        inbox: Receiver<NavDelta>,
        pose: LatestReceiver<PoseEstimate>,
        feedback: LatestReceiver<ControlFeedback>,
        plan_tx: LatestSender<Arc<Plan>>,
        period: Duration,
    ) -> ExploreWorker {
        ExploreWorker {
            explorer: Explorer::new(params),
            mirror: ClassGrid::new(grid),
            inbox,
            pose,
            last_pose: None,
            feedback,
            stuck_events: 0,
            plan_tx,
            last_plan: None,
            stats: LoopStats::default(),
            period,
            plan_time: Histogram::new(),
            given_up_seen: 0,
        }
    }

    /// One tick: take the map's changes, the pose and the controller's
    /// word, plan, publish.
    pub fn tick(&mut self, now: Stamp) {
        let started = Instant::now();
        for d in self.inbox.try_iter() {
            self.mirror.apply(&d);
        }
        if let Some(p) = self.pose.take() {
            self.last_pose = Some(p);
        }
        if let Some(f) = self.feedback.take() {
            self.stuck_events = f.stuck_events;
        }
        let pose = self.last_pose.map(|p| p.pose);
        let around = pose.map_or((0.0, 0.0), |p| (p.x_m, p.y_m));
        let grid = if self.explorer.state() == ExploreState::Explored {
            None
        } else {
            NavGrid::from_map(&self.mirror, around)
        };
        let plan = self.explorer.step(&ExploreInput {
            now,
            pose,
            grid: grid.as_ref(),
            stuck_events: self.stuck_events,
        });
        let before = self.last_plan.as_ref().map(|p| p.state);
        if before != Some(plan.state) {
            tracing::info!(
                state = plan.state.word(),
                t_s = now.as_secs_f64(),
                "exploration"
            );
        }
        let given_up = self.explorer.given_up().len();
        if given_up > self.given_up_seen {
            self.given_up_seen = given_up;
            if let Some(&(x, y)) = self.explorer.given_up().last() {
                tracing::info!(x_m = x, y_m = y, t_s = now.as_secs_f64(), "goal given up");
            }
        }
        if let Some(&(x, y)) = plan.path.last() {
            tracing::debug!(
                t_s = now.as_secs_f64(),
                goal_x_m = x,
                goal_y_m = y,
                frontiers = self.explorer.stats().frontiers,
                "plan"
            );
        }
        if plan.path.is_empty() && plan.state != ExploreState::Explored {
            tracing::debug!(
                t_s = now.as_secs_f64(),
                state = plan.state.word(),
                "no path"
            );
        }
        let plan = Arc::new(plan);
        self.plan_tx.send(plan.clone());
        self.last_plan = Some(plan);
        let work = started.elapsed();
        self.plan_time.record(work);
        self.stats.record(work, self.period);
    }

    pub fn state(&self) -> ExploreState {
        self.explorer.state()
    }

    pub fn explore_stats(&self) -> &ExploreStats {
        self.explorer.stats()
    }

    /// Planning time percentile, milliseconds.
    pub fn plan_ms(&self, p: f64) -> f64 {
        self.plan_time.percentile(p).as_secs_f64() * 1e3
    }
}
