//! Global error correction (merge stage 7): place every map in the anchor's frame from pairwise
//! links, after dropping links that break cycle consistency.
//!
//! Input: `n` maps, an anchor (its pose is the identity), [`Link`]s (`i_from_j`: map j's frame
//! seen in map i's frame, with a confidence `weight` in (0, 1] and sigmas) and optional user
//! [`Prior`]s (`anchor_from_i`, soft). Output: a [`Solution`] with each map's `anchor_from_i`
//! (`None` when nothing connects it to the anchor or to a prior), its marginal covariance, and
//! which links and priors were used and why the others were not.
//!
//! Method, in order:
//! 1. **Cycle consistency.** The cycles checked are every 2-cycle (two links between one pair),
//!    every triangle, and the fundamental cycle each other link closes through a maximum-weight
//!    spanning forest (if no longer than [`PoseGraphOptions::max_cycle_len`]). A cycle is
//!    consistent when its composed transform is near the identity. The tolerance grows with the
//!    cycle: each link may contribute `tol/√3` (so a triangle with short links gets exactly the
//!    configured tolerance), independently, and each link's rotation error also moves the
//!    translation by its lever arm (distance of the intermediate node from the cycle's start):
//!    `tol_θ = cycle_tol_theta_rad·√(L/3)`, `tol_xy = √(L·(cycle_tol_xy_m/√3)² +
//!    Σ_k (cycle_tol_theta_rad/√3 · lever_k)²)`. Each link then counts the consistent and
//!    inconsistent cycles it is in; the link with the largest excess of inconsistent over
//!    consistent cycles is dropped, and everything is recomputed, until no checked cycle is
//!    inconsistent. When no link has an excess, the worst inconsistent cycle's links are the
//!    suspects. When several links are equally suspect (a lone inconsistent triangle: every link
//!    is in one bad cycle and nothing else), cycles cannot tell which is wrong, and the **least
//!    confident** suspect is dropped (lowest weight times the heading information its walls
//!    give, if it has any, then highest index: a link fitted on a small patch of walls carries
//!    a heading error furthest and is likelier to be off): a guess, reported as
//!    [`RejectReason::LeastConfidentOfSuspects`] so callers can tell it from a clear vote.
//! 2. **Initial poses** compose links along the most confident chains from the anchor
//!    (Dijkstra on `-ln(weight)`). Maps not reached are seeded from their tightest prior and
//!    grown from there. A prior on a map already placed by links is checked against the chain
//!    and dropped when it disagrees by more than `prior_gate_sigmas` combined sigmas (and more
//!    than the cycle tolerances): links win over user priors.
//! 3. **Refinement**: Levenberg-Marquardt on all poses jointly (dense, `3(n-1)` unknowns), the
//!    anchor fixed, priors as unary factors, each factor under a robust loss (Huber by default)
//!    on its Mahalanobis norm. A link's information is `weight · diag(1/σ_xy², 1/σ_xy², 1/σ_θ²)`:
//!    a half-confident link pulls half as hard. The marginal covariance of each pose is the
//!    matching 3×3 block of the inverse Gauss-Newton Hessian at the solution.
//!
//! Everything is deterministic: links are visited in index order and ties broken by index.

use crate::geometry::{Se2, se2, wrap_angle};
use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Vector2, Vector3};
use std::collections::{BTreeMap, BTreeSet};

/// A pairwise alignment: map j's frame seen in map i's frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Link {
    /// The map whose frame the transform maps into.
    pub i: usize,
    /// The map whose frame the transform maps from.
    pub j: usize,
    /// `map_i_from_map_j`.
    pub i_from_j: Se2,
    /// Confidence that the link is right, in (0, 1].
    pub weight: f64,
    /// Standard deviation of each translation component, metres.
    pub sigma_xy_m: f64,
    /// Standard deviation of the rotation, radians.
    pub sigma_theta_rad: f64,
    /// The link's information on `(δx, δy, δθ)`, a small motion of map j in its own frame
    /// (metres and radians at its origin), if its evidence says more than the sigmas: walls
    /// that agree over a small area pin the heading less than walls far apart. The cycle
    /// check takes it to tell equally suspect links apart. The refinement still pulls with
    /// the sigmas: with this information in their place, the demo swarms' placements came
    /// out up to three times further off (seed 8: 0.142 m and 0.91 degrees against 0.043 m),
    /// though a replay's chain through a small link came out better.
    pub information: Option<Matrix3<f64>>,
}

/// A known pose of map `i` in the anchor's frame (e.g. `--known-pose`): a soft constraint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prior {
    /// The map it places.
    pub i: usize,
    /// `anchor_map_from_map_i`.
    pub anchor_from_i: Se2,
    /// Standard deviation of each translation component, metres.
    pub sigma_xy_m: f64,
    /// Standard deviation of the rotation, radians.
    pub sigma_theta_rad: f64,
}

/// The loss applied to each factor's Mahalanobis norm `r`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RobustLoss {
    /// Plain least squares: `r²`.
    Squared,
    /// Quadratic up to `robust_scale`, linear beyond: outliers pull with constant force.
    Huber,
    /// `k² ln(1 + r²/k²)`: outliers' pull fades; stronger but less convex than Huber.
    Cauchy,
}

/// Thresholds of the pose-graph solver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseGraphOptions {
    /// Translation tolerance of a triangle of short links, metres (grows with cycle length and
    /// lever arms, see the module docs). Default 0.3 m: a few cells of a 5 cm grid.
    pub cycle_tol_xy_m: f64,
    /// Rotation tolerance of a triangle, radians. Default 3 degrees.
    pub cycle_tol_theta_rad: f64,
    /// Longest fundamental cycle checked, in links. Longer cycles have such loose tolerances
    /// that they say little. Default 6.
    pub max_cycle_len: usize,
    /// Most cycles checked per round, against pathological inputs. Default 20 000.
    pub max_cycles: usize,
    /// A prior is dropped when it is further than this many combined sigmas (its own and the
    /// link chain's) from the link-derived pose. Default 3.
    pub prior_gate_sigmas: f64,
    /// Robust loss of every factor. Default Huber.
    pub robust_loss: RobustLoss,
    /// Scale `k` of the robust loss, in sigmas of the Mahalanobis norm. Default 3: a 3-dof
    /// inlier's norm rarely exceeds it, so inliers are treated as plain least squares.
    pub robust_scale: f64,
    /// Most Levenberg-Marquardt iterations. Default 100.
    pub max_iterations: usize,
    /// Stop when no pose moves by more than this (metres or radians) in a step. Default 1e-10.
    pub step_tol: f64,
    /// Most maps accepted (the solve is dense, cubic in `n`). Default 256.
    pub max_maps: usize,
    /// How a map's heading drifts with distance, radians per square root of a metre (a random
    /// walk: 0.3 degrees per √m, one degree after 11 m, three after 100 m), for cycles through
    /// maps that may bend (see [`drifting_closure_score`]).
    pub drift_theta_rad_per_sqrt_m: f64,
}

impl Default for PoseGraphOptions {
    fn default() -> Self {
        Self {
            cycle_tol_xy_m: 0.3,
            cycle_tol_theta_rad: 3f64.to_radians(),
            max_cycle_len: 6,
            max_cycles: 20_000,
            prior_gate_sigmas: 3.0,
            robust_loss: RobustLoss::Huber,
            robust_scale: 3.0,
            max_iterations: 100,
            step_tol: 1e-10,
            max_maps: 256,
            drift_theta_rad_per_sqrt_m: 0.3f64.to_radians(),
        }
    }
}

/// Why a link was not used.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum RejectReason {
    /// An endpoint out of range, `i == j`, a non-finite transform, a weight outside (0, 1] or
    /// a sigma that is not finite and positive.
    Invalid,
    /// In more inconsistent cycles than consistent ones, by more than any other link.
    OutvotedInCycles {
        /// Consistent cycles through the link when it was dropped.
        consistent: usize,
        /// Inconsistent cycles through the link when it was dropped.
        inconsistent: usize,
    },
    /// Cycles could not tell which of several equally suspect links was wrong; this was the
    /// least confident of them.
    LeastConfidentOfSuspects {
        /// Consistent cycles through the link when it was dropped.
        consistent: usize,
        /// Inconsistent cycles through the link when it was dropped.
        inconsistent: usize,
        /// How many links were equally suspect (this one included).
        suspects: usize,
    },
}

/// Why a prior was not used.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum PriorRejectReason {
    /// Map out of range, non-finite pose or a sigma that is not finite and positive.
    Invalid,
    /// A prior on the anchor, whose pose is the identity by definition.
    OnAnchor,
    /// The links place the map elsewhere; links win.
    ContradictsLinks {
        /// Translation disagreement, metres.
        dxy_m: f64,
        /// Rotation disagreement, radians.
        dtheta_rad: f64,
    },
}

/// Why the solver could not run at all.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum PoseGraphError {
    /// The anchor index is not a map.
    #[error("anchor {anchor} is not one of the {n} maps")]
    AnchorOutOfRange {
        /// The anchor asked for.
        anchor: usize,
        /// Number of maps.
        n: usize,
    },
    /// More maps than `max_maps`.
    #[error("{n} maps exceed the limit of {max}")]
    TooManyMaps {
        /// Number of maps.
        n: usize,
        /// The limit.
        max: usize,
    },
}

/// Poses of all maps in the anchor's frame and the fate of every link and prior.
#[derive(Clone, Debug, PartialEq)]
pub struct Solution {
    /// `anchor_from_i` per map; `None` when neither accepted links nor priors connect it.
    pub anchor_from: Vec<Option<Se2>>,
    /// Marginal covariance of `(x, y, theta)` of each placed map in the anchor frame (zero for
    /// the anchor); `None` for unplaced maps.
    pub covariance: Vec<Option<Matrix3<f64>>>,
    /// Per input link: survived validation and cycle checks.
    pub accepted: Vec<bool>,
    /// Rejected links with the reason, in the order they were dropped.
    pub rejected: Vec<(usize, RejectReason)>,
    /// Per input prior: used as a factor.
    pub prior_accepted: Vec<bool>,
    /// Rejected priors with the reason, by prior index.
    pub rejected_priors: Vec<(usize, PriorRejectReason)>,
    /// Levenberg-Marquardt iterations run.
    pub iterations: usize,
}

impl Solution {
    /// Standard deviations `(σ_x, σ_y, σ_θ)` of map `i`'s pose, if placed.
    pub fn sigmas(&self, i: usize) -> Option<Vector3<f64>> {
        let c = self.covariance.get(i)?.as_ref()?;
        Some(Vector3::new(c[(0, 0)], c[(1, 1)], c[(2, 2)]).map(|v| v.max(0.0).sqrt()))
    }
}

/// Places all maps in the anchor's frame; see the module docs for the method.
pub fn solve(
    n: usize,
    anchor: usize,
    links: &[Link],
    priors: &[Prior],
    options: &PoseGraphOptions,
) -> Result<Solution, PoseGraphError> {
    if anchor >= n {
        return Err(PoseGraphError::AnchorOutOfRange { anchor, n });
    }
    if n > options.max_maps {
        return Err(PoseGraphError::TooManyMaps {
            n,
            max: options.max_maps,
        });
    }
    let mut accepted: Vec<bool> = links.iter().map(|l| link_valid(l, n)).collect();
    let mut rejected: Vec<(usize, RejectReason)> = (0..links.len())
        .filter(|&k| !accepted[k])
        .map(|k| (k, RejectReason::Invalid))
        .collect();
    reject_inconsistent(n, links, &mut accepted, &mut rejected, options);

    let mut prior_accepted = vec![false; priors.len()];
    let mut rejected_priors = Vec::new();
    for (k, p) in priors.iter().enumerate() {
        let valid = finite(&p.anchor_from_i) && positive(p.sigma_xy_m);
        if p.i >= n || !valid || !positive(p.sigma_theta_rad) {
            rejected_priors.push((k, PriorRejectReason::Invalid));
        } else if p.i == anchor {
            rejected_priors.push((k, PriorRejectReason::OnAnchor));
        } else {
            prior_accepted[k] = true;
        }
    }
    let init = initialise(
        n,
        anchor,
        links,
        &accepted,
        priors,
        &mut prior_accepted,
        &mut rejected_priors,
        options,
    );
    rejected_priors.sort_by_key(|(k, _)| *k);
    let graph = Graph {
        anchor,
        links,
        accepted: &accepted,
        priors,
        prior_accepted: &prior_accepted,
        options,
    };
    let Refined {
        state,
        covariance,
        iterations,
    } = graph.refine(&init);
    let anchor_from = (0..n)
        .map(|i| init[i].map(|_| se2(state[i].x, state[i].y, state[i].z)))
        .collect();
    Ok(Solution {
        anchor_from,
        covariance,
        accepted,
        rejected,
        prior_accepted,
        rejected_priors,
        iterations,
    })
}

fn positive(v: f64) -> bool {
    v.is_finite() && v > 0.0
}

fn finite(t: &Se2) -> bool {
    t.translation.vector.iter().all(|v| v.is_finite()) && t.rotation.angle().is_finite()
}

fn link_valid(l: &Link, n: usize) -> bool {
    l.i < n
        && l.j < n
        && l.i != l.j
        && finite(&l.i_from_j)
        && l.weight.is_finite()
        && l.weight > 0.0
        && l.weight <= 1.0
        && positive(l.sigma_xy_m)
        && positive(l.sigma_theta_rad)
        && l.information
            .is_none_or(|m| m.iter().all(|v| v.is_finite()) && (0..3).all(|k| m[(k, k)] > 0.0))
}

/// One traversal step of a cycle: the link and whether it is walked from `i` to `j`.
type Step = (usize, bool);

/// The transform `from_from_to` of a link walked in a direction.
fn step_transform(l: &Link, forward: bool) -> Se2 {
    if forward {
        l.i_from_j
    } else {
        l.i_from_j.inverse()
    }
}

/// The step of link `k` walked out of node `from`.
fn step_from(links: &[Link], k: usize, from: usize) -> Step {
    (k, links[k].i == from)
}

/// Cycles among accepted links: 2-cycles, triangles, and short fundamental cycles of a
/// maximum-weight spanning forest. Deduplicated by their link sets.
fn find_cycles(
    n: usize,
    links: &[Link],
    accepted: &[bool],
    options: &PoseGraphOptions,
) -> Vec<Vec<Step>> {
    let live: Vec<usize> = (0..links.len()).filter(|&k| accepted[k]).collect();
    let mut by_pair: BTreeMap<(usize, usize), Vec<usize>> = BTreeMap::new();
    let mut neighbours = vec![BTreeSet::new(); n];
    for &k in &live {
        let (a, b) = (links[k].i.min(links[k].j), links[k].i.max(links[k].j));
        by_pair.entry((a, b)).or_default().push(k);
        neighbours[a].insert(b);
        neighbours[b].insert(a);
    }
    let mut seen = BTreeSet::new();
    let mut cycles = Vec::new();
    let mut push = |cycle: Vec<Step>, cycles: &mut Vec<Vec<Step>>| {
        let mut key: Vec<usize> = cycle.iter().map(|s| s.0).collect();
        key.sort_unstable();
        if cycles.len() < options.max_cycles && seen.insert(key) {
            cycles.push(cycle);
        }
    };
    for (&(a, b), ks) in &by_pair {
        for (x, &p) in ks.iter().enumerate() {
            for &q in &ks[x + 1..] {
                push(
                    vec![step_from(links, p, a), step_from(links, q, b)],
                    &mut cycles,
                );
            }
        }
        for &c in neighbours[a]
            .intersection(&neighbours[b])
            .filter(|&&c| c > b)
        {
            let (bc, ac) = (&by_pair[&(b, c)], &by_pair[&(a, c)]);
            for &p in ks {
                for &q in bc {
                    for &r in ac {
                        let cycle = vec![
                            step_from(links, p, a),
                            step_from(links, q, b),
                            step_from(links, r, c),
                        ];
                        push(cycle, &mut cycles);
                    }
                }
            }
        }
    }
    // Maximum-weight spanning forest (Kruskal, ties by index), then each other link's cycle.
    let mut order = live.clone();
    order.sort_by(|&p, &q| links[q].weight.total_cmp(&links[p].weight).then(p.cmp(&q)));
    let mut root: Vec<usize> = (0..n).collect();
    fn find(root: &mut [usize], mut x: usize) -> usize {
        while root[x] != x {
            root[x] = root[root[x]];
            x = root[x];
        }
        x
    }
    let mut tree_adj: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n];
    let mut off_tree = Vec::new();
    for k in order {
        let (ra, rb) = (find(&mut root, links[k].i), find(&mut root, links[k].j));
        if ra == rb {
            off_tree.push(k);
        } else {
            root[ra] = rb;
            tree_adj[links[k].i].push((k, links[k].j));
            tree_adj[links[k].j].push((k, links[k].i));
        }
    }
    // parent[v] = (link, parent node), depth by BFS from the lowest node of each tree.
    let mut parent: Vec<Option<(usize, usize)>> = vec![None; n];
    let mut depth = vec![usize::MAX; n];
    for start in 0..n {
        if depth[start] != usize::MAX {
            continue;
        }
        depth[start] = 0;
        let mut queue = std::collections::VecDeque::from([start]);
        while let Some(u) = queue.pop_front() {
            for &(k, v) in &tree_adj[u] {
                if depth[v] == usize::MAX {
                    depth[v] = depth[u] + 1;
                    parent[v] = Some((k, u));
                    queue.push_back(v);
                }
            }
        }
    }
    for k in off_tree {
        let (u, v) = (links[k].i, links[k].j);
        let (mut up_u, mut up_v) = (Vec::new(), Vec::new());
        let (mut a, mut b) = (u, v);
        while a != b {
            // Walk the deeper side up; the BFS tree makes both meet at their common ancestor.
            let (side, node) = if depth[a] >= depth[b] {
                (&mut up_u, &mut a)
            } else {
                (&mut up_v, &mut b)
            };
            let Some((link, p)) = parent[*node] else {
                break;
            };
            side.push(step_from(links, link, *node));
            *node = p;
        }
        if a != b || up_u.len() + up_v.len() + 1 > options.max_cycle_len {
            continue;
        }
        // u up to the ancestor, down to v (reversed steps), then the link back from v to u.
        let mut cycle = up_u;
        cycle.extend(up_v.iter().rev().map(|&(l, f)| (l, !f)));
        cycle.push(step_from(links, k, v));
        push(cycle, &mut cycles);
    }
    cycles
}

/// How far a cycle is from the identity, in units of its tolerance (<= 1 is consistent).
fn cycle_score(links: &[Link], cycle: &[Step], options: &PoseGraphOptions) -> f64 {
    let mut start_from_node = Se2::identity();
    let mut lever_sq = 0.0;
    for (s, &(k, forward)) in cycle.iter().enumerate() {
        start_from_node *= step_transform(&links[k], forward);
        if s + 1 < cycle.len() {
            lever_sq += start_from_node.translation.vector.norm_squared();
        }
    }
    closure_score(&start_from_node, cycle.len(), lever_sq, options)
}

/// How far a cycle of `len` links is from the identity, in units of its tolerance (<= 1 is
/// consistent; see the module docs): `closure` is the cycle's composed transform and
/// `lever_sq` the sum of the squared distances of its intermediate nodes from its start.
pub fn closure_score(closure: &Se2, len: usize, lever_sq: f64, options: &PoseGraphOptions) -> f64 {
    let len = len as f64;
    let (per_xy, per_theta) = per_link_tolerances(options);
    let tol_theta = per_theta * len.sqrt();
    let tol_xy = (len * per_xy * per_xy + per_theta * per_theta * lever_sq).sqrt();
    in_tolerances(closure, tol_xy, tol_theta)
}

/// One link's share of a triangle's tolerances: translation (metres) and rotation (radians).
fn per_link_tolerances(options: &PoseGraphOptions) -> (f64, f64) {
    (
        options.cycle_tol_xy_m / 3f64.sqrt(),
        options.cycle_tol_theta_rad / 3f64.sqrt(),
    )
}

/// How far `closure` is from the identity in units of the tolerances (the larger of the two).
fn in_tolerances(closure: &Se2, tol_xy: f64, tol_theta: f64) -> f64 {
    let dxy = closure.translation.vector.norm();
    let dtheta = closure.rotation.angle().abs();
    (dxy / tol_xy).max(dtheta / tol_theta)
}

/// [`closure_score`] for a cycle through maps whose SLAM drifted: each map's heading drifts as
/// a random walk over the distance between where the cycle enters and leaves it, which the
/// cycle's lever arms bound, so the rotation tolerance grows with them
/// ([`PoseGraphOptions::drift_theta_rad_per_sqrt_m`]); the translation tolerance follows the
/// rotation's over the same levers.
pub fn drifting_closure_score(
    closure: &Se2,
    len: usize,
    lever_sq: f64,
    options: &PoseGraphOptions,
) -> f64 {
    let len = len as f64;
    let (per_xy, per_theta) = per_link_tolerances(options);
    let drift = options.drift_theta_rad_per_sqrt_m.max(0.0);
    let theta_sq = len * per_theta * per_theta + drift * drift * lever_sq.max(0.0).sqrt();
    let tol_xy = (len * per_xy * per_xy + theta_sq / len * lever_sq).sqrt();
    in_tolerances(closure, tol_xy, theta_sq.sqrt())
}

/// Drops links until every checked cycle is consistent (module docs, step 1).
fn reject_inconsistent(
    n: usize,
    links: &[Link],
    accepted: &mut [bool],
    rejected: &mut Vec<(usize, RejectReason)>,
    options: &PoseGraphOptions,
) {
    loop {
        let cycles = find_cycles(n, links, accepted, options);
        let scores: Vec<f64> = cycles
            .iter()
            .map(|c| cycle_score(links, c, options))
            .collect();
        let (mut good, mut bad) = (vec![0usize; links.len()], vec![0usize; links.len()]);
        for (cycle, &score) in cycles.iter().zip(&scores) {
            for &(k, _) in cycle {
                if score <= 1.0 {
                    good[k] += 1;
                } else {
                    bad[k] += 1;
                }
            }
        }
        let excess = |k: usize| bad[k] as i64 - good[k] as i64;
        let outvoted: Vec<usize> = (0..links.len())
            .filter(|&k| accepted[k] && excess(k) > 0)
            .collect();
        let mut suspects = if outvoted.is_empty() {
            // No clear vote: the links of the worst inconsistent cycle (first of equals).
            let worst = (0..cycles.len())
                .filter(|&c| scores[c] > 1.0)
                .reduce(|a, b| if scores[b] > scores[a] { b } else { a });
            match worst {
                Some(c) => cycles[c].iter().map(|s| s.0).collect(),
                None => return,
            }
        } else {
            outvoted
        };
        let top = suspects.iter().map(|&k| excess(k)).max().unwrap_or(0);
        suspects.retain(|&k| excess(k) == top);
        suspects.sort_unstable();
        // Least confident first, as its weight says and as firmly as its walls pin its
        // heading (the error a chain carries furthest); of equals, the highest index.
        let trust = |k: usize| links[k].weight * heading_information(&links[k]);
        let Some(&k) = suspects
            .iter()
            .rev()
            .min_by(|&&p, &&q| trust(p).total_cmp(&trust(q)))
        else {
            return;
        };
        accepted[k] = false;
        let (consistent, inconsistent) = (good[k], bad[k]);
        rejected.push((
            k,
            if suspects.len() == 1 && top > 0 {
                RejectReason::OutvotedInCycles {
                    consistent,
                    inconsistent,
                }
            } else {
                RejectReason::LeastConfidentOfSuspects {
                    consistent,
                    inconsistent,
                    suspects: suspects.len(),
                }
            },
        ));
    }
}

/// How firmly a link pins its heading: the information on its heading that no shift of
/// the map explains (the Schur complement of the translation block), or the sigmas' when the
/// link brings no information of its own.
fn heading_information(l: &Link) -> f64 {
    let Some(m) = l.information else {
        return 1.0 / l.sigma_theta_rad.powi(2);
    };
    let t = m.fixed_view::<2, 2>(0, 0).into_owned();
    let b = m.fixed_view::<2, 1>(0, 2).into_owned();
    match t.try_inverse() {
        Some(inv) => (m[(2, 2)] - (b.transpose() * inv * b)[(0, 0)]).max(0.0),
        None => m[(2, 2)],
    }
}

/// A map's initial pose and the variance of the chain that placed it.
#[derive(Clone, Copy, Debug)]
struct Placement {
    anchor_from: Se2,
    var_xy: f64,
    var_theta: f64,
}

/// Places maps along the most confident link chains from a seed (Dijkstra on `-ln(weight)`),
/// never moving maps placed before.
fn grow(
    seed: usize,
    links: &[Link],
    adj: &[Vec<(usize, usize)>],
    placed: &mut [Option<Placement>],
) {
    let n = placed.len();
    let mut cost = vec![f64::INFINITY; n];
    let mut done = vec![false; n];
    let mut tentative: Vec<Option<Placement>> = vec![None; n];
    cost[seed] = 0.0;
    tentative[seed] = placed[seed];
    loop {
        let next = (0..n)
            .filter(|&v| !done[v] && cost[v].is_finite())
            .reduce(|a, b| if cost[b] < cost[a] { b } else { a });
        let Some(u) = next else { return };
        done[u] = true;
        let Some(from) = tentative[u] else { continue };
        placed[u] = Some(from);
        for &(k, v) in &adj[u] {
            let l = &links[k];
            let c = cost[u] - l.weight.ln();
            if done[v] || placed[v].is_some() || c >= cost[v] {
                continue;
            }
            let u_from_v = step_transform(l, l.i == u);
            let lever_sq = u_from_v.translation.vector.norm_squared();
            cost[v] = c;
            tentative[v] = Some(Placement {
                anchor_from: from.anchor_from * u_from_v,
                var_xy: from.var_xy + l.sigma_xy_m.powi(2) / l.weight + from.var_theta * lever_sq,
                var_theta: from.var_theta + l.sigma_theta_rad.powi(2) / l.weight,
            });
        }
    }
}

/// Initial poses (module docs, step 2); also gates the priors against the link chains.
#[allow(clippy::too_many_arguments)]
fn initialise(
    n: usize,
    anchor: usize,
    links: &[Link],
    accepted: &[bool],
    priors: &[Prior],
    prior_accepted: &mut [bool],
    rejected_priors: &mut Vec<(usize, PriorRejectReason)>,
    options: &PoseGraphOptions,
) -> Vec<Option<Placement>> {
    let mut adj = vec![Vec::new(); n];
    for (k, l) in links.iter().enumerate().filter(|(k, _)| accepted[*k]) {
        adj[l.i].push((k, l.j));
        adj[l.j].push((k, l.i));
    }
    let mut placed = vec![None; n];
    placed[anchor] = Some(Placement {
        anchor_from: Se2::identity(),
        var_xy: 0.0,
        var_theta: 0.0,
    });
    grow(anchor, links, &adj, &mut placed);
    let mut seeds = Vec::new();
    loop {
        // The tightest accepted prior on a map nothing has placed yet seeds its component.
        let seed = (0..priors.len())
            .filter(|&k| prior_accepted[k] && placed[priors[k].i].is_none())
            .min_by(|&a, &b| priors[a].sigma_xy_m.total_cmp(&priors[b].sigma_xy_m));
        let Some(k) = seed else { break };
        let p = &priors[k];
        placed[p.i] = Some(Placement {
            anchor_from: p.anchor_from_i,
            var_xy: p.sigma_xy_m.powi(2),
            var_theta: p.sigma_theta_rad.powi(2),
        });
        seeds.push(k);
        grow(p.i, links, &adj, &mut placed);
    }
    for (k, p) in priors.iter().enumerate() {
        let Some(at) = placed.get(p.i).copied().flatten() else {
            continue;
        };
        if !prior_accepted[k] || seeds.contains(&k) {
            continue;
        }
        let dxy_m = (p.anchor_from_i.translation.vector - at.anchor_from.translation.vector).norm();
        let dtheta_rad =
            wrap_angle(p.anchor_from_i.rotation.angle() - at.anchor_from.rotation.angle()).abs();
        let g = options.prior_gate_sigmas;
        let gate_xy = (g * (p.sigma_xy_m.powi(2) + at.var_xy).sqrt()).max(options.cycle_tol_xy_m);
        let gate_theta = (g * (p.sigma_theta_rad.powi(2) + at.var_theta).sqrt())
            .max(options.cycle_tol_theta_rad);
        if dxy_m > gate_xy || dtheta_rad > gate_theta {
            prior_accepted[k] = false;
            rejected_priors.push((k, PriorRejectReason::ContradictsLinks { dxy_m, dtheta_rad }));
        }
    }
    placed
}

/// What the refinement returns.
struct Refined {
    /// `(x, y, θ)` per map (zeros for unplaced maps).
    state: Vec<Vector3<f64>>,
    /// Marginal covariance per map, `None` for unplaced maps.
    covariance: Vec<Option<Matrix3<f64>>>,
    /// Iterations run.
    iterations: usize,
}

/// The factors of the refinement, with what decides which ones take part.
struct Graph<'a> {
    anchor: usize,
    links: &'a [Link],
    accepted: &'a [bool],
    priors: &'a [Prior],
    prior_accepted: &'a [bool],
    options: &'a PoseGraphOptions,
}

/// One factor linearised: residual, information diagonal, and Jacobian blocks per pose.
struct Factor {
    e: Vector3<f64>,
    info: Vector3<f64>,
    blocks: [(usize, Matrix3<f64>); 2],
    count: usize,
}

impl Graph<'_> {
    /// Residuals and Jacobians of every active factor at `state` (`(x, y, θ)` per map).
    fn factors(&self, state: &[Vector3<f64>], placed: &[bool]) -> Vec<Factor> {
        let mut out = Vec::new();
        for (k, l) in self.links.iter().enumerate() {
            if !self.accepted[k] || !placed[l.i] || !placed[l.j] {
                continue;
            }
            let (xi, xj) = (state[l.i], state[l.j]);
            let (s, c) = xi.z.sin_cos();
            let ri_t = Matrix2::new(c, s, -s, c);
            let d_ri_t = Matrix2::new(-s, c, -c, -s);
            let rz_t = l
                .i_from_j
                .rotation
                .to_rotation_matrix()
                .matrix()
                .transpose();
            let dt = Vector2::new(xj.x - xi.x, xj.y - xi.y);
            let et = rz_t * (ri_t * dt - l.i_from_j.translation.vector);
            let etheta = wrap_angle(xj.z - xi.z - l.i_from_j.rotation.angle());
            let mut a = Matrix3::zeros();
            a.fixed_view_mut::<2, 2>(0, 0).copy_from(&(-rz_t * ri_t));
            a.fixed_view_mut::<2, 1>(0, 2)
                .copy_from(&(rz_t * d_ri_t * dt));
            a[(2, 2)] = -1.0;
            let mut b = Matrix3::zeros();
            b.fixed_view_mut::<2, 2>(0, 0).copy_from(&(rz_t * ri_t));
            b[(2, 2)] = 1.0;
            let ixy = l.weight / l.sigma_xy_m.powi(2);
            out.push(Factor {
                e: Vector3::new(et.x, et.y, etheta),
                info: Vector3::new(ixy, ixy, l.weight / l.sigma_theta_rad.powi(2)),
                blocks: [(l.i, a), (l.j, b)],
                count: 2,
            });
        }
        for (k, p) in self.priors.iter().enumerate() {
            if !self.prior_accepted[k] || !placed[p.i] {
                continue;
            }
            let x = state[p.i];
            let t = p.anchor_from_i.translation.vector;
            let ixy = 1.0 / p.sigma_xy_m.powi(2);
            out.push(Factor {
                e: Vector3::new(
                    x.x - t.x,
                    x.y - t.y,
                    wrap_angle(x.z - p.anchor_from_i.rotation.angle()),
                ),
                info: Vector3::new(ixy, ixy, 1.0 / p.sigma_theta_rad.powi(2)),
                blocks: [(p.i, Matrix3::identity()), (p.i, Matrix3::zeros())],
                count: 1,
            });
        }
        out
    }

    /// Robust cost `ρ(r²)` and weight `ρ'(r²)` of a squared Mahalanobis norm.
    fn robust(&self, r2: f64) -> (f64, f64) {
        let k = self.options.robust_scale;
        match self.options.robust_loss {
            RobustLoss::Squared => (r2, 1.0),
            RobustLoss::Huber if r2 <= k * k => (r2, 1.0),
            RobustLoss::Huber => (2.0 * k * r2.sqrt() - k * k, k / r2.sqrt()),
            RobustLoss::Cauchy => ((k * k) * (r2 / (k * k)).ln_1p(), 1.0 / (1.0 + r2 / (k * k))),
        }
    }

    fn cost(&self, state: &[Vector3<f64>], placed: &[bool]) -> f64 {
        let factors = self.factors(state, placed);
        factors
            .iter()
            .map(|f| self.robust(f.e.dot(&f.info.component_mul(&f.e))).0)
            .sum()
    }

    /// Gauss-Newton system `H dx = -g` over the free poses (`var[i]` is map i's block).
    fn system(
        &self,
        state: &[Vector3<f64>],
        placed: &[bool],
        var: &[Option<usize>],
        dim: usize,
    ) -> (DMatrix<f64>, DVector<f64>) {
        let mut h = DMatrix::zeros(dim, dim);
        let mut g = DVector::zeros(dim);
        for f in self.factors(state, placed) {
            let w = self.robust(f.e.dot(&f.info.component_mul(&f.e))).1;
            let info = Matrix3::from_diagonal(&(f.info * w));
            for &(p, jp) in &f.blocks[..f.count] {
                let Some(vp) = var[p] else { continue };
                let gp = jp.transpose() * info * f.e;
                let mut g_rows = g.fixed_rows_mut::<3>(3 * vp);
                g_rows += gp;
                for &(q, jq) in &f.blocks[..f.count] {
                    let Some(vq) = var[q] else { continue };
                    let hpq = jp.transpose() * info * jq;
                    let mut h_block = h.fixed_view_mut::<3, 3>(3 * vp, 3 * vq);
                    h_block += hpq;
                }
            }
        }
        (h, g)
    }

    /// Levenberg-Marquardt from the initial placement (module docs, step 3).
    fn refine(&self, init: &[Option<Placement>]) -> Refined {
        let n = init.len();
        let placed: Vec<bool> = init.iter().map(Option::is_some).collect();
        let mut state: Vec<Vector3<f64>> = init
            .iter()
            .map(|p| match p {
                Some(p) => {
                    let t = p.anchor_from.translation.vector;
                    Vector3::new(t.x, t.y, p.anchor_from.rotation.angle())
                }
                None => Vector3::zeros(),
            })
            .collect();
        let mut var = vec![None; n];
        let mut dim = 0;
        for i in (0..n).filter(|&i| placed[i] && i != self.anchor) {
            var[i] = Some(dim / 3);
            dim += 3;
        }
        let mut cost = self.cost(&state, &placed);
        let mut lambda = 1e-4;
        let mut iterations = 0;
        while dim > 0 && iterations < self.options.max_iterations {
            iterations += 1;
            let (h, g) = self.system(&state, &placed, &var, dim);
            let mut moved = false;
            let mut max_step = 0.0f64;
            while lambda < 1e12 {
                let mut damped = h.clone();
                for d in 0..dim {
                    damped[(d, d)] += lambda * (h[(d, d)] + 1e-12);
                }
                let Some(chol) = damped.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let dx = chol.solve(&(-&g));
                let mut trial = state.clone();
                for i in 0..n {
                    if let Some(v) = var[i] {
                        trial[i] += dx.fixed_rows::<3>(3 * v);
                        trial[i].z = wrap_angle(trial[i].z);
                    }
                }
                let trial_cost = self.cost(&trial, &placed);
                if trial_cost <= cost {
                    max_step = dx.amax();
                    moved = trial_cost < cost;
                    state = trial;
                    cost = trial_cost;
                    lambda = (lambda / 10.0).max(1e-12);
                    break;
                }
                lambda *= 10.0;
            }
            if !moved || max_step < self.options.step_tol {
                break;
            }
        }
        let mut covariance: Vec<Option<Matrix3<f64>>> =
            placed.iter().map(|&p| p.then(Matrix3::zeros)).collect();
        if dim > 0 {
            let (h, _) = self.system(&state, &placed, &var, dim);
            let inverse = h.cholesky().map(|c| c.inverse());
            for i in 0..n {
                if let Some(v) = var[i] {
                    covariance[i] = inverse
                        .as_ref()
                        .map(|m| m.fixed_view::<3, 3>(3 * v, 3 * v).into_owned());
                }
            }
        }
        Refined {
            state,
            covariance,
            iterations,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::xytheta;
    use proptest::prelude::*;

    fn link(i: usize, j: usize, i_from_j: Se2, weight: f64) -> Link {
        Link {
            i,
            j,
            i_from_j,
            weight,
            sigma_xy_m: 0.05,
            sigma_theta_rad: 0.01,
            information: None,
        }
    }

    /// A link made from true poses, optionally perturbed by `{dx, dy, dtheta}` (applied on j).
    fn true_link(truth: &[Se2], i: usize, j: usize, weight: f64, err: Se2) -> Link {
        link(i, j, truth[i].inverse() * truth[j] * err, weight)
    }

    fn solve_default(n: usize, links: &[Link], priors: &[Prior]) -> Solution {
        solve(n, 0, links, priors, &PoseGraphOptions::default()).unwrap()
    }

    /// Pose error (translation m, rotation rad) of a solution against the truth.
    fn error(sol: &Solution, truth: &[Se2], i: usize) -> (f64, f64) {
        let est = sol.anchor_from[i].unwrap_or_else(|| panic!("map {i} not placed"));
        let (x, y, th) = xytheta(&(truth[i].inverse() * est));
        ((x * x + y * y).sqrt(), th.abs())
    }

    fn assert_matches_truth(sol: &Solution, truth: &[Se2], tol_m: f64, tol_rad: f64) {
        for i in 0..truth.len() {
            let (dxy, dth) = error(sol, truth, i);
            assert!(dxy < tol_m && dth < tol_rad, "map {i}: {dxy} m, {dth} rad");
        }
    }

    /// Four maps around a building, with rotations near ±pi so angle wrapping matters.
    fn square() -> Vec<Se2> {
        vec![
            Se2::identity(),
            se2(10.0, 0.5, 3.0),
            se2(10.5, 9.0, -3.0),
            se2(-0.5, 10.0, 1.2),
        ]
    }

    #[test]
    fn noisy_consistent_loop_recovers_truth() {
        let truth = square();
        let noise = [
            se2(0.03, -0.02, 0.004),
            se2(-0.02, 0.04, -0.006),
            se2(0.01, 0.03, 0.005),
            se2(-0.04, -0.01, -0.003),
        ];
        let links: Vec<Link> = (0..4)
            .map(|k| true_link(&truth, k, (k + 1) % 4, 0.8, noise[k]))
            .collect();
        let sol = solve_default(4, &links, &[]);
        assert!(sol.accepted.iter().all(|&a| a), "{:?}", sol.rejected);
        assert_matches_truth(&sol, &truth, 0.15, 0.01);
        // Uncertainty: zero at the anchor, positive and finite elsewhere.
        assert_eq!(sol.sigmas(0), Some(Vector3::zeros()));
        let s2 = sol.sigmas(2).unwrap();
        assert!(s2.iter().all(|v| v.is_finite() && *v > 0.0), "{s2}");
    }

    #[test]
    fn bad_link_in_redundant_loop_is_outvoted() {
        let truth = square();
        let bad = se2(2.0, 0.0, 30f64.to_radians());
        let mut links = Vec::new();
        for (i, j) in [(0, 1), (1, 2), (2, 3), (3, 0), (0, 2), (1, 3)] {
            links.push(true_link(&truth, i, j, 0.6, Se2::identity()));
        }
        // The bad link is the most confident one: votes, not weights, must catch it.
        links[4] = true_link(&truth, 0, 2, 0.95, bad);
        let sol = solve_default(4, &links, &[]);
        assert_eq!(sol.accepted, vec![true, true, true, true, false, true]);
        assert!(matches!(
            sol.rejected[..],
            [(4, RejectReason::OutvotedInCycles { .. })]
        ));
        assert_matches_truth(&sol, &truth, 1e-6, 1e-6);
    }

    #[test]
    fn noisy_redundant_loop_with_bad_link_under_every_loss() {
        let truth = square();
        let pairs = [(0, 1), (1, 2), (2, 3), (3, 0), (0, 2), (1, 3)];
        let noise = |k: usize| {
            let s = [1.0, -0.7, 0.4, -0.2, 0.9, -1.0][k];
            se2(0.03 * s, -0.02 * s, 0.004 * s)
        };
        let mut links: Vec<Link> = pairs
            .iter()
            .enumerate()
            .map(|(k, &(i, j))| true_link(&truth, i, j, 0.7, noise(k)))
            .collect();
        links[5] = true_link(&truth, 1, 3, 0.7, se2(2.0, 0.0, 30f64.to_radians()));
        for robust_loss in [RobustLoss::Squared, RobustLoss::Huber, RobustLoss::Cauchy] {
            let options = PoseGraphOptions {
                robust_loss,
                ..PoseGraphOptions::default()
            };
            let sol = solve(4, 0, &links, &[], &options).unwrap();
            let rejected: Vec<usize> = sol.rejected.iter().map(|r| r.0).collect();
            assert_eq!(rejected, vec![5], "{robust_loss:?}");
            assert_matches_truth(&sol, &truth, 0.1, 0.01);
        }
    }

    #[test]
    fn bad_link_in_lone_triangle_drops_least_confident() {
        // A lone inconsistent triangle cannot say which link is wrong: the least confident goes.
        let truth = vec![Se2::identity(), se2(5.0, 1.0, 0.7), se2(2.0, 6.0, -2.0)];
        let bad = se2(-1.5, 1.4, -30f64.to_radians());
        let links = vec![
            true_link(&truth, 0, 1, 0.9, Se2::identity()),
            true_link(&truth, 1, 2, 0.3, bad),
            true_link(&truth, 2, 0, 0.8, Se2::identity()),
        ];
        let sol = solve_default(3, &links, &[]);
        assert_eq!(sol.accepted, vec![true, false, true]);
        assert!(matches!(
            sol.rejected[..],
            [(
                1,
                RejectReason::LeastConfidentOfSuspects { suspects: 3, .. }
            )]
        ));
        assert_matches_truth(&sol, &truth, 1e-6, 1e-6);
    }

    #[test]
    fn of_equal_suspects_the_one_its_walls_pin_least_goes() {
        // The same lone bad triangle, the bad link now the most confident by weight but
        // fitted on walls that pin its heading a tenth as well as the others': it goes.
        let truth = vec![Se2::identity(), se2(5.0, 1.0, 0.7), se2(2.0, 6.0, -2.0)];
        let bad = se2(-1.5, 1.4, -30f64.to_radians());
        let (ixy, ith) = (1.0 / 0.05f64.powi(2), 1.0 / 0.01f64.powi(2));
        let pinned = |heading: f64| Some(Matrix3::from_diagonal(&Vector3::new(ixy, ixy, heading)));
        let mut links = vec![
            true_link(&truth, 0, 1, 0.8, Se2::identity()),
            true_link(&truth, 1, 2, 0.9, bad),
            true_link(&truth, 2, 0, 0.8, Se2::identity()),
        ];
        links[0].information = pinned(ith);
        links[1].information = pinned(ith / 10.0);
        links[2].information = pinned(ith);
        let sol = solve_default(3, &links, &[]);
        assert_eq!(sol.accepted, vec![true, false, true], "{:?}", sol.rejected);
        assert_matches_truth(&sol, &truth, 1e-6, 1e-6);
        // With no information of their own, the weight alone decides: a good link goes.
        for l in &mut links {
            l.information = None;
        }
        assert!(solve_default(3, &links, &[]).accepted[1]);
        // Information that is not finite or not positive makes a link unusable.
        links[1].information = Some(Matrix3::zeros());
        assert!(!solve_default(3, &links, &[]).accepted[1]);
    }

    #[test]
    fn headings_drift_over_the_length_of_a_cycle_not_only_its_links() {
        let o = PoseGraphOptions::default();
        // Belgioioso's maps from raw odometry, seen from the last robot's agent: the chain of
        // four links to a pair's best fit closes 0.44 m and 3.7 degrees off, through maps
        // whose starts lie 98 m (root of the summed squares) from the pair's first.
        let closure = se2(-0.26, 0.35, 3.67f64.to_radians());
        let lever_sq = 97.9f64 * 97.9;
        assert!(closure_score(&closure, 4, lever_sq, &o) > 1.0);
        assert!(drifting_closure_score(&closure, 4, lever_sq, &o) <= 1.0);
        // Turned by 11 degrees, or 5 m off, it is no drift.
        let turned = se2(-0.26, 0.35, 11f64.to_radians());
        assert!(drifting_closure_score(&turned, 4, lever_sq, &o) > 1.0);
        let slid = se2(5.0, 0.35, 1f64.to_radians());
        assert!(drifting_closure_score(&slid, 4, lever_sq, &o) > 1.0);
        // The same turn over a short cycle is no drift either.
        assert!(drifting_closure_score(&closure, 4, 10.0 * 10.0, &o) > 1.0);
        // Without drift the two scores are one.
        let rigid = PoseGraphOptions {
            drift_theta_rad_per_sqrt_m: 0.0,
            ..o
        };
        for (c, l) in [(closure, lever_sq), (turned, 400.0), (slid, 0.0)] {
            let (a, b) = (
                closure_score(&c, 3, l, &rigid),
                drifting_closure_score(&c, 3, l, &rigid),
            );
            assert!((a - b).abs() < 1e-12, "{a} {b}");
        }
    }

    #[test]
    fn small_errors_within_tolerance_are_kept() {
        // 0.2 m and 2 degrees around a triangle of short links: inside the default tolerances.
        let truth = vec![Se2::identity(), se2(1.0, 0.0, 0.0), se2(0.0, 1.0, 0.0)];
        let links = vec![
            true_link(&truth, 0, 1, 0.9, se2(0.2, 0.0, 2f64.to_radians())),
            true_link(&truth, 1, 2, 0.9, Se2::identity()),
            true_link(&truth, 2, 0, 0.9, Se2::identity()),
        ];
        let sol = solve_default(3, &links, &[]);
        assert!(sol.rejected.is_empty(), "{:?}", sol.rejected);
    }

    #[test]
    fn disconnected_map_is_none_and_invalid_links_are_rejected() {
        let truth = vec![Se2::identity(), se2(3.0, 0.0, 0.5), se2(0.0, 0.0, 0.0)];
        let mut nan = true_link(&truth, 0, 1, 0.5, Se2::identity());
        nan.sigma_xy_m = f64::NAN;
        let links = vec![
            true_link(&truth, 0, 1, 0.5, Se2::identity()),
            link(0, 7, Se2::identity(), 0.5),
            link(2, 2, Se2::identity(), 0.5),
            link(0, 2, Se2::identity(), 0.0),
            nan,
        ];
        let sol = solve_default(3, &links, &[]);
        assert_eq!(sol.anchor_from[2], None);
        assert_eq!(sol.covariance[2], None);
        assert_eq!(sol.accepted, vec![true, false, false, false, false]);
        let reasons: Vec<usize> = sol.rejected.iter().map(|r| r.0).collect();
        assert_eq!(reasons, vec![1, 2, 3, 4]);
        assert!(error(&sol, &truth, 1).0 < 1e-9);
        assert_eq!(
            solve(3, 3, &links, &[], &PoseGraphOptions::default()),
            Err(PoseGraphError::AnchorOutOfRange { anchor: 3, n: 3 })
        );
    }

    #[test]
    fn prior_alone_places_a_map_and_its_linked_neighbours() {
        let prior = Prior {
            i: 1,
            anchor_from_i: se2(4.0, -2.0, 1.0),
            sigma_xy_m: 0.5,
            sigma_theta_rad: 0.1,
        };
        // Map 2 hangs off map 1 by a link; map 1 has only the prior.
        let links = vec![link(1, 2, se2(1.0, 0.0, 0.5), 0.9)];
        let sol = solve_default(3, &links, &[prior]);
        let (x, y, th) = xytheta(&sol.anchor_from[1].unwrap());
        assert!((x - 4.0).abs() < 1e-9 && (y + 2.0).abs() < 1e-9 && (th - 1.0).abs() < 1e-9);
        let expected = prior.anchor_from_i * se2(1.0, 0.0, 0.5);
        let (dx, dy, dth) = xytheta(&(expected.inverse() * sol.anchor_from[2].unwrap()));
        assert!(dx.abs() < 1e-9 && dy.abs() < 1e-9 && dth.abs() < 1e-9);
        // The prior's sigma is the map's uncertainty; map 2 is less certain still.
        let s1 = sol.sigmas(1).unwrap();
        assert!(
            (s1.x - 0.5).abs() < 1e-6 && (s1.z - 0.1).abs() < 1e-6,
            "{s1}"
        );
        assert!(sol.sigmas(2).unwrap().x > s1.x);
        assert_eq!(sol.prior_accepted, vec![true]);
    }

    #[test]
    fn prior_contradicting_strong_links_loses() {
        let truth = vec![Se2::identity(), se2(6.0, 1.0, 0.4), se2(3.0, 5.0, -0.8)];
        let links = vec![
            true_link(&truth, 0, 1, 0.9, Se2::identity()),
            true_link(&truth, 1, 2, 0.9, Se2::identity()),
        ];
        let wrong = Prior {
            i: 2,
            anchor_from_i: truth[2] * se2(2.0, -1.0, 0.3),
            sigma_xy_m: 0.3,
            sigma_theta_rad: 0.05,
        };
        // A roughly right prior with a loose sigma is used, but the links still dominate.
        let rough = Prior {
            i: 1,
            anchor_from_i: truth[1] * se2(0.3, 0.0, 0.02),
            sigma_xy_m: 1.0,
            sigma_theta_rad: 0.2,
        };
        let on_anchor = Prior { i: 0, ..rough };
        let sol = solve_default(3, &links, &[wrong, rough, on_anchor]);
        assert_eq!(sol.prior_accepted, vec![false, true, false]);
        assert!(matches!(
            sol.rejected_priors[..],
            [
                (0, PriorRejectReason::ContradictsLinks { .. }),
                (2, PriorRejectReason::OnAnchor)
            ]
        ));
        assert_matches_truth(&sol, &truth, 0.01, 1e-3);
    }

    #[test]
    fn refinement_converges_from_a_poor_start() {
        let truth = square();
        let mut links: Vec<Link> = [(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)]
            .iter()
            .map(|&(i, j)| true_link(&truth, i, j, 0.7, Se2::identity()))
            .collect();
        links[2].weight = 0.2;
        let init: Vec<Option<Placement>> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let off = if i == 0 {
                    Se2::identity()
                } else {
                    se2(0.8, -0.5, 0.3)
                };
                Some(Placement {
                    anchor_from: *t * off,
                    var_xy: 0.0,
                    var_theta: 0.0,
                })
            })
            .collect();
        let options = PoseGraphOptions::default();
        let graph = Graph {
            anchor: 0,
            links: &links,
            accepted: &[true; 5],
            priors: &[],
            prior_accepted: &[],
            options: &options,
        };
        let Refined {
            state, iterations, ..
        } = graph.refine(&init);
        for (i, t) in truth.iter().enumerate() {
            let (x, y, th) = xytheta(t);
            let d = state[i] - Vector3::new(x, y, th);
            assert!(
                d.xy().norm() < 1e-6 && wrap_angle(d.z).abs() < 1e-6,
                "map {i}: {d}"
            );
        }
        assert!(iterations > 1);
    }

    proptest! {
        #[test]
        fn consistent_graphs_solve_exactly(
            poses in prop::collection::vec((-20.0..20.0f64, -20.0..20.0f64, -3.1..3.1f64), 2..9),
            parents in prop::collection::vec(any::<u32>(), 8),
            extra in prop::collection::vec((any::<u32>(), any::<u32>(), 0.05..1.0f64), 0..10),
        ) {
            let n = poses.len();
            let mut truth = vec![Se2::identity()];
            truth.extend(poses[1..].iter().map(|&(x, y, th)| se2(x, y, th)));
            let mut links = Vec::new();
            for j in 1..n {
                let i = parents[j - 1] as usize % j;
                links.push(true_link(&truth, i, j, 0.5, Se2::identity()));
            }
            for &(a, b, w) in &extra {
                let (a, b) = (a as usize % n, b as usize % n);
                if a != b {
                    links.push(true_link(&truth, a, b, w, Se2::identity()));
                }
            }
            let sol = solve_default(n, &links, &[]);
            prop_assert!(sol.rejected.is_empty(), "{:?}", sol.rejected);
            for i in 0..n {
                let (dxy, dth) = error(&sol, &truth, i);
                prop_assert!(dxy < 1e-6 && dth < 1e-6, "map {}: {} m {} rad", i, dxy, dth);
            }
        }
    }
}
