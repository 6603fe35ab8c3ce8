//! Candidate relative rotations from wall orientations.
//!
//! Walls of one building share a few directions, whichever robot mapped them. A histogram of wall
//! directions (mod 180 degrees, weighted by gradient strength) of one map is the other's turned by
//! the relative rotation, so the peaks of their circular cross-correlation are the rotations worth
//! searching; each peak is searched in a window around it, at both it and it + 180 degrees. This
//! cuts the rotations the exhaustive search must try by an order of magnitude; the search stays
//! exact within the windows.

use crate::features::{FeatureError, FeatureOptions, feature_image};
use crate::geometry::SymTensor2;
use crate::grid::OccupancyGrid;
use opencv::core::{self, Mat};
use opencv::imgproc;
use opencv::prelude::*;
use std::f64::consts::PI;

/// Bins of the direction histogram over 180 degrees.
pub const BINS: usize = 180;
/// Window over which gradients are averaged into one direction, in cells of the half-resolution
/// image (so about 5 cells of the grid).
const TENSOR_SIGMA_CELLS: f64 = 2.5;

/// Wall directions of a grid, mod 180 degrees, smoothed.
#[derive(Clone, Debug, PartialEq)]
pub struct OrientationHistogram {
    bins: Vec<f64>,
}

/// How rotations are proposed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrientationOptions {
    /// Peaks below this share of the highest are ignored.
    pub peak_share: f64,
    /// Most peaks kept (each gives two rotations, 180 degrees apart).
    pub max_peaks: usize,
    /// Half-width of the window searched around each proposed rotation, radians.
    pub window_rad: f64,
    /// Below this much total gradient the histogram is meaningless: search every rotation.
    pub min_weight: f64,
}

impl Default for OrientationOptions {
    fn default() -> Self {
        Self {
            peak_share: 0.5,
            max_peaks: 4,
            window_rad: 3.5f64.to_radians(),
            min_weight: 2_000.0,
        }
    }
}

impl OrientationHistogram {
    /// The histogram of a grid's walls.
    pub fn new(grid: &OccupancyGrid) -> Result<Self, FeatureError> {
        let mut bins = vec![0.0; BINS];
        if grid.width() < 3 || grid.height() < 3 {
            return Ok(Self { bins });
        }
        // Walls of a map turned by an arbitrary angle are staircases of cells whose local edges
        // point along the grid axes and diagonals. The structure tensor, averaged over a window
        // longer than a stair, recovers each wall's own direction.
        let full = feature_image(grid, &FeatureOptions::default())?;
        // Half resolution is plenty for directions and a quarter of the work.
        let mut walls = Mat::default();
        imgproc::resize(
            &full,
            &mut walls,
            core::Size::new(0, 0),
            0.5,
            0.5,
            imgproc::INTER_AREA,
        )?;
        let (rows, cols) = (walls.rows(), walls.cols());
        let mut img = Mat::default();
        imgproc::gaussian_blur(
            &walls,
            &mut img,
            core::Size::new(0, 0),
            1.0,
            1.0,
            core::BORDER_REPLICATE,
        )?;
        let (mut gx, mut gy) = (Mat::default(), Mat::default());
        let (depth, border) = (core::CV_32F, core::BORDER_REPLICATE);
        imgproc::scharr(&img, &mut gx, depth, 1, 0, 1.0, 0.0, border)?;
        imgproc::scharr(&img, &mut gy, depth, 0, 1, 1.0, 0.0, border)?;
        let (gxs, gys) = (gx.data_typed::<f32>()?, gy.data_typed::<f32>()?);
        let products = |f: &dyn Fn(f32, f32) -> f32| -> Result<Mat, FeatureError> {
            let v: Vec<f32> = gxs.iter().zip(gys).map(|(&x, &y)| f(x, y)).collect();
            let m = Mat::new_rows_cols_with_data(rows, cols, &v)?;
            let mut out = Mat::default();
            imgproc::gaussian_blur(
                &m,
                &mut out,
                core::Size::new(0, 0),
                TENSOR_SIGMA_CELLS,
                TENSOR_SIGMA_CELLS,
                border,
            )?;
            Ok(out)
        };
        let jxx = products(&|x, _| x * x)?;
        let jyy = products(&|_, y| y * y)?;
        let jxy = products(&|x, y| x * y)?;
        let (jxx, jyy, jxy) = (
            jxx.data_typed::<f32>()?,
            jyy.data_typed::<f32>()?,
            jxy.data_typed::<f32>()?,
        );
        let wall_px = walls.data_typed::<u8>()?;
        for (i, &w) in wall_px.iter().enumerate() {
            if w < 64 {
                continue;
            }
            let tensor = SymTensor2 {
                xx: f64::from(jxx[i]),
                xy: f64::from(jxy[i]),
                yy: f64::from(jyy[i]),
            };
            // Dominant gradient direction and how much stronger it is than the other (λ1 - λ2).
            let a = tensor.major_axis().rem_euclid(PI);
            let m = tensor.eigen_gap().sqrt();
            let b = ((a / PI * BINS as f64) as usize).min(BINS - 1);
            bins[b] += m;
        }
        // Smooth circularly: grid quantisation smears directions by a degree or two.
        let kernel = [0.05, 0.25, 0.4, 0.25, 0.05];
        let smooth = (0..BINS)
            .map(|i| {
                kernel
                    .iter()
                    .enumerate()
                    .map(|(k, w)| w * bins[(i + BINS + k - 2) % BINS])
                    .sum()
            })
            .collect();
        Ok(Self { bins: smooth })
    }

    /// Sum of all weights.
    pub fn weight(&self) -> f64 {
        self.bins.iter().sum()
    }
}

/// Rotation windows `(centre, half_width)` in radians to search for `a_from_b`; `None` when a
/// histogram is too weak to say, meaning every rotation must be searched.
pub fn rotation_windows(
    a: &OrientationHistogram,
    b: &OrientationHistogram,
    options: &OrientationOptions,
) -> Option<Vec<(f64, f64)>> {
    if a.weight() < options.min_weight || b.weight() < options.min_weight {
        return None;
    }
    // corr[s] = Σ a[i] · b[i - s]: B turned by s bins lines up with A.
    let corr: Vec<f64> = (0..BINS)
        .map(|s| {
            (0..BINS)
                .map(|i| a.bins[i] * b.bins[(i + BINS - s) % BINS])
                .sum()
        })
        .collect();
    let max = corr.iter().copied().fold(0.0, f64::max);
    if max <= 0.0 {
        return None;
    }
    let mut peaks: Vec<(usize, f64)> = (0..BINS)
        .filter(|&s| {
            let (l, r) = (corr[(s + BINS - 1) % BINS], corr[(s + 1) % BINS]);
            corr[s] >= l && corr[s] > r && corr[s] >= options.peak_share * max
        })
        .map(|s| (s, corr[s]))
        .collect();
    peaks.sort_by(|x, y| y.1.total_cmp(&x.1));
    peaks.truncate(options.max_peaks);
    let bin = PI / BINS as f64;
    let mut windows = Vec::new();
    for (s, _) in peaks {
        let centre = (s as f64 + 0.5) * bin;
        windows.push((centre, options.window_rad));
        windows.push((centre + PI, options.window_rad));
    }
    Some(windows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{se2, wrap_angle};
    use crate::grid::{FREE, GridGeometry, OCCUPIED, UNKNOWN};

    /// Walls along two directions 60 degrees apart, not a square grid, so rotation is readable.
    fn skewed(theta: f64) -> OccupancyGrid {
        let g = GridGeometry::new(300, 300, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut grid = OccupancyGrid::filled(g, UNKNOWN);
        for r in 0..300u32 {
            for c in 0..300u32 {
                let (x, y) = (f64::from(c) - 150.0, f64::from(r) - 150.0);
                if x * x + y * y > 140.0 * 140.0 {
                    continue;
                }
                let (s, co) = (-theta).sin_cos();
                let (u, v) = (co * x - s * y, s * x + co * y);
                let d1 = u.rem_euclid(40.0);
                let w = (0.5 * u + 0.866 * v).rem_euclid(55.0);
                let wall = d1 < 1.0 || w < 1.0;
                grid.set(c, r, if wall { OCCUPIED } else { FREE });
            }
        }
        grid
    }

    #[test]
    fn proposes_the_true_rotation() {
        let a = OrientationHistogram::new(&skewed(0.0)).unwrap();
        for truth in [0.3f64, 1.2, 2.0, -2.5] {
            let b = OrientationHistogram::new(&skewed(-truth)).unwrap();
            let w = rotation_windows(&a, &b, &OrientationOptions::default()).unwrap();
            let hit = w
                .iter()
                .any(|(c, half)| wrap_angle(c - truth).abs() <= *half);
            assert!(hit, "truth {truth}: windows {w:?}");
            assert!(w.len() <= 8);
        }
    }

    #[test]
    fn no_walls_means_search_everything() {
        let g = GridGeometry::new(100, 100, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let empty = OrientationHistogram::new(&OccupancyGrid::filled(g, FREE)).unwrap();
        let a = OrientationHistogram::new(&skewed(0.0)).unwrap();
        assert_eq!(
            rotation_windows(&a, &empty, &OrientationOptions::default()),
            None
        );
    }
}
