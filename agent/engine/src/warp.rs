//! A map that bends: a smooth warp from a map's frame into the merged frame.
//!
//! A [`Warp`] is a regular lattice of nodes over the map (the centres of its pieces, see
//! [`crate::bend`]), each with its own rigid `merged_from_map`. A point is carried by every
//! node of the lattice square it lies in, and the four images are blended bilinearly by where
//! the point lies in the square. The warp is continuous everywhere (no tears or steps at piece
//! seams) and rigid where the nodes agree: a warp whose nodes are all one transform is that
//! transform exactly. Beyond the lattice the edge nodes carry the point (the weights are
//! clamped), so the map's outermost cells follow their nearest pieces.
//!
//! The inverse, which composition needs (each output cell asks where it lies in the map), has
//! no closed form; [`Warp::invert`] solves it by a few fixed-point steps from the nearest
//! node's inverse, which converge at once for warps as gentle as a robot's drift (the
//! correction between neighbouring nodes is a few centimetres).

use crate::geometry::{Se2, wrap_angle};
use nalgebra::{Point2, Vector2};
use std::f64::consts::PI;

/// Why a warp could not be built.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum WarpError {
    /// The lattice has no node, or its node count does not match `cols × rows`.
    #[error("a warp lattice of {cols} x {rows} nodes needs {} transforms, got {given}", cols * rows)]
    Shape {
        /// Columns of nodes.
        cols: usize,
        /// Rows of nodes.
        rows: usize,
        /// Transforms given.
        given: usize,
    },
    /// The spacing is not finite and positive, or the origin or a transform is not finite.
    #[error("a warp needs a finite positive spacing and finite transforms")]
    NotFinite,
}

/// A smooth map-to-merged warp over a lattice of rigid nodes; see the module docs.
#[derive(Clone, Debug, PartialEq)]
pub struct Warp {
    /// The map-frame point of node (0, 0).
    origin: Point2<f64>,
    /// Distance between neighbouring nodes, metres.
    spacing_m: f64,
    cols: usize,
    rows: usize,
    /// `merged_from_map` of each node, row-major.
    nodes: Vec<Se2>,
    /// Each node's heading (radians), kept because [`Warp::local`] is on composition's
    /// per-cell path and reading it back from the rotation costs an `atan2`.
    angles: Vec<f64>,
}

impl Warp {
    /// A warp that is one rigid transform.
    pub fn rigid(merged_from_map: Se2) -> Self {
        Self {
            origin: Point2::origin(),
            spacing_m: 1.0,
            cols: 1,
            rows: 1,
            angles: vec![merged_from_map.rotation.angle()],
            nodes: vec![merged_from_map],
        }
    }

    /// A lattice of `cols × rows` nodes, node (c, r) at `origin + spacing · (c, r)` in the map
    /// frame, with `merged_from_map` transforms given row-major.
    pub fn new(
        origin: Point2<f64>,
        spacing_m: f64,
        (cols, rows): (usize, usize),
        nodes: Vec<Se2>,
    ) -> Result<Self, WarpError> {
        if cols == 0 || rows == 0 || nodes.len() != cols.saturating_mul(rows) {
            return Err(WarpError::Shape {
                cols,
                rows,
                given: nodes.len(),
            });
        }
        let finite = |t: &Se2| {
            t.translation.vector.iter().all(|v| v.is_finite()) && t.rotation.angle().is_finite()
        };
        let ok = spacing_m.is_finite()
            && spacing_m > 0.0
            && origin.coords.iter().all(|v| v.is_finite())
            && nodes.iter().all(finite);
        if !ok {
            return Err(WarpError::NotFinite);
        }
        Ok(Self {
            origin,
            spacing_m,
            cols,
            rows,
            angles: nodes.iter().map(|t| t.rotation.angle()).collect(),
            nodes,
        })
    }

    /// Columns and rows of nodes.
    pub fn shape(&self) -> (usize, usize) {
        (self.cols, self.rows)
    }

    /// Distance between neighbouring nodes, metres.
    pub fn spacing_m(&self) -> f64 {
        self.spacing_m
    }

    /// The map-frame point of node `(c, r)`.
    pub fn node_point(&self, c: usize, r: usize) -> Point2<f64> {
        self.origin + Vector2::new(c as f64, r as f64) * self.spacing_m
    }

    /// Every node's `merged_from_map`, row-major.
    pub fn nodes(&self) -> &[Se2] {
        &self.nodes
    }

    /// The same warp followed by the rigid `then_from_merged`: every node moved with it.
    pub fn carried(&self, then_from_merged: &Se2) -> Self {
        let nodes: Vec<Se2> = self.nodes.iter().map(|t| then_from_merged * t).collect();
        Self {
            angles: nodes.iter().map(|t| t.rotation.angle()).collect(),
            nodes,
            ..*self
        }
    }

    /// Whether every node is the same transform: the warp is rigid.
    pub fn is_rigid(&self) -> bool {
        self.nodes.windows(2).all(|w| w[0] == w[1])
    }

    /// Whether `other` is this warp moved by less than `m` metres and `rad` radians at every
    /// node: the same lattice, each node carrying its own point to within `m` of where this
    /// warp's does, turned by less than `rad`. Between nodes the two blends part by no more
    /// than at the corners, plus the turn over the distance to them.
    pub fn near(&self, other: &Warp, m: f64, rad: f64) -> bool {
        let same_lattice = self.origin == other.origin
            && self.spacing_m == other.spacing_m
            && (self.cols, self.rows) == (other.cols, other.rows);
        same_lattice
            && (0..self.rows).all(|r| {
                (0..self.cols).all(|c| {
                    let (k, p) = (r * self.cols + c, self.node_point(c, r));
                    (self.nodes[k] * p - other.nodes[k] * p).norm() < m
                        && wrap_angle(self.angles[k] - other.angles[k]).abs() < rad
                })
            })
    }

    /// The four nodes around `p` (map frame) and their bilinear weights.
    fn corners(&self, p: Point2<f64>) -> [(usize, f64); 4] {
        bilinear(self.origin, self.spacing_m, (self.cols, self.rows), p)
    }

    /// Carries a map-frame point into the merged frame.
    pub fn apply(&self, p: Point2<f64>) -> Point2<f64> {
        if self.nodes.len() == 1 {
            return self.nodes[0] * p;
        }
        self.blend(&self.corners(p), p)
    }

    /// The blend of the images of `p` by the nodes `corners` weighs.
    fn blend(&self, corners: &[(usize, f64); 4], p: Point2<f64>) -> Point2<f64> {
        let mut q = Vector2::zeros();
        for &(k, w) in corners {
            if w != 0.0 {
                q += (self.nodes[k] * p).coords * w;
            }
        }
        Point2::from(q)
    }

    /// The rigid transform that carries the neighbourhood of map-frame point `p`: the blend of
    /// its nodes' rotations and where `p` lands.
    pub fn local(&self, p: Point2<f64>) -> Se2 {
        if self.nodes.len() == 1 {
            return self.nodes[0];
        }
        let (rot, q) = self.turn_and_image(p);
        Se2::from_parts((q.coords - rot * p.coords).into(), rot)
    }

    /// [`Warp::local`]'s parts: the blended rotation at `p` and where [`Warp::apply`] puts
    /// `p`, from one lookup of its nodes (a lattice of more than one node).
    fn turn_and_image(&self, p: Point2<f64>) -> (nalgebra::UnitComplex<f64>, Point2<f64>) {
        let corners = self.corners(p);
        let base = self.angles[corners[0].0];
        let angle = base
            + corners
                .iter()
                .map(|&(k, w)| {
                    // Neighbouring nodes differ by far less than a half turn: skip the
                    // wrap's division then (the same value as wrapping).
                    let d = self.angles[k] - base;
                    let d = if d > -PI && d <= PI { d } else { wrap_angle(d) };
                    w * d
                })
                .sum::<f64>();
        (nalgebra::UnitComplex::new(angle), self.blend(&corners, p))
    }

    /// The map-frame point that the warp carries to merged-frame point `q` (see the module
    /// docs): fixed-point steps from the nearest node's inverse.
    pub fn invert(&self, q: Point2<f64>) -> Point2<f64> {
        if self.nodes.len() == 1 {
            return self.nodes[0].inverse_transform_point(&q);
        }
        // Start from the middle node, then take the local transform there: within drift,
        // any node's inverse lands within a lattice square or so of the answer.
        let mut p = self.middle().inverse_transform_point(&q);
        p = self.local(p).inverse_transform_point(&q);
        for _ in 0..INVERT_STEPS {
            // The local rotation and `apply(p)` from one lookup: composing a bent map inverts
            // the warp at every output cell.
            let (rot, image) = self.turn_and_image(p);
            p += rot.inverse() * (q - image);
        }
        p
    }

    /// [`Warp::invert`] of `q` from `guess`, a point near the answer: one fixed-point step,
    /// turned by the middle node's rotation rather than the blend at `guess` (no sine or
    /// cosine). What is left of the guess's error is that error times the turn between the
    /// middle node and the warp at the answer, plus its square: from a hundredth of a cell,
    /// nothing.
    pub fn invert_near(&self, q: Point2<f64>, guess: Point2<f64>) -> Point2<f64> {
        if self.nodes.len() == 1 {
            return self.nodes[0].inverse_transform_point(&q);
        }
        guess + self.middle().rotation.inverse() * (q - self.apply(guess))
    }

    /// The node in the middle of the lattice.
    fn middle(&self) -> &Se2 {
        &self.nodes[(self.rows / 2) * self.cols + self.cols / 2]
    }
}

/// The four nodes of a `cols × rows` lattice (node (c, r) at `origin + spacing · (c, r)`, row
/// major) around `p` and their bilinear weights, clamped to the lattice.
pub(crate) fn bilinear(
    origin: Point2<f64>,
    spacing: f64,
    (cols, rows): (usize, usize),
    p: Point2<f64>,
) -> [(usize, f64); 4] {
    let axis = |v: f64, n: usize| -> (usize, usize, f64) {
        if n <= 1 {
            return (0, 0, 0.0);
        }
        let u = (v / spacing).max(0.0).min((n - 1) as f64);
        // `u` is within 0..=n-1, so the cast is a floor.
        let i = (u as usize).min(n - 2);
        (i, i + 1, u - i as f64)
    };
    let d = p - origin;
    let (c0, c1, fx) = axis(d.x, cols);
    let (r0, r1, fy) = axis(d.y, rows);
    let at = |c: usize, r: usize| r * cols + c;
    [
        (at(c0, r0), (1.0 - fx) * (1.0 - fy)),
        (at(c1, r0), fx * (1.0 - fy)),
        (at(c0, r1), (1.0 - fx) * fy),
        (at(c1, r1), fx * fy),
    ]
}

/// Fixed-point steps of [`Warp::invert`] after its start: each divides the error by about the
/// warp's relative bend across a lattice square (under 0.05 for drift), so two would do; three
/// leave nothing.
const INVERT_STEPS: usize = 3;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se2;
    use proptest::prelude::*;

    fn bent() -> Warp {
        // Nodes turned and shifted a little more along x, as a drifting corridor.
        let nodes = (0..3)
            .flat_map(|r| {
                (0..4).map(move |c| {
                    let k = f64::from(c) + 0.3 * f64::from(r);
                    se2(1.0 + 0.02 * k, -2.0 + 0.03 * k, 0.5 + 0.01 * k)
                })
            })
            .collect();
        Warp::new(Point2::new(-5.0, -3.0), 8.0, (4, 3), nodes).unwrap()
    }

    #[test]
    fn a_warp_of_one_transform_is_that_transform() {
        let t = se2(3.0, -1.0, 0.7);
        let w = Warp::new(Point2::new(0.0, 0.0), 5.0, (3, 2), vec![t; 6]).unwrap();
        assert!(w.is_rigid());
        for p in [
            Point2::new(0.0, 0.0),
            Point2::new(7.3, 2.1),
            Point2::new(-20.0, 40.0),
        ] {
            assert!((w.apply(p) - t * p).norm() < 1e-12);
            assert!((w.invert(t * p) - p).norm() < 1e-9);
        }
    }

    #[test]
    fn nodes_carry_their_own_points_and_seams_do_not_tear() {
        let w = bent();
        for r in 0..3 {
            for c in 0..4 {
                let p = w.node_point(c, r);
                assert!((w.apply(p) - w.nodes()[r * 4 + c] * p).norm() < 1e-12);
            }
        }
        // Across a seam between lattice squares the warp is continuous.
        let seam = w.node_point(1, 0).x;
        for y in [-3.0, 0.0, 4.5, 12.9] {
            let a = w.apply(Point2::new(seam - 1e-7, y));
            let b = w.apply(Point2::new(seam + 1e-7, y));
            assert!((a - b).norm() < 1e-6, "{a} {b}");
        }
        // The fixture does bend: its far corner turns 0.036 rad from its first node.
        assert!(!w.is_rigid());
        let turn = wrap_angle(w.local(w.node_point(3, 2)).rotation.angle() - 0.5);
        assert!(turn > 0.03, "{turn}");
    }

    #[test]
    fn bad_lattices_are_errors() {
        let t = se2(0.0, 0.0, 0.0);
        assert!(matches!(
            Warp::new(Point2::origin(), 1.0, (2, 2), vec![t; 3]),
            Err(WarpError::Shape { .. })
        ));
        assert!(matches!(
            Warp::new(Point2::origin(), 1.0, (0, 0), vec![]),
            Err(WarpError::Shape { .. })
        ));
        assert_eq!(
            Warp::new(Point2::origin(), 0.0, (1, 1), vec![t]),
            Err(WarpError::NotFinite)
        );
        assert_eq!(
            Warp::new(Point2::origin(), 1.0, (1, 1), vec![se2(f64::NAN, 0.0, 0.0)]),
            Err(WarpError::NotFinite)
        );
    }

    #[test]
    fn a_warp_is_near_another_only_on_its_lattice_and_within_both_bounds() {
        let w = bent();
        let moved = |t: Se2| {
            let nodes = w.nodes().iter().map(|n| t * n).collect();
            Warp::new(w.node_point(0, 0), w.spacing_m(), w.shape(), nodes).unwrap()
        };
        assert!(w.near(&w, 1e-12, 1e-12));
        // 5 mm moves every node 5 mm: near at 1 cm, not at 4 mm.
        let shifted = moved(se2(0.003, 0.004, 0.0));
        assert!(w.near(&shifted, 0.01, 0.002));
        assert!(!w.near(&shifted, 0.004, 0.002));
        // A turn of 0.003 rad about the merged origin: too much turn at 0.002 rad, though
        // nearby nodes barely move.
        assert!(!w.near(&moved(se2(0.0, 0.0, 0.003)), 1.0, 0.002));
        // One node alone moved 2 cm.
        let mut nodes = w.nodes().to_vec();
        nodes[5] = se2(0.02, 0.0, 0.0) * nodes[5];
        let one = Warp::new(w.node_point(0, 0), w.spacing_m(), w.shape(), nodes).unwrap();
        assert!(!w.near(&one, 0.01, 0.002));
        // Same nodes, another lattice.
        let other = Warp::new(w.node_point(0, 0), 9.0, w.shape(), w.nodes().to_vec()).unwrap();
        assert!(!w.near(&other, 1.0, 1.0));
    }

    proptest! {
        #[test]
        fn invert_undoes_apply(x in -15.0f64..40.0, y in -10.0f64..25.0) {
            let w = bent();
            let p = Point2::new(x, y);
            let back = w.invert(w.apply(p));
            prop_assert!((back - p).norm() < 1e-6, "{p} -> {back}");
        }

        #[test]
        fn one_step_from_a_near_guess_lands_near_the_inverse(
            x in -15.0f64..40.0, y in -10.0f64..25.0, dx in -0.01f64..0.01, dy in -0.01f64..0.01,
        ) {
            // One step shrinks a guess's error by how far the warp's slope strays from the
            // middle node's rotation: the fixture's turn from it (up to 0.036 rad) and its
            // blend (nodes turn 0.01 rad more per 8 m, so a far point slides across them).
            // Sampled densely over this domain, that is at most 0.047 of the error.
            let w = bent();
            let p = Point2::new(x, y);
            let guess = p + Vector2::new(dx, dy);
            let near = w.invert_near(w.apply(p), guess);
            prop_assert!(
                (near - p).norm() <= 0.06 * (guess - p).norm() + 1e-12,
                "{p} -> {near} from {guess}"
            );
        }
    }
}
