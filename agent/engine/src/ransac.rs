//! Stage 4a: rigid SE(2) RANSAC over point correspondences.
//!
//! Maps of one resolution differ by a rotation and a translation only: three degrees of freedom,
//! fitted from two correspondences. A similarity (with scale) would also fit wrong matches that
//! happen to line up at the wrong size. Seeded, so the same input gives the same answer.

use crate::geometry::Se2;
use nalgebra::{Point2, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// RANSAC settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacOptions {
    /// Samples drawn.
    pub iterations: usize,
    /// A correspondence is an inlier when it lands within this distance (in the points' unit).
    pub inlier_tolerance: f64,
    /// Fewer inliers than this is no hypothesis.
    pub min_inliers: usize,
    /// Hypotheses returned at most (each found after removing the previous ones' inliers).
    pub max_hypotheses: usize,
    /// Seed of the sampler.
    pub seed: u64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            iterations: 600,
            inlier_tolerance: 3.0,
            min_inliers: 6,
            max_hypotheses: 4,
            seed: 0x5eed,
        }
    }
}

/// A rigid fit and the correspondences that support it.
#[derive(Clone, Debug, PartialEq)]
pub struct RigidFit {
    /// Takes source points onto target points.
    pub target_from_source: Se2,
    /// Indices of the supporting correspondences.
    pub inliers: Vec<usize>,
}

/// Least-squares rigid fit (2D Kabsch) of `target ≈ T · source` over the chosen pairs.
pub fn fit_rigid(source: &[Point2<f64>], target: &[Point2<f64>], idx: &[usize]) -> Option<Se2> {
    if idx.len() < 2 {
        return None;
    }
    let n = idx.len() as f64;
    let cs = idx.iter().map(|&i| source[i].coords).sum::<Vector2<f64>>() / n;
    let ct = idx.iter().map(|&i| target[i].coords).sum::<Vector2<f64>>() / n;
    let (mut sin, mut cos) = (0.0, 0.0);
    for &i in idx {
        let s = source[i].coords - cs;
        let t = target[i].coords - ct;
        sin += s.x * t.y - s.y * t.x;
        cos += s.x * t.x + s.y * t.y;
    }
    if sin == 0.0 && cos == 0.0 {
        return None;
    }
    let theta = sin.atan2(cos);
    let rot = nalgebra::Rotation2::new(theta);
    let t = ct - rot * cs;
    Some(Se2::new(t, theta))
}

fn inliers_of(
    t: &Se2,
    source: &[Point2<f64>],
    target: &[Point2<f64>],
    live: &[usize],
    tol: f64,
) -> Vec<usize> {
    live.iter()
        .copied()
        .filter(|&i| (t * source[i] - target[i]).norm() <= tol)
        .collect()
}

/// Finds up to `max_hypotheses` rigid fits, best first, each on correspondences the earlier ones
/// did not explain. `source[i]` corresponds to `target[i]`.
pub fn ransac_rigid(
    source: &[Point2<f64>],
    target: &[Point2<f64>],
    options: &RansacOptions,
) -> Vec<RigidFit> {
    let n = source.len().min(target.len());
    let mut live: Vec<usize> = (0..n).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let mut out = Vec::new();
    while out.len() < options.max_hypotheses && live.len() >= options.min_inliers.max(2) {
        let mut best: Vec<usize> = Vec::new();
        for _ in 0..options.iterations {
            let i = live[rng.random_range(0..live.len())];
            let j = live[rng.random_range(0..live.len())];
            // A pair of points too close together fixes no rotation.
            if i == j || (source[i] - source[j]).norm() < 2.0 * options.inlier_tolerance {
                continue;
            }
            // The two pairs must agree on their spacing, or the fit is certainly wrong.
            let ds = (source[i] - source[j]).norm();
            let dt = (target[i] - target[j]).norm();
            if (ds - dt).abs() > 2.0 * options.inlier_tolerance {
                continue;
            }
            let Some(t) = fit_rigid(source, target, &[i, j]) else {
                continue;
            };
            let inl = inliers_of(&t, source, target, &live, options.inlier_tolerance);
            if inl.len() > best.len() {
                best = inl;
            }
        }
        if best.len() < options.min_inliers {
            break;
        }
        // Refit on all inliers, then take the inliers of the refit.
        let Some(t) = fit_rigid(source, target, &best) else {
            break;
        };
        let inliers = inliers_of(&t, source, target, &live, options.inlier_tolerance);
        if inliers.len() < options.min_inliers {
            break;
        }
        live.retain(|i| !inliers.contains(i));
        out.push(RigidFit {
            target_from_source: t,
            inliers,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{se2, xytheta};
    use proptest::prelude::*;

    fn scene(
        truth: &Se2,
        n: usize,
        outliers: usize,
        seed: u64,
    ) -> (Vec<Point2<f64>>, Vec<Point2<f64>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut s = Vec::new();
        let mut t = Vec::new();
        for _ in 0..n {
            let p = Point2::new(rng.random_range(0.0..400.0), rng.random_range(0.0..300.0));
            let noise = Vector2::new(rng.random_range(-0.7..0.7), rng.random_range(-0.7..0.7));
            s.push(p);
            t.push(truth * p + noise);
        }
        for _ in 0..outliers {
            s.push(Point2::new(
                rng.random_range(0.0..400.0),
                rng.random_range(0.0..300.0),
            ));
            t.push(Point2::new(
                rng.random_range(-400.0..400.0),
                rng.random_range(-400.0..400.0),
            ));
        }
        (s, t)
    }

    #[test]
    fn recovers_rigid_transform_among_outliers() {
        let truth = se2(120.0, -35.0, 2.1);
        let (s, t) = scene(&truth, 30, 70, 7);
        let fits = ransac_rigid(&s, &t, &RansacOptions::default());
        let best = &fits[0];
        let (x, y, th) = xytheta(&best.target_from_source);
        assert!((x - 120.0).abs() < 1.0 && (y + 35.0).abs() < 1.0 && (th - 2.1).abs() < 0.01);
        assert!(best.inliers.len() >= 28 && best.inliers.iter().all(|&i| i < 30));
    }

    #[test]
    fn same_seed_same_answer() {
        let (s, t) = scene(&se2(5.0, 6.0, -0.4), 20, 40, 3);
        let o = RansacOptions::default();
        assert_eq!(ransac_rigid(&s, &t, &o), ransac_rigid(&s, &t, &o));
    }

    #[test]
    fn pure_outliers_give_nothing_big() {
        let (s, t) = scene(&se2(0.0, 0.0, 0.0), 0, 80, 11);
        let fits = ransac_rigid(&s, &t, &RansacOptions::default());
        assert!(
            fits.iter().all(|f| f.inliers.len() < 8),
            "{:?}",
            fits.iter().map(|f| f.inliers.len()).collect::<Vec<_>>()
        );
    }

    proptest! {
        #[test]
        fn kabsch_is_exact_without_noise(x in -500.0..500.0f64, y in -500.0..500.0f64, th in -3.1..3.1f64) {
            let truth = se2(x, y, th);
            let s: Vec<Point2<f64>> = (0..6).map(|i| Point2::new(f64::from(i) * 13.0, f64::from(i * i) * 3.0)).collect();
            let t: Vec<Point2<f64>> = s.iter().map(|p| truth * p).collect();
            let fit = fit_rigid(&s, &t, &[0, 1, 2, 3, 4, 5]).unwrap();
            for (a, b) in s.iter().zip(&t) {
                prop_assert!((fit * a - b).norm() < 1e-6);
            }
        }
    }
}
