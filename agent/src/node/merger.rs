//! The merge side of a node: which maps go into an estimate, the estimate itself as a job that
//! can run on any thread, and composition of the merged map from the current placements.

use super::peers::MapKey;
use engine::align::PreparedMap;
use engine::features::FeatureSet;
use engine::geometry::Se2;
use engine::grid::OccupancyGrid;
use engine::merge::{self, Estimate, MergeError, MergeOptions, PairHint, Priors};
use nalgebra::Vector3;
use std::collections::BTreeMap;
use std::sync::Arc;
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

/// Everything an estimate needs, detached from the node so it can run on a worker thread.
/// Input 0 is this agent's own map.
#[derive(Debug)]
pub struct EstimateJob {
    inputs: Vec<MergeInput>,
    cached: Vec<Option<Prepared>>,
    previous: Vec<Option<Se2>>,
    hints: Vec<PairHint>,
    skip: Vec<(usize, usize)>,
    options: MergeOptions,
}

/// Where one map was placed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placed {
    /// `my_map_from_map`.
    pub my_from_map: Se2,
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
    /// Pairs tried that did not align.
    pub failed_pairs: Vec<(MapKey, MapKey)>,
    /// Pairs that aligned.
    pub aligned_pairs: Vec<(MapKey, MapKey)>,
    /// Wall time it took.
    pub elapsed: Duration,
}

impl EstimateJob {
    /// A job over `inputs` (own map first), reusing `cache` where revisions match; the pairs
    /// of input indices in `skip` are not searched without a prior.
    pub fn new(
        inputs: Vec<MergeInput>,
        cache: &BTreeMap<MapKey, Prepared>,
        previous_of: impl Fn(&MapKey) -> Option<Se2>,
        hints: Vec<PairHint>,
        skip: Vec<(usize, usize)>,
        options: MergeOptions,
    ) -> Self {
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
        let previous = inputs
            .iter()
            .enumerate()
            .map(|(k, i)| if k == 0 { None } else { previous_of(&i.key) })
            .collect();
        Self {
            inputs,
            cached,
            previous,
            hints,
            skip,
            options,
        }
    }

    /// Prepares what is not cached, aligns and solves. Blocking; seconds at most.
    pub fn run(self) -> EstimateOutcome {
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
            let same_res = (input.grid.geometry().res_m_per_cell() - res).abs() <= 1e-12 * res;
            let built = match input.features.as_ref().filter(|_| same_res) {
                Some(f) => PreparedMap::with_features(grid, (**f).clone(), &self.options.align),
                None => PreparedMap::new(grid, &self.options.align),
            };
            match built {
                Ok(map) => prepared.push(Some(Prepared {
                    revision: input.revision,
                    res_m_per_cell: res,
                    map: Arc::new(map),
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
        let (mut pairs, mut reverified_pairs) = (0, 0);
        let (mut failed_pairs, mut aligned_pairs) = (Vec::new(), Vec::new());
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
            let index_of = |input: usize| slots.iter().position(|&k| k == input);
            let hints: Vec<PairHint> = self
                .hints
                .iter()
                .filter_map(|h| {
                    Some(PairHint {
                        i: index_of(h.i)?,
                        j: index_of(h.j)?,
                        i_from_j: h.i_from_j,
                    })
                })
                .collect();
            let skip: Vec<(usize, usize)> = self
                .skip
                .iter()
                .filter_map(|&(i, j)| {
                    let (a, b) = (index_of(i)?, index_of(j)?);
                    Some((a.min(b), a.max(b)))
                })
                .collect();
            let priors = Priors {
                previous: &previous,
                pair_hints: &hints,
                skip_search: &skip,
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
                            if p.alignment.accepted() {
                                aligned_pairs.push((a, b));
                            } else {
                                failed_pairs.push((a, b));
                            }
                        }
                    }
                    reverified_pairs = estimate
                        .pairs
                        .iter()
                        .filter(|p| {
                            let a = &p.alignment;
                            a.matches == 0 && a.candidates == 1 && a.a_map_from_b_map.is_some()
                        })
                        .count();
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
            failed_pairs,
            aligned_pairs,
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
                .filter(|r| (r.i == k || r.j == k) && r.alignment.accepted())
                .max_by(|a, b| a.alignment.confidence.total_cmp(&b.alignment.confidence));
            Some((
                key,
                Placed {
                    my_from_map: p.map0_from_map?,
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
