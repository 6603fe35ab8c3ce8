//! Driving a differential-drive robot along a path: pure pursuit.
//!
//! The follower keeps the robot's progress along the path (the nearest point, searched only
//! forward of the last one so that a path passing near itself is not short-circuited) and
//! steers towards the point [`FollowOptions::lookahead_m`] further on, with the pure-pursuit
//! curvature `κ = 2·y / L²` (`y` the target's lateral offset in the robot frame, `L` its
//! distance). When the target is more than [`FollowOptions::turn_in_place_rad`] off the
//! heading, the robot turns on the spot first: a differential drive can, and arcing wide near
//! walls is what makes it hit them. Speed falls linearly within
//! [`FollowOptions::slow_radius_m`] of the end, and the robot has [`FollowStatus::Arrived`]
//! within [`FollowOptions::goal_tolerance_m`] of it.
//!
//! [`FollowStatus::Stuck`] means the robot has not moved [`FollowOptions::progress_m`] from
//! where it was [`FollowOptions::stuck_after_s`] ago (turning on the spot counts as no
//! progress, so the time allows for a half turn); the caller replans and avoids the goal.

use crate::robot::DiffDrive;
use engine::geometry::{Se2, wrap_angle};
use nalgebra::Point2;

/// How a path is followed.
#[derive(Clone, Debug, PartialEq)]
pub struct FollowOptions {
    /// Distance along the path to the point steered at (default 0.35 m).
    pub lookahead_m: f64,
    /// Top forward speed (default 0.4 m/s).
    pub max_speed_mps: f64,
    /// Top turn rate (default 1.2 rad/s).
    pub max_turn_rps: f64,
    /// Heading gain when turning on the spot, per second (default 2).
    pub turn_gain_per_s: f64,
    /// Beyond this heading error, turn on the spot (default 0.7 rad, about 40°).
    pub turn_in_place_rad: f64,
    /// Within this of the end, slow down linearly (default 0.6 m).
    pub slow_radius_m: f64,
    /// Slowest forward speed while still driving (default 0.05 m/s).
    pub min_speed_mps: f64,
    /// Within this of the end, the robot has arrived (default 0.15 m).
    pub goal_tolerance_m: f64,
    /// The robot must get this far from where it was (default 0.1 m) ...
    pub progress_m: f64,
    /// ... within this long, or it is stuck (default 6 s).
    pub stuck_after_s: f64,
}

impl Default for FollowOptions {
    fn default() -> Self {
        Self {
            lookahead_m: 0.35,
            max_speed_mps: 0.4,
            max_turn_rps: 1.2,
            turn_gain_per_s: 2.0,
            turn_in_place_rad: 0.7,
            slow_radius_m: 0.6,
            min_speed_mps: 0.05,
            goal_tolerance_m: 0.15,
            progress_m: 0.1,
            stuck_after_s: 6.0,
        }
    }
}

impl FollowOptions {
    /// Defaults within a robot's limits: at most 80% of its top speed and turn rate.
    pub fn for_robot(robot: &DiffDrive) -> Self {
        let d = Self::default();
        Self {
            max_speed_mps: d.max_speed_mps.min(0.8 * robot.max_speed_mps),
            max_turn_rps: d.max_turn_rps.min(0.8 * robot.max_turn_rps),
            ..d
        }
    }
}

/// Where the follower is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FollowStatus {
    /// On the way.
    Following,
    /// Within tolerance of the end; the command is zero.
    Arrived,
    /// No progress for a while; the command is zero.
    Stuck,
}

/// One step's command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FollowOutput {
    /// Forward speed.
    pub v_mps: f64,
    /// Turn rate, counter-clockwise.
    pub w_rps: f64,
    /// Where the follower is.
    pub status: FollowStatus,
}

/// A pure-pursuit follower of one path (map-frame waypoints).
#[derive(Clone, Debug)]
pub struct Follower {
    path: Vec<Point2<f64>>,
    options: FollowOptions,
    /// Progress: segment index and parameter in [0, 1] along it.
    segment: usize,
    along: f64,
    anchor_m: Point2<f64>,
    anchor_s: f64,
}

impl Follower {
    /// Follows `path` from a robot at `at_m` at time `now_s`.
    pub fn new(
        path: Vec<Point2<f64>>,
        options: FollowOptions,
        at_m: Point2<f64>,
        now_s: f64,
    ) -> Self {
        Self {
            path,
            options,
            segment: 0,
            along: 0.0,
            anchor_m: at_m,
            anchor_s: now_s,
        }
    }

    /// Follows a new path to the same goal, keeping the stuck bookkeeping.
    pub fn set_path(&mut self, path: Vec<Point2<f64>>) {
        self.path = path;
        self.segment = 0;
        self.along = 0.0;
    }

    /// The path being followed.
    pub fn path(&self) -> &[Point2<f64>] {
        &self.path
    }

    /// The command for a robot at `map_from_robot` at time `now_s`.
    pub fn step(&mut self, map_from_robot: &Se2, now_s: f64) -> FollowOutput {
        let stop = |status| FollowOutput {
            v_mps: 0.0,
            w_rps: 0.0,
            status,
        };
        let me: Point2<f64> = map_from_robot.translation.vector.into();
        let Some(&end) = self.path.last() else {
            return stop(FollowStatus::Arrived);
        };
        if (end - me).norm() <= self.options.goal_tolerance_m {
            return stop(FollowStatus::Arrived);
        }
        if (me - self.anchor_m).norm() >= self.options.progress_m {
            self.anchor_m = me;
            self.anchor_s = now_s;
        } else if now_s - self.anchor_s >= self.options.stuck_after_s {
            return stop(FollowStatus::Stuck);
        }
        self.advance(me);
        let target = self.lookahead_point();
        let local = map_from_robot.inverse_transform_point(&target);
        let o = &self.options;
        let heading_error = wrap_angle(local.y.atan2(local.x));
        if heading_error.abs() > o.turn_in_place_rad {
            let w = (o.turn_gain_per_s * heading_error).clamp(-o.max_turn_rps, o.max_turn_rps);
            return FollowOutput {
                v_mps: 0.0,
                w_rps: w,
                status: FollowStatus::Following,
            };
        }
        let l2 = local.coords.norm_squared().max(1e-9);
        let curvature = 2.0 * local.y / l2;
        let remaining = self.remaining_m(me);
        let slow = if o.slow_radius_m > 0.0 {
            (remaining / o.slow_radius_m).min(1.0)
        } else {
            1.0
        };
        let mut v = (o.max_speed_mps * slow).max(o.min_speed_mps.min(o.max_speed_mps));
        if (v * curvature).abs() > o.max_turn_rps {
            v = o.max_turn_rps / curvature.abs();
        }
        FollowOutput {
            v_mps: v,
            w_rps: v * curvature,
            status: FollowStatus::Following,
        }
    }

    /// Moves the progress point to the nearest point of the path at or after it, looking at
    /// most a few segments ahead.
    fn advance(&mut self, me: Point2<f64>) {
        let mut best = (f64::INFINITY, self.segment, self.along);
        let last = self.path.len().saturating_sub(1);
        for s in self.segment..last.min(self.segment + 4) {
            let (a, b) = (self.path[s], self.path[s + 1]);
            let ab = b - a;
            let len2 = ab.norm_squared();
            let mut t = if len2 > 0.0 {
                (me - a).dot(&ab) / len2
            } else {
                1.0
            };
            t = t.clamp(0.0, 1.0);
            if s == self.segment {
                t = t.max(self.along);
            }
            let d = (a + ab * t - me).norm();
            if d < best.0 {
                best = (d, s, t);
            }
        }
        (self.segment, self.along) = (best.1, best.2);
    }

    /// The point `lookahead_m` along the path from the progress point (the end if nearer).
    fn lookahead_point(&self) -> Point2<f64> {
        let mut left = self.options.lookahead_m;
        let last = self.path.len().saturating_sub(1);
        let mut s = self.segment;
        let mut t = self.along;
        while s < last {
            let (a, b) = (self.path[s], self.path[s + 1]);
            let len = (b - a).norm();
            let rest = len * (1.0 - t);
            if rest >= left && len > 0.0 {
                return a + (b - a) * (t + left / len);
            }
            left -= rest;
            s += 1;
            t = 0.0;
        }
        self.path[last]
    }

    /// Path length from the robot's projection to the end.
    fn remaining_m(&self, me: Point2<f64>) -> f64 {
        let last = self.path.len().saturating_sub(1);
        if self.segment >= last {
            return self.path.last().map_or(0.0, |e| (e - me).norm());
        }
        let (a, b) = (self.path[self.segment], self.path[self.segment + 1]);
        let mut total = (b - a).norm() * (1.0 - self.along);
        for s in self.segment + 1..last {
            total += (self.path[s + 1] - self.path[s]).norm();
        }
        total
    }
}

#[cfg(test)]
mod tests;
