//! Links the global correction strains. Around a cycle of links between maps that bend, each
//! link true where its pair overlaps, the rigid solve spreads the cycle's misclosure over its
//! links, and where a link's walls pin its pair hard, they contradict the solved relation. On
//! the 8-robot scattered floor with `--bend` (seed 3, 223 s), a new link closed cycles that
//! missed by up to 1.7 m and 3°: the solve turned one map 2.1° off two of its links, whose
//! walls then conflicted on 866 and 834 cells, and three peers ended 0.6-1.5 m off where
//! their maps overlap the agent's. Dropping the link that closed those cycles leaves one
//! pair's walls contradicted instead of two. Rigid maps close their cycles, so this rarely
//! checks more than each link's own relation.

use super::{MergeError, PairReport};
use crate::align::{self, AlignOptions, PreparedMap, RelationCheck};
use crate::geometry::{Se2, within};
use crate::posegraph::{self, Link, PoseGraphOptions, Prior, Solution};

/// A solved relation this close to its link's own (a fraction of a cell, a tenth of a degree)
/// is where that link's walls agreed: not checked again.
const UNMOVED_CELLS: f64 = 0.5;
const UNMOVED_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;

/// Relations checked once are not checked again within this (one cell, a tenth of a degree):
/// trials of a drop move most pairs by nothing.
const SAME_CHECK_CELLS: f64 = 1.0;
const SAME_CHECK_RAD: f64 = UNMOVED_RAD;

/// How many pairs of judged links the solved placements contradict, how many of them are map
/// 0's, and with how many walls. Map 0 is the anchor every placement is given in, and in the
/// agent its own map: a pair with it is where its robot learns where a peer is. On the
/// 8-robot scattered floor (rigid, seed 3, 205 s), r3 dropped its own link to r0 for fewer
/// conflicting walls (three pairs contradicted, two left), and r0, then placed through a
/// chain, lay 1.18 m off where it meets r3's map; with map 0's pairs counted before the
/// conflicts, r3 drops a link between peers there. Counting them before the whole does worse:
/// on the same floor r4 then kept its own pairs whole at the cost of two peers' (3,095
/// conflicting walls, and r0 placed 0.8 m off for 12 s) where dropping its own link to r5
/// left one pair (364).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
struct Strain {
    contradicted: usize,
    of_map0: usize,
    conflicts: usize,
}

/// Relations checked: the pair, the relation, and the conflicting walls if contradicted.
type Checks = Vec<((usize, usize), Se2, Option<usize>)>;

/// Whether the walls of a pair contradict a relation between its maps: the conflicting
/// walls if they do. [`walls_judge`] asks the maps; tests ask a truth.
pub(super) type Judge<'a> =
    dyn FnMut((usize, usize), &Se2) -> Result<Option<usize>, MergeError> + 'a;

/// The judge of the maps' own walls, exactly at the relation ([`align::measure_relation`]):
/// a re-verification near it ([`align::check_relation`]) re-fits within a window of two cells
/// and two angle steps, then climbs, and on that floor found a link turned 1.9° off its own
/// fit where it agreed, though its maps' walls conflicted as placed.
pub(super) fn walls_judge<'a>(
    maps: &'a [&'a PreparedMap],
    options: &'a AlignOptions,
) -> impl FnMut((usize, usize), &Se2) -> Result<Option<usize>, MergeError> + 'a {
    move |(i, j), relation| {
        let (check, agr) = align::measure_relation(maps[i], maps[j], relation, options)?;
        Ok((check == RelationCheck::Contradicted).then_some(agr.conflict))
    }
}

/// Solves the pose graph over `links` (each with the index of its report in `reports`), then
/// drops links while that leaves fewer pairs of the links the first solve kept contradicted
/// (by `judge`) at the solved placements: each drop the one that leaves fewest, then fewest
/// of map 0's ([`Strain`]), then fewest conflicting walls, then the least confident. Fewer
/// conflicting walls alone drop nothing: on that floor they dropped three true links one
/// after another. A dropped link's report is marked `dropped`; its pair still counts, so a
/// drop must resolve more than it costs. No drop may leave a map unplaced. `res` is the maps'
/// resolution. Returns the links kept and their solution.
pub(super) fn solve_unstrained(
    n: usize,
    res: f64,
    reports: &mut [PairReport],
    links: Vec<(usize, Link)>,
    priors: &[Prior],
    options: &PoseGraphOptions,
    judge: &mut Judge<'_>,
) -> Result<(Vec<Link>, Solution), MergeError> {
    let solve = |kept: &[usize]| {
        let chosen: Vec<Link> = kept.iter().map(|&k| links[k].1).collect();
        posegraph::solve(n, 0, &chosen, priors, options).map(|s| (chosen, s))
    };
    let mut kept: Vec<usize> = (0..links.len()).collect();
    let (mut chosen, mut solution) = solve(&kept)?;
    let judged: Vec<usize> = kept
        .iter()
        .zip(&solution.accepted)
        .filter(|(_, ok)| **ok)
        .map(|(&k, _)| k)
        .collect();
    let mut checks = Checks::new();
    let mut strain_at = |anchor_from: &[Option<Se2>]| -> Result<Option<Strain>, MergeError> {
        let mut strain = Strain::default();
        for &k in &judged {
            let link = &links[k].1;
            let (Some(pi), Some(pj)) = (anchor_from[link.i], anchor_from[link.j]) else {
                return Ok(None);
            };
            let relation = pi.inverse() * pj;
            if within(&link.i_from_j, &relation, UNMOVED_CELLS * res, UNMOVED_RAD) {
                continue;
            }
            let pair = (link.i, link.j);
            let cached = checks.iter().find(|(p, t, _)| {
                *p == pair && within(t, &relation, SAME_CHECK_CELLS * res, SAME_CHECK_RAD)
            });
            let conflicts = match cached {
                Some((_, _, c)) => *c,
                None => {
                    let c = judge(pair, &relation)?;
                    checks.push((pair, relation, c));
                    c
                }
            };
            if let Some(c) = conflicts {
                strain.of_map0 += usize::from(link.i == 0 || link.j == 0);
                strain.contradicted += 1;
                strain.conflicts += c;
            }
        }
        Ok(Some(strain))
    };
    let Some(mut strain) = strain_at(&solution.anchor_from)? else {
        return Ok((chosen, solution));
    };
    while strain.contradicted > 0 {
        let mut best: Option<(Strain, usize, Vec<Link>, Solution)> = None;
        for (at, &k) in kept.iter().enumerate() {
            if !solution.accepted[at] {
                continue;
            }
            let trial: Vec<usize> = kept.iter().copied().filter(|&m| m != k).collect();
            let (trial_links, trial_solution) = solve(&trial)?;
            let unplaces = (0..n).any(|m| {
                solution.anchor_from[m].is_some() && trial_solution.anchor_from[m].is_none()
            });
            if unplaces {
                continue;
            }
            let Some(s) = strain_at(&trial_solution.anchor_from)? else {
                continue;
            };
            let better = best
                .as_ref()
                .is_none_or(|(b, bk, _, _)| (s, links[k].1.weight) < (*b, links[*bk].1.weight));
            if better {
                best = Some((s, k, trial_links, trial_solution));
            }
        }
        let Some((s, k, trial_links, trial_solution)) =
            best.filter(|b| b.0.contradicted < strain.contradicted)
        else {
            break;
        };
        let link = &links[k].1;
        tracing::debug!(
            i = link.i,
            j = link.j,
            contradicted = strain.contradicted,
            of_map0 = strain.of_map0,
            conflicts = strain.conflicts,
            left_contradicted = s.contradicted,
            left_of_map0 = s.of_map0,
            left_conflicts = s.conflicts,
            "the global correction strains links' walls; a link whose drop strains fewer is \
             dropped"
        );
        if let Some(report) = reports.get_mut(links[k].0) {
            report.dropped = true;
        }
        kept.retain(|&m| m != k);
        (chosen, solution, strain) = (trial_links, trial_solution, s);
    }
    Ok((chosen, solution))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::PairAlignment;
    use crate::geometry::se2;

    /// Accepted reports and links `(i, j, i_from_j, weight)`.
    fn case(relations: &[(usize, usize, Se2, f64)]) -> (Vec<PairReport>, Vec<(usize, Link)>) {
        let reports = relations
            .iter()
            .map(|&(i, j, t, _)| PairReport {
                i,
                j,
                alignment: PairAlignment::at_relation(Ok(()), t, Default::default(), false),
                on_probation: false,
                dropped: false,
            })
            .collect();
        let links = relations
            .iter()
            .enumerate()
            .map(|(k, &(i, j, i_from_j, weight))| {
                let link = Link {
                    i,
                    j,
                    i_from_j,
                    weight,
                    sigma_xy_m: 0.05,
                    sigma_theta_rad: 0.01,
                    information: None,
                };
                (k, link)
            })
            .collect();
        (reports, links)
    }

    /// Contradicts a relation more than 0.05 m or 0.2 degrees from the truth, with 100 walls.
    fn truth_judge(
        frames: &[Se2],
    ) -> impl FnMut((usize, usize), &Se2) -> Result<Option<usize>, MergeError> + '_ {
        move |(i, j), relation| {
            let d = (frames[i].inverse() * frames[j]).inverse() * relation;
            let off = d.translation.vector.norm() > 0.05
                || d.rotation.angle().abs() > 0.2f64.to_radians();
            Ok(off.then_some(100))
        }
    }

    fn truth(frames: &[Se2], i: usize, j: usize) -> Se2 {
        frames[i].inverse() * frames[j]
    }

    /// Solves the three links of `frames`' maps with `judge`: only the last link is dropped,
    /// and the other two place every map at its truth.
    fn assert_only_the_last_dropped(
        frames: &[Se2],
        mut reports: Vec<PairReport>,
        links: Vec<(usize, Link)>,
        judge: &mut Judge<'_>,
    ) {
        let options = PoseGraphOptions::default();
        let (kept, solution) =
            solve_unstrained(3, 0.05, &mut reports, links, &[], &options, judge).unwrap();
        let dropped: Vec<bool> = reports.iter().map(|r| r.dropped).collect();
        assert_eq!(dropped, [false, false, true]);
        assert_eq!(kept.len(), 2);
        for m in 1..frames.len() {
            let d = truth(frames, 0, m).inverse() * solution.anchor_from[m].unwrap();
            assert!(
                d.translation.vector.norm() < 1e-6 && d.rotation.angle().abs() < 1e-6,
                "map {m} off the truth by {d:?}"
            );
        }
    }

    #[test]
    fn a_link_that_strains_its_cycle_is_dropped_and_the_others_hold() {
        let frames = [Se2::identity(), se2(8.0, -2.0, 0.4), se2(4.0, 9.0, -0.7)];
        // Link 0-2 turned 2.8 degrees, within the cycle check's tolerance for a triangle, and
        // the most confident: the solve turns the true links to meet it.
        let bad = truth(&frames, 0, 2) * se2(0.0, 0.0, 2.8f64.to_radians());
        let (reports, links) = case(&[
            (0, 1, truth(&frames, 0, 1), 0.9),
            (1, 2, truth(&frames, 1, 2), 0.9),
            (0, 2, bad, 1.0),
        ]);
        let options = PoseGraphOptions::default();
        let all: Vec<Link> = links.iter().map(|l| l.1).collect();
        let spread = posegraph::solve(3, 0, &all, &[], &options).unwrap();
        assert!(
            spread.accepted.iter().all(|ok| *ok),
            "the cycle check kept every link"
        );
        let mut judge = truth_judge(&frames);
        let spread_01 = spread.anchor_from[1].unwrap();
        assert!(
            judge((0, 1), &spread_01).unwrap().is_some(),
            "the solve left link 0-1 where its walls agree"
        );
        assert_only_the_last_dropped(&frames, reports, links, &mut judge);
    }

    #[test]
    fn a_link_between_peers_goes_before_a_link_of_map_0() {
        let frames = [Se2::identity(), se2(8.0, -2.0, 0.4), se2(4.0, 9.0, -0.7)];
        // Each link true where its pair overlaps, as on maps that bend: the triangle misses
        // by 2.8 degrees. Any one drop leaves one pair contradicted; map 0's link to map 1 is
        // the least confident, so counting every pair alike would drop it.
        let turned = truth(&frames, 1, 2) * se2(0.0, 0.0, 2.8f64.to_radians());
        let relations = [
            (0, 1, truth(&frames, 0, 1), 0.5),
            (0, 2, truth(&frames, 0, 2), 1.0),
            (1, 2, turned, 0.9),
        ];
        let (reports, links) = case(&relations);
        let mut judge = |pair: (usize, usize), relation: &Se2| {
            let own = relations
                .iter()
                .find(|r| (r.0, r.1) == pair)
                .map(|r| r.2)
                .unwrap();
            Ok((!within(&own, relation, 0.05, 0.2f64.to_radians())).then_some(100))
        };
        // The maps lie where map 0's links put them.
        assert_only_the_last_dropped(&frames, reports, links, &mut judge);
    }

    #[test]
    fn links_that_agree_are_all_kept_and_not_judged() {
        let (mut reports, links) = case(&[
            (0, 1, Se2::identity(), 1.0),
            (1, 2, Se2::identity(), 1.0),
            (0, 2, Se2::identity(), 1.0),
        ]);
        let mut asked = 0;
        let mut judge = |_: (usize, usize), _: &Se2| {
            asked += 1;
            Ok(Some(1))
        };
        let options = PoseGraphOptions::default();
        let (kept, _) =
            solve_unstrained(3, 0.05, &mut reports, links, &[], &options, &mut judge).unwrap();
        assert_eq!(kept.len(), 3);
        assert!(reports.iter().all(|r| !r.dropped));
        assert_eq!(asked, 0, "a relation where its link put it was judged");
    }
}
