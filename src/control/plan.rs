//! What the exploration planner tells the controller: where to drive next.
//!
//! Owns the [`Plan`] handed from the planning worker to the control loop
//! (a path in the map frame and what it is for) and [`ExploreState`], the
//! exploration's phase as the status line and the summary report it. It
//! must never plan or steer: [`super::explore`] makes plans,
//! [`super::local`] follows them. See `docs/control.md`, "Exploration".

use fusemap_hal::sample::Stamp;
use serde::Serialize;

/// Where exploration is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ExploreState {
    /// No map to plan on yet.
    #[default]
    Starting,
    /// Driving to a frontier of the fused map.
    Exploring,
    /// No reachable frontier is left: driving back to the start.
    Returning,
    /// Back at the start (or as near as the map allows), standing: done.
    Explored,
}

impl ExploreState {
    /// The word the status line and the summary use.
    pub fn word(self) -> &'static str {
        match self {
            ExploreState::Starting => "starting",
            ExploreState::Exploring => "exploring",
            ExploreState::Returning => "returning",
            ExploreState::Explored => "explored",
        }
    }
}

/// One plan: a path from near the robot to a goal, map frame, metres.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// Counts up with every plan the planner makes.
    pub seq: u64,
    /// When it was made (the daemon's clock).
    pub stamp: Stamp,
    pub state: ExploreState,
    /// Points every few centimetres from the robot's cell to the goal; empty
    /// when there is nowhere to go (starting, explored, or no path).
    pub path: Vec<(f64, f64)>,
    /// Turn in place through a full circle before driving on (a sweep:
    /// the laser sees only the half ahead), once per id: the planner asks
    /// in every plan until it is satisfied, the controller turns once.
    pub sweep: Option<u64>,
}

impl Plan {
    /// A plan that says "stand": no path.
    pub fn idle(seq: u64, stamp: Stamp, state: ExploreState) -> Plan {
        Plan {
            seq,
            stamp,
            state,
            path: Vec::new(),
            sweep: None,
        }
    }

    /// The goal: the path's last point.
    pub fn goal(&self) -> Option<(f64, f64)> {
        self.path.last().copied()
    }
}
