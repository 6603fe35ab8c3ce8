//! SE(2) helpers over `nalgebra::Isometry2<f64>`.
//!
//! A transform named `a_from_b` takes points in frame b into frame a. Written as
//! `{x, y, theta}` it means `p_a = R(theta) · p_b + (x, y)`.

use nalgebra::{Isometry2, Point2, Vector2};

/// A rigid 2D transform (rotation and translation, metres and radians).
pub type Se2 = Isometry2<f64>;

/// Builds `a_from_b` from its `{x, y, theta}` form.
pub fn se2(x: f64, y: f64, theta: f64) -> Se2 {
    Isometry2::new(Vector2::new(x, y), theta)
}

/// The `{x, y, theta}` form of a transform, theta in (-pi, pi].
pub fn xytheta(t: &Se2) -> (f64, f64, f64) {
    (t.translation.x, t.translation.y, t.rotation.angle())
}

/// Wraps an angle into (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI {
        w -= two_pi;
    }
    w
}

/// Whether `b` lies within `m` metres and `rad` radians of `a` (`a⁻¹ · b` moves and turns
/// by no more).
pub fn within(a: &Se2, b: &Se2, m: f64, rad: f64) -> bool {
    let d = a.inverse() * b;
    d.translation.vector.norm() <= m && wrap_angle(d.rotation.angle()).abs() <= rad
}

/// `x.floor() as i32`, without the call: on x86-64 without SSE4.1 `floor` is a software
/// routine, and it dominated the score loops. Saturates like `as`; NaN gives 0.
#[inline]
pub fn floor_i32(x: f64) -> i32 {
    let t = x as i32;
    t.saturating_sub(i32::from(f64::from(t) > x))
}

/// `x.floor() as i64`, as [`floor_i32`].
#[inline]
pub fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    t.saturating_sub(i64::from((t as f64) > x))
}

/// Applies `a_from_b` to a point given in frame b.
pub fn apply(a_from_b: &Se2, p_b: Point2<f64>) -> Point2<f64> {
    a_from_b * p_b
}

/// A symmetric 2x2 tensor `[[xx, xy], [xy, yy]]`: a structure tensor of gradients, the scatter
/// of points, or a sum of normals' outer products.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SymTensor2 {
    /// Top-left entry.
    pub xx: f64,
    /// Off-diagonal entry.
    pub xy: f64,
    /// Bottom-right entry.
    pub yy: f64,
}

impl SymTensor2 {
    /// Adds the outer product of `(x, y)` with itself, times `w`.
    pub fn add_outer(&mut self, x: f64, y: f64, w: f64) {
        self.xx += w * x * x;
        self.xy += w * x * y;
        self.yy += w * y * y;
    }

    /// The sum of two tensors.
    pub fn plus(&self, other: &Self) -> Self {
        Self {
            xx: self.xx + other.xx,
            xy: self.xy + other.xy,
            yy: self.yy + other.yy,
        }
    }

    /// Direction of the eigenvector of the larger eigenvalue, radians, in (-pi/2, pi/2].
    pub fn major_axis(&self) -> f64 {
        0.5 * (2.0 * self.xy).atan2(self.xx - self.yy)
    }

    /// The larger eigenvalue minus the smaller.
    pub fn eigen_gap(&self) -> f64 {
        (self.xx - self.yy).hypot(2.0 * self.xy)
    }

    /// The smaller eigenvalue.
    pub fn min_eigenvalue(&self) -> f64 {
        0.5 * (self.xx + self.yy) - (0.5 * (self.xx - self.yy)).hypot(self.xy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    #[test]
    fn convention_matches_design() {
        // p_a = R(theta) p_b + t: a quarter turn then a shift.
        let a_from_b = se2(1.0, 2.0, PI / 2.0);
        let p = apply(&a_from_b, Point2::new(1.0, 0.0));
        assert!(
            (p.x - 1.0).abs() < 1e-12 && (p.y - 3.0).abs() < 1e-12,
            "{p}"
        );
    }

    #[test]
    fn wrap_angle_range() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }

    #[test]
    fn fast_floor_at_the_edges() {
        for x in [
            0.0, -0.0, 0.5, -0.5, 1.0, -1.0, -1e-300, 2.999_999, -2.000_001,
        ] {
            assert_eq!(floor_i32(x), x.floor() as i32, "{x}");
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
        }
        assert_eq!(floor_i32(f64::NAN), 0);
        assert_eq!(floor_i32(1e20), i32::MAX);
        assert_eq!(floor_i32(-1e20), i32::MIN);
        assert_eq!(floor_i64(-1e30), i64::MIN);
    }

    proptest! {
        #[test]
        fn fast_floor_is_floor(x in -1e7..1e7f64) {
            prop_assert_eq!(floor_i32(x), x.floor() as i32);
            prop_assert_eq!(floor_i64(x), x.floor() as i64);
        }

        #[test]
        fn xytheta_round_trips(x in -1e3..1e3f64, y in -1e3..1e3f64, th in -3.1..3.1f64) {
            let (x2, y2, th2) = xytheta(&se2(x, y, th));
            prop_assert!((x - x2).abs() < 1e-9 && (y - y2).abs() < 1e-9);
            prop_assert!(wrap_angle(th - th2).abs() < 1e-9);
        }

        #[test]
        fn inverse_composes_to_identity(x in -1e3..1e3f64, y in -1e3..1e3f64, th in -3.1..3.1f64,
                                        px in -50.0..50.0f64, py in -50.0..50.0f64) {
            let t = se2(x, y, th);
            let p = Point2::new(px, py);
            let back = t.inverse() * (t * p);
            prop_assert!((back - p).norm() < 1e-9);
        }
    }
}
