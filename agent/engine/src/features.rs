//! Stages 1 and 2: the feature image and its ORB keypoints.
//!
//! The feature image shows walls only. Edges between free and unknown space are where a robot
//! stopped looking, not structure: they differ from robot to robot and cause wrong matches, so
//! free and unknown cells are both background. Walls are thickened by a cell and blurred, which
//! gives FAST corners and BRIEF patches something smoother than one-cell lines to work on.
//!
//! Images are in grid order (row 0 at the lowest y), so keypoint coordinates are grid
//! coordinates in cells and keypoint angles are counter-clockwise in the grid frame.

use crate::grid::OccupancyGrid;
use opencv::core::{self, Mat, Point, Size, Vector};
use opencv::features2d::{ORB, ORB_ScoreType};
use opencv::imgproc;
use opencv::prelude::*;

/// Cells at or above this value are walls everywhere in the engine.
pub const WALL_THRESHOLD: i8 = 50;

/// One ORB keypoint, in the grid's cell coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Keypoint {
    /// Column coordinate of the keypoint centre (cells, fractional).
    pub x_cells: f32,
    /// Row coordinate (cells, fractional; row 0 at the lowest y).
    pub y_cells: f32,
    /// Orientation, degrees counter-clockwise in the grid frame, in [0, 360).
    pub angle_deg: f32,
    /// Diameter of the described patch, cells.
    pub size_cells: f32,
    /// Corner strength.
    pub response: f32,
    /// Pyramid level it was found at.
    pub octave: i32,
}

/// Keypoints and their 256-bit descriptors, computed once per grid revision and shared.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FeatureSet {
    /// The keypoints.
    pub keypoints: Vec<Keypoint>,
    /// One 32-byte descriptor per keypoint.
    pub descriptors: Vec<[u8; 32]>,
}

impl FeatureSet {
    /// Number of features.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
}

/// ORB settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FeatureOptions {
    /// Most keypoints kept per grid.
    pub max_features: i32,
    /// Pyramid levels (each `scale_factor` smaller).
    pub levels: i32,
    /// Pyramid scale step.
    pub scale_factor: f32,
    /// FAST threshold on the blurred wall image.
    pub fast_threshold: i32,
    /// Gaussian blur kernel size (odd, cells) applied to the thickened walls.
    pub blur_cells: i32,
}

impl Default for FeatureOptions {
    fn default() -> Self {
        Self {
            max_features: 800,
            levels: 4,
            scale_factor: 1.3,
            fast_threshold: 12,
            blur_cells: 3,
        }
    }
}

/// OpenCV failed inside feature extraction (out of memory, or an image it rejects).
#[derive(Debug, thiserror::Error)]
#[error("feature extraction: {0}")]
pub struct FeatureError(#[from] pub opencv::Error);

/// The wall image: 255 on walls (thickened by one cell and blurred), 0 elsewhere; grid order.
pub fn feature_image(grid: &OccupancyGrid, options: &FeatureOptions) -> Result<Mat, FeatureError> {
    let walls: Vec<u8> = grid
        .cells()
        .iter()
        .map(|&v| if v >= WALL_THRESHOLD { 255 } else { 0 })
        .collect();
    let (w, h) = (grid.width() as i32, grid.height() as i32);
    let src = Mat::new_rows_cols_with_data(h, w, &walls)?;
    let mut thick = Mat::default();
    let kernel =
        imgproc::get_structuring_element(imgproc::MORPH_RECT, Size::new(3, 3), Point::new(-1, -1))?;
    imgproc::dilate(
        &src,
        &mut thick,
        &kernel,
        Point::new(-1, -1),
        1,
        core::BORDER_CONSTANT,
        imgproc::morphology_default_border_value()?,
    )?;
    let k = options.blur_cells.max(1) | 1;
    let mut out = Mat::default();
    imgproc::gaussian_blur(
        &thick,
        &mut out,
        Size::new(k, k),
        0.0,
        0.0,
        core::BORDER_CONSTANT,
    )?;
    Ok(out)
}

/// ORB keypoints and descriptors of a grid's walls.
pub fn extract(grid: &OccupancyGrid, options: &FeatureOptions) -> Result<FeatureSet, FeatureError> {
    if grid.width() < 32 || grid.height() < 32 {
        return Ok(FeatureSet::default());
    }
    let image = feature_image(grid, options)?;
    let mut orb = ORB::create(
        options.max_features,
        options.scale_factor,
        options.levels,
        31,
        0,
        2,
        ORB_ScoreType::HARRIS_SCORE,
        31,
        options.fast_threshold,
    )?;
    let mut keypoints = Vector::<core::KeyPoint>::new();
    let mut descriptors = Mat::default();
    orb.detect_and_compute(
        &image,
        &core::no_array(),
        &mut keypoints,
        &mut descriptors,
        false,
    )?;
    let mut set = FeatureSet::default();
    let rows = descriptors.rows().max(0) as usize;
    for (i, kp) in keypoints.iter().enumerate().take(rows) {
        let row = descriptors.at_row::<u8>(i as i32)?;
        let Ok(desc) = <[u8; 32]>::try_from(row) else {
            continue;
        };
        let p = kp.pt();
        set.keypoints.push(Keypoint {
            x_cells: p.x,
            y_cells: p.y,
            angle_deg: kp.angle(),
            size_cells: kp.size(),
            response: kp.response(),
            octave: kp.octave(),
        });
        set.descriptors.push(desc);
    }
    Ok(set)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se2;
    use crate::grid::{FREE, GridGeometry, OCCUPIED, UNKNOWN};

    /// A room with an L of walls and some clutter, free inside, unknown outside.
    pub(crate) fn room(w: u32, h: u32) -> OccupancyGrid {
        let g = GridGeometry::new(w, h, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut grid = OccupancyGrid::filled(g, UNKNOWN);
        for r in 10..h - 10 {
            for c in 10..w - 10 {
                let edge = r == 10 || r == h - 11 || c == 10 || c == w - 11;
                let clutter = (r / 17 + c / 23) % 5 == 0 && (r % 17 < 3) && (c % 23 < 4);
                grid.set(c, r, if edge || clutter { OCCUPIED } else { FREE });
            }
        }
        grid
    }

    #[test]
    fn frontier_edges_make_no_features() {
        // Free space against unknown with no walls at all: nothing to describe.
        let g = GridGeometry::new(200, 200, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut grid = OccupancyGrid::filled(g, UNKNOWN);
        for r in 50..150 {
            for c in 50..150 {
                grid.set(c, r, FREE);
            }
        }
        let f = extract(&grid, &FeatureOptions::default()).unwrap();
        assert!(f.is_empty(), "{} features on a wall-less grid", f.len());
    }

    #[test]
    fn walls_give_features_with_descriptors() {
        let f = extract(&room(300, 240), &FeatureOptions::default()).unwrap();
        assert!(f.len() > 30, "only {} features", f.len());
        assert_eq!(f.keypoints.len(), f.descriptors.len());
        assert!(
            f.keypoints
                .iter()
                .all(|k| (0.0..300.0).contains(&k.x_cells) && (0.0..240.0).contains(&k.y_cells))
        );
    }
}
