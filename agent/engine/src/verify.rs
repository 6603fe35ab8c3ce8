//! Stage 5: does a hypothesis put one map where it belongs?
//!
//! Free-free agreement is everywhere and says little, so agreement is measured on walls, in
//! both directions: a wall of one map that lands within a cell or so of the other's walls
//! agrees; one that lands on the other's free space, away from its walls, conflicts; one that
//! lands on unknown says nothing. True placements of cut real maps agree on about 0.9 of their
//! walls, wrong ones near 0.3. Hypotheses are ranked by agreement minus conflicts, so a wrong
//! placement that lines up many walls but also drives walls through open space loses.

use crate::fields::{CellKind, Fields};
use nalgebra::Isometry2;

/// Verification thresholds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VerifyOptions {
    /// A wall landing within this distance of the other map's walls agrees (cells).
    pub agree_cells: f32,
    /// A wall landing on free space farther than this from any wall conflicts (cells).
    pub conflict_cells: f32,
    /// Weight of a conflict against an agreement in the ranking.
    pub conflict_weight: f64,
    /// Walls checked per direction at most (evenly subsampled beyond).
    pub max_points: usize,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        Self {
            agree_cells: 1.5,
            conflict_cells: 2.5,
            conflict_weight: 2.0,
            max_points: 6_000,
        }
    }
}

/// Wall agreement of a hypothesis, both directions summed.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Agreement {
    /// Walls landing on or near walls.
    pub agree: usize,
    /// Walls landing on open free space.
    pub conflict: usize,
    /// Walls of the source landing on cells the target knows.
    pub overlap_source: usize,
    /// Walls checked from the source.
    pub checked_source: usize,
    /// Walls of the target landing on cells the source knows.
    pub overlap_target: usize,
    /// Walls checked from the target.
    pub checked_target: usize,
    /// Share of the source's known cells landing on the target's known cells.
    pub known_overlap_source: f64,
    /// Share of the target's known cells landing on the source's known cells.
    pub known_overlap_target: f64,
}

impl Agreement {
    /// agree / (agree + conflict): the acceptance index on walls.
    pub fn acceptance(&self) -> f64 {
        let d = self.agree + self.conflict;
        if d == 0 {
            0.0
        } else {
            self.agree as f64 / d as f64
        }
    }

    /// Overlap relative to the smaller map: the larger of the two known-cell overlap shares.
    pub fn overlap_share(&self) -> f64 {
        self.known_overlap_source.max(self.known_overlap_target)
    }

    /// Agreements minus weighted conflicts: how hypotheses are ranked.
    pub fn rank(&self, options: &VerifyOptions) -> f64 {
        self.agree as f64 - options.conflict_weight * self.conflict as f64
    }
}

struct Tally {
    agree: usize,
    conflict: usize,
    overlap: usize,
    checked: usize,
}

fn count(
    from: &Fields,
    onto: &Fields,
    onto_from_walls: &Isometry2<f64>,
    options: &VerifyOptions,
) -> Tally {
    let mut out = Tally {
        agree: 0,
        conflict: 0,
        overlap: 0,
        checked: 0,
    };
    let walls = &from.walls;
    let stride = walls.len().div_ceil(options.max_points.max(1)).max(1);
    for p in walls.iter().step_by(stride) {
        let q = onto_from_walls * p;
        let (c, r) = (q.x.floor() as i64, q.y.floor() as i64);
        out.checked += 1;
        let kind = onto.kind(c, r);
        if kind == CellKind::Unknown {
            continue;
        }
        out.overlap += 1;
        let d = onto.distance(c, r);
        if d <= options.agree_cells {
            out.agree += 1;
        } else if kind == CellKind::Free && d > options.conflict_cells {
            out.conflict += 1;
        }
    }
    out
}

fn known_overlap(from: &Fields, onto: &Fields, onto_from: &Isometry2<f64>) -> f64 {
    if from.known_samples.is_empty() {
        return 0.0;
    }
    let hits = from
        .known_samples
        .iter()
        .filter(|p| {
            let q = onto_from * *p;
            onto.kind(q.x.floor() as i64, q.y.floor() as i64) != CellKind::Unknown
        })
        .count();
    hits as f64 / from.known_samples.len() as f64
}

/// Measures a hypothesis `a_from_b` (cells of B into cells of A).
pub fn agreement(
    a: &Fields,
    b: &Fields,
    a_from_b: &Isometry2<f64>,
    options: &VerifyOptions,
) -> Agreement {
    let b_from_a = a_from_b.inverse();
    let ab = count(b, a, a_from_b, options);
    let ba = count(a, b, &b_from_a, options);
    Agreement {
        agree: ab.agree + ba.agree,
        conflict: ab.conflict + ba.conflict,
        overlap_source: ab.overlap,
        checked_source: ab.checked,
        overlap_target: ba.overlap,
        checked_target: ba.checked,
        known_overlap_source: known_overlap(b, a, a_from_b),
        known_overlap_target: known_overlap(a, b, &b_from_a),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fields::FieldOptions;
    use crate::geometry::se2;
    use crate::grid::{FREE, GridGeometry, OCCUPIED, OccupancyGrid};

    /// A free room with walls around and a wall across its middle.
    fn room() -> OccupancyGrid {
        let g = GridGeometry::new(60, 40, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut grid = OccupancyGrid::filled(g, FREE);
        for c in 0..60 {
            grid.set(c, 0, OCCUPIED);
            grid.set(c, 39, OCCUPIED);
        }
        for r in 0..40 {
            grid.set(0, r, OCCUPIED);
            grid.set(59, r, OCCUPIED);
            if r < 25 {
                grid.set(30, r, OCCUPIED);
            }
        }
        grid
    }

    #[test]
    fn true_placement_agrees_and_shifted_one_conflicts() {
        let g = room();
        let f = Fields::new(&g, &FieldOptions::default()).unwrap();
        let o = VerifyOptions::default();
        let same = agreement(&f, &f, &se2(0.0, 0.0, 0.0), &o);
        assert_eq!(same.conflict, 0);
        assert_eq!(same.acceptance(), 1.0);
        assert_eq!(same.agree, 2 * f.walls.len());
        // Shifted by 10 cells: the middle wall lands in open space, the outer walls partly too.
        let off = agreement(&f, &f, &se2(10.0, 0.0, 0.0), &o);
        assert!(off.conflict > 20, "{off:?}");
        assert!(off.acceptance() < 0.8, "{off:?}");
        assert!(off.rank(&o) < same.rank(&o));
    }

    #[test]
    fn unknown_says_nothing() {
        let g = room();
        let f = Fields::new(&g, &FieldOptions::default()).unwrap();
        let far = agreement(&f, &f, &se2(1000.0, 0.0, 0.0), &VerifyOptions::default());
        assert_eq!((far.agree, far.conflict, far.overlap_source), (0, 0, 0));
        assert_eq!(far.acceptance(), 0.0);
    }
}
