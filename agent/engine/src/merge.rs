//! The whole merge: align every pair, correct all poses together, compose (stages 3 to 9).
//!
//! Inputs are prepared maps (features and fields cached per grid revision) at one resolution,
//! the finest of the inputs. Map 0 is the reference: every placement is `map0_from_mapi`.
//! Known poses, the previous round's estimate and peers' links are priors: they seed the
//! search or stand in for it, and every placement they propose passes the same verdict as a
//! searched one. A map that no verified link places is not placed, whatever its prior says.

use crate::align::{
    self, AlignError, AlignOptions, PairAlignment, PairPrior, PreparedMap, RelationCheck, Rivals,
};
use crate::bend::{self, Bend, BendOptions};
use crate::compose::{self, ComposeError, ComposeInput, ComposeOptions};
use crate::geometry::Se2;
use crate::grid::{GridGeometry, OccupancyGrid};
use crate::matching;
use crate::parallel;
use crate::posegraph::{self, Link, PoseGraphError, PoseGraphOptions, Prior, Solution};
use crate::warp::Warp;
use nalgebra::{Matrix3, Vector3};
use std::collections::{BTreeMap, BTreeSet};

mod strained;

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
    /// Bending of placed maps after the global correction (see [`crate::bend`]); `None`, the
    /// default, places every map as one rigid body.
    pub bend: Option<BendOptions>,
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
            bend: None,
        }
    }
}

impl MergeOptions {
    /// These options with maps bending (`true`: [`BendOptions::default`] after placement, and
    /// pairs that fail the rigid verdict only on agreement judged bent, as
    /// [`AlignOptions::elastic`] says) or every map rigid (`false`). The two go together: a
    /// pair accepted bent is drawn crooked unless its map bends too.
    pub fn bending(self, bend: bool) -> Self {
        let bend = bend.then(BendOptions::default);
        Self {
            bend,
            align: AlignOptions {
                elastic: bend,
                ..self.align
            },
            ..self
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
    /// Accepted, but new (see [`Priors::proven`]): it places no map and is no link of the
    /// global correction until a later round on grown maps accepts it again.
    pub on_probation: bool,
    /// Accepted, but dropped: the least confident link of a chain that a direct check
    /// contradicted whose drop resolves the contradiction (see [`drop_contradicted`]).
    pub dropped: bool,
}

impl PairReport {
    /// Whether this pair is a link of the merge: accepted, proven and not dropped.
    pub fn usable(&self) -> bool {
        self.alignment.accepted() && !self.on_probation && !self.dropped
    }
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
    /// What bending did to each map (`None` for map 0 and maps not placed); empty when
    /// [`MergeOptions::bend`] is `None`.
    pub bends: Vec<Option<Bend>>,
}

impl Estimate {
    /// Map `i`'s warp into map 0's frame when it was bent (not left rigid).
    pub fn warp(&self, i: usize) -> Option<&Warp> {
        self.bends
            .get(i)?
            .as_ref()
            .filter(|b| b.left_rigid.is_none())
            .map(|b| &b.warp)
    }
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

/// Rivals of the pair `(i, j)` that a search of it found ([`PairAlignment::rivals`]), as
/// `mapi_from_mapj`: with them a prior is re-verified with the full verdict, without a search.
#[derive(Clone, Debug, PartialEq)]
pub struct PairRivals {
    /// One input.
    pub i: usize,
    /// The other.
    pub j: usize,
    /// The rivals, `mapi_from_mapj`.
    pub i_from_j: Vec<Se2>,
}

/// The rivals known for `i` and `j`, as `mapi_from_mapj`, in either order.
fn rivals_of(rivals: &[PairRivals], i: usize, j: usize) -> Option<Vec<Se2>> {
    rivals.iter().find_map(|r| match (r.i, r.j) {
        (a, b) if (a, b) == (i, j) => Some(r.i_from_j.clone()),
        (a, b) if (a, b) == (j, i) => Some(r.i_from_j.iter().map(Se2::inverse).collect()),
        _ => None,
    })
}

/// A placement of a pair that a live caller holds as proven, or as ready to be: accepted there
/// again with at least `min_agree` agreeing walls, the pair is a link (see [`Priors::proven`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProvenLink {
    /// The pair and its placement.
    pub hint: PairHint,
    /// Agreeing walls the acceptance must show (0: any).
    pub min_agree: usize,
}

/// Two estimates of one pair's relation this close are the same placement (for probation
/// and for a contradiction at or near a chain's relation): drift and refinement move a true
/// placement by centimetres between rounds, a wrong one by metres.
pub const SAME_PLACEMENT_M: f64 = 0.5;
/// The same for headings (about 3 degrees).
pub const SAME_PLACEMENT_RAD: f64 = 0.05;

/// Whether two relations of one pair are the same placement (see [`SAME_PLACEMENT_M`]).
pub fn same_placement(a: &Se2, b: &Se2) -> bool {
    crate::geometry::within(a, b, SAME_PLACEMENT_M, SAME_PLACEMENT_RAD)
}

/// What is already believed about the inputs' poses; all of it is checked, none of it trusted.
#[derive(Clone, Copy, Debug, Default)]
pub struct Priors<'a> {
    /// `known[i]`: a user-given `map0_from_mapi` (one more candidate, and a pose-graph prior).
    pub known: &'a [Option<Se2>],
    /// `previous[i]`: the last round's `map0_from_mapi` (re-verified instead of searched).
    pub previous: &'a [Option<Se2>],
    /// `previous_bends[i]`: what bending did to map i last round, placed at `previous[i]`:
    /// with [`MergeOptions::bend`], the map bends again from there, or keeps that bend when
    /// neither it nor its partners changed (see [`bend::Basis`]); the verdict is unchanged.
    pub previous_bends: &'a [Option<&'a Bend>],
    /// Pairs verified elsewhere (re-verified instead of searched, like `previous`).
    pub pair_hints: &'a [PairHint],
    /// Pairs `(i, j)`, `i < j`, not to search now: their search failed lately on nearly the
    /// same maps (the caller decides when a map has grown enough to be worth another), or
    /// others search them (a live caller's pairs of two peers, whose links carry the rivals).
    /// A prior for them is still re-verified and judged against known `rivals`; with none
    /// known it is checked but not accepted ([`align::Rivals::NotNow`]).
    pub skip_search: &'a [(usize, usize)],
    /// Pairs `(i, j)`, `i < j`, that this caller verified in an earlier round on nearly the
    /// same maps (the caller decides how near, and how long that holds): their accepted
    /// alignment is taken as it stands, neither searched nor re-verified. Re-verifying every
    /// pair of placed maps at every round is most of a swarm's merging work, and a pair whose
    /// maps hardly grew would be re-verified to the same place.
    pub settled: &'a [PairReport],
    /// Rivals of pairs that the caller searched on nearly the same maps: a prior for such a
    /// pair is judged against them instead of a search's (see [`align::align_pair_knowing`]).
    pub rivals: &'a [PairRivals],
    /// Probation, for a live caller whose maps grow (`None`: none, as for files). A pair
    /// accepted at a placement not in this list (or with fewer agreeing walls than its entry
    /// asks) is new: it is reported, but it places no map and is no link until a later round
    /// accepts it again as the caller's entry asks (the caller decides: on maps that grew,
    /// with more agreeing walls than at first). A search that passes on thin margins once, for
    /// maps that do not overlap, rarely keeps passing as the maps grow, and its agreement does
    /// not grow with them.
    pub proven: Option<&'a [ProvenLink]>,
    /// Inputs whose maps no longer change (the caller decides: a live caller, a map that
    /// stood still). A pair of two such is judged as files are, with no probation: no growth
    /// is left to wait for, and a later round would only repeat this verdict.
    pub still: &'a [usize],
}

/// A link's information is at least this share of the sigmas' diagonal, so that walls that
/// all run one way leave the solve well posed.
const LINK_INFORMATION_FLOOR: f64 = 0.01;

/// The information of a link `a_map_from_b_map` in map B's frame at its origin (see
/// [`Link::information`]), from its agreeing walls' `information` in A's cells: their shape,
/// scaled so that the mean information across a wall is that of
/// [`MergeOptions::link_sigma_cells`]. How many walls agree is the link's weight's business.
fn link_information(
    a: &OccupancyGrid,
    a_map_from_b_map: &Se2,
    information: &Matrix3<f64>,
    options: &MergeOptions,
) -> Option<Matrix3<f64>> {
    let across = information[(0, 0)] + information[(1, 1)];
    if !(across > 0.0 && information.iter().all(|v| v.is_finite())) {
        return None;
    }
    let res = a.geometry().res_m_per_cell();
    // A point p of B's map lands in A's cells at q = (R·p + t) / res: a motion (δp, δθ) of B
    // in its own frame moves it by (R·δp - δθ·t⊥) / res, turning it by δθ about A's origin.
    let m = a.geometry().map_from_grid().inverse() * a_map_from_b_map;
    let t = m.translation.vector;
    let mut k = Matrix3::zeros();
    k.fixed_view_mut::<2, 2>(0, 0)
        .copy_from(&(m.rotation.to_rotation_matrix().into_inner() / res));
    k[(0, 2)] = t.y / res;
    k[(1, 2)] = -t.x / res;
    k[(2, 2)] = 1.0;
    let scale = 2.0 / (across * options.link_sigma_cells.powi(2));
    let ixy = 1.0 / (options.link_sigma_cells * res).powi(2);
    let floor = Vector3::new(ixy, ixy, 1.0 / options.link_sigma_theta_rad.powi(2));
    Some(
        k.transpose() * information * k * scale
            + Matrix3::from_diagonal(&(floor * LINK_INFORMATION_FLOOR)),
    )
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
        previous_bends,
        pair_hints,
        skip_search,
        settled,
        rivals,
        proven,
        still,
    } = *priors;
    let n = maps.len();
    if n == 0 {
        return Err(MergeError::Empty);
    }
    // A pair's prior: last round's estimate if both maps had one (re-verified, not searched),
    // else a peer's link (likewise), else what the known poses imply (one more candidate).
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
    let is_proven = |i: usize, j: usize, a: &PairAlignment| {
        still.contains(&i) && still.contains(&j)
            || proven.is_none_or(|links| {
                links.iter().any(|l| {
                    hinted(std::slice::from_ref(&l.hint), i, j)
                        .zip(a.a_map_from_b_map)
                        .is_some_and(|(h, t)| same_placement(&h, &t))
                        && a.agreement.agree >= l.min_agree
                })
            })
    };
    let all_pairs: Vec<(usize, usize)> = (0..n)
        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
        .collect();
    // Each pair's report, and the relation a prior asked it to re-verify (for contradictions
    // below).
    let align_with = |i: usize, j: usize, prior: Option<PairPrior>, threads: usize| {
        let settled = settled
            .iter()
            .find(|r| (r.i, r.j) == (i, j) && r.alignment.accepted());
        if let Some(report) = settled {
            let report = PairReport {
                on_probation: false,
                dropped: false,
                ..report.clone()
            };
            return Ok((report, None));
        }
        let mut align_options = options.align;
        align_options.search.threads = threads;
        let known_rivals = rivals_of(rivals, i, j);
        let judge_by = match &known_rivals {
            Some(r) => Rivals::Known(r),
            None if skip_search.contains(&(i, j)) => Rivals::NotNow,
            None => Rivals::Search,
        };
        align::align_pair_knowing(maps[i], maps[j], prior.as_ref(), judge_by, &align_options)
            .map(|alignment| {
                let on_probation = alignment.accepted() && !is_proven(i, j, &alignment);
                let checked = match prior {
                    Some(PairPrior::Previous(t) | PairPrior::Implied(t)) => Some(t),
                    _ => None,
                };
                let report = PairReport {
                    i,
                    j,
                    alignment,
                    on_probation,
                    dropped: false,
                };
                (report, checked)
            })
            .map_err(MergeError::from)
    };
    let mut checked_at: BTreeMap<(usize, usize), Se2> = BTreeMap::new();
    let mut keep = |done: Vec<(PairReport, Option<Se2>)>| -> Vec<PairReport> {
        done.into_iter()
            .map(|(r, checked)| {
                if let Some(t) = checked {
                    checked_at.insert((r.i, r.j), t);
                }
                r
            })
            .collect()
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
    let first_reports = keep(in_parallel(&first, options.threads, |&(i, j), threads| {
        align_with(i, j, pair_prior(i, j), threads)
    })?);
    let mut placed: Vec<Option<Se2>> = (0..n)
        .map(|i| {
            if i == 0 {
                return Some(Se2::identity());
            }
            first_reports
                .iter()
                .find(|r| r.j == i && r.usable())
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
        let batch_reports = keep(in_parallel(&batch, options.threads, |&(i, j), threads| {
            align_with(i, j, pair_prior(i, j), threads)
        })?);
        for r in &batch_reports {
            tried.insert((r.i, r.j));
            let Some(i_from_j) = r.alignment.a_map_from_b_map.filter(|_| r.usable()) else {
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
    let rest_reports = keep(in_parallel(&rest, options.threads, |&(i, j), threads| {
        let implied = placed[i]
            .zip(placed[j])
            .map(|(pi, pj)| PairPrior::Implied(pi.inverse() * pj));
        align_with(i, j, pair_prior(i, j).or(implied), threads)
    })?);
    reports.extend(rest_reports);
    reports.sort_by_key(|r| (r.i, r.j));
    // Contrary evidence counts: a pair of placed maps that is no link and whose walls
    // contradict the relation the links imply between them drops the least confident link of
    // the chain that implies it whose drop resolves it at a lesser cost.
    drop_contradicted(
        maps,
        &mut reports,
        &checked_at,
        &options.align,
        &options.posegraph,
    )?;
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
            on_probation = report.on_probation,
            dropped = report.dropped,
            contradicted = alignment.contradicted,
            "pair aligned"
        );
        pairs.push(report);
    }
    let res = maps[0].grid().geometry().res_m_per_cell();
    let links: Vec<(usize, Link)> = pairs
        .iter()
        .enumerate()
        .filter(|(_, p)| p.usable())
        .filter_map(|(k, p)| {
            let t = p.alignment.a_map_from_b_map?;
            Some((
                k,
                Link {
                    i: p.i,
                    j: p.j,
                    i_from_j: t,
                    weight: p.alignment.confidence.max(1e-3),
                    sigma_xy_m: options.link_sigma_cells * res,
                    sigma_theta_rad: options.link_sigma_theta_rad,
                    information: link_information(
                        maps[p.i].grid(),
                        &t,
                        &p.alignment.agreement.information,
                        options,
                    ),
                },
            ))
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
    // A link whose walls the solved placements contradict: see `strained`.
    let (links, solution) = strained::solve_unstrained(
        n,
        res,
        &mut pairs,
        links,
        &priors,
        &options.posegraph,
        &mut strained::walls_judge(maps, &options.align),
    )?;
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
    // A prior never decides: a map is placed only if verified links join it to map 0.
    let kept: Vec<(usize, usize)> = links
        .iter()
        .zip(&solution.accepted)
        .filter(|(_, ok)| **ok)
        .map(|(l, _)| (l.i, l.j))
        .collect();
    let joined = connected(n, &kept);
    let placements = (0..n)
        .map(|i| {
            let map0_from_map = solution
                .anchor_from
                .get(i)
                .copied()
                .flatten()
                .filter(|_| joined[i]);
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
                sigma: map0_from_map.and_then(|_| solution.sigmas(i)),
            }
        })
        .collect();
    let mut estimate = Estimate {
        placements,
        pairs,
        solution,
        bends: Vec::new(),
    };
    if let Some(bend) = &options.bend {
        let before: Vec<Option<bend::BentBefore<'_>>> = (0..n)
            .map(|i| {
                let rigid = previous.get(i).copied().flatten()?;
                let bend = previous_bends.get(i).copied().flatten()?;
                // A map that stands still gets no later round to be fitted in.
                let may_wait = !still.contains(&i);
                Some(bend::BentBefore {
                    rigid,
                    bend,
                    may_wait,
                })
            })
            .collect();
        estimate.bends = bend::bend_estimate(
            maps,
            &estimate,
            &before,
            bend,
            &options.align,
            options.threads,
        );
    }
    Ok(estimate)
}

/// Which maps the links `(i, j)` join to map 0.
fn connected(n: usize, links: &[(usize, usize)]) -> Vec<bool> {
    let mut joined = vec![false; n];
    if n == 0 {
        return joined;
    }
    joined[0] = true;
    let mut grew = true;
    while grew {
        grew = false;
        for &(i, j) in links {
            if joined.get(i) != joined.get(j) {
                if let Some(slot) = joined.get_mut(i) {
                    *slot = true;
                }
                if let Some(slot) = joined.get_mut(j) {
                    *slot = true;
                }
                grew = true;
            }
        }
    }
    joined
}

/// The tree of the strongest usable links from map 0: each placed map's pose in map 0's
/// frame and the report that placed it (Prim's order: the most confident link that reaches
/// a new map first, ties by index).
fn link_tree(n: usize, reports: &[PairReport]) -> (Vec<Option<Se2>>, Vec<Option<usize>>) {
    link_tree_without(n, reports, None)
}

/// [`link_tree`] without the link `reports[excluded]`.
fn link_tree_without(
    n: usize,
    reports: &[PairReport],
    excluded: Option<usize>,
) -> (Vec<Option<Se2>>, Vec<Option<usize>>) {
    let mut pose: Vec<Option<Se2>> = vec![None; n];
    let mut by: Vec<Option<usize>> = vec![None; n];
    if n == 0 {
        return (pose, by);
    }
    pose[0] = Some(Se2::identity());
    loop {
        let next = reports
            .iter()
            .enumerate()
            .filter(|&(k, r)| {
                Some(k) != excluded && r.usable() && (pose[r.i].is_some() != pose[r.j].is_some())
            })
            .max_by(|(ka, a), (kb, b)| {
                a.alignment
                    .confidence
                    .total_cmp(&b.alignment.confidence)
                    .then(kb.cmp(ka))
            });
        let Some((k, r)) = next else {
            break;
        };
        let Some(t) = r.alignment.a_map_from_b_map else {
            break;
        };
        match (pose[r.i], pose[r.j]) {
            (Some(pi), None) => {
                pose[r.j] = Some(pi * t);
                by[r.j] = Some(k);
            }
            (None, Some(pj)) => {
                pose[r.i] = Some(pj * t.inverse());
                by[r.i] = Some(k);
            }
            _ => break,
        }
    }
    (pose, by)
}

/// The reports on the tree path between maps `i` and `j` (see [`link_tree`]).
fn tree_path(reports: &[PairReport], by: &[Option<usize>], i: usize, j: usize) -> Vec<usize> {
    let up = |mut m: usize| {
        let mut path = Vec::new();
        while let Some(k) = by.get(m).copied().flatten() {
            path.push(k);
            let r = &reports[k];
            m = if r.i == m { r.j } else { r.i };
        }
        path
    };
    let (from_i, from_j) = (up(i), up(j));
    // Links above the meeting point are on both paths and cancel out.
    let mut path: Vec<usize> = from_i
        .iter()
        .filter(|k| !from_j.contains(k))
        .chain(from_j.iter().filter(|k| !from_i.contains(k)))
        .copied()
        .collect();
    path.sort_unstable();
    path
}

/// Drops, one at a time, a link on the chain between two placed maps that are no
/// link themselves and whose walls contradict the relation the chain implies, until no such
/// pair is left. A chain of links is a tree, which the global correction's cycle checks
/// cannot test; a direct check of the pair it implies can. The contradiction must outweigh
/// the link (see [`AlignOptions::contradiction_weight`]). `checked_at` holds the relation each
/// pair's prior was re-verified at: a relation near it that was not contradicted there is
/// not checked again. Nor is a relation within drift of where the pair's own walls fit best
/// (see [`near_own_best`]). A link whose drop would leave the contradiction standing, or its
/// own maps, joined by the other links, in a worse one, is not dropped: the next weakest is;
/// when no link of the chain may go, the contradiction is set aside (see [`link_to_drop`]).
fn drop_contradicted(
    maps: &[&PreparedMap],
    reports: &mut [PairReport],
    checked_at: &BTreeMap<(usize, usize), Se2>,
    options: &AlignOptions,
    cycles: &PoseGraphOptions,
) -> Result<(), MergeError> {
    let n = maps.len();
    let mut checked: Checked = Vec::new();
    // Contradictions the chain outweighed.
    let mut outweighed: Vec<((usize, usize), Se2)> = Vec::new();
    // Each round drops a link or sets a contradiction aside.
    let rounds = reports.iter().filter(|r| r.usable()).count() + n * n;
    for _ in 0..rounds {
        let (pose, by) = link_tree(n, reports);
        let mut contradiction = None;
        'pairs: for i in 0..n {
            for j in i + 1..n {
                let (Some(pi), Some(pj)) = (pose[i], pose[j]) else {
                    continue;
                };
                if reports.iter().any(|r| (r.i, r.j) == (i, j) && r.usable()) {
                    continue;
                }
                let relation = pi.inverse() * pj;
                if outweighed
                    .iter()
                    .any(|(p, t)| *p == (i, j) && same_placement(t, &relation))
                {
                    continue;
                }
                let report = reports.iter().find(|r| (r.i, r.j) == (i, j));
                let held_at_prior = checked_at.get(&(i, j)).is_some_and(|t| {
                    same_placement(t, &relation)
                        && report.is_some_and(|r| !r.alignment.contradicted)
                });
                if held_at_prior {
                    continue;
                }
                if report.is_some_and(|r| {
                    near_own_best(r, &relation, &pose, &by, reports, options, cycles)
                }) {
                    tracing::trace!(i, j, "a chain within drift of where the pair fits best");
                    continue;
                }
                let conflicts = contradiction_at(maps, (i, j), &relation, &mut checked, options)?;
                tracing::trace!(
                    i,
                    j,
                    ?conflicts,
                    relation = ?crate::geometry::xytheta(&relation),
                    "chain relation checked"
                );
                if let Some(c) = conflicts {
                    contradiction = Some((i, j, relation, c));
                    break 'pairs;
                }
            }
        }
        let Some((i, j, relation, Contradiction { conflicts, agree })) = contradiction else {
            return Ok(());
        };
        let path = tree_path(reports, &by, i, j);
        if path.is_empty() {
            return Ok(());
        }
        let contradiction = ContradictedPair {
            pair: (i, j),
            conflicts,
        };
        let Some(k) = link_to_drop(maps, reports, &path, contradiction, &mut checked, options)?
        else {
            tracing::debug!(
                i,
                j,
                conflicts,
                agree,
                "a direct check contradicts a chain of links, and dropping none of them resolves \
                 it at a lesser cost"
            );
            outweighed.push(((i, j), relation));
            continue;
        };
        let support = reports[k].alignment.agreement.agree as f64;
        if support >= options.contradiction_weight * conflicts as f64 {
            tracing::debug!(
                i,
                j,
                conflicts,
                agree,
                support,
                "a direct check contradicts a chain of links, which outweighs it"
            );
            outweighed.push(((i, j), relation));
            continue;
        }
        tracing::debug!(
            i,
            j,
            conflicts,
            agree,
            support,
            link_i = reports[k].i,
            link_j = reports[k].j,
            "a direct check contradicts a chain of links; the least confident link whose drop \
             resolves it is dropped"
        );
        reports[k].dropped = true;
    }
    Ok(())
}

/// A pair of maps whose walls contradict the relation a chain of links implies, and with how
/// many conflicting walls.
#[derive(Clone, Copy, Debug)]
struct ContradictedPair {
    pair: (usize, usize),
    conflicts: usize,
}

/// The link of `path` (indices into `reports`) that `contradiction` of the chain drops: the
/// first in [`drop_order`] (the least confident, map 0's last) whose drop resolves it and
/// costs less than it. Without the link, the other links must put the contradicted pair
/// apart or where its walls no longer contradict it: a link whose drop leaves the
/// contradiction standing did not make it, and dropping it for it would drop every link of
/// a well-joined swarm in turn (on the 8-robot floor with `--bend`, one pair's 785
/// conflicting walls dropped eight true links, one a round, and four agents lost half their
/// peers). And the link's own maps, joined by the others without it, must not contradict
/// that with more conflicting walls: around a cycle of links between maps that drift,
/// dropping a link moves the drift onto its own pair, at the far end of a longer chain; a
/// wrong link's maps, joined by true links instead, agree there. `None` when no link of the
/// path may go. `checked` caches the relations checked (see
/// [`drop_contradicted`]).
fn link_to_drop(
    maps: &[&PreparedMap],
    reports: &[PairReport],
    path: &[usize],
    contradiction: ContradictedPair,
    checked: &mut Checked,
    options: &AlignOptions,
) -> Result<Option<usize>, MergeError> {
    for k in drop_order(reports, path) {
        let (pose, _) = link_tree_without(maps.len(), reports, Some(k));
        // What the walls of `pair` say where the links other than `k` put its maps: nothing
        // if those links leave one of them out.
        let mut walls_of = |pair: (usize, usize)| match pose[pair.0].zip(pose[pair.1]) {
            Some((pi, pj)) => contradiction_at(maps, pair, &(pi.inverse() * pj), checked, options),
            None => Ok(None),
        };
        let still = walls_of(contradiction.pair)?;
        if still.is_some() {
            tracing::trace!(
                link_i = reports[k].i,
                link_j = reports[k].j,
                ?still,
                "the contradiction stands without a link"
            );
            continue;
        }
        let moved_onto_it = walls_of((reports[k].i, reports[k].j))?;
        tracing::trace!(
            link_i = reports[k].i,
            link_j = reports[k].j,
            ?moved_onto_it,
            "the contradiction goes without a link; its own maps' walls there"
        );
        if moved_onto_it.is_none_or(|c| c.conflicts <= contradiction.conflicts) {
            return Ok(Some(k));
        }
    }
    Ok(None)
}

/// The links of `path` in the order [`link_to_drop`] tries them: map 0's last, each kind the
/// least confident first. Map 0 is the anchor, in the agent its own map, and a link of it is
/// where its robot learns where a peer is. On the 8-robot scattered floor (rigid, seed 3,
/// 232 s), r0's direct check of two peers, 3 and 6, contradicted the chain between them (207
/// conflicting walls, 69 agreeing, over 5% of the maps), and the least confident link of that
/// chain was r0's own link to map 3 (499 agreeing walls): dropped, map 3 hung from map 1,
/// 1.01 m off where it meets r0's map.
fn drop_order(reports: &[PairReport], path: &[usize]) -> Vec<usize> {
    let of_map0 = |k: usize| reports[k].i == 0 || reports[k].j == 0;
    let mut order = path.to_vec();
    order.sort_by(|&a, &b| {
        of_map0(a)
            .cmp(&of_map0(b))
            .then(
                reports[a]
                    .alignment
                    .confidence
                    .total_cmp(&reports[b].alignment.confidence),
            )
            .then(a.cmp(&b))
    });
    order
}

/// Relations checked directly: the pair, the relation, and its walls if they contradicted it.
type Checked = Vec<((usize, usize), Se2, Option<Contradiction>)>;

/// The direct check of `pair` at `relation`, taken from `checked` if a relation near it was
/// checked already: the walls, if they contradict it.
fn contradiction_at(
    maps: &[&PreparedMap],
    pair: (usize, usize),
    relation: &Se2,
    checked: &mut Checked,
    options: &AlignOptions,
) -> Result<Option<Contradiction>, MergeError> {
    if let Some((_, _, c)) = checked
        .iter()
        .find(|(p, t, _)| *p == pair && same_placement(t, relation))
    {
        return Ok(*c);
    }
    let (check, agr) = align::check_relation(maps[pair.0], maps[pair.1], relation, options)?;
    let c = (check == RelationCheck::Contradicted).then_some(Contradiction {
        conflicts: agr.conflict,
        agree: agr.agree,
    });
    checked.push((pair, *relation, c));
    Ok(c)
}

/// The walls of a direct check that contradicted a chain's relation.
#[derive(Clone, Copy, Debug)]
struct Contradiction {
    /// Conflicting walls.
    conflicts: usize,
    /// Agreeing walls.
    agree: usize,
}

/// Whether the `relation` a chain of links (the link tree `by` over maps posed at `pose`, as
/// [`link_tree`] gives them) implies between the maps of `report` lies within drift of where
/// the pair's own walls fit best: its own accepted placement, or the best a search of it
/// found, if that agreed on at least [`AlignOptions::elastic_min_acceptance`]. Drift is the
/// pose graph's cycle tolerance (`cycles`) over the cycle the chain and that placement close,
/// its heading tolerance grown as headings drift over the cycle's lever arms
/// ([`posegraph::drifting_closure_score`]). Maps that bend make every such chain conflict
/// with the pair's walls by the drift between them; a wrong link makes it miss the pair's
/// best by metres or by a turn, or the pair fits nowhere.
fn near_own_best(
    report: &PairReport,
    relation: &Se2,
    pose: &[Option<Se2>],
    by: &[Option<usize>],
    reports: &[PairReport],
    options: &AlignOptions,
    cycles: &PoseGraphOptions,
) -> bool {
    let a = &report.alignment;
    let fits =
        a.accepted() || (a.searched && a.agreement.acceptance() >= options.elastic_min_acceptance);
    let (Some(best), Some(pi), true) = (a.a_map_from_b_map, pose[report.i], fits) else {
        return false;
    };
    let path = tree_path(reports, by, report.i, report.j);
    let nodes: BTreeSet<usize> = path
        .iter()
        .flat_map(|&k| [reports[k].i, reports[k].j])
        .filter(|&m| m != report.i)
        .collect();
    let lever_sq: f64 = nodes
        .iter()
        .filter_map(|&m| pose[m])
        .map(|pm| (pi.inverse() * pm).translation.vector.norm_squared())
        .sum();
    let closure = best.inverse() * relation;
    posegraph::drifting_closure_score(&closure, path.len() + 1, lever_sq, cycles) <= 1.0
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

/// Composes the placed maps of `estimate` into one grid in map 0's frame, each bent map
/// through its warp.
pub fn compose_placed(
    grids: &[&OccupancyGrid],
    estimate: &Estimate,
    options: &MergeOptions,
) -> Result<OccupancyGrid, MergeError> {
    let inputs: Vec<ComposeInput<'_>> = grids
        .iter()
        .zip(&estimate.placements)
        .enumerate()
        .filter_map(|(i, (g, p))| {
            p.map0_from_map.map(|t| ComposeInput {
                grid: g,
                merged_from_map: t,
                warp: estimate.warp(i),
            })
        })
        .collect();
    Ok(compose::compose(&inputs, &options.compose)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se2;

    /// A pair's report: its best placement, the walls there, searched or not, accepted or not.
    fn report(
        i: usize,
        j: usize,
        best: Se2,
        agree: usize,
        conflict: usize,
        searched: bool,
    ) -> PairReport {
        let agreement = crate::verify::Agreement {
            agree,
            conflict,
            ..crate::verify::Agreement::default()
        };
        let rejected = Err(align::Rejection::LowAcceptance);
        PairReport {
            i,
            j,
            alignment: PairAlignment {
                searched,
                ..PairAlignment::at_relation(rejected, best, agreement, false)
            },
            on_probation: false,
            dropped: false,
        }
    }

    #[test]
    fn a_chain_within_drift_of_where_a_pair_fits_best_is_no_contradiction() {
        // Map 2 reached from map 3 through map 0, 57 m away: as belgioioso's maps from raw
        // odometry, the pair's own best is 0.85 m and 1.1 degrees from the chain's relation.
        let links = [
            report(0, 2, se2(4.03, -12.34, 1.882), 2626, 244, true),
            report(0, 3, se2(-5.84, 44.49, 1.861), 1179, 91, true),
        ];
        let pose = [
            Some(Se2::identity()),
            None,
            links[0].alignment.a_map_from_b_map,
            links[1].alignment.a_map_from_b_map,
        ];
        // Maps 2 and 3 hang from map 0 by links 0 and 1.
        let by = [None, None, Some(0), Some(1)];
        let chain = se2(57.13, -8.02, -0.021);
        let (align, cycles) = (AlignOptions::default(), PoseGraphOptions::default());
        let near = |r: &PairReport, relation: &Se2| {
            near_own_best(r, relation, &pose, &by, &links, &align, &cycles)
        };
        let best = report(2, 3, se2(57.29, -7.18, -0.002), 828, 470, true);
        assert!(near(&best, &chain));
        // Metres off, or turned: a wrong link's chain, whatever the pair's walls say.
        assert!(!near(&best, &se2(52.0, -8.0, -0.02)));
        assert!(!near(&best, &se2(57.13, -8.02, 0.2)));
        // A best that hardly agrees says nothing of where the pair fits.
        assert!(!near(
            &report(2, 3, se2(57.29, -7.18, -0.002), 300, 700, true),
            &chain
        ));
        // Nor does a re-verification at a relation given to it, without a search.
        assert!(!near(
            &report(2, 3, se2(57.29, -7.18, -0.002), 828, 470, false),
            &chain
        ));
    }

    #[test]
    fn a_contradicted_chain_loses_a_link_of_map_0_last() {
        // A chain from map 3 to map 6 through map 0, whose link to map 3 is the least
        // confident: the links between peers are tried first, each kind weakest first.
        let link = |i, j, confidence| {
            let r = report(i, j, Se2::identity(), 100, 0, true);
            PairReport {
                alignment: PairAlignment {
                    confidence,
                    ..r.alignment
                },
                ..r
            }
        };
        let reports = [
            link(0, 3, 0.3),
            link(0, 7, 0.9),
            link(5, 7, 0.5),
            link(1, 5, 0.8),
            link(1, 6, 0.6),
            link(2, 4, 0.1),
        ];
        assert_eq!(drop_order(&reports, &[0, 1, 2, 3, 4]), [2, 4, 3, 0, 1]);
    }

    #[test]
    fn bending_sets_bend_and_bent_verdict_together() {
        let bent = MergeOptions::default().bending(true);
        assert!(bent.bend.is_some() && bent.align.elastic.is_some());
        let rigid = bent.bending(false);
        assert!(rigid.bend.is_none() && rigid.align.elastic.is_none());
    }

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
    fn link_information_is_the_walls_information_seen_from_b() {
        use nalgebra::{Point2, Vector2};
        let res = 0.05;
        let g = GridGeometry::new(100, 100, res, se2(1.0, -2.0, 0.3)).unwrap();
        let a = OccupancyGrid::filled(g, 0);
        let a_from_b = se2(4.0, 1.0, -0.7);
        // Walls in A's cells: position, normal's direction, straightness.
        let walls = [
            ((10.0, 20.0), 0.0, 1.0),
            ((60.0, 25.0), 1.2, 0.7),
            ((30.0, 80.0), 2.5, 0.9),
            ((75.0, 70.0), -0.4, 1.0),
        ];
        let b_from_cells = a_from_b.inverse() * g.map_from_grid();
        let (mut in_a, mut in_b) = (Matrix3::zeros(), Matrix3::zeros());
        for ((x, y), angle, w) in walls {
            let (ux, uy) = (f64::cos(angle), f64::sin(angle));
            let j = Vector3::new(ux, uy, uy * x - ux * y);
            in_a += w * j * j.transpose();
            // The same wall in B's map frame, and how far a motion of B moves it across
            // itself, in A's cells.
            let p = b_from_cells * Point2::new(x * res, y * res);
            let n = b_from_cells.rotation * Vector2::new(ux, uy);
            let jb = Vector3::new(n.x, n.y, n.y * p.x - n.x * p.y) / res;
            in_b += w * jb * jb.transpose();
        }
        let o = MergeOptions::default();
        let got = link_information(&a, &a_from_b, &in_a, &o).unwrap();
        let scale = 2.0 / (in_a[(0, 0)] + in_a[(1, 1)]);
        let ixy = 1.0 / (o.link_sigma_cells * res).powi(2);
        let floor = Vector3::new(ixy, ixy, 1.0 / o.link_sigma_theta_rad.powi(2));
        let want = in_b * scale + Matrix3::from_diagonal(&(floor * LINK_INFORMATION_FLOOR));
        assert!((got - want).norm() < 1e-9 * want.norm(), "{got} {want}");
        // No agreeing wall, no information of its own: the sigmas serve.
        assert!(link_information(&a, &a_from_b, &Matrix3::zeros(), &o).is_none());
    }

    #[test]
    fn empty_input_is_an_error() {
        assert!(matches!(
            estimate(&[], &Priors::default(), &MergeOptions::default()),
            Err(MergeError::Empty)
        ));
    }
}
