//! The whole merge: align every pair, correct all poses together, compose (stages 3 to 9).
//!
//! Inputs are prepared maps (features and fields cached per grid revision) at one resolution,
//! the finest of the inputs. Map 0 is the reference: every placement is `map0_from_mapi`.
//! Known poses and the previous round's estimate are priors: they seed and check, never decide.

use crate::align::{self, AlignError, AlignOptions, PairAlignment, PairPrior, PreparedMap};
use crate::compose::{self, ComposeError, ComposeInput, ComposeOptions};
use crate::geometry::Se2;
use crate::grid::{GridGeometry, OccupancyGrid};
use crate::matching;
use crate::parallel;
use crate::posegraph::{self, Link, PoseGraphError, PoseGraphOptions, Prior, Solution};
use nalgebra::Vector3;
use std::collections::{BTreeMap, BTreeSet};

/// Every merge parameter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MergeOptions {
    /// Pairwise alignment.
    pub align: AlignOptions,
    /// Global error correction.
    pub posegraph: PoseGraphOptions,
    /// Composition of the merged grid.
    pub compose: ComposeOptions,
    /// Uncertainty of a known pose given by the user (metres).
    pub prior_sigma_xy_m: f64,
    /// Uncertainty of a known pose's heading (radians).
    pub prior_sigma_theta_rad: f64,
    /// Link uncertainty per cell of resolution (a link is good to about a cell).
    pub link_sigma_cells: f64,
    /// Link heading uncertainty (radians).
    pub link_sigma_theta_rad: f64,
    /// Pairs aligned at once (threads).
    pub threads: usize,
}

impl Default for MergeOptions {
    fn default() -> Self {
        Self {
            align: AlignOptions::default(),
            posegraph: PoseGraphOptions::default(),
            compose: ComposeOptions::default(),
            prior_sigma_xy_m: 2.0,
            prior_sigma_theta_rad: 0.2,
            link_sigma_cells: 1.0,
            link_sigma_theta_rad: 0.01,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        }
    }
}

/// The merge could not run at all (as opposed to maps that did not merge).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MergeError {
    /// Alignment failed.
    #[error(transparent)]
    Align(#[from] AlignError),
    /// Pose graph failed.
    #[error(transparent)]
    PoseGraph(#[from] PoseGraphError),
    /// Composition failed.
    #[error(transparent)]
    Compose(#[from] ComposeError),
    /// Nothing to merge.
    #[error("no maps given")]
    Empty,
}

/// The pairwise result for maps `i` and `j` (`i < j`): `i_map_from_j_map`.
#[derive(Clone, Debug, PartialEq)]
pub struct PairReport {
    /// First map.
    pub i: usize,
    /// Second map.
    pub j: usize,
    /// What alignment found.
    pub alignment: PairAlignment,
}

/// Where one map ended up.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placement {
    /// Map i's frame in map 0's, `None` when not connected to map 0.
    pub map0_from_map: Option<Se2>,
    /// In [0, 1]; 1 for map 0.
    pub confidence: f64,
    /// Standard deviations of x, y (metres) and theta (radians) from the pose graph.
    pub sigma: Option<Vector3<f64>>,
}

/// The estimate of every map's pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Estimate {
    /// One per input map.
    pub placements: Vec<Placement>,
    /// One per pair tried.
    pub pairs: Vec<PairReport>,
    /// The pose graph's answer, with rejected links.
    pub solution: Solution,
}

/// The finest resolution among the grids.
pub fn finest_resolution(grids: &[&OccupancyGrid]) -> Option<f64> {
    grids
        .iter()
        .map(|g| g.geometry().res_m_per_cell())
        .min_by(f64::total_cmp)
}

/// The same map at another resolution, in its own frame (nearest resampling).
pub fn at_resolution(grid: &OccupancyGrid, res_m_per_cell: f64) -> OccupancyGrid {
    let g = grid.geometry();
    if (g.res_m_per_cell() - res_m_per_cell).abs() <= 1e-12 * res_m_per_cell {
        return grid.clone();
    }
    let scale = g.res_m_per_cell() / res_m_per_cell;
    let w = (f64::from(g.width()) * scale).ceil() as u32;
    let h = (f64::from(g.height()) * scale).ceil() as u32;
    match GridGeometry::new(w, h, res_m_per_cell, g.map_from_grid()) {
        Ok(target) => grid.resample_nearest(target, &Se2::identity()),
        // Only an absurd size fails here, and the finer copy is then no use; keep the original.
        Err(_) => grid.clone(),
    }
}

/// A relation between two inputs that someone else verified (a peer's published link).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PairHint {
    /// One input.
    pub i: usize,
    /// The other.
    pub j: usize,
    /// `mapi_from_mapj`.
    pub i_from_j: Se2,
}

/// `mapi_from_mapj` from the first hint between `i` and `j`, in either order.
pub fn hinted(hints: &[PairHint], i: usize, j: usize) -> Option<Se2> {
    hints.iter().find_map(|h| match (h.i, h.j) {
        (a, b) if (a, b) == (i, j) => Some(h.i_from_j),
        (a, b) if (a, b) == (j, i) => Some(h.i_from_j.inverse()),
        _ => None,
    })
}

/// What is already believed about the inputs' poses; all of it is checked, none of it trusted.
#[derive(Clone, Copy, Debug, Default)]
pub struct Priors<'a> {
    /// `known[i]`: a user-given `map0_from_mapi` (one more candidate, and a pose-graph prior).
    pub known: &'a [Option<Se2>],
    /// `previous[i]`: the last round's `map0_from_mapi` (re-verified instead of searched).
    pub previous: &'a [Option<Se2>],
    /// Pairs verified elsewhere (re-verified instead of searched, like `previous`).
    pub pair_hints: &'a [PairHint],
    /// Pairs `(i, j)`, `i < j`, whose search failed lately on nearly the same maps: they are
    /// not searched again (a prior for them is still re-verified). The caller decides when a
    /// map has grown enough to be worth another search.
    pub skip_search: &'a [(usize, usize)],
    /// Pairs `(i, j)`, `i < j`, that this caller verified in an earlier round on nearly the
    /// same maps (the caller decides how near, and how long that holds): their accepted
    /// alignment is taken as it stands, neither searched nor re-verified. Re-verifying every
    /// pair of placed maps at every round is most of a swarm's merging work, and a pair whose
    /// maps hardly grew would be re-verified to the same place.
    pub settled: &'a [PairReport],
}

/// Aligns every pair and solves for every map's pose in map 0's frame, from `priors`.
pub fn estimate(
    maps: &[&PreparedMap],
    priors: &Priors<'_>,
    options: &MergeOptions,
) -> Result<Estimate, MergeError> {
    let Priors {
        known,
        previous,
        pair_hints,
        skip_search,
        settled,
    } = *priors;
    let n = maps.len();
    if n == 0 {
        return Err(MergeError::Empty);
    }
    // A pair's prior: last round's estimate if both maps had one (re-verified, not searched),
    // else what the known poses imply (one more candidate).
    let pose = |poses: &[Option<Se2>], i: usize| -> Option<Se2> {
        if i == 0 {
            Some(Se2::identity())
        } else {
            poses.get(i).copied().flatten()
        }
    };
    let pair_prior = |i: usize, j: usize| -> Option<PairPrior> {
        let between = |poses: &[Option<Se2>]| {
            pose(poses, i)
                .zip(pose(poses, j))
                .map(|(pi, pj)| pi.inverse() * pj)
        };
        between(previous)
            .or(hinted(pair_hints, i, j))
            .map(PairPrior::Previous)
            .or_else(|| between(known).map(PairPrior::Guess))
    };
    let all_pairs: Vec<(usize, usize)> = (0..n)
        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
        .collect();
    let align_with = |i: usize, j: usize, prior: Option<PairPrior>, threads: usize| {
        let settled = settled
            .iter()
            .find(|r| (r.i, r.j) == (i, j) && r.alignment.accepted());
        if let Some(report) = settled {
            return Ok(report.clone());
        }
        let mut align_options = options.align;
        align_options.search.threads = threads;
        align::align_pair(maps[i], maps[j], prior.as_ref(), &align_options)
            .map(|alignment| PairReport { i, j, alignment })
            .map_err(MergeError::from)
    };
    // A pair left out: no prior to re-verify, and its search failed lately.
    let skipped =
        |i: usize, j: usize| skip_search.contains(&ordered(i, j)) && pair_prior(i, j).is_none();
    // Stage 1: every map against map 0, searched (or re-verified from last round).
    let first: Vec<(usize, usize)> = all_pairs
        .iter()
        .copied()
        .filter(|p| p.0 == 0 && !skipped(p.0, p.1))
        .collect();
    let first_reports = in_parallel(&first, options.threads, |&(i, j), threads| {
        align_with(i, j, pair_prior(i, j), threads)
    })?;
    let mut placed: Vec<Option<Se2>> = (0..n)
        .map(|i| {
            if i == 0 {
                return Some(Se2::identity());
            }
            first_reports
                .iter()
                .find(|r| r.j == i && r.alignment.accepted())
                .and_then(|r| r.alignment.a_map_from_b_map)
        })
        .collect();
    let mut tried: BTreeSet<(usize, usize)> = first.iter().copied().collect();
    let mut reports = first_reports;
    // Stage 2: maps stage 1 left out grow from the placed ones. Each round, every unplaced map
    // tries its likeliest untried placed partner (most ORB matches); the first verified link
    // places it, and its other pairs become implied (stage 3) instead of searched.
    let mut match_counts: BTreeMap<(usize, usize), usize> = BTreeMap::new();
    loop {
        let mut batch: Vec<(usize, usize)> = Vec::new();
        for u in (1..n).filter(|&u| placed[u].is_none()) {
            let partners: Vec<usize> = (0..n)
                .filter(|&p| {
                    p != u
                        && placed[p].is_some()
                        && !tried.contains(&ordered(p, u))
                        && !skipped(p, u)
                })
                .collect();
            let best = partners.into_iter().max_by_key(|&p| {
                let count = *match_counts.entry(ordered(p, u)).or_insert_with(|| {
                    maps[p]
                        .features()
                        .zip(maps[u].features())
                        .map_or(0, |(fp, fu)| {
                            matching::match_features(fp, fu, &options.align.matching).len()
                        })
                });
                (count, std::cmp::Reverse(p))
            });
            if let Some(p) = best {
                batch.push(ordered(p, u));
            }
        }
        batch.sort_unstable();
        batch.dedup();
        if batch.is_empty() {
            break;
        }
        let batch_reports = in_parallel(&batch, options.threads, |&(i, j), threads| {
            align_with(i, j, pair_prior(i, j), threads)
        })?;
        for r in &batch_reports {
            tried.insert((r.i, r.j));
            let Some(i_from_j) = r
                .alignment
                .a_map_from_b_map
                .filter(|_| r.alignment.accepted())
            else {
                continue;
            };
            match (placed[r.i], placed[r.j]) {
                (Some(pi), None) => placed[r.j] = Some(pi * i_from_j),
                (None, Some(pj)) => placed[r.i] = Some(pj * i_from_j.inverse()),
                _ => {}
            }
        }
        reports.extend(batch_reports);
    }
    // Stage 3: the other pairs of placed maps. Their relation is implied: it is re-verified,
    // and a pair the links put apart needs no search. Pairs with a map that nothing placed
    // cannot connect it to map 0 and are left out.
    let rest: Vec<(usize, usize)> = all_pairs
        .iter()
        .copied()
        .filter(|&(i, j)| !tried.contains(&(i, j)) && placed[i].is_some() && placed[j].is_some())
        .collect();
    let rest_reports = in_parallel(&rest, options.threads, |&(i, j), threads| {
        let implied = placed[i]
            .zip(placed[j])
            .map(|(pi, pj)| PairPrior::Implied(pi.inverse() * pj));
        align_with(i, j, pair_prior(i, j).or(implied), threads)
    })?;
    reports.extend(rest_reports);
    reports.sort_by_key(|r| (r.i, r.j));
    let mut pairs = Vec::with_capacity(reports.len());
    for report in reports {
        let (i, j) = (report.i, report.j);
        let alignment = &report.alignment;
        tracing::debug!(
            i,
            j,
            keypoints = ?alignment.keypoints,
            matches = alignment.matches,
            orb_inliers = alignment.orb_inliers,
            candidates = alignment.candidates,
            acceptance = format_args!("{:.3}", alignment.agreement.acceptance()),
            agree = alignment.agreement.agree,
            conflict = alignment.agreement.conflict,
            runner_up = format_args!("{:.3}", alignment.runner_up_ratio),
            cross = format_args!("{:.0}", alignment.agreement.cross_agree),
            overlap_cells = format_args!("{:.0}", alignment.agreement.overlap_cells),
            overlap = format_args!("{:.3}", alignment.agreement.overlap_share()),
            transform = ?alignment.a_map_from_b_map.map(|t| crate::geometry::xytheta(&t)),
            verdict = ?alignment.verdict,
            "pair aligned"
        );
        pairs.push(report);
    }
    let res = maps[0].grid().geometry().res_m_per_cell();
    let accepted: Vec<&PairReport> = pairs.iter().filter(|p| p.alignment.accepted()).collect();
    let links: Vec<Link> = accepted
        .iter()
        .filter_map(|p| {
            let t = p.alignment.a_map_from_b_map?;
            Some(Link {
                i: p.i,
                j: p.j,
                i_from_j: t,
                weight: p.alignment.confidence.max(1e-3),
                sigma_xy_m: options.link_sigma_cells * res,
                sigma_theta_rad: options.link_sigma_theta_rad,
            })
        })
        .collect();
    let priors: Vec<Prior> = known
        .iter()
        .enumerate()
        .skip(1)
        .filter_map(|(i, k)| {
            k.map(|t| Prior {
                i,
                anchor_from_i: t,
                sigma_xy_m: options.prior_sigma_xy_m,
                sigma_theta_rad: options.prior_sigma_theta_rad,
            })
        })
        .collect();
    let solution = posegraph::solve(n, 0, &links, &priors, &options.posegraph)?;
    for (k, reason) in &solution.rejected {
        if let Some(l) = links.get(*k) {
            tracing::warn!(
                i = l.i,
                j = l.j,
                ?reason,
                "link rejected by global correction"
            );
        }
    }
    let placements = (0..n)
        .map(|i| {
            let map0_from_map = solution.anchor_from.get(i).copied().flatten();
            let confidence = if i == 0 {
                1.0
            } else if map0_from_map.is_none() {
                0.0
            } else {
                links
                    .iter()
                    .zip(&solution.accepted)
                    .filter(|(l, ok)| **ok && (l.i == i || l.j == i))
                    .map(|(l, _)| l.weight)
                    .fold(0.0, f64::max)
            };
            Placement {
                map0_from_map,
                confidence,
                sigma: solution.sigmas(i),
            }
        })
        .collect();
    Ok(Estimate {
        placements,
        pairs,
        solution,
    })
}

/// A pair with its lower index first.
fn ordered(a: usize, b: usize) -> (usize, usize) {
    (a.min(b), a.max(b))
}

/// Runs `job` over `jobs` on up to `threads` threads (see [`parallel::map_chunked`]); the
/// first error, in job order, if any.
fn in_parallel<J: Sync, R: Send>(
    jobs: &[J],
    threads: usize,
    job: impl Fn(&J, usize) -> Result<R, MergeError> + Sync,
) -> Result<Vec<R>, MergeError> {
    parallel::map_chunked(jobs, threads, "align", job)
        .into_iter()
        .collect()
}

/// Composes the placed maps into one grid in map 0's frame.
pub fn compose_placed(
    grids: &[&OccupancyGrid],
    placements: &[Placement],
    options: &MergeOptions,
) -> Result<OccupancyGrid, MergeError> {
    let inputs: Vec<ComposeInput<'_>> = grids
        .iter()
        .zip(placements)
        .filter_map(|(g, p)| {
            p.map0_from_map.map(|t| ComposeInput {
                grid: g,
                merged_from_map: t,
            })
        })
        .collect();
    Ok(compose::compose(&inputs, &options.compose)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se2;

    #[test]
    fn resolution_change_keeps_the_frame() {
        let g = GridGeometry::new(10, 10, 0.1, se2(1.0, 2.0, 0.5)).unwrap();
        let mut grid = OccupancyGrid::filled(g, 0);
        grid.set(3, 4, 100);
        let fine = at_resolution(&grid, 0.05);
        assert_eq!((fine.width(), fine.height()), (20, 20));
        let p = g.cell_centre_m(3, 4);
        assert_eq!(fine.value_at(p), Some(100));
        assert_eq!(finest_resolution(&[&grid, &fine]), Some(0.05));
    }

    #[test]
    fn empty_input_is_an_error() {
        assert!(matches!(
            estimate(&[], &Priors::default(), &MergeOptions::default()),
            Err(MergeError::Empty)
        ));
    }
}
