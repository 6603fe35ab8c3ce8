//! When estimates run and on what: each map's rung (the revision estimates take), which pairs
//! are not worth searching yet, and the job an estimate runs (with what the node knows of its
//! pairs, from [`super::placements`]).

use super::merger::{EstimateJob, MergeInput, PairKnowledge, PreparationPool};
use super::peers::MapKey;
use super::placements::{Refresh, SETTLED_FOR};
use super::{Node, Now, same_link};
use engine::features::FeatureSet;
use engine::features::WALL_THRESHOLD;
use engine::grid::OccupancyGrid;
use engine::merge::PairHint;
use std::sync::Arc;
use std::time::Duration;

/// The revision of a map that estimates align: the first revision seen whose known cells
/// reached its rung of a ladder of [`RUNG_GROWTH`] steps, kept while later revisions stay on
/// that rung. An estimate finds where a map's frame lies, which a map grown by a few percent
/// does not move, while preparing each new revision (fields, features, a coarse copy) was the
/// largest part of estimating. The rung depends only on the map's revisions, so every agent
/// that heard them takes the same revision and the preparation is shared; composition still
/// takes every new revision.
#[derive(Debug, Clone)]
pub(super) struct Rung {
    pub(super) step: i64,
    pub(super) revision: u64,
    pub(super) grid: Arc<OccupancyGrid>,
    pub(super) features: Option<Arc<FeatureSet>>,
    pub(super) known_cells: usize,
}

/// Known cells grow by this factor from one rung to the next.
pub(super) const RUNG_GROWTH: f64 = 1.05;

/// A map whose newest revision has stood this long with no newer one is taken at that
/// revision, whatever its rung: a robot that stopped mapping, or paused, would otherwise leave
/// up to a rung's growth out of every estimate, and those last cells may be all the overlap it
/// has with a peer. On the belgioioso log with 5 robots, r3 and r4 met in their last metres:
/// at r4's rung their walls agreed at 0.78 (refused), on the final maps at 0.857, the verdict
/// `swarm-agent merge` gives on those maps. The newest revision is the same for every agent
/// that heard it, so preparations are still shared.
pub(super) const STILL_FOR: Duration = Duration::from_secs(3);
/// ...if it knows at least this factor of the rung's cells.
const STILL_GROWTH: f64 = 1.01;

/// The rung of a map that knows `known` cells.
pub(super) fn rung_step(known: usize) -> i64 {
    if known == 0 {
        -1
    } else {
        ((known as f64).ln() / RUNG_GROWTH.ln()).floor() as i64
    }
}

/// A new revision whose frame moved by a fraction of a cell or turned, or in which more than
/// this share of the walls of the one before are no wall any more, is not the old map grown
/// but the map moved: its SLAM relocalised, or closed a loop. A growing map adds walls and
/// settles a few; a map moved by two cells or more leaves most of its walls' cells.
pub(super) const JUMP_SHARE: f64 = 0.5;

/// Whether `new` is `old` moved rather than grown; see [`JUMP_SHARE`].
pub(super) fn jumped(old: &OccupancyGrid, new: &OccupancyGrid) -> bool {
    let (go, gn) = (old.geometry(), new.geometry());
    if (go.res_m_per_cell() - gn.res_m_per_cell()).abs() > 1e-9 {
        return true;
    }
    // Where old's cell (0, 0) lies in new's cells: whole cells, or the frame moved.
    let d = gn.map_from_grid().inverse() * go.map_from_grid();
    let offset = d.translation.vector / go.res_m_per_cell();
    let whole = |v: f64| (v - v.round()).abs() < 1e-3;
    if d.rotation.angle().abs() > 1e-6 || !whole(offset.x) || !whole(offset.y) {
        return true;
    }
    let (dx, dy) = (offset.x.round() as i64, offset.y.round() as i64);
    let wall = |v: i8| v >= WALL_THRESHOLD;
    let (wo, wn, hn) = (
        go.width() as usize,
        i64::from(gn.width()),
        i64::from(gn.height()),
    );
    let (mut walls, mut gone) = (0u64, 0u64);
    // Every second cell of every second row: walls are two or three cells thick, and this
    // runs on every revision a peer sends. A row at a time, as slices: the cell of `new` a
    // wall of `old` lands on is the same row of `new` for the whole row.
    for (row, cells) in old.cells().chunks_exact(wo.max(1)).enumerate().step_by(2) {
        let r = row as i64 + dy;
        let landed = if (0..hn).contains(&r) {
            let start = r as usize * wn as usize;
            new.cells().get(start..start + wn as usize)
        } else {
            None
        };
        for (col, &v) in cells.iter().enumerate().step_by(2) {
            if !wall(v) {
                continue;
            }
            walls += 1;
            let c = col as i64 + dx;
            let now = landed
                .filter(|_| (0..wn).contains(&c))
                .and_then(|l| l.get(c as usize).copied());
            if !now.is_some_and(wall) {
                gone += 1;
            }
        }
    }
    walls > 0 && gone as f64 > JUMP_SHARE * walls as f64
}

/// An input that grew by this factor of known cells since the last estimate is worth a new
/// one...
pub(super) const ESTIMATE_GROWTH: f64 = 1.2;
/// ...and every map that changed at all gets one at least this often.
pub(super) const ESTIMATE_REFRESH: Duration = SETTLED_FOR;

/// A failed pair is searched again once either map knows this many times more cells...
const SEARCH_AGAIN_GROWTH: f64 = 1.5;
/// ...or this long after the failure, whichever comes first. Searches are the expensive part
/// of an estimate; maps that did not overlap a moment ago rarely do until one has grown.
const SEARCH_AGAIN_AFTER: Duration = Duration::from_secs(60);

/// Whether a pair that failed with `(known_a, known_b)` cells at `failed_at` is worth
/// searching again now that the maps know `(now_a, now_b)`.
pub(super) fn search_again(
    failed: (usize, usize, Duration),
    now_a: usize,
    now_b: usize,
    now: Duration,
) -> bool {
    let grown = |now: usize, then: usize| now as f64 >= then as f64 * SEARCH_AGAIN_GROWTH;
    grown(now_a, failed.0)
        || grown(now_b, failed.1)
        || now.saturating_sub(failed.2) >= SEARCH_AGAIN_AFTER
}

impl Node {
    /// The maps an estimate can take, at their rungs: own map first, then every peer map
    /// with a grid.
    pub(super) fn mergeable(&self) -> impl Iterator<Item = (&MapKey, &Rung)> {
        let own = self
            .local
            .grid
            .as_ref()
            .and_then(|_| self.merge.rungs.get_key_value(&self.me));
        let peers = self.peers.maps().filter_map(|(k, m)| {
            m.grid()?;
            self.merge.rungs.get_key_value(k)
        });
        own.into_iter().chain(peers)
    }

    /// Puts the map `key` on its rung after a new revision or new features: a new rung when
    /// its known cells climbed to one (or it had none), else the rung's revision stays, and
    /// takes the owner's features for it if they came after the grid.
    pub(super) fn climb(&mut self, key: &MapKey) {
        let (grid, revision, features) = if *key == self.me {
            let Some(grid) = self.local.grid.clone() else {
                return;
            };
            (grid, self.local.revision, None)
        } else {
            let Some(map) = self.peers.map(key) else {
                return;
            };
            let (Some(grid), Some(revision)) = (map.grid().cloned(), map.revision()) else {
                return;
            };
            (grid, revision, map.features().cloned())
        };
        let known_cells = self.known_cells(key, revision, &grid);
        let step = rung_step(known_cells);
        let jump = self
            .merge
            .rungs
            .get(key)
            .is_some_and(|r| r.revision < revision && jumped(&r.grid, &grid));
        if jump {
            self.on_jump(key);
        }
        match self.merge.rungs.get_mut(key) {
            Some(rung) if rung.step == step && rung.revision <= revision && !jump => {
                if rung.revision == revision && rung.features.is_none() {
                    rung.features = features;
                }
            }
            _ => {
                self.merge.rungs.insert(
                    key.clone(),
                    Rung {
                        step,
                        revision,
                        grid,
                        features,
                        known_cells,
                    },
                );
            }
        }
    }

    /// Inputs whose newest revision has stood still for [`STILL_FOR`]: taken at it, or at a
    /// rung that [`Node::settle_rungs`] kept because the newest adds next to nothing.
    pub(super) fn still_inputs(&self, inputs: &[MergeInput], now: Duration) -> Vec<usize> {
        inputs
            .iter()
            .enumerate()
            .filter(|(_, input)| {
                self.merge
                    .newest
                    .get(&input.key)
                    .is_some_and(|&(revision, since)| {
                        revision >= input.revision && now.saturating_sub(since) >= STILL_FOR
                    })
            })
            .map(|(k, _)| k)
            .collect()
    }

    /// Takes every map whose newest revision stood still for [`STILL_FOR`] at that revision
    /// (see there); an estimate is then due.
    pub(super) fn settle_rungs(&mut self, now: Duration) {
        let mut newest = Vec::new();
        if let Some(grid) = &self.local.grid {
            newest.push((self.me.clone(), self.local.revision, Arc::clone(grid), None));
        }
        for (key, map) in self.peers.maps() {
            if let (Some(grid), Some(revision)) = (map.grid(), map.revision()) {
                newest.push((
                    key.clone(),
                    revision,
                    Arc::clone(grid),
                    map.features().cloned(),
                ));
            }
        }
        for (key, revision, grid, features) in newest {
            let seen = self.merge.newest.get(&key).copied();
            let Some((seen_revision, since)) = seen.filter(|(r, _)| *r == revision) else {
                self.merge.newest.insert(key, (revision, now));
                continue;
            };
            let Some(rung_known) = self
                .merge
                .rungs
                .get(&key)
                .filter(|r| r.revision < seen_revision)
                .map(|r| r.known_cells)
            else {
                continue;
            };
            if now.saturating_sub(since) < STILL_FOR {
                continue;
            }
            // Cells that only flicker are no reason to prepare the map again.
            let known_cells = self.known_cells(&key, revision, &grid);
            if (known_cells as f64) < rung_known as f64 * STILL_GROWTH {
                continue;
            }
            tracing::debug!(robot = %key.robot, revision, known_cells, "map stood still; estimates take its newest revision");
            let rung = Rung {
                step: rung_step(known_cells),
                revision,
                grid,
                features,
                known_cells,
            };
            self.merge.rungs.insert(key, rung);
            self.merge.stood_still = true;
        }
        let live: Vec<MapKey> = self.mergeable().map(|(k, _)| k.clone()).collect();
        self.merge.newest.retain(|k, _| live.contains(k));
    }

    /// A map moved in its own frame (see [`jumped`]): what this node placed through it holds no
    /// more. Its placements and pair records go (all of them when it is the own map, since
    /// every placement is into its frame), the merged map leaves it out until an estimate
    /// places it again, and that estimate starts at once.
    fn on_jump(&mut self, key: &MapKey) {
        tracing::info!(robot = %key.robot, epoch = key.epoch, "a map moved in its own frame (relocalised?); placing it again");
        let gone: Vec<MapKey> = if *key == self.me {
            self.merge.placed.keys().cloned().collect()
        } else {
            vec![key.clone()]
        };
        for k in &gone {
            self.merge.placements.forget(k);
            if *k != self.me {
                self.merge.placed.remove(k);
            }
        }
        self.merge
            .failed
            .retain(|(a, b), _| !gone.contains(a) && !gone.contains(b) && a != key && b != key);
        self.merge.jumped = true;
        self.merge.compose_dirty = true;
    }

    /// The maps an estimate would run on, own map first, at their rungs.
    pub(super) fn inputs(&mut self) -> Vec<MergeInput> {
        // Maps no longer heard of leave their rungs behind.
        let live: Vec<MapKey> = self.mergeable().map(|(k, _)| k.clone()).collect();
        self.merge.rungs.retain(|k, _| live.contains(k));
        self.mergeable()
            .map(|(key, rung)| MergeInput {
                key: key.clone(),
                grid: Arc::clone(&rung.grid),
                revision: rung.revision,
                features: rung.features.clone(),
                known_cells: rung.known_cells,
            })
            .collect()
    }

    /// An estimate job, if one is due and none is running: a map not seen before arrived
    /// (placed as soon as possible), or some map changed or a peer published new links and
    /// the estimate interval has passed since the last start.
    pub fn start_estimate(&mut self, now: Now) -> Option<EstimateJob> {
        self.settle_rungs(now.mono);
        if self.merge.in_flight {
            return None;
        }
        let new_map = self
            .mergeable()
            .any(|(k, ..)| !self.merge.estimated.iter().any(|(e, _)| e == k));
        let interval = self.config.timing.estimate_interval;
        let waited = self
            .merge
            .started_at
            .is_none_or(|t| now.mono.saturating_sub(t) >= interval);
        if !(new_map || waited) {
            return None;
        }
        // Only now, as this counts the known cells of every new revision.
        let inputs = self.inputs();
        if inputs.first().map(|i| &i.key) != Some(&self.me) {
            return None;
        }
        let revisions: Vec<(MapKey, u64)> =
            inputs.iter().map(|i| (i.key.clone(), i.revision)).collect();
        // New links matter only where they could change something: a pair joining a placed
        // map to an unplaced one, or two placed maps this agent puts elsewhere.
        let withdrawn = self.merge.withdrawn || self.merge.jumped;
        let new_hints = withdrawn
            || self.merge.hints_version != self.merge.hints_seen
                && self.hints(&inputs, now).iter().any(|h| {
                    let placed =
                        |k: usize| inputs.get(k).and_then(|i| self.merge.placed.get(&i.key));
                    match (placed(h.i), placed(h.j)) {
                        (Some(a), Some(b)) => {
                            !same_link(&(a.my_from_map.inverse() * b.my_from_map), &h.i_from_j)
                        }
                        (Some(_), None) | (None, Some(_)) => true,
                        (None, None) => false,
                    }
                });
        // A link on probation on maps that stopped growing is proven by a later estimate.
        let probation = self.merge.placements.probation_due(now.mono);
        let standing = self.still_inputs(&inputs, now.mono);
        let owed = self.bend_owed(&inputs, &standing);
        if revisions == self.merge.estimated && !new_hints && !probation && !owed {
            return None;
        }
        let still = self.merge.stood_still;
        // Maps that changed only a little keep their placements (the merged map still shows
        // their new cells): an estimate is worth it for a new map, new links, a map that grew
        // by a fifth, or now and then.
        let refresh = self
            .merge
            .started_at
            .is_none_or(|t| now.mono.saturating_sub(t) >= ESTIMATE_REFRESH);
        let grew = self.grew_since_estimate(&inputs);
        if !(new_map || new_hints || refresh || grew || probation || still || owed) {
            return None;
        }
        tracing::debug!(
            new_map,
            new_hints,
            refresh,
            grew,
            probation,
            still,
            owed,
            "estimate due"
        );
        self.merge.stood_still = false;
        self.merge.in_flight = true;
        self.merge.started_at = Some(now.mono);
        self.merge.hints_seen = self.merge.hints_version;
        self.merge.withdrawn = false;
        self.merge.jumped = false;
        let heard = self.heard_links(&inputs, now);
        // A pair on probation whose maps are placed by nothing else has no prior here, and is
        // searched again: re-verified from its first placement instead, it stayed where that
        // placement's refinement first put it (on the fhw log, 2 degrees off, while a search
        // on the grown maps found the placement the walls agree with).
        let hints: Vec<PairHint> = heard.iter().map(|l| l.hint).collect();
        let knowledge = PairKnowledge {
            skip: self.skipped_pairs(&inputs, now),
            settled: self.merge.placements.settled(&inputs, &heard, now.mono),
            rivals: self
                .merge
                .placements
                .rivals(&inputs, &heard, |i, j| self.rivals_refresh(&inputs, i, j)),
            proven: self.merge.placements.proven(&inputs, now.mono),
            still: standing,
        };
        let placed = &self.merge.placed;
        Some(
            EstimateJob::new(
                inputs,
                &self.merge.cache,
                |k| placed.get(k).map(|p| (p.my_from_map, p.last_bend.clone())),
                hints,
                knowledge,
                self.config.merge,
            )
            .sharing(self.merge.pool.clone()),
        )
    }

    /// Whether a map whose bend waits for its next fit
    /// ([`super::merger::Placed::bend_waits`]) is among the inputs that stand still,
    /// `standing` ([`Node::still_inputs`]): the engine fits such a map at once
    /// ([`engine::merge::Priors::still`]), and no change of its grid will come to start the
    /// estimate that does.
    fn bend_owed(&self, inputs: &[MergeInput], standing: &[usize]) -> bool {
        standing.iter().any(|&k| {
            inputs
                .get(k)
                .and_then(|i| self.merge.placed.get(&i.key))
                .is_some_and(|p| p.bend_waits)
        })
    }

    /// Shares map preparations with the other nodes of this process that get the same pool
    /// (a simulated swarm): see [`PreparationPool`]. Results are the same either way.
    pub fn share_preparations(&mut self, pool: PreparationPool) {
        self.merge.pool = Some(pool);
    }

    /// Known cells of a map's revision (counted once per revision).
    pub(super) fn known_cells(
        &mut self,
        key: &MapKey,
        revision: u64,
        grid: &OccupancyGrid,
    ) -> usize {
        let cached = self
            .merge
            .known
            .get(key)
            .filter(|(r, _)| *r == revision)
            .map(|(_, n)| *n);
        let n = cached.unwrap_or_else(|| grid.known_cells());
        self.merge.known.insert(key.clone(), (revision, n));
        n
    }

    /// Whether some input knows [`ESTIMATE_GROWTH`] times the cells it knew at the last
    /// estimate's start.
    pub(super) fn grew_since_estimate(&self, inputs: &[MergeInput]) -> bool {
        inputs.iter().any(|input| {
            let then = self
                .merge
                .started_known
                .get(&input.key)
                .copied()
                .unwrap_or(0);
            input.known_cells as f64 >= then as f64 * ESTIMATE_GROWTH
        })
    }

    /// Whether inputs `i` and `j` are two live peers' maps, one of them merging: they align
    /// their maps themselves and publish the link with its rivals, which comes back here as a
    /// hint to judge against them. Searching their pair too would make the swarm's work grow
    /// with the cube of its size. Pairs of peers that publish no links (yet) are searched here.
    pub(super) fn left_to_owners(&self, inputs: &[MergeInput], i: usize, j: usize) -> bool {
        let alive = |k: &MapKey| {
            self.peers
                .peer(&k.robot)
                .is_some_and(|p| p.alive && p.epoch == Some(k.epoch))
        };
        // A peer that publishes links runs its own merge: it searches its pairs itself.
        let merging =
            |k: &MapKey| alive(k) && self.peers.peer(&k.robot).is_some_and(|p| p.links.is_some());
        let (Some(a), Some(b)) = (inputs.get(i), inputs.get(j)) else {
            return false;
        };
        i > 0 && j > 0 && alive(&a.key) && alive(&b.key) && (merging(&a.key) || merging(&b.key))
    }

    /// Who searches the pair of inputs `i` and `j` again when its rivals grow old.
    fn rivals_refresh(&self, inputs: &[MergeInput], i: usize, j: usize) -> Refresh {
        if self.left_to_owners(inputs, i, j) {
            return Refresh::Owners;
        }
        let other = inputs.get(if i == 0 { j } else { i }).map(|o| &o.key.robot);
        let mine = i == 0 || j == 0;
        match other {
            Some(robot) if mine && *robot < self.me.robot => Refresh::OtherOwnerFirst,
            _ => Refresh::Here,
        }
    }

    /// Pairs of input indices not worth searching again yet; records the inputs' known cells.
    pub(super) fn skipped_pairs(&mut self, inputs: &[MergeInput], now: Now) -> Vec<(usize, usize)> {
        let known: Vec<usize> = inputs.iter().map(|i| i.known_cells).collect();
        self.merge
            .known
            .retain(|k, _| inputs.iter().any(|i| i.key == *k));
        self.merge.started_known = inputs
            .iter()
            .map(|i| i.key.clone())
            .zip(known.iter().copied())
            .collect();
        let mut skip = Vec::new();
        for i in 0..inputs.len() {
            for j in i + 1..inputs.len() {
                if self.left_to_owners(inputs, i, j) {
                    skip.push((i, j));
                    continue;
                }
                let pair = (inputs[i].key.clone(), inputs[j].key.clone());
                let failed = self.merge.failed.get(&pair).copied();
                if failed.is_some_and(|f| !search_again(f, known[i], known[j], now.mono)) {
                    skip.push((i, j));
                }
            }
        }
        skip
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use engine::geometry::se2;
    use engine::grid::{FREE, GridGeometry, OCCUPIED, UNKNOWN};

    /// A room: free inside, walls around, in a 60 x 40 grid at `origin`, known up to `cols`.
    fn room(origin: engine::geometry::Se2, cols: u32) -> OccupancyGrid {
        let geometry = GridGeometry::new(60, 40, 0.05, origin).unwrap();
        let mut g = OccupancyGrid::filled(geometry, UNKNOWN);
        for row in 5..35 {
            for col in 5..cols.min(55) {
                let wall = row == 5 || row == 34 || col == 5 || col == 54;
                g.set(col, row, if wall { OCCUPIED } else { FREE });
            }
        }
        g
    }

    #[test]
    fn a_map_that_grows_has_not_jumped_one_that_moves_has() {
        let before = room(se2(0.0, 0.0, 0.0), 40);
        // Grown, and grown with its origin moved by whole cells (the grid widened).
        assert!(!jumped(&before, &room(se2(0.0, 0.0, 0.0), 55)));
        let widened = GridGeometry::new(70, 40, 0.05, se2(-0.5, 0.0, 0.0)).unwrap();
        let mut grown = OccupancyGrid::filled(widened, UNKNOWN);
        for row in 0..40 {
            for col in 0..60 {
                grown.set(col + 10, row, before.get(col, row).unwrap());
            }
        }
        assert!(!jumped(&before, &grown));
        // Turned, moved by half a cell, or its walls shifted within the same grid.
        assert!(jumped(&before, &room(se2(0.0, 0.0, 0.02), 40)));
        assert!(jumped(&before, &room(se2(0.025, 0.0, 0.0), 40)));
        let mut shifted = OccupancyGrid::filled(*before.geometry(), UNKNOWN);
        for row in 0..36 {
            for col in 0..60 {
                shifted.set(col, row + 4, before.get(col, row).unwrap());
            }
        }
        assert!(jumped(&before, &shifted));
    }
}
