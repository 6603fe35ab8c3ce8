//! What a simulated run is made of: the robots, their sensors and noise, how they start, the
//! mesh between their agents, and how long it lasts. [`Scenario::demo`] and
//! [`Scenario::room`] are the presets the CLI and the tests use.

use crate::carmen::LaserScan;
use crate::lidar::LidarSpec;
use crate::robot::{DiffDrive, OdometryNoise};
use agent::mesh::memory::Faults;
use agent::node::Timing;
use std::time::Duration;

/// Where the robots start.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum StartMode {
    /// Side by side near the world's start point, like robots leaving one charging dock.
    #[default]
    Together,
    /// Each at a random free place of the world.
    Scattered,
}

/// The mesh between the agents.
#[derive(Clone, Debug, PartialEq)]
pub enum MeshKind {
    /// The in-memory mesh, stepped in simulated time, with these faults.
    Memory(Faults),
    /// Real Zenoh peer sessions on loopback (messages travel in wall-clock time).
    Zenoh,
}

/// A partition of the swarm for a while: robots `0..split` cannot hear robots `split..`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Partition {
    /// Simulated time it begins.
    pub from_s: f64,
    /// Simulated time it heals.
    pub until_s: f64,
    /// First robot of the second group.
    pub split: usize,
}

/// Speed at which a log without timestamps is replayed, metres per second.
pub const REPLAY_SPEED_MPS: f64 = 0.5;

/// The real-data mode: robots replay pieces of a real CARMEN log instead of driving.
#[derive(Clone, Debug, PartialEq)]
pub struct Replay {
    /// One piece of the log per robot, in time order within each piece.
    pub pieces: Vec<Vec<LaserScan>>,
    /// Feed the mapper the log's raw odometry (scan matching then does the SLAM) instead of
    /// the log's corrected poses.
    pub raw_odometry: bool,
}

impl Replay {
    /// The log cut into `robots` consecutive pieces of equal scan counts; consecutive pieces
    /// meet where one robot's path ends and the next one's begins, so their maps overlap.
    ///
    /// A log without usable timestamps (some CARMEN logs stamp every scan 0) is timed by its
    /// path instead, at [`REPLAY_SPEED_MPS`].
    pub fn split(mut scans: Vec<crate::carmen::LaserScan>, robots: usize) -> Result<Self, String> {
        let stamped = scans
            .windows(2)
            .all(|w| w[1].stamp_s >= w[0].stamp_s && w[1].stamp_s.is_finite())
            && scans.last().map(|s| s.stamp_s) > scans.first().map(|s| s.stamp_s);
        if !stamped {
            let mut t = 0.0;
            let mut last = scans.first().map(|s| s.world_from_laser);
            for scan in &mut scans {
                if let Some(prev) = last {
                    let step =
                        (scan.world_from_laser.translation.vector - prev.translation.vector).norm();
                    let turn = (scan.world_from_laser.rotation.angle() - prev.rotation.angle())
                        .sin()
                        .abs();
                    // At least a tenth of a second a scan; a turn on the spot takes time too.
                    t += (step / REPLAY_SPEED_MPS).max(turn / 0.5).max(0.1);
                }
                last = Some(scan.world_from_laser);
                scan.stamp_s = t;
            }
        }
        if robots == 0 || scans.len() < robots * 10 {
            return Err(format!(
                "{} scans cannot be split into {robots} pieces of at least 10",
                scans.len()
            ));
        }
        let per = scans.len() / robots;
        let pieces = (0..robots)
            .map(|k| {
                let end = if k + 1 == robots {
                    scans.len()
                } else {
                    (k + 1) * per
                };
                scans[k * per..end].to_vec()
            })
            .collect();
        Ok(Self {
            pieces,
            raw_odometry: false,
        })
    }

    /// The longest piece's duration, seconds.
    pub fn duration_s(&self) -> f64 {
        self.pieces
            .iter()
            .filter_map(|p| Some(p.last()?.stamp_s - p.first()?.stamp_s))
            .fold(0.0, f64::max)
    }
}

/// Everything about a run but the world.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    /// Number of robots (each with its own agent).
    pub robots: usize,
    /// Simulated duration.
    pub seconds: f64,
    /// Seed of everything random: starts, noise, the mesh's faults.
    pub seed: u64,
    /// How the robots start.
    pub start: StartMode,
    /// The mesh.
    pub mesh: MeshKind,
    /// A partition, if any (memory mesh only).
    pub partition: Option<Partition>,
    /// The lidar.
    pub lidar: LidarSpec,
    /// The base.
    pub drive: DiffDrive,
    /// Odometry error.
    pub odometry: OdometryNoise,
    /// Match each scan against the robot's own map to bound odometry drift.
    pub scan_matching: bool,
    /// Each robot's mapping closes loops (`mapping::LoopCloser`), as a real robot's SLAM
    /// does; off, its map keeps the drift (the merge's stress test).
    pub loop_closure: bool,
    /// The agents bend peers' maps (`engine::bend`) instead of placing each rigidly.
    pub bend: bool,
    /// The agents' rates (the merge loop's 20 Hz among them).
    pub timing: Timing,
    /// Control and simulation step rate.
    pub control_hz: f64,
    /// How often a robot hands its local map to its agent (a SLAM node's map rate).
    pub map_interval_s: f64,
    /// How often metrics are sampled.
    pub sample_interval_s: f64,
    /// Stop early once every robot's merged map covers this share of the free space.
    pub stop_at_coverage: Option<f64>,
    /// Replay a real log instead of simulating motion and lidar (the world then only serves
    /// the metrics).
    pub replay: Option<Replay>,
    /// Simulated time an estimate takes: it runs on a worker thread, as on a robot's spare
    /// core, and its outcome lands this long after it started (0: inline, at once).
    pub estimate_latency_s: f64,
}

impl Scenario {
    /// Defaults for `robots` robots for `seconds`: YDLidar X4, typical wheel odometry with
    /// scan matching, robots starting together, a memory mesh with 5 ms latency.
    pub fn new(robots: usize, seconds: f64, seed: u64) -> Self {
        Self {
            robots,
            seconds,
            seed,
            start: StartMode::Together,
            mesh: MeshKind::Memory(Faults {
                latency: Duration::from_millis(5),
                jitter: Duration::from_millis(5),
                ..Faults::default()
            }),
            partition: None,
            lidar: LidarSpec::ydlidar_x4(),
            drive: DiffDrive::default(),
            odometry: OdometryNoise::typical(),
            scan_matching: true,
            loop_closure: false,
            bend: false,
            timing: Timing::default(),
            control_hz: 20.0,
            map_interval_s: 1.0,
            sample_interval_s: 1.0,
            stop_at_coverage: None,
            replay: None,
            estimate_latency_s: 0.5,
        }
    }

    /// The demo: 4 robots for 240 s (the README's main command; the world is the generated
    /// office).
    pub fn demo(seed: u64) -> Self {
        Self::new(4, 240.0, seed)
    }

    /// The time analysis: `robots` robots in a room until 95% of it is mapped (at most
    /// `seconds`).
    pub fn room(robots: usize, seconds: f64, seed: u64) -> Self {
        Self {
            stop_at_coverage: Some(0.95),
            sample_interval_s: 0.5,
            ..Self::new(robots, seconds, seed)
        }
    }

    /// The simulation step.
    pub fn dt_s(&self) -> f64 {
        1.0 / self.control_hz
    }

    /// Checks that the numbers make sense.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=crate::swarm::MAX_ROBOTS).contains(&self.robots) {
            return Err(format!(
                "robots: {} (give 1 to {})",
                self.robots,
                crate::swarm::MAX_ROBOTS
            ));
        }
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{name}: {v} (must be positive)"))
            }
        };
        positive("seconds", self.seconds)?;
        if self.seconds > 86_400.0 {
            return Err(format!("seconds: {} (at most a day)", self.seconds));
        }
        positive("control_hz", self.control_hz)?;
        positive("map_interval_s", self.map_interval_s)?;
        positive("sample_interval_s", self.sample_interval_s)?;
        positive("lidar rate", self.lidar.rate_hz)?;
        if !(self.estimate_latency_s.is_finite() && (0.0..=60.0).contains(&self.estimate_latency_s))
        {
            return Err(format!(
                "estimate_latency_s: {} (0 to 60)",
                self.estimate_latency_s
            ));
        }
        if let Some(r) = &self.replay {
            if r.pieces.len() != self.robots || r.pieces.iter().any(Vec::is_empty) {
                return Err(format!(
                    "replay: {} pieces for {} robots",
                    r.pieces.len(),
                    self.robots
                ));
            }
        }
        if let Some(p) = &self.partition {
            if !(p.split > 0 && p.split < self.robots && p.from_s < p.until_s) {
                return Err(format!(
                    "partition {p:?} does not split {} robots",
                    self.robots
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_nonsense_is_refused() {
        assert_eq!(Scenario::demo(1).validate(), Ok(()));
        assert_eq!(Scenario::room(3, 600.0, 1).validate(), Ok(()));
        assert!(Scenario::new(0, 10.0, 1).validate().is_err());
        assert!(Scenario::new(2, f64::NAN, 1).validate().is_err());
        assert!(Scenario::new(2, 1e9, 1).validate().is_err());
        let mut s = Scenario::new(2, 10.0, 1);
        s.partition = Some(Partition {
            from_s: 1.0,
            until_s: 2.0,
            split: 2,
        });
        assert!(s.validate().is_err());
    }
}
