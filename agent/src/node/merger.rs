//! The merge side of a node: which maps go into an estimate, the estimate itself as a job that
//! can run on any thread, and composition of the merged map from the current placements.

use super::peers::MapKey;
use engine::align::{AlignOptions, PairAlignment, PreparedMap, Rejection};
use engine::bend::Bend;
use engine::features::FeatureSet;
use engine::geometry::Se2;
use engine::grid::OccupancyGrid;
use engine::merge::{
    self, Estimate, MergeError, MergeOptions, PairHint, PairReport, PairRivals, Priors, ProvenLink,
};
use engine::warp::Warp;
use nalgebra::{Point2, Vector3};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// One map handed to an estimate.
#[derive(Debug, Clone)]
pub struct MergeInput {
    /// Whose map.
    pub key: MapKey,
    /// Its grid.
    pub grid: Arc<OccupancyGrid>,
    /// Its revision.
    pub revision: u64,
    /// Features its owner computed on this revision, if any.
    pub features: Option<Arc<FeatureSet>>,
    /// Known cells in this revision.
    pub known_cells: usize,
}

/// A prepared map with what it was prepared from.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Revision of the grid.
    pub revision: u64,
    /// Resolution it was prepared at.
    pub res_m_per_cell: f64,
    /// The prepared map.
    pub map: Arc<PreparedMap>,
}

/// Preparations shared by the nodes of one process: a simulated swarm, where every agent
/// would otherwise prepare each robot's map revision once more on the same cores. Preparing
/// is a pure function of the grid and the options, so a preparation is reused only for a
/// grid equal cell for cell and equal options: estimates come out the same with or without.
#[derive(Clone, Debug, Default)]
pub struct PreparationPool {
    /// The latest preparation of each map.
    latest: Arc<Mutex<BTreeMap<MapKey, Pooled>>>,
}

/// A preparation and the options it was made with.
#[derive(Debug)]
struct Pooled {
    options: AlignOptions,
    map: Arc<PreparedMap>,
}

impl PreparationPool {
    /// A preparation of exactly `grid` with `options`, if some node made one.
    fn get(
        &self,
        key: &MapKey,
        grid: &OccupancyGrid,
        options: &AlignOptions,
    ) -> Option<Arc<PreparedMap>> {
        // A poisoned lock only loses the sharing, never a result.
        let latest = self.latest.lock().ok()?;
        let pooled = latest.get(key)?;
        (pooled.options == *options && pooled.map.grid() == grid).then(|| Arc::clone(&pooled.map))
    }

    fn put(&self, key: &MapKey, options: &AlignOptions, map: &Arc<PreparedMap>) {
        if let Ok(mut latest) = self.latest.lock() {
            let pooled = Pooled {
                options: *options,
                map: Arc::clone(map),
            };
            latest.insert(key.clone(), pooled);
        }
    }
}

/// Everything an estimate needs, detached from the node so it can run on a worker thread.
/// Input 0 is this agent's own map.
#[derive(Debug)]
pub struct EstimateJob {
    inputs: Vec<MergeInput>,
    cached: Vec<Option<Prepared>>,
    previous: Vec<Option<Se2>>,
    /// What bending did to each map in the round that placed it at `previous`: to bend
    /// again from, or to keep when nothing changed.
    previous_bends: Vec<Option<Arc<Bend>>>,
    hints: Vec<PairHint>,
    skip: Vec<(usize, usize)>,
    settled: Vec<PairReport>,
    rivals: Vec<KnownRivals>,
    proven: Vec<ProvenLink>,
    still: Vec<usize>,
    options: MergeOptions,
    pool: Option<PreparationPool>,
}

/// What a node knows of its pairs beyond their placements, for [`EstimateJob::new`]; all by
/// input index.
#[derive(Debug, Default)]
pub struct PairKnowledge {
    /// Pairs not searched without a prior.
    pub skip: Vec<(usize, usize)>,
    /// Pairs taken as they stand (`i < j`).
    pub settled: Vec<PairReport>,
    /// Rivals a search of the pair found on nearly these maps (this node's or a peer's).
    pub rivals: Vec<KnownRivals>,
    /// Pairs whose placement passed on smaller maps: accepted there again, they are links;
    /// any other accepted pair is on probation (see [`Priors::proven`]).
    pub proven: Vec<ProvenLink>,
    /// Inputs whose maps no longer change (see [`Priors::still`]).
    pub still: Vec<usize>,
}

/// Rivals of a pair that a search found, with the maps' known cells at that search (for how
/// long they stand in for a new search: see [`super::placements`]).
#[derive(Debug, Clone, PartialEq)]
pub struct KnownRivals {
    /// The rivals, by input index.
    pub rivals: PairRivals,
    /// Known cells of map `rivals.i` and map `rivals.j` at the search.
    pub searched_known: (usize, usize),
}

/// Where the rivals an accepted pair was judged against came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RivalsFrom {
    /// This estimate searched the pair.
    Searched,
    /// Given ([`PairKnowledge::rivals`]): found by a search when the maps (`a`, `b`) knew
    /// these many cells.
    Given((usize, usize)),
    /// Neither.
    Unknown,
}

/// A pair an estimate aligned and accepted (not taken as settled).
#[derive(Debug, Clone)]
pub struct VerifiedPair {
    /// The first map.
    pub a: MapKey,
    /// The second.
    pub b: MapKey,
    /// The alignment of the second in the first's frame.
    pub alignment: PairAlignment,
    /// New: it placed nothing (see [`Priors::proven`]).
    pub on_probation: bool,
    /// Where the rivals it was judged against came from.
    pub rivals_from: RivalsFrom,
}

/// Where one map was placed.
#[derive(Debug, Clone, PartialEq)]
pub struct Placed {
    /// `my_map_from_map`: the map's rigid placement (for a map that bends, its best rigid fit
    /// where it overlaps the maps it is linked to).
    pub my_from_map: Se2,
    /// A map that bends: the warp that carries it into my map, in place of `my_from_map`.
    pub warp: Option<Arc<Warp>>,
    /// How far the warp departs from `my_from_map` where the map has walls: metres, and
    /// radians (zero when rigid).
    pub bend: (f64, f64),
    /// What bending did to the map in the estimate that placed it (bent or left rigid), for
    /// the next estimate to bend it from, or keep; `None` with bending off, and for a
    /// placement restored from the state file.
    pub last_bend: Option<Arc<Bend>>,
    /// Whether that bend waits for its next fit ([`Bend::waits`]): left rigid by its last
    /// fits and placed rigidly since, it is owed a fit once its grid stands still.
    pub bend_waits: bool,
    /// Confidence of its best link, 0..=1.
    pub confidence: f64,
    /// Standard deviations of (x, y, theta) from the global correction.
    pub sigma: Option<Vector3<f64>>,
    /// Acceptance index of the best verified pair the map took part in.
    pub acceptance: f64,
    /// Agreeing wall cells of that pair.
    pub agreeing_cells: usize,
    /// The map's grid revision the estimate used.
    pub revision: u64,
}

/// What an estimate found.
#[derive(Debug)]
pub struct EstimateOutcome {
    /// The maps and revisions it ran on, in input order.
    pub inputs: Vec<(MapKey, u64)>,
    /// Prepared maps to keep for the next round.
    pub prepared: Vec<(MapKey, Prepared)>,
    /// Placements of the maps that merged, or why the estimate failed.
    pub placed: Result<BTreeMap<MapKey, Placed>, String>,
    /// Pairs aligned in all.
    pub pairs: usize,
    /// Pairs settled by re-verifying a prior (previous round or a peer's link), without a
    /// search.
    pub reverified_pairs: usize,
    /// Pairs searched (ORB and the coarse search), the expensive part of an estimate.
    pub searched_pairs: usize,
    /// Pairs tried that did not align.
    pub failed_pairs: Vec<(MapKey, MapKey)>,
    /// Pairs that aligned.
    pub aligned_pairs: Vec<(MapKey, MapKey)>,
    /// Pairs aligned and accepted by this estimate (not taken as settled).
    pub verified: Vec<VerifiedPair>,
    /// Pairs that are links of this estimate: accepted (or settled), proven, not dropped.
    pub usable_pairs: Vec<(MapKey, MapKey)>,
    /// Pairs taken as settled, without any alignment work.
    pub settled_pairs: usize,
    /// Wall time it took.
    pub elapsed: Duration,
}

impl Placed {
    /// Where a point of the map lies in mine.
    pub fn carry(&self, p: Point2<f64>) -> Point2<f64> {
        self.warp
            .as_ref()
            .map_or(self.my_from_map * p, |w| w.apply(p))
    }

    /// The rigid transform that carries the map near its point `p` into mine.
    pub fn local(&self, p: Point2<f64>) -> Se2 {
        self.warp.as_ref().map_or(self.my_from_map, |w| w.local(p))
    }
}

impl EstimateJob {
    /// A job over `inputs` (own map first), reusing `cache` where revisions match, with the
    /// last round's placement of each map (its rigid `my_from_map`, and what bending did to
    /// it then) and what the node knows of the pairs (see [`PairKnowledge`]).
    pub fn new(
        inputs: Vec<MergeInput>,
        cache: &BTreeMap<MapKey, Prepared>,
        previous_of: impl Fn(&MapKey) -> Option<(Se2, Option<Arc<Bend>>)>,
        hints: Vec<PairHint>,
        knowledge: PairKnowledge,
        options: MergeOptions,
    ) -> Self {
        let PairKnowledge {
            skip,
            settled,
            rivals,
            proven,
            still,
        } = knowledge;
        let res = inputs
            .iter()
            .map(|i| i.grid.geometry().res_m_per_cell())
            .fold(f64::INFINITY, f64::min);
        let cached = inputs
            .iter()
            .map(|i| {
                cache
                    .get(&i.key)
                    .filter(|p| p.revision == i.revision && p.res_m_per_cell == res)
                    .cloned()
            })
            .collect();
        let (previous, previous_bends) = inputs
            .iter()
            .enumerate()
            .map(|(k, i)| if k == 0 { None } else { previous_of(&i.key) })
            .map(|p| p.map_or((None, None), |(t, w)| (Some(t), w)))
            .unzip();
        Self {
            inputs,
            cached,
            previous,
            previous_bends,
            hints,
            skip,
            settled,
            rivals,
            proven,
            still,
            options,
            pool: None,
        }
    }

    /// The same job, taking preparations from `pool` and adding its own to it.
    pub fn sharing(mut self, pool: Option<PreparationPool>) -> Self {
        self.pool = pool;
        self
    }

    /// Prepares what is not cached, aligns and solves. Blocking; seconds at most.
    pub fn run(self) -> EstimateOutcome {
        // Whose estimate, for the logs of a process that runs many (a simulated swarm); at
        // warn level, so the default filter's warnings (a link the global correction
        // rejected) name it too.
        let _span = self
            .inputs
            .first()
            .map(|i| tracing::warn_span!("estimate", robot = %i.key.robot).entered());
        let clock = Instant::now();
        let keys: Vec<(MapKey, u64)> = self
            .inputs
            .iter()
            .map(|i| (i.key.clone(), i.revision))
            .collect();
        let res = self
            .inputs
            .iter()
            .map(|i| i.grid.geometry().res_m_per_cell())
            .fold(f64::INFINITY, f64::min);
        let mut prepared: Vec<Option<Prepared>> = Vec::with_capacity(self.inputs.len());
        for (input, cached) in self.inputs.iter().zip(self.cached) {
            if let Some(c) = cached {
                prepared.push(Some(c));
                continue;
            }
            let grid = merge::at_resolution(&input.grid, res);
            let align = &self.options.align;
            let pooled = self
                .pool
                .as_ref()
                .and_then(|p| p.get(&input.key, &grid, align));
            let built = match pooled {
                Some(map) => Ok(map),
                None => {
                    let same_res =
                        (input.grid.geometry().res_m_per_cell() - res).abs() <= 1e-12 * res;
                    match input.features.as_ref().filter(|_| same_res) {
                        Some(f) => PreparedMap::with_features(grid, (**f).clone(), align),
                        None => PreparedMap::new(grid, align),
                    }
                    .map(|map| {
                        let map = Arc::new(map);
                        if let Some(p) = &self.pool {
                            p.put(&input.key, align, &map);
                        }
                        map
                    })
                }
            };
            match built {
                Ok(map) => prepared.push(Some(Prepared {
                    revision: input.revision,
                    res_m_per_cell: res,
                    map,
                })),
                Err(e) => {
                    tracing::warn!(robot = %input.key.robot, epoch = input.key.epoch, error = %e, "map left out of the merge: it could not be prepared");
                    prepared.push(None);
                }
            }
        }
        // Only prepared maps take part; `slots[k]` is the input index of estimate index k.
        let slots: Vec<usize> = (0..prepared.len())
            .filter(|&k| prepared.get(k).is_some_and(Option::is_some))
            .collect();
        let (mut pairs, mut reverified_pairs, mut searched_pairs) = (0, 0, 0);
        let (mut failed_pairs, mut aligned_pairs) = (Vec::new(), Vec::new());
        let (mut verified, mut settled_pairs) = (Vec::new(), 0);
        let mut usable_pairs = Vec::new();
        let placed = if slots.first() != Some(&0) {
            Err("this agent's own map could not be prepared".to_owned())
        } else {
            let maps: Vec<&PreparedMap> = slots
                .iter()
                .filter_map(|&k| prepared.get(k).and_then(Option::as_ref).map(|p| &*p.map))
                .collect();
            let previous: Vec<Option<Se2>> = slots
                .iter()
                .map(|&k| self.previous.get(k).copied().flatten())
                .collect();
            let previous_bends: Vec<Option<&Bend>> = slots
                .iter()
                .map(|&k| self.previous_bends.get(k).and_then(|w| w.as_deref()))
                .collect();
            let index_of = |input: usize| slots.iter().position(|&k| k == input);
            let remap = |hints: &[PairHint]| -> Vec<PairHint> {
                hints
                    .iter()
                    .filter_map(|h| {
                        Some(PairHint {
                            i: index_of(h.i)?,
                            j: index_of(h.j)?,
                            i_from_j: h.i_from_j,
                        })
                    })
                    .collect()
            };
            let hints = remap(&self.hints);
            let still: Vec<usize> = self.still.iter().filter_map(|&k| index_of(k)).collect();
            let proven: Vec<ProvenLink> = self
                .proven
                .iter()
                .filter_map(|l| {
                    Some(ProvenLink {
                        hint: PairHint {
                            i: index_of(l.hint.i)?,
                            j: index_of(l.hint.j)?,
                            i_from_j: l.hint.i_from_j,
                        },
                        min_agree: l.min_agree,
                    })
                })
                .collect();
            let (rivals, rivals_known): (Vec<PairRivals>, Vec<(usize, usize)>) = self
                .rivals
                .iter()
                .filter_map(|k| {
                    let r = &k.rivals;
                    let rivals = PairRivals {
                        i: index_of(r.i)?,
                        j: index_of(r.j)?,
                        i_from_j: r.i_from_j.clone(),
                    };
                    Some((rivals, k.searched_known))
                })
                .unzip();
            // Known cells of maps (i, j) at the search whose rivals were given for the pair.
            let given = |i: usize, j: usize| {
                rivals.iter().zip(&rivals_known).find_map(|(r, &(ki, kj))| {
                    if (r.i, r.j) == (i, j) {
                        Some((ki, kj))
                    } else if (r.j, r.i) == (i, j) {
                        Some((kj, ki))
                    } else {
                        None
                    }
                })
            };
            let skip: Vec<(usize, usize)> = self
                .skip
                .iter()
                .filter_map(|&(i, j)| {
                    let (a, b) = (index_of(i)?, index_of(j)?);
                    Some((a.min(b), a.max(b)))
                })
                .collect();
            // Settled pairs keep their orientation: both maps must keep their order.
            let settled: Vec<PairReport> = self
                .settled
                .iter()
                .filter_map(|r| {
                    let (i, j) = (index_of(r.i)?, index_of(r.j)?);
                    (i < j).then(|| PairReport { i, j, ..r.clone() })
                })
                .collect();
            let priors = Priors {
                previous: &previous,
                previous_bends: &previous_bends,
                pair_hints: &hints,
                skip_search: &skip,
                settled: &settled,
                rivals: &rivals,
                proven: Some(&proven),
                still: &still,
                ..Priors::default()
            };
            let key_of = |k: usize| {
                slots
                    .get(k)
                    .and_then(|&input| keys.get(input))
                    .map(|(key, _)| key.clone())
            };
            merge::estimate(&maps, &priors, &self.options)
                .map(|estimate| {
                    pairs = estimate.pairs.len();
                    for p in &estimate.pairs {
                        if let (Some(a), Some(b)) = (key_of(p.i), key_of(p.j)) {
                            if p.usable() {
                                usable_pairs.push((a.clone(), b.clone()));
                            }
                            if p.alignment.accepted() {
                                if settled.iter().any(|s| (s.i, s.j) == (p.i, p.j)) {
                                    settled_pairs += 1;
                                } else {
                                    let rivals_from = if p.alignment.searched {
                                        RivalsFrom::Searched
                                    } else {
                                        given(p.i, p.j)
                                            .map_or(RivalsFrom::Unknown, RivalsFrom::Given)
                                    };
                                    verified.push(VerifiedPair {
                                        a: a.clone(),
                                        b: b.clone(),
                                        alignment: p.alignment.clone(),
                                        on_probation: p.on_probation,
                                        rivals_from,
                                    });
                                }
                                aligned_pairs.push((a, b));
                            } else if p.alignment.verdict != Err(Rejection::Unjudged) {
                                // Unjudged is no failure: nothing was searched.
                                failed_pairs.push((a, b));
                            }
                        }
                    }
                    let unsettled = || {
                        estimate
                            .pairs
                            .iter()
                            .filter(|p| !settled.iter().any(|s| (s.i, s.j) == (p.i, p.j)))
                    };
                    reverified_pairs = unsettled()
                        .filter(|p| !p.alignment.searched && p.alignment.a_map_from_b_map.is_some())
                        .count();
                    searched_pairs = unsettled().filter(|p| p.alignment.searched).count();
                    placements(&estimate, &slots, &keys)
                })
                .map_err(|e: MergeError| e.to_string())
        };
        EstimateOutcome {
            prepared: keys
                .iter()
                .zip(prepared)
                .filter_map(|((key, _), p)| Some((key.clone(), p?)))
                .collect(),
            inputs: keys,
            placed,
            pairs,
            reverified_pairs,
            searched_pairs,
            failed_pairs,
            aligned_pairs,
            verified,
            usable_pairs,
            settled_pairs,
            elapsed: clock.elapsed(),
        }
    }
}

fn placements(
    estimate: &Estimate,
    slots: &[usize],
    keys: &[(MapKey, u64)],
) -> BTreeMap<MapKey, Placed> {
    estimate
        .placements
        .iter()
        .zip(slots)
        .enumerate()
        .filter_map(|(k, (p, &input))| {
            let (key, revision) = keys.get(input)?.clone();
            // The best verified pair this map took part in, for the links we publish.
            let best = estimate
                .pairs
                .iter()
                .filter(|r| (r.i == k || r.j == k) && r.usable())
                .max_by(|a, b| a.alignment.confidence.total_cmp(&b.alignment.confidence));
            let last_bend = estimate.bends.get(k).and_then(Option::as_ref);
            let bent = last_bend.filter(|b| b.left_rigid.is_none());
            Some((
                key,
                Placed {
                    my_from_map: p.map0_from_map?,
                    warp: bent.map(|b| Arc::new(b.warp.clone())),
                    bend: bent.map_or((0.0, 0.0), |b| (b.shift_m, b.turn_rad)),
                    last_bend: last_bend.map(|b| Arc::new(b.clone())),
                    bend_waits: last_bend.is_some_and(Bend::waits),
                    confidence: p.confidence,
                    sigma: p.sigma,
                    acceptance: best.map_or(0.0, |r| r.alignment.agreement.acceptance()),
                    agreeing_cells: best.map_or(0, |r| r.alignment.agreement.agree),
                    revision,
                },
            ))
        })
        .collect()
}

/// Durations are reported in milliseconds.
pub fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use engine::grid::{FREE, GridGeometry, OCCUPIED, UNKNOWN};
    use protocol::keys::RobotId;

    /// A room with a wall of its own at `notch` rows from the bottom.
    fn room(notch: u32) -> OccupancyGrid {
        let (w, h) = (80u32, 60u32);
        let geometry = GridGeometry::new(w, h, 0.05, Se2::identity()).unwrap();
        let cells = (0..h)
            .flat_map(|r| (0..w).map(move |c| (c, r)))
            .map(|(c, r)| {
                if c < 5 || r < 5 || c >= w - 5 || r >= h - 5 {
                    UNKNOWN
                } else if c == 5 || r == 5 || c == w - 6 || r == h - 6 || (r == notch && c < 40) {
                    OCCUPIED
                } else {
                    FREE
                }
            })
            .collect();
        OccupancyGrid::new(geometry, cells).unwrap()
    }

    fn job(grid: OccupancyGrid, revision: u64, pool: &PreparationPool) -> EstimateJob {
        let input = MergeInput {
            key: MapKey {
                robot: RobotId::new("r0").unwrap(),
                epoch: 1,
            },
            grid: Arc::new(grid),
            revision,
            features: None,
            known_cells: 0,
        };
        EstimateJob::new(
            vec![input],
            &BTreeMap::new(),
            |_| None,
            Vec::new(),
            PairKnowledge::default(),
            MergeOptions::default(),
        )
        .sharing(Some(pool.clone()))
    }

    fn prepared(outcome: &EstimateOutcome) -> Arc<PreparedMap> {
        Arc::clone(&outcome.prepared[0].1.map)
    }

    #[test]
    fn a_pool_shares_a_preparation_only_for_the_same_cells() {
        let pool = PreparationPool::default();
        // Two nodes with their own copies of one revision: the second reuses the first's.
        let first = prepared(&job(room(30), 7, &pool).run());
        let second = prepared(&job(room(30), 7, &pool).run());
        assert!(Arc::ptr_eq(&first, &second));
        // Other cells (a new revision) are prepared afresh, and that one is shared next.
        let third = prepared(&job(room(31), 8, &pool).run());
        assert!(!Arc::ptr_eq(&first, &third));
        assert_eq!(third.grid(), &room(31));
        // Without a pool, every job prepares its own.
        let alone = EstimateJob {
            pool: None,
            ..job(room(31), 8, &pool)
        };
        assert!(!Arc::ptr_eq(&third, &prepared(&alone.run())));
    }
}
