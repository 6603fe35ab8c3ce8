//! What a node believes of each pair of maps it verified, and what follows for the next
//! estimate: which pairs are proven (accepted again on grown maps) or on probation, which are
//! settled (taken as they stand), which rivals a re-verification checks instead of a search,
//! and which peers this node links to directly (what it publishes).
//!
//! One rule runs through it: a placement is believed only as far as this node's own verdict
//! on it goes. A peer's link, a chain of links or a settled pair saves work; none of them
//! weakens a check. A peer's link also brings the rivals of the peer's search of that pair,
//! which this node checks again on its own copies of the maps in place of searching the same
//! maps itself: the one thing taken on a peer's word, as its map is.

use super::merger::{self, EstimateOutcome, KnownRivals, MergeInput, RivalsFrom};
use super::peers::MapKey;
use super::persist::PairState;
use super::{LINKS_EXPIRE, Node, Now, same_links, same_pose};
use crate::convert;
use engine::align::PairAlignment;
use engine::geometry::Se2;
use engine::grid::OccupancyGrid;
use engine::merge::{PairHint, PairReport, PairRivals, ProvenLink, same_placement};
use protocol::{Link, LinkRivals, LinksBody, RobotId};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::Duration;

/// A pair this node verified and accepted.
#[derive(Debug, Clone)]
struct PairRecord {
    /// Known cells of both maps when it was last accepted...
    known: (usize, usize),
    /// ...when...
    at: Duration,
    /// ...and how.
    alignment: PairAlignment,
    /// Known cells when it was first accepted at this placement: a later acceptance on more
    /// cells proves it...
    first_known: (usize, usize),
    /// ...and so does one [`PROBATION_FOR`] after that, for maps that stopped growing.
    first_at: Duration,
    /// Agreeing walls when it was first accepted here: on grown maps, a proof must show
    /// [`PROOF_AGREE_GROWTH`] times as many.
    first_agree: usize,
    /// Accepted again on grown maps (else on probation).
    proven: bool,
    /// Known cells at the search that found `alignment.rivals` (`None`: none did).
    rivals_known: Option<(usize, usize)>,
    /// Taken from a saved state, not verified by this run: never settled, only re-verified.
    restored: bool,
}

/// A link a peer published, between two inputs, with the revisions it was verified on.
#[derive(Debug, Clone, PartialEq)]
pub struct HeardLink {
    /// The relation.
    pub hint: PairHint,
    /// Revisions of map `hint.i` and map `hint.j` the sender verified it on.
    pub revisions: (u64, u64),
    /// The rivals the sender's last search of the pair found (`hint.i_from_j`), with the
    /// known cells of map `hint.i` and map `hint.j` at that search, if the sender gave them.
    pub rivals: Option<(Vec<Se2>, (usize, usize))>,
}

impl HeardLink {
    /// The same link seen from map `hint.j`: relation, revisions and rivals inverted.
    fn inverse(&self) -> Self {
        let (ri, rj) = self.revisions;
        HeardLink {
            hint: PairHint {
                i: self.hint.j,
                j: self.hint.i,
                i_from_j: self.hint.i_from_j.inverse(),
            },
            revisions: (rj, ri),
            rivals: self
                .rivals
                .as_ref()
                .map(|(poses, (ki, kj))| (poses.iter().map(Se2::inverse).collect(), (*kj, *ki))),
        }
    }

    /// This link as one from input `i` to input `j`, if it is about that pair.
    fn between(&self, i: usize, j: usize) -> Option<Self> {
        match (self.hint.i, self.hint.j) {
            (a, b) if (a, b) == (i, j) => Some(self.clone()),
            (a, b) if (a, b) == (j, i) => Some(self.inverse()),
            _ => None,
        }
    }
}

/// A new link is proven by an acceptance at its placement this long after the first: it held
/// while the maps grew (or, for a robot that stopped mapping or a map file that no longer
/// changes, it gives the verdict `swarm-agent merge` gives, a little later)...
pub(super) const PROBATION_FOR: Duration = Duration::from_secs(10);
/// ...or sooner, once either map knows this factor of the cells it knew then...
const PROOF_GROWTH: f64 = 1.5;
/// ...and the acceptance shows this factor of the agreeing walls it first had: the walls of a
/// true overlap grow with the maps. On the belgioioso log a fit of two maps of a few scans,
/// 62 m off, passed again 2 s later on maps a little larger, with 1.33 times the walls.
const PROOF_AGREE_GROWTH: f64 = 1.25;

/// A verified pair stays settled until one of its maps has this factor of known cells...
const SETTLED_GROWTH: f64 = 1.1;
/// ...or, for two peers' maps that their owners still link where this node put them, until
/// one has this factor...
const OWNERS_SETTLED_GROWTH: f64 = 1.25;
/// ...and for this long at most.
pub(super) const SETTLED_FOR: Duration = Duration::from_secs(20);
/// Rivals a search found are checked again in place of a search until either map knows this
/// factor of the cells it knew then: a map grown that much may hold a look-alike the search
/// never saw. Searches are most of an estimate's cost, and each doubling is one more.
const RIVALS_GROWTH: f64 = 2.0;
/// The second owner of a pair (see [`Refresh::OtherOwnerFirst`]) waits this factor more.
const SECOND_OWNER_WAITS: f64 = 1.5;

/// Who searches a pair again once the rivals its last search found are too old: a swarm's
/// agents would otherwise all search each pair at once, as soon as its maps grew enough.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Refresh {
    /// This node, once either map knows [`RIVALS_GROWTH`] times the cells of that search.
    Here,
    /// The pair's other owner first (of this node's map and a peer's, the one with the
    /// smaller robot id searches): this node takes the rivals its link gives and searches
    /// itself only at [`RIVALS_GROWTH`] times [`SECOND_OWNER_WAITS`] (the other is slow,
    /// gone, or sends none).
    OtherOwnerFirst,
    /// Its owners (two peers' maps that they search themselves): their last search's rivals
    /// stand however old, as their links bring new ones.
    Owners,
}

/// The pairs this node verified; see the [module docs](self).
#[derive(Debug, Default)]
pub(super) struct Placements {
    records: BTreeMap<(MapKey, MapKey), PairRecord>,
    /// Peer maps whose pair with this node's own map was a link of the last estimate.
    direct: BTreeSet<MapKey>,
}

impl Placements {
    /// The record of `(a, b)` in that order (inverted if it was kept the other way round).
    fn get(&self, a: &MapKey, b: &MapKey) -> Option<PairRecord> {
        if let Some(r) = self.records.get(&(a.clone(), b.clone())) {
            return Some(r.clone());
        }
        let r = self.records.get(&(b.clone(), a.clone()))?;
        Some(PairRecord {
            known: (r.known.1, r.known.0),
            first_known: (r.first_known.1, r.first_known.0),
            rivals_known: r.rivals_known.map(|(x, y)| (y, x)),
            alignment: invert(&r.alignment),
            ..r.clone()
        })
    }

    /// Every pair of inputs `(i, j)`, `i < j`, with its record.
    fn pairs<'a>(
        &'a self,
        inputs: &'a [MergeInput],
    ) -> impl Iterator<Item = (usize, usize, PairRecord)> + 'a {
        inputs.iter().enumerate().flat_map(move |(i, a)| {
            inputs
                .iter()
                .enumerate()
                .skip(i + 1)
                .filter_map(move |(j, b)| Some((i, j, self.get(&a.key, &b.key)?)))
        })
    }

    /// Pairs whose placement a new acceptance proves (see [`engine::merge::Priors::proven`]):
    /// proven ones; ones first accepted [`PROBATION_FOR`] ago; and ones first accepted when
    /// one of the maps knew [`PROOF_GROWTH`] times fewer cells, with [`PROOF_AGREE_GROWTH`]
    /// times the agreeing walls.
    pub(super) fn proven(&self, inputs: &[MergeInput], now: Duration) -> Vec<ProvenLink> {
        self.pairs(inputs)
            .filter_map(|(i, j, r)| {
                let grew = |now: usize, then: usize| now as f64 >= then as f64 * PROOF_GROWTH;
                let grown = grew(inputs[i].known_cells, r.first_known.0)
                    || grew(inputs[j].known_cells, r.first_known.1);
                let waited = now.saturating_sub(r.first_at) >= PROBATION_FOR;
                let min_agree = if r.proven || waited {
                    0
                } else if grown {
                    (r.first_agree as f64 * PROOF_AGREE_GROWTH).ceil() as usize
                } else {
                    return None;
                };
                Some(ProvenLink {
                    hint: PairHint {
                        i,
                        j,
                        i_from_j: r.alignment.a_map_from_b_map?,
                    },
                    min_agree,
                })
            })
            .collect()
    }

    /// Rivals of pairs searched on nearly these maps, by this node or by a peer whose link
    /// gave them; of two, the later search's (the one on more cells). How near is the pair's
    /// [`Refresh`]: a pair without rivals this near is searched again.
    pub(super) fn rivals(
        &self,
        inputs: &[MergeInput],
        heard: &[HeardLink],
        refresh: impl Fn(usize, usize) -> Refresh,
    ) -> Vec<KnownRivals> {
        let fresh = |i: usize, j: usize, (ki, kj): (usize, usize)| {
            let growth = match refresh(i, j) {
                Refresh::Here => RIVALS_GROWTH,
                Refresh::OtherOwnerFirst => RIVALS_GROWTH * SECOND_OWNER_WAITS,
                Refresh::Owners => return true,
            };
            let small = |now: usize, then: usize| (now as f64) < then as f64 * growth;
            small(inputs[i].known_cells, ki) && small(inputs[j].known_cells, kj)
        };
        let mut best: BTreeMap<(usize, usize), KnownRivals> = BTreeMap::new();
        let mut offer = |k: KnownRivals| {
            let (i, j) = (k.rivals.i, k.rivals.j);
            if !fresh(i, j, k.searched_known) {
                return;
            }
            let cells = |k: &KnownRivals| k.searched_known.0 + k.searched_known.1;
            if best.get(&(i, j)).is_none_or(|b| cells(&k) > cells(b)) {
                best.insert((i, j), k);
            }
        };
        for (i, j, r) in self.pairs(inputs) {
            if let Some(known) = r.rivals_known {
                offer(KnownRivals {
                    rivals: PairRivals {
                        i,
                        j,
                        i_from_j: r.alignment.rivals.clone(),
                    },
                    searched_known: known,
                });
            }
        }
        for l in heard {
            // In input order, as the pairs are kept.
            let (i, j) = (l.hint.i.min(l.hint.j), l.hint.i.max(l.hint.j));
            let Some(HeardLink {
                hint,
                rivals: Some((rivals, known)),
                ..
            }) = l.between(i, j)
            else {
                continue;
            };
            // The sender's own placement is a rival of any other this node may hold.
            let all = std::iter::once(hint.i_from_j).chain(rivals);
            offer(KnownRivals {
                rivals: PairRivals {
                    i,
                    j,
                    i_from_j: all.collect(),
                },
                searched_known: known,
            });
        }
        best.into_values().collect()
    }

    /// The rivals this node holds for its pair of maps `(a, b)` (`a_map_from_b_map`), with the
    /// known cells of both maps at the search that found them: what its link for the pair
    /// carries.
    pub(super) fn rivals_of(&self, a: &MapKey, b: &MapKey) -> Option<(Vec<Se2>, (usize, usize))> {
        let r = self.get(a, b)?;
        Some((r.alignment.rivals, r.rivals_known?))
    }

    /// Proven pairs verified lately on nearly the same maps, to take as they stand: neither
    /// map grew by [`SETTLED_GROWTH`] since, or (for two peers' maps) a peer's link confirms
    /// the placement on revisions at least as new as the inputs', or their owners' links still
    /// put the maps there and neither grew by [`OWNERS_SETTLED_GROWTH`]; never while an owner
    /// links them elsewhere; and for at most [`SETTLED_FOR`].
    pub(super) fn settled(
        &self,
        inputs: &[MergeInput],
        heard: &[HeardLink],
        now: Duration,
    ) -> Vec<PairReport> {
        let grew_by = |factor: f64, i: usize, j: usize, r: &PairRecord| {
            let small = |now: usize, then: usize| (now as f64) < then as f64 * factor;
            !(small(inputs[i].known_cells, r.known.0) && small(inputs[j].known_cells, r.known.1))
        };
        self.pairs(inputs)
            .filter(|(i, j, r)| {
                let (a, b) = (&inputs[*i], &inputs[*j]);
                // Two peers' maps: their owners re-verify the pair as the maps grow; what
                // their links say of it, as (same place as here, on revisions as new as these).
                let owners: Vec<(bool, bool)> = match r.alignment.a_map_from_b_map {
                    Some(t) if *i > 0 => heard
                        .iter()
                        .filter_map(|l| {
                            let l = l.between(*i, *j)?;
                            let (ri, rj) = l.revisions;
                            Some((
                                super::same_link(&t, &l.hint.i_from_j),
                                ri >= a.revision && rj >= b.revision,
                            ))
                        })
                        .collect(),
                    _ => Vec::new(),
                };
                // An owner that puts the maps elsewhere than this node did is news.
                let moved = owners.iter().any(|(same, _)| !same);
                // While they find it where this node did on maps at least as new as these, so
                // would this node...
                let confirmed = owners.iter().any(|&(same, newer)| same && newer);
                // ...and while they still link it there, on maps a little older, this node
                // leaves the re-verification to them until the maps grew by a quarter.
                let held = !owners.is_empty() && !grew_by(OWNERS_SETTLED_GROWTH, *i, *j, r);
                let settled = !grew_by(SETTLED_GROWTH, *i, *j, r) || confirmed || held;
                r.proven
                    && !r.restored
                    && !moved
                    && settled
                    && now.saturating_sub(r.at) < SETTLED_FOR
            })
            .map(|(i, j, r)| PairReport {
                i,
                j,
                alignment: r.alignment,
                on_probation: false,
                dropped: false,
            })
            .collect()
    }

    /// Whether a link on probation has waited [`PROBATION_FOR`] since it was last checked:
    /// an estimate is then due even if no map changed, to prove it.
    pub(super) fn probation_due(&self, now: Duration) -> bool {
        self.records
            .values()
            .any(|r| !r.proven && now.saturating_sub(r.at) >= PROBATION_FOR)
    }

    /// Peer maps whose pair with this node's map was a link of the last estimate: the links
    /// this node publishes.
    pub(super) fn direct(&self) -> &BTreeSet<MapKey> {
        &self.direct
    }

    /// Takes an estimate's outcome; `known` gives each input's known cells at its start.
    pub(super) fn update(
        &mut self,
        me: &MapKey,
        outcome: &EstimateOutcome,
        known: impl Fn(&MapKey) -> usize,
        started: Duration,
    ) {
        for (a, b) in &outcome.failed_pairs {
            self.records.remove(&(a.clone(), b.clone()));
            self.records.remove(&(b.clone(), a.clone()));
        }
        for v in &outcome.verified {
            let now_known = (known(&v.a), known(&v.b));
            let old = self.get(&v.a, &v.b);
            let same = |r: &PairRecord| {
                r.alignment
                    .a_map_from_b_map
                    .zip(v.alignment.a_map_from_b_map)
                    .is_some_and(|(x, y)| same_placement(&x, &y))
            };
            let (first_known, first_at, first_agree) = old
                .as_ref()
                .filter(|r| same(r))
                .map_or((now_known, started, v.alignment.agreement.agree), |r| {
                    (r.first_known, r.first_at, r.first_agree)
                });
            let rivals_known = match v.rivals_from {
                RivalsFrom::Searched => Some(now_known),
                RivalsFrom::Given(known) => Some(known),
                RivalsFrom::Unknown => old
                    .as_ref()
                    .filter(|r| same(r))
                    .and_then(|r| r.rivals_known),
            };
            self.records.remove(&(v.b.clone(), v.a.clone()));
            self.records.insert(
                (v.a.clone(), v.b.clone()),
                PairRecord {
                    known: now_known,
                    at: started,
                    alignment: v.alignment.clone(),
                    first_known,
                    first_at,
                    first_agree,
                    proven: !v.on_probation,
                    rivals_known,
                    restored: false,
                },
            );
        }
        let present: Vec<&MapKey> = outcome.inputs.iter().map(|(k, _)| k).collect();
        self.records
            .retain(|(a, b), _| present.contains(&a) && present.contains(&b));
        self.direct = outcome
            .usable_pairs
            .iter()
            .filter_map(|(a, b)| match (a == me, b == me) {
                (true, false) => Some(b.clone()),
                (false, true) => Some(a.clone()),
                _ => None,
            })
            .collect();
    }

    /// Every record, for a saved state.
    pub(super) fn export(&self) -> Vec<PairState> {
        self.records
            .iter()
            .filter_map(|((a, b), r)| {
                Some(PairState {
                    a: a.clone(),
                    b: b.clone(),
                    a_map_from_b_map: r.alignment.a_map_from_b_map?,
                    rivals: r.alignment.rivals.clone(),
                    rivals_known: r.rivals_known,
                    known: r.known,
                    first_known: r.first_known,
                    first_agree: r.first_agree,
                    proven: r.proven,
                    confidence: r.alignment.confidence,
                })
            })
            .collect()
    }

    /// Records from a saved state, as of `now`. They give the first estimate its priors'
    /// rivals and proofs, as this run's records would, but settle nothing: each pair is
    /// verified again before it is taken as it stands. A pair on probation starts its
    /// probation again.
    pub(super) fn restore(&mut self, pairs: Vec<PairState>, now: Duration) {
        for p in pairs {
            let alignment = PairAlignment {
                verdict: Ok(()),
                a_map_from_b_map: Some(p.a_map_from_b_map),
                agreement: engine::verify::Agreement {
                    agree: p.first_agree,
                    ..Default::default()
                },
                runner_up_ratio: 0.0,
                confidence: p.confidence,
                keypoints: (0, 0),
                matches: 0,
                orb_inliers: 0,
                candidates: 0,
                rivals: p.rivals,
                contradicted: false,
                searched: false,
            };
            let record = PairRecord {
                known: p.known,
                at: now,
                alignment,
                first_known: p.first_known,
                first_at: now,
                first_agree: p.first_agree,
                proven: p.proven,
                rivals_known: p.rivals_known,
                restored: true,
            };
            self.records.insert((p.a, p.b), record);
        }
    }

    /// Forgets every pair of `key` (a map whose frame is gone).
    pub(super) fn forget(&mut self, key: &MapKey) {
        self.records.retain(|(a, b), _| a != key && b != key);
        self.direct.remove(key);
    }
}

impl Node {
    /// Links peers published and still hold (heard within [`LINKS_EXPIRE`]), between inputs,
    /// with the revisions they were verified on.
    pub(super) fn heard_links(&self, inputs: &[MergeInput], now: Now) -> Vec<HeardLink> {
        let index = |robot: &RobotId, epoch: u64| {
            inputs
                .iter()
                .position(|i| i.key.robot == *robot && i.key.epoch == epoch)
        };
        let mut heard = Vec::new();
        for (robot, peer) in self.peers.peers() {
            let Some((epoch, body)) = peer.held_links(now.mono, LINKS_EXPIRE) else {
                continue;
            };
            let Some(i) = index(robot, epoch) else {
                continue;
            };
            for (k, link) in body.links.iter().enumerate() {
                if let Some(j) = index(&link.peer, link.peer_map_epoch) {
                    if i != j {
                        let cells = |n: u64| usize::try_from(n).unwrap_or(usize::MAX);
                        let rivals = body.rivals_of(k).map(|r| {
                            let poses = r.sender_map_from_peer_map.iter().map(convert::se2_of);
                            let known = (cells(r.sender_known_cells), cells(r.peer_known_cells));
                            (poses.collect(), known)
                        });
                        heard.push(HeardLink {
                            hint: PairHint {
                                i,
                                j,
                                i_from_j: convert::se2_of(&link.sender_map_from_peer_map),
                            },
                            revisions: (link.sender_grid_revision, link.peer_grid_revision),
                            rivals,
                        });
                    }
                }
            }
        }
        heard
    }

    /// Links peers published, as hints between inputs.
    pub(super) fn hints(&self, inputs: &[MergeInput], now: Now) -> Vec<PairHint> {
        self.heard_links(inputs, now)
            .into_iter()
            .map(|l| l.hint)
            .collect()
    }

    /// Every link peers published and still hold, as (sender, peer, `sender_map_from_peer_map`):
    /// what a false merge's evidence records beside the maps.
    pub fn heard_peer_links(&self, now: Now) -> Vec<(RobotId, RobotId, Se2)> {
        let mut all = Vec::new();
        for (robot, peer) in self.peers.peers() {
            if let Some((_, body)) = peer.held_links(now.mono, LINKS_EXPIRE) {
                for l in &body.links {
                    let t = convert::se2_of(&l.sender_map_from_peer_map);
                    all.push((robot.clone(), l.peer.clone(), t));
                }
            }
        }
        all
    }

    /// Our links: where each peer map sits in mine, for the maps whose pair with mine this
    /// node verified directly and that are proven (a map placed through a chain, or by a
    /// link on probation, is not linked: a peer re-verifies what it is told, and should be
    /// told only what was checked).
    /// Each link carries the rivals this node's last search of the pair found (or was given),
    /// so that a peer judges it against them instead of searching the pair itself.
    pub(super) fn links(&self) -> LinksBody {
        let direct = self.merge.placements.direct();
        let mut body = LinksBody::default();
        let linked = self
            .merge
            .placed
            .iter()
            .filter(|(k, _)| **k != self.me && direct.contains(*k))
            .take(protocol::MAX_LINKS);
        for (k, p) in linked {
            let index = u16::try_from(body.links.len()).unwrap_or(u16::MAX);
            body.links.push(Link {
                peer: k.robot.clone(),
                sender_map_epoch: self.config.epoch,
                peer_map_epoch: k.epoch,
                sender_map_from_peer_map: convert::pose2_of(&p.my_from_map),
                confidence: p.confidence as f32,
                acceptance: p.acceptance as f32,
                inliers: u32::try_from(p.agreeing_cells).unwrap_or(u32::MAX),
                sender_grid_revision: self.merge.placed.get(&self.me).map_or(0, |me| me.revision),
                peer_grid_revision: p.revision,
            });
            if let Some((rivals, (mine, theirs))) = self.merge.placements.rivals_of(&self.me, k) {
                body.rivals.push(LinkRivals {
                    link: index,
                    sender_known_cells: mine as u64,
                    peer_known_cells: theirs as u64,
                    sender_map_from_peer_map: rivals
                        .iter()
                        .take(protocol::MAX_RIVALS)
                        .map(convert::pose2_of)
                        .collect(),
                });
            }
        }
        body
    }

    /// Takes an estimate's outcome.
    pub fn finish_estimate(&mut self, outcome: EstimateOutcome) {
        self.merge.in_flight = false;
        let started = self.merge.started_at.unwrap_or_default();
        let started_known = &self.merge.started_known;
        let known = |k: &MapKey| started_known.get(k).copied().unwrap_or(0);
        for (a, b) in &outcome.failed_pairs {
            let entry = (known(a), known(b), started);
            let pair = if a <= b {
                (a.clone(), b.clone())
            } else {
                (b.clone(), a.clone())
            };
            self.merge.failed.insert(pair, entry);
        }
        for (a, b) in &outcome.aligned_pairs {
            self.merge.failed.remove(&(a.clone(), b.clone()));
            self.merge.failed.remove(&(b.clone(), a.clone()));
        }
        let links_before = self.links();
        self.merge
            .placements
            .update(&self.me, &outcome, known, started);
        self.stats.estimates += 1;
        self.stats.last_estimate = outcome.elapsed;
        self.stats.last_pairs = (outcome.pairs, outcome.reverified_pairs);
        self.stats.searches += outcome.searched_pairs as u64;
        self.stats.alignments += outcome.pairs.saturating_sub(outcome.settled_pairs) as u64;
        self.stats.last_settled_pairs = outcome.settled_pairs;
        for (k, p) in outcome.prepared {
            if k == self.me && self.local.revision == p.revision {
                if let Some(features) = p.map.features_at_hand() {
                    self.local.features = Some((p.revision, Arc::new(features.clone())));
                }
            }
            self.merge.cache.insert(k, p);
        }
        let present: Vec<MapKey> = outcome.inputs.iter().map(|(k, _)| k.clone()).collect();
        self.merge.cache.retain(|k, _| present.contains(k));
        self.merge
            .failed
            .retain(|(a, b), _| present.contains(a) && present.contains(b));
        self.merge.estimated = outcome.inputs;
        match outcome.placed {
            Ok(placed) => {
                // Re-verified placements wobble by a hair between rounds; only a real move
                // is worth recomposing and telling the peers about.
                let changed = placed.len() != self.merge.placed.len()
                    || placed.iter().any(|(k, p)| {
                        self.merge
                            .placed
                            .get(k)
                            .is_none_or(|old| !same_pose(&old.my_from_map, &p.my_from_map))
                    });
                if !changed && !same_links(&links_before.links, &self.links().links) {
                    self.publisher.links_changed = true;
                }
                if changed {
                    for k in placed.keys() {
                        if !self.merge.placed.contains_key(k) && *k != self.me {
                            tracing::info!(robot = %k.robot, epoch = k.epoch, "peer map merged");
                        }
                    }
                    self.merge.compose_dirty = true;
                    self.publisher.links_changed = true;
                    self.merge.placed = placed;
                } else {
                    // Bends move on though no placement moved: the next estimate bends from
                    // them (or owes a map a fit), and a warp that moved is drawn.
                    for (k, new) in placed {
                        let Some(old) = self.merge.placed.get_mut(&k) else {
                            continue;
                        };
                        if old.warp != new.warp {
                            old.warp = new.warp;
                            old.bend = new.bend;
                            if self.merge.drawn.get(&k).is_none_or(|d| !d.holds(old)) {
                                self.merge.compose_dirty = true;
                            }
                        }
                        old.last_bend = new.last_bend;
                        old.bend_waits = new.bend_waits;
                    }
                }
            }
            Err(e) => tracing::warn!(error = %e, "estimate failed; keeping the last placements"),
        }
        tracing::debug!(
            ms = merger::ms(self.stats.last_estimate),
            pairs = self.stats.last_pairs.0,
            reverified = self.stats.last_pairs.1,
            settled = self.stats.last_settled_pairs,
            placed = self.merge.placed.len(),
            "estimate done"
        );
    }

    /// Gives up on the estimate in flight, whose outcome will never come (its worker
    /// panicked): the next may start when due, and the last placements stand.
    pub fn abandon_estimate(&mut self) {
        if self.merge.in_flight {
            tracing::warn!("estimate abandoned; keeping the last placements");
        }
        self.merge.in_flight = false;
    }

    /// Whether an estimate is running.
    pub fn estimate_in_flight(&self) -> bool {
        self.merge.in_flight
    }

    /// The grid the last estimate aligned for `key` (at the merge's resolution), if any.
    pub fn estimated_grid(&self, key: &MapKey) -> Option<&OccupancyGrid> {
        self.merge.cache.get(key).map(|p| p.map.grid())
    }
}

/// An alignment seen from the other map (only what a record uses is inverted).
fn invert(a: &PairAlignment) -> PairAlignment {
    PairAlignment {
        a_map_from_b_map: a.a_map_from_b_map.map(|t| t.inverse()),
        rivals: a.rivals.iter().map(Se2::inverse).collect(),
        ..a.clone()
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::node::merger::VerifiedPair;
    use engine::geometry::se2;
    use engine::grid::{GridGeometry, OccupancyGrid};
    use protocol::RobotId;
    use std::sync::Arc;

    fn key(name: &str) -> MapKey {
        MapKey {
            robot: RobotId::new(name).unwrap(),
            epoch: 1,
        }
    }

    fn input(name: &str, known_cells: usize, revision: u64) -> MergeInput {
        let geometry = GridGeometry::new(2, 2, 0.05, Se2::identity()).unwrap();
        MergeInput {
            key: key(name),
            grid: Arc::new(OccupancyGrid::filled(geometry, 0)),
            revision,
            features: None,
            known_cells,
        }
    }

    fn accepted(t: Se2, searched: bool) -> PairAlignment {
        PairAlignment {
            verdict: Ok(()),
            a_map_from_b_map: Some(t),
            runner_up_ratio: 0.0,
            confidence: 0.9,
            keypoints: (0, 0),
            matches: 0,
            orb_inliers: 0,
            candidates: 1,
            agreement: engine::verify::Agreement {
                agree: 100,
                ..Default::default()
            },
            rivals: vec![se2(3.0, 0.0, 0.0) * t],
            contradicted: false,
            searched,
        }
    }

    fn outcome(inputs: &[MergeInput], verified: Vec<VerifiedPair>) -> EstimateOutcome {
        let usable_pairs = verified
            .iter()
            .filter(|v| !v.on_probation)
            .map(|v| (v.a.clone(), v.b.clone()))
            .collect();
        EstimateOutcome {
            inputs: inputs.iter().map(|i| (i.key.clone(), i.revision)).collect(),
            prepared: Vec::new(),
            placed: Ok(BTreeMap::new()),
            pairs: verified.len(),
            reverified_pairs: 0,
            searched_pairs: 0,
            failed_pairs: Vec::new(),
            aligned_pairs: Vec::new(),
            verified,
            usable_pairs,
            settled_pairs: 0,
            elapsed: Duration::ZERO,
        }
    }

    #[test]
    fn a_new_link_is_proven_only_on_grown_maps_and_only_where_it_was() {
        let mut p = Placements::default();
        let t = se2(1.0, 2.0, 0.3);
        let inputs = [input("a", 100, 1), input("b", 100, 1)];
        let known = |k: &MapKey| inputs.iter().find(|i| i.key == *k).unwrap().known_cells;
        let v = VerifiedPair {
            a: key("a"),
            b: key("b"),
            alignment: accepted(t, true),
            on_probation: true,
            rivals_from: RivalsFrom::Searched,
        };
        p.update(
            &key("a"),
            &outcome(&inputs, vec![v.clone()]),
            known,
            Duration::ZERO,
        );
        // On the same maps the pair is not proven yet, and settles nothing.
        let soon = Duration::from_secs(2);
        assert!(p.proven(&inputs, soon).is_empty());
        assert!(p.settled(&inputs, &[], soon).is_empty());
        assert!(p.direct().is_empty());
        assert!(!p.probation_due(soon));
        // On maps that stopped growing, after a while.
        assert_eq!(p.proven(&inputs, PROBATION_FOR).len(), 1);
        assert!(p.probation_due(PROBATION_FOR));
        // The same search's rivals are checked again on maps grown less than twofold...
        let here = |_, _| Refresh::Here;
        assert_eq!(
            p.rivals(&[input("a", 100, 1), input("b", 199, 2)], &[], here)
                .len(),
            1
        );
        // ...and that growth proves nothing.
        assert!(
            p.proven(&[input("a", 100, 1), input("b", 120, 2)], soon)
                .is_empty()
        );
        // One map grew by half: the same placement is proven there at once...
        let grown = [input("a", 100, 1), input("b", 150, 2)];
        let proven = p.proven(&grown, soon);
        assert_eq!(proven.len(), 1);
        assert!(same_placement(&proven[0].hint.i_from_j, &t));
        // With more agreeing walls than at first: a coincidental fit's do not grow.
        assert_eq!(proven[0].min_agree, 125);
        // ...and once one has doubled, its rivals are no longer enough: a new search then.
        assert!(
            p.rivals(&[input("a", 100, 1), input("b", 200, 3)], &[], here)
                .is_empty()
        );
        assert!(
            p.rivals(&[input("a", 201, 1), input("b", 100, 3)], &[], here)
                .is_empty()
        );
        // Accepted elsewhere (a flip), the pair is on probation again from there.
        let flipped = VerifiedPair {
            alignment: accepted(se2(-5.0, 2.0, 3.0), true),
            ..v
        };
        let known = |k: &MapKey| grown.iter().find(|i| i.key == *k).unwrap().known_cells;
        p.update(&key("a"), &outcome(&grown, vec![flipped]), known, soon);
        assert!(p.proven(&grown, soon).is_empty());
        assert!(p.proven(&grown, PROBATION_FOR).is_empty());
    }

    #[test]
    fn a_restored_pair_gives_its_rivals_and_proof_but_is_never_settled() {
        let t = se2(1.0, 2.0, 0.3);
        let inputs = [input("a", 100, 1), input("b", 100, 1)];
        let mut live = Placements::default();
        let known = |k: &MapKey| inputs.iter().find(|i| i.key == *k).unwrap().known_cells;
        let v = VerifiedPair {
            a: key("a"),
            b: key("b"),
            alignment: accepted(t, true),
            on_probation: false,
            rivals_from: RivalsFrom::Searched,
        };
        live.update(&key("a"), &outcome(&inputs, vec![v]), known, Duration::ZERO);
        let soon = Duration::from_secs(1);
        assert_eq!(live.settled(&inputs, &[], soon).len(), 1);
        let saved = live.export();
        assert_eq!(saved.len(), 1);
        let mut restored = Placements::default();
        restored.restore(saved, soon);
        // Settled on this run's word only: a restored pair is verified again first...
        assert!(restored.settled(&inputs, &[], soon).is_empty());
        // ...against the rivals its last search found, and proven where it was.
        let here = |_, _| Refresh::Here;
        let rivals = restored.rivals(&inputs, &[], here);
        assert_eq!(rivals.len(), 1);
        assert!(same_placement(
            &rivals[0].rivals.i_from_j[0],
            &(se2(3.0, 0.0, 0.0) * t)
        ));
        let proven = restored.proven(&inputs, soon);
        assert_eq!((proven.len(), proven[0].min_agree), (1, 0));
        assert!(same_placement(&proven[0].hint.i_from_j, &t));
        restored.forget(&key("b"));
        assert!(restored.export().is_empty());
    }

    #[test]
    fn a_settled_peer_pair_is_confirmed_only_by_a_link_on_revisions_as_new() {
        let mut p = Placements::default();
        let t = se2(1.0, 2.0, 0.3);
        let inputs = [input("me", 100, 1), input("a", 100, 4), input("b", 100, 7)];
        let known = |k: &MapKey| inputs.iter().find(|i| i.key == *k).unwrap().known_cells;
        let v = VerifiedPair {
            a: key("a"),
            b: key("b"),
            alignment: accepted(t, true),
            on_probation: false,
            rivals_from: RivalsFrom::Searched,
        };
        p.update(
            &key("me"),
            &outcome(&inputs, vec![v]),
            known,
            Duration::ZERO,
        );
        assert_eq!(p.settled(&inputs, &[], Duration::from_secs(1)).len(), 1);
        // Map b grew by half: settled only if a's owner links it on b's revision or newer.
        let grown = [input("me", 100, 1), input("a", 100, 4), input("b", 150, 9)];
        let link = |revisions| HeardLink {
            hint: PairHint {
                i: 1,
                j: 2,
                i_from_j: t,
            },
            revisions,
            rivals: None,
        };
        let soon = Duration::from_secs(2);
        assert!(p.settled(&grown, &[], soon).is_empty());
        assert!(p.settled(&grown, &[link((4, 7))], soon).is_empty());
        assert_eq!(p.settled(&grown, &[link((4, 9))], soon).len(), 1);
        // And never past SETTLED_FOR.
        assert!(p.settled(&grown, &[link((4, 9))], SETTLED_FOR).is_empty());
        // Grown by less than a quarter: an owner's link on older revisions that still puts
        // the maps there leaves the pair settled (its owners re-verify it)...
        let a_little = [input("me", 100, 1), input("a", 100, 4), input("b", 120, 8)];
        assert!(p.settled(&a_little, &[], soon).is_empty());
        assert_eq!(p.settled(&a_little, &[link((4, 7))], soon).len(), 1);
        // ...and an owner that links them elsewhere unsettles it, grown or not.
        let elsewhere = HeardLink {
            hint: PairHint {
                i: 2,
                j: 1,
                i_from_j: (se2(2.0, 0.0, 0.0) * t).inverse(),
            },
            revisions: (7, 4),
            rivals: None,
        };
        assert!(
            p.settled(&inputs, std::slice::from_ref(&elsewhere), soon)
                .is_empty()
        );
        assert!(
            p.settled(&a_little, &[link((4, 7)), elsewhere], soon)
                .is_empty()
        );
    }

    #[test]
    fn a_links_rivals_stand_in_for_a_search_while_fresh_and_are_passed_on() {
        let mut p = Placements::default();
        let t = se2(1.0, 2.0, 0.3);
        let rival = se2(3.0, 0.0, 0.0) * t;
        let inputs = [input("me", 100, 1), input("a", 100, 4), input("b", 200, 7)];
        // A's link to b, with the rivals of a search on 90 and 180 cells, heard the other way
        // round (b before a in the inputs would invert it: here a is input 1, b input 2).
        let heard = |known| HeardLink {
            hint: PairHint {
                i: 2,
                j: 1,
                i_from_j: t.inverse(),
            },
            revisions: (7, 4),
            rivals: Some((vec![rival.inverse()], known)),
        };
        let given = p.rivals(&inputs, &[heard((180, 90))], |_, _| Refresh::Here);
        assert_eq!(given.len(), 1);
        let g = &given[0];
        assert_eq!(
            (g.rivals.i, g.rivals.j, g.searched_known),
            (1, 2, (90, 180))
        );
        // The link's own placement is a rival too, and all come in input order.
        assert_eq!(g.rivals.i_from_j.len(), 2);
        assert!(same_placement(&g.rivals.i_from_j[0], &t));
        assert!(same_placement(&g.rivals.i_from_j[1], &rival));
        // A search on maps half the size is too old to stand in.
        assert!(
            p.rivals(&inputs, &[heard((100, 50))], |_, _| Refresh::Here)
                .is_empty()
        );
        // Unless the pair is its owners' to search: then their last search stands.
        let owners = p.rivals(&inputs, &[heard((20, 10))], |_, _| Refresh::Owners);
        assert_eq!(owners[0].searched_known, (10, 20));
        // The second owner of a pair waits for the first's search until growth 3.
        let second = |_, _| Refresh::OtherOwnerFirst;
        assert_eq!(p.rivals(&inputs, &[heard((80, 40))], second).len(), 1);
        assert!(p.rivals(&inputs, &[heard((60, 30))], second).is_empty());
        // A link without rivals (a sender of minor 1, or one that never searched) gives none.
        let bare = HeardLink {
            rivals: None,
            ..heard((180, 90))
        };
        assert!(p.rivals(&inputs, &[bare], |_, _| Refresh::Here).is_empty());
        // Judged against them, the pair keeps that search's cells, and this node's own
        // link for a pair with its map would carry them on.
        let known = |k: &MapKey| inputs.iter().find(|i| i.key == *k).unwrap().known_cells;
        let v = VerifiedPair {
            a: key("a"),
            b: key("b"),
            alignment: accepted(t, false),
            on_probation: false,
            rivals_from: RivalsFrom::Given((90, 180)),
        };
        p.update(
            &key("me"),
            &outcome(&inputs, vec![v]),
            known,
            Duration::ZERO,
        );
        let (rivals, cells) = p.rivals_of(&key("b"), &key("a")).unwrap();
        assert_eq!(cells, (180, 90));
        assert!(same_placement(&rivals[0], &rival.inverse()));
        // Of this node's rivals and a link's, the later search's (on more cells) stand.
        let newer = p.rivals(&inputs, &[heard((190, 95))], |_, _| Refresh::Here);
        assert_eq!(newer[0].searched_known, (95, 190));
        let older = p.rivals(&inputs, &[heard((170, 85))], |_, _| Refresh::Here);
        assert_eq!(older[0].searched_known, (90, 180));
    }
}
