//! The schedule of a fault run: which fault, on whom, for how long, which maps grow, and the
//! bound on convergence. Pure and seeded: the same seed gives the same plan (robots picked,
//! kill moments, partition halves), so a failing run can be repeated.
//!
//! What the kernel does at packet level (which packet nftables' `numgen random` drops) is not
//! seeded; the plan is.

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Duration;

/// One fault, as applied to the namespaces or the processes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Fault {
    /// Nothing: fault-free mapping or a soak.
    None,
    /// Every byte between agents held this long in each direction.
    Delay {
        /// One-way delay, milliseconds.
        ms: u32,
    },
    /// Packets dropped (and duplicated) at random on every agent's way out.
    Loss {
        /// Share of packets dropped, percent.
        loss_percent: u8,
        /// Share of packets sent twice, percent.
        dup_percent: u8,
    },
    /// Heavy weather: loss and duplication as [`Fault::Loss`], and every packet held a random
    /// time up to the jitter, so packets overtake each other. Healed before convergence is
    /// measured.
    Heavy {
        /// Share of packets dropped, percent.
        loss_percent: u8,
        /// Share of packets sent twice, percent.
        dup_percent: u8,
        /// Most a packet is held, milliseconds.
        jitter_ms: u32,
    },
    /// Every agent's link limited to this rate, both ways.
    Rate {
        /// Kilobits per second.
        kbit: u32,
    },
    /// One robot's link cut (its veth down on the bridge's side), then restored.
    Cut {
        /// The robot.
        robot: usize,
    },
    /// The swarm split in two halves that cannot reach each other, then healed.
    Partition {
        /// One half.
        a: Vec<usize>,
        /// The other.
        b: Vec<usize>,
    },
    /// A robot's agent killed with SIGKILL and started again.
    Kill {
        /// The robot.
        robot: usize,
        /// From the stage's start to the kill.
        after: Duration,
        /// From the kill to the restart.
        down_for: Duration,
    },
    /// A robot that was not running starts.
    Join {
        /// The robot.
        robot: usize,
    },
}

impl Fault {
    /// Degraded links stay on while convergence is measured (the swarm must work over them);
    /// disruptions are healed first and convergence is measured from the heal.
    pub fn measured_under_fault(&self) -> bool {
        matches!(
            self,
            Fault::None | Fault::Delay { .. } | Fault::Loss { .. } | Fault::Rate { .. }
        )
    }

    /// A short name for tables.
    pub fn name(&self) -> String {
        match self {
            Fault::None => "none".to_owned(),
            Fault::Delay { ms } => format!("delay {ms} ms"),
            Fault::Loss {
                loss_percent,
                dup_percent: 0,
            } => format!("loss {loss_percent}%"),
            Fault::Loss {
                loss_percent,
                dup_percent,
            } => format!("loss {loss_percent}% + dup {dup_percent}%"),
            Fault::Heavy {
                loss_percent,
                dup_percent,
                jitter_ms,
            } => format!(
                "loss {loss_percent}% + dup {dup_percent}% + reorder (0-{jitter_ms} ms jitter)"
            ),
            Fault::Rate { kbit } => format!("rate {kbit} kbit/s"),
            Fault::Cut { robot } => format!("cut r{robot}"),
            Fault::Partition { a, b } => format!("partition {} vs {}", names(a), names(b)),
            Fault::Kill {
                robot,
                after,
                down_for,
            } => format!(
                "SIGKILL r{robot} at +{:.1} s, down {:.1} s",
                after.as_secs_f64(),
                down_for.as_secs_f64()
            ),
            Fault::Join { robot } => format!("r{robot} joins"),
        }
    }
}

fn names(robots: &[usize]) -> String {
    robots
        .iter()
        .map(|r| format!("r{r}"))
        .collect::<Vec<_>>()
        .join(",")
}

/// One stage: the fault is applied at its start, the maps in `grow` grow at once, and then:
/// a degraded link stays on for at least `window` and until the swarm converged (or
/// `converge_within` passed); a disruption lasts `window`, is healed, and the swarm must
/// converge within `converge_within` of the heal.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Stage {
    /// What is done.
    pub fault: Fault,
    /// How long the fault lasts (at least).
    pub window: Duration,
    /// `(robot, share)`: the robot's map grows to this share of its full map at the stage's
    /// start (a robot still mapping).
    pub grow: Vec<(usize, f64)>,
    /// The bound on convergence.
    pub converge_within: Duration,
}

/// A whole run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plan {
    /// Robots in the swarm (the fixture case's maps).
    pub robots: usize,
    /// Robots running from the start, with the share of their map known then.
    pub initial: Vec<(usize, f64)>,
    /// Share of a late joiner's map known when it joins.
    pub join_share: f64,
    /// The first convergence, fault-free: the reference for everything after.
    pub baseline_within: Duration,
    /// The stages, in order.
    pub stages: Vec<Stage>,
    /// The run lasts at least this long: a quiet soak fills what the stages leave.
    pub min_total: Duration,
}

/// How big a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
pub enum Profile {
    /// Every fault kind briefly, for `cargo test`: 3 robots, windows of 6-25 s.
    Short,
    /// The figures: 10 minutes of mapping before a late joiner, a 60 s partition,
    /// kills at random moments, 30 % loss with duplication and reordering, 30 minutes in all.
    Long,
}

/// Zenoh's default lease is 10 s: a cut or partition shorter than that is only a stall, so the
/// disruptions last longer, and the peers must notice the loss and recover from it. A robot cut
/// off from everyone took up to 15 s to expire its sessions, and a heal before both sides have
/// can leave a pair deaf to each other (docs/faults.md), so the short profile's cuts last
/// beyond that; the long profile's (30 s, 60 s) do anyway.
const CUT_WINDOW: Duration = Duration::from_secs(25);

/// The plan of `profile` for `robots` robots (at least 3), from `seed`.
pub fn plan(profile: Profile, robots: usize, seed: u64) -> Plan {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let all: Vec<usize> = (0..robots).collect();
    let mut halves = all.clone();
    halves.shuffle(&mut rng);
    let (a, b) = halves.split_at(robots / 2);
    let (mut a, mut b) = (a.to_vec(), b.to_vec());
    a.sort_unstable();
    b.sort_unstable();
    let secs = Duration::from_secs;
    match profile {
        Profile::Short => {
            let kill = Fault::Kill {
                robot: rng.random_range(0..robots),
                after: Duration::from_millis(rng.random_range(1_000..5_000)),
                down_for: Duration::from_millis(rng.random_range(500..3_000)),
            };
            let cut = rng.random_range(0..robots);
            let within = secs(60);
            Plan {
                robots,
                initial: all.iter().map(|&r| (r, 0.85)).collect(),
                join_share: 1.0,
                baseline_within: secs(120),
                stages: vec![
                    stage(Fault::Delay { ms: 50 }, secs(10), &[(0, 0.9)], within),
                    stage(
                        Fault::Loss {
                            loss_percent: 10,
                            dup_percent: 0,
                        },
                        secs(10),
                        &[(1, 0.9)],
                        within,
                    ),
                    stage(Fault::Rate { kbit: 1000 }, secs(10), &[(2, 0.95)], within),
                    stage(
                        Fault::Cut { robot: cut },
                        CUT_WINDOW,
                        &grow_all(&all, 0.95),
                        within,
                    ),
                    stage(
                        Fault::Partition {
                            a: a.clone(),
                            b: b.clone(),
                        },
                        CUT_WINDOW,
                        &grow_all(&all, 0.97),
                        within,
                    ),
                    stage(kill, secs(6), &[], within),
                    stage(
                        Fault::Heavy {
                            loss_percent: 30,
                            dup_percent: 30,
                            jitter_ms: 20,
                        },
                        secs(10),
                        &grow_all(&all, 1.0),
                        within,
                    ),
                ],
                min_total: Duration::ZERO,
            }
        }
        Profile::Long => {
            // Robots 0..robots-1 map for 10 minutes, growing by a step every stage; the last
            // robot joins after that.
            let late = robots - 1;
            let mappers: Vec<usize> = (0..late).collect();
            let within = secs(120);
            let mut share = 0.6;
            let mut next = |step: f64| {
                share = f64::min(share + step, 1.0);
                grow_all(&mappers, share)
            };
            let mut stages = Vec::new();
            let link_faults = [
                Fault::Delay { ms: 50 },
                Fault::Loss {
                    loss_percent: 10,
                    dup_percent: 0,
                },
                Fault::Rate { kbit: 1000 },
            ];
            for fault in link_faults {
                stages.push(stage(fault, secs(90), &next(0.05), within));
            }
            stages.push(stage(
                Fault::Cut {
                    robot: rng.random_range(0..late),
                },
                secs(30),
                &next(0.05),
                within,
            ));
            stages.push(stage(
                kill_at_random(&mut rng, late),
                secs(60),
                &next(0.05),
                within,
            ));
            // Fault-free mapping to the 10-minute mark: the windows add up to 10 minutes, and
            // the convergence waits come on top.
            for _ in 0..4 {
                stages.push(stage(Fault::None, secs(60), &next(0.05), within));
            }
            stages.push(stage(Fault::Join { robot: late }, secs(30), &[], within));
            stages.push(stage(
                Fault::Partition { a, b },
                secs(60),
                &[(late, 1.0)],
                within,
            ));
            for _ in 0..2 {
                stages.push(stage(
                    kill_at_random(&mut rng, robots),
                    secs(60),
                    &[],
                    within,
                ));
            }
            stages.push(stage(
                Fault::Heavy {
                    loss_percent: 30,
                    dup_percent: 30,
                    jitter_ms: 20,
                },
                secs(60),
                &[],
                within,
            ));
            Plan {
                robots,
                initial: mappers.iter().map(|&r| (r, 0.6)).collect(),
                join_share: 0.85,
                baseline_within: secs(180),
                stages,
                min_total: secs(30 * 60),
            }
        }
    }
}

fn stage(fault: Fault, window: Duration, grow: &[(usize, f64)], within: Duration) -> Stage {
    Stage {
        fault,
        window,
        grow: grow.to_vec(),
        converge_within: within,
    }
}

fn grow_all(robots: &[usize], share: f64) -> Vec<(usize, f64)> {
    robots.iter().map(|&r| (r, share)).collect()
}

/// A kill of a robot other than robot 0, at a seeded moment: robot 0's agent lives the whole
/// run, so its memory over the run is the leak check.
fn kill_at_random(rng: &mut ChaCha8Rng, robots: usize) -> Fault {
    Fault::Kill {
        robot: rng.random_range(1..robots.max(2)),
        after: Duration::from_millis(rng.random_range(2_000..50_000)),
        down_for: Duration::from_millis(rng.random_range(500..8_000)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_gives_one_plan_and_another_seed_another() {
        assert_eq!(plan(Profile::Long, 3, 7), plan(Profile::Long, 3, 7));
        let kills = |p: &Plan| -> Vec<Fault> {
            p.stages
                .iter()
                .filter(|s| matches!(s.fault, Fault::Kill { .. }))
                .map(|s| s.fault.clone())
                .collect()
        };
        assert_ne!(
            kills(&plan(Profile::Long, 3, 7)),
            kills(&plan(Profile::Long, 3, 8))
        );
    }

    #[test]
    fn the_short_profile_covers_every_fault_kind_once() {
        let p = plan(Profile::Short, 3, 1);
        let kinds: Vec<&str> = p
            .stages
            .iter()
            .map(|s| match s.fault {
                Fault::Delay { .. } => "delay",
                Fault::Loss { .. } => "loss",
                Fault::Rate { .. } => "rate",
                Fault::Cut { .. } => "cut",
                Fault::Partition { .. } => "partition",
                Fault::Kill { .. } => "kill",
                Fault::Heavy { .. } => "heavy",
                Fault::None | Fault::Join { .. } => "other",
            })
            .collect();
        assert_eq!(
            kinds,
            ["delay", "loss", "rate", "cut", "partition", "kill", "heavy"]
        );
    }

    #[test]
    fn the_long_profile_never_kills_robot_0() {
        for seed in 0..20 {
            for stage in plan(Profile::Long, 3, seed).stages {
                if let Fault::Kill { robot, .. } = stage.fault {
                    assert_ne!(robot, 0);
                }
            }
        }
    }

    #[test]
    fn partitions_split_every_robot_into_two_non_empty_halves() {
        for seed in 0..20 {
            for stage in plan(Profile::Long, 4, seed).stages {
                if let Fault::Partition { a, b } = stage.fault {
                    assert!(!a.is_empty() && !b.is_empty());
                    let mut both = [a, b].concat();
                    both.sort_unstable();
                    assert_eq!(both, [0, 1, 2, 3]);
                }
            }
        }
    }

    #[test]
    fn every_map_ends_whole_and_the_late_joiner_joins_after_mapping() {
        for profile in [Profile::Short, Profile::Long] {
            let p = plan(profile, 3, 3);
            let mut share: Vec<f64> = vec![p.join_share; p.robots];
            for &(r, s) in &p.initial {
                share[r] = s;
            }
            for stage in &p.stages {
                for &(r, s) in &stage.grow {
                    assert!(s >= share[r], "maps only grow");
                    share[r] = s;
                }
            }
            assert!(share.iter().all(|&s| s >= 1.0), "{profile:?}: {share:?}");
        }
        let long = plan(Profile::Long, 3, 3);
        let before_join: Duration = long
            .stages
            .iter()
            .take_while(|s| !matches!(s.fault, Fault::Join { .. }))
            .map(|s| s.window)
            .sum();
        assert!(before_join >= Duration::from_secs(600), "{before_join:?}");
    }
}
