//! Each simulated robot's own mapping: what a robot's SLAM would hand the agent.
//!
//! A real robot gives the agent its own occupancy grid in its own map frame, built from its
//! lidar and odometry, never knowing the world frame or its peers' frames; the merge engine has
//! to find those. The simulator must do the same, or the swarm would be tested on maps that are
//! already aligned. So each simulated robot runs a [`Mapper`]:
//! - [`LocalMap`]: a growing log-odds grid in the robot's map frame (the pose of its first
//!   scan), exported as a ROS [`OccupancyGrid`](engine::grid::OccupancyGrid);
//! - [`ScanMatcher`]: each scan due for insertion matched against the map near the odometry's
//!   prediction, so the pose (and the map) drift only while exploring new ground, not with
//!   every metre driven;
//! - [`Mapper`]: keeps `map_from_odom`, the correction that makes
//!   `map_from_robot = map_from_odom · odom_from_robot`, as ROS's `map → odom` transform does;
//! - [`LoopCloser`] (optional, [`MapperOptions::loop_closure`]): keyframes, loops found by
//!   matching against old places, a pose graph over the keyframes, and the map rebuilt when
//!   a loop moves it, as a real robot's SLAM does. Without it, a robot that comes back
//!   further off than the matcher's window maps the walls there twice: the stress test of the
//!   merge. It keeps every inserted scan, so it is for simulated runs, not for hours.
//!
//! Like the rest of the harness it may use `engine` types but no agent state; it is pure,
//! synchronous and deterministic (no randomness, no threads).

mod local_map;
mod loops;
mod matcher;

pub use local_map::{
    LOGODDS_SCALE, LocalMap, MAX_ABS_SENSOR_CELLS, MAX_SIDE_CELLS, MapStats, MappingOptions,
    TILE_SIDE_CELLS,
};
pub use loops::{Anchor, Closure, LoopCloser, LoopOptions, LoopStats};
pub use matcher::{MatchOptions, MatchResult, MatchVerdict, ScanMatcher};

use crate::lidar::Scan;
use engine::geometry::Se2;

/// Options that cannot work.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum MappingError {
    /// A mapping or matching option is out of range.
    #[error("bad mapping option: {0}")]
    BadOption(String),
}

/// How a [`Mapper`] works.
#[derive(Clone, Debug, PartialEq)]
pub struct MapperOptions {
    /// The grid and its sensor model.
    pub mapping: MappingOptions,
    /// The scan matcher.
    pub matching: MatchOptions,
    /// Match scans against the map (off: trust odometry).
    pub scan_matching: bool,
    /// Match every scan, not only those due for insertion. Off by default: a match that is
    /// not inserted changes nothing in the map, and the inserted poses come out as good
    /// without them (see the mapping tests); between insertions the pose is odometry's,
    /// about 0.3 degrees RMS off in heading where matching every scan gives 0.1.
    pub match_every_scan: bool,
    /// A scan is inserted only once the robot has moved this far since the last insertion...
    pub insert_after_m: f64,
    /// ... or turned this much (the first scan is always inserted).
    pub insert_after_rad: f64,
    /// Close loops (off: the map keeps what drift did to it).
    pub loop_closure: Option<LoopOptions>,
}

impl Default for MapperOptions {
    /// Default grid and matcher, matching on; a scan inserted every 20 cm or 6° (as
    /// Cartographer's motion filter: a robot standing still would otherwise keep matching
    /// against, and re-inserting, its own latest scans, and its walls would smear with every
    /// small matching error).
    fn default() -> Self {
        Self {
            mapping: MappingOptions::default(),
            matching: MatchOptions::default(),
            scan_matching: true,
            match_every_scan: false,
            insert_after_m: 0.2,
            insert_after_rad: 6f64.to_radians(),
            loop_closure: None,
        }
    }
}

/// One robot's mapping: odometry and scans in, a pose and a map out.
#[derive(Debug)]
pub struct Mapper {
    map: LocalMap,
    matcher: ScanMatcher,
    scan_matching: bool,
    match_every_scan: bool,
    insert_after_m: f64,
    insert_after_rad: f64,
    /// Where the last scan was inserted.
    last_insert: Option<Se2>,
    /// `None` until the first scan fixes the map frame.
    map_from_odom: Option<Se2>,
    map_from_robot: Se2,
    last_match: Option<MatchResult>,
    scans_matched: u64,
    updates_rejected: u64,
    loops: Option<LoopCloser>,
}

impl Mapper {
    /// A mapper with an empty map; fails on bad options.
    pub fn new(options: MapperOptions) -> Result<Self, MappingError> {
        let loops = options
            .loop_closure
            .map(|o| LoopCloser::new(o, options.mapping.clone()))
            .transpose()?;
        Ok(Self {
            map: LocalMap::new(options.mapping)?,
            matcher: ScanMatcher::new(options.matching)?,
            scan_matching: options.scan_matching,
            match_every_scan: options.match_every_scan,
            insert_after_m: options.insert_after_m,
            insert_after_rad: options.insert_after_rad,
            last_insert: None,
            map_from_odom: None,
            map_from_robot: Se2::identity(),
            last_match: None,
            scans_matched: 0,
            updates_rejected: 0,
            loops,
        })
    }

    /// Takes the odometry pose at the scan's time, the scan and where the sensor sits on the
    /// robot; returns the corrected `map_from_robot`. The first scan defines the map frame
    /// (it is inserted at the identity). A non-finite pose is refused (counted) and the last
    /// estimate returned.
    pub fn update(&mut self, odom_from_robot: &Se2, scan: &Scan, robot_from_sensor: &Se2) -> Se2 {
        if !(is_finite(odom_from_robot) && is_finite(robot_from_sensor)) {
            self.updates_rejected += 1;
            return self.map_from_robot;
        }
        let due = |pose: &Se2| {
            self.last_insert.is_none_or(|last| {
                let d = last.inverse() * pose;
                !(d.translation.vector.norm() < self.insert_after_m
                    && d.rotation.angle().abs() < self.insert_after_rad)
            })
        };
        let map_from_robot = match self.map_from_odom {
            None => Se2::identity(),
            Some(map_from_odom) => {
                let predicted = map_from_odom * odom_from_robot;
                if self.scan_matching && (self.match_every_scan || due(&predicted)) {
                    let m =
                        self.matcher
                            .match_scan(&self.map, &(predicted * robot_from_sensor), scan);
                    self.last_match = Some(m);
                    self.scans_matched += 1;
                    m.map_from_sensor * robot_from_sensor.inverse()
                } else {
                    predicted
                }
            }
        };
        self.map_from_odom = Some(map_from_robot * odom_from_robot.inverse());
        self.map_from_robot = map_from_robot;
        if due(&map_from_robot) {
            self.map
                .insert_scan(&(map_from_robot * robot_from_sensor), scan);
            self.last_insert = Some(map_from_robot);
            let closed = self.loops.as_mut().and_then(|l| {
                let closure = l.inserted(&map_from_robot, robot_from_sensor, scan)?;
                Some((closure, l.rebuild(self.map.revision())))
            });
            if let Some((closure, Ok(map))) = closed {
                self.map = map;
                self.correct(&closure.correction);
            }
        }
        self.map_from_robot
    }

    /// Moves the current pose, its odometry correction and the last insertion by a loop's
    /// correction (`new · old⁻¹` in the map frame).
    fn correct(&mut self, correction: &Se2) {
        self.map_from_robot = correction * self.map_from_robot;
        self.map_from_odom = self.map_from_odom.map(|m| correction * m);
        self.last_insert = self.last_insert.map(|p| correction * p);
    }

    /// Where the current pose lies on the loop closer's keyframes (`None` without loop
    /// closure, or before the first keyframe): [`Self::pose_at`] gives its estimate after
    /// loops moved the map.
    pub fn anchor(&self) -> Option<Anchor> {
        self.loops.as_ref()?.anchor(&self.map_from_robot)
    }

    /// The current estimate of an anchored pose.
    pub fn pose_at(&self, anchor: &Anchor) -> Option<Se2> {
        self.loops.as_ref()?.pose_at(anchor)
    }

    /// What loop closure did (`None` when off).
    pub fn loop_stats(&self) -> Option<LoopStats> {
        self.loops.as_ref().map(LoopCloser::stats)
    }

    /// The current pose estimate (identity before the first scan).
    pub fn map_from_robot(&self) -> Se2 {
        self.map_from_robot
    }

    /// The correction from odometry to the map frame (`None` before the first scan).
    pub fn map_from_odom(&self) -> Option<Se2> {
        self.map_from_odom
    }

    /// The map so far.
    pub fn map(&self) -> &LocalMap {
        &self.map
    }

    /// The last scan match, if matching is on and a scan has been matched.
    pub fn last_match(&self) -> Option<&MatchResult> {
        self.last_match.as_ref()
    }

    /// Scans matched against the map so far.
    pub fn scans_matched(&self) -> u64 {
        self.scans_matched
    }

    /// Updates refused for a non-finite pose.
    pub fn updates_rejected(&self) -> u64 {
        self.updates_rejected
    }
}

/// True when every component of a transform is finite.
fn is_finite(t: &Se2) -> bool {
    let (v, r) = (t.translation.vector, t.rotation);
    v.x.is_finite() && v.y.is_finite() && r.re.is_finite() && r.im.is_finite()
}

#[cfg(test)]
mod tests;
