//! The planar pose type shared by every body, and the pose body.

use serde::{Deserialize, Serialize};

use crate::error::InvalidBody;

/// A planar rigid transform `{x, y, theta}` in metres and radians: `p_a = R(theta)·p_b + (x, y)`
/// for a transform named `a_from_b`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2 {
    /// Translation along x, metres.
    pub x: f64,
    /// Translation along y, metres.
    pub y: f64,
    /// Rotation, radians.
    pub theta: f64,
}

impl Pose2 {
    /// A pose from its parts.
    pub const fn new(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta }
    }

    pub(crate) fn validate(&self, field: &'static str) -> Result<(), InvalidBody> {
        finite(field, self.x)?;
        finite(field, self.y)?;
        finite(field, self.theta)
    }
}

pub(crate) fn finite(field: &'static str, value: f64) -> Result<(), InvalidBody> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(InvalidBody::NonFinite { field })
    }
}

/// At most `max` items of `what`.
pub(crate) fn at_most(what: &'static str, len: usize, max: usize) -> Result<(), InvalidBody> {
    if len > max {
        return Err(InvalidBody::TooMany {
            what,
            len: len as u64,
            max: max as u64,
        });
    }
    Ok(())
}

/// A finite, strictly positive number (a resolution, say).
pub(crate) fn positive(field: &'static str, value: f64) -> Result<(), InvalidBody> {
    finite(field, value)?;
    if value <= 0.0 {
        return Err(InvalidBody::OutOfRange { field, value });
    }
    Ok(())
}

/// Where the sending robot is, in its own map frame.
///
/// Robot clocks are not synchronised, so a receiver must not compare `stamp_nanos` with its own
/// clock. `age_nanos` says how old the observation was, on the sender's clock, when the message
/// was sent; a receiver estimates the observation time as its arrival time minus `age_nanos`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseBody {
    /// The robot's pose: takes robot-frame points into the sender's map frame.
    pub map_from_robot: Pose2,
    /// Row-major 3x3 covariance of `(x, y, theta)`, in m², m·rad and rad².
    pub covariance: [f64; 9],
    /// When the pose was observed, nanoseconds since the UNIX epoch on the sender's clock.
    pub stamp_nanos: u64,
    /// How old the observation was when sent, nanoseconds on the sender's clock.
    pub age_nanos: u64,
}

impl PoseBody {
    /// Checks the protocol's rules: finite pose and covariance, non-negative variances.
    pub fn validate(&self) -> Result<(), InvalidBody> {
        self.map_from_robot.validate("pose.map_from_robot")?;
        for value in self.covariance {
            finite("pose.covariance", value)?;
        }
        for diagonal in [0, 4, 8] {
            let value = self.covariance.get(diagonal).copied().unwrap_or(0.0);
            if value < 0.0 {
                return Err(InvalidBody::OutOfRange {
                    field: "pose.covariance (variance)",
                    value,
                });
            }
        }
        Ok(())
    }
}
