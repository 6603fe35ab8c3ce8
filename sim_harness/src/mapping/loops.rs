//! Loop closure for a simulated robot's mapping, as a real robot's SLAM (Cartographer,
//! slam_toolbox, gmapping's particles) does it: a robot that comes back to where it was
//! finds the walls it mapped then, and the drift built up on the way round is spread over the
//! loop instead of doubling the corridor.
//!
//! - **Keyframes.** Inserted scans are grouped into keyframes: a new one starts once the
//!   robot has moved [`LoopOptions::keyframe_every_m`] or turned
//!   [`LoopOptions::keyframe_every_rad`] from the last one's pose. A keyframe keeps its pose
//!   and its scans relative to it. Consecutive keyframes are tied by the relation scan
//!   matching gave them, with an uncertainty that grows with the distance between them.
//! - **Detection.** When a keyframe starts near one left at least
//!   [`LoopOptions::min_loop_path_m`] of travel ago, its first scan is matched against a map
//!   made of the old keyframe's neighbours (within [`LoopOptions::submap_path_m`] of travel),
//!   in a wide window ([`LoopOptions::matching`]).
//! - **Verification.** The match must score well, and be distinct: moved by
//!   [`LoopOptions::probe_m`] in any of eight directions or turned by
//!   [`LoopOptions::probe_rad`], the scan must score clearly worse
//!   ([`LoopOptions::distinct_ratio`]). A corridor without features slides, and is refused: a
//!   false loop closure would bend a right map wrong, which is worse than the drift.
//! - **Correction.** The loop becomes an edge of a pose graph over the keyframes
//!   (`engine::posegraph`, least squares: the loop is verified already), and the map is
//!   rebuilt from every scan at its keyframe's corrected pose. The first keyframe is the
//!   map frame and does not move.
//!
//! Pure and deterministic, like the rest of the mapping.

use super::{LocalMap, MappingError, MappingOptions, MatchOptions, MatchVerdict, ScanMatcher};
use crate::lidar::Scan;
use engine::geometry::{Se2, wrap_angle};
use engine::posegraph::{self, Link, PoseGraphOptions, RobustLoss};
use nalgebra::Vector2;

/// How loops are found and closed.
#[derive(Clone, Debug, PartialEq)]
pub struct LoopOptions {
    /// A new keyframe once the robot moved this far from the last one...
    pub keyframe_every_m: f64,
    /// ... or turned this much.
    pub keyframe_every_rad: f64,
    /// Only keyframes left at least this much travel ago close a loop.
    pub min_loop_path_m: f64,
    /// An old keyframe closer than this to the new one is a candidate (the nearest is tried).
    pub search_radius_m: f64,
    /// The map a loop is matched against: the candidate's keyframes within this much travel.
    pub submap_path_m: f64,
    /// Travel between two attempts.
    pub retry_after_m: f64,
    /// The wide-window matcher of a loop (window, thresholds).
    pub matching: MatchOptions,
    /// Distinctness: the match moved this far...
    pub probe_m: f64,
    /// ... or turned this much...
    pub probe_rad: f64,
    /// ... must score at most this share of the match's score.
    pub distinct_ratio: f64,
    /// Uncertainty of the relation between consecutive keyframes: this much...
    pub odometry_sigma_m: f64,
    /// ... plus this share of the distance between them, per axis.
    pub odometry_sigma_per_m: f64,
    /// Heading uncertainty between consecutive keyframes, plus...
    pub odometry_sigma_rad: f64,
    /// ... this per metre between them.
    pub odometry_sigma_rad_per_m: f64,
    /// Uncertainty of a loop's relation, per axis.
    pub loop_sigma_m: f64,
    /// Heading uncertainty of a loop's relation.
    pub loop_sigma_rad: f64,
    /// A loop that moves the keyframe by less than this (and turns it by less than
    /// `min_correction_rad`) is kept as an edge, but the map is not rebuilt for it.
    pub min_correction_m: f64,
    /// See `min_correction_m`.
    pub min_correction_rad: f64,
    /// Keyframes beyond this close no more loops (the graph's solve is dense).
    pub max_keyframes: usize,
}

impl Default for LoopOptions {
    /// A keyframe a metre or 45 degrees; loops 8 m of travel back within 2 m, matched in
    /// ±1 m and ±6 degrees against the old keyframes within 5 m of travel, and distinct by 20%
    /// at 0.3 m and 3 degrees; consecutive keyframes good to 2 cm + 2% and 0.2 deg + 0.3 deg
    /// per metre (the scan matcher's drift while exploring); a loop to 5 cm and 0.5 degrees.
    fn default() -> Self {
        Self {
            keyframe_every_m: 1.0,
            keyframe_every_rad: 45f64.to_radians(),
            min_loop_path_m: 8.0,
            search_radius_m: 4.0,
            submap_path_m: 5.0,
            retry_after_m: 1.0,
            matching: MatchOptions {
                window_m: 1.0,
                window_rad: 6f64.to_radians(),
                min_score: 0.5,
                min_map_walls: 200,
                candidates: 5,
                // Tie-breakers only: the loop's error is what the search is for.
                translation_weight_per_m2: 0.02,
                rotation_weight_per_rad2: 0.02,
                ..MatchOptions::default()
            },
            probe_m: 0.3,
            probe_rad: 3f64.to_radians(),
            distinct_ratio: 0.8,
            odometry_sigma_m: 0.02,
            odometry_sigma_per_m: 0.02,
            odometry_sigma_rad: 0.2f64.to_radians(),
            odometry_sigma_rad_per_m: 0.3f64.to_radians(),
            loop_sigma_m: 0.05,
            loop_sigma_rad: 0.5f64.to_radians(),
            min_correction_m: 0.1,
            min_correction_rad: 1f64.to_radians(),
            max_keyframes: 600,
        }
    }
}

impl LoopOptions {
    fn validate(&self) -> Result<(), MappingError> {
        let positive = [
            self.keyframe_every_m,
            self.keyframe_every_rad,
            self.search_radius_m,
            self.probe_m,
            self.probe_rad,
            self.odometry_sigma_m,
            self.odometry_sigma_rad,
            self.loop_sigma_m,
            self.loop_sigma_rad,
        ];
        let non_negative = [
            self.min_loop_path_m,
            self.submap_path_m,
            self.retry_after_m,
            self.odometry_sigma_per_m,
            self.odometry_sigma_rad_per_m,
            self.min_correction_m,
            self.min_correction_rad,
        ];
        let ok = positive.iter().all(|v| v.is_finite() && *v > 0.0)
            && non_negative.iter().all(|v| v.is_finite() && *v >= 0.0)
            && (0.0..1.0).contains(&self.distinct_ratio)
            && self.max_keyframes >= 2;
        if ok {
            Ok(())
        } else {
            Err(MappingError::BadOption(format!(
                "bad loop options: {self:?}"
            )))
        }
    }
}

/// Where a pose lies on the keyframes: a keyframe and the pose relative to it. As loops move
/// the keyframes, [`LoopCloser::pose_at`] gives the pose's current estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchor {
    keyframe: usize,
    keyframe_from_robot: Se2,
}

/// What closing a loop did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Closure {
    /// `new · old⁻¹` of the newest keyframe's pose: what moves the robot's current pose.
    pub correction: Se2,
    /// Keyframes in the graph.
    pub keyframes: usize,
}

/// Counts of what loop closure did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LoopStats {
    /// Matches tried against an old place.
    pub attempts: u64,
    /// Loops taken into the graph.
    pub loops: u64,
    /// Of those, loops that moved the map (rebuilt).
    pub corrections: u64,
    /// Matches refused: score, too few walls or hits.
    pub refused: u64,
    /// Matches refused for sliding (not distinct).
    pub ambiguous: u64,
}

#[derive(Clone, Debug)]
struct Keyframe {
    map_from_robot: Se2,
    travelled_m: f64,
    /// Each inserted scan, with `keyframe_from_sensor`.
    scans: Vec<(Se2, Scan)>,
}

#[derive(Clone, Copy, Debug)]
struct Edge {
    from: usize,
    to: usize,
    from_to: Se2,
    sigma_m: f64,
    sigma_rad: f64,
}

/// Keyframes, their graph, and loop detection. See the module docs.
#[derive(Debug)]
pub struct LoopCloser {
    options: LoopOptions,
    mapping: MappingOptions,
    matcher: ScanMatcher,
    /// Window 0: the score of a given pose.
    probe: ScanMatcher,
    keyframes: Vec<Keyframe>,
    edges: Vec<Edge>,
    travelled_m: f64,
    last_robot: Option<Se2>,
    next_try_m: f64,
    stats: LoopStats,
}

impl LoopCloser {
    /// A closer with no keyframes, building its maps as `mapping` says; fails on bad options.
    pub fn new(options: LoopOptions, mapping: MappingOptions) -> Result<Self, MappingError> {
        options.validate()?;
        let matcher = ScanMatcher::new(options.matching.clone())?;
        let probe = ScanMatcher::new(MatchOptions {
            window_m: 0.0,
            window_rad: 0.0,
            min_score: 0.0,
            min_map_walls: 1,
            ..options.matching.clone()
        })?;
        // Fails here, not at the first loop, on bad mapping options.
        LocalMap::new(mapping.clone())?;
        Ok(Self {
            options,
            mapping,
            matcher,
            probe,
            keyframes: Vec::new(),
            edges: Vec::new(),
            travelled_m: 0.0,
            last_robot: None,
            next_try_m: 0.0,
            stats: LoopStats::default(),
        })
    }

    /// What it did so far.
    pub fn stats(&self) -> LoopStats {
        self.stats
    }

    /// Keyframes so far.
    pub fn keyframes(&self) -> usize {
        self.keyframes.len()
    }

    /// Where `map_from_robot` lies on the newest keyframe (`None` before the first).
    pub fn anchor(&self, map_from_robot: &Se2) -> Option<Anchor> {
        let (k, kf) = self.keyframes.iter().enumerate().next_back()?;
        Some(Anchor {
            keyframe: k,
            keyframe_from_robot: kf.map_from_robot.inverse() * map_from_robot,
        })
    }

    /// The current estimate of an anchored pose.
    pub fn pose_at(&self, anchor: &Anchor) -> Option<Se2> {
        let kf = self.keyframes.get(anchor.keyframe)?;
        Some(kf.map_from_robot * anchor.keyframe_from_robot)
    }

    /// Records a scan inserted into the map at `map_from_robot`; closes a loop if one is due
    /// and found (the map must then be rebuilt: [`Self::rebuild`]).
    pub fn inserted(
        &mut self,
        map_from_robot: &Se2,
        robot_from_sensor: &Se2,
        scan: &Scan,
    ) -> Option<Closure> {
        if let Some(last) = self.last_robot {
            self.travelled_m +=
                (map_from_robot.translation.vector - last.translation.vector).norm();
        }
        self.last_robot = Some(*map_from_robot);
        let o = &self.options;
        let new_keyframe = self.keyframes.last().is_none_or(|kf| {
            let d = kf.map_from_robot.inverse() * map_from_robot;
            d.translation.vector.norm() >= o.keyframe_every_m
                || d.rotation.angle().abs() >= o.keyframe_every_rad
        });
        if new_keyframe {
            if let Some((k, last)) = self.keyframes.iter().enumerate().next_back() {
                let from_to = last.map_from_robot.inverse() * map_from_robot;
                let d = from_to.translation.vector.norm();
                self.edges.push(Edge {
                    from: k,
                    to: k + 1,
                    from_to,
                    sigma_m: o.odometry_sigma_m + o.odometry_sigma_per_m * d,
                    sigma_rad: o.odometry_sigma_rad + o.odometry_sigma_rad_per_m * d,
                });
            }
            self.keyframes.push(Keyframe {
                map_from_robot: *map_from_robot,
                travelled_m: self.travelled_m,
                scans: Vec::new(),
            });
        }
        let kf = self.keyframes.last_mut()?;
        let keyframe_from_sensor = kf.map_from_robot.inverse() * map_from_robot * robot_from_sensor;
        kf.scans.push((keyframe_from_sensor, scan.clone()));
        let due = new_keyframe
            && self.travelled_m >= self.next_try_m
            && self.keyframes.len() <= self.options.max_keyframes;
        if due { self.try_close() } else { None }
    }

    /// The map of every scan at its keyframe's current pose, its revision after `after`.
    pub fn rebuild(&self, after: u64) -> Result<LocalMap, MappingError> {
        let mut map = LocalMap::new(self.mapping.clone())?;
        for kf in &self.keyframes {
            for (keyframe_from_sensor, scan) in &kf.scans {
                map.insert_scan(&(kf.map_from_robot * keyframe_from_sensor), scan);
            }
        }
        map.set_revision_after(after);
        Ok(map)
    }

    /// Tries the newest keyframe against the nearest old one.
    fn try_close(&mut self) -> Option<Closure> {
        let o = self.options.clone();
        let k = self.keyframes.len().checked_sub(1)?;
        let (new_pose, new_travelled) = {
            let new = &self.keyframes[k];
            (new.map_from_robot, new.travelled_m)
        };
        let here = new_pose.translation.vector;
        let old_enough = |kf: &Keyframe| new_travelled - kf.travelled_m >= o.min_loop_path_m;
        let (c, _) = self
            .keyframes
            .iter()
            .enumerate()
            .filter(|(_, kf)| old_enough(kf))
            .map(|(i, kf)| (i, (kf.map_from_robot.translation.vector - here).norm()))
            .filter(|&(_, d)| d <= o.search_radius_m)
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))?;
        self.next_try_m = self.travelled_m + o.retry_after_m;
        self.stats.attempts += 1;
        let around = self.keyframes[c].travelled_m;
        let mut submap = LocalMap::new(self.mapping.clone()).ok()?;
        for kf in self
            .keyframes
            .iter()
            .filter(|kf| old_enough(kf) && (kf.travelled_m - around).abs() <= o.submap_path_m)
        {
            for (keyframe_from_sensor, scan) in &kf.scans {
                submap.insert_scan(&(kf.map_from_robot * keyframe_from_sensor), scan);
            }
        }
        let (keyframe_from_sensor, scan) = self.keyframes[k].scans.first()?;
        let keyframe_from_sensor = *keyframe_from_sensor;
        let predicted = new_pose * keyframe_from_sensor;
        let m = self.matcher.match_scan(&submap, &predicted, scan);
        if m.verdict != MatchVerdict::Accepted {
            self.stats.refused += 1;
            tracing::trace!(k, c, verdict = ?m.verdict, score = m.score, "loop refused");
            return None;
        }
        if !self.distinct(&submap, &m.map_from_sensor, scan, m.score) {
            self.stats.ambiguous += 1;
            tracing::trace!(k, c, score = m.score, "loop refused: the match slides");
            return None;
        }
        let matched_robot = m.map_from_sensor * keyframe_from_sensor.inverse();
        let from_to = self.keyframes[c].map_from_robot.inverse() * matched_robot;
        self.edges.push(Edge {
            from: c,
            to: k,
            from_to,
            sigma_m: o.loop_sigma_m,
            sigma_rad: o.loop_sigma_rad,
        });
        self.stats.loops += 1;
        let off = new_pose.inverse() * matched_robot;
        tracing::debug!(
            k,
            c,
            score = m.score,
            off_m = off.translation.vector.norm(),
            off_deg = off.rotation.angle().to_degrees(),
            "loop found"
        );
        let small = off.translation.vector.norm() < o.min_correction_m
            && off.rotation.angle().abs() < o.min_correction_rad;
        if small {
            return None;
        }
        let closure = self.solve()?;
        self.stats.corrections += 1;
        Some(closure)
    }

    /// Whether `scan` at `best` scores clearly better than moved or turned a little.
    fn distinct(&self, submap: &LocalMap, best: &Se2, scan: &Scan, score: f64) -> bool {
        let o = &self.options;
        let limit = o.distinct_ratio * score;
        let shifts = (0..8).map(|i| {
            let a = f64::from(i) * std::f64::consts::FRAC_PI_4;
            Se2::new(Vector2::new(a.cos(), a.sin()) * o.probe_m, 0.0)
        });
        let turns = [o.probe_rad, -o.probe_rad].map(|r| Se2::new(Vector2::zeros(), r));
        shifts.chain(turns).all(|moved| {
            // A shift in the map frame, a turn about the sensor.
            let probe = Se2::new(
                best.translation.vector + moved.translation.vector,
                wrap_angle(best.rotation.angle() + moved.rotation.angle()),
            );
            self.probe.match_scan(submap, &probe, scan).predicted_score <= limit
        })
    }

    /// Solves the graph and moves the keyframes; the newest keyframe's correction.
    fn solve(&mut self) -> Option<Closure> {
        let n = self.keyframes.len();
        let links: Vec<Link> = self
            .edges
            .iter()
            .map(|e| Link {
                i: e.from,
                j: e.to,
                i_from_j: e.from_to,
                weight: 1.0,
                sigma_xy_m: e.sigma_m,
                sigma_theta_rad: e.sigma_rad,
                information: None,
            })
            .collect();
        let options = PoseGraphOptions {
            robust_loss: RobustLoss::Squared,
            max_maps: self.options.max_keyframes,
            max_iterations: 30,
            step_tol: 1e-7,
            // Loops are verified by matching; consecutive keyframes by the scan matcher.
            // Cycles are long and their tolerances grow with them: nothing to drop here.
            max_cycle_len: 0,
            ..PoseGraphOptions::default()
        };
        let solution = match posegraph::solve(n, 0, &links, &[], &options) {
            Ok(s) => s,
            Err(e) => {
                tracing::debug!(error = %e, "loop graph not solved");
                return None;
            }
        };
        let origin = self.keyframes[0].map_from_robot;
        let old_newest = self.keyframes[n - 1].map_from_robot;
        for (kf, pose) in self.keyframes.iter_mut().zip(&solution.anchor_from) {
            if let Some(pose) = pose {
                kf.map_from_robot = origin * pose;
            }
        }
        let correction = self.keyframes[n - 1].map_from_robot * old_newest.inverse();
        Some(Closure {
            correction,
            keyframes: n,
        })
    }
}
