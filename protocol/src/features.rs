//! ORB features of a grid revision.

use serde::{Deserialize, Serialize};

use crate::codec::{MAX_FEATURES, bounded_vec};
use crate::error::InvalidBody;
use crate::pose::{at_most, finite};

/// Length of an ORB descriptor, bytes.
pub const DESCRIPTOR_BYTES: usize = 32;
/// Highest octave (pyramid level) accepted.
pub const MAX_OCTAVE: i32 = 31;

/// An ORB keypoint, as OpenCV's `KeyPoint`, in the grid's cell coordinates: `x_cells` along
/// columns and `y_cells` along rows in ROS order (row 0 at the lowest y); cell `(c, r)` spans
/// `[c, c + 1) x [r, r + 1)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Keypoint {
    /// Column coordinate, cells.
    pub x_cells: f32,
    /// Row coordinate (ROS order), cells.
    pub y_cells: f32,
    /// Orientation, degrees in `[0, 360)`, or -1 when not computed (OpenCV convention).
    pub angle_deg: f32,
    /// Diameter of the meaningful neighbourhood, cells.
    pub size_cells: f32,
    /// Detector response (strength).
    pub response: f32,
    /// Pyramid level the keypoint was found at.
    pub octave: i32,
}

/// A keypoint and its binary descriptor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// Where and how large.
    pub keypoint: Keypoint,
    /// The 256-bit ORB descriptor.
    pub descriptor: [u8; DESCRIPTOR_BYTES],
}

/// The features of one grid revision, so a peer never matches them against another grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeaturesBody {
    /// The revision of the sender's grid the features were computed on.
    pub grid_revision: u64,
    /// At most [`MAX_FEATURES`] features.
    #[serde(deserialize_with = "bounded_vec::<_, _, MAX_FEATURES>")]
    pub features: Vec<Feature>,
}

impl FeaturesBody {
    /// Checks the protocol's rules: count within [`MAX_FEATURES`], finite values, octave in
    /// `0..=MAX_OCTAVE`, non-negative size.
    pub fn validate(&self) -> Result<(), InvalidBody> {
        at_most("features", self.features.len(), MAX_FEATURES)?;
        for feature in &self.features {
            let k = &feature.keypoint;
            for value in [k.x_cells, k.y_cells, k.angle_deg, k.size_cells, k.response] {
                finite("feature keypoint", f64::from(value))?;
            }
            if k.size_cells < 0.0 {
                return Err(InvalidBody::OutOfRange {
                    field: "feature size_cells",
                    value: f64::from(k.size_cells),
                });
            }
            if !(0..=MAX_OCTAVE).contains(&k.octave) {
                return Err(InvalidBody::OutOfRange {
                    field: "feature octave",
                    value: f64::from(k.octave),
                });
            }
        }
        Ok(())
    }
}
