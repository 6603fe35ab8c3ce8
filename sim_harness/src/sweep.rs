//! The paper's time analysis: how long a team of 1, 2, 3, 4 robots takes to map a 10 m x 10 m
//! square, over several seeds, with its spread; a table, a chart and each run's report.
//!
//! The square is divided by walls with doors (the generator's rooms, with clutter), as the
//! paper's room had obstacles "represented as walls": an empty 10 m room is seen whole from its
//! middle by a 10 m lidar in a few seconds, whatever the team.
//!
//! Seed `s` fixes the layout and the starts for every team size, so the sizes
//! are compared on the same rooms. The time measured is when the team's maps together cover
//! 95% of the room's free space (each robot's map in its true place), and separately when the
//! first agent's *merged* map does, which adds the time to find and trust the alignments.

use crate::plot::{self, Chart, Series};
use crate::report::{ReportError, write_outputs};
use crate::scenario::Scenario;
use crate::swarm::{self, SimError};
use crate::world::{WorldSpec, generate};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// A sweep failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SweepError {
    /// A run could not be set up.
    #[error("run with {robots} robots, seed {seed}: {source}")]
    Run {
        /// Robots.
        robots: usize,
        /// Seed.
        seed: u64,
        /// Why.
        source: SimError,
    },
    /// The room could not be generated.
    #[error("room for seed {seed}: {message}")]
    World {
        /// Seed.
        seed: u64,
        /// Why.
        message: String,
    },
    /// Outputs could not be written.
    #[error(transparent)]
    Report(#[from] ReportError),
}

/// One run of the sweep.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepRun {
    /// Robots.
    pub robots: usize,
    /// Seed.
    pub seed: u64,
    /// When the team's maps covered 95% (`None`: not within the time limit).
    pub team_95_s: Option<f64>,
    /// When some agent's merged map covered 95%.
    pub merged_95_s: Option<f64>,
    /// False merges in the run.
    pub false_merges: usize,
}

/// Statistics of one team size.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    /// Robots.
    pub robots: usize,
    /// Runs.
    pub runs: usize,
    /// Runs that reached 95% (the statistics are over these).
    pub reached: usize,
    /// Mean time to 95% (team), seconds.
    pub mean_s: Option<f64>,
    /// Standard deviation, seconds.
    pub std_s: Option<f64>,
    /// Fastest, seconds.
    pub min_s: Option<f64>,
    /// Slowest, seconds.
    pub max_s: Option<f64>,
    /// Mean time until a merged map covered 95%, seconds.
    pub merged_mean_s: Option<f64>,
    /// Mean time of one robot over this mean.
    pub speedup: Option<f64>,
}

/// The sweep's result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepTable {
    /// Per team size.
    pub rows: Vec<SweepRow>,
    /// Every run.
    pub runs: Vec<SweepRun>,
}

fn stats(xs: &[f64]) -> (Option<f64>, Option<f64>, Option<f64>, Option<f64>) {
    if xs.is_empty() {
        return (None, None, None, None);
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let min = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let max = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (Some(mean), Some(var.sqrt()), Some(min), Some(max))
}

impl SweepTable {
    /// Builds the rows from the runs.
    pub fn of(mut runs: Vec<SweepRun>) -> Self {
        runs.sort_by_key(|r| (r.robots, r.seed));
        let mut sizes: Vec<usize> = runs.iter().map(|r| r.robots).collect();
        sizes.dedup();
        let mut rows: Vec<SweepRow> = sizes
            .into_iter()
            .map(|n| {
                let of_n: Vec<&SweepRun> = runs.iter().filter(|r| r.robots == n).collect();
                let times: Vec<f64> = of_n.iter().filter_map(|r| r.team_95_s).collect();
                let merged: Vec<f64> = of_n.iter().filter_map(|r| r.merged_95_s).collect();
                let (mean_s, std_s, min_s, max_s) = stats(&times);
                SweepRow {
                    robots: n,
                    runs: of_n.len(),
                    reached: times.len(),
                    mean_s,
                    std_s,
                    min_s,
                    max_s,
                    merged_mean_s: stats(&merged).0,
                    speedup: None,
                }
            })
            .collect();
        let one = rows.iter().find(|r| r.robots == 1).and_then(|r| r.mean_s);
        for row in &mut rows {
            row.speedup = one.zip(row.mean_s).map(|(a, b)| a / b);
        }
        Self { rows, runs }
    }

    /// The table in Markdown, with what linear and quadratic scaling would predict.
    pub fn markdown(&self) -> String {
        let f = |x: Option<f64>| x.map_or("-".to_owned(), |x| format!("{x:.1}"));
        let mut s = String::from(
            "| robots | runs | reached 95% | mean (s) | std (s) | min (s) | max (s) | merged 95% mean (s) | speedup | linear | quadratic |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        );
        for r in &self.rows {
            let n = r.robots as f64;
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} | {:.1} |\n",
                r.robots,
                r.runs,
                r.reached,
                f(r.mean_s),
                f(r.std_s),
                f(r.min_s),
                f(r.max_s),
                f(r.merged_mean_s),
                r.speedup.map_or("-".to_owned(), |x| format!("{x:.2}")),
                n,
                n * n
            ));
        }
        s
    }
}

/// Runs the sweep: for every team size in `sizes` and seeds `1..=seeds`, a room run of at most
/// `seconds`; two runs at a time. `progress` gets the number of runs done.
pub fn run(
    out: &Path,
    sizes: impl IntoIterator<Item = usize>,
    seeds: u64,
    seconds: f64,
    progress: &mut (dyn FnMut(usize) + Send),
) -> Result<SweepTable, SweepError> {
    let jobs: Vec<(usize, u64)> = sizes
        .into_iter()
        .flat_map(|n| (1..=seeds).map(move |s| (n, s)))
        .collect();
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Result<SweepRun, SweepError>>> = Mutex::new(Vec::new());
    let progress = Mutex::new(progress);
    let workers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(2);
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&(robots, seed)) = jobs.get(i) else {
                        break;
                    };
                    let result = one(out, robots, seed, seconds);
                    let done = {
                        let mut r = results.lock().unwrap_or_else(|e| e.into_inner());
                        r.push(result);
                        r.len()
                    };
                    let mut p = progress.lock().unwrap_or_else(|e| e.into_inner());
                    (*p)(done);
                }
            });
        }
    });
    let runs = results
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?;
    let table = SweepTable::of(runs);
    write_table(out, &table)?;
    Ok(table)
}

fn one(out: &Path, robots: usize, seed: u64, seconds: f64) -> Result<SweepRun, SweepError> {
    let world = generate(&WorldSpec::new(10.0, 10.0, seed)).map_err(|e| SweepError::World {
        seed,
        message: e.to_string(),
    })?;
    let scenario = Scenario::room(robots, seconds, seed);
    let outcome = swarm::run(&world, &scenario, &mut |_| {}).map_err(|source| SweepError::Run {
        robots,
        seed,
        source,
    })?;
    let dir = out.join(format!("robots{robots}_seed{seed}"));
    write_outputs(&dir, &world, "room", &scenario, &outcome)?;
    Ok(SweepRun {
        robots,
        seed,
        team_95_s: outcome.team_time_to(0.95),
        merged_95_s: outcome.merged_time_to(0.95),
        false_merges: outcome.false_merges(),
    })
}

fn write_table(out: &Path, table: &SweepTable) -> Result<(), ReportError> {
    let err = |path: &Path, e: &dyn std::fmt::Display| ReportError::Write {
        path: path.to_owned(),
        message: e.to_string(),
    };
    let json_path = out.join("sweep.json");
    let json = serde_json::to_vec_pretty(table).map_err(|e| err(&json_path, &e))?;
    agent::fsutil::atomic_write(&json_path, &json).map_err(|e| err(&json_path, &e))?;
    let md_path = out.join("sweep.md");
    agent::fsutil::atomic_write(&md_path, table.markdown().as_bytes())
        .map_err(|e| err(&md_path, &e))?;
    let line = |name: &str, pick: fn(&SweepRow) -> Option<f64>| Series {
        name: name.to_owned(),
        points: table
            .rows
            .iter()
            .filter_map(|r| Some((r.robots as f64, pick(r)?)))
            .collect(),
    };
    let one = table
        .rows
        .iter()
        .find(|r| r.robots == 1)
        .and_then(|r| r.mean_s);
    let mut series = vec![
        line("mean", |r| r.mean_s),
        line("min", |r| r.min_s),
        line("max", |r| r.max_s),
        line("merged map, mean", |r| r.merged_mean_s),
    ];
    if let Some(t1) = one {
        let ideal = |name: &str, p: i32| Series {
            name: name.to_owned(),
            points: table
                .rows
                .iter()
                .map(|r| (r.robots as f64, t1 / (r.robots as f64).powi(p)))
                .collect(),
        };
        series.push(ideal("T1 / n", 1));
        series.push(ideal("T1 / n^2", 2));
    }
    let png = out.join("sweep.png");
    plot::line_chart(
        &png,
        &Chart {
            title: "Time to map 95% of a 10 m x 10 m walled square",
            x_label: "robots",
            y_label: "simulated time (s)",
            y_range: None,
            log_y: false,
        },
        &series,
        (800, 500),
    )
    .map_err(|e| err(&png, &e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_summarise_runs_and_speedups_are_against_one_robot() {
        let run = |robots, seed, t: Option<f64>| SweepRun {
            robots,
            seed,
            team_95_s: t,
            merged_95_s: t.map(|t| t + 5.0),
            false_merges: 0,
        };
        let table = SweepTable::of(vec![
            run(2, 1, Some(50.0)),
            run(1, 1, Some(100.0)),
            run(1, 2, Some(120.0)),
            run(2, 2, None),
        ]);
        assert_eq!(table.rows.len(), 2);
        let one = &table.rows[0];
        assert_eq!((one.robots, one.runs, one.reached), (1, 2, 2));
        assert_eq!(one.mean_s, Some(110.0));
        assert!((one.std_s.unwrap() - 200f64.sqrt()).abs() < 1e-9);
        let two = &table.rows[1];
        assert_eq!(two.reached, 1);
        assert_eq!(two.speedup, Some(2.2));
        assert!(table.markdown().contains("| 2 | 2 | 1 | 50.0 |"));
    }
}
