//! Which frontier this robot goes to: decentralised task allocation by scoring.
//!
//! Every robot scores every frontier it can reach, lower is better:
//!
//! `score = cost_m − gain_per_m · min(size_m, gain_cap_m) + claimed + crowded`
//!
//! - `cost_m`: the planner's cost to go (path length, weighted near walls);
//! - the gain: bigger frontiers promise more new area;
//! - `claimed`: [`AllocateOptions::claim_penalty_m`] when a teammate's published goal lies
//!   within [`AllocateOptions::claim_radius_m`] of the frontier's goal or centroid, so robots
//!   prefer unclaimed frontiers but still take a claimed one when nothing else is left;
//! - `crowded`: for each teammate within [`AllocateOptions::teammate_radius_m`] of the goal,
//!   [`AllocateOptions::teammate_penalty_m`] scaled by how close, so robots spread out even
//!   before claims arrive.
//!
//! No negotiation: each robot decides from what it has heard, and claims settle it within a
//! round. Ties are broken by straight-line distance from the robot, then by goal cell
//! (row-major), so the choice never depends on iteration order.
//!
//! Hysteresis: the current goal is kept (following whichever frontier's goal now lies within
//! [`AllocateOptions::goal_match_radius_m`] of it, as frontiers shift while the map grows)
//! unless another scores better by [`AllocateOptions::hysteresis_m`]; a goal that is no longer
//! on a frontier, or no longer reachable, is dropped.

use super::frontier::Frontier;
use super::plan::Plan;
use nalgebra::Point2;

/// How frontiers are scored.
#[derive(Clone, Debug, PartialEq)]
pub struct AllocateOptions {
    /// Metres of path a metre of frontier is worth (default 0.5).
    pub gain_per_m: f64,
    /// Frontier length beyond which size adds nothing (default 4 m).
    pub gain_cap_m: f64,
    /// A claim this close to a frontier's goal or centroid claims it (default 1.5 m).
    pub claim_radius_m: f64,
    /// Added to a claimed frontier's score (default 30 m).
    pub claim_penalty_m: f64,
    /// Teammates closer than this to a goal crowd it (default 3 m).
    pub teammate_radius_m: f64,
    /// Penalty for a teammate standing on the goal, falling linearly to 0 at the radius
    /// (default 5 m).
    pub teammate_penalty_m: f64,
    /// A new frontier replaces the current goal only if it scores better by this (default
    /// 1 m).
    pub hysteresis_m: f64,
    /// The current goal is the frontier whose goal lies within this of it (default 0.75 m).
    pub goal_match_radius_m: f64,
}

impl Default for AllocateOptions {
    fn default() -> Self {
        Self {
            gain_per_m: 0.5,
            gain_cap_m: 4.0,
            claim_radius_m: 1.5,
            claim_penalty_m: 30.0,
            teammate_radius_m: 3.0,
            teammate_penalty_m: 5.0,
            hysteresis_m: 1.0,
            goal_match_radius_m: 0.75,
        }
    }
}

/// The frontier chosen and how to get there.
#[derive(Clone, Debug, PartialEq)]
pub struct Choice {
    /// Index of the frontier in the slice given.
    pub frontier: usize,
    /// The goal cell (the reachable frontier cell nearest the centroid).
    pub goal_cell: (u32, u32),
    /// Its centre, map frame: the claim to publish.
    pub goal_m: Point2<f64>,
    /// Cost to go, metres.
    pub cost_m: f64,
    /// The score it won with (lower is better).
    pub score: f64,
    /// Map-frame waypoints from the robot to the goal.
    pub path_m: Vec<Point2<f64>>,
}

/// One scored candidate.
#[derive(Clone, Copy, Debug)]
struct Scored {
    frontier: usize,
    goal_cell: (u32, u32),
    goal_m: Point2<f64>,
    cost_m: f64,
    score: f64,
    dist_m: f64,
    order: u64,
}

/// Chooses a frontier for the robot at `me`, given its teammates' positions and their claims
/// (this robot's own claim is `current`, not one of `claims`). `None` when no frontier is
/// reachable.
pub fn choose(
    frontiers: &[Frontier],
    plan: &Plan,
    me: Point2<f64>,
    teammates: &[Point2<f64>],
    claims: &[Point2<f64>],
    current: Option<Point2<f64>>,
    options: &AllocateOptions,
) -> Option<Choice> {
    let width = u64::from(plan.geometry().width());
    let scored: Vec<Scored> = frontiers
        .iter()
        .enumerate()
        .filter_map(|(k, f)| {
            let (goal_cell, goal_m, cost_m) = f.reachable_goal(plan)?;
            let score = cost_m - options.gain_per_m * f.size_m.min(options.gain_cap_m)
                + claim_penalty(f, goal_m, claims, options)
                + crowding_penalty(goal_m, teammates, options);
            Some(Scored {
                frontier: k,
                goal_cell,
                goal_m,
                cost_m,
                score,
                dist_m: (goal_m - me).norm(),
                order: u64::from(goal_cell.1) * width + u64::from(goal_cell.0),
            })
        })
        .collect();
    // Compared in whole micrometres, so that rounding noise cannot break a tie.
    let um = |x: f64| (x * 1e6).round() as i64;
    let better = |a: &Scored, b: &Scored| {
        um(a.score)
            .cmp(&um(b.score))
            .then(um(a.dist_m).cmp(&um(b.dist_m)))
            .then(a.order.cmp(&b.order))
    };
    let best = scored.iter().min_by(|a, b| better(a, b))?;
    let kept = current.and_then(|g| {
        scored
            .iter()
            .filter(|s| (s.goal_m - g).norm() <= options.goal_match_radius_m)
            .min_by(|a, b| {
                (a.goal_m - g)
                    .norm()
                    .total_cmp(&(b.goal_m - g).norm())
                    .then(better(a, b))
            })
    });
    let pick = match kept {
        Some(k) if best.score > k.score - options.hysteresis_m => k,
        _ => best,
    };
    let path_m = plan.path_to_cell(pick.goal_cell.0, pick.goal_cell.1)?;
    Some(Choice {
        frontier: pick.frontier,
        goal_cell: pick.goal_cell,
        goal_m: pick.goal_m,
        cost_m: pick.cost_m,
        score: pick.score,
        path_m,
    })
}

fn claim_penalty(
    f: &Frontier,
    goal_m: Point2<f64>,
    claims: &[Point2<f64>],
    o: &AllocateOptions,
) -> f64 {
    let claimed = claims.iter().any(|c| {
        (c - goal_m).norm() <= o.claim_radius_m || (c - f.centroid_m).norm() <= o.claim_radius_m
    });
    if claimed { o.claim_penalty_m } else { 0.0 }
}

fn crowding_penalty(goal_m: Point2<f64>, teammates: &[Point2<f64>], o: &AllocateOptions) -> f64 {
    if o.teammate_radius_m <= 0.0 {
        return 0.0;
    }
    teammates
        .iter()
        .map(|t| o.teammate_penalty_m * (1.0 - (t - goal_m).norm() / o.teammate_radius_m).max(0.0))
        .sum()
}

#[cfg(test)]
mod tests;
