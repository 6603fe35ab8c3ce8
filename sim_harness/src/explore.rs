//! Frontier exploration with decentralised task allocation, for one simulated robot.
//!
//! Each robot explores from its agent's *merged* map, in its own map frame, so that it goes
//! where nobody has looked rather than where it alone has not. There is no coordinator: every
//! robot hears its teammates' positions and claimed goals (carried into its frame by the
//! agent's map alignment) and picks the frontier that is cheapest for it after penalties for
//! being claimed or crowded. Robots that hear the same claims spread out; one that hears none
//! still explores on its own.
//!
//! The stages, each in its own module and usable alone:
//! - [`coarse`]: the merged map pooled into blocks of about 0.1 m, which the others work on
//!   (a quarter of the cells to plan over, for a robot 0.3 m across);
//! - [`frontier`]: free cells next to unknown ones, clustered, small clusters dropped, each
//!   with a goal cell where the robot fits;
//! - [`plan`]: an obstacle-inflated traversability grid and one Dijkstra from the robot that
//!   gives the cost to every cell (so to every frontier at once), and simplified paths;
//! - [`allocate`]: the scoring and the choice of one frontier, with hysteresis;
//! - [`follow`]: pure pursuit for a differential drive, reporting arrival and getting stuck.
//!
//! [`Explorer`] ties them together at a control rate, replanning at a slower one (replanning
//! a 1000 x 1000 grid takes tens of milliseconds; following a path takes microseconds).
//!
//! Cell values follow ROS: `-1` unknown, `0..=100` occupancy. [`Thresholds`] says which are
//! free, which occupied, and treats the values in between as unknown: a cell the mapper is
//! unsure of is neither a place to drive nor a wall to keep away from, but something to look at.

pub mod allocate;
pub mod coarse;
pub mod follow;
pub mod frontier;
pub mod plan;

use crate::robot::DiffDrive;
use allocate::{AllocateOptions, choose};
use engine::geometry::Se2;
use engine::grid::OccupancyGrid;
use follow::{FollowOptions, FollowStatus, Follower};
use frontier::{FrontierOptions, frontiers};
use nalgebra::Point2;
use plan::{Plan, PlanOptions};

/// How cell values are read.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Thresholds {
    /// Known cells below this are free (default 25).
    pub free_below: i8,
    /// Known cells at or above this are occupied (default 65). Values from `free_below` up to
    /// here are treated as unknown.
    pub occupied_from: i8,
}

impl Default for Thresholds {
    fn default() -> Self {
        Self {
            free_below: 25,
            occupied_from: 65,
        }
    }
}

/// What a cell is, for exploration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CellClass {
    /// Known free.
    Free,
    /// Unknown, or known too vaguely to be either free or occupied.
    Unknown,
    /// Known occupied.
    Occupied,
}

impl Thresholds {
    /// The class of a cell value.
    pub fn classify(&self, v: i8) -> CellClass {
        if v < 0 {
            CellClass::Unknown
        } else if v < self.free_below {
            CellClass::Free
        } else if v >= self.occupied_from {
            CellClass::Occupied
        } else {
            CellClass::Unknown
        }
    }
}

/// Everything an [`Explorer`] can be tuned by.
#[derive(Clone, Debug, PartialEq)]
pub struct ExplorerOptions {
    /// Frontier detection.
    pub frontier: FrontierOptions,
    /// Traversability and shortest paths.
    pub plan: PlanOptions,
    /// Frontier scoring.
    pub allocate: AllocateOptions,
    /// Path following.
    pub follow: FollowOptions,
    /// Size of the blocks exploration plans on, metres (default 0.1 m; see [`coarse`]). The
    /// map is pooled to the nearest whole number of cells, so a map coarser than this is
    /// planned on as it is.
    pub plan_cell_m: f64,
    /// Seconds between replans while following a path (default 1 s).
    pub replan_period_s: f64,
    /// Shortest time between replans when the goal stopped being a frontier cell (default
    /// 0.25 s): a change of map can trigger a replan early, but not every step.
    pub min_replan_period_s: f64,
    /// A goal the robot got stuck on (or arrived at while it stayed a frontier) is avoided for
    /// this long (default 20 s).
    pub blacklist_s: f64,
    /// Frontiers whose goal lies within this of a blacklisted point are avoided (default 0.5 m).
    pub blacklist_radius_m: f64,
    /// After this many blacklistings the same place is given up for good (default 3), so that
    /// exploration can end with frontiers that no robot can resolve.
    pub give_up_after: u32,
}

impl ExplorerOptions {
    /// Defaults for a robot: inflation from its radius, speeds within its limits.
    pub fn for_robot(robot: &DiffDrive) -> Self {
        let plan = PlanOptions {
            robot_radius_m: robot.radius_m,
            ..PlanOptions::default()
        };
        Self {
            frontier: FrontierOptions {
                goal_clearance_m: plan.inflation_m(),
                ..FrontierOptions::default()
            },
            plan,
            plan_cell_m: 0.1,
            allocate: AllocateOptions::default(),
            follow: FollowOptions::for_robot(robot),
            replan_period_s: 1.0,
            min_replan_period_s: 0.25,
            blacklist_s: 20.0,
            blacklist_radius_m: 0.5,
            give_up_after: 3,
        }
    }
}

impl Default for ExplorerOptions {
    fn default() -> Self {
        Self::for_robot(&DiffDrive::default())
    }
}

/// What the robot should do now.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Command {
    /// Forward speed.
    pub v_mps: f64,
    /// Turn rate, counter-clockwise.
    pub w_rps: f64,
    /// The goal this robot is heading for, in its map frame: the claim to publish.
    pub goal: Option<Point2<f64>>,
}

impl Command {
    fn stop(goal: Option<Point2<f64>>) -> Self {
        Self {
            v_mps: 0.0,
            w_rps: 0.0,
            goal,
        }
    }
}

/// A place avoided for a while.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Blacklisted {
    at_m: Point2<f64>,
    until_s: f64,
    strikes: u32,
}

/// Frontier exploration for one robot: choose a frontier, follow the path, replan.
#[derive(Clone, Debug)]
pub struct Explorer {
    options: ExplorerOptions,
    goal: Option<Point2<f64>>,
    follower: Option<Follower>,
    last_plan_s: Option<f64>,
    blacklist: Vec<Blacklisted>,
    done: bool,
}

impl Explorer {
    /// An explorer that has not planned yet.
    pub fn new(options: ExplorerOptions) -> Self {
        Self {
            options,
            goal: None,
            follower: None,
            last_plan_s: None,
            blacklist: Vec::new(),
            done: false,
        }
    }

    /// The options in force.
    pub fn options(&self) -> &ExplorerOptions {
        &self.options
    }

    /// The current goal (the claim), in the map frame.
    pub fn goal(&self) -> Option<Point2<f64>> {
        self.goal
    }

    /// True when the last replan found no frontier left to explore (none at all, or only ones
    /// given up on). It becomes false again if the map later shows a new one.
    pub fn done(&self) -> bool {
        self.done
    }

    /// One control step. `merged` is the merged map in this robot's map frame, where the
    /// robot stands at `map_from_robot`; `teammates` and `claims` are the other robots'
    /// positions and published goals in the same frame (not this robot's own).
    pub fn step(
        &mut self,
        merged: &OccupancyGrid,
        map_from_robot: &Se2,
        teammates: &[Point2<f64>],
        claims: &[Point2<f64>],
        now_s: f64,
    ) -> Command {
        let me: Point2<f64> = map_from_robot.translation.vector.into();
        let mut status = None;
        if let Some(follower) = self.follower.as_mut() {
            let out = follower.step(map_from_robot, now_s);
            if out.status == FollowStatus::Following {
                if !self.replan_due(merged, now_s) {
                    return Command {
                        v_mps: out.v_mps,
                        w_rps: out.w_rps,
                        goal: self.goal,
                    };
                }
            } else {
                status = Some(out.status);
            }
        } else if self
            .last_plan_s
            .is_some_and(|t| now_s - t < self.options.replan_period_s)
        {
            // Nothing to do until the next replan (done, or waiting out a blacklist).
            return Command::stop(self.goal);
        }
        if status.is_some() {
            // Arrived while it is still a frontier, or stuck: avoid it for a while.
            if let Some(goal) = self.goal.take() {
                self.strike(goal, now_s);
            }
            self.follower = None;
        }
        self.replan(merged, me, teammates, claims, now_s);
        match self.follower.as_mut() {
            Some(follower) => {
                let out = follower.step(map_from_robot, now_s);
                match out.status {
                    FollowStatus::Following => Command {
                        v_mps: out.v_mps,
                        w_rps: out.w_rps,
                        goal: self.goal,
                    },
                    // Already there: stand still this step; the next replan moves on.
                    FollowStatus::Arrived | FollowStatus::Stuck => Command::stop(self.goal),
                }
            }
            None => Command::stop(self.goal),
        }
    }

    /// True when the periodic replan is due, or soon after the goal stopped being a frontier.
    fn replan_due(&self, merged: &OccupancyGrid, now_s: f64) -> bool {
        let Some(last) = self.last_plan_s else {
            return true;
        };
        let since = now_s - last;
        if since >= self.options.replan_period_s {
            return true;
        }
        since >= self.options.min_replan_period_s
            && self.goal.is_some_and(|g| {
                let factor =
                    coarse::factor(self.options.plan_cell_m, merged.geometry().res_m_per_cell());
                !coarse::is_frontier_block_at(merged, factor, g, &self.options.frontier.thresholds)
            })
    }

    fn strike(&mut self, at_m: Point2<f64>, now_s: f64) {
        let o = &self.options;
        if let Some(b) = self
            .blacklist
            .iter_mut()
            .find(|b| (b.at_m - at_m).norm() <= o.blacklist_radius_m)
        {
            b.strikes += 1;
            b.until_s = if b.strikes >= o.give_up_after {
                f64::INFINITY
            } else {
                now_s + o.blacklist_s
            };
        } else {
            self.blacklist.push(Blacklisted {
                at_m,
                until_s: if o.give_up_after <= 1 {
                    f64::INFINITY
                } else {
                    now_s + o.blacklist_s
                },
                strikes: 1,
            });
        }
    }

    fn replan(
        &mut self,
        merged: &OccupancyGrid,
        me: Point2<f64>,
        teammates: &[Point2<f64>],
        claims: &[Point2<f64>],
        now_s: f64,
    ) {
        self.last_plan_s = Some(now_s);
        let o = &self.options;
        let factor = coarse::factor(o.plan_cell_m, merged.geometry().res_m_per_cell());
        let blocks = coarse::pooled(merged, factor, &o.frontier.thresholds);
        let found = frontiers(&blocks, &o.frontier);
        let blacklisted = |p: Point2<f64>, live_only: bool| {
            self.blacklist.iter().any(|b| {
                (b.at_m - p).norm() <= o.blacklist_radius_m && (!live_only || b.until_s > now_s)
            })
        };
        let Ok(plan) = Plan::new(&blocks, me, &o.plan) else {
            // The robot is off its own map: nothing to plan on.
            self.goal = None;
            self.follower = None;
            self.done = found.is_empty();
            return;
        };
        let open: Vec<_> = found
            .iter()
            .filter(|f| !blacklisted(f.goal_m, true))
            .cloned()
            .collect();
        let choice = choose(&open, &plan, me, teammates, claims, self.goal, &o.allocate);
        match choice {
            Some(c) => {
                let same_goal = self
                    .goal
                    .is_some_and(|g| (g - c.goal_m).norm() <= o.allocate.goal_match_radius_m);
                self.goal = Some(c.goal_m);
                match self.follower.as_mut() {
                    Some(f) if same_goal => f.set_path(c.path_m),
                    _ => self.follower = Some(Follower::new(c.path_m, o.follow.clone(), me, now_s)),
                }
                self.done = false;
            }
            None => {
                self.goal = None;
                self.follower = None;
                // Done unless a frontier only waiting out its blacklist could be reached: every
                // other one is unreachable or given up on for good.
                let waiting = found.iter().any(|f| {
                    blacklisted(f.goal_m, true)
                        && !blacklisted_for_good(&self.blacklist, f.goal_m, o.blacklist_radius_m)
                        && f.reachable_goal(&plan).is_some()
                });
                self.done = !waiting;
            }
        }
    }
}

fn blacklisted_for_good(list: &[Blacklisted], p: Point2<f64>, radius_m: f64) -> bool {
    list.iter()
        .any(|b| b.until_s == f64::INFINITY && (b.at_m - p).norm() <= radius_m)
}

#[cfg(test)]
mod tests;
